"""Issue 13: bad or unusual input gets a clear refusal, devices and dtypes behave as documented.

One test (at least) per item of the issue; each failed before the change it tests.
"""

from __future__ import annotations

import math
import warnings

import numerics
import pytest
import torch

from kbmap_torch.robots import load, load_urdf

F64 = torch.float64

_ONE_JOINT = """<robot name="r"><link name="a"/><link name="b"/>
<joint name="elbow" type="revolute"><parent link="a"/><child link="b"/>
<origin xyz="{xyz}" rpy="{rpy}"/><axis xyz="{axis}"/>
<limit lower="-1" upper="1" effort="1" velocity="1"/></joint></robot>"""


# --------------------------------------------------------------------------------- robots
@pytest.mark.parametrize(
    ("xyz", "rpy", "axis", "what"),
    [
        ("0 0 0", "0 0 0", "0 0 0", "axis"),
        ("0 nan 0", "0 0 0", "0 0 1", "origin"),
        ("0 0 inf", "0 0 0", "0 0 1", "origin"),
        ("0 0 0", "0 -inf 0", "0 0 1", "origin"),
        ("0 0 0", "0 0 0", "0 nan 1", "axis"),
    ],
)
def test_urdf_zero_axis_or_nonfinite_origin_names_the_joint(
    xyz: str, rpy: str, axis: str, what: str
) -> None:
    urdf = _ONE_JOINT.format(xyz=xyz, rpy=rpy, axis=axis)
    with pytest.raises(ValueError, match=rf"joint 'elbow'.*{what}"):
        load_urdf(urdf, end_link="b")


def test_load_urdf_empty_string_is_refused_clearly() -> None:
    with pytest.raises(ValueError, match="empty"):
        load_urdf("", end_link="tool0")
    with pytest.raises(ValueError, match="empty"):
        load_urdf(b"", end_link="tool0")


def test_robot_to_returns_a_converted_copy() -> None:
    robot = load("paper_6r")
    r32 = robot.to(torch.float32)
    assert r32.dtype == torch.float32 and robot.dtype == F64
    assert r32.lower.dtype == torch.float32 and r32.chain is not robot.chain
    theta = torch.rand(5, 6, generator=torch.Generator().manual_seed(54), dtype=F64)
    assert r32.position(theta).dtype == torch.float32
    # a float32 chain: 8 transforms (4 roundings each) on lengths ≤ 1.2 m, plus the input
    # cast (u32·|θ| ≤ u32 per joint, lever arms ≤ 1.2 m, 6 joints)
    u32 = numerics.unit_roundoff(torch.float32)
    tol = numerics.roundoff(1.2, ops=4 * 8, dtype=torch.float32) + 6 * 1.2 * u32
    torch.testing.assert_close(
        r32.position(theta).double(), robot.position(theta), atol=tol, rtol=0
    )
    assert robot.position(theta).dtype == F64  # the original is untouched
    meta = robot.to(device="meta")
    assert meta.device == torch.device("meta")
    out = meta.fk(torch.zeros(3, 6))
    assert out.device.type == "meta" and out.shape == (3, 4, 4) and out.dtype == F64
    assert meta.jacobian(torch.zeros(2, 6)).shape == (2, 6, 6)
    assert meta.fk(torch.zeros(0, 6)).device.type == "meta"
    assert robot.device == torch.device("cpu")
    with pytest.raises(ValueError, match="floating"):
        robot.to(torch.int64)


def test_mutating_robot_chain_does_not_break_the_robot() -> None:
    robot = load("paper_6r")
    theta = torch.rand(4, 6, generator=torch.Generator().manual_seed(73), dtype=F64)
    before = robot.pose_features(theta)
    robot.chain.to(dtype=torch.float32)  # what scripts/bench_core.py used to do
    after = robot.pose_features(theta)
    assert after.dtype == F64
    torch.testing.assert_close(after, before, atol=0, rtol=0)
    assert robot.jacobian(theta).dtype == F64


