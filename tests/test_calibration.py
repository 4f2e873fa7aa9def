"""Structured re-calibration: tool offsets and base transforms by control-net algebra.

Ground truth: closed-form DH kinematics (tests/reference.py) composed with the tool / base
transforms written out directly.
"""

from __future__ import annotations

import functools
import math

import pytest
import torch
from reference import box, dh_fk, pose12
from truth import Truth, random_rigid

from kbmap_torch import KBMapLayer
from kbmap_torch.calibration import (
    fit_base_transform,
    fit_tool_offset,
    with_base_transform,
    with_tool_offset,
)

F64 = torch.float64
# A 4R arm with offsets and non-right twists, so no entry of the pose is trivially zero.
ARM4 = {"a": [0.1, 0.3, 0.05, 0.12], "d": [0.2, 0.04, -0.1, 0.08], "alpha": [1.2, -0.4, 0.9, 2.0]}


def gen(seed: int = 0) -> torch.Generator:
    return torch.Generator().manual_seed(seed)


def fk4(theta: torch.Tensor) -> torch.Tensor:
    return dh_fk(theta, ARM4["a"], ARM4["d"], ARM4["alpha"])


def whole_range(n: int, seed: int) -> torch.Tensor:
    return box(n, 4, math.pi, gen(seed))


def random_rotation(seed: int) -> torch.Tensor:
    q, r = torch.linalg.qr(torch.randn(3, 3, generator=gen(seed), dtype=F64))
    q = q * torch.sign(torch.diagonal(r))
    return q if torch.det(q) > 0 else -q


def rigid(seed: int) -> torch.Tensor:
    t = torch.eye(4, dtype=F64)
    t[:3, :3] = random_rotation(seed)
    t[:3, 3] = torch.randn(3, generator=gen(seed + 100), dtype=F64)
    return t


# Built once per process, not per pytest session: scripts/mutation.py forks each mutant's test
# run from a process that already ran them. Built by layer / fit code and the test's own DH
# chain only, which the "calibration" mutation group does not mutate.
@pytest.fixture(scope="module")
def pose_model() -> KBMapLayer:
    return _pose_model()


@functools.cache
def _pose_model() -> KBMapLayer:
    """Exact 12-output model of ARM4 (fitted from whole-range samples)."""
    m = KBMapLayer("RRRR", 12, dtype=F64)
    theta = whole_range(200, 1)
    m.fit_exact(theta, pose12(fk4(theta)))
    test = whole_range(300, 2)
    assert float((m(test).detach() - pose12(fk4(test))).abs().max()) < 1e-10
    return m


def pred(model: KBMapLayer, theta: torch.Tensor) -> torch.Tensor:
    with torch.no_grad():
        return model(theta)


# ----------------------------------------------------------------------------- sanity
@pytest.mark.parametrize(
    "layer",
    [
        KBMapLayer("RRR", 3, dtype=F64),
        KBMapLayer("RR", 3, basis="bezier", alpha=0.5, dtype=F64),
        KBMapLayer("RPR", 3, prismatic_limits=[(0.0, 0.4)], dtype=F64),
        KBMapLayer("RP", 3, prismatic_limits=[(-1.0, 1.0)], prismatic="quadratic", dtype=F64),
    ],
)
def test_features_are_a_partition_of_unity(layer: KBMapLayer) -> None:
    # with_base_transform translates every control point; that is exact only because of this.
    theta = box(200, layer.n_joints, 3.0, gen(3))
    torch.testing.assert_close(
        layer.features(theta).sum(-1), torch.ones(200, dtype=F64), rtol=0, atol=1e-13
    )


