"""Measurement files as instruments write them, calibration files everywhere, reports (issue 26).

Rotation conversions are checked against an independent construction (products of elementary
rotation matrices; Rodrigues' formula for quaternions); the file readers against poses
synthesised from a shipped URDF.
"""

from __future__ import annotations

import csv
import json
import math
from pathlib import Path

import pytest
import torch

from kbmap_torch import save_model, so3
from kbmap_torch.calibration import (
    Calibration,
    CompliantChain,
    CompliantModel,
    calibrate,
    make_rigid,
    read_like_training,
    read_measurements,
)
from kbmap_torch.cli import main
from kbmap_torch.io import load_model_file
from kbmap_torch.robots import load, load_urdf

F64 = torch.float64
EPS = torch.finfo(F64).eps


def elementary(axis: str, t: float) -> torch.Tensor:
    c, s = math.cos(t), math.sin(t)
    m = {
        "x": [[1, 0, 0], [0, c, -s], [0, s, c]],
        "y": [[c, 0, s], [0, 1, 0], [-s, 0, c]],
        "z": [[c, -s, 0], [s, c, 0], [0, 0, 1]],
    }[axis.lower()]
    return torch.tensor(m, dtype=F64)


# ============================================================================== rotations
@pytest.mark.parametrize("conv", ["XYZ", "ZYX", "ZXZ", "xyz", "zyx", "zxz"])
def test_from_euler_matches_products_of_elementary_rotations(conv: str) -> None:
    g = torch.Generator().manual_seed(0)
    ang = (torch.rand(20, 3, generator=g, dtype=F64) * 2 - 1) * math.pi
    got = so3.from_euler(ang, conv, degrees=False)
    for i in range(20):
        r = [elementary(a, float(t)) for a, t in zip(conv, ang[i], strict=True)]
        # intrinsic: R = R1 R2 R3 (about the rotated axes); extrinsic: R = R3 R2 R1
        want = r[0] @ r[1] @ r[2] if conv.isupper() else r[2] @ r[1] @ r[0]
        assert (got[i] - want).abs().max() < 16 * EPS
    deg = so3.from_euler(torch.rad2deg(ang), conv, degrees=True)
    assert (deg - got).abs().max() < 64 * EPS


def test_from_quaternion_both_orders_match_rodrigues() -> None:
    g = torch.Generator().manual_seed(1)
    axis = torch.randn(10, 3, generator=g, dtype=F64)
    axis = axis / axis.norm(dim=-1, keepdim=True)
    phi = torch.rand(10, generator=g, dtype=F64) * math.pi
    w, v = torch.cos(phi / 2), torch.sin(phi / 2)[:, None] * axis
    k = so3.skew(axis)
    eye = torch.eye(3, dtype=F64)
    want = eye + torch.sin(phi)[:, None, None] * k + (1 - torch.cos(phi))[:, None, None] * (k @ k)
    wxyz = torch.cat([w[:, None], v], 1)
    xyzw = torch.cat([v, w[:, None]], 1)
    assert (so3.from_quaternion(wxyz, "wxyz") - want).abs().max() < 16 * EPS
    assert (so3.from_quaternion(xyzw, "xyzw") - want).abs().max() < 16 * EPS
    # not normalised (an instrument's rounding): normalised here
    assert (so3.from_quaternion(3.0 * wxyz, "wxyz") - want).abs().max() < 16 * EPS


def test_rotation_conversion_errors() -> None:
    z = torch.zeros(3, dtype=F64)
    for bad in ("XYz", "XXY", "XY", "ABC", "xyzx"):
        with pytest.raises(ValueError, match="Euler convention"):
            so3.from_euler(z, bad, degrees=True)
    with pytest.raises(ValueError, match="wxyz"):
        so3.from_quaternion(torch.ones(4, dtype=F64), "xwyz")
    with pytest.raises(ValueError, match="zero quaternion"):
        so3.from_quaternion(torch.zeros(4, dtype=F64), "wxyz")


# ============================================================================== files
def _poses(n: int, seed: int) -> tuple[torch.Tensor, torch.Tensor]:
    robot = load("ur5")
    g = torch.Generator().manual_seed(seed)
    th = (torch.rand(n, 6, generator=g, dtype=F64) * 2 - 1) * 3.0
    y = make_rigid(so3.exp(torch.tensor([0.2, -0.1, 1.5], dtype=F64)),
                   torch.tensor([1.5, 0.2, -0.3], dtype=F64))  # fmt: skip
    x = make_rigid(so3.exp(torch.tensor([0.0, 0.4, 0.1], dtype=F64)),
                   torch.tensor([0.01, 0.0, 0.1], dtype=F64))  # fmt: skip
    return th, y @ robot.fk(th) @ x


