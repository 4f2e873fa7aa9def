"""TensorTrainKBMap: exactness against pytorch-kinematics / closed-form DH, fits from few samples.

Ground truths: the shipped arms' pytorch-kinematics chains (``Robot.position``/``pose_features``)
and the closed-form DH of ``tests/reference.py``; the dense ``KBMapLayer`` feature matrix for
``to_dense``; ``torch.func.jacrev`` for the analytic Jacobians. All float64 and seeded.
"""

from __future__ import annotations

import math
import warnings

import numerics
import pytest
import torch
from reference import PAPER_6R, URDF_RRPR, box, dh_fk

from kbmap_torch import KBMapDtypeError, KBMapLayer
from kbmap_torch.robots import load, load_urdf
from kbmap_torch.sampling import joint_noise, theta_in
from kbmap_torch.tensor_train import TensorTrainKBMap, TTFitReport
from kbmap_torch.tensor_train._fit import _LM, _Problem, _single_thread

F64 = torch.float64


def gen(seed: int = 0) -> torch.Generator:
    return torch.Generator().manual_seed(seed)


def whole_range(robot, n: int, seed: int = 1) -> torch.Tensor:
    """Uniform over [-π, π] for revolute joints (the whole circle), the limits for prismatic."""
    g = gen(seed)
    th = (2 * torch.rand(n, robot.n_joints, generator=g, dtype=F64) - 1) * math.pi
    for k, t in enumerate(robot.joint_types):
        if t == "prismatic":
            lo, hi = float(robot.lower[k]), float(robot.upper[k])
            th[:, k] = lo + (hi - lo) * torch.rand(n, generator=g, dtype=F64)
    return th


def in_limits(robot, n: int, seed: int = 0) -> torch.Tensor:
    g = gen(seed)
    u = torch.rand(n, robot.n_joints, generator=g, dtype=F64)
    return robot.lower + (robot.upper - robot.lower) * u


def tt_tol(model: TensorTrainKBMap, dtype: torch.dtype = F64) -> float:
    """Two evaluations of a train's product (another order or factorisation, or a chain's
    product): Higham's product bound ``γ · |L| Π_k |C_k| |R|`` with ``|C_k| ≤ Σ_j |G_k[j]|``
    (|cos|, |sin| ≤ 1; prismatic features within the limits, ≤ 1), 8 roundings per joint
    (a 4-term product sum and the 3-term feature mix), on the largest entry of that product."""
    m = model.left.detach().to(F64).abs()
    for core in model.cores:
        m = m @ core.detach().to(F64).abs().sum(0)
    scale = float((m @ model.right.detach().to(F64).abs()).max())
    return numerics.roundoff(max(scale, 1.0), ops=8 * (len(model.cores) + 1), dtype=dtype)


def random_tt(
    joint_types: str, out: int = 3, layout: str = "auto", seed: int = 0
) -> TensorTrainKBMap:
    """A TT with random (non-rigid) cores: exercises every entry, not just rigid structure."""
    pri = sum(t == "P" for t in joint_types)
    m = TensorTrainKBMap(
        joint_types, out, layout=layout, prismatic_limits=[(-0.2, 0.5)] * pri or None, dtype=F64
    )
    g = gen(seed)
    with torch.no_grad():
        for p in m.parameters():
            p.copy_(torch.randn(p.shape, generator=g, dtype=F64) * 0.6)
    return m


# ----------------------------------------------------------------------------- from_robot
@pytest.mark.parametrize("name", ["paper_6r", "puma560", "ur5", "iiwa14", "panda", "stanford"])
@pytest.mark.parametrize("outputs", ["position", "pose"])
def test_from_robot_equals_the_pk_chain_over_the_whole_range(name: str, outputs: str) -> None:
    robot = load(name)
    model = TensorTrainKBMap.from_robot(robot, outputs, dtype=F64)
    th = whole_range(robot, 2000)
    ref = robot.position(th) if outputs == "position" else robot.pose_features(th)
    n_boundary = 3 * 4 + (4 if outputs == "position" else 16)  # left (3, 4), right (4, q)
    assert model.num_parameters == n_boundary + sum(16 * n for n in model.sizes)
    # the train and pk's chain: two evaluations of one product of rigid transforms
    assert (model(th) - ref).abs().max() <= 2 * tt_tol(model)