# ----------------------------------------------------------------------------- tool
def test_with_tool_offset_point_equals_the_tool_fk_on_the_whole_range(pose_model) -> None:
    t = torch.tensor([0.07, -0.2, 0.31], dtype=F64)
    test = whole_range(500, 4)
    tf = fk4(test)
    tool_pos = tf[..., :3, 3] + (tf[..., :3, :3] @ t)
    pos_model = with_tool_offset(pose_model, t, outputs="position")
    assert pos_model.out_features == 3 and pos_model.get_config()["joint_types"] == "RRRR"
    assert float((pred(pos_model, test) - tool_pos).norm(dim=-1).max()) < 1e-10
    full = with_tool_offset(pose_model, t)
    assert full.out_features == 12
    ref = pose12(tf).clone()
    ref[:, :3] = tool_pos  # same rotation, translated frame
    assert float((pred(full, test) - ref).abs().max()) < 1e-10


def test_with_tool_transform_equals_fk_times_the_tool(pose_model) -> None:
    tool = rigid(5)
    test = whole_range(500, 6)
    ref = pose12(fk4(test) @ tool)
    model = with_tool_offset(pose_model, tool)
    assert float((pred(model, test) - ref).abs().max()) < 1e-10
    pos = with_tool_offset(pose_model, tool, outputs="position")
    assert float((pred(pos, test) - ref[:, :3]).norm(dim=-1).max()) < 1e-10


def test_with_tool_offset_keeps_dtype_and_leaves_the_model_alone() -> None:
    m = KBMapLayer("RR", 12, dtype=torch.float32)
    with torch.no_grad():
        m.control_net.normal_(generator=gen(7))
    before = m.control_net.detach().clone()
    out = with_tool_offset(m, torch.tensor([0.1, 0.0, 0.0]))
    assert out.dtype == torch.float32 and out is not m
    torch.testing.assert_close(m.control_net, before, rtol=0, atol=0)


@pytest.mark.parametrize("n", [1, 2])
def test_fit_tool_offset_is_exact_from_noise_free_samples(pose_model, n: int) -> None:
    t_true = torch.tensor([0.15, 0.02, -0.08], dtype=F64)
    theta = whole_range(n, 8)
    tf = fk4(theta)
    x = tf[..., :3, 3] + tf[..., :3, :3] @ t_true
    t = fit_tool_offset(pose_model, theta, x)
    assert t.shape == (3,)
    torch.testing.assert_close(t, t_true, rtol=0, atol=1e-10)


def test_fit_tool_offset_averages_noise(pose_model) -> None:
    t_true = torch.tensor([0.2, 0.0, 0.05], dtype=F64)
    theta = whole_range(2000, 9)
    tf = fk4(theta)
    x = tf[..., :3, 3] + tf[..., :3, :3] @ t_true
    x = x + 0.005 * torch.randn(x.shape, generator=gen(10), dtype=F64)  # 5 mm per axis
    t = fit_tool_offset(pose_model, theta.reshape(40, 50, 4), x.reshape(40, 50, 3))
    assert float((t - t_true).norm()) < 1e-3  # ~5 mm / sqrt(2000) per axis


def test_tool_offset_errors(pose_model) -> None:
    pos_model = KBMapLayer("RRRR", 3, dtype=F64)
    with pytest.raises(ValueError, match="needs a model with 12 outputs"):
        with_tool_offset(pos_model, torch.zeros(3, dtype=F64))
    with pytest.raises(ValueError, match="needs a model with 12 outputs"):
        fit_tool_offset(pos_model, torch.zeros(2, 4, dtype=F64), torch.zeros(2, 3, dtype=F64))
    with pytest.raises(ValueError, match=r"tool point \(3,\) or a tool transform \(4, 4\)"):
        with_tool_offset(pose_model, torch.zeros(2, dtype=F64))
    bad = torch.eye(4, dtype=F64)
    bad[:3, :3] = torch.diag(torch.tensor([1.0, 1.0, 2.0], dtype=F64))
    with pytest.raises(ValueError, match="not a rotation"):
        with_tool_offset(pose_model, bad)
    bad = torch.eye(4, dtype=F64)
    bad[3, 0] = 1.0
    with pytest.raises(ValueError, match="last row"):
        with_tool_offset(pose_model, bad)
    with pytest.raises(ValueError, match="NaN"):
        with_tool_offset(pose_model, torch.tensor([0.0, math.nan, 0.0], dtype=F64))
    with pytest.raises(ValueError, match="outputs"):
        with_tool_offset(pose_model, torch.zeros(3, dtype=F64), outputs="orientation")
    with pytest.raises(ValueError, match=r"positions: expected shape \(\.\.\., 3\)"):
        fit_tool_offset(pose_model, torch.zeros(2, 4, dtype=F64), torch.zeros(2, 2, dtype=F64))
    with pytest.raises(ValueError, match="same batch shape"):
        fit_tool_offset(pose_model, torch.zeros(2, 4, dtype=F64), torch.zeros(3, 3, dtype=F64))
    with pytest.raises(ValueError, match="at least 1 sample"):
        fit_tool_offset(pose_model, torch.zeros(0, 4, dtype=F64), torch.zeros(0, 3, dtype=F64))
    zero = KBMapLayer("RRRR", 12, dtype=F64)  # rotation part identically zero
    with pytest.raises(ValueError, match="do not determine t"):
        fit_tool_offset(zero, torch.zeros(2, 4, dtype=F64), torch.zeros(2, 3, dtype=F64))
    with pytest.raises(TypeError, match="KBMapLayer"):
        with_tool_offset(torch.nn.Linear(2, 2, device="meta"), torch.zeros(3))  # type: ignore[arg-type]