# --------------------------------------------------------------------------------- data files
@pytest.mark.parametrize("sep", [";", "\t"])
def test_csv_with_semicolon_or_tab_delimiter_is_read(tmp_path, sep: str) -> None:
    from kbmap_torch.data_files import read_data

    path = tmp_path / "d.csv"
    rows = [
        ["q1", "q2", "x", "y", "z"],
        ["0.1", "0.2", "1", "2", "3"],
        ["0.3", "-0.4", "4", "5", "6"],
    ]
    path.write_text("\n".join(sep.join(r) for r in rows) + "\n")
    table = read_data(path)
    assert table.joint_columns == ("q1", "q2")
    torch.testing.assert_close(table.theta, torch.tensor([[0.1, 0.2], [0.3, -0.4]], dtype=F64))
    torch.testing.assert_close(table.target[1], torch.tensor([4.0, 5.0, 6.0], dtype=F64))


def test_csv_with_decimal_commas_names_the_delimiter(tmp_path) -> None:
    from kbmap_torch.data_files import read_data

    path = tmp_path / "d.csv"
    path.write_text("q1;q2;x;y;z\n0,1;0,2;1;2;3\n")
    with pytest.raises(ValueError, match=r"';'-delimited.*decimal"):
        read_data(path)


@pytest.mark.parametrize("name", ["allow_pickle", "file", "args"])
def test_write_data_keeps_columns_named_like_numpy_arguments(tmp_path, name: str) -> None:
    from kbmap_torch.data_files import column_names, read_data, write_data

    path = tmp_path / "d.npz"
    theta = torch.rand(4, 2, generator=torch.Generator().manual_seed(114), dtype=F64)
    target = torch.rand(4, 3, generator=torch.Generator().manual_seed(115), dtype=F64)
    write_data(path, theta, target, joint_columns=[name, "q2"])
    assert column_names(path) == (name, "q2", "x", "y", "z")
    table = read_data(path, joint_columns=[name, "q2"])
    torch.testing.assert_close(table.theta, theta, atol=0, rtol=0)


def test_npy_file_renamed_npz_is_refused_clearly(tmp_path) -> None:
    import numpy as np

    from kbmap_torch.data_files import read_data

    path = tmp_path / "d.npz"
    with open(path, "wb") as fh:
        np.save(fh, np.zeros((3, 5)))
    with pytest.raises(ValueError, match=r"\.npy.*not an \.npz"):
        read_data(path)


# --------------------------------------------------------------------------------- fitting
def test_solve_least_squares_refuses_nonfinite_features_with_a_value_error() -> None:
    from kbmap_torch.fit import solve_least_squares

    w = torch.rand(20, 4, generator=torch.Generator().manual_seed(138), dtype=F64)
    w[3, 1] = math.nan
    w[5, 2] = math.inf
    for ridge in (0.0, 1e-3, "gcv"):
        with pytest.raises(ValueError, match=r"feature matrix.*2 NaN/inf.*rows \[3, 5\]"):
            solve_least_squares(
                w,
                torch.rand(20, 3, generator=torch.Generator().manual_seed(143), dtype=F64),
                ridge=ridge,
            )
    with pytest.raises(ValueError, match="target"):
        solve_least_squares(
            torch.rand(5, 2, generator=torch.Generator().manual_seed(145), dtype=F64),
            torch.full((5, 1), math.nan),
        )


def test_fit_exact_with_inf_features_is_a_value_error_not_an_internal_assert() -> None:
    from kbmap_torch import KBMapLayer

    layer = KBMapLayer("P", 3, prismatic="quadratic", dtype=F64)
    theta = torch.rand(30, 1, generator=torch.Generator().manual_seed(152), dtype=F64)
    theta[0, 0] = 1e200  # finite, far outside the limits (0, 1): the quadratic basis overflows
    with pytest.raises(ValueError, match="NaN/inf"):
        layer.fit_exact(
            theta, torch.rand(30, 3, generator=torch.Generator().manual_seed(155), dtype=F64)
        )


def test_solve_least_squares_works_in_cpu_float64_whatever_the_inputs() -> None:
    from kbmap_torch.fit import solve_least_squares

    w = torch.rand(30, 4, generator=torch.Generator().manual_seed(161))
    target = torch.rand(30, 3, generator=torch.Generator().manual_seed(162))
    g, report = solve_least_squares(
        w, target, prior=torch.zeros(4, 3), sample_weight=torch.ones(30)
    )
    assert g.dtype == F64 and g.device.type == "cpu" and report.rank == 4
    ref = torch.linalg.lstsq(w.double(), target.double()).solution
    torch.testing.assert_close(g, ref)