def test_from_robot_accepts_a_pk_serial_chain_with_a_prismatic_joint() -> None:
    import pytorch_kinematics as pk

    chain = pk.build_serial_chain_from_urdf(URDF_RRPR.encode(), "tool").to(dtype=F64)
    model = TensorTrainKBMap.from_robot(chain, "pose", dtype=F64)
    assert model.joint_codes == "RRPR"
    lo, hi = chain.get_joint_limits()
    assert model.prismatic_limits == ((lo[2], hi[2]),)
    g = gen(3)
    th = (2 * torch.rand(500, 4, generator=g, dtype=F64) - 1) * math.pi
    th[:, 2] = torch.rand(500, generator=g, dtype=F64) * 0.4 - 0.1  # beyond the limits too
    ref = chain.forward_kinematics(th).get_matrix()
    out = model(th)
    # (prismatic joint up to 0.3 beyond its limits: its feature stays ≤ 2, hence 2x)
    tol = 2 * tt_tol(model)
    assert (out[:, :3] - ref[:, :3, 3]).abs().max() <= tol
    assert (out[:, 3:] - ref[:, :3, :3].reshape(-1, 9)).abs().max() <= tol
    # via a Robot (origins rebuilt in float64, so ~1e-7 from the float32-origin pk chain):
    # compared against that Robot's own chain
    robot = load_urdf(URDF_RRPR, "tool")
    model = TensorTrainKBMap.from_robot(robot, "pose", dtype=F64)
    assert (model(th) - robot.pose_features(th)).abs().max() <= 2 * tt_tol(model)


def test_from_robot_tool_points_and_position_against_closed_form_dh() -> None:
    from kbmap_torch.robots import dh_urdf

    robot = load_urdf(dh_urdf(**PAPER_6R), "tool0")
    tool = torch.tensor([[0.05, -0.02, 0.1], [0.0, 0.0, 0.0]], dtype=F64)
    model = TensorTrainKBMap.from_robot(robot, "points", tool=tool, dtype=F64)
    th = box(300, 6, math.pi, gen(2))
    t = dh_fk(th, **PAPER_6R)
    pts = t[:, None, :3, :3] @ tool[None, :, :, None]
    pts = pts[..., 0] + t[:, None, :3, 3]  # (B, 2, 3)
    # pk parses the URDF's origins and twists in float32: each link offset is off by u32·|o|
    # and each twist by u32·|α|, which the lever arm (≤ the reach) carries to the point; the
    # first-order sum over the links (tool point included), with the stated margin
    u32 = numerics.unit_roundoff(torch.float32)
    lengths = sum(map(abs, PAPER_6R["a"])) + sum(map(abs, PAPER_6R["d"]))
    reach = lengths + float(tool.norm(dim=-1).max())
    twists = sum(map(abs, PAPER_6R["alpha"]))
    tol = numerics.MARGIN * u32 * (reach + twists * reach)
    assert (model(th) - pts.reshape(-1, 6)).abs().max() <= tol
    single = TensorTrainKBMap.from_robot(robot, "position", tool=tool[0], dtype=F64)
    assert (single(th) - pts[:, 0]).abs().max() <= tol