# ----------------------------------------------------------------------------- base
@pytest.mark.parametrize("outputs", [3, 12])
def test_fit_base_transform_recovers_a_random_rigid_transform(pose_model, outputs: int) -> None:
    model = (
        pose_model
        if outputs == 12
        else with_tool_offset(pose_model, torch.zeros(3, dtype=F64), outputs="position")
    )
    base = rigid(11)
    theta = whole_range(30, 12)
    x_cam = fk4(theta)[..., :3, 3] @ base[:3, :3].T + base[:3, 3]
    est = fit_base_transform(model, theta, x_cam)
    torch.testing.assert_close(est, base, rtol=0, atol=1e-10)


def test_fit_base_transform_with_noise_and_three_samples(pose_model) -> None:
    base = rigid(13)
    theta = whole_range(3, 14)
    x_cam = fk4(theta)[..., :3, 3] @ base[:3, :3].T + base[:3, 3]
    torch.testing.assert_close(
        fit_base_transform(pose_model, theta, x_cam), base, rtol=0, atol=1e-10
    )
    theta = whole_range(3000, 15)
    x_cam = fk4(theta)[..., :3, 3] @ base[:3, :3].T + base[:3, 3]
    x_cam = x_cam + 0.002 * torch.randn(x_cam.shape, generator=gen(16), dtype=F64)
    est = fit_base_transform(pose_model, theta, x_cam)
    assert float((est[:3, :3] - base[:3, :3]).abs().max()) < 1e-3
    assert float((est[:3, 3] - base[:3, 3]).norm()) < 1e-3
    # a proper rotation, not a reflection
    assert abs(float(torch.det(est[:3, :3])) - 1.0) < 1e-12


def test_with_base_transform_is_exact_on_the_whole_range(pose_model) -> None:
    base = rigid(17)
    test = whole_range(500, 18)
    ref = base @ fk4(test)
    moved = with_base_transform(pose_model, base)
    assert float((pred(moved, test) - pose12(ref)).abs().max()) < 1e-10
    pos = with_tool_offset(pose_model, torch.zeros(3, dtype=F64), outputs="position")
    moved_pos = with_base_transform(pos, base)
    assert moved_pos.out_features == 3
    assert float((pred(moved_pos, test) - ref[..., :3, 3]).norm(dim=-1).max()) < 1e-10


def test_fit_then_apply_base_transform_round_trip(pose_model) -> None:
    base = rigid(19)
    theta = whole_range(20, 20)
    x_cam = fk4(theta)[..., :3, 3] @ base[:3, :3].T + base[:3, 3]
    cam_model = with_base_transform(pose_model, fit_base_transform(pose_model, theta, x_cam))
    test = whole_range(200, 21)
    x_test = fk4(test)[..., :3, 3] @ base[:3, :3].T + base[:3, 3]
    assert float((pred(cam_model, test)[:, :3] - x_test).norm(dim=-1).max()) < 1e-9


