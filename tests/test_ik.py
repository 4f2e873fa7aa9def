"""IK solvers on learned models (kbmap_torch.ik): checked on the TRUE chain (pytorch-kinematics)."""

from __future__ import annotations

import copy
import dataclasses
import functools
import math

import numerics
import pytest
import torch
from learned import fast_and_general as _both
from learned import learn_exact as _learn
from learned import uniform as _uniform

from kbmap_torch import KBMapLayer, so3
from kbmap_torch.ik import (
    Batching,
    ChainModel,
    DampedLeastSquaresIK,
    Damping,
    GradientIK,
    IKModel,
    IKResult,
    JointLimits,
    Stopping,
    differentiable_ik,
    geodesic_angle,
)
from kbmap_torch.ik._common import initial_configs, pose_step_terms
from kbmap_torch.ik._seeds import seed_restarts
from kbmap_torch.robots import dh_urdf, load, load_urdf
from kbmap_torch.so3 import log_fast

F64 = torch.float64


def _true_errors(robot, q, target):
    t = robot.fk(q)
    ep = torch.linalg.vector_norm(t[:, :3, 3] - target[:, :3, 3], dim=-1)
    return ep, geodesic_angle(t[:, :3, :3], target[:, :3, :3])


# The robots and models below are built once per process (functools.cache), not once per pytest
# session: scripts/mutation.py runs each mutant's tests in a process forked from one that has
# already run them, so a module fixture would be fitted again for every mutant (~1.2 s for
# pose6). Sound there because they are built by robots / layer / fit code only, which the
# "ik" mutation group does not mutate (the "pose" group selects three tests of this file that
# use none of them); in a normal run nothing changes (the module is imported once).
@functools.cache
def _arm6():
    return load("paper_6r")


@functools.cache
def _pose6():
    return _learn(_arm6(), "pose")


@functools.cache
def _arm4():
    """A 4-DoF spatial arm: revolute joints with tight limits and one continuous joint."""
    urdf = dh_urdf(
        a=[0.3, 0.25, 0.2, 0.1],
        d=[0.1, 0.0, 0.0, 0.05],
        alpha=[math.pi / 2, 0.0, math.pi / 2, 0.0],
        joint_types="RCRR",
        lower=[-2.0, None, -2.5, -1.5],
        upper=[2.0, None, 0.5, 1.5],
    )
    return load_urdf(urdf, "tool0")


@functools.cache
def _pos4():
    return _learn(_arm4(), "position")


@pytest.fixture(scope="module")
def arm6():
    return _arm6()


@pytest.fixture(scope="module")
def pose6(arm6):
    return _pose6()


@pytest.fixture(scope="module")
def arm4():
    return _arm4()


@pytest.fixture(scope="module")
def pos4(arm4):
    return _pos4()


# ---------------------------------------------------------------------------------------------
# the model adapter and the residual fast paths
@pytest.mark.parametrize("outputs", ["position", "pose"])
def test_chain_model_reproduces_pk_jacobian_and_finite_differences(arm6, outputs):
    cm = ChainModel(arm6, outputs)
    q = _uniform(arm6, 5, 1)
    f, jac = cm.forward_and_jacobian(q)
    # value: the robot's own FK
    want = arm6.position(q) if outputs == "position" else arm6.pose_features(q)
    # the same chain product (6 joints, a few 4 x 4 products each) in another order, on values
    # of the arm's reach
    reach = 1.0 + float(arm6.position(q).norm(dim=-1).max())
    tol = numerics.roundoff(reach, ops=6 * 4 * 4)
    torch.testing.assert_close(f, want, rtol=0, atol=tol)
    # position rows are pk's linear-velocity rows
    torch.testing.assert_close(jac[:, :3], arm6.chain.jacobian(q)[:, :3], rtol=0, atol=tol)
    # all rows against central differences of forward (an independent reference)
    h = 1e-6
    fd = torch.stack(
        [
            (cm.forward(q + h * e) - cm.forward(q - h * e)) / (2 * h)
            for e in torch.eye(6, dtype=F64)
        ],
        dim=-1,
    )
    # central differences: truncation h^2 |f'''| / 6 (the third derivative of a chain of unit
    # rotations is bounded by the reach) plus rounding ~ u |f| / h
    fd_tol = numerics.MARGIN * (h**2 * reach / 6 + numerics.unit_roundoff() * reach / h)
    torch.testing.assert_close(jac, fd, rtol=0, atol=fd_tol)
    assert cm.n_joints == 6 and cm.out_features == (3 if outputs == "position" else 12)
    assert isinstance(cm, IKModel) and isinstance(KBMapLayer("RR", 3), IKModel)
    assert cm.jacobian(q[0]).shape == (cm.out_features, 6)  # leading batch dims


def test_pose_step_terms_omega_is_the_geometric_jacobian(arm6):
    """The angular-velocity rows extracted from a 12-feature Jacobian equal pk's ω rows."""
    cm = ChainModel(arm6, "pose")
    q = _uniform(arm6, 7, 2)
    f, jac = cm.forward_and_jacobian(q)
    rot_t = arm6.fk(_uniform(arm6, 7, 3))[:, :3, :3]
    y = torch.cat([f[:, :3] + 0.1, rot_t.reshape(-1, 9)], dim=-1)
    e, j_e, ep, er = pose_step_terms(f, jac, y, rot_t)
    # omega from the rotation blocks' derivatives (3 x 3 products) vs pk's chain: round-off of
    # a few 4 x 4 products per joint on values of the reach
    reach = 1.0 + float(f[:, :3].norm(dim=-1).max())
    tol = numerics.roundoff(reach, ops=6 * 4 * 4 + 27)
    torch.testing.assert_close(j_e, arm6.chain.jacobian(q), rtol=0, atol=tol)
    torch.testing.assert_close(ep, torch.full((7,), 0.1 * math.sqrt(3), dtype=F64))
    torch.testing.assert_close(
        er, geodesic_angle(rot_t, f[:, 3:].reshape(-1, 3, 3)), atol=1e-9, rtol=0
    )


