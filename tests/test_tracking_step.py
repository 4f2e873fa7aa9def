"""Issue 14, the warm-started tracking step (the one-row route of ``kbmap_torch.ik``).

Every fast piece against its slow reference:

* ``SmallEvaluator.evaluate_one`` against ``evaluate`` (and through it the torch paths);
* ``so3.polar_newton_schulz_one`` against ``so3.polar_newton_schulz``;
* the one-row residual (``NpProblem.terms_one``, Python floats) against the batched numpy
  residual and ``pose_step_terms`` (float64, pose and position);
* the one-target finish without re-evaluation (``_finish_warm``: the loop's last value for
  the warm start, the memo for the restarts that never ran) against the full finish over
  every restart, field by field;
* the memo: a tracking path solved with it equals the same path solved with the memo
  disabled, bitwise, every field; a write to the control net (also through ``.data``) is
  seen at the next call;
* the lazy one-target ``Task`` against the batch ``Task``, and its input checks.
"""

from __future__ import annotations

import copy
import math

import numpy as np
import pytest
import torch
from learned import arm5_mixed
from learned import learn_exact as _learn
from learned import uniform as _uniform

from kbmap_torch import KBMapLayer, so3
from kbmap_torch.ik import Batching, DampedLeastSquaresIK, Stopping, _numpy, _small
from kbmap_torch.ik._common import Task, pose_step_terms
from kbmap_torch.robots import dh_urdf, load_urdf

F64 = torch.float64


@pytest.fixture(scope="module")
def arm5():
    """Revolute with limits, one prismatic, one continuous joint."""
    return arm5_mixed()


@pytest.fixture(scope="module")
def arm6():
    urdf = dh_urdf(
        a=[0.0, 0.4, 0.05, 0.0, 0.0, 0.0],
        d=[0.3, 0.0, 0.0, 0.35, 0.0, 0.08],
        alpha=[math.pi / 2, 0.0, math.pi / 2, -math.pi / 2, math.pi / 2, 0.0],
        joint_types="RRRRRR",
        lower=[-2.8, -1.9, -2.5, -2.8, -2.0, -2.8],
        upper=[2.8, 1.9, 2.5, 2.8, 2.0, 2.8],
    )
    return load_urdf(urdf, "tool0")


@pytest.fixture(scope="module")
def models(arm5, arm6):
    return {
        "arm5-pose": (arm5, _learn(arm5, "pose")),
        "arm5-position": (arm5, _learn(arm5, "position")),
        "arm6-pose": (arm6, _learn(arm6, "pose")),
    }


def _path(robot, steps: int, seed: int, step: float = 0.01) -> torch.Tensor:
    """A joint path inside the limits moving ``step`` rad per joint per step."""
    q = _uniform(robot, 1, seed)[0]
    lo, hi = robot.lower.double(), robot.upper.double()
    mid = torch.where(torch.isfinite(lo + hi), 0.5 * (lo + hi), torch.zeros_like(lo))
    q = mid + 0.5 * (q - mid)
    g = torch.Generator().manual_seed(seed)
    direction = torch.where(torch.rand(robot.n_joints, generator=g, dtype=F64) < 0.5, -1.0, 1.0)
    return torch.stack([q + k * step * direction for k in range(steps)])


def _assert_same_result(a, b, exact: bool = True, atol: float = 0.0) -> None:
    """Every IKResult field: bitwise (``exact``) or to ``atol`` (the float ones)."""
    assert a.iterations == b.iterations
    assert a.linear_solve_failures == b.linear_solve_failures
    for name in ("converged", "converged_all"):
        assert torch.equal(getattr(a, name), getattr(b, name)), name
    for name in ("q", "q_all", "err_pos", "err_rot", "err_pos_all", "err_rot_all"):
        x, y = getattr(a, name), getattr(b, name)
        assert x.shape == y.shape and x.dtype == y.dtype, name
        if exact:
            assert torch.equal(x, y), name
        else:
            torch.testing.assert_close(x, y, rtol=0, atol=atol, msg=name)


