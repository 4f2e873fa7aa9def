"""The linear-solve strategies of the LM core (``kbmap_torch/ik/_lm.py``) against LAPACK, the
seed bank, and the batch-last ``LDLᵀ`` step of large batches."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from numerics import lstsq

from kbmap_torch.ik._lm import LMRules, NumpyLU, OneLU, TorchLDL, TorchLU

F64 = torch.float64


@pytest.mark.parametrize("d", [4, 7])
def test_solve_strategies_give_the_damped_step_with_held_joints(d: int) -> None:
    """Every strategy builds ``H = JᵀWJ + λ diag + μ``, solves it and re-solves it with held
    joints fixed: the same step as ``torch.linalg.solve`` on the reduced system, to the
    forward error of a backward-stable solve (``κ(H) u |Δq|``)."""
    g = torch.Generator().manual_seed(d)
    m = 64
    je = torch.randn(m, 6, d, generator=g, dtype=F64)
    je[:5, :, 1] = 0.0  # a joint with no effect: only the floor keeps the system definite
    e = torch.randn(m, 6, generator=g, dtype=F64)
    w = torch.tensor([1.0, 2.0, 0.5, 1.0, 1.0, 3.0], dtype=F64)
    lam = 10.0 ** torch.empty(m, dtype=F64).uniform_(-6, 2, generator=g)
    free = (torch.rand(m, d, generator=g, dtype=F64) > 0.3).to(F64)
    rules = LMRules(1e-3, 1e-2, 0.1, 1e-9, 1e6, 0.3, 3.0, 1e-9, 100 * 2.2e-16, 30, 5, 1e-3)
    a = je.mT @ (je * w[:, None])
    diag = a.diagonal(dim1=-2, dim2=-1)
    h = a + torch.diag_embed(lam[:, None] * diag + 1e-9 + rules.rel_floor * diag.amax(-1, True))
    rhs = (je.mT @ (w * e)[:, :, None])[:, :, 0]
    want = torch.linalg.solve(h, rhs)
    h_r = h * (free[:, :, None] * free[:, None, :]) + torch.diag_embed(1.0 - free)
    want_r = torch.linalg.solve(h_r, rhs * free) * free
    kappa = max(float(torch.linalg.cond(h).max()), float(torch.linalg.cond(h_r).max()))
    tol = lstsq(kappa, float(want.abs().max()), F64)  # a backward-stable solve's forward error
    rows = torch.arange(0, m, 2)  # the re-solve of some rows only
    for solve in (TorchLU(), TorchLDL()):
        hh, gg = solve.system(je, e, w, lam, rules)
        dq, ok = solve.solve(hh, gg)
        torch.testing.assert_close(dq, want, rtol=0, atol=tol)
        dq_r, ok_r = solve.solve(*solve.restrict(hh, gg, rows, free[rows]))
        dq2, ok2 = solve.put(dq, ok, rows, dq_r * free[rows], ok_r)
        assert bool(solve.finite(dq2, ok2).all())
        torch.testing.assert_close(dq2[rows], want_r[rows], rtol=0, atol=tol)
        torch.testing.assert_close(dq2[1::2], want[1::2], rtol=0, atol=tol)
    jn, en, wn, ln = je.numpy(), e.numpy(), w.numpy(), lam.numpy()
    hh, gg = NumpyLU().system(jn.copy(), en, wn, ln, rules)
    with np.errstate(all="ignore"):
        dq, ok = NumpyLU().solve(hh, gg)
        dq_r, ok_r = NumpyLU().solve(*NumpyLU().restrict(hh, gg, None, free.numpy()))
    np.testing.assert_allclose(dq, want.numpy(), rtol=0, atol=tol)
    np.testing.assert_allclose(dq_r * free.numpy(), want_r.numpy(), rtol=0, atol=tol)
    for i in (0, 3, 7):  # one row (the tracking step): the transposed Jacobian
        one = OneLU()
        hh, gg = one.system(jn[i].T.copy(), en[i], wn, float(ln[i]), rules)
        dq, ok = one.solve(hh, gg)
        dq_r, ok_r = one.solve(*one.restrict(hh, gg, None, free[i].numpy()))
        assert ok and ok_r
        np.testing.assert_allclose(dq, want[i].numpy(), rtol=0, atol=tol)
        np.testing.assert_allclose(dq_r * free[i].numpy(), want_r[i].numpy(), rtol=0, atol=tol)


def test_a_singular_system_fails_its_row_alone() -> None:
    """A singular row: ``ok`` False there only (LU ``info``, LDLᵀ pivots, NaN of the gufunc)."""
    h = torch.eye(3, dtype=F64).repeat(4, 1, 1)
    h[2] = 0.0
    g = torch.ones(4, 3, dtype=F64)
    _, ok = TorchLU().solve(h, g)
    assert ok.tolist() == [True, True, False, True]
    _, ok = TorchLDL().solve(h.permute(1, 2, 0).contiguous(), g.T.contiguous())
    assert ok.tolist() == [True, True, False, True]
    with np.errstate(all="ignore"):
        _, ok = NumpyLU().solve(h.numpy(), g.numpy())
        _, ok1 = OneLU().solve(h[2].numpy(), g[2].numpy())
    assert ok.tolist() == [True, True, False, True] and not ok1


def _seeding_problem(n_targets: int, seeds: int) -> tuple:
    """``(model, solver, targets, task, limits, uniform restarts (n, 3, 2))`` on the paper's 2R
    arm (exact position model, 3 restarts, a seed bank of ``seeds``)."""
    from kbmap_torch import KBMapLayer
    from kbmap_torch.ik import Batching, DampedLeastSquaresIK
    from kbmap_torch.ik._common import initial_configs
    from kbmap_torch.robots import load

    arm = load("paper_2r")
    model = KBMapLayer.from_robot(arm, "position", dtype=F64)
    th = arm.lower + (arm.upper - arm.lower) * torch.rand(
        40, 2, generator=torch.Generator().manual_seed(46), dtype=F64
    )
    model.fit_exact(th, arm.position(th))
    solver = DampedLeastSquaresIK(
        model, joint_limits=arm, num_restarts=3, batching=Batching(seeds=seeds)
    )
    q = arm.lower + (arm.upper - arm.lower) * torch.rand(
        n_targets, 2, generator=torch.Generator().manual_seed(51), dtype=F64
    )
    targets = arm.position(q)
    task, lim = solver.task(targets), solver.limits
    uniform = initial_configs(lim, n_targets, 3, solver.seed, None, task.batch)
    return model, solver, targets, task, lim, uniform


def test_first_restarts_are_the_nearest_bank_configurations() -> None:
    from kbmap_torch.ik import Batching
    from kbmap_torch.ik._seeds import seed_restarts

    model, solver, targets, task, lim, uniform = _seeding_problem(5, 64)
    q = uniform.clone()
    seed_restarts(solver, task, lim, q, 64)
    gen = torch.Generator().manual_seed(solver.seed)
    bank = lim.sample((64,), gen)  # independently: brute-force nearest in the solver's cost
    cost = ((model(bank)[None] - targets[:, None]) ** 2 * task.weight).sum(-1)
    torch.testing.assert_close(q[:, 0], bank[cost.argmin(1)])
    torch.testing.assert_close(q[:, 1:], uniform[:, :2])  # uniform restarts moved one back
    # two seeded restarts: the nearest and the second nearest, then the uniform ones
    q2 = uniform.clone()
    seed_restarts(solver, task, lim, q2, 64, count=2)
    order = cost.argsort(1)
    torch.testing.assert_close(q2[:, 0], bank[order[:, 0]])
    torch.testing.assert_close(q2[:, 1], bank[order[:, 1]])
    torch.testing.assert_close(q2[:, 2:], uniform[:, :1])
    with pytest.raises(ValueError, match="Batching.seeded_restarts"):
        Batching(seeded_restarts=-1)
    with pytest.raises(ValueError, match="Batching.seeds"):
        Batching(seeds=-1)


@pytest.mark.parametrize("count", [1, 2, 5])
def test_grouped_nearest_search_equals_topk(count: int) -> None:
    """The two-stage search of ``_seeds._nearest`` (group minima, then ``topk`` inside the
    nearest groups) against a plain ``topk`` on the whole row, with clustered rows (the nearest
    entries in one group) and a bank that is not a multiple of the group size (the fallback)."""
    from kbmap_torch.ik._seeds import _GROUP, _nearest

    gen = torch.Generator().manual_seed(3)
    for k in (16 * _GROUP, 16 * _GROUP + 5, 2 * _GROUP):
        dist = torch.rand(300, k, generator=gen, dtype=F64)
        dist[:100, 7 : 7 + count] -= 2.0  # every nearest entry in the same group
        dist[100:200, ::_GROUP] -= 2.0  # one near entry per group
        want = dist.topk(count, dim=-1, largest=False, sorted=True).indices
        assert torch.equal(_nearest(dist, count), want)


def test_seeding_with_a_large_bank_picks_the_nearest() -> None:
    """The solver's seeding with a bank large enough for the grouped search: brute force."""
    from kbmap_torch.ik._seeds import seed_restarts

    model, solver, targets, task, lim, q = _seeding_problem(50, 2048)
    seed_restarts(solver, task, lim, q, 2048, count=2)
    bank = lim.sample((2048,), torch.Generator().manual_seed(solver.seed))
    cost = ((model(bank)[None] - targets[:, None]) ** 2 * task.weight).sum(-1)
    order = cost.argsort(1)
    torch.testing.assert_close(q[:, 0], bank[order[:, 0]])
    torch.testing.assert_close(q[:, 1], bank[order[:, 1]])