# --------------------------------------------------------------------------------- online
def _rr_layer():
    from kbmap_torch import KBMapLayer

    layer = KBMapLayer("RR", 3, dtype=F64)
    with torch.no_grad():
        layer.control_net.normal_(generator=torch.Generator().manual_seed(0))
    return layer


def test_rls_update_with_requires_grad_inputs_is_refused_clearly() -> None:
    from kbmap_torch.online import RecursiveLeastSquares

    rls = RecursiveLeastSquares(_rr_layer())
    theta = torch.rand(
        4, 2, generator=torch.Generator().manual_seed(185), dtype=F64, requires_grad=True
    )
    target = torch.rand(4, 3, generator=torch.Generator().manual_seed(186), dtype=F64)
    with pytest.raises(ValueError, match=r"requires grad.*detach"):
        rls.update(theta, target)
    with pytest.raises(ValueError, match=r"requires grad.*detach"):
        rls.update(theta[0], target[0])
    with pytest.raises(ValueError, match=r"requires grad.*detach"):
        rls.update(theta.detach()[0], target[0].requires_grad_())
    assert rls.n_updates == 0
    rls.update(theta.detach(), target)  # detached data is learned
    assert rls.n_updates == 4


@pytest.mark.parametrize("fn", ["nlms_update", "minibatch_nlms"])
def test_nlms_overflow_is_refused_and_leaves_the_model_unchanged(fn: str) -> None:
    from kbmap_torch import online

    layer = _rr_layer()
    before = layer.control_net.detach().clone()
    theta = torch.zeros(2, 2, dtype=F64)
    target = torch.tensor([[1e308, 0.0, 0.0], [-1e308, 0.0, 0.0]], dtype=F64)
    with pytest.raises(ValueError, match="overflow"):
        getattr(online, fn)(layer, theta, target)
    assert torch.equal(layer.control_net.detach(), before)


def test_rls_batch_failing_halfway_keeps_learner_and_model_in_sync() -> None:
    from kbmap_torch.online import RecursiveLeastSquares

    layer = _rr_layer()
    # λ = 0.01 without a covariance cap: the unexcited directions' covariance grows 100x per
    # sample until it overflows, part way through the batch.
    rls = RecursiveLeastSquares(layer, forgetting=0.01, max_covariance_trace=math.inf)
    theta = torch.full((400, 2), 0.3, dtype=F64)
    target = torch.rand(400, 3, generator=torch.Generator().manual_seed(219), dtype=F64)
    with pytest.raises(FloatingPointError, match=r"after \d+ of 400 samples"):
        rls.update(theta, target)
    assert 0 < rls.n_updates < 400
    torch.testing.assert_close(layer.control_net.detach(), rls.control_net, atol=0, rtol=0)


def test_rls_on_ten_joints_is_refused_before_allocating() -> None:
    from kbmap_torch import KBMapLayer
    from kbmap_torch.online import RecursiveLeastSquares

    layer = KBMapLayer("R" * 10, 3)
    with pytest.raises(ValueError, match=r"27\.9 GB.*TensorTrainKBMap"):
        RecursiveLeastSquares(layer)


# --------------------------------------------------------------------------------- sampling
def test_seeded_generator_checks_the_seed_range() -> None:
    import numpy as np

    from kbmap_torch.sampling import seeded_generator, theta_in

    for bad in (2**70, 2**64, -1, 1.5, True, "3"):
        with pytest.raises(ValueError, match=r"seed must be an int in \[0, 2\*\*64\)"):
            seeded_generator(bad)
    a = theta_in(1.0, 4, 2, seeded_generator(2**64 - 1))
    b = theta_in(1.0, 4, 2, torch.Generator().manual_seed(2**64 - 1))
    assert torch.equal(a, b)
    assert torch.equal(
        theta_in(1.0, 3, 2, seeded_generator(np.int64(7))),
        theta_in(1.0, 3, 2, seeded_generator(7)),
    )


# --------------------------------------------------------------------------------- model files
def _crafted(tmp_path, model, edit):
    from kbmap_torch.io import save_model

    path = tmp_path / "m.pt"
    save_model(model, path)
    payload = torch.load(path, weights_only=True)
    edit(payload)
    torch.save(payload, path)
    return path