# ---------------------------------------------------------------------------------------------
# the pieces
@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
@pytest.mark.parametrize(
    "types,out,kw",
    [
        ("RRRRRRR", 12, {}),
        ("RPRRP", 12, {"prismatic_limits": [(-0.2, 0.3), (0.0, 0.5)]}),
        ("PRR", 3, {"prismatic": "quadratic", "prismatic_limits": [(0.1, 0.4)]}),
        ("R", 3, {}),
    ],
)
def test_evaluate_one_matches_evaluate(dtype, types, out, kw):
    layer = KBMapLayer(types, out, dtype=F64, **kw)
    with torch.no_grad():
        g = torch.Generator().manual_seed(len(types) + out)
        layer.control_net.copy_(torch.randn(layer.control_net.shape, generator=g, dtype=F64))
    layer = layer.to(dtype)
    ev = layer._numpy_evaluator()
    gen = torch.Generator().manual_seed(3)
    tol = 1e-13 if dtype == F64 else 3e-6
    for _ in range(3):
        th = (2.0 * torch.rand(len(types), generator=gen, dtype=F64) - 1.0).to(dtype).numpy()
        for k in layer._pri:  # inside the prismatic range
            lo, hi = layer.prismatic_limits[layer._pri.index(k)]
            th[k] = lo + (hi - lo) * 0.3
        f1, jt = ev.evaluate_one(th, ev.g_array(layer.control_net))
        f, jac = ev.evaluate(th[None], layer.control_net, True)
        assert f1.shape == (out,) and jt.shape == (len(types), out) and f1.dtype == th.dtype
        np.testing.assert_allclose(f1, f[0], rtol=0, atol=tol)
        np.testing.assert_allclose(jt, jac[0].T, rtol=0, atol=tol)
        with torch.no_grad():  # and the torch reference
            v_t, j_t = layer._contract_reference(torch.from_numpy(th[None]), True)
        np.testing.assert_allclose(f1, v_t[0].numpy(), rtol=0, atol=10 * tol)
        np.testing.assert_allclose(jt, j_t[0].numpy().T, rtol=0, atol=10 * tol)


def test_polar_newton_schulz_one_matches_the_torch_helper():
    g = torch.Generator().manual_seed(0)
    r = so3.exp(torch.randn(20, 3, generator=g, dtype=F64))
    m = r + 1e-3 * torch.randn(r.shape, generator=g, dtype=F64)
    for it in (1, 2, 3):
        want = so3.polar_newton_schulz(m, it).reshape(-1, 9)
        got = torch.tensor([so3.polar_newton_schulz_one(v, it) for v in m.reshape(-1, 9).tolist()])
        torch.testing.assert_close(got, want.to(got.dtype), rtol=0, atol=1e-15)


@pytest.mark.parametrize("name", ["arm5-pose", "arm5-position", "arm6-pose"])
def test_one_row_residual_matches_the_batched_one(models, name):
    """``terms_one`` (Python floats, the angular Jacobian as ``Jᵀ K``) against the batched
    numpy residual and torch's ``pose_step_terms``, float64."""
    robot, model = models[name]
    solver = DampedLeastSquaresIK(model, joint_limits=robot)
    lim = solver.limits
    q_true = _uniform(robot, 3, 5)
    fk = robot.fk if name.endswith("pose") else robot.position
    for k in range(3):
        task = solver.task(fk(q_true[k : k + 1])[0])
        assert task.one is not None
        prob = _numpy.NpProblem(model, model.numpy_kinematics(), task, lim)
        q = (q_true[k] + 0.05).numpy()
        e, je, ep, er, cost, f, jt = prob.terms_one(q)
        e_b, je_b, ep_b, er_b, cost_b = prob.terms_rows(q[None], prob.y, prob.rot)
        np.testing.assert_allclose(e, e_b[0], rtol=0, atol=1e-13)
        np.testing.assert_allclose(je, je_b[0].T, rtol=0, atol=1e-12)
        assert ep == pytest.approx(float(ep_b[0]), abs=1e-14)
        assert er == pytest.approx(float(er_b[0]), abs=1e-13)
        assert cost == pytest.approx(float(cost_b[0]), rel=1e-12, abs=1e-16)
        with torch.no_grad():
            f_t, j_t = model.forward_and_jacobian(torch.from_numpy(q[None]))
            e_t, je_t, ep_t, er_t = pose_step_terms(f_t, j_t, task.y, task.rot)
        np.testing.assert_allclose(f, f_t[0].numpy(), rtol=0, atol=1e-13)
        np.testing.assert_allclose(jt, j_t[0].numpy().T, rtol=0, atol=1e-12)
        np.testing.assert_allclose(e, e_t[0].numpy(), rtol=0, atol=1e-12)
        np.testing.assert_allclose(je, je_t[0].numpy().T, rtol=0, atol=1e-12)


