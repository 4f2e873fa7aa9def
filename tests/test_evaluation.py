"""kbmap_torch.evaluation: regions, error statistics, a model evaluated on a robot or a data file.

Ground truths are independent of the code under test: the paper's 2R arm in closed form
(``tests/reference.py``, DH parameters, equal to the shipped ``paper_2r``), errors built by
construction (known offsets and rotation angles), and hand-computed statistics.
"""

from __future__ import annotations

import math
from pathlib import Path

import numerics
import pytest
import torch
from reference import PAPER_2R, dh_fk

import kbmap_torch
from kbmap_torch import KBMapLayer
from kbmap_torch.data_files import write_data
from kbmap_torch.evaluation import (
    CHUNK,
    ErrorStats,
    RegionSpec,
    check_model_for_robot,
    default_joint_limits,
    error_stats,
    evaluate_on_data,
    evaluate_on_robot,
    layer_for_data,
    load_robot,
    parse_region,
    position_rotation_errors,
    predict_chunked,
    robot_from_metadata,
    robot_metadata,
    sample_targets,
)
from kbmap_torch.robots import load

F64 = torch.float64


def p2r_pose(q: torch.Tensor) -> torch.Tensor:
    """Closed-form 4x4 pose of the paper's 2R arm (a = 100, 50 mm; twist 90°)."""
    return dh_fk(q, PAPER_2R["a"], PAPER_2R["d"], PAPER_2R["alpha"])


def p2r(q: torch.Tensor) -> torch.Tensor:
    return p2r_pose(q)[..., :3, 3]


def exact_2r(outputs: str = "position") -> KBMapLayer:
    """A KB-Map of the paper's 2R arm fitted exactly from closed-form samples."""
    g = torch.Generator().manual_seed(3)
    q = (2 * torch.rand(60, 2, generator=g, dtype=F64) - 1) * math.pi
    layer = KBMapLayer("RR", 3 if outputs == "position" else 12, dtype=F64)
    pose = p2r_pose(q)
    target = (
        p2r(q)
        if outputs == "position"
        else torch.cat([pose[:, :3, 3], pose[:, :3, :3].reshape(-1, 9)], dim=-1)
    )
    layer.fit_exact(q, target)
    return layer


def exact_2r_bounds(layer: KBMapLayer) -> tuple[float, float]:
    """``(mm, deg)``: the float64 fit's error bound (numerics.fit_error, on a grid over the
    whole circle, where the test points of any region lie) as a position error in mm (√3: a
    3-vector) and a rotation angle in degrees: the projection onto SO(3) at most doubles the
    block's Frobenius error ``3e`` and the angle is ``2 asin(‖δR‖_F / √8) ≈ ‖δR‖_F / √2``."""
    q = (2 * torch.rand(60, 2, generator=torch.Generator().manual_seed(3), dtype=F64) - 1) * math.pi
    kappa = float(torch.linalg.cond(layer.features(q)))  # the fit of exact_2r
    grid = torch.linspace(-math.pi, math.pi, 181, dtype=F64)
    e = numerics.fit_error(
        kappa, layer.features(torch.cartesian_prod(grid, grid)), layer.control_net
    )
    return 1000 * math.sqrt(3.0) * e, math.degrees(6 * e / math.sqrt(2.0))


# ============================================================================== moved from test_cli
def test_parse_region() -> None:
    assert parse_region("limits") == RegionSpec("limits")
    assert parse_region(" In:45 ") == RegionSpec("in", 45.0)
    assert parse_region("shrink:0.5").extrapolation() == RegionSpec("whole")
    assert parse_region("in:30").extrapolation() == RegionSpec("out", 30.0)
    assert str(parse_region("out:22.5")) == "out:22.5"
    assert parse_region("in:45").sampler(None) == ("in", math.pi / 4)  # type: ignore[arg-type]
    for bad, msg in [
        ("in:0", r"\(0, 180\]"),
        ("in:abc", r"\(0, 180\]"),
        ("shrink:1.5", r"\(0, 1\]"),
        ("box", "unknown region"),
        ("in", "unknown region"),
    ]:
        with pytest.raises(ValueError, match=msg):
            parse_region(bad)