def _no_big_allocation(monkeypatch) -> None:
    """Make any parameter allocation above 10 MB fail loudly (so a test cannot pass by
    allocating first and validating later)."""
    real = torch.zeros

    def guarded(*size, **kw):
        shape = size[0] if len(size) == 1 and isinstance(size[0], (tuple, list)) else size
        if math.prod(int(s) for s in shape) > 1_250_000:
            raise AssertionError(f"allocated {tuple(shape)} before validating")
        return real(*size, **kw)

    monkeypatch.setattr(torch, "zeros", guarded)


def test_crafted_model_files_are_refused_before_allocating(tmp_path, monkeypatch) -> None:
    from kbmap_torch import KBMapLayer
    from kbmap_torch.io import load_model_file
    from kbmap_torch.tensor_train import TensorTrainKBMap

    def big_out(p):
        p["config"]["out_features"] = 40_000_000

    def no_params(p):
        p["config"]["joint_types"] = "R" * 20
        p["parameters"] = {}

    def huge_rank(p):
        p["config"]["rank"] = 100_000

    dense = KBMapLayer("RRRRRR", 3, dtype=F64)
    tt = TensorTrainKBMap("RRRRRR", 3, rank=4, dtype=F64)
    cases = [
        (dense, big_out, r"control_net.*\(729, 3\).*\(729, 40000000\)"),
        (dense, no_params, r"missing.*control_net"),
        (tt, huge_rank, r"left.*\(3, 4\).*\(3, 100000\)"),
        (tt, big_out, r"left.*\(3, 4\).*\(40000000, 4\)"),
    ]
    paths = []
    for i, (model, edit, _) in enumerate(cases):
        (tmp_path / str(i)).mkdir()
        paths.append(_crafted(tmp_path / str(i), model, edit))
    _no_big_allocation(monkeypatch)
    for path, (_, _, msg) in zip(paths, cases, strict=True):
        with pytest.raises(ValueError, match=msg):
            load_model_file(path)


def test_save_keeps_the_file_mode_and_writes_through_symlinks(tmp_path) -> None:
    import os
    import stat

    from kbmap_torch import KBMapLayer
    from kbmap_torch.io import load_model, save_model

    layer = KBMapLayer("RR", 3, dtype=F64)
    old = os.umask(0o022)
    try:
        new = tmp_path / "new.pt"
        save_model(layer, new)
        assert stat.S_IMODE(new.stat().st_mode) == 0o644
        os.chmod(new, 0o640)
        save_model(layer, new)
        assert stat.S_IMODE(new.stat().st_mode) == 0o640
        real_dir = tmp_path / "store"
        real_dir.mkdir()
        real = real_dir / "model.pt"
        save_model(layer, real)
        os.chmod(real, 0o600)
        link = tmp_path / "link.pt"
        link.symlink_to(real)
        with torch.no_grad():
            layer.control_net.fill_(0.25)
        save_model(layer, link)
        assert link.is_symlink() and os.readlink(link) == str(real)
        assert stat.S_IMODE(real.stat().st_mode) == 0o600
        assert float(load_model(real).control_net[0, 0]) == 0.25
        dangling = tmp_path / "dangling.pt"
        dangling.symlink_to(real_dir / "later.pt")
        save_model(layer, dangling)
        assert dangling.is_symlink() and (real_dir / "later.pt").is_file()
        assert sorted(p.name for p in real_dir.iterdir()) == ["later.pt", "model.pt"]
    finally:
        os.umask(old)


