"""Sub-second unit tests of calibration/pipeline.py's helpers and calibration/data.py.

The whole-pipeline tests (tests/test_calibration.py) run calibrate() end to end (0.5-1.2 s
each); these pin the helpers' values directly, so a wrong helper fails here at once (and the
mutation scan, scripts/mutation.py, reaches them without a calibrate() run per mutant).
"""

from __future__ import annotations

import functools
import math
import re
import types

import pytest
import torch

from kbmap_torch.calibration.candidates import (
    _fit_tt,
    _model_predict,
    _scaled,
    _subsample,
    _tt_target,
)
from kbmap_torch.calibration.data import (
    is_calibration_file,
    measurement_columns,
    read_measurements,
)
from kbmap_torch.calibration.inputs import _check_rows, _form_of
from kbmap_torch.calibration.progress import _Progress
from kbmap_torch.calibration.registration import _reach
from kbmap_torch.calibration.result import _errors_raw
from kbmap_torch.pose import features_to_pose, pose_to_features
from kbmap_torch.robots import dh_urdf, load_urdf
from kbmap_torch.so3 import exp as so3_exp
from kbmap_torch.tensor_train import TensorTrainKBMap

F64 = torch.float64


def _poses(m: int, seed: int) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    t = torch.zeros(m, 4, 4, dtype=F64)
    t[:, :3, :3] = so3_exp(torch.randn(m, 3, generator=g, dtype=F64))
    t[:, :3, 3] = torch.randn(m, 3, generator=g, dtype=F64)
    t[:, 3, 3] = 1.0
    return t


# ----------------------------------------------------------------------------- data.py
POSE_NAMES = ("x", "y", "z") + tuple(f"R{i}{j}" for i in range(3) for j in range(3))


def test_measurement_columns_defaults_for_each_form() -> None:
    assert measurement_columns(["q1", "x", "y", "z"], "point") == ("x", "y", "z")
    assert measurement_columns(["q1", "x1", "y1", "z1"], "point") == ("x1", "y1", "z1")
    cols = ["q1", "x1", "y1", "z1", "x2", "y2", "z2", "x4", "y4", "z4", "x3", "y3"]
    # consecutive groups from 1: x3/y3 without z3 ends the run (x4.. are not reached)
    assert measurement_columns(cols, "points") == ("x1", "y1", "z1", "x2", "y2", "z2")
    assert measurement_columns(["q1", *POSE_NAMES[::-1]], "pose") == POSE_NAMES


@pytest.mark.parametrize("sep", ["_", ""])
def test_measurement_columns_pose_prefix_is_reordered_to_x_y_z_r(sep: str) -> None:
    block = [f"T{sep}{i}{j}" for i in range(3) for j in range(4)]
    got = measurement_columns(["q1", *block], "pose", "T")
    assert got == (
        f"T{sep}03", f"T{sep}13", f"T{sep}23",
        f"T{sep}00", f"T{sep}01", f"T{sep}02",
        f"T{sep}10", f"T{sep}11", f"T{sep}12",
        f"T{sep}20", f"T{sep}21", f"T{sep}22",
    )  # fmt: skip


def test_measurement_columns_named_columns_are_kept_in_order() -> None:
    assert measurement_columns(["a", "b", "c"], "point", ["c", "a", "b"]) == ("c", "a", "b")
    six = ["a", "b", "c", "d", "e", "f"]
    assert measurement_columns(six, "points", six) == tuple(six)
    assert measurement_columns([], "pose", list(POSE_NAMES)) == POSE_NAMES