def test_base_transform_errors(pose_model) -> None:
    theta = whole_range(5, 22)
    with pytest.raises(ValueError, match="at least 3 sample"):
        fit_base_transform(pose_model, theta[:2], torch.zeros(2, 3, dtype=F64))
    same = theta[:1].expand(5, 4)
    with pytest.raises(ValueError, match="collinear"):
        fit_base_transform(pose_model, same, torch.zeros(5, 3, dtype=F64))
    line = KBMapLayer("RRRR", 3, dtype=F64)
    with torch.no_grad():
        line.control_net[:, 0] = torch.linspace(0, 1, 81, dtype=F64)  # predictions on the x axis
    with pytest.raises(ValueError, match="collinear"):
        fit_base_transform(line, theta, torch.randn(5, 3, generator=gen(23), dtype=F64))
    with pytest.raises(ValueError, match="needs a model with 3 or 12 outputs"):
        fit_base_transform(KBMapLayer("RRRR", 6, dtype=F64), theta, torch.zeros(5, 3, dtype=F64))
    with pytest.raises(ValueError, match="needs a model with 3 or 12 outputs"):
        with_base_transform(KBMapLayer("RRRR", 6, dtype=F64), torch.eye(4, dtype=F64))
    with pytest.raises(ValueError, match=r"transform: expected shape \(4, 4\)"):
        with_base_transform(pose_model, torch.eye(3, dtype=F64))
    reflect = torch.diag(torch.tensor([1.0, 1.0, -1.0, 1.0], dtype=F64))
    with pytest.raises(ValueError, match="not a rotation"):
        with_base_transform(pose_model, reflect)
    with pytest.raises(ValueError, match=r"theta: expected shape \(\.\.\., 4\)"):
        fit_base_transform(pose_model, torch.zeros(5, 3, dtype=F64), torch.zeros(5, 3, dtype=F64))


# =============================================================================== calibrate()
# Ground truth: a perturbed copy of a shipped URDF chain (joint-origin twists incl. joint
# offsets), evaluated by an independent product of 4x4 matrices (pytorch-kinematics' FK of the
# nominal chain is checked against the same product), a random measurement frame and tool.
from kbmap_torch import DampedLeastSquaresIK, so3  # noqa: E402
from kbmap_torch.calibration import (  # noqa: E402
    CANDIDATES,
    Calibration,
    GravityLever,
    calibrate,
    check_poses,
    hand_eye,
)
from kbmap_torch.calibration.geometric import _Problem  # noqa: E402
from kbmap_torch.robots import load  # noqa: E402
from kbmap_torch.tensor_train import chain_geometry  # noqa: E402

GEO3 = ("registration", "geometric")


def test_nominal_product_matches_pytorch_kinematics() -> None:
    tr = Truth()
    th = tr.theta(20)
    assert (tr.fk(th, tr.geom.origins) - tr.robot.fk(th)).abs().max() < 1e-12


def test_hand_eye_is_exact_from_noise_free_poses() -> None:
    tr = Truth(1)
    th = tr.theta(12)
    a = tr.fk(th)
    b = tr.y @ a @ tr.x
    y, x = hand_eye(a, b)
    assert (y - tr.y).abs().max() < 1e-10 and (x - tr.x).abs().max() < 1e-10


def test_hand_eye_errors() -> None:
    tr = Truth(1)
    a = tr.fk(tr.theta(5))
    with pytest.raises(ValueError, match="at least 3"):
        hand_eye(a[:2], a[:2])
    # all rotations about one axis: the frame's rotation is not determined
    th = torch.zeros(6, 6, dtype=F64)
    th[:, 0] = torch.linspace(0.1, 1.0, 6, dtype=F64)
    a1 = tr.fk(th, tr.geom.origins)
    with pytest.raises(ValueError, match="one axis"):
        hand_eye(a1, a1)


