"""Online calibration: predict-then-update and change detection (issue 27, item 3).

Ground truth: a perturbed arm written out directly (``Truth``, tests/test_calibration_export.py)
whose tool is moved by a known amount at a known row; the chain's Jacobian against forward-mode
autograd through :meth:`CalibratedChain.moved`.
"""

from __future__ import annotations

import copy
import functools
import math

import pytest
import torch
from numerics import gamma
from test_calibration_export import GEO, TILT, Truth

from kbmap_torch import so3
from kbmap_torch.calibration import Calibration, calibrate
from kbmap_torch.calibration.update import ALLOWANCE, cusum_threshold
from kbmap_torch.pose import features_to_pose

F64 = torch.float64
NOISE = 1e-4
MOVE = torch.tensor([0.002, 0.0, 0.0], dtype=F64)  # the tool moved by 2 mm


@functools.cache
def _setup(
    form: str, methods: tuple[str, ...] = GEO, name: str = "ur5"
) -> tuple[Truth, Calibration]:
    tr = Truth(name, 3)
    th = tr.theta(80)
    return tr, calibrate(tr.robot, th, tr.measure(th, form, NOISE), methods=methods)


def _fresh(
    form: str, methods: tuple[str, ...] = GEO, name: str = "ur5"
) -> tuple[Truth, Calibration]:
    tr, cal = _setup(form, methods, name)
    return copy.deepcopy(tr), copy.deepcopy(cal)


def _row_errors(pred: torch.Tensor, y: torch.Tensor, form: str) -> torch.Tensor:
    if form == "pose":
        return (pred[:, :3, 3] - y[:, :3, 3]).norm(dim=-1)
    if form == "point":
        return (pred - y).norm(dim=-1)
    return (pred - y).pow(2).sum(-1).mean(-1).sqrt()


def _moved_stream(tr: Truth, form: str, n: int, at: int) -> tuple[torch.Tensor, torch.Tensor]:
    th = tr.theta(n)
    y = tr.measure(th, form, NOISE)
    if form == "pose":
        x = tr.x.clone()
        x[:3, 3] += MOVE
    else:
        x = tr.points + MOVE
    y[at:] = tr.measure(th[at:], form, NOISE, x)
    return th, y


# ----------------------------------------------------------------------------- the chain
@pytest.mark.parametrize(
    ("form", "methods", "name"),
    [
        ("point", GEO, "stanford"),
        ("points", TILT, "ur5"),
        ("pose", TILT, "ur5"),
        ("pose", GEO, "stanford"),
    ],
)
def test_chain_predicts_the_model_and_its_jacobian_is_the_derivative(form, methods, name) -> None:
    tr, cal = _setup(form, methods, name)
    chain = cal.chain
    assert chain is not None
    th = tr.theta(20)
    pred = chain.predict(th)
    pred = pred[:, 0] if form == "point" else pred
    scale = float(pred.abs().max()) + 1.0
    # the same chain product in another order (the TT contraction; 4x4 products over d
    # joints); the model's raw output (predict projects a pose's rotation onto SO(3))
    with torch.no_grad():
        raw = cal.model(th)
    raw = features_to_pose(raw, project=False) if form == "pose" else raw.reshape(pred.shape)
    assert float((pred - raw).abs().max()) <= 10 * gamma(20 * chain.n_joints) * scale
    mots = chain.motions(th[:3])
    for i in range(3):
        got, jac = chain.row_jacobian(mots[i], th[i])

        def position(delta: torch.Tensor, i: int = i) -> torch.Tensor:
            out = chain.moved(delta).predict(th[i : i + 1])[0]
            return out[:3, 3] if form == "pose" else out.reshape(-1)

        zero = torch.zeros(chain.n_local, dtype=F64)
        ref = torch.func.jacfwd(position)(zero)
        tol = 10 * gamma(20 * chain.n_joints) * (float(ref.abs().max()) + 1.0)
        assert float((jac[: ref.shape[0]] - ref).abs().max()) <= tol
        if form == "pose":

            def rotation(delta: torch.Tensor, i: int = i, at: torch.Tensor = got) -> torch.Tensor:
                out = chain.moved(delta).predict(th[i : i + 1])[0]
                return so3.log(out[:3, :3] @ at[:3, :3].T)

            # the log reference is exact only up to the chain's own orthogonality defect
            eye = torch.eye(3, dtype=F64)
            defect = float((got[:3, :3] @ got[:3, :3].T - eye).abs().max())
            tol_r = tol + 10 * defect * (float(ref.abs().max()) + 1.0)
            assert float((jac[3:] - torch.func.jacfwd(rotation)(zero)).abs().max()) <= tol_r