def test_log_fast_inverts_matrix_exp_near_zero_and_pi():
    g = torch.Generator().manual_seed(4)
    axis = torch.nn.functional.normalize(torch.randn(6, 3, generator=g, dtype=F64), dim=-1)
    angles = torch.tensor([0.0, 1e-9, 0.3, 2.0, math.pi - 1e-7, math.pi - 1e-3], dtype=F64)
    w = axis * angles[:, None]
    skew = torch.zeros(6, 3, 3, dtype=F64)
    skew[:, 0, 1], skew[:, 0, 2], skew[:, 1, 2] = -w[:, 2], w[:, 1], -w[:, 0]
    r = torch.linalg.matrix_exp(skew - skew.mT)
    torch.testing.assert_close(log_fast(r), w, rtol=0, atol=1e-7)


def test_exact_rotation_error_matches_svd_projection():
    """Reported errors: Newton-Schulz polar factor where it converged, SVD elsewhere."""
    from kbmap_torch.ik._common import Task
    from kbmap_torch.pose import project_to_so3

    g = torch.Generator().manual_seed(5)
    rot_t = torch.linalg.matrix_exp(
        (lambda a: a - a.mT)(torch.randn(6, 3, 3, generator=g, dtype=F64))
    )
    task = Task(
        torch.cat([torch.cat([rot_t, torch.zeros(6, 3, 1, dtype=F64)], -1),
                   torch.tensor([0, 0, 0, 1.0], dtype=F64).expand(6, 1, 4)], 1),
        12, position_weight=1.0, orientation_weight=1.0, dtype=F64, device=torch.device("cpu"),
    )  # fmt: skip
    blocks = torch.linalg.matrix_exp(
        (lambda a: a - a.mT)(torch.randn(6, 3, 3, generator=g, dtype=F64))
    )
    blocks[:3] += 1e-6 * torch.randn(3, 3, 3, generator=g, dtype=F64)  # a fitted model's
    blocks[3:] += 0.8 * torch.randn(3, 3, 3, generator=g, dtype=F64)  # far from SO(3)
    f = torch.cat([torch.zeros(6, 3, dtype=F64), blocks.reshape(6, 9)], -1)
    _, er = task.errors(f, None, exact=True)
    want = geodesic_angle(project_to_so3(blocks), rot_t)
    torch.testing.assert_close(er, want, rtol=0, atol=1e-10)


def test_joint_limits_wrap_continuous_and_clamp_others(arm4):
    lim = JointLimits(arm4, 4)
    assert lim.wrap.tolist() == [False, True, False, False]
    q = torch.tensor([[5.0, 7.0, -9.0, 0.0], [-5.0, -7.0, 9.0, 1.0]], dtype=F64)
    p = lim.project(q)
    torch.testing.assert_close(p[:, [0, 2]], torch.tensor([[2.0, -2.5], [-2.0, 0.5]], dtype=F64))
    torch.testing.assert_close(torch.cos(p[:, 1]), torch.cos(q[:, 1]))  # same angle, wrapped
    assert bool(((p[:, 1] >= -math.pi) & (p[:, 1] < math.pi)).all())
    # a (d, 2) tensor and infinite limits work too; a revolute joint spanning 2π wraps
    lim2 = JointLimits(torch.tensor([[-math.inf, math.inf], [-math.pi, math.pi]]), 2)
    assert lim2.wrap.tolist() == [True, True]
    assert bool(torch.isfinite(lim2.sample((3,), torch.Generator().manual_seed(0))).all())


# ---------------------------------------------------------------------------------------------
# damped least squares
def test_dls_pose_on_learned_model_solves_the_true_chain(arm6, pose6):
    target = arm6.fk(_uniform(arm6, 40, 10))
    res = DampedLeastSquaresIK(pose6, joint_limits=arm6).solve(target)
    assert isinstance(res, IKResult)
    assert res.success_rate >= 0.95
    ep, er = _true_errors(arm6, res.q, target)
    c = res.converged
    # the learned model is exact to ~1e-9 m, so a solution on it is one on the robot
    assert bool((ep[c] <= 1e-3 + 1e-6).all()) and bool((er[c] <= 1e-2 + 1e-6).all())
    torch.testing.assert_close(res.err_pos[c], ep[c], rtol=0, atol=1e-6)
    torch.testing.assert_close(res.err_rot[c], er[c], rtol=0, atol=1e-6)
    assert res.linear_solve_failures == 0


def test_dls_position_only_with_a_pose_model(arm6, pose6):
    target = arm6.position(_uniform(arm6, 30, 11))
    res = DampedLeastSquaresIK(pose6, joint_limits=arm6).solve(target)
    assert res.success_rate == 1.0
    assert bool((res.err_rot == 0).all())  # documented: no orientation to compare with
    ep = torch.linalg.vector_norm(arm6.position(res.q) - target, dim=-1)
    assert float(ep.max()) <= 1e-3 + 1e-6


def test_dls_on_the_true_chain_adapter(arm6):
    target = arm6.fk(_uniform(arm6, 20, 12))
    cm = ChainModel(arm6, "pose")
    res = DampedLeastSquaresIK(cm, joint_limits=cm).solve(target)
    assert res.success_rate >= 0.95
    ep, er = _true_errors(arm6, res.q, target)
    torch.testing.assert_close(res.err_pos, ep, rtol=0, atol=1e-12)
    torch.testing.assert_close(res.err_rot, er, rtol=0, atol=1e-9)


def test_unreachable_targets_do_not_converge_and_stay_finite_in_limits(arm4, pos4):
    solver = DampedLeastSquaresIK(
        pos4, joint_limits=arm4, num_restarts=3, stopping=Stopping(max_iterations=30)
    )
    target = torch.tensor([[3.0, 0.0, 0.0], [0.0, -2.0, 5.0]], dtype=F64)  # reach is < 1 m
    res = solver.solve(target)
    assert not bool(res.converged.any())
    assert not bool(res.converged_all.any())
    assert bool(torch.isfinite(res.q_all).all())
    assert int(solver.limits.violations(res.q_all).sum()) == 0
    assert bool((res.err_pos > 1.0).all())