@pytest.mark.parametrize("form", ["point", "points", "pose"])
def test_calibrate_recovers_held_out_measurements_to_the_noise_level(form: str) -> None:
    tr = Truth(2)
    noise = 2e-4
    th, th_v, th_t = tr.theta(50), tr.theta(25), tr.theta(100)
    cal = calibrate(
        tr.robot,
        th,
        tr.measure(th, form, noise),
        validation=(th_v, tr.measure(th_v, form, noise)),
        methods=GEO3,
    )
    assert cal.method == "geometric" and cal.form == form and not cal.rejected
    truth = tr.measure(th_t, form, 0.0)
    pred = cal.predict(th_t)
    assert pred.shape == truth.shape
    if form == "pose":
        pos = (pred[:, :3, 3] - truth[:, :3, 3]).norm(dim=-1)
        rot = so3.angle_between(pred[:, :3, :3], truth[:, :3, :3])
        assert float(rot.pow(2).mean().sqrt()) < noise
    else:
        pos = (pred - truth).norm(dim=-1)
    # recovered to well below the noise of one measurement (sqrt(3) noise per point)
    assert float(pos.pow(2).mean().sqrt()) < noise, form
    reg = next(c for c in cal.candidates if c.name == "registration")
    geo = next(c for c in cal.candidates if c.name == "geometric")
    assert geo.position_rmse_mm < 0.2 * reg.position_rmse_mm
    # the estimated frame is the true one (the chain's redundancy with the first joint twist
    # leaves it determined only to the size of the perturbation)
    assert (cal.base_transform[:3, 3] - tr.y[:3, 3]).norm() < 0.02
    ev = cal.errors(th_t, tr.measure(th_t, form, noise))
    assert ev["n"] == 100 and ev["position_rmse_mm"] < 2.0 * math.sqrt(3) * noise * 1e3


def test_an_injected_outlier_is_named_and_harmless() -> None:
    tr = Truth(3)
    th, th_v = tr.theta(50), tr.theta(30)
    y, y_v = tr.measure(th, "points", 1e-4), tr.measure(th_v, "points", 1e-4)
    bad = y.clone()
    bad[17] = bad[17, [1, 0, 2]]  # two markers swapped
    kw = {"validation": (th_v, y_v), "methods": ("registration", "joint offsets")}
    cal = calibrate(tr.robot, th, bad, **kw)
    clean = calibrate(tr.robot, torch.cat([th[:17], th[18:]]), torch.cat([y[:17], y[18:]]), **kw)
    assert cal.rejected == (17,) and "17" in str(cal)
    t = tr.theta(50)
    assert (cal.predict(t) - clean.predict(t)).abs().max() < 1e-9


def test_a_validation_outlier_is_named_and_does_not_steer_the_choice(tmp_path) -> None:
    tr = Truth(3)
    th, th_v = tr.theta(50), tr.theta(30)
    y, y_v = tr.measure(th, "points", 1e-4), tr.measure(th_v, "points", 1e-4)
    bad_v = y_v.clone()
    bad_v[4] = bad_v[4, [1, 0, 2]]  # two markers swapped in a validation row
    kw = {"methods": ("registration", "joint offsets")}
    cal = calibrate(tr.robot, th, y, validation=(th_v, bad_v), **kw)
    keep = [i for i in range(30) if i != 4]
    clean = calibrate(tr.robot, th, y, validation=(th_v[keep], y_v[keep]), **kw)
    assert cal.validation_rejected == (4,) and cal.rejected == ()
    assert "rejected validation data rows" in str(cal) and "4 (" in str(cal)
    assert [c.position_rmse_mm for c in cal.candidates] == pytest.approx(
        [c.position_rmse_mm for c in clean.candidates], rel=1e-12
    )
    assert cal.method == clean.method
    cal.save(tmp_path / "c.pt")
    assert Calibration.load(tmp_path / "c.pt").validation_rejected == (4,)