def test_error_stats_against_an_independent_computation() -> None:
    g = torch.Generator().manual_seed(0)
    true = torch.randn(50, 12, generator=g, dtype=F64)
    # true rotations: QR of random matrices with det +1
    q, _ = torch.linalg.qr(torch.randn(50, 3, 3, generator=g, dtype=F64))
    q = q * torch.linalg.det(q)[:, None, None]
    true[:, 3:] = q.reshape(50, 9)
    axis = torch.nn.functional.normalize(torch.randn(50, 3, generator=g, dtype=F64), dim=-1)
    angle = torch.rand(50, generator=g, dtype=F64) * 0.5
    k = torch.zeros(50, 3, 3, dtype=F64)
    k[:, 0, 1], k[:, 0, 2], k[:, 1, 2] = -axis[:, 2], axis[:, 1], -axis[:, 0]
    k = k - k.mT
    rot = torch.linalg.matrix_exp(k * angle[:, None, None])
    pred = true.clone()
    offset = torch.randn(50, 3, generator=g, dtype=F64) * 1e-3
    pred[:, :3] += offset
    pred[:, 3:] = (q @ rot).reshape(50, 9)
    s = error_stats(pred, true)
    mm = offset.norm(dim=-1) * 1000
    assert s.n == 50
    # pred = true + offset is rounded at |true|'s scale: each recovered offset is off by
    # u·|true| relative to |offset| (the worst sample bounds the mean, max and median)
    rel = numerics.roundoff(
        float(true[:, :3].abs().max()) / float(offset.norm(dim=-1).min()), ops=3
    )
    assert s.mean_mm == pytest.approx(float(mm.mean()), rel=rel, abs=0)
    assert s.max_mm == pytest.approx(float(mm.max()), rel=rel, abs=0)
    assert s.median_mm == pytest.approx(float(mm.median()), rel=rel, abs=0)
    # rotation entries (size 1) carry u-level absolute errors through a 3x3 product (27 ops)
    # and matrix_exp into the angle: relative to the mean angle (≤ the max)
    rel_rot = numerics.roundoff(1.0, ops=27) / float(angle.mean())
    assert s.rot_max_deg == pytest.approx(math.degrees(float(angle.max())), rel=rel_rot, abs=0)
    assert s.rot_mean_deg == pytest.approx(math.degrees(float(angle.mean())), rel=rel_rot, abs=0)
    pos, r = position_rotation_errors(pred[:, :3], true[:, :3])
    assert r is None
    assert torch.allclose(pos, offset.norm(dim=-1))
    with pytest.raises(ValueError, match="NaN"):
        error_stats(torch.full((2, 3), math.nan), torch.zeros(2, 3))
    with pytest.raises(ValueError, match="no samples"):
        error_stats(torch.zeros(0, 3), torch.zeros(0, 3))


def test_region_labels_and_whole_sampler() -> None:
    assert RegionSpec("limits").label == "joint limits"
    assert parse_region("in:45").label == "Θ_in(45°)"
    assert parse_region("out:30").label == "Θ_out(30°)"
    assert parse_region("shrink:0.5").label == "centred 0.5 x limits"
    assert parse_region(parse_region("whole")) == RegionSpec("whole")  # a RegionSpec passes through
    assert parse_region("limits").sampler(load("paper_2r")) == "limits"
    assert parse_region("shrink:0.25").sampler(load("paper_2r")) == 0.25
    # Stanford arm (RRPRRR): revolute joints in [-π, π], the prismatic joint in its limits.
    arm = load("stanford", dtype=F64)
    draw = parse_region("whole").sampler(arm)
    th = draw(4000, torch.Generator().manual_seed(1))
    assert th.shape == (4000, 6)
    k = arm.joint_types.index("prismatic")
    assert float(th[:, k].min()) >= float(arm.lower[k]) and float(th[:, k].max()) <= float(
        arm.upper[k]
    )
    rev = [i for i in range(6) if i != k]
    assert float(th[:, rev].abs().max()) <= math.pi
    assert float(th[:, rev].abs().max()) > 0.99 * math.pi  # spans the whole circle


