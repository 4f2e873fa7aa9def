"""The TT twin of a dense KB-Map in the iterations of a large IK batch (ik/_surrogate.py).

The twin must (1) be used only where it reproduces the model (an exact fit; not a fit to noisy
data), (2) never change what is reported: every restart reported converged is converged on the
caller's dense model and, the model being exact, on the true chain; (3) follow the model when its
control net changes.
"""

from __future__ import annotations

import copy

import pytest
import torch
from learned import uniform as _uniform

from kbmap_torch import KBMapLayer
from kbmap_torch.ik import ChainModel, DampedLeastSquaresIK, geodesic_angle
from kbmap_torch.ik._surrogate import tt_twin
from kbmap_torch.robots import load

F64 = torch.float64


@pytest.fixture(scope="module")
def arm6():
    return load("paper_6r")


def _fit(robot, outputs: str, noise: float = 0.0, seed: int = 0) -> KBMapLayer:
    theta = _uniform(robot, int(1.5 * 3**robot.n_joints), seed)
    model = KBMapLayer.from_robot(robot, outputs, dtype=F64)
    y = robot.pose_features(theta) if outputs == "pose" else robot.position(theta)
    if noise:
        y = y + noise * torch.randn(y.shape, generator=torch.Generator().manual_seed(1), dtype=F64)
    model.fit_exact(theta, y)
    return model


@pytest.fixture(scope="module")
def pose6(arm6):
    return _fit(arm6, "pose")


def _solvers(model, arm, **kw):
    kw = {"num_restarts": 8, "pos_tol": 1e-4, "rot_tol": 1e-3, "seed": 3, **kw}
    auto = DampedLeastSquaresIK(model, joint_limits=arm, **kw)
    dense = DampedLeastSquaresIK(model, joint_limits=arm, surrogate="none", **kw)
    return auto, dense


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_twin_is_used_on_an_exact_model_and_reports_only_true_convergence(arm6, pose6, dtype):
    model = copy.deepcopy(pose6).to(dtype)
    tol = {"pos_tol": 1e-4, "rot_tol": 1e-3} if dtype == F64 else {"pos_tol": 1e-3, "rot_tol": 1e-2}
    auto, dense = _solvers(model, arm6, **tol)
    chk = tt_twin(model, auto.limits, auto.pos_tol, auto.rot_tol, pose=True)
    assert chk is not None and chk.twin is not None  # the exact fit has TT rank 4
    assert chk.pos_diff <= 0.01 * auto.pos_tol and chk.rot_diff <= 0.01 * auto.rot_tol
    target = arm6.fk(_uniform(arm6, 40, 7)).to(dtype)  # 160 rows: the general loop
    a, b = auto.solve(target), dense.solve(target)
    assert float(a.converged.double().mean()) >= 0.9
    assert torch.equal(a.converged, b.converged)
    # independently of the solver's report: converged on the dense model itself ...
    f = model(a.q[a.converged]).to(F64)
    ep = torch.linalg.vector_norm(f[:, :3] - target[a.converged, :3, 3].to(F64), dim=-1)
    assert float(ep.max()) <= auto.pos_tol
    # every restart's reported errors and flags are the dense model's (restarts that never ran
    # were evaluated on the twin: equal to round-off)
    fa = model(a.q_all.reshape(-1, 6)).to(F64).reshape(40, 8, 12)
    ep_all = torch.linalg.vector_norm(fa[..., :3] - target[:, None, :3, 3].to(F64), dim=-1)
    atol = 1e-9 if dtype == F64 else 1e-5
    torch.testing.assert_close(a.err_pos_all.to(F64), ep_all, rtol=0, atol=atol)
    # ... and, the model being exact, on the true chain (float32 round-off allowed)
    t = arm6.fk(a.q[a.converged].to(F64))
    slack = 1.0 if dtype == F64 else 1.05
    err = torch.linalg.vector_norm(t[:, :3, 3] - target[a.converged, :3, 3].to(F64), dim=-1)
    assert float(err.max()) <= slack * auto.pos_tol
    rot = geodesic_angle(t[:, :3, :3], target[a.converged, :3, :3].to(F64))
    assert float(rot.max()) <= slack * auto.rot_tol