def test_same_seed_same_result_and_cross_validation() -> None:
    tr = Truth(4)
    th = tr.theta(24)
    y = tr.measure(th, "point", 1e-4)
    kw: dict = {"methods": ("registration", "joint offsets"), "folds": 4}
    a, b = calibrate(tr.robot, th, y, seed=3, **kw), calibrate(tr.robot, th, y, seed=3, **kw)
    c = calibrate(tr.robot, th, y, seed=4, **kw)
    assert a.selected_on == "4-fold region CV" and a.method == "joint offsets"
    # the same up to round-off (CPU reductions may depend on memory alignment)
    assert [x.position_rmse_mm for x in a.candidates] == pytest.approx(
        [x.position_rmse_mm for x in b.candidates], rel=1e-9
    )
    assert torch.allclose(a.predict(th), b.predict(th), rtol=0, atol=1e-12)
    assert a.method == b.method and a.rejected == b.rejected
    assert [x.errors_mm for x in a.candidates] != [x.errors_mm for x in c.candidates]
    assert len(a.candidates[0].errors_mm) == 24


def test_save_load_round_trip_with_compliance(tmp_path) -> None:
    tr = Truth(5)
    th, th_v = tr.theta(40), tr.theta(20)
    cal = calibrate(
        tr.robot,
        th,
        tr.measure(th, "pose", 1e-4),
        validation=(th_v, tr.measure(th_v, "pose", 1e-4)),
        methods=("geometric + compliance",),
    )
    path = tmp_path / "cal.pt"
    cal.save(path)
    back = Calibration.load(path)
    t = tr.theta(10)
    assert torch.equal(back.predict(t), cal.predict(t))
    assert str(back) == str(cal) and back.method == "geometric + compliance"
    assert torch.equal(back.base_transform, cal.base_transform)
    raw = torch.load(path, weights_only=True)  # plain data only
    assert raw["format"].startswith("kbmap_torch.calibration")
    (tmp_path / "junk.pt").write_bytes(b"not a file")
    with pytest.raises(ValueError, match="calibration file"):
        Calibration.load(tmp_path / "junk.pt")


def test_ik_on_the_calibrated_model_reaches_targets_in_the_measurement_frame() -> None:
    tr = Truth(6)
    th, th_v = tr.theta(50), tr.theta(20)
    cal = calibrate(
        tr.robot,
        th,
        tr.measure(th, "point", 0.0),
        validation=(th_v, tr.measure(th_v, "point", 0.0)),
        methods=("joint offsets", "geometric"),
    )
    goal = tr.theta(8)
    targets = tr.measure(goal, "point", 0.0)  # camera-frame targets
    ik = DampedLeastSquaresIK(cal.model, joint_limits=tr.robot.limits, pos_tol=1e-5)
    res = ik.solve(targets)
    assert bool(res.converged.all())
    # the real (perturbed) robot at the solution reaches the target in the camera frame
    reached = tr.measure(res.q, "point", 0.0)
    assert float((reached - targets).norm(dim=-1).max()) < 1e-4


def test_compliant_model_jacobian_and_lever() -> None:
    tr = Truth(7)
    th = tr.theta(6)
    lever = GravityLever(tr.geom, torch.tensor([0.0, 0.0, 0.1], dtype=F64))
    tau = lever(th)
    # joint 1 of a UR5 is vertical: no gravity lever about it
    assert float(tau[:, 0].abs().max()) < 1e-12 and float(tau[:, 1].abs().max()) > 1e-3
    from kbmap_torch.calibration import CompliantModel
    from kbmap_torch.tensor_train import TensorTrainKBMap

    tt = TensorTrainKBMap.from_robot(tr.robot, "pose", dtype=F64)
    model = CompliantModel(tt, lever, torch.full((6,), 0.05, dtype=F64))
    f, jac = model.forward_and_jacobian(th)
    ref = torch.func.vmap(torch.func.jacfwd(lambda t: model.model(model.corrected(t[None]))[0]))(th)
    assert (jac - ref).abs().max() < 1e-10 and (f - model(th)).abs().max() == 0