# ---------------------------------------------------------------------------------------------
# the batch-last LDLᵀ step of large batches (ik/_ldl.py) against LAPACK and the row-major step
@pytest.mark.parametrize("d", [1, 2, 6, 7, 9])
def test_ldl_solve_matches_lapack_and_flags_indefinite_rows(d: int) -> None:
    from kbmap_torch.ik._ldl import ldl_solve

    g = torch.Generator().manual_seed(d)
    m = 40
    a = torch.randn(m, d + 2, d, generator=g, dtype=F64)
    h = a.mT @ a + 1e-3 * torch.eye(d, dtype=F64)
    rhs = torch.randn(m, d, generator=g, dtype=F64)
    h[3] = -h[3]  # negative definite: no positive pivot
    x, ok = ldl_solve(h.permute(1, 2, 0).contiguous(), rhs.T.contiguous())
    ref = torch.linalg.solve(h, rhs[:, :, None])[:, :, 0]
    good = torch.arange(m) != 3
    assert ok.tolist() == good.tolist()
    torch.testing.assert_close(x.T[good], ref[good], rtol=1e-9, atol=1e-10)


def test_gauss_newton_terms_match_the_batched_products() -> None:
    from kbmap_torch.ik._ldl import gauss_newton_terms

    g = torch.Generator().manual_seed(5)
    je = torch.randn(30, 6, 7, generator=g, dtype=F64)
    e = torch.randn(30, 6, generator=g, dtype=F64)
    w = torch.tensor([1.0, 1.0, 1.0, 0.2, 0.2, 0.3], dtype=F64)
    a, gv = gauss_newton_terms(je, w, e)
    jw = je * w[:, None]
    torch.testing.assert_close(a.permute(2, 0, 1), je.mT @ jw, rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(gv.T, (jw.mT @ e[:, :, None])[:, :, 0], rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_batch_last_step_gives_the_same_solve_as_the_row_major_step(monkeypatch, dtype) -> None:
    """The whole solve (pose targets, joint limits, restarts) with every step batch-last and
    with none: the same steps, so the same iterations and answers up to round-off."""
    from learned import learn_exact, uniform

    import kbmap_torch.ik._small as small
    from kbmap_torch.ik import DampedLeastSquaresIK
    from kbmap_torch.robots import load

    robot = load("paper_6r")
    model = learn_exact(robot, "pose").to(dtype)
    target = robot.fk(uniform(robot, 60, 1)).to(dtype)
    tol = {"pos_tol": 1e-4, "rot_tol": 1e-3} if dtype == F64 else {"pos_tol": 1e-3, "rot_tol": 1e-2}
    out = {}
    for name, rows in (("row-major", 10**9), ("batch-last", 0)):
        monkeypatch.setattr(small, "BATCH_LAST_ROWS", rows)
        solver = DampedLeastSquaresIK(
            model, joint_limits=robot, num_restarts=6, surrogate="none", seed=2, **tol
        )
        out[name] = solver.solve(target)
    a, b = out["row-major"], out["batch-last"]
    assert a.converged.float().mean() > 0.8
    if dtype == F64:
        assert a.converged.tolist() == b.converged.tolist()
        assert a.iterations == b.iterations
        torch.testing.assert_close(b.q, a.q, rtol=0, atol=1e-8)
    else:  # round-off may change an acceptance; both answers converged on the same model
        assert abs(a.converged.float().mean() - b.converged.float().mean()) <= 0.05