def _write(path: Path, header: list[str], rows: list[list[float]], sep: str, comma: bool) -> None:
    with open(path, "w", newline="") as fh:
        w = csv.writer(fh, delimiter=sep)
        w.writerow(header)
        for r in rows:
            w.writerow([repr(v).replace(".", ",") if comma else repr(v) for v in r])


def test_tracker_export_mm_euler_degrees_decimal_commas(tmp_path: Path) -> None:
    import roma

    th, poses = _poses(30, 2)
    ang = roma.rotmat_to_euler("XYZ", poses[:, :3, :3], degrees=True)
    rows = torch.cat([torch.rad2deg(th), poses[:, :3, 3] * 1000, ang], 1).tolist()
    head = ["J1", "J2", "J3", "J4", "J5", "J6", "X", "Y", "Z", "A", "B", "C"]
    f = tmp_path / "t.csv"
    _write(f, head, rows, ";", True)
    kw = dict(n_joints=6, joint_columns="J1,J2,J3,J4,J5,J6", columns="X,Y,Z,A,B,C")
    th2, m, info = read_measurements(
        f, "pose", units="mm", angles="deg", euler="XYZ", euler_units="deg",
        decimal_comma=True, **kw,
    )  # fmt: skip
    # exact decimal round trip (repr), so only the unit conversions' rounding remains
    assert (th2 - th).abs().max() < 64 * EPS * math.pi
    assert (m - poses).abs().max() < 1e-12
    assert info["lines"] == list(range(2, 32)) and info["read"]["units"] == "mm"
    # extrinsic is another rotation: the convention matters
    _, m_ext, _ = read_measurements(
        f, "pose", units="mm", angles="deg", euler="xyz", euler_units="deg",
        decimal_comma=True, **kw,
    )  # fmt: skip
    assert (m_ext[:, :3, :3] - poses[:, :3, :3]).abs().max() > 0.1
    # no flag: the decimal comma is refused naming the line, the data row and the flag
    with pytest.raises(ValueError, match=r"line 2 \(data row 0\).*--decimal-comma"):
        read_measurements(f, "pose", euler="XYZ", euler_units="deg", **kw)
    with pytest.raises(ValueError, match="degrees or radians"):
        read_measurements(f, "pose", euler="XYZ", decimal_comma=True, **kw)
    with pytest.raises(ValueError, match="units must be one of"):
        read_measurements(f, "pose", units="cm", euler="XYZ", euler_units="deg", **kw)


@pytest.mark.parametrize("order", ["wxyz", "xyzw"])
def test_quaternion_columns_in_both_orders(tmp_path: Path, order: str) -> None:
    import roma

    th, poses = _poses(10, 3)
    q = roma.rotmat_to_unitquat(poses[:, :3, :3])  # xyzw
    q = roma.quat_xyzw_to_wxyz(q) if order == "wxyz" else q
    head = [f"q{k + 1}" for k in range(6)] + ["x", "y", "z"] + [f"q{c}" for c in order]
    f = tmp_path / "q.csv"
    _write(f, head, torch.cat([th, poses[:, :3, 3], q], 1).tolist(), ",", False)
    _, m, info = read_measurements(f, "pose", n_joints=6, quaternion=order)
    assert info["columns"][3:] == [f"q{c}" for c in order]
    assert (m - poses).abs().max() < 64 * EPS
    # named columns are read by name: the other order names the same components
    other = "xyzw" if order == "wxyz" else "wxyz"
    _, m2, _ = read_measurements(f, "pose", n_joints=6, quaternion=other)
    assert (m2 - m).abs().max() < 64 * EPS  # the same rotation (the order of operations differs)
    # named by --columns: taken in the stated order, so the wrong order is another rotation
    cols = "x,y,z," + ",".join(f"q{c}" for c in order)
    _, m3, _ = read_measurements(f, "pose", n_joints=6, quaternion=other, columns=cols)
    assert (m3[:, :3, :3] - poses[:, :3, :3]).abs().max() > 0.1
    with pytest.raises(ValueError, match="file columns"):
        read_measurements(f, "pose", n_joints=6, euler="XYZ", euler_units="deg")


