"""Issue 14, small-batch latency: the numpy fast paths against their torch references.

* ``KBMapLayer`` at small CPU batches without autograd (``kbmap_torch._small_eval``) against
  the torch few-kernel path and the literal contraction, float64 and float32, revolute and
  prismatic joints, position and pose models; with grad the torch path must run (a graph,
  gradients) and the cache must follow in-place updates of the control net.
* The numpy twins of the SO(3) helpers against the torch ones.
* The IK's numpy small-problem route against the torch small loop and the general loop.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from learned import arm5_mixed
from learned import learn_exact as _learn
from learned import uniform as _uniform

from kbmap_torch import KBMapLayer, so3
from kbmap_torch._small_eval import SMALL_NUMPY_BATCH
from kbmap_torch.ik import Batching, DampedLeastSquaresIK, NumpyKinematics, Stopping, _numpy, _small
from kbmap_torch.ik._common import initial_configs
from kbmap_torch.ik._lm import solve_nan
from kbmap_torch.ik._seeds import seed_restarts
from kbmap_torch.robots import load

F64 = torch.float64


def _layer(joint_types: str, out: int, dtype: torch.dtype, **kw) -> KBMapLayer:
    layer = KBMapLayer(joint_types, out, dtype=torch.float64, **kw)
    with torch.no_grad():
        g = torch.Generator().manual_seed(len(joint_types) * 10 + out)
        layer.control_net.copy_(torch.randn(layer.control_net.shape, generator=g, dtype=F64))
    return layer.to(dtype)


def _theta(layer: KBMapLayer, b: int, seed: int) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    t = 4.0 * torch.rand(b, layer.n_joints, generator=g, dtype=F64) - 2.0  # revolute: [-2, 2]
    for j, k in enumerate(layer._pri):
        lo, hi = layer.prismatic_limits[j]
        t[:, k] = lo + (hi - lo) * (1.2 * torch.rand(b, generator=g, dtype=F64) - 0.1)
    return t.to(layer.dtype)


LAYOUTS = [
    ("RRRRRRR", 12, {}),  # the iiwa/panda pose model
    ("RRRRRRR", 3, {}),
    ("RPRRP", 12, {"prismatic_limits": [(-0.2, 0.3), (0.0, 0.5)]}),
    ("PRR", 3, {"prismatic": "quadratic", "prismatic_limits": [(0.1, 0.4)]}),
    ("RRR", 5, {"basis": "bezier", "alpha": 1.2}),
    ("R", 3, {}),
]


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
@pytest.mark.parametrize(
    "layout", LAYOUTS, ids=lambda x: f"{x[0]}-{x[1]}" if isinstance(x, tuple) else ""
)
@pytest.mark.parametrize("b", [1, 3, SMALL_NUMPY_BATCH])
def test_numpy_path_matches_the_torch_paths(dtype, layout, b):
    types, out, kw = layout
    layer = _layer(types, out, dtype, **kw)
    theta = _theta(layer, b, seed=b)
    tol = 1e-12 if dtype == F64 else 2e-5
    with torch.no_grad():
        fast = layer._numpy_contract(theta, True)
        assert fast is not None  # eligible: the numpy path ran
        value, jac = layer(theta), layer.jacobian(theta)
        v2, j2 = layer.forward_and_jacobian(theta)
        ref_v, ref_j = layer._contract_small(theta, True)  # the torch few-kernel path
        lit_v, lit_j = layer._contract_reference(theta, True)  # the literal contraction
    assert value.dtype == dtype and jac.dtype == dtype
    assert value.shape == (b, out) and jac.shape == (b, out, layer.n_joints)
    for got in (value, v2, fast[0]):
        torch.testing.assert_close(got, ref_v, rtol=tol, atol=tol)
        torch.testing.assert_close(got, lit_v, rtol=tol, atol=tol)
    for got in (jac, j2, fast[1]):
        torch.testing.assert_close(got, ref_j, rtol=tol, atol=tol)
        torch.testing.assert_close(got, lit_j, rtol=tol, atol=tol)


def test_numpy_path_float64_against_dense_features_and_jacrev():
    """An independent reference: the dense feature matrix and autograd's Jacobian."""
    layer = _layer("RPRRP", 12, F64, prismatic_limits=[(-0.2, 0.3), (0.0, 0.5)])
    theta = _theta(layer, 4, seed=9)
    with torch.no_grad():
        value, jac = layer.forward_and_jacobian(theta)
        dense = layer.features(theta) @ layer.control_net
    torch.testing.assert_close(value, dense, rtol=0, atol=1e-12)
    want = torch.func.vmap(torch.func.jacrev(lambda t: layer(t[None])[0]))(theta)
    torch.testing.assert_close(jac, want, rtol=0, atol=1e-11)


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_with_grad_the_torch_path_runs_and_gradients_work(dtype):
    layer = _layer("RRPR", 12, dtype, prismatic_limits=[(0.0, 0.4)])
    theta = _theta(layer, 2, seed=3)
    with torch.no_grad():
        ref_v, ref_j = layer.forward_and_jacobian(theta)
    # the control net requires grad (a parameter): a graph is recorded
    value, jac = layer.forward_and_jacobian(theta)
    assert value.grad_fn is not None and jac.grad_fn is not None
    assert layer._numpy_contract(theta, False) is None
    tol = 1e-12 if dtype == F64 else 2e-5
    torch.testing.assert_close(value.detach(), ref_v, rtol=tol, atol=tol)
    torch.testing.assert_close(jac.detach(), ref_j, rtol=tol, atol=tol)
    (value.sum() + jac.sum()).backward()
    assert layer.control_net.grad is not None and bool(torch.isfinite(layer.control_net.grad).all())
    # theta requiring grad (the control net frozen): d(sum f)/dθ is the Jacobian's column sum
    layer.control_net.requires_grad_(False)
    th = theta.clone().requires_grad_(True)
    layer(th).sum().backward()
    assert th.grad is not None
    torch.testing.assert_close(th.grad, ref_j.sum(1), rtol=tol, atol=tol)
    # nothing requires grad: the numpy path, even in grad mode
    assert layer._numpy_contract(theta, False) is not None