@pytest.mark.parametrize(
    ("columns", "measure", "spec", "match"),
    [
        (
            ["x"],
            "posee",
            None,
            r"^measure must be one of \('point', 'points', 'pose'\), got 'posee'",
        ),
        (["q1", "x", "y"], "point", None, r"^point: no x, y, z or x1, y1, z1 columns"),
        (["q1", "x2", "y2", "z2"], "points", None, r"^points: no x1, y1, z1, x2"),
        (["q1", "x", "y", "z"], "pose", None, r"^pose: the file has no x, y, z, R00..R22 columns"),
        (["T_00"], "pose", "T", r"^pose: no columns T_00..T_23 \(or T00..T23\) in the file"),
        (["a", "b"], "pose", ["a", "b"], r"^pose: expected 12 columns .* got 2"),
        (["a"] * 6, "point", ["a", "b", "c", "d", "e", "f"], r"^point: expected 3 columns, got 6"),
        (["a"], "points", ["a", "b", "c", "d"], r"^points: expected 3 n columns, got 4"),
    ],
)
def test_measurement_columns_errors_name_the_problem(columns, measure, spec, match) -> None:
    with pytest.raises(ValueError, match=match):
        measurement_columns(columns, measure, spec)


def _write_csv(path, header: list[str], rows: torch.Tensor) -> None:
    lines = [",".join(header)] + [",".join(repr(float(v)) for v in r) for r in rows]
    path.write_text("\n".join(lines) + "\n")


def test_read_measurements_builds_each_form_from_the_columns(tmp_path) -> None:
    m = 4
    th = torch.arange(m * 2, dtype=F64).reshape(m, 2) / 10
    poses = _poses(m, 1)
    # a prefix block in file order (rows of [R | p]) and two marker points
    block = [f"T_{i}{j}" for i in range(3) for j in range(4)]
    pts = torch.arange(m * 6, dtype=F64).reshape(m, 6) / 7
    data = torch.cat([th, poses[:, :3, :].reshape(m, 12), pts], dim=1)
    header = ["q1", "q2", *block, "x1", "y1", "z1", "x2", "y2", "z2"]
    path = tmp_path / "meas.csv"
    _write_csv(path, header, data)

    theta, meas, used = read_measurements(path, "pose", n_joints=2, columns="T")
    assert theta.dtype == F64 and torch.equal(theta, th)
    torch.testing.assert_close(meas, poses, rtol=0, atol=1e-15)
    assert used == {
        "joint_columns": ["q1", "q2"],
        "columns": list(measurement_columns(header, "pose", "T")),
        "read": {"units": "m", "angles": "rad", "quaternion": None, "euler": None,
                 "euler_units": None, "decimal_comma": False},
        "lines": [2, 3, 4, 5],  # the header is line 1
    }  # fmt: skip

    theta, meas, used = read_measurements(path, "points", n_joints=2)
    assert meas.shape == (m, 2, 3) and torch.equal(meas, pts.reshape(m, 2, 3))
    assert used["columns"] == ["x1", "y1", "z1", "x2", "y2", "z2"]

    theta, meas, _ = read_measurements(path, "point", n_joints=2)
    assert meas.shape == (m, 3) and torch.equal(meas, pts[:, :3])


class _Pickled:
    """An arbitrary object: a file holding one needs pickle, which weights_only refuses."""


def test_is_calibration_file(tmp_path) -> None:
    good, other, junk, nondict = (tmp_path / n for n in ("a.pt", "b.pt", "c.pt", "d.pt"))
    torch.save({"format": "kbmap_torch.calibration/1", "x": torch.zeros(2)}, good)
    torch.save({"format": "kbmap_torch.model/1"}, other)
    junk.write_bytes(b"not a torch file")
    torch.save([1, 2], nondict)
    pickled = tmp_path / "e.pt"
    torch.save({"format": "kbmap_torch.calibration/1", "obj": _Pickled()}, pickled)
    assert is_calibration_file(good)
    assert not is_calibration_file(other)
    assert not is_calibration_file(junk)
    assert not is_calibration_file(nondict)
    assert not is_calibration_file(tmp_path / "missing.pt")
    assert not is_calibration_file(pickled)  # loaded with weights_only=True: refused


# ----------------------------------------------------------------------------- pipeline.py
def test_form_of_and_its_error() -> None:
    assert _form_of(torch.zeros(5, 3), "y") == "point"
    assert _form_of(torch.zeros(5, 4, 4), "y") == "pose"
    assert _form_of(torch.zeros(5, 2, 3), "y") == "points"
    assert _form_of(torch.zeros(5, 1, 3), "y") == "points"
    for bad in (torch.zeros(5, 4), torch.zeros(5, 0, 3), torch.zeros(5, 3, 4), torch.zeros(3)):
        with pytest.raises(
            ValueError, match=rf"^y: expected .* got shape {re.escape(str(tuple(bad.shape)))}"
        ):
            _form_of(bad, "y")