# ----------------------------------------------------------------------------- evaluation
@pytest.mark.parametrize(
    ("out", "layout"), [(3, "vector"), (5, "vector"), (12, "pose"), (6, "points")]
)
@pytest.mark.parametrize("batch", [(), (1,), (3, 1, 2)])
def test_jacobian_matches_jacrev(out: int, layout: str, batch: tuple[int, ...]) -> None:
    model = random_tt("RRPRR", out, layout)
    g = gen(4)
    th = (2 * torch.rand(batch + (5,), generator=g, dtype=F64) - 1) * 3.0
    value, jac = model.forward_and_jacobian(th)
    assert value.shape == batch + (out,)
    assert jac.shape == batch + (out, 5)
    flat = th.reshape(-1, 5)
    ref = torch.func.vmap(torch.func.jacrev(lambda t: model(t)))(flat)
    # (the derivative features |sin|, |cos| ≤ 1 too: the same product bound; angles to ±3)
    assert (jac.reshape(-1, out, 5) - ref).abs().max() <= tt_tol(model)
    assert (model.jacobian(th) - jac).abs().max() == 0
    assert (model(th) - value).abs().max() <= tt_tol(model)


@pytest.mark.parametrize("basis", ["spline", "bezier"])
@pytest.mark.parametrize(
    ("joints", "out", "layout"), [("RRPR", 3, "vector"), ("RPRR", 12, "pose"), ("RRR", 6, "points")]
)
def test_to_dense_is_exact_for_arbitrary_cores(
    basis: str, joints: str, out: int, layout: str
) -> None:
    model = random_tt(joints, out, layout, seed=5)
    dense = model.to_dense(basis=basis, alpha=0.9)
    assert dense.num_control_points == 3 ** joints.count("R") * 2 ** joints.count("P")
    th = box(400, len(joints), math.pi, gen(6))
    th[:, [k for k, t in enumerate(joints) if t == "P"]] = torch.rand(
        400, joints.count("P"), generator=gen(7), dtype=F64
    )
    # against the dense reference path (features @ control net), not dense.forward alone
    ref = dense.features(th) @ dense.control_net
    tol = tt_tol(model) + numerics.contraction(dense.features(th), dense.control_net)
    assert (model(th) - ref).abs().max() <= tol


def test_from_dense_round_trip_and_truncation() -> None:
    robot = load("stanford")
    nominal = TensorTrainKBMap.from_robot(robot, "pose", dtype=F64)
    dense = nominal.to_dense()
    back = TensorTrainKBMap.from_dense(dense)
    th = whole_range(robot, 1000)
    assert (back(th) - robot.pose_features(th)).abs().max() < 1e-11
    # an arbitrary rank-4 train is recovered exactly, a rank-2 truncation is not
    model = random_tt("RRPR", 3, seed=8)
    d2 = model.to_dense()
    th = box(500, 4, math.pi, gen(9))
    assert (TensorTrainKBMap.from_dense(d2, rank=4)(th) - model(th)).abs().max() < 1e-10
    with pytest.warns(UserWarning, match="truncation discards"):
        truncated = TensorTrainKBMap.from_dense(d2, rank=2)
    assert (truncated(th) - model(th)).abs().max() > 1e-3


def test_from_dense_of_a_least_squares_kbmap_of_a_rigid_chain_is_exact() -> None:
    """A dense KB-Map fitted from ≥ 3^d samples (not built from cores) has TT rank ≤ 4."""
    dh = {k: v[:4] for k, v in PAPER_6R.items()}
    th = theta_in(math.pi / 2, 120, 4, gen(10))
    layer = KBMapLayer("RRRR", 3, dtype=F64)
    layer.fit_exact(th, dh_fk(th, **dh)[:, :3, 3])
    tt = TensorTrainKBMap.from_dense(layer, rank=4)
    test = box(1000, 4, math.pi, gen(11))
    assert (tt(test) - dh_fk(test, **dh)[:, :3, 3]).abs().max() < 1e-8