def test_limits_respected_with_a_continuous_joint(arm4, pos4):
    target = arm4.position(_uniform(arm4, 60, 13))
    solver = DampedLeastSquaresIK(pos4, joint_limits=arm4)
    res = solver.solve(target)
    assert res.success_rate >= 0.95
    q = res.q_all.reshape(-1, 4)
    assert bool(torch.isfinite(q).all())
    lo, hi = arm4.lower, arm4.upper
    clamped = [0, 2, 3]
    assert bool(((q[:, clamped] >= lo[clamped]) & (q[:, clamped] <= hi[clamped])).all())
    assert bool(((q[:, 1] >= -math.pi) & (q[:, 1] < math.pi)).all())  # wrapped, not clamped
    ep = torch.linalg.vector_norm(arm4.position(res.q) - target, dim=-1)
    assert bool((ep[res.converged] <= 1e-3 + 1e-6).all())


def test_batch_shapes(arm6, pose6):
    solver = DampedLeastSquaresIK(pose6, joint_limits=arm6, num_restarts=3)
    targets = arm6.fk(_uniform(arm6, 6, 14)).reshape(2, 3, 4, 4)
    res = solver.solve(targets)
    assert res.q.shape == (2, 3, 6) and res.converged.shape == (2, 3)
    assert res.err_pos.shape == (2, 3) and res.err_rot.shape == (2, 3)
    assert res.q_all.shape == (2, 3, 3, 6) and res.converged_all.shape == (2, 3, 3)
    assert res.err_pos_all.shape == (2, 3, 3) and res.err_rot_all.shape == (2, 3, 3)
    one = solver.solve(targets[0, 0])
    assert one.q.shape == (6,) and one.q_all.shape == (3, 6) and one.converged.shape == ()
    # the same targets solved in a flat batch give the same answer
    flat = solver.solve(targets.reshape(6, 4, 4))
    torch.testing.assert_close(flat.q.reshape(2, 3, 6), res.q)
    empty = solver.solve(torch.zeros(0, 3, dtype=F64))
    assert empty.q.shape == (0, 6) and empty.q_all.shape == (0, 3, 6)


def test_repeated_solves_are_deterministic_and_seeded(arm6, pose6):
    target = arm6.fk(_uniform(arm6, 10, 15))
    solver = DampedLeastSquaresIK(pose6, joint_limits=arm6, seed=3)
    a, b = solver.solve(target), solver.solve(target)
    assert torch.equal(a.q_all, b.q_all) and torch.equal(a.q, b.q) and a.iterations == b.iterations
    c = DampedLeastSquaresIK(pose6, joint_limits=arm6, seed=4).solve(target)
    assert not torch.equal(a.q_all, c.q_all)


def test_warm_start_converges_in_fewer_iterations(arm6, pose6):
    q_true = _uniform(arm6, 20, 16)
    target = arm6.fk(q_true)
    solver = DampedLeastSquaresIK(pose6, joint_limits=arm6)
    cold = solver.solve(target)
    warm = solver.solve(target, q0=q_true + 0.05)
    assert warm.success_rate == 1.0
    assert warm.iterations < cold.iterations
    assert bool(warm.converged_all[:, 0].all())  # the warm start itself converged
    # ... and it is the answer returned: a tracking caller must stay on its IK branch
    assert torch.equal(warm.q, warm.q_all[:, 0])
    assert float((warm.q - q_true).abs().max()) < 0.2


def test_dls_float32_model(arm6, pose6):
    target = arm6.fk(_uniform(arm6, 20, 17))
    res = DampedLeastSquaresIK(copy.deepcopy(pose6).float(), joint_limits=arm6).solve(target)
    assert res.q.dtype == torch.float32 and res.success_rate >= 0.9
    ep, er = _true_errors(arm6, res.q.double(), target)
    c = res.converged
    assert bool((ep[c] <= 1.01e-3).all()) and bool((er[c] <= 1.01e-2).all())


# ---------------------------------------------------------------------------------------------
# gradient IK
@pytest.mark.parametrize("optimizer", ["lbfgs", "adam"])
def test_gradient_ik_position_targets(arm4, pos4, optimizer):
    target = arm4.position(_uniform(arm4, 15, 18))
    res = GradientIK(pos4, joint_limits=arm4, optimizer=optimizer).solve(target)
    assert res.success_rate >= 0.9
    ep = torch.linalg.vector_norm(arm4.position(res.q) - target, dim=-1)
    assert bool((ep[res.converged] <= 1e-3 + 1e-6).all())
    assert int(JointLimits(arm4, 4).violations(res.q_all).sum()) == 0


def test_gradient_ik_lbfgs_pose(arm6, pose6):
    target = arm6.fk(_uniform(arm6, 15, 19))
    res = GradientIK(pose6, joint_limits=arm6).solve(target)
    assert res.success_rate >= 0.9
    ep, er = _true_errors(arm6, res.q, target)
    c = res.converged
    assert bool((ep[c] <= 1e-3 + 1e-6).all()) and bool((er[c] <= 1e-2 + 1e-6).all())


def test_gradient_ik_extra_cost_pulls_toward_rest_posture(arm4, pos4):
    """4 joints, 3-D position: one redundant direction, which a rest-posture cost selects."""
    target = arm4.position(_uniform(arm4, 12, 20))
    rest = torch.tensor([0.5, 1.0, -1.0, 0.8], dtype=F64)
    solver = GradientIK(pos4, joint_limits=arm4)
    plain = solver.solve(target)

    def posture(q: torch.Tensor) -> torch.Tensor:  # small: the task must still reach 1 mm
        return 1e-5 * ((q - rest) ** 2).sum(-1)

    pulled = solver.solve(target, extra_cost=posture)
    both = plain.converged & pulled.converged
    assert int(both.sum()) >= 10
    d_plain = (plain.q - rest).norm(dim=-1)[both]
    d_pulled = (pulled.q - rest).norm(dim=-1)[both]
    assert float(d_pulled.mean()) < 0.9 * float(d_plain.mean())
    # changing the extra cost needs no new solver, and a bad one is refused
    with pytest.raises(ValueError, match="extra_cost must return"):
        solver.solve(target, extra_cost=lambda q: q.sum())
    with pytest.raises(ValueError, match="extra_cost"):
        solver.solve(target, extra_cost=posture, differentiable=True)