def test_a_noisy_fit_keeps_the_dense_model(arm6):
    noisy = _fit(arm6, "position", noise=1e-3)
    auto, dense = _solvers(noisy, arm6, pos_tol=5e-3)
    assert tt_twin(noisy, auto.limits, auto.pos_tol, auto.rot_tol, pose=False) is None
    target = arm6.position(_uniform(arm6, 40, 8))
    a, b = auto.solve(target), dense.solve(target)
    assert torch.equal(a.q_all, b.q_all) and torch.equal(a.converged_all, b.converged_all)


def test_the_twin_follows_the_control_net(arm6, pose6):
    model = KBMapLayer.from_robot(arm6, "pose", dtype=F64)
    model.load_state_dict(pose6.state_dict())
    auto, _ = _solvers(model, arm6)
    first = tt_twin(model, auto.limits, auto.pos_tol, auto.rot_tol, pose=True)
    assert first is not None
    assert tt_twin(model, auto.limits, auto.pos_tol, auto.rot_tol, pose=True) is first  # cached
    with torch.no_grad():  # the net changes in place: the twin is rebuilt (and now refused)
        g = torch.Generator().manual_seed(2)
        model.control_net.add_(1e-3 * torch.randn(model.control_net.shape, generator=g, dtype=F64))
    assert tt_twin(model, auto.limits, auto.pos_tol, auto.rot_tol, pose=True) is None


def test_small_models_other_models_and_bad_option(arm6):
    arm2 = load("paper_2r")
    small = _fit(arm2, "position")
    s = DampedLeastSquaresIK(small, joint_limits=arm2)
    assert tt_twin(small, s.limits, 1e-3, 1e-2, pose=False) is None  # 9 control points
    chain = ChainModel(arm6, "pose")
    s = DampedLeastSquaresIK(chain, joint_limits=arm6)
    assert tt_twin(chain, s.limits, 1e-3, 1e-2, pose=True) is None
    with pytest.raises(ValueError, match="surrogate must be 'auto' or 'none'"):
        DampedLeastSquaresIK(small, joint_limits=arm2, surrogate="tt")


def test_twin_polar_steps_follow_the_measured_orthonormality(arm6, pose6):
    """One Newton-Schulz step on an exact twin's rotation block (orthonormal to round-off on
    the probes), two when the block is far enough from orthonormal for one step to matter."""
    from kbmap_torch.ik._surrogate import TwinCheck

    solver = DampedLeastSquaresIK(pose6, joint_limits=arm6)
    chk = tt_twin(pose6, solver.limits, 1e-3, 1e-2, pose=True)
    assert chk is not None and chk.orth_dev < 1e-9
    assert chk.polar_steps(1e-2) == 1
    # one step leaves ~0.375 dev²: 0.375 * 1e-2² = 3.75e-5 > 1e-3 * 1e-2 -> two steps
    assert TwinCheck(None, 0.0, 0.0, 1e-2).polar_steps(1e-2) == 2
    assert TwinCheck(None, 0.0, 0.0, 1e-4).polar_steps(1e-2) == 1
    # the one-step error on a perturbed rotation is what the rule assumes
    g = torch.Generator().manual_seed(0)
    r = torch.linalg.qr(torch.randn(3, 3, generator=g, dtype=F64))[0]
    e = torch.randn(3, 3, generator=g, dtype=F64)
    x = r @ (torch.eye(3, dtype=F64) + 1e-3 * (e + e.T) / 2)
    dev = float((x.mT @ x - torch.eye(3, dtype=F64)).abs().max())
    from kbmap_torch import so3

    err = float((so3.polar_newton_schulz(x, iterations=1) - so3.project(x)).abs().max())
    assert err <= 0.375 * dev**2 * 3  # within a small factor of the model (norm vs entries)