def test_error_stats_known_values() -> None:
    true = torch.zeros(4, 3, dtype=F64)
    pred = true.clone()
    pred[:, 0] = torch.tensor([0.001, 0.002, 0.003, 0.010], dtype=F64)  # 1, 2, 3, 10 mm
    s = error_stats(pred, true)
    assert s == ErrorStats(
        n=4, mean_mm=pytest.approx(4.0), median_mm=pytest.approx(2.0), max_mm=pytest.approx(10.0)
    )
    assert s.rot_mean_deg is None
    # pose: rotations about z by 0°, 1°, 2°, 3° (torch.median: the lower middle value).
    ang = torch.deg2rad(torch.tensor([0.0, 1.0, 2.0, 3.0], dtype=F64))
    c, s_ = torch.cos(ang), torch.sin(ang)
    rz = torch.zeros(4, 3, 3, dtype=F64)
    rz[:, 0, 0], rz[:, 0, 1], rz[:, 1, 0], rz[:, 1, 1], rz[:, 2, 2] = c, -s_, s_, c, 1.0
    eye = torch.eye(3, dtype=F64).expand(4, 3, 3)
    t12 = torch.cat([true, eye.reshape(4, 9)], dim=-1)
    p12 = torch.cat([pred, rz.reshape(4, 9)], dim=-1)
    st = error_stats(p12, t12)
    # u-level absolute errors of the unit-size entries (27 ops) relative to the angles (≥ 1°)
    rel = numerics.roundoff(1.0, ops=27) / math.radians(1.0)
    assert st.rot_mean_deg == pytest.approx(1.5, rel=rel, abs=0)
    assert st.rot_median_deg == pytest.approx(1.0, rel=rel, abs=0)
    assert st.rot_max_deg == pytest.approx(3.0, rel=rel, abs=0)
    # the model's rotation block is projected onto SO(3) first: a scaled rotation is no error
    _, rot = position_rotation_errors(torch.cat([pred, 2.0 * eye.reshape(4, 9)], -1), t12)
    # (the projection of 2I is I to round-off: an angle at the u-level of unit-size entries)
    assert rot is not None and float(rot.max()) <= math.degrees(numerics.roundoff(1.0, ops=27))