def test_check_rows_names_the_first_five_bad_rows_and_counts_the_rest() -> None:
    _check_rows(torch.zeros(4, 2, 3), "y")  # finite: no error
    t = torch.zeros(9, 2, 3)
    t[1, 0, 2] = math.nan
    t[3, 1, 0] = math.inf
    with pytest.raises(ValueError, match=r"^y: row\(s\) \[1, 3\] contain NaN or inf; drop"):
        _check_rows(t, "y")
    for i in (4, 5, 6, 8):
        t[i, 1, 1] = -math.inf
    with pytest.raises(ValueError, match=r"^y: row\(s\) \[1, 3, 4, 5, 6\] \(and 1 more\) contain"):
        _check_rows(t, "y")


def test_errors_raw_pose_and_points_values() -> None:
    y = _poses(3, 2)
    pred = y.clone()
    pred[:, :3, 3] += torch.tensor([[0.0, 0.0, 0.3], [0.1, 0.2, 0.0], [0.0, 0.0, 0.0]], dtype=F64)
    angles = torch.tensor([0.0, 0.25, 1.5], dtype=F64)
    axis = torch.tensor([0.0, 0.6, 0.8], dtype=F64)
    pred[:, :3, :3] = pred[:, :3, :3] @ so3_exp(angles[:, None] * axis)
    pe, rot = _errors_raw(pred, y, "pose")
    torch.testing.assert_close(pe, torch.tensor([0.09, 0.05, 0.0], dtype=F64))
    assert rot is not None
    torch.testing.assert_close(rot, angles, rtol=0, atol=1e-7)
    # points: squared distance per point, mean over the points
    yp = torch.zeros(2, 2, 3, dtype=F64)
    pp = yp.clone()
    pp[0, 0, 0], pp[0, 1, 1], pp[1, 1, 2] = 1.0, 2.0, 3.0
    pe, rot = _errors_raw(pp, yp, "points")
    assert rot is None
    torch.testing.assert_close(pe, torch.tensor([2.5, 4.5], dtype=F64))


def test_tt_target_and_scaled() -> None:
    y = _poses(3, 3)
    tgt = _tt_target(y, "pose", 2.0)
    assert tgt.shape == (3, 12)
    torch.testing.assert_close(tgt[:, :3], y[:, :3, 3] / 2.0)
    torch.testing.assert_close(tgt[:, 3:], y[:, :3, :3].reshape(3, 9))
    torch.testing.assert_close(tgt[:, 3:], pose_to_features(y)[:, 3:])
    pts = torch.arange(12, dtype=F64).reshape(2, 2, 3)
    assert torch.equal(_tt_target(pts, "points", 5.0), pts.reshape(2, 6))

    tt = TensorTrainKBMap("RR", 12, rank=2, dtype=F64)
    with torch.no_grad():
        tt.right.copy_(torch.randn(tt.right.shape, generator=torch.Generator().manual_seed(4)))
    before = tt.right.detach().clone()
    out = _scaled(tt, 3.0)
    assert torch.equal(tt.right.detach(), before)  # a copy: the input is left alone
    expect = before.clone()
    expect[:, 3] *= 3.0
    assert torch.equal(out.right.detach(), expect)
    theta = torch.randn(5, 2, generator=torch.Generator().manual_seed(5), dtype=F64)
    with torch.no_grad():
        a, b = tt(theta), out(theta)
    torch.testing.assert_close(b[:, :3], 3.0 * a[:, :3])  # translation scaled, rotation kept
    torch.testing.assert_close(b[:, 3:], a[:, 3:])