# ----------------------------------------------------------------------------- the stream
@pytest.mark.parametrize("form", ["point", "points", "pose"])
def test_a_moved_tool_is_detected_and_followed(form: str) -> None:
    tr, cal = _fresh(form)
    n, at = 260, 120
    th, y = _moved_stream(tr, form, n, at)
    frozen = _row_errors(cal.predict(th), y, form)
    up = cal.update(th, y)
    assert up.errors.shape == (n,) and up.statistic.shape == (n,)
    # the first row is predicted by the calibration as it was: errors come before learning
    assert math.isclose(float(up.errors[0]), float(frozen[0]), rel_tol=1e-9)
    # detected within a few rows of the move (2 mm against ~0.2 mm errors), not before it
    assert up.change_at is not None and at <= up.change_at <= at + 5
    assert all(c >= at for c in up.changes)
    # followed: the last rows are back near the noise, the frozen calibration is 2 mm off
    late = up.errors[-60:].pow(2).mean().sqrt()
    assert float(frozen[-60:].pow(2).mean().sqrt()) > 1.5e-3
    assert float(late) < 3 * up.noise_m
    # the calibration now predicts the moved tool, its frames follow
    th_t = tr.theta(50)
    if form == "pose":
        x = tr.x.clone()
        x[:3, 3] += MOVE
    else:
        x = tr.points + MOVE
    y_t = tr.measure(th_t, form, 0.0, x)
    assert float(_row_errors(cal.predict(th_t), y_t, form).pow(2).mean().sqrt()) < 3 * up.noise_m
    assert torch.equal(cal.base_transform, cal.chain.base.to(cal.base_transform))


def test_stationary_stream_keeps_the_accuracy_and_does_not_alarm() -> None:
    tr, cal = _fresh("points")
    th = tr.theta(300)
    y = tr.measure(th, "points", NOISE)
    frozen = _row_errors(cal.predict(th), y, "points")
    up = cal.update(th, y)
    assert len(up.changes) <= 1  # the design rate is 1e-3 per row
    rms, rms_frozen = up.errors.pow(2).mean().sqrt(), frozen.pow(2).mean().sqrt()
    assert float(rms) < 1.1 * float(rms_frozen)


def test_split_calls_and_save_load_continue_the_same_stream(tmp_path) -> None:
    tr, cal = _fresh("pose")
    th, y = _moved_stream(tr, "pose", 80, 40)
    whole = copy.deepcopy(cal).update(th, y)
    first = cal.update(th[:30], y[:30])
    size = {k: tuple(v.shape) for k, v in cal.online.items() if isinstance(v, torch.Tensor)}
    cal.save(tmp_path / "c.pt")
    back = Calibration.load(tmp_path / "c.pt")  # weights_only=True
    second = back.update(th[30:], y[30:])
    errs = torch.cat([first.errors, second.errors])
    assert float((errs - whole.errors).abs().max()) <= 1e-12
    assert tuple(first.changes) + tuple(c + 30 for c in second.changes) == whole.changes
    # memory does not grow with the stream
    assert size == {
        k: tuple(v.shape) for k, v in back.online.items() if isinstance(v, torch.Tensor)
    }
    assert back.online["rows"] == 80