def test_degrees_convert_revolute_joints_only_and_errors_list_the_columns(tmp_path: Path) -> None:
    f = tmp_path / "p.csv"
    _write(f, ["q1", "q2", "a", "b", "c"], [[0.2, 90.0, 1.0, 2.0, 3.0]], ",", False)
    th, m, _ = read_measurements(f, "point", n_joints=2, columns="a,b,c", joint_types="PR",
                                 angles="deg", units="mm")  # fmt: skip
    assert th.tolist() == [[0.2, math.pi / 2]] and torch.allclose(
        m, torch.tensor([[1e-3, 2e-3, 3e-3]], dtype=F64)
    )
    with pytest.raises(
        ValueError, match=r"point: no x, y, z.*file columns: \['q1', 'q2', 'a', 'b', 'c'\]"
    ):
        read_measurements(f, "point", n_joints=2)


def test_parse_errors_name_the_file_line_and_the_data_row(tmp_path: Path) -> None:
    f = tmp_path / "b.csv"
    f.write_text("q1,x,y,z\n0.1,1,2,3\n\n0.2,1,oops,3\n")  # a blank line: line 4 is data row 1
    with pytest.raises(ValueError, match=r"line 4 \(data row 1\), column 'y'"):
        read_measurements(f, "point", n_joints=1)


# ============================================================================== CLI and files
@pytest.fixture(scope="module")
def tracker_cal(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path, list[str]]:
    import roma

    tmp = tmp_path_factory.mktemp("tracker")
    th, poses = _poses(40, 4)
    g = torch.Generator().manual_seed(5)
    poses[:, :3, 3] += 1e-4 * torch.randn(40, 3, generator=g, dtype=F64)
    ang = roma.rotmat_to_euler("ZYX", poses[:, :3, :3], degrees=True)
    f = tmp / "t.csv"
    head = ["J1", "J2", "J3", "J4", "J5", "J6", "X", "Y", "Z", "A", "B", "C"]
    _write(f, head, torch.cat([th, poses[:, :3, 3] * 1000, ang], 1).tolist(), ";", True)
    out = tmp / "cal.pt"
    argv = ["calibrate", "--robot", "ur5", "--data", str(f), "--measure", "pose"]
    argv += ["--joint-columns", "J1,J2,J3,J4,J5,J6", "--columns", "X,Y,Z,A,B,C"]
    argv += ["--euler", "ZYX", "--euler-units", "deg", "--decimal-comma"]
    argv += ["--methods", "registration,joint offsets", "--folds", "2"]
    return f, out, argv