def test_dtype_casting_and_module_plumbing() -> None:
    robot = load("stanford")
    m64 = TensorTrainKBMap.from_robot(robot, "position", dtype=F64)
    m32 = TensorTrainKBMap.from_robot(robot, "position", dtype=torch.float32)
    th = whole_range(robot, 200)
    assert m32(th).dtype == torch.float32
    # float32 evaluation (the train's product bound in float32) plus the input cast (u32·π per
    # joint through the slope)
    slope = float(m64.jacobian(th).detach().abs().sum(-1).max())
    tol = tt_tol(m64, torch.float32) + slope * numerics.roundoff(math.pi, 1, torch.float32)
    assert (m32(th).double() - m64(th)).abs().max() <= tol
    back = m32.double()
    assert back.prismatic_center.dtype == F64
    assert back.prismatic_center.item() == (0.3048 + 1.27) / 2  # re-derived, not float32-rounded
    state = m64.state_dict()
    # parameters plus the layout (extra state, refused on mismatch: issue 13)
    assert set(state) == {"left", "right", "_extra_state"} | {f"cores.{k}" for k in range(6)}
    fresh = TensorTrainKBMap(**m64.get_config(), dtype=F64)
    fresh.load_state_dict(state)
    assert (fresh(th) - m64(th)).abs().max() == 0


def test_bad_inputs_raise_value_errors() -> None:
    m = random_tt("RRP")
    with pytest.raises(ValueError, match=r"expected shape \(\.\.\., 3\)"):
        m(torch.zeros(4, 2, dtype=F64))
    with pytest.raises(KBMapDtypeError, match="floating"):
        m(torch.zeros(4, 3, dtype=torch.int64))
    with pytest.raises(ValueError, match="NaN"):
        m(torch.tensor([[0.0, float("nan"), 0.0]], dtype=F64))
    with pytest.raises(ValueError, match="rank"):
        TensorTrainKBMap("RR", rank=0)
    with pytest.raises(ValueError, match="layout"):
        TensorTrainKBMap("RR", 3, layout="matrix")
    with pytest.raises(ValueError, match="out_features=12"):
        TensorTrainKBMap("RR", 3, layout="pose")
    with pytest.raises(ValueError, match="3 \\* n_points"):
        TensorTrainKBMap("RR", 4, layout="points")
    with pytest.raises(ValueError, match="prismatic_limits"):
        TensorTrainKBMap("RP", prismatic_limits=[(1.0, 0.0)])
    with pytest.raises(ValueError, match="unknown joint type"):
        TensorTrainKBMap("RX")
    with pytest.raises(ValueError, match="layout='pose'"):
        m.pose(torch.zeros(3, dtype=F64))
    th = torch.zeros(10, 3, dtype=F64)
    with pytest.raises(ValueError, match="target: expected shape"):
        m.fit(th, torch.zeros(10, 2, dtype=F64))
    with pytest.raises(ValueError, match="samples"):
        m.fit(th, torch.zeros(9, 3, dtype=F64))
    with pytest.raises(ValueError, match="ridge"):
        m.fit(th, torch.zeros(10, 3, dtype=F64), ridge=-1.0)
    with pytest.raises(ValueError, match="init"):
        m.fit(th, torch.zeros(10, 3, dtype=F64), init="zeros")
    with pytest.raises(ValueError, match="needs a prior"):
        m.fit(th, torch.zeros(10, 3, dtype=F64), init="prior")
    with pytest.raises(ValueError, match="prior has joints"):
        m.fit(th, torch.zeros(10, 3, dtype=F64), prior=random_tt("RRR"))
    with pytest.raises(ValueError, match="NaN"):
        m.fit(th, torch.full((10, 3), float("nan"), dtype=F64))
    with pytest.raises(ValueError, match="Robot or a pytorch_kinematics.SerialChain"):
        TensorTrainKBMap.from_robot("iiwa14")
    with pytest.raises(ValueError, match="outputs"):
        TensorTrainKBMap.from_robot(load("paper_2r"), "joint")
    with pytest.raises(ValueError, match="quadratic"):
        TensorTrainKBMap.from_dense(KBMapLayer("RP", prismatic="quadratic"))


