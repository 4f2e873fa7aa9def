"""The restart schedule of the DLS batch loop (kbmap_torch/ik/_dls.py) and its numpy tail.

* the numpy tail (the last few rows of a large problem) against the torch loop it replaces:
  the same iterations, so the same restarts, convergence flags and iteration count;
* the top-up rule: every running target gets ``max(parallel_restarts, fill_batch // running)``
  slots, restarts in order, and a converged target launches nothing more.
"""

from __future__ import annotations

import copy
import functools

import pytest
import torch
from learned import learn_exact as _learn
from learned import uniform as _uniform

from kbmap_torch.ik import Batching, DampedLeastSquaresIK, Stopping, _dls
from kbmap_torch.ik._common import initial_configs
from kbmap_torch.ik._lm import damped_step
from kbmap_torch.ik._seeds import seed_restarts
from kbmap_torch.ik._small import rules_of
from kbmap_torch.robots import load

F64 = torch.float64


@functools.cache
def _arm6():
    return load("paper_6r")


@functools.cache
def _pose6():
    return _learn(_arm6(), "pose")


def _solve(model, targets, tail: bool, monkeypatch, **kw):
    if not tail:  # the torch loop to the end: no kinematics for the tail
        monkeypatch.setattr(_dls, "_tail_kinematics", lambda *a: None)
    calls = []
    real = _dls._np_tail

    def spy(*a, **k):
        calls.append(1)
        return real(*a, **k)

    monkeypatch.setattr(_dls, "_np_tail", spy)
    solver = DampedLeastSquaresIK(model, joint_limits=_arm6(), **kw)
    return solver.solve(targets), len(calls)


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
@pytest.mark.parametrize("kind", ["pose", "position"])
def test_numpy_tail_runs_the_iterations_of_the_torch_loop(monkeypatch, dtype, kind) -> None:
    arm = _arm6()
    model = copy.deepcopy(_pose6() if kind == "pose" else _learn(arm, "position")).to(dtype)
    t = arm.fk(_uniform(arm, 12, 3))
    targets = (t if kind == "pose" else t[:, :3, 3]).to(dtype).clone()
    if kind == "pose":
        targets[-1, :3, 3] = 5.0  # unreachable: every restart runs out
    else:
        targets[-1] = 5.0
    kw = dict(
        num_restarts=6, seed=3, batching=Batching(parallel_restarts=2, fill_batch=8),
        stopping=Stopping(max_iterations=30),
    )  # fmt: skip
    fast, n_fast = _solve(model, targets, True, monkeypatch, **kw)
    ref, n_ref = _solve(model, targets, False, monkeypatch, **kw)
    assert n_fast == 1 and n_ref == 0  # the tail ran once, and not in the reference
    # float32: numpy and torch round differently, which may move one acceptance by an
    # iteration at the end of a hard restart; float64 takes the same steps
    assert abs(fast.iterations - ref.iterations) <= (0 if dtype == F64 else 1)
    assert torch.equal(fast.converged_all, ref.converged_all)
    assert torch.equal(fast.converged, ref.converged) and not bool(fast.converged[-1])
    # numpy and torch round differently: the converged restarts agree to round-off, those
    # that ran out of iterations at the singular stretch towards the unreachable target to
    # what the conditioning allows
    conv = ref.converged_all
    atol = 1e-9 if dtype == F64 else 2e-4
    torch.testing.assert_close(fast.q_all[conv], ref.q_all[conv], rtol=0, atol=atol)
    if dtype == F64:  # (float32: a rounding apart on a singular stretch can end anywhere)
        torch.testing.assert_close(fast.q_all[~conv], ref.q_all[~conv], rtol=0, atol=1e3 * atol)
    assert fast.linear_solve_failures == ref.linear_solve_failures
    lim = DampedLeastSquaresIK(model, joint_limits=arm).limits
    assert int(lim.violations(fast.q_all).sum()) == 0 and bool(torch.isfinite(fast.q_all).all())


def test_top_up_widens_the_running_targets_in_restart_order() -> None:
    """The rule itself, on a hand-made state: 10 targets, 5 restarts, 2 in parallel, a budget of
    12 rows. First every target gets 2 slots (12 // 10 = 1 < 2); with 3 targets left, 4 each
    (12 // 3), as far as their restarts last, restarts in order, a converged target nothing."""
    arm = _arm6()
    model = _pose6()
    solver = DampedLeastSquaresIK(
        model, joint_limits=arm, num_restarts=5, batching=Batching(fill_batch=12)
    )
    targets = arm.fk(_uniform(arm, 10, 4))
    task, lim = solver.task(targets), solver.limits
    q_init = initial_configs(lim, 10, 5, 0, None, task.batch)
    seed_restarts(solver, task, lim, q_init, solver.batching.seeds, solver.batching.seeded_restarts)
    ctx = _dls._Context(solver, task, lim, q_init, q_init.clone())
    s = ctx.top_up(ctx.launch(*ctx.no_slots()))
    assert s.tidx.tolist() == [t for t in range(10) for _ in range(2)]
    assert (s.fi % 5).tolist() == [0, 1] * 10
    assert torch.equal(s.q, q_init.reshape(50, -1)[s.fi])
    # targets 0..6 converged; target 7's slots both gave up, 8 and 9 still run one slot each
    ctx.hits[:7] = 1.0
    s.live = (s.tidx >= 7) & ~((s.tidx == 7) | ((s.tidx >= 8) & (s.fi % 5 == 1)))
    s2 = ctx.top_up(s)
    new_t, new_r = s2.tidx[s.m :].tolist(), (s2.fi[s.m :] % 5).tolist()
    assert sorted(zip(new_t, new_r, strict=True)) == [
        (7, 2),
        (7, 3),
        (7, 4),
        (8, 2),
        (8, 3),
        (8, 4),
        (9, 2),
        (9, 3),
        (9, 4),
    ]  # fmt: skip  (width 12 // 3 = 4: target 7 has 3 restarts left, 8 and 9 3 more beside 1)
    assert ctx.exhausted
    assert bool(s2.fresh[s.m :].all()) and bool(s2.live[s.m :].all())
    assert int(ctx.ran.view(10, 5)[:7, 2:].sum()) == 0  # converged targets: nothing launched