# --------------------------------------------------------------------------------- examples
def test_dropin_example_arm_has_isolated_ik_solutions() -> None:
    """The example claims IK solutions of its 3-joint arm are isolated points: its 3x3
    position Jacobian must be non-singular over the sampled region (the PUMA's link-3 origin,
    used before, does not move with joint 3, so that chain has rank 2 everywhere)."""
    import importlib.util
    from importlib import resources
    from pathlib import Path

    from kbmap_torch.sampling import uniform_in_limits

    path = Path(__file__).resolve().parents[1] / "examples" / "dropin_module.py"
    spec = importlib.util.spec_from_file_location("dropin_module", path)
    assert spec is not None and spec.loader is not None
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    robot = mod.reach_arm()
    assert robot.n_joints == 3
    gen = torch.Generator().manual_seed(0)
    theta = uniform_in_limits(robot, 200, 0.8, gen)
    sv = torch.linalg.svdvals(robot.jacobian(theta)[:, :3])
    assert float(sv[:, -1].median()) > 1e-2

    urdf = resources.files("kbmap_torch.robots") / "data" / "puma560.urdf"
    old = load_urdf(urdf.read_bytes(), end_link="link3")
    sv_old = torch.linalg.svdvals(old.jacobian(uniform_in_limits(old, 50, 0.8, gen))[:, :3])
    # joint 3 does not move the link-3 origin: a zero singular value, computed as the rounding
    # of the 3x3 Jacobian's entries (a chain product, sizes below s_max) and of its SVD
    zero = numerics.roundoff(float(sv_old[:, 0].max()), ops=27)
    assert float(sv_old[:, -1].max()) <= zero


# --------------------------------------------------------------------------------- gradients
def _fitted_pose_layer():
    from kbmap_torch import KBMapLayer

    robot = load("paper_6r")
    gen = torch.Generator().manual_seed(1)
    layer = KBMapLayer.from_robot(robot, outputs="pose", dtype=F64)
    theta = (torch.rand(1200, 6, generator=gen, dtype=F64) * 2 - 1) * math.pi
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        report = layer.fit_exact(theta, robot.pose_features(theta))
    layer.fit_condition_number = report.condition_number  # for the bound below (not a buffer)
    return robot, layer


def test_gradcheck_through_pose_at_a_fitted_model() -> None:
    robot, layer = _fitted_pose_layer()
    theta = torch.tensor([[0.3, -0.7, 1.1, 0.2, -0.4, 0.9]], dtype=F64, requires_grad=True)
    # the fitted model is exact: its rotation block is a rotation (repeated singular values);
    # to the fit's forward error e, doubled by the projection for the block (3e Frobenius)
    e = numerics.fit_error(layer.fit_condition_number, layer.features(theta), layer.control_net)
    torch.testing.assert_close(
        layer.pose(theta.detach()), robot.fk(theta.detach()), atol=6 * e, rtol=0
    )
    assert torch.autograd.gradcheck(lambda t: layer.pose(t), (theta,))
    g = torch.autograd.grad(layer.pose(theta).sum(), layer.control_net)[0]
    assert bool(torch.isfinite(g).all()) and float(g.abs().max()) > 0


@pytest.mark.parametrize("fitted", [True, False])
def test_adam_step_on_a_translation_loss_through_pose_stays_finite(fitted: bool) -> None:
    from kbmap_torch import KBMapLayer

    if fitted:
        robot, layer = _fitted_pose_layer()
    else:  # a fresh model: the rotation block is zero (all singular values equal)
        robot, layer = load("paper_6r"), KBMapLayer("RRRRRR", 12, dtype=F64)
    opt = torch.optim.Adam(layer.parameters(), lr=1e-3)
    theta = torch.rand(16, 6, generator=torch.Generator().manual_seed(414), dtype=F64)
    goal = robot.position(theta) + 0.01
    for _ in range(2):
        loss = (layer.pose(theta)[..., :3, 3] - goal).pow(2).sum()
        opt.zero_grad()
        loss.backward()
        assert bool(torch.isfinite(layer.control_net.grad).all())
        opt.step()
    assert bool(torch.isfinite(layer.control_net).all())


def test_rotation_helpers_live_only_in_so3() -> None:
    """No module writes its own SO(3) projection/exp/skew (STYLE: so3.py is the one owner)."""
    import re
    from pathlib import Path

    import kbmap_torch

    root = Path(kbmap_torch.__file__).parent
    own = re.compile(r"^def (_?project_so3|_so3_exp|_so3_log|_skew|_vee|_hat|_polar\w*)\(", re.M)
    found = []
    for path in sorted(root.rglob("*.py")):
        rel = path.relative_to(root).as_posix()
        if rel in ("so3.py", "pose.py"):
            continue
        found += [f"{rel}: {m.group(0)}" for m in own.finditer(path.read_text())]
    assert not found, found