def test_subsample_keeps_small_sets_and_draws_sorted_distinct_indices() -> None:
    idx = torch.tensor([4, 9, 11])
    assert _subsample(idx, 3, torch.Generator().manual_seed(0)) is idx
    idx = torch.arange(100, 200)
    a = _subsample(idx, 10, torch.Generator().manual_seed(1))
    b = _subsample(idx, 10, torch.Generator().manual_seed(1))
    assert torch.equal(a, b) and a.numel() == 10 and a.unique().numel() == 10
    assert torch.equal(a, a.sort().values) and bool(((a >= 100) & (a < 200)).all())


def test_reach_is_the_rms_distance_of_the_tool_point_floored() -> None:
    a = torch.eye(4, dtype=F64).repeat(2, 1, 1)
    a[0, :3, 3] = torch.tensor([3.0, 0.0, 0.0])
    a[1, :3, 3] = torch.tensor([0.0, 4.0, 0.0])
    tool = torch.eye(4, dtype=F64)
    tool[:3, 3] = torch.tensor([0.0, 0.0, 1.0])  # rotated by a = I: adds 1 along z
    # pose: |(3,0,1)|^2 = 10, |(0,4,1)|^2 = 17
    assert _reach(a, tool, "pose") == pytest.approx(math.sqrt(13.5))
    pts = torch.tensor([[0.0, 0.0, 0.5], [0.0, 0.0, 1.5]], dtype=F64)  # mean point (0, 0, 1)
    assert _reach(a, pts, "points") == pytest.approx(math.sqrt(13.5))
    assert _reach(torch.eye(4, dtype=F64)[None], torch.zeros(1, 3, dtype=F64), "points") == 0.05


def test_progress_plain_lines_count_steps_and_skips(capsys, monkeypatch) -> None:
    import builtins

    real_import = builtins.__import__

    def no_tqdm(name, *args, **kwargs):
        if name.startswith("tqdm"):
            raise ImportError(name)
        return real_import(name, *args, **kwargs)

    monkeypatch.setattr(builtins, "__import__", no_tqdm)
    p = _Progress(True, 5)
    assert p.bar is None
    p.step("a")
    p.skip(0, "none")
    p.skip(-1, "none")
    p.skip(2, "b")
    p.step("c")
    p.close()
    assert p.n == 4
    import re

    err = capsys.readouterr().err
    assert len(re.findall(r"^\[\d\d:\d\d:\d\d\] ", err, flags=re.M)) == 3  # timestamped
    err = re.sub(r"^\[\d\d:\d\d:\d\d\] ", "", err, flags=re.M)
    assert err == "calibrate: 1/5 a\ncalibrate: 3/5 b\ncalibrate: 4/5 c\n"
    q = _Progress(False, 3)
    q.step("x")
    q.skip(1, "y")
    assert q.n == 2 and capsys.readouterr().err == ""


@functools.cache  # robots code only (not mutated by the "calibration" mutation group)
def _chain3():
    urdf = dh_urdf(a=[0.3, 0.25, 0.1], d=[0.1, 0.0, 0.05], alpha=[math.pi / 2, 0.0, 0.0])
    return load_urdf(urdf, "tool0")


def test_model_predict_points_and_pose() -> None:
    robot = _chain3()
    th = torch.randn(6, 3, generator=torch.Generator().manual_seed(6), dtype=F64)
    pose = TensorTrainKBMap.from_robot(robot, "pose", dtype=F64)
    got = _model_predict(pose, th, types.SimpleNamespace(form="pose"), 1)
    torch.testing.assert_close(got, robot.fk(th), rtol=0, atol=1e-6)
    with torch.no_grad():
        assert torch.equal(got, features_to_pose(pose(th), project=False))
    pos = TensorTrainKBMap.from_robot(robot, "position", dtype=F64)
    got = _model_predict(pos, th, types.SimpleNamespace(form="points"), 1)
    assert got.shape == (6, 1, 3)
    torch.testing.assert_close(got[:, 0], robot.fk(th)[:, :3, 3], rtol=0, atol=1e-6)