def test_one_row_exact_output_matches_the_batched_one_and_falls_back_to_the_svd(models):
    robot, model = models["arm6-pose"]
    solver = DampedLeastSquaresIK(model, joint_limits=robot)
    task = solver.task(robot.fk(_uniform(robot, 1, 6))[0])
    prob = _numpy.NpProblem(model, model.numpy_kinematics(), task, solver.limits)
    f, _ = prob.kin.evaluate(_uniform(robot, 4, 7).numpy(), False)
    far = f[0].copy()
    far[3:12] = (2.0 * np.arange(9.0)).reshape(3, 3).T.reshape(9) + 0.5  # far from a rotation
    refl = f[1].copy()
    refl[3:6] *= -1.0  # a reflection: det < 0
    rows = np.stack([f[2], f[3], far, refl])
    want = _numpy.exact_outputs(prob, rows)
    for i in range(4):
        got = np.array(_numpy._exact_output_one(prob, rows[i]))
        np.testing.assert_allclose(got, want[i], rtol=0, atol=1e-12)
        r = got[3:12].reshape(3, 3)
        np.testing.assert_allclose(r.T @ r, np.eye(3), atol=1e-12)
        assert np.linalg.det(r) > 0
    # the SVD rows are the nearest rotations
    for i in (2, 3):
        want_r = so3.project(torch.from_numpy(rows[i, 3:12].reshape(1, 3, 3).copy()))
        np.testing.assert_allclose(want[i, 3:12], want_r.reshape(9).numpy(), atol=1e-12)


# ---------------------------------------------------------------------------------------------
# the tracking step end to end
def _track(solver, fk, path, q0, memo: bool, monkeypatch):
    results = []
    with monkeypatch.context() as mp:
        if not memo:
            mp.setattr(_small, "_memo", lambda prob: None)
        q = q0
        for q_k in path:
            res = solver.solve(fk(q_k[None])[0].to(solver.dtype), q)
            results.append(res)
            q = res.q
    return results


@pytest.mark.parametrize("name", ["arm5-pose", "arm5-position", "arm6-pose"])
@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_tracking_with_the_memo_equals_tracking_without(models, name, dtype, monkeypatch):
    robot, model = models[name]
    model = model if dtype == F64 else copy.deepcopy(model).float()
    fk = robot.fk if name.endswith("pose") else robot.position
    solver = DampedLeastSquaresIK(model, joint_limits=robot, num_restarts=6, seed=3)
    path = _path(robot, 12, seed=8)
    q0 = path[0].to(dtype)
    _numpy._MEMO.clear()
    ev = model._numpy_evaluator()
    counts, runs = [], []
    for memo in (True, False):  # the model's evaluations: the memo saves one per step
        with monkeypatch.context() as mp:
            calls = [0]
            orig = ev.evaluate_one

            def counted(*a, orig=orig, calls=calls, **k):
                calls[0] += 1
                return orig(*a, **k)

            mp.setattr(ev, "evaluate_one", counted)
            out = _track(solver, fk, path, q0, memo, monkeypatch)
        counts.append(calls[0])
        runs.append(out)
    fast, slow = runs
    assert counts[0] <= counts[1] - 10
    warm = 0
    for a, b in zip(fast, slow, strict=True):
        _assert_same_result(a, b)  # bitwise: the same computation on the same inputs
        warm += int(bool(a.converged_all[0]))
        assert int(solver.limits.violations(a.q_all).sum()) == 0
        assert bool(torch.isfinite(a.q_all).all())
    assert warm >= 10  # the warm start converged (the memo's path) on most steps
    for a in fast:
        if bool(a.converged_all[0]):  # a converged warm start is returned
            assert torch.equal(a.q, a.q_all[0])


@pytest.mark.parametrize("name", ["arm5-pose", "arm6-pose", "arm5-position"])
def test_converged_warm_start_finish_equals_the_full_finish(models, name, monkeypatch):
    """The finish after a converged warm start (no evaluation: the loop's value, the memo)
    against the finish that evaluates every restart, field by field; and the whole call
    against the torch small loop and the general loop."""
    robot, model = models[name]
    fk = robot.fk if name.endswith("pose") else robot.position
    kw = dict(num_restarts=5, seed=2, stopping=Stopping(max_iterations=40))
    solver = DampedLeastSquaresIK(model, joint_limits=robot, **kw)
    general = DampedLeastSquaresIK(model, joint_limits=robot, batching=Batching(small_rows=0), **kw)
    q_true = _uniform(robot, 4, 9)
    warm_calls = []
    orig = _small._finish_warm

    def spy(*a):
        warm_calls.append(1)
        return orig(*a)

    for k in range(4):
        target = fk(q_true[k : k + 1])[0]
        for _rep in range(2):  # the second call: the never-ran rows from the memo
            warm_calls.clear()
            with monkeypatch.context() as mp:
                mp.setattr(_small, "_finish_warm", spy)
                res = solver.solve(target, q_true[k] + 0.01)
            with monkeypatch.context() as mp:  # the finish that evaluates every restart
                mp.setattr(_small, "_finish_warm", lambda *a: None)
                full = solver.solve(target, q_true[k] + 0.01)
            assert bool(res.converged_all[0]) and len(warm_calls) == 1
            _assert_same_result(res, full, exact=False, atol=1e-12)
            assert torch.equal(res.q, res.q_all[0]) and torch.equal(res.q_all, full.q_all)
        with monkeypatch.context() as mp:  # the torch small loop
            mp.setattr(_small, "kinematics_for", lambda *a: None)
            ref_t = solver.solve(target, q_true[k] + 0.01)
        _assert_same_result(res, ref_t, exact=False, atol=1e-9)
        ref_g = general.solve(target, q_true[k] + 0.01)
        assert torch.equal(res.converged, ref_g.converged)
        torch.testing.assert_close(res.q, ref_g.q, rtol=0, atol=1e-8)