# ---------------------------------------------------------------------------------------------
# differentiable IK
def _se3_direction(seed: int) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    xi = torch.randn(6, generator=g, dtype=F64)
    x = torch.zeros(4, 4, dtype=F64)
    x[0, 1], x[0, 2], x[1, 2] = -xi[5], xi[4], -xi[3]
    x[:3, :3] = x[:3, :3] - x[:3, :3].mT
    x[:3, 3] = xi[:3]
    return x


def test_differentiable_ik_matches_finite_differences_wrt_pose_targets(arm6, pose6):
    solver = DampedLeastSquaresIK(pose6, joint_limits=arm6, pos_tol=1e-11, rot_tol=1e-11)
    cand = _uniform(arm6, 32, 21)
    f, jac = pose6.forward_and_jacobian(cand)
    task = DampedLeastSquaresIK(pose6, joint_limits=arm6).task(arm6.fk(cand))
    smallest = torch.linalg.svdvals(pose_step_terms(f, jac, task.y, task.rot)[1]).amin(-1)
    q_true = cand[smallest > 0.05][:4]  # well-conditioned configurations
    assert q_true.shape[0] == 4
    base = arm6.fk(q_true)
    x = _se3_direction(22)
    w = torch.randn(4, 6, generator=torch.Generator().manual_seed(23), dtype=F64)
    t = torch.zeros((), dtype=F64, requires_grad=True)
    # warm-started at the generating configurations (well conditioned), so no restart may end on
    # another IK branch near a singularity, where a central difference at h = 1e-5 is no longer
    # in the linear range
    res = differentiable_ik(solver, base @ torch.linalg.matrix_exp(t * x), q0=q_true)
    assert bool(res.converged.all())
    f, jac = pose6.forward_and_jacobian(res.q.detach())
    task = solver.task(base)
    assert float(torch.linalg.svdvals(pose_step_terms(f, jac, task.y, task.rot)[1]).min()) > 0.02
    (grad,) = torch.autograd.grad((res.q * w).sum(), t)
    h = 1e-5
    q_p = solver.solve(base @ torch.linalg.matrix_exp(h * x), q0=res.q.detach()).q
    q_m = solver.solve(base @ torch.linalg.matrix_exp(-h * x), q0=res.q.detach()).q
    fd = (((q_p - q_m) / (2 * h)) * w).sum()
    torch.testing.assert_close(grad, fd, rtol=1e-5, atol=1e-7)


def test_differentiable_ik_wrt_positions_and_control_net():
    """A non-redundant 3R arm with 3 position outputs: the derivative is unique."""
    arm3 = load_urdf(
        dh_urdf(a=[0.3, 0.25, 0.2], d=[0.1, 0.0, 0.0], alpha=[math.pi / 2, 0.0, 0.0]), "tool0"
    )
    model = _learn(arm3, "position")
    solver = DampedLeastSquaresIK(model, joint_limits=arm3, pos_tol=1e-12)
    g = torch.Generator().manual_seed(24)
    q_true = torch.tensor([[0.3, 0.7, -1.2], [-0.5, 1.1, -0.6]], dtype=F64)
    y = arm3.position(q_true).requires_grad_(True)
    res = solver.solve(y, q0=q_true + 0.02, differentiable=True)
    assert bool(res.converged.all())
    w = torch.randn(2, 3, generator=g, dtype=F64)
    gy, gg = torch.autograd.grad((res.q * w).sum(), [y, model.control_net])
    h = 1e-6
    # w.r.t. the targets: finite differences along a random direction
    v = torch.randn(2, 3, generator=g, dtype=F64)
    q_p = solver.solve(y.detach() + h * v, q0=res.q.detach()).q
    q_m = solver.solve(y.detach() - h * v, q0=res.q.detach()).q
    torch.testing.assert_close(
        (gy * v).sum(), ((q_p - q_m) / (2 * h) * w).sum(), rtol=1e-5, atol=1e-8
    )
    # w.r.t. the control net: perturb the model
    dg = torch.randn(model.control_net.shape, generator=g, dtype=F64) * 1e-2
    net = model.control_net.detach().clone()
    with torch.no_grad():
        model.control_net.copy_(net + h * dg)
        q_p = solver.solve(y.detach(), q0=res.q.detach()).q
        model.control_net.copy_(net - h * dg)
        q_m = solver.solve(y.detach(), q0=res.q.detach()).q
        model.control_net.copy_(net)
    torch.testing.assert_close(
        (gg * dg).sum(), ((q_p - q_m) / (2 * h) * w).sum(), rtol=1e-4, atol=1e-8
    )


# ---------------------------------------------------------------------------------------------
# validation
def test_bad_inputs_raise_clear_errors(arm6, pose6, arm4, pos4):
    solver = DampedLeastSquaresIK(pose6, joint_limits=arm6)
    with pytest.raises(ValueError, match="targets: expected"):
        solver.solve(torch.zeros(5, 7, dtype=F64))
    with pytest.raises(ValueError, match="NaN"):
        solver.solve(torch.full((2, 3), math.nan, dtype=F64))
    bad = torch.eye(4, dtype=F64).repeat(2, 1, 1)
    bad[1, 0, 0] = 2.0
    with pytest.raises(ValueError, match="not orthonormal"):
        solver.solve(bad)
    with pytest.raises(ValueError, match="q0: expected shape"):
        solver.solve(torch.zeros(2, 3, dtype=F64), q0=torch.zeros(3, 6, dtype=F64))
    with pytest.raises(ValueError, match="full-pose model"):
        DampedLeastSquaresIK(pos4, joint_limits=arm4).solve(torch.eye(4, dtype=F64))
    with pytest.raises(ValueError, match="joint_limits"):
        DampedLeastSquaresIK(pose6, joint_limits=(torch.zeros(5), torch.ones(5)))
    with pytest.raises(ValueError, match="lower < upper"):
        DampedLeastSquaresIK(pose6, joint_limits=(torch.ones(6), torch.zeros(6)))
    with pytest.raises(ValueError, match="orientation_weight=0"):
        DampedLeastSquaresIK(pose6, joint_limits=arm6, orientation_weight=0.0).solve(torch.eye(4))
    with pytest.raises(ValueError, match="out_features"):
        DampedLeastSquaresIK(KBMapLayer("RR", 2), joint_limits=(-torch.ones(2), torch.ones(2)))
    with pytest.raises(ValueError, match="optimizer"):
        GradientIK(pose6, joint_limits=arm6, optimizer="sgd")