def test_cli_calibrate_a_tracker_export_then_eval_and_ik_on_the_calibration(
    tracker_cal: tuple[Path, Path, list[str]], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    f, out, base = tracker_cal
    # positions in mm read as metres: refused with the hint, exit 1
    assert main(base + ["-o", str(out), "--no-progress"]) == 1
    err = capsys.readouterr().err
    assert "positions look like millimetres" in err and "--units mm" in err
    # --no-checks: a warning, and the command goes on
    assert main(base + ["-o", str(tmp_path / "x.pt"), "--no-progress", "--no-checks",
                        "--methods", "registration"]) == 0  # fmt: skip
    assert "kbmap: warning:" in capsys.readouterr().err
    png = tmp_path / "e.png"
    rc = main(base + ["--units", "mm", "-o", str(out), "--json", "--plot", str(png)])
    assert rc == 0 and png.stat().st_size > 0
    rep = json.loads(capsys.readouterr().out)
    cal = Calibration.load(out)
    assert rep["method"] == cal.method and rep["chosen"]["n_parameters"] > 0
    assert torch.allclose(torch.tensor(rep["base_transform"], dtype=F64), cal.base_transform)
    assert torch.allclose(torch.tensor(rep["tool"], dtype=F64), cal.tool)
    assert [c["name"] for c in rep["candidates"]] == ["registration", "joint offsets"]
    # eval reads the file the same way (units, Euler, decimal commas from the calibration)
    assert main(["eval", "--model", str(out), "--data", str(f), "--json"]) == 0
    res = json.loads(capsys.readouterr().out)
    assert res["n"] == 40 and res["position_rmse_mm"] < 1.0
    # ik takes the calibration file: targets in the measurement frame
    th, meas, _ = read_measurements(f, "pose", n_joints=6, joint_columns="J1,J2,J3,J4,J5,J6",
                                    columns="X,Y,Z,A,B,C", units="mm", euler="ZYX",
                                    euler_units="deg", decimal_comma=True)  # fmt: skip
    target = cal.predict(th[:1])[0, :3, 3]
    assert main(["ik", "--model", str(out), "--target", *map(str, target.tolist()), "--json"]) == 0
    sol = json.loads(capsys.readouterr().out)
    assert sol["converged"] == [True] and sol["true_error_mm"] is None  # no base-frame check
    reached = cal.predict(torch.tensor(sol["q"], dtype=F64))[0, :3, 3]
    assert (reached - target).norm() < 1e-4  # the IK tolerance (0.1 mm)


def test_no_progress_still_says_what_it_does(
    tracker_cal: tuple[Path, Path, list[str]], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    import re

    _, _, argv = tracker_cal
    assert main(argv + ["--units", "mm", "-o", str(tmp_path / "c.pt"), "--no-progress"]) == 0
    out = capsys.readouterr().out
    assert re.search(r"^\d\d:\d\d:\d\d fitting the candidates, choosing on 2-fold", out, re.M)
    assert "positions read in mm" in out


def test_save_model_writes_every_calibrated_model_class(tmp_path: Path) -> None:
    robot = load("ur5")
    g = torch.Generator().manual_seed(6)
    th = (torch.rand(60, 6, generator=g, dtype=F64) * 2 - 1) * 3.0
    y = robot.position(th) + 1e-4 * torch.randn(60, 3, generator=g, dtype=F64)
    cal = calibrate(
        robot, th[:40], y[:40], validation=(th[40:], y[40:]), frame="base",
        methods=("geometric + compliance", "geometric + compliance + tilt", "TT residual"),
    )  # fmt: skip
    kinds = {type(m) for m in cal.models.values()}
    assert CompliantModel in kinds and CompliantChain in kinds
    for name, model in cal.models.items():
        path = tmp_path / "m.pt"
        save_model(model, path, metadata={"from": name})
        mf = load_model_file(path, joint_types="RRRRRR")
        assert type(mf.model) is type(model) and mf.metadata == {"from": name}
        assert mf.outputs == "position"
        with torch.no_grad():
            assert torch.equal(mf.model(th[:5]), model(th[:5]))


def test_cli_urdf_out_export_and_update(
    tracker_cal: tuple[Path, Path, list[str]], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """``--urdf-out``, ``kbmap export`` and ``kbmap calibrate --update`` on one calibration."""
    f, _, argv = tracker_cal
    cal_pt, urdf = tmp_path / "c.pt", tmp_path / "c.urdf"
    argv = argv[: argv.index("--methods")] + ["--methods", "registration,geometric"]
    assert main(argv + ["--units", "mm", "-o", str(cal_pt), "--urdf-out", str(urdf)]) == 0
    assert "wrote " + str(urdf) in capsys.readouterr().out
    cal = Calibration.load(cal_pt)
    robot = load_urdf(urdf.read_text(), "measured", "measurement_frame")
    th, meas = read_like_training(cal, f)
    torch.testing.assert_close(robot.fk(th), cal.predict(th), rtol=0, atol=1e-9)  # the 1 nm
    # export: the same URDF again, and the parameter table
    urdf2, table = tmp_path / "d.urdf", tmp_path / "t.json"
    assert (
        main(["export", "--model", str(cal_pt), "--urdf", str(urdf2), "--table", str(table)]) == 0
    )
    assert urdf2.read_text() == urdf.read_text()
    assert json.loads(table.read_text()) == json.loads(json.dumps(cal.parameter_table()))
    assert main(["export", "--model", str(cal_pt)]) == 1
    assert "--urdf FILE and / or --table" in capsys.readouterr().err
    # update: the rows predicted before they are learned; the state saved and loaded
    out2 = tmp_path / "c2.pt"
    rc = main(["calibrate", "--update", str(cal_pt), "--data", str(f), "-o", str(out2), "--json"])
    assert rc == 0
    rep = json.loads(capsys.readouterr().out)
    assert rep["rows"] == 40 and rep["prequential_rmse_mm"] < 1.0
    assert Calibration.load(out2).online is not None
    assert main(["calibrate", "--robot", "ur5", "--data", str(f), "-o", str(out2)]) == 1
    assert "--measure is required" in capsys.readouterr().err