def test_torch_func_and_large_batches_take_the_torch_path():
    layer = _layer("RRRR", 3, F64)
    theta = _theta(layer, 2, seed=4)
    big = _theta(layer, SMALL_NUMPY_BATCH + 1, seed=5)
    with torch.no_grad():
        assert layer._numpy_contract(big, False) is None
        torch.testing.assert_close(layer(big), layer._contract_reference(big, False)[0])
        assert layer._numpy_contract(theta.T.contiguous()[None], False) is None  # 3-D
    # vmap / jacrev see wrapped tensors: the torch path (else .numpy() would fail)
    jac = torch.func.vmap(torch.func.jacrev(lambda t: layer(t[None])[0]))(theta)
    torch.testing.assert_close(jac, layer._contract_reference(theta, True)[1].detach())


def test_numpy_path_follows_in_place_updates_and_dtype_changes():
    layer = _layer("RRPRR", 12, F64, prismatic_limits=[(0.0, 1.0)])
    theta = _theta(layer, 2, seed=6)
    with torch.no_grad():
        v0, j0 = layer.forward_and_jacobian(theta)
        layer.control_net.mul_(2.0)  # in place: the view sees it, Gᵀ is rebuilt
        v1, j1 = layer.forward_and_jacobian(theta)
        torch.testing.assert_close(v1, 2.0 * v0)
        torch.testing.assert_close(j1, 2.0 * j0)
        layer.control_net.data.mul_(0.25)  # through .data: no version bump, still seen
        torch.testing.assert_close(layer.jacobian(theta), 0.5 * j0)
        layer.control_net.data.mul_(4.0)
        layer.control_net.data = layer.control_net.data * 0.5  # a new storage
        v2, j2 = layer.forward_and_jacobian(theta)
        torch.testing.assert_close(v2, v0)
        torch.testing.assert_close(j2, j0)
        state = {k: v * 3.0 for k, v in layer.state_dict().items() if k == "control_net"}
        layer.load_state_dict(state, strict=False)
        torch.testing.assert_close(layer.jacobian(theta), 3.0 * j0)
        layer.float()
        v3 = layer(theta.float())
        assert v3.dtype == torch.float32
        torch.testing.assert_close(v3, 3.0 * v0.float(), rtol=1e-5, atol=1e-5)
        layer.double()
        torch.testing.assert_close(layer(theta), 3.0 * v0)