@pytest.mark.parametrize("form", ["pose", "points"])
@pytest.mark.parametrize("warm", [False, True])
def test_fit_tt_recovers_a_shifted_base_exactly(form: str, warm: bool) -> None:
    """The prior is the exact nominal chain; the measurements are that chain seen from a base
    shifted and turned (the boundaries are free, the cores' ridge costs nothing): the fit must
    reproduce them, in metres, whatever the translation scaling c inside."""
    robot = _chain3()
    lo, hi = robot.limits
    th = lo + (hi - lo) * torch.rand(40, 3, generator=torch.Generator().manual_seed(7), dtype=F64)
    base = torch.eye(4, dtype=F64)
    base[:3, :3] = so3_exp(torch.tensor([0.1, -0.2, 0.3], dtype=F64))
    base[:3, 3] = torch.tensor([0.05, -0.02, 0.1], dtype=F64)
    truth = base @ robot.fk(th).to(F64)
    prior = TensorTrainKBMap.from_robot(robot, "pose" if form == "pose" else "position", dtype=F64)
    y = truth if form == "pose" else truth[:, None, :3, 3]
    setup = types.SimpleNamespace(form=form, rot_length=0.4)
    start = prior if warm else None
    model = _fit_tt(prior, th, y, setup, 1e-6, start, 60)
    assert isinstance(model, TensorTrainKBMap)
    got = _model_predict(model, th, setup, 1)
    err = (got[:, :3, 3] - truth[:, :3, 3]) if form == "pose" else (got[:, 0] - truth[:, :3, 3])
    assert float(err.abs().max()) < 1e-6
    if form == "pose":
        assert float((got[:, :3, :3] - truth[:, :3, :3]).abs().max()) < 1e-6
    # the prior is left alone
    with torch.no_grad():
        torch.testing.assert_close(
            prior(th),
            TensorTrainKBMap.from_robot(robot, "pose" if form == "pose" else "position", dtype=F64)(
                th
            ),
        )


# ----------------------------------------------------------------------------- data.py on a Calibration
def _calibration(metadata=None, candidates=()):
    from kbmap_torch.calibration import Calibration

    robot = _chain3()
    model = TensorTrainKBMap.from_robot(robot, "pose", dtype=F64)
    return Calibration(
        model=model,
        method="tt",
        candidates=candidates,
        base_transform=torch.eye(4, dtype=F64),
        tool=torch.eye(4, dtype=F64),
        form="pose",
        n_points=0,
        n_joints=3,
        selected_on="validation",
        metadata=metadata,
    )


def test_evaluate_file_reads_the_columns_of_the_metadata_or_the_arguments(tmp_path) -> None:
    from kbmap_torch.calibration.data import evaluate_file

    robot = _chain3()
    th = torch.rand(5, 3, generator=torch.Generator().manual_seed(8), dtype=F64)
    poses = robot.fk(th).to(F64)
    poses[:, 0, 3] += 0.002  # 2 mm off along x, rotation exact
    block = [f"T_{i}{j}" for i in range(3) for j in range(4)]
    cols = list(measurement_columns(block, "pose", "T"))
    path = tmp_path / "eval.csv"
    # decoy joint columns q1..q3 (zeros): the metadata's a, b, c must be the ones read
    data = torch.cat([th, torch.zeros(5, 3, dtype=F64), poses[:, :3, :].reshape(5, 12)], dim=1)
    _write_csv(path, ["a", "b", "c", "q1", "q2", "q3", *block], data)
    cal = _calibration(metadata={"joint_columns": ["a", "b", "c"], "columns": cols})
    res = evaluate_file(cal, path)
    assert res["n"] == 5
    assert res["position_rmse_mm"] == pytest.approx(2.0, abs=1e-3)
    assert res["rotation_max_deg"] < 1e-4
    # the arguments override the metadata: q1..q3 = 0 is another configuration
    other = evaluate_file(cal, path, joint_columns=["q1", "q2", "q3"], columns="T")
    expect = cal.errors(torch.zeros(5, 3, dtype=F64), poses)["position_rmse_mm"]
    assert other["position_rmse_mm"] == pytest.approx(expect, rel=1e-9)
    assert abs(expect - 2.0) > 1.0