def test_analytic_jacobian_matches_autograd_reference() -> None:
    g = gen(8)
    for name in ("ur5", "stanford"):  # stanford: a prismatic joint (scale parameter)
        robot = load(name)
        geom = chain_geometry(robot)
        lo, hi = robot.limits
        th = lo + (hi - lo) * torch.rand(15, lo.numel(), generator=g, dtype=F64)
        lever = GravityLever(geom, torch.tensor([0.01, 0.02, 0.1], dtype=F64))
        for form in ("pose", "points"):
            if form == "pose":
                y = torch.stack([random_rigid(g) for _ in range(15)])
                tool0 = random_rigid(g, 0.1)
            else:
                y = torch.randn(15, 2, 3, generator=g, dtype=F64)
                tool0 = torch.randn(2, 3, generator=g, dtype=F64)
            for twists in ("none", "offsets", "full"):
                prob = _Problem(
                    geom,
                    th,
                    y,
                    form,
                    base0=random_rigid(g),
                    tool0=tool0,
                    fit_base=True,
                    twists=twists,
                    lever=lever if twists == "full" else None,
                    ridge=1e-3,
                    weights=None,
                    rot_length=0.6,
                )
                x = 1e-2 * torch.randn(prob.n, generator=g, dtype=F64)
                _, jac = prob.residual_and_jacobian(x)
                assert jac is not None
                assert (jac - prob.residual_jacobian_reference(x)).abs().max() < 1e-12


def test_calibrate_bad_input_is_a_clear_error() -> None:
    tr = Truth(9)
    th = tr.theta(20)
    y = tr.measure(th, "pose", 0.0)
    quick = {"methods": ("registration",), "folds": 2}
    with pytest.raises(ValueError, match=r"row\(s\) \[4\]"):
        yy = tr.measure(th, "point", 0.0)
        yy[4, 1] = float("nan")
        calibrate(tr.robot, th, yy, **quick)
    with pytest.raises(ValueError, match="row 3 is not a rigid transform"):
        yb = y.clone()
        yb[3, :3, :3] *= 1.1
        calibrate(tr.robot, th, yb, **quick)
    with pytest.raises(ValueError, match="expected .* got shape"):
        calibrate(tr.robot, th, torch.zeros(20, 2), **quick)
    with pytest.raises(ValueError, match="theta has 19 rows"):
        calibrate(tr.robot, th[:19], y, **quick)
    with pytest.raises(ValueError, match="6 joints"):
        calibrate(tr.robot, th[:, :5], y, **quick)
    with pytest.raises(ValueError, match="frame"):
        calibrate(tr.robot, th, y, frame="camera")
    with pytest.raises(ValueError, match="methods"):
        calibrate(tr.robot, th, y, methods=("magic",))
    with pytest.raises(ValueError, match="folds"):
        calibrate(tr.robot, th, y, folds=1)
    with pytest.raises(ValueError, match="tool"):
        calibrate(tr.robot, th, y, tool=torch.zeros(3), **quick)
    with pytest.raises(ValueError, match="form"):
        calibrate(tr.robot, th, y, validation=(th, tr.measure(th, "point", 0.0)), **quick)
    with pytest.raises(ValueError, match="at least 3"):
        calibrate(tr.robot, th[:2], y[:2], **quick)
    with pytest.raises(ValueError, match="not a rigid"):
        check_poses(torch.zeros(2, 4, 4))


def test_too_few_samples_skip_candidates_with_a_note() -> None:
    tr = Truth(10)
    th = tr.theta(4)
    y = tr.measure(th, "point", 0.0)
    cal = calibrate(
        tr.robot, th, y, validation=(th, y), methods=("registration", "joint offsets", "geometric")
    )
    notes = {c.name: c.note for c in cal.candidates}
    assert notes["registration"] == "" and "parameters" in notes["joint offsets"]
    assert "skipped" in str(cal)
    with pytest.raises(ValueError, match="no candidate"):
        calibrate(tr.robot, th[:3], y[:3], validation=(th, y), methods=("joint offsets",))