def test_numpy_path_keeps_the_input_checks():
    layer = _layer("RPR", 3, F64, prismatic_limits=[(0.0, 0.5)])
    theta = _theta(layer, 2, seed=7)
    with torch.no_grad():
        bad = theta.clone()
        bad[1, 0] = math.nan
        with pytest.raises(ValueError, match="theta"):
            layer(bad)
        with pytest.raises(ValueError, match="theta"):
            layer.forward_and_jacobian(bad)
        far = theta.clone()
        far[0, 1] = 1e9
        with pytest.raises(ValueError, match="prismatic"):
            layer(far)
        layer.validate = False
        out = layer(bad)  # NaN in, NaN out, no error
        assert bool(torch.isnan(out[1]).all()) and bool(torch.isfinite(out[0]).all())


def test_so3_numpy_twins_match_the_torch_helpers():
    g = torch.Generator().manual_seed(0)
    axis = torch.nn.functional.normalize(torch.randn(300, 3, generator=g, dtype=F64), dim=-1)
    angle = torch.rand(300, 1, generator=g, dtype=F64) * math.pi
    angle[:20] = 1e-9 * torch.rand(20, 1, generator=g, dtype=F64)  # near 0
    angle[20:40] = math.pi - 1e-7 * torch.rand(20, 1, generator=g, dtype=F64)  # near π
    angle[40] = 0.0
    r = so3.exp(axis * angle)
    got = so3.log_fast_np(r.numpy())
    np.testing.assert_allclose(got, so3.log_fast(r).numpy(), rtol=0, atol=1e-12)
    # against roma's log (an independent implementation), up to the sign at π
    want = so3.log(r).numpy()
    assert np.abs(got[:20] - want[:20]).max() < 1e-12
    assert np.abs(np.linalg.norm(got, axis=-1) - np.linalg.norm(want, axis=-1)).max() < 1e-9
    got32 = so3.log_fast_np(r.float().numpy())  # float32 in, float32 out
    assert got32.dtype == np.float32
    np.testing.assert_allclose(got32, so3.log_fast(r.float()).numpy(), rtol=0, atol=2e-5)
    # one matrix at a time (the Python-float branch) against the batched numpy and torch ones
    for dt, tol in ((np.float64, 1e-12), (np.float32, 2e-6)):
        rr = r.numpy().astype(dt)
        one = np.concatenate([so3.log_fast_np(rr[i : i + 1]) for i in range(rr.shape[0])])
        assert one.dtype == dt
        np.testing.assert_allclose(one, so3.log_fast_np(rr), rtol=0, atol=tol)
        np.testing.assert_allclose(one, so3.log_fast(torch.from_numpy(rr)).numpy(), atol=tol)
    tiny = (axis[:5] * 1e-14).numpy()  # |v| below 1e-12: the one-branch scale, relative accuracy
    for k in (1, 5):
        got_t = so3.log_fast_np(so3.exp(torch.from_numpy(tiny[:k])).numpy())
        np.testing.assert_allclose(got_t, tiny[:k], rtol=1e-6, atol=0)
    bad = r[:1].numpy().copy()
    bad[0, 0, 1] = math.nan
    assert np.isnan(so3.log_fast_np(bad)).all()
    assert bool(torch.isnan(so3.log_fast(torch.from_numpy(bad))).all())
    m = r + 1e-3 * torch.randn(r.shape, generator=g, dtype=F64)
    for it in (1, 2, 3):
        np.testing.assert_allclose(
            so3.polar_newton_schulz_np(m.numpy(), it),
            so3.polar_newton_schulz(m, it).numpy(),
            rtol=0,
            atol=1e-14,
        )


# ---------------------------------------------------------------------------------------------
# the IK's numpy small-problem route
@pytest.fixture(scope="module")
def arm5():
    """Revolute with limits, one prismatic, one continuous joint."""
    return arm5_mixed()


@pytest.fixture(scope="module")
def models5(arm5):
    return {"pose": _learn(arm5, "pose"), "position": _learn(arm5, "position")}


def _torch_route(monkeypatch):
    monkeypatch.setattr(_small, "kinematics_for", lambda *a: None)