def test_bench_script_quick(capsys):
    import importlib.util
    from pathlib import Path

    path = Path(__file__).resolve().parents[1] / "scripts" / "bench_ik.py"
    spec = importlib.util.spec_from_file_location("bench_ik", path)
    assert spec is not None and spec.loader is not None
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    assert mod.main(["--quick", "--robots", "paper_2r", "--targets", "10"]) == 0
    out = capsys.readouterr().out
    # pose/position x (float32, float64, pk, ik_LM if installed) + cold/tracking x solvers
    # (ours: small-problem and general loop)
    assert out.count("| paper_2r |") in (10, 14)


def test_benchmark_quick_runs_and_reports(arm6):
    from bench.ik import format_rows, run_benchmark

    rows = run_benchmark(("paper_2r",), n_targets=20, repeats=1, dtypes=(F64,), with_rtb=False)
    assert {(r.targets, r.solver.split()[0]) for r in rows} == {
        ("pose", "kbmap"), ("pose", "pk"), ("position", "kbmap"), ("position", "pk")
    }  # fmt: skip
    # the library's rows only: the anchor's numerics are pytorch-kinematics' (its batched solve
    # may meet a singular matrix on another BLAS path; that row then carries the error)
    ours = [r for r in rows if r.solver.startswith("kbmap")]
    for r in ours:
        assert r.success_true >= 0.95 and r.time_s > 0 and r.limit_violations == 0
        assert r.error is None
    assert "| robot | targets | solver |" in format_rows(rows)


def test_an_anchor_that_raises_counts_as_failed_and_the_run_goes_on(monkeypatch):
    from bench import ik as bench

    def singular(*args, **kwargs):
        def solve():
            raise torch.linalg.LinAlgError("torch.linalg.solve: The solver failed (singular)")

        return solve

    monkeypatch.setattr(bench, "_pk_solver", singular)
    logs: list[str] = []
    rows = bench.run_benchmark(
        ("paper_2r",), n_targets=10, repeats=1, dtypes=(F64,), with_rtb=False, log=logs.append
    )
    pk_rows = [r for r in rows if r.solver.startswith("pk")]
    assert len(pk_rows) == 2 and all(r.error and "LinAlgError" in r.error for r in pk_rows)
    assert all(r.success_true == 0.0 and r.nan_solutions == 10 for r in pk_rows)
    assert all(
        r.error is None and r.success_true >= 0.9 for r in rows if r.solver.startswith("kbmap")
    )
    table = bench.format_rows(rows)
    assert table.count("LinAlgError: torch.linalg.solve") == 2 and "count as failed" in table
    assert any("LinAlgError" in line and "count as failed" in line for line in logs)

    # our own solver's exceptions are not swallowed
    def broken(self, *args, **kwargs):
        raise RuntimeError("ours broke")

    monkeypatch.setattr(bench.DampedLeastSquaresIK, "solve", broken)
    with pytest.raises(RuntimeError, match="ours broke"):
        bench.run_benchmark(("paper_2r",), n_targets=4, repeats=1, dtypes=(F64,), with_rtb=False)


def test_gradient_ik_returns_the_converged_warm_start(arm4, pos4):
    q_true = _uniform(arm4, 10, 21)
    res = GradientIK(pos4, joint_limits=arm4).solve(arm4.position(q_true), q0=q_true + 0.02)
    first = res.converged_all[:, 0]
    assert bool(first.any())
    assert torch.equal(res.q[first], res.q_all[first, 0])


# ---------------------------------------------------------------------------------------------
# the fast solver loop against a plain one-restart-at-a-time reference
def _reference_restart(solver, y, rot, q):
    """Plain Levenberg-Marquardt on ONE restart with the documented rules (Python control flow,
    one row, no masks): ``(q, converged)`` where the restart stops."""
    lim, dmp, stop = solver.limits, solver.damping, solver.stopping
    task_w = torch.tensor([1.0] * 3 + ([1.0] * 3 if rot is not None else []), dtype=q.dtype)
    rel_floor = 100.0 * torch.finfo(q.dtype).eps
    lam_min = max(dmp.minimum, rel_floor)

    @torch.no_grad()
    def terms(qq):
        f, jac = solver.model.forward_and_jacobian(qq[None])
        e, je, ep, er = pose_step_terms(f, jac, y[None], None if rot is None else rot[None])
        return e[0], je[0], float(ep[0]), float(er[0]), float((e[0] ** 2 * task_w).sum())

    e, je, ep, er, cost = terms(q)
    if not math.isfinite(cost):
        return q, False
    lam, it, stall = dmp.initial, 0, 0
    while True:
        if ep <= solver.pos_tol and er <= solver.rot_tol:
            return q, True
        if it >= stop.max_iterations or lam > dmp.maximum or stall >= stop.stall_patience:
            return q, False
        a = je.T @ (je * task_w[:, None])
        g = je.T @ (task_w * e)
        dg = torch.diagonal(a)
        h = a + torch.diag(lam * dg + dmp.floor + rel_floor * dg.max())
        dq = torch.linalg.solve(h, g)
        held = ((q <= lim.clamp_lo + lim.bound_tol) & (dq < 0)) | (
            (q >= lim.clamp_hi - lim.bound_tol) & (dq > 0)
        )
        if bool(held.any()):
            free = (~held).double().to(q.dtype)
            h_r = h * free[:, None] * free[None, :] + torch.diag(1.0 - free)
            dq = torch.linalg.solve(h_r, g * free) * free
        q_try = lim.project(q + dq)
        e_t, je_t, ep_t, er_t, cost_t = terms(q_try)
        accepted = cost_t < cost
        rel = (cost - cost_t) / cost
        if accepted:
            q, e, je, ep, er, cost = q_try, e_t, je_t, ep_t, er_t, cost_t
            lam = max(lam * dmp.decrease, lam_min)
        else:
            lam = lam * dmp.increase
        stall = stall + 1 if (not accepted or rel < stop.stall_tol) else 0
        it += 1