@pytest.mark.filterwarnings("error:No artists with labels found")  # no empty legend
def test_plot_calibration_errors_draws_registration_and_the_chosen_model(tmp_path, monkeypatch):
    pytest.importorskip("matplotlib")
    import matplotlib.figure

    from kbmap_torch.calibration import CalibrationCandidate
    from kbmap_torch.calibration.data import plot_calibration_errors

    def cand(name, errors, rmse, note=""):
        return CalibrationCandidate(
            name=name, n_parameters=1, position_rmse_mm=rmse, position_max_mm=max(errors, default=0.0),
            rotation_mean_deg=0.0, score=rmse, seconds=0.0, note=note, errors_mm=errors,
        )  # fmt: skip

    cands = [
        cand("registration", (1.0, 2.0, 3.0), 2.16),
        cand("geometric", (9.0, 9.0, 9.0), 9.0),
        cand("tt", (0.5, 0.25, 0.125), 0.33),
    ]
    saved = []
    real = matplotlib.figure.Figure.savefig

    def spy(self, *args, **kwargs):
        saved.append((self, args, kwargs))
        return real(self, *args, **kwargs)

    monkeypatch.setattr(matplotlib.figure.Figure, "savefig", spy)
    out = tmp_path / "err.png"
    plot_calibration_errors(_calibration(candidates=cands), out)
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    ((fig, args, kwargs),) = saved
    assert args == (str(out),) and kwargs == {"dpi": 120}
    (ax,) = fig.axes
    lines = ax.get_lines()
    assert [ln.get_label() for ln in lines] == [
        "registration (RMSE 2.16 mm)",
        "tt (RMSE 0.33 mm)",
    ]
    assert [tuple(ln.get_ydata()) for ln in lines] == [(1.0, 2.0, 3.0), (0.5, 0.25, 0.125)]
    assert [ln.get_marker() for ln in lines] == ["o", "s"]
    assert ax.get_title() == "held-out position error per sample (validation)"
    assert (ax.get_xlabel(), ax.get_ylabel()) == ("validation data row", "mm")
    assert [t.get_text() for t in ax.get_legend().get_texts()] == [ln.get_label() for ln in lines]
    # a skipped or error-less chosen candidate is left out
    saved.clear()
    cands[2] = cand("tt", (), 0.33)
    plot_calibration_errors(_calibration(candidates=cands), out)
    assert [ln.get_label() for ln in saved[0][0].axes[0].get_lines()] == [
        "registration (RMSE 2.16 mm)"
    ]
    saved.clear()
    cands[0] = cand("registration", (1.0,), 1.0, note="skipped: too few samples")
    plot_calibration_errors(_calibration(candidates=cands), out)
    (ax,) = saved[0][0].axes
    assert ax.get_lines() == [] and ax.get_legend() is None  # a note instead
    assert [t.get_text() for t in ax.texts] == ["no per-sample held-out errors in this calibration"]


# ----------------------------------------------------------------------------- frames.py helpers
# (found by the sampled mutation scan: calibrate() recovers from a failing start value, so a
# broken register_points or a dropped pose check did not fail any whole-pipeline test)
def test_check_poses_rejects_each_kind_of_bad_pose_naming_the_row() -> None:
    from kbmap_torch.calibration import check_poses

    good = _poses(3, 10)
    torch.testing.assert_close(check_poses(good, "y"), good, rtol=0, atol=1e-12)
    t = good.clone()
    t[2, 1, 1] = math.nan
    with pytest.raises(ValueError, match=r"^y: row 2 has NaN or inf entries$"):
        check_poses(t, "y")
    t = good.clone()
    t[1, 3, 0] = 0.5
    with pytest.raises(
        ValueError,
        match=r"^y: row 1 is not a rigid transform \(last row \[0\.5, 0\.0, 0\.0, 1\.0\], expected",
    ):
        check_poses(t, "y")
    t = good.clone()
    t[0, :3, 0] *= -1.0  # a reflection: orthogonal, det = -1
    with pytest.raises(
        ValueError, match=r"^y: row 0 is not a rigid transform: its rotation .* det = -1"
    ):
        check_poses(t, "y")