@pytest.mark.parametrize("outputs", ["pose", "position"])
@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_ik_numpy_route_matches_the_torch_loops(arm5, models5, outputs, dtype, monkeypatch):
    model = models5[outputs].to(dtype) if dtype == F64 else _copy_float(models5[outputs])
    fk = arm5.fk if outputs == "pose" else arm5.position
    q_true = _uniform(arm5, 4, 60)
    q_true[1, 1] = arm5.upper[1]  # a joint on its bound
    q_true[2, 3] = 3.0  # the continuous joint far from 0
    targets = fk(q_true).to(dtype)
    kw = dict(num_restarts=8, seed=5, stopping=Stopping(max_iterations=40))
    fast = DampedLeastSquaresIK(model, joint_limits=arm5, **kw)
    general = DampedLeastSquaresIK(model, joint_limits=arm5, batching=Batching(small_rows=0), **kw)
    assert _small.kinematics_for(model, 8) is not None
    res_np = [fast.solve(targets[k]) for k in range(4)]
    warm_np = [fast.solve(targets[k], (q_true[k] + 0.02).to(dtype)) for k in range(4)]
    with monkeypatch.context() as mp:
        _torch_route(mp)
        res_t = [fast.solve(targets[k]) for k in range(4)]
        warm_t = [fast.solve(targets[k], (q_true[k] + 0.02).to(dtype)) for k in range(4)]
    res_g = [general.solve(targets[k]) for k in range(4)]
    atol = 1e-7 if dtype == F64 else 2e-4  # round-off, amplified over the iterations
    lim = fast.limits
    for a, b, c in zip(res_np + warm_np, res_t + warm_t, res_g + [None] * 4, strict=True):
        for ref in (b, c):
            if ref is None:
                continue
            assert torch.equal(a.converged, ref.converged)
            if dtype == F64:
                assert torch.equal(a.converged_all, ref.converged_all)
                assert a.iterations == ref.iterations
            torch.testing.assert_close(a.q, ref.q, rtol=0, atol=atol)
            assert a.q.dtype == ref.q.dtype == dtype
            assert a.q_all.shape == ref.q_all.shape and a.err_rot_all.dtype == ref.err_rot_all.dtype
        assert int(lim.violations(a.q_all).sum()) == 0 and bool(torch.isfinite(a.q_all).all())
        assert bool(a.converged)
    for w in warm_np:  # a converged warm start is returned
        assert bool(w.converged_all[0]) and torch.equal(w.q, w.q_all[0])
    # deterministic per seed
    again = fast.solve(targets[0])
    assert torch.equal(again.q_all, res_np[0].q_all)


def _copy_float(model: KBMapLayer) -> KBMapLayer:
    import copy

    return copy.deepcopy(model).float()


def test_ik_numpy_route_unreachable_target_and_differentiable(arm5, models5):
    model = models5["pose"]
    solver = DampedLeastSquaresIK(model, joint_limits=arm5, num_restarts=4, seed=1,
                                  stopping=Stopping(max_iterations=20))  # fmt: skip
    far = torch.eye(4, dtype=F64)
    far[:3, 3] = torch.tensor([3.0, 0.0, 0.0], dtype=F64)  # out of reach
    res = solver.solve(far)
    assert not bool(res.converged_all.any()) and bool(torch.isfinite(res.q_all).all())
    assert int(solver.limits.violations(res.q_all).sum()) == 0
    # differentiable IK keeps its torch route and gives gradients
    q_true = _uniform(arm5, 1, 61)
    target = arm5.fk(q_true)[0].clone().requires_grad_(True)
    out = solver.solve(target, differentiable=True)
    assert bool(out.converged)
    out.q.sum().backward()
    assert target.grad is not None and bool(torch.isfinite(target.grad).all())


def test_ik_numpy_route_on_a_shipped_arm_float32():
    robot = load("paper_6r")
    model = _learn(robot, "pose").float()
    solver = DampedLeastSquaresIK(model, joint_limits=robot, num_restarts=8)
    q = _uniform(robot, 3, 62)
    for k in range(3):
        res = solver.solve(robot.fk(q[k : k + 1])[0].float())
        assert bool(res.converged)
        t = robot.fk(res.q[None].double())
        ep = torch.linalg.vector_norm(t[0, :3, 3] - robot.fk(q[k : k + 1])[0, :3, 3])
        assert float(ep) < 5e-3  # true chain, learned-model error on top of 1 mm