def test_the_memo_sees_every_write_to_the_model(models):
    robot, model = models["arm6-pose"]
    model = copy.deepcopy(model)
    solver = DampedLeastSquaresIK(model, joint_limits=robot, num_restarts=4)
    path = _path(robot, 3, seed=11)
    targets = robot.fk(path)
    _numpy._MEMO.clear()
    first = solver.solve(targets[1], path[0])
    again = solver.solve(targets[1], first.q)  # memo hit: q0 is the last result
    with torch.no_grad():
        model.control_net.data[0, :3] += 0.05  # through .data: no version bump
    changed = solver.solve(targets[1], first.q)
    _numpy._MEMO.clear()
    fresh = solver.solve(targets[1], first.q)  # no memo at all
    _assert_same_result(changed, fresh)
    assert not torch.equal(changed.err_pos_all, again.err_pos_all)
    with torch.no_grad():  # and a write in place through the parameter
        model.control_net.mul_(1.0 + 1e-9)
    changed2 = solver.solve(targets[2], fresh.q)
    _numpy._MEMO.clear()
    _assert_same_result(changed2, solver.solve(targets[2], fresh.q))


# ---------------------------------------------------------------------------------------------
# the lazy one-target Task
def test_one_target_task_equals_the_batch_task_and_keeps_the_checks(arm6):
    t = arm6.fk(_uniform(arm6, 2, 12))
    for target, out in ((t[0], 12), (t[0, :3, 3], 3)):
        one = Task(target, out, position_weight=1.0, orientation_weight=0.5, dtype=F64,
                   device=torch.device("cpu"))  # fmt: skip
        batch = Task(target[None], out, position_weight=1.0, orientation_weight=0.5,
                     dtype=F64, device=torch.device("cpu"))  # fmt: skip
        assert one.one is not None and batch.one is None
        assert one.n == 1 and one.batch == () and one.k == batch.k and one.pose == batch.pose
        torch.testing.assert_close(one.y, batch.y, rtol=0, atol=0)
        if out == 12:
            torch.testing.assert_close(one.rot, batch.rot, rtol=0, atol=0)
            assert one.one[1] == batch.rot.reshape(9).tolist()
        else:
            assert one.rot is None and one.one[1] is None
        assert one.one[0] == batch.y[0].tolist()
    with pytest.raises(ValueError, match="targets"):
        Task(torch.tensor([0.0, math.nan, 1.0], dtype=F64), 3, position_weight=1.0,
             orientation_weight=1.0, dtype=F64, device=torch.device("cpu"))  # fmt: skip
    bad = t[0].clone()
    bad[0, 0] = math.inf
    with pytest.raises(ValueError, match="targets"):
        Task(bad, 12, position_weight=1.0, orientation_weight=1.0, dtype=F64,
             device=torch.device("cpu"))  # fmt: skip
    with pytest.raises(ValueError, match="orientation_weight"):
        Task(t[0], 12, position_weight=1.0, orientation_weight=0.0, dtype=F64,
             device=torch.device("cpu"))  # fmt: skip
    with pytest.raises(ValueError, match="12 outputs"):
        Task(t[0], 3, position_weight=1.0, orientation_weight=1.0, dtype=F64,
             device=torch.device("cpu"))  # fmt: skip
    # a target with a graph keeps the torch route (no floats taken)
    g = t[0].clone().requires_grad_(True)
    task = Task(g, 12, position_weight=1.0, orientation_weight=1.0, dtype=F64,
                device=torch.device("cpu"), keep_graph=True)  # fmt: skip
    assert task.one is None and task.y.requires_grad