@pytest.mark.parametrize(
    "case, batching",
    [
        ("pose6", None),  # a small problem: every restart at once
        ("pose6", Batching(parallel_restarts=2, fill_batch=4, compact_every=2)),  # reloads
        ("pos4", Batching(parallel_restarts=1, fill_batch=6, compact_every=1)),  # fill, compact
    ],
)
def test_fast_loop_matches_a_plain_reference_per_restart(arm6, pose6, arm4, pos4, case, batching):
    """Every restart that ended converged, and every restart of a target that never converged
    (all ran to the end), is where the one-restart reference loop puts it."""
    arm, model = (arm6, pose6) if case == "pose6" else (arm4, pos4)
    targets = (
        arm.fk(_uniform(arm, 8, 40)) if case == "pose6" else arm.position(_uniform(arm, 8, 40))
    )
    if case == "pos4":
        targets[-2:] = torch.tensor([[0.9, 0.0, 0.1], [0.0, -0.2, 0.95]], dtype=F64)  # far out
    solver = DampedLeastSquaresIK(
        model, joint_limits=arm, num_restarts=4, seed=5, batching=batching,
        stopping=Stopping(max_iterations=25),
    )  # fmt: skip
    res = solver.solve(targets)
    task = solver.task(targets)
    q_init = initial_configs(solver.limits, task.n, 4, 5, None, task.batch)
    seed_restarts(
        solver, task, solver.limits, q_init, solver.batching.seeds,
        solver.batching.seeded_restarts,
    )  # fmt: skip
    checked = 0
    for t in range(task.n):
        rot = task.rot[t] if task.rot is not None else None
        for r in range(4):
            if not (bool(res.converged_all[t, r]) or not bool(res.converged_all[t].any())):
                continue  # interrupted when another restart of its target converged
            q_ref, conv_ref = _reference_restart(solver, task.y[t], rot, q_init[t, r])
            assert conv_ref == bool(res.converged_all[t, r])
            torch.testing.assert_close(res.q_all[t, r], q_ref, rtol=0, atol=1e-9)
            checked += 1
    assert checked >= 8
    if case == "pos4":
        assert not bool(res.converged[-2:].any())  # the far targets exercised the failures


# ---------------------------------------------------------------------------------------------
# converged means converged: checked independently of the solver's own report
def _independent_errors(model, q, targets):
    f = model.forward(q.reshape(-1, q.shape[-1]))
    if targets.shape[-2:] == (4, 4):
        t = targets.reshape(-1, 4, 4)
        ep = torch.linalg.vector_norm(f[:, :3] - t[:, :3, 3], dim=-1)
        r = so3.project(f[:, 3:12].reshape(-1, 3, 3))
        return ep, so3.angle_between(r, t[:, :3, :3])
    ep = torch.linalg.vector_norm(f[:, :3] - targets.reshape(-1, 3), dim=-1)
    return ep, torch.zeros_like(ep)


@pytest.mark.parametrize("solver_cls", ["dls", "gradient"])
def test_every_reported_convergence_meets_the_tolerance(arm6, pose6, solver_cls):
    target = arm6.fk(_uniform(arm6, 30, 41))
    pos_tol, rot_tol = 1e-3, 1e-2
    for model in (pose6, ChainModel(arm6, "pose")):
        if solver_cls == "dls":
            solver = DampedLeastSquaresIK(
                model, joint_limits=arm6, pos_tol=pos_tol, rot_tol=rot_tol
            )
        else:
            solver = GradientIK(model, joint_limits=arm6, pos_tol=pos_tol, rot_tol=rot_tol)
        res = solver.solve(target)
        assert res.success_rate >= 0.9
        # on the model the solver ran on, every restart the solver calls converged ...
        ep, er = _independent_errors(model, res.q_all, target.repeat_interleave(8, 0))
        conv_all = res.converged_all.reshape(-1)
        assert bool((ep[conv_all] <= pos_tol).all()) and bool((er[conv_all] <= rot_tol).all())
        # ... and the reported errors are those errors
        torch.testing.assert_close(res.err_pos_all.reshape(-1), ep, rtol=0, atol=1e-9)
        torch.testing.assert_close(res.err_rot_all.reshape(-1), er, rtol=0, atol=1e-7)
        # on the true chain (the learned model is exact to ~1e-9 m)
        ep_t, er_t = _true_errors(arm6, res.q, target)
        c = res.converged
        assert bool((ep_t[c] <= pos_tol + 1e-7).all()) and bool((er_t[c] <= rot_tol + 1e-7).all())


# ---------------------------------------------------------------------------------------------
# issue 13: dtype/device at solve time, refusals, non-converged gradients
def test_solver_follows_the_models_dtype_after_construction(arm6, pose6):
    model = copy.deepcopy(pose6).float()
    solver = DampedLeastSquaresIK(model, joint_limits=arm6)
    target = arm6.fk(_uniform(arm6, 5, 42))
    assert solver.solve(target).q.dtype == torch.float32
    model.double()
    res = solver.solve(target)
    assert res.q.dtype == F64 and solver.dtype == F64 and res.success_rate >= 0.8
    g = GradientIK(model, joint_limits=arm6)
    model.float()
    assert g.solve(target).q.dtype == torch.float32