# ----------------------------------------------------------------------------- fitting
def test_parameter_jacobian_of_the_solver_matches_autograd() -> None:
    model = random_tt("RPRR", 12, "points", seed=11)
    th = box(7, 4, 2.0, gen(12))
    th[:, 1] = torch.rand(7, generator=gen(13), dtype=F64)
    problem = _Problem(model, th, model(th).detach() + 0.1, None, None, 0.0)
    x = torch.randn(problem.n_params, generator=gen(14), dtype=F64)
    e, jac = problem.residual_and_jacobian(x)
    # residual and its parameter Jacobian: two evaluations of the train's product at the
    # parameters x (random normal, so the product bound on a train holding x)
    probe = random_tt("RPRR", 12, "points", seed=11)
    left, cores, right = problem.unpack(x)
    with torch.no_grad():
        probe.left.copy_(left)
        for c, v in zip(probe.cores, cores, strict=True):
            c.copy_(v)
        probe.right.copy_(right)
    tol = tt_tol(probe)
    assert (e - problem.residual(x)).abs().max() <= tol
    ref = torch.func.jacrev(problem.residual)(x)
    assert (jac - ref).abs().max() <= tol


@pytest.mark.parametrize(("name", "m"), [("iiwa14", 120), ("panda", 120), ("stanford", 100)])
def test_exact_recovery_from_few_samples_over_the_whole_range(name: str, m: int) -> None:
    """7-DoF arms from 120 samples (a dense KB-Map needs ≥ 3^7 = 2187): exact everywhere."""
    robot = load(name)
    th = in_limits(robot, m, seed=0)
    model = TensorTrainKBMap.from_robot(robot, "position", dtype=F64)  # layout and limits
    with torch.no_grad():
        for p in model.parameters():
            p.zero_()
    report = model.fit(th, robot.position(th), restarts=8, generator=gen(0))
    print(f"\n{name} m={m}: {report}")
    assert isinstance(report, TTFitReport)
    assert report.reached_tol and report.converged
    assert report.restarts_tried <= 8 and 0 <= report.best_restart < report.restarts_tried
    assert len(report.restart_rmse) == report.restarts_tried
    test = whole_range(robot, 20000, seed=3)
    err = float((model(test) - robot.position(test)).norm(dim=1).max().detach())
    print(f"{name}: whole-range max error {err:.2e} m")
    assert err < 1e-8


def test_exact_recovery_of_a_full_pose_model() -> None:
    robot = load("ur5")
    th = in_limits(robot, 40, seed=1)
    model = TensorTrainKBMap("RRRRRR", 12, dtype=F64)
    report = model.fit(th, robot.pose_features(th), restarts=8, generator=gen(1))
    assert report.reached_tol, str(report)
    test = whole_range(robot, 5000)
    assert (model(test) - robot.pose_features(test)).abs().max() < 1e-8


def test_fit_is_deterministic_for_a_seeded_generator() -> None:
    robot = load("paper_6r")
    th = in_limits(robot, 60, seed=2)
    y = robot.position(th)
    a = TensorTrainKBMap("RRRRRR", dtype=F64)
    b = TensorTrainKBMap("RRRRRR", dtype=F64)
    ra = a.fit(th, y, restarts=2, max_iterations=15, generator=gen(5))
    rb = b.fit(th, y, restarts=2, max_iterations=15, generator=gen(5))
    assert ra.restart_rmse == rb.restart_rmse
    for p, q in zip(a.parameters(), b.parameters(), strict=True):
        assert torch.equal(p, q)


def test_report_is_honest_when_the_budget_runs_out() -> None:
    robot = load("iiwa14")
    th = in_limits(robot, 120, seed=0)
    model = TensorTrainKBMap("RRRRRRR", dtype=F64)
    report = model.fit(th, robot.position(th), restarts=1, max_iterations=3, generator=gen(0))
    assert not report.converged and not report.reached_tol
    assert report.stop_reason == "max_iterations" and report.iterations == 3
    assert report.train_rmse > 1e-6
    # the written parameters are the reported fit
    res = model(th) - robot.position(th)
    # the same RMSE computed twice: an m·3-term sum of squares, relative γ_{3m}
    rmse = float(res.pow(2).mean().sqrt().detach())
    assert abs(rmse - report.train_rmse) <= numerics.roundoff(rmse, ops=3 * 120)