@pytest.mark.parametrize(
    ("pred", "true", "match"),
    [
        (torch.zeros(3, 3), torch.zeros(4, 3), r"expected two \(m, k\) tensors"),
        (torch.zeros(3, 2), torch.zeros(3, 2), "k >= 3"),
        (torch.zeros(3), torch.zeros(3), r"\(m, k\)"),
        (torch.full((2, 3), math.inf), torch.zeros(2, 3), "NaN/inf"),
    ],
)
def test_error_stats_bad_input(pred: torch.Tensor, true: torch.Tensor, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        error_stats(pred, true)


def test_sample_targets_are_the_closed_form_fk() -> None:
    arm = load("paper_2r", dtype=F64)
    n = CHUNK + 7  # more than one chunk
    obs, tgt, th = sample_targets(
        arm, n, parse_region("in:45"), generator=torch.Generator().manual_seed(0)
    )
    assert obs.shape == th.shape == (n, 2) and tgt.shape == (n, 3)
    torch.testing.assert_close(obs, th)  # no joint noise asked
    # pk's chain against the closed form: two evaluations of a product of 4 transforms
    # (2 joints, their fixed origins), lengths below 1 m: 16 sequential roundings
    chain_tol = numerics.roundoff(1.0, ops=16)
    torch.testing.assert_close(tgt, p2r(th), atol=chain_tol, rtol=0)
    assert float(th.abs().max()) <= math.pi / 4 + 1e-12  # Θ_in(45°)
    _, tgt12, th12 = sample_targets(
        arm, 10, RegionSpec("limits"), outputs="pose", generator=torch.Generator().manual_seed(1)
    )
    pose = p2r_pose(th12)
    torch.testing.assert_close(tgt12[:, :3], pose[:, :3, 3], atol=chain_tol, rtol=0)
    torch.testing.assert_close(tgt12[:, 3:], pose[:, :3, :3].reshape(-1, 9), atol=chain_tol, rtol=0)
    noisy, _, true_th = sample_targets(
        arm,
        500,
        RegionSpec("limits"),
        joint_noise_deg=2.0,
        generator=torch.Generator().manual_seed(2),
    )
    sd = math.degrees(float((noisy - true_th).std()))
    assert 1.7 < sd < 2.3
    with pytest.raises(ValueError, match="must be positive"):
        sample_targets(arm, 0, RegionSpec("limits"))


@pytest.mark.parametrize("outputs", ["position", "pose"])
def test_evaluate_on_robot_exact_model(outputs: str) -> None:
    layer = exact_2r(outputs)
    arm = load("paper_2r", dtype=F64)
    bound_mm, bound_deg = exact_2r_bounds(layer)
    for region in ("in:45", "whole"):
        s = evaluate_on_robot(layer, arm, region, 300, generator=torch.Generator().manual_seed(2))
        assert s.n == 300
        assert s.max_mm <= bound_mm
        assert (s.rot_max_deg is not None) == (outputs == "pose")
        if s.rot_max_deg is not None:
            assert s.rot_max_deg <= bound_deg
    # a wrong model is reported, not averaged away: errors of a zero net are the arm's reach
    zero = KBMapLayer("RR", 3, dtype=F64)
    s0 = evaluate_on_robot(zero, arm, "limits", 200, generator=torch.Generator().manual_seed(3))
    assert 50.0 <= s0.mean_mm <= 150.0


def test_predict_chunked_matches_one_call() -> None:
    layer = exact_2r()
    q = (2 * torch.rand(CHUNK + 3, 2, generator=torch.Generator().manual_seed(4)) - 1).to(F64)
    with torch.no_grad():
        # equal to round-off: the 3-row tail chunk takes the numpy small-batch path (its own
        # summation order), the one call the torch path
        tol = numerics.contraction(layer.features(q), layer.control_net)
        torch.testing.assert_close(predict_chunked(layer, q), layer(q), atol=tol, rtol=0)


def test_model_for_another_robot_is_refused() -> None:
    layer = exact_2r()
    with pytest.raises(ValueError, match="joint layout 'RR'.*'puma560'"):
        evaluate_on_robot(layer, load("puma560"), "limits", 10)
    arm = load("paper_2r")
    check_model_for_robot(layer, arm, {"robot": "paper_2r", "joint_names": arm.joint_names})
    with pytest.raises(ValueError, match="fitted for robot 'other_2r'"):
        check_model_for_robot(layer, arm, {"robot": "other_2r"})
    with pytest.raises(ValueError, match="fitted for joints"):
        check_model_for_robot(layer, arm, {"joint_names": ["a", "b"]})
    with pytest.raises(ValueError, match="has 5 outputs"):
        evaluate_on_robot(KBMapLayer("RR", 5, dtype=F64), arm, "limits", 10)


def test_load_robot_and_metadata_round_trip(tmp_path: Path) -> None:
    arm, src = load_robot(robot="paper_2r")
    assert src == {"kind": "shipped", "name": "paper_2r"}
    meta = robot_metadata(arm, src)
    assert meta["robot"] == "paper_2r" and meta["joint_types"] == ["revolute", "revolute"]
    again = robot_from_metadata(meta)
    assert again is not None and again.joint_names == arm.joint_names
    assert robot_from_metadata({}) is None
    # a URDF file, found again through its path
    urdf = tmp_path / "arm.urdf"
    urdf.write_bytes(
        (Path(kbmap_torch.__file__).parent / "robots" / "data" / "paper_2r.urdf").read_bytes()
    )
    arm2, src2 = load_robot(urdf=str(urdf), end_link=arm.end_link)
    assert src2["kind"] == "urdf" and src2["path"] == str(urdf.resolve())
    q = torch.tensor([[0.3, -1.2]], dtype=F64)
    # pk's chain against the closed form: a product of 4 transforms, lengths below 1 m
    torch.testing.assert_close(arm2.position(q), p2r(q), atol=numerics.roundoff(1.0, 16), rtol=0)
    assert robot_from_metadata(robot_metadata(arm2, src2)) is not None
    urdf.unlink()
    assert robot_from_metadata(robot_metadata(arm2, src2)) is None  # the file is gone


@pytest.mark.parametrize(
    ("kwargs", "exc", "match"),
    [
        ({}, ValueError, "exactly one of"),
        ({"urdf": "a.urdf", "robot": "ur5"}, ValueError, "exactly one of"),
        ({"robot": "nope", "end_link": "x"}, ValueError, "unknown robot 'nope'"),
        ({"urdf": "a.urdf"}, ValueError, "needs --end-link"),
        ({"urdf": "/nonexistent/a.urdf", "end_link": "tool0"}, FileNotFoundError, "not found"),
    ],
)
def test_load_robot_bad_input(kwargs: dict[str, str], exc: type[Exception], match: str) -> None:
    with pytest.raises(exc, match=match):
        load_robot(**kwargs)


def test_evaluate_on_data(tmp_path: Path) -> None:
    layer = exact_2r()
    q = (2 * torch.rand(40, 2, generator=torch.Generator().manual_seed(6), dtype=F64) - 1) * 3.0
    path = tmp_path / "test.csv"
    write_data(path, q, p2r(q), joint_columns="a,b")
    meta = {
        "joint_columns": ["a", "b"],
        "train_theta_min": [-1.0, -1.0],
        "train_theta_max": [1.0, 1.0],
    }
    rows = evaluate_on_data(layer, path, metadata=meta)
    inside = int(((q >= -1.0) & (q <= 1.0)).all(dim=1).sum())
    assert [r[0] for r in rows] == [
        "data: test.csv",
        "  inside training range",
        "  outside training range",
    ]
    assert rows[0][1].n == 40 and rows[1][1].n == inside and rows[2][1].n == 40 - inside
    bound_mm, _ = exact_2r_bounds(layer)
    assert all(s.max_mm <= bound_mm for _, s in rows)
    with pytest.raises(ValueError, match="joint layout"):
        evaluate_on_data(layer, path, metadata=meta, robot=load("puma560"))


def test_layer_for_data(tmp_path: Path) -> None:
    q = torch.tensor([[0.1, 0.2, 0.3], [0.4, -0.5, 0.9]], dtype=F64)
    path = tmp_path / "rrp.csv"
    write_data(path, q, torch.zeros(2, 3, dtype=F64), joint_columns="q1,q2,q3")
    layer, table = layer_for_data(path, joint_types="RRP")
    assert layer.joint_codes == "RRP" and layer.out_features == 3
    assert list(layer.prismatic_limits) == [(0.3, 0.9)]  # the data's range
    torch.testing.assert_close(table.theta, q)
    lo, hi = default_joint_limits(layer)
    torch.testing.assert_close(lo, torch.tensor([-math.pi, -math.pi, 0.3], dtype=F64))
    torch.testing.assert_close(hi, torch.tensor([math.pi, math.pi, 0.9], dtype=F64))
    with pytest.raises(ValueError, match="needs --joint-types"):
        layer_for_data(path)
    with pytest.raises(ValueError, match="disagrees with the robot's RR"):
        layer_for_data(path, load("paper_2r"), joint_types="RRP")


def test_public_names_live_in_evaluation_not_at_the_top_level() -> None:
    """Since issue 24 the top level exports the ~20 names a user starts from; these stay public
    in :mod:`kbmap_torch.evaluation`."""
    for name in (
        "RegionSpec",
        "parse_region",
        "ErrorStats",
        "error_stats",
        "evaluate_on_robot",
        "evaluate_on_data",
        "load_robot",
        "sample_targets",
    ):
        assert name in kbmap_torch.evaluation.__all__ and name not in kbmap_torch.__all__