def test_ik_lean_route_restarts_seed_and_q0_checks(arm5, models5, monkeypatch):
    """The numpy route builds its own restart table (cached uniform draw, the seed bank's
    nearest configuration, q0 projected): the same table as initial_configs + the torch seed,
    and the same input errors."""
    model = models5["pose"]
    q_true = _uniform(arm5, 3, 63)
    targets = arm5.fk(q_true)
    for seeds in (0, 256):
        kw = dict(num_restarts=6, seed=9, batching=Batching(seeds=seeds),
                  stopping=Stopping(max_iterations=30))  # fmt: skip
        fast = DampedLeastSquaresIK(model, joint_limits=arm5, **kw)
        got = [fast.solve(targets[k]) for k in range(3)]
        warm = [fast.solve(targets[k], q_true[k] + 0.01) for k in range(3)]
        with monkeypatch.context() as mp:
            _torch_route(mp)
            ref = [fast.solve(targets[k]) for k in range(3)]
            warm_ref = [fast.solve(targets[k], q_true[k] + 0.01) for k in range(3)]
        lim = fast.limits
        for k in range(3):  # the restart tables, against initial_configs (+ the torch seed)
            task = fast.task(targets[k])
            for q0 in (None, q_true[k] + 0.01):
                want = initial_configs(lim, 1, 6, fast.seed, q0, task.batch)
                if q0 is None:
                    seed_restarts(fast, task, lim, want, seeds, fast.batching.seeded_restarts)
                prob = _numpy.NpProblem(model, model.numpy_kinematics(), task, lim)
                table = _numpy.restart_table(fast, task, lim, prob.project, q0)
                assert table.dtype == np.float64
                np.testing.assert_array_equal(table, want.numpy())
        for a, b in zip(got + warm, ref + warm_ref, strict=True):
            torch.testing.assert_close(a.q_all, b.q_all, rtol=0, atol=1e-7)
            assert torch.equal(a.converged_all, b.converged_all)
        for w in warm:
            assert bool(w.converged_all[0]) and torch.equal(w.q, w.q_all[0])
    # q0 given as a list, in another dtype, or out of the limits: the general conversion
    q0 = q_true[0] + 0.01
    base = fast.solve(targets[0], q0)
    for other in (q0.tolist(), q0.float()):
        res = fast.solve(targets[0], other)
        torch.testing.assert_close(res.q, base.q, rtol=0, atol=1e-6)
    far = q0.clone()
    far[0] = 10.0  # outside [-2.5, 2.5]: projected onto the bound, as initial_configs does
    res = fast.solve(targets[0], far)
    assert int(fast.limits.violations(res.q_all).sum()) == 0
    # bad q0: the same errors as the general path
    with pytest.raises(ValueError, match="q0"):
        fast.solve(targets[0], q0[:3])
    bad = q0.clone()
    bad[1] = math.nan
    with pytest.raises(ValueError, match="q0"):
        fast.solve(targets[0], bad)
    with pytest.raises(TypeError, match="q0"):
        fast.solve(targets[0], torch.zeros(5, dtype=torch.long))
    # bad targets: the one-pose check on floats defers to the full check for the message
    t_bad = targets[0].clone()
    t_bad[3, 3] = 2.0
    with pytest.raises(ValueError, match="bottom row"):
        fast.solve(t_bad)
    t_refl = targets[0].clone()
    t_refl[:3, 0] *= -1.0
    with pytest.raises(ValueError, match="det"):
        fast.solve(t_refl)
    t_nan = targets[0].clone()
    t_nan[0, 3] = math.nan
    with pytest.raises(ValueError, match="targets"):
        fast.solve(t_nan)
    with pytest.raises(ValueError, match="targets"):  # a batch: the torch check
        fast.solve(torch.stack([targets[0], t_nan]))


@pytest.mark.parametrize("dt", [np.float32, np.float64])
def test_small_route_solve_flags_a_singular_row_alone(dt):
    g = np.random.default_rng(0)
    a = g.standard_normal((4, 7, 7)).astype(dt)
    h = a @ a.swapaxes(-1, -2) + 7.0 * np.eye(7, dtype=dt)
    h[2] = 0.0  # singular: LAPACK's info > 0
    rhs = g.standard_normal((4, 7)).astype(dt)
    with np.errstate(all="ignore"):
        sol = solve_nan(h, rhs)
        one = solve_nan(h[2], rhs[2])
    bad = ~np.isfinite(sol).all(axis=-1)
    assert bad.tolist() == [False, False, True, False] and sol.dtype == dt
    assert np.isnan(one).all()
    for i in (0, 1, 3):
        np.testing.assert_allclose(sol[i], np.linalg.solve(h[i], rhs[i]), rtol=1e-4)