def test_transposed_pose_target_is_refused(arm6, pose6):
    solver = DampedLeastSquaresIK(pose6, joint_limits=arm6)
    t = arm6.fk(_uniform(arm6, 3, 43))
    with pytest.raises(ValueError, match=r"bottom row .* not \[0, 0, 0, 1\]"):
        solver.solve(t.mT)
    with pytest.raises(ValueError, match="bottom row"):
        GradientIK(pose6, joint_limits=arm6).solve(t[0].T)


def test_bad_seed_and_options_are_refused(arm6, pose6):
    with pytest.raises(ValueError, match="seed must be in"):
        DampedLeastSquaresIK(pose6, joint_limits=arm6, seed=2**70)
    with pytest.raises(ValueError, match="seed must be in"):
        GradientIK(pose6, joint_limits=arm6, seed=-1)
    with pytest.raises(TypeError, match="seed must be an int"):
        DampedLeastSquaresIK(pose6, joint_limits=arm6, seed=1.5)
    with pytest.raises(ValueError, match="decrease"):
        Damping(decrease=2.0)
    with pytest.raises(ValueError, match="max_iterations"):
        Stopping(max_iterations=0)
    with pytest.raises(ValueError, match="fill_batch"):
        Batching(fill_batch=0)
    with pytest.raises(TypeError, match="Damping"):
        DampedLeastSquaresIK(pose6, joint_limits=arm6, damping=Stopping())
    with pytest.raises(TypeError):
        Damping(0.1)  # keyword-only
    with pytest.raises(dataclasses.FrozenInstanceError):
        Damping().initial = 1.0  # type: ignore[misc]


def test_nan_extra_cost_is_not_ignored(arm4, pos4):
    target = arm4.position(_uniform(arm4, 4, 44))
    solver = GradientIK(pos4, joint_limits=arm4)
    with pytest.raises(ValueError, match="extra_cost returned nan"):
        solver.solve(target, extra_cost=lambda q: torch.full((q.shape[0],), math.nan, dtype=F64))


def test_differentiable_ik_zeroes_gradients_of_unconverged_targets(arm4, pos4):
    q_true = _uniform(arm4, 2, 45)
    y = torch.cat([arm4.position(q_true), torch.tensor([[3.0, 0.0, 0.0]], dtype=F64)])
    y.requires_grad_(True)
    solver = DampedLeastSquaresIK(pos4, joint_limits=arm4, pos_tol=1e-9)
    with pytest.warns(RuntimeWarning, match="1 of 3 targets did not converge"):
        res = solver.solve(y, differentiable=True)
    assert res.converged.tolist() == [True, True, False]
    (gy,) = torch.autograd.grad(res.q.sum(), y)
    assert bool((gy[2] == 0).all()) and bool((gy[:2] != 0).any())


def test_log_fast_matches_the_roma_log():
    g = torch.Generator().manual_seed(46)
    axis = torch.nn.functional.normalize(torch.randn(400, 3, generator=g, dtype=F64), dim=-1)
    angle = math.pi * torch.rand(400, 1, generator=g, dtype=F64)
    angle[:4] = torch.tensor([[0.0], [1e-10], [math.pi - 1e-9], [math.pi - 1e-4]], dtype=F64)
    r = so3.exp(axis * angle)
    torch.testing.assert_close(log_fast(r), so3.log(r), rtol=0, atol=1e-9)
    torch.testing.assert_close(log_fast(r.float()), so3.log(r).float(), rtol=0, atol=1e-5)


def test_tracking_path_moves_at_most_1cm_and_2deg_per_step(arm6):
    from bench.ik import tracking_path

    q, poses = tracking_path(arm6, 60, seed=3)
    assert q.shape == (60, 6) and poses.shape == (60, 4, 4)
    torch.testing.assert_close(arm6.fk(q), poses)
    dp = (poses[1:, :3, 3] - poses[:-1, :3, 3]).norm(dim=-1)
    dr = torch.rad2deg(geodesic_angle(poses[1:, :3, :3], poses[:-1, :3, :3]))
    assert float(dp.max()) <= 0.01 and float(dr.max()) <= 2.0
    assert float(dp.mean()) > 0.002  # it does move
    assert int(JointLimits(arm6, 6).violations(q).sum()) == 0


def test_latency_rows_quick(arm6):
    from bench.ik import format_latency_rows, run_latency

    rows = run_latency(
        ("paper_2r",), latency_targets=4, tracking_steps=6, repeats=1, with_rtb=False
    )
    assert [(r.mode, r.solver) for r in rows] == [
        ("cold", "kbmap DLS (learned)"),
        ("tracking", "kbmap DLS (learned)"),
        ("cold", "kbmap DLS (learned, general loop)"),
        ("tracking", "kbmap DLS (learned, general loop)"),
    ]
    assert all(r.success_true == 1.0 and r.median_ms > 0 and r.limit_violations == 0 for r in rows)
    # operators counted, fewer on the small-problem loop; the model's share may be 0: a CPU
    # KBMapLayer at small batches evaluates in numpy (kbmap_torch._small_eval), no aten ops
    assert all(r.ops_per_call and 0 <= r.model_op_share < 1 for r in rows)
    assert rows[0].ops_per_call < rows[2].ops_per_call
    assert rows[1].ops_per_call < rows[3].ops_per_call
    assert "| robot | mode | solver |" in format_latency_rows(rows)


# ---------------------------------------------------------------------------------------------
# issue 14: the small-problem (latency / tracking) loop against the general loop
def _at_bounds(arm, q):
    """``q`` with its first and third non-continuous joints put on their upper/lower limits."""
    q = q.clone()
    q[:, 0] = arm.upper[0]
    q[:, 2] = arm.lower[2]
    return q