def _independent_errors(model, q, targets):
    from kbmap_torch import so3

    f = model.forward(q.reshape(-1, q.shape[-1]))
    t = targets.repeat_interleave(q.shape[-2], 0)
    ep = torch.linalg.vector_norm(f[:, :3] - t[:, :3, 3], dim=-1)
    r = so3.project(f[:, 3:12].reshape(-1, 3, 3))
    return ep, so3.angle_between(r, t[:, :3, :3])


@pytest.mark.parametrize("surrogate", ["none", "auto"])
def test_restarts_that_never_ran_report_their_initial_errors(surrogate) -> None:
    """A large problem leaves most restarts unstarted: ``finish`` takes their errors from the
    cached outputs of the uniform restart table (``_seeds.restart_outputs``). Checked against
    the model evaluated independently, at the first call (cache built), the second (cache
    hit) and after the control net changed (cache rebuilt)."""
    arm = _arm6()
    model = copy.deepcopy(_pose6())
    targets = arm.fk(_uniform(arm, 12, 5))
    solver = DampedLeastSquaresIK(
        model, joint_limits=arm, num_restarts=6, batching=Batching(fill_batch=8),
        surrogate=surrogate,
    )  # fmt: skip
    atol = 1e-9 if surrogate == "none" else 1e-6  # the twin reproduces an exact fit to ~1e-10
    for step in range(3):
        if step == 2:
            with torch.no_grad():
                model.control_net.mul_(1.001)  # a different model: the cache must follow
        res = solver.solve(targets)
        ep, er = _independent_errors(model, res.q_all, targets)
        torch.testing.assert_close(res.err_pos_all.reshape(-1), ep, rtol=0, atol=atol)
        torch.testing.assert_close(res.err_rot_all.reshape(-1), er, rtol=0, atol=atol)
        conv = (ep <= 1e-3) & (er <= 1e-2)
        assert torch.equal(res.converged_all.reshape(-1)[conv], conv[conv])  # reported = true
    q_init = initial_configs(solver.limits, 12, 6, 0, None, (12,))
    seed_restarts(solver, solver.task(targets), solver.limits, q_init, 4096, 2)
    never = res.q_all == q_init  # unstarted restarts keep their initial value
    assert int(never.all(-1).sum()) >= 12  # the cache was exercised


def test_active_set_resolve_of_the_held_rows_only_equals_the_full_resolve() -> None:
    """The damped step (``_lm.damped_step``) on the CPU re-solves only the slots with a held
    joint; the reference
    re-solves every slot (as on other devices, and ``_ldl.py``'s batch-last step)."""
    from kbmap_torch.ik import ChainModel

    arm = load("panda")  # bounded joints (paper_6r's are continuous)
    solver = DampedLeastSquaresIK(ChainModel(arm, "pose"), joint_limits=arm, num_restarts=2)
    targets = arm.fk(_uniform(arm, 40, 6))
    task, lim = solver.task(targets), solver.limits
    q_init = initial_configs(lim, 40, 2, 0, None, task.batch)
    ctx = _dls._Context(solver, task, lim, q_init, q_init.clone())
    s = ctx.top_up(ctx.launch(*ctx.no_slots()))
    gen = torch.Generator().manual_seed(8)
    m, d = s.q.shape
    s.q = s.q.clone()
    s.q[::3, 1] = lim.clamp_hi[1]  # every third slot on an upper bound, some on a lower one
    s.q[::5, 4] = lim.clamp_lo[4]
    s.je = torch.randn(m, 6, d, generator=gen, dtype=F64)
    s.e = torch.randn(m, 6, generator=gen, dtype=F64)
    s.lam = torch.rand(m, generator=gen, dtype=F64)
    s.fresh = None
    rules = rules_of(solver, torch.finfo(F64).eps)
    dq, ok = damped_step(s, ctx.prob, rules)
    # reference: the full re-solve of every slot
    jw = s.je * task.weight_geometric[:, None]
    a_mat = s.je.mT @ jw
    g = (jw.mT @ s.e[:, :, None])[:, :, 0]
    diag = a_mat.diagonal(dim1=-2, dim2=-1)
    floor = rules.floor + rules.rel_floor * diag.amax(dim=-1, keepdim=True)
    h = a_mat + torch.diag_embed(s.lam[:, None] * diag + floor)
    free = lim.free(s.q, torch.linalg.solve(h, g))
    h_r = h * (free[:, :, None] * free[:, None, :]) + torch.diag_embed(1.0 - free)
    want = torch.linalg.solve(h_r, g * free) * free
    held = (free < 1).any(-1)
    assert 5 <= int(held.sum()) < m  # both kinds of slots
    assert bool(ok.all())
    torch.testing.assert_close(dq, want, rtol=0, atol=1e-12)