def test_warm_start_and_sample_weights() -> None:
    robot = load("stanford")
    th = in_limits(robot, 80, seed=4)
    y = robot.position(th).clone()
    y[0] += 1.0  # one corrupted sample, given zero weight
    w = torch.ones(80, dtype=F64)
    w[0] = 0.0
    model = TensorTrainKBMap.from_robot(robot, "position", dtype=F64)
    report = model.fit(th, y, init="current", sample_weight=w)
    assert report.restarts_tried == 1 and report.iterations == 0  # already exact
    assert report.reached_tol
    assert report.train_max_error > 0.9  # the corrupted sample is reported, unweighted


def test_ridge_toward_prior_keeps_cores_and_fits_the_frames() -> None:
    """λ → ∞: cores stay nominal, the boundaries absorb an unknown base transform and tool."""
    robot = load("panda")
    nominal = TensorTrainKBMap.from_robot(robot, "position", dtype=F64)
    th = in_limits(robot, 30, seed=6)
    rot = torch.linalg.matrix_exp(
        torch.tensor([[0, -0.3, 0.2], [0.3, 0, -0.1], [-0.2, 0.1, 0]], dtype=F64)
    )
    tool = torch.tensor([0.02, -0.01, 0.15], dtype=F64)
    pose = robot.fk(th)
    y = (pose[:, :3, :3] @ tool + pose[:, :3, 3]) @ rot.T + torch.tensor(
        [0.5, -0.2, 0.1], dtype=F64
    )
    model = TensorTrainKBMap.from_robot(robot, "position", dtype=F64)
    report = model.fit(th, y, prior=nominal, ridge=1e8)
    assert report.train_max_error < 1e-9, str(report)
    for c, c0 in zip(model.cores, nominal.cores, strict=True):
        assert (c - c0).abs().max() < 1e-9
    test = whole_range(robot, 2000)
    pose = robot.fk(test)
    yt = (pose[:, :3, :3] @ tool + pose[:, :3, 3]) @ rot.T + torch.tensor(
        [0.5, -0.2, 0.1], dtype=F64
    )
    assert (model(test) - yt).norm(dim=1).max() < 1e-8


def test_calibration_toward_a_prior_beats_registration_on_a_perturbed_chain() -> None:
    """Synthetic calibration: the true arm's joint origins are off by ~mm/mrad."""
    from kbmap_torch.robots import dh_urdf

    nominal_dh = {"a": [0.0, 0.4, 0.05, 0.0, 0.0, 0.0], "d": [0.3, 0.0, 0.0, 0.35, 0.0, 0.1]}
    nominal_dh["alpha"] = [math.pi / 2, 0.0, math.pi / 2, -math.pi / 2, math.pi / 2, 0.0]
    g = gen(20)
    true_dh = {
        k: [v + 0.004 * float(torch.randn(1, generator=g)) for v in vals]
        for k, vals in nominal_dh.items()
    }
    nom = load_urdf(dh_urdf(**nominal_dh), "tool0")
    true = load_urdf(
        dh_urdf(**true_dh, theta_offset=[0.01, -0.008, 0.005, 0.0, 0.01, 0.0]), "tool0"
    )
    prior = TensorTrainKBMap.from_robot(nom, "position", dtype=F64)
    th = in_limits(nom, 40, seed=21)
    y = true.position(th) + 1e-4 * torch.randn(40, 3, generator=g, dtype=F64)
    test = in_limits(nom, 3000, seed=22)
    errs = {}
    for lam in (1e8, 1e-3):
        model = TensorTrainKBMap.from_robot(nom, "position", dtype=F64)
        model.fit(th, y, prior=prior, ridge=lam)
        errs[lam] = float(
            (model(test) - true.position(test)).norm(dim=1).pow(2).mean().sqrt().detach()
        )
    print(
        f"\nheld-out RMSE: frames only {errs[1e8] * 1e3:.2f} mm, calibrated {errs[1e-3] * 1e3:.2f} mm"
    )
    assert errs[1e-3] < 0.5 * errs[1e8]