@pytest.mark.parametrize("case", ["pose6", "pose6_two", "pos4", "pos4_far", "pose6_bounds"])
def test_small_path_matches_the_general_loop_cold(arm6, pose6, arm4, pos4, case):
    """Cold: the same restarts, the same iteration, so the same answer to round-off."""
    if case.startswith("pose6"):
        arm, model, n = arm6, pose6, (2 if case == "pose6_two" else 1)
        q = _uniform(arm6, n, 50)
        target = arm6.fk(_at_bounds(arm6, q) if case == "pose6_bounds" else q)
    else:
        arm, model = arm4, pos4
        target = arm4.position(_at_bounds(arm4, _uniform(arm4, 1, 51)))
        if case == "pos4_far":
            target = torch.tensor([[0.9, 0.0, 0.1]], dtype=F64)  # out of reach: every restart fails
    fast, general = _both(model, arm, num_restarts=8, seed=7, stopping=Stopping(max_iterations=30))
    a, b = fast.solve(target), general.solve(target)
    assert torch.equal(a.converged, b.converged) and torch.equal(a.converged_all, b.converged_all)
    torch.testing.assert_close(a.q_all, b.q_all, rtol=0, atol=1e-9)
    torch.testing.assert_close(a.q, b.q, rtol=0, atol=1e-9)
    assert a.iterations == b.iterations
    assert a.linear_solve_failures == b.linear_solve_failures
    assert int(fast.limits.violations(a.q_all).sum()) == 0 and bool(torch.isfinite(a.q_all).all())
    if case == "pos4_far":
        assert not bool(a.converged_all.any())
    else:
        assert bool(a.converged.all())
    # every field of the result, with the same shapes and dtypes
    for f in dataclasses.fields(IKResult):
        va, vb = getattr(a, f.name), getattr(b, f.name)
        if isinstance(va, torch.Tensor):
            assert va.shape == vb.shape and va.dtype == vb.dtype, f.name


@pytest.mark.parametrize("model_name", ["pose6", "pos4"])
def test_small_path_warm_start_tracking(arm6, pose6, arm4, pos4, model_name):
    """Warm start: q0 runs alone first; converged it is returned, on the general loop's branch;
    a bad q0 falls back to the restarts."""
    arm, model = (arm6, pose6) if model_name == "pose6" else (arm4, pos4)
    fk = arm.fk if model_name == "pose6" else arm.position
    fast, general = _both(model, arm, num_restarts=8, seed=2)
    q_true = _uniform(arm, 6, 52)
    q_true[3] = _at_bounds(arm, q_true[3:4])[0]
    for k in range(q_true.shape[0]):
        q0 = q_true[k] + 0.03
        target = fk(q_true[k : k + 1])[0]
        a, b = fast.solve(target, q0), general.solve(target, q0)
        assert bool(a.converged) and bool(b.converged)
        assert bool(a.converged_all[0])  # the warm start itself
        assert torch.equal(a.q, a.q_all[0])
        torch.testing.assert_close(a.q, b.q, rtol=0, atol=1e-9)  # restart 0's trajectory
        assert int(fast.limits.violations(a.q_all).sum()) == 0
        assert a.iterations <= b.iterations
    # a warm start far from the solution: its few iterations give up, the restarts take over
    target = fk(q_true[:1])[0]
    bad_q0 = _at_bounds(arm, q_true[:1] * 0 + arm.lower)[0]  # a corner of the joint box
    fast1, _ = _both(model, arm, num_restarts=8, seed=2, stopping=Stopping(max_iterations=3))
    res = fast1.solve(target, bad_q0)
    assert not bool(res.converged_all[0])  # 3 iterations from a corner are not enough
    assert bool(torch.isfinite(res.q_all).all())
    assert not torch.equal(res.q_all[1:], initial_configs(
            fast1.limits, 1, 8, 2, bad_q0, ()
        )[0, 1:])  # fmt: skip
    # determinism per seed
    a2 = fast.solve(fk(q_true[:1])[0], q_true[0] + 0.03)
    a3 = fast.solve(fk(q_true[:1])[0], q_true[0] + 0.03)
    assert torch.equal(a2.q_all, a3.q_all) and a2.iterations == a3.iterations


def test_small_path_reported_convergence_is_independently_true(arm6, pose6):
    """The independent check of test_every_reported_convergence_meets_the_tolerance, one target
    per call (the small-problem loop), on the learned model and the true chain."""
    targets = arm6.fk(_uniform(arm6, 6, 53))
    for model in (pose6, ChainModel(arm6, "pose")):
        solver = DampedLeastSquaresIK(model, joint_limits=arm6, num_restarts=8)
        hits = 0
        for t in targets:
            res = solver.solve(t)
            ep, er = _independent_errors(model, res.q_all, t.expand(8, 4, 4))
            c = res.converged_all
            assert bool((ep[c] <= 1e-3).all()) and bool((er[c] <= 1e-2).all())
            torch.testing.assert_close(res.err_pos_all, ep, rtol=0, atol=1e-9)
            torch.testing.assert_close(res.err_rot_all, er, rtol=0, atol=1e-7)
            hits += int(res.converged)
        assert hits >= 5


def test_small_path_float32_learned_pose_model(arm6, pose6):
    model = copy.deepcopy(pose6).float()
    fast, general = _both(model, arm6, num_restarts=8, seed=1)
    for t in arm6.fk(_uniform(arm6, 3, 54)).float():
        a, b = fast.solve(t), general.solve(t)
        assert torch.equal(a.converged_all, b.converged_all)
        # float32 round-off of two implementations (the small path runs in numpy, the general
        # loop in torch), amplified over a restart's iterations: compared where they converged
        # (a restart that gives up may wander far on round-off alone); a converged restart was
        # measured 6e-4 rad apart (two points of the same solution set, within 1 mm / 0.01 rad)
        c = a.converged_all
        assert bool(c.any())
        torch.testing.assert_close(a.q_all[c], b.q_all[c], rtol=0, atol=1e-3)
        assert a.q.dtype == torch.float32


def test_batching_small_rows_is_validated():
    with pytest.raises(ValueError, match="small_rows"):
        Batching(small_rows=-1)
    with pytest.raises(ValueError, match="small_rows"):
        Batching(small_rows=True)