def test_register_points_is_exact_and_names_bad_shapes() -> None:
    from kbmap_torch.calibration import register_points

    truth = _poses(1, 11)[0]
    src = torch.randn(6, 3, generator=torch.Generator().manual_seed(12), dtype=F64)
    dst = src @ truth[:3, :3].T + truth[:3, 3]
    torch.testing.assert_close(register_points(src, dst), truth, rtol=0, atol=1e-12)
    w = torch.tensor([1.0, 2.0, 0.5, 1.0, 3.0, 1.0], dtype=F64)
    torch.testing.assert_close(register_points(src, dst, w), truth, rtol=0, atol=1e-12)
    with pytest.raises(ValueError, match=r"^register_points: expected source and target of shape"):
        register_points(src[None], dst[None])
    with pytest.raises(ValueError, match=r"^register_points: need at least 3 points, got 2$"):
        register_points(src[:2], dst[:2])


def test_start_frames_pose_without_a_base_solves_the_tool_exactly() -> None:
    from kbmap_torch.calibration.registration import _start_frames

    a = _poses(8, 13)
    x = _poses(1, 14)[0]
    y = a @ x  # the measurement frame is the base: Y = I
    yb, tool = _start_frames(a, y, "pose", False, None)
    assert torch.equal(yb, torch.eye(4, dtype=F64))
    torch.testing.assert_close(tool, x, rtol=0, atol=1e-10)
    # with a base to fit: the hand-eye solution
    base = _poses(1, 15)[0]
    yb, tool = _start_frames(a, base @ a @ x, "pose", True, None)
    torch.testing.assert_close(yb, base, rtol=0, atol=1e-9)
    torch.testing.assert_close(tool, x, rtol=0, atol=1e-9)


def test_plot_marks_rejected_rows_at_their_data_rows_and_shows_rotation_errors(tmp_path) -> None:
    pytest.importorskip("matplotlib")
    import matplotlib.figure

    from kbmap_torch.calibration import Calibration, CalibrationCandidate
    from kbmap_torch.calibration.data import plot_calibration_errors

    robot = _chain3()
    th = torch.rand(6, 3, generator=torch.Generator().manual_seed(9), dtype=F64)
    poses = robot.fk(th).to(F64)
    turn = torch.tensor([[1.0, 0, 0], [0, 0.6, -0.8], [0, 0.8, 0.6]], dtype=F64)  # 53.13 deg
    poses[4, :3, :3] = poses[4, :3, :3] @ turn
    errs = (1.0, 2.0, 3.0, 4.0, 5.0)  # CV errors of the kept rows 0, 1, 3, 4, 5
    cand = CalibrationCandidate("tt", 1, 3.3, 5.0, 0.0, 3.3, 0.0, errors_mm=errs)
    cal = Calibration(
        model=TensorTrainKBMap.from_robot(robot, "pose", dtype=F64), method="tt",
        candidates=[cand], base_transform=torch.eye(4, dtype=F64), tool=torch.eye(4, dtype=F64),
        form="pose", n_points=0, n_joints=3, rejected=[2], rejected_errors_mm=[40.0],
        selected_on="2-fold CV", n_samples=6,
    )  # fmt: skip
    saved = []
    real = matplotlib.figure.Figure.savefig

    def spy(self, *args, **kwargs):
        saved.append(self)
        return real(self, *args, **kwargs)

    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(matplotlib.figure.Figure, "savefig", spy)
        plot_calibration_errors(cal, tmp_path / "e.png", th, poses)
    top, bottom = saved[0].axes
    chosen, gone = top.get_lines()
    assert tuple(chosen.get_xdata()) == (0, 1, 3, 4, 5)  # data rows, the rejected one skipped
    assert (tuple(gone.get_xdata()), tuple(gone.get_ydata())) == ((2,), (40.0,))
    assert gone.get_label() == "rejected rows (1)"
    rot, rot_gone = bottom.get_lines()
    y = torch.tensor(rot.get_ydata(), dtype=F64)
    assert bottom.get_ylabel() == "deg" and int(y.argmax()) == 4
    assert abs(float(y[4]) - math.degrees(math.atan2(0.8, 0.6))) < 1e-6  # the model is exact
    assert tuple(rot_gone.get_xdata()) == (2,)