def test_known_frame_and_tool_guess_and_progress(capsys: pytest.CaptureFixture[str]) -> None:
    tr = Truth(11)
    th = tr.theta(30)
    t = tr.fk(th, tr.geom.origins) @ tr.x  # the nominal robot, measured in the base frame
    cal = calibrate(
        tr.robot,
        th,
        t,
        frame="base",
        tool=tr.x,
        methods=("joint offsets",),
        folds=3,
        progress=True,
    )
    assert torch.equal(cal.base_transform, torch.eye(4, dtype=F64))
    assert (cal.predict(th) - t).abs().max() < 1e-8
    assert "calibrate" in capsys.readouterr().err
    assert set(CANDIDATES) >= {c.name for c in cal.candidates}


# =============================================================================== CLI
def test_cli_calibrate_and_eval_on_the_shipped_csvs(tmp_path, capsys) -> None:
    from pathlib import Path

    from kbmap_torch.calibration import read_measurements
    from kbmap_torch.cli import main

    data = Path(__file__).resolve().parents[1] / "kbmap_torch" / "datasets"
    fr3 = str(data / "franka_fr3" / "calib_data.csv")
    out = tmp_path / "cal.pt"
    quick = ["--methods", "registration,joint offsets", "--folds", "2", "--no-progress"]
    argv = ["calibrate", "--robot", "panda", "--data", fr3, "--measure", "pose"]
    assert main(argv + ["--columns", "cam_T", "-o", str(out)] + quick) == 0
    text = capsys.readouterr().out
    assert "registration" in text and "* joint offsets" in text
    cal = Calibration.load(out)
    assert cal.metadata["columns"][:3] == ["cam_T_03", "cam_T_13", "cam_T_23"]
    assert main(["eval", "--model", str(out), "--data", fr3, "--json"]) == 0
    res = __import__("json").loads(capsys.readouterr().out)
    th, meas, _ = read_measurements(fr3, "pose", n_joints=7, columns="cam_T")
    assert res["n"] == 114 and res["position_rmse_mm"] == pytest.approx(
        cal.errors(th, meas)["position_rmse_mm"]
    )
    # bad input: one line, exit status 1
    assert main(argv + ["-o", str(out)] + quick) == 1
    assert "R00" in capsys.readouterr().err
    # TIAGo mocap files: 4-marker body, choose on the validation session
    try:
        from kbmap_torch.datasets.tiago_mocap import END_LINK, ROOT_LINK, find_tiago_urdf

        urdf = str(find_tiago_urdf())
    except FileNotFoundError:
        return
    ti = data / "tiago_mocap"
    argv = ["calibrate", "--urdf", urdf, "--end-link", END_LINK, "--root-link", ROOT_LINK]
    argv += ["--data", str(ti / "qualisys_2021-11-30_static_postures.csv")]
    argv += ["--validation", str(ti / "qualisys_2021-11-26_static_postures.csv")]
    assert main(argv + ["--measure", "points", "-o", str(out)] + quick) == 0
    assert "4 points" in capsys.readouterr().out


def test_progress_reaches_its_total_when_a_ridge_sweep_stops_early(
    monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    import re
    import sys

    monkeypatch.setitem(sys.modules, "tqdm.auto", None)  # the plain-lines fallback
    tr = Truth(5)
    th = tr.theta(60)
    y = tr.measure(th, "point", 5e-3)  # noisy: the geometric ridge sweep stops early
    calibrate(tr.robot, th, y, methods=("registration", "geometric"), folds=2, progress=True)
    lines = [ln for ln in capsys.readouterr().err.splitlines() if "] calibrate:" in ln]
    assert all(re.match(r"^\[\d\d:\d\d:\d\d\] calibrate: ", ln) for ln in lines)  # timestamped
    counts = [tuple(map(int, re.search(r"calibrate: (\d+)/(\d+)", ln).groups())) for ln in lines]
    assert any("stopped" in ln for ln in lines)  # the early stop happened and was counted
    assert counts[-1][0] == counts[-1][1]  # the last line is the total
    assert all(a <= b for (a, _), (b, _) in zip(counts, counts[1:], strict=False))