def test_noisy_joint_angles_do_not_blow_up_and_beat_the_dense_model() -> None:
    """σ = 2° joint noise, paper 6R arm, Θ_in(45°) (paper Fig. 11 protocol, MATH.md §6/§8)."""
    robot = load("paper_6r")
    g = gen(30)
    th = theta_in(math.pi / 4, 243, 6, g)
    y = robot.position(th)
    noisy = joint_noise(th, 2.0, g)
    nu = float((robot.position(noisy) - y).norm(dim=1).mean())  # error caused by the noise
    test_in = theta_in(math.pi / 4, 3000, 6, g)
    test_all = theta_in(math.pi, 3000, 6, g)
    tt = TensorTrainKBMap("RRRRRR", dtype=F64)
    report = tt.fit(noisy, y, ridge=1e-2, restarts=1, generator=gen(31))
    dense = KBMapLayer("RRRRRR", dtype=F64)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # 364 samples < 729 control points: GCV ridge handles it
        dense.fit_exact(noisy, y, ridge="gcv")

    def mean_err(model, t):
        return float((model(t) - robot.position(t)).norm(dim=1).mean().detach())

    tt_in, tt_all = mean_err(tt, test_in), mean_err(tt, test_all)
    de_in, de_all = mean_err(dense, test_in), mean_err(dense, test_all)
    print(
        f"\nσ=2°, m=243, ν={nu * 1e3:.1f} mm: TT in-region {tt_in * 1e3:.1f} mm ({tt_in / nu:.2f} ν), "
        f"whole range {tt_all * 1e3:.0f} mm | dense GCV in-region {de_in * 1e3:.1f} mm "
        f"({de_in / nu:.2f} ν), whole range {de_all * 1e3:.0f} mm; {report}"
    )
    assert math.isfinite(report.train_rmse) and report.converged
    assert tt_in < de_in < nu
    assert tt_all < 1.5 * de_all


@pytest.mark.slow
def test_exact_recovery_of_a_9_dof_chain_from_240_samples() -> None:
    from kbmap_torch.robots import dh_urdf

    g = gen(7)
    a = (0.05 + 0.25 * torch.rand(9, generator=g, dtype=F64)).tolist()
    d = (0.05 + 0.25 * torch.rand(9, generator=g, dtype=F64)).tolist()
    alpha = ((torch.rand(9, generator=g, dtype=F64) * 2 - 1) * math.pi).tolist()
    robot = load_urdf(dh_urdf(a, d, alpha), "tool0")
    th = in_limits(robot, 240, seed=0)
    model = TensorTrainKBMap("R" * 9, dtype=F64)
    report = model.fit(th, robot.position(th), restarts=8, generator=gen(0))
    print(f"\n9R m=240: {report}")
    assert report.reached_tol
    test = whole_range(robot, 10000)
    assert (model(test) - robot.position(test)).norm(dim=1).max() < 1e-8


def test_lm_state_is_resumable() -> None:
    robot = load("paper_6r")
    th = in_limits(robot, 80, seed=8)
    problem = _Problem(
        TensorTrainKBMap("RRRRRR", dtype=F64), th, robot.position(th), None, None, 0.0
    )
    x0 = problem.random_start("rigid", gen(9))
    with _single_thread():
        one = _LM(problem, x0, 1e-9)
        one.run(10)
        two = _LM(problem, x0, 1e-9)
        two.run(4)
        two.run(6)
    assert torch.equal(one.x, two.x) and one.iterations == two.iterations


def test_fit_rejects_all_zero_weights() -> None:
    model = TensorTrainKBMap("RRR", 3, dtype=torch.float64)
    th = torch.rand(30, 3, generator=torch.Generator().manual_seed(458), dtype=torch.float64)
    with pytest.raises(ValueError, match="all weights are zero"):
        model.fit(
            th,
            torch.rand(30, 3, generator=torch.Generator().manual_seed(460), dtype=torch.float64),
            sample_weight=torch.zeros(30),
        )