def test_ik_lean_restart_table_for_a_batch_of_targets(arm5, models5, monkeypatch):
    """Several targets with one restart each (the seed's distance product then goes through
    torch's GEMM): the same table as initial_configs + seed_restarts."""
    model = models5["pose"]
    solver = DampedLeastSquaresIK(model, joint_limits=arm5, num_restarts=1, seed=4)
    targets = arm5.fk(_uniform(arm5, 8, 64))
    task = solver.task(targets)
    lim = solver.limits
    want = initial_configs(lim, 8, 1, solver.seed, None, task.batch)
    seed_restarts(solver, task, lim, want, solver.batching.seeds, solver.batching.seeded_restarts)
    prob = _numpy.NpProblem(model, model.numpy_kinematics(), task, lim)
    table = _numpy.restart_table(solver, task, lim, prob.project, None)
    np.testing.assert_array_equal(table, want.numpy())
    res = solver.solve(targets)
    with monkeypatch.context() as mp:
        _torch_route(mp)
        ref = solver.solve(targets)
    assert res.q.shape == (8, arm5.n_joints) and torch.equal(res.converged, ref.converged)
    torch.testing.assert_close(res.q, ref.q, rtol=0, atol=1e-7)


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
@pytest.mark.parametrize(
    "layout", LAYOUTS[:3], ids=lambda x: f"{x[0]}-{x[1]}" if isinstance(x, tuple) else ""
)
def test_numpy_kinematics_is_the_model_to_rounding(dtype, layout):
    """``KBMapLayer.numpy_kinematics()`` (the ``NumpyKinematics`` capability): the protocol,
    and outputs equal to ``forward_and_jacobian`` (the torch path) to rounding."""
    types, out, kw = layout
    layer = _layer(types, out, dtype, **kw)
    kin = layer.numpy_kinematics()
    assert isinstance(kin, NumpyKinematics)
    assert kin.dtype == np.dtype(str(dtype).replace("torch.", ""))
    assert (kin.n_joints, kin.out_features) == (layer.n_joints, out)
    theta = _theta(layer, 3, seed=7)
    tol = 1e-12 if dtype == F64 else 2e-5
    with torch.no_grad():
        ref_v, ref_j = layer._contract_small(theta, True)  # the torch few-kernel path
    th = theta.numpy()
    assert kin.valid(th)
    f, jac = kin.evaluate(th, True)
    f0, none = kin.evaluate(th, False)
    assert none is None
    np.testing.assert_allclose(f, ref_v.numpy(), rtol=tol, atol=tol)
    np.testing.assert_allclose(f0, ref_v.numpy(), rtol=tol, atol=tol)
    np.testing.assert_allclose(jac, ref_j.numpy(), rtol=tol, atol=tol)
    f1, jt1 = kin.evaluate_one(th[1])
    np.testing.assert_allclose(f1, ref_v[1].numpy(), rtol=tol, atol=tol)
    np.testing.assert_allclose(jt1, ref_j[1].numpy().T, rtol=tol, atol=tol)
    assert not kin.valid(np.full((1, layer.n_joints), np.nan, dtype=kin.dtype))
    with torch.no_grad():  # a write to the parameter is seen by the snapshot (a view)
        layer.control_net.mul_(2.0)
    np.testing.assert_allclose(kin.evaluate(th, False)[0], 2.0 * f0, rtol=tol, atol=tol)


def test_numpy_route_is_chosen_by_capability(arm5, models5):
    """Any model offering ``numpy_kinematics()`` takes the numpy route, whatever its class; a
    KBMapLayer subclass overriding its evaluation offers none (the torch route)."""
    layer = models5["position"]

    class Wrapped:  # not a KBMapLayer: the IK protocol and the capability
        n_joints, out_features, dtype = layer.n_joints, 3, layer.dtype
        joint_types = layer.joint_types

        def forward(self, theta):
            return layer(theta)

        def forward_and_jacobian(self, theta):
            return layer.forward_and_jacobian(theta)

        def numpy_kinematics(self):
            return layer.numpy_kinematics()

    class Override(KBMapLayer):
        def forward_and_jacobian(self, theta):
            return super().forward_and_jacobian(theta)

    other = Override("RRR", 3, dtype=F64)
    assert other.numpy_kinematics() is None and layer.numpy_kinematics() is not None
    assert _small.kinematics_for(Wrapped(), 8) is not None
    target = arm5.position(_uniform(arm5, 1, 65))[0]
    kw = dict(joint_limits=arm5, num_restarts=4, seed=2)
    a = DampedLeastSquaresIK(Wrapped(), **kw).solve(target)
    b = DampedLeastSquaresIK(layer, **kw).solve(target)
    assert torch.equal(a.q_all, b.q_all) and bool(a.converged)