# ----------------------------------------------------------------------------- the detector
def test_cusum_threshold_gives_the_stated_false_alarm_rate() -> None:
    g = torch.Generator().manual_seed(1)
    ref = torch.randn(400, 3, generator=g, dtype=F64).pow(2).mean(-1)  # chi² with 3 dof / 3
    rate = 0.01
    h = cusum_threshold(ref, rate)
    # a long stationary stream from the same law, the CUSUM restarted after each alarm
    stream = torch.randn(200_000, 3, generator=g, dtype=F64).pow(2).mean(-1)
    s, alarms = 0.0, 0
    for v in (stream - ALLOWANCE).tolist():
        s = max(0.0, s + v)
        if s > h:
            alarms, s = alarms + 1, 0.0
    measured = alarms / 200_000
    # the threshold's own simulation (128 streams x 400 rows at rate 0.01: ~500 alarms, a
    # relative sd of ~5 %) from the moments of 400 reference rows (their variance to ~7 %,
    # which moves the rate by ~25 %); the check: ~2000 alarms (sd ~2 %)
    assert 0.65 * rate < measured < 1.5 * rate
    with pytest.raises(ValueError, match="at least 5"):
        cusum_threshold(ref[:3], rate)
    with pytest.raises(ValueError, match="false_alarm_rate"):
        cusum_threshold(ref, 0.7)


# ----------------------------------------------------------------------------- errors
def test_update_refuses_clear_cases() -> None:
    tr, cal = _fresh("point")
    th = tr.theta(5)
    with pytest.raises(ValueError, match="form"):
        cal.update(th, tr.measure(th, "pose", 0.0))
    with pytest.raises(ValueError, match="theta"):
        cal.update(th[:, :3], tr.measure(th, "point", 0.0))
    with pytest.raises(ValueError, match="memory"):
        cal.update(th, tr.measure(th, "point", 0.0), memory=0.5)
    with pytest.raises(ValueError, match="reference_errors"):
        cal.update(th, tr.measure(th, "point", 0.0), reference_errors=[1e-4, 2e-4])
    tt_tr = Truth("ur5", 3)
    th_c = tt_tr.theta(40)
    tt = calibrate(
        tt_tr.robot, th_c, tt_tr.measure(th_c, "point", NOISE), methods=("TT, nominal prior",)
    )
    assert tt.method == "TT, nominal prior"
    with pytest.raises(ValueError, match="TT"):
        tt.update(th, tr.measure(th, "point", 0.0))


# ----------------------------------------------------------------------------- the benchmark
def test_bench_online_calibration_quick(capsys: pytest.CaptureFixture[str], tmp_path) -> None:
    import importlib.util
    from pathlib import Path

    path = Path(__file__).resolve().parent.parent / "scripts" / "bench_online_calibration.py"
    spec = importlib.util.spec_from_file_location("bench_online_calibration", path)
    assert spec is not None and spec.loader is not None
    bench = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(bench)
    threads = torch.get_num_threads()
    try:
        res = bench.main(["--quick", "--json", str(tmp_path / "b.json")])
    finally:
        torch.set_num_threads(threads)
    out = capsys.readouterr().out
    for text in ("URDF round trip", "prequential errors", "synthetic drift", "ms/row"):
        assert text in out, text
    u = res["franka"]["urdf_chosen"]
    assert u["read_back_f64_m"] < 1e-9 and u["read_back_vs_predict_m"] < 1e-9
    p = res["franka"]["prequential"]
    assert (
        p["n"] == 57 and math.isfinite(p["online_rmse_mm"]) and math.isfinite(p["frozen_rmse_mm"])
    )
    for r in res["drift"]:
        assert r["delay_rows"] is not None and r["online_after_mm"] < r["frozen_after_mm"]
    assert (tmp_path / "b.json").exists()
