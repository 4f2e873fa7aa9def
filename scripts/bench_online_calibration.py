#!/usr/bin/env python
"""Online calibration and URDF export benchmark (issue 27, items 2-4).

Usage: python scripts/bench_online_calibration.py [--quick] [--json PATH]

1. **URDF round trip.** Each calibration is exported (``Calibration.to_urdf``) and read back
   with pytorch-kinematics (``kbmap_torch.robots.load_urdf``: its ``SerialChain`` with the
   file's numbers in float64; and pk's own ``build_serial_chain_from_urdf``, which rounds them
   to float32): the largest position difference to ``predict`` over the joint range, and the
   URDF-alone vs full-model errors on held-out measurements.
2. **Prequential table on the shipped data.** Franka FR3 (114 camera poses) in recorded
   order: calibrated on the first half, then ``Calibration.update`` through the rest. TIAGo:
   only the sessions outside the frozen protocol's confirmation step, in time order:
   calibrated on 2021-11-26 (the protocol's validation session), updated through 2021-11-30
   (its training session), rows ordered by their start time. The confirmation sessions
   (2021-11-30 14:03 and 15:04) are reported once at the protocol's end and are not read
   here. Figures: RMS of the prequential errors (each row predicted before it is learned) vs
   the calibration left frozen, and the alarms raised.
3. **Synthetic drift.** A perturbed Panda (7 joints) seen from a random frame, 0.1 mm noise per
   coordinate, measured as one point, 3 markers or a pose: calibrated on 100 rows, then a
   stream whose tool moves by 2 mm at a known row: detection delay, prequential RMS vs frozen
   before and after the move; false alarms per 1000 rows on a stationary stream.
4. **Time per row** of the update (1 thread), median over chunks of the streams above.

Calibrations use the chain candidates (``CANDIDATES`` without the two TT ones, which
``update`` cannot move). Every option of ``update`` is left at its default: the detector's
threshold comes from each calibration's own held-out errors inside the API.
"""

from __future__ import annotations

import argparse
import copy
import json
import math
import os
import statistics
import tempfile
import time
import warnings
from pathlib import Path
from typing import Any

import torch

from kbmap_torch import so3
from kbmap_torch.calibration import CANDIDATES, Calibration, calibrate, make_rigid
from kbmap_torch.datasets import load_franka_fr3, load_tiago_mocap
from kbmap_torch.robots import load, load_urdf
from kbmap_torch.tensor_train import chain_geometry

F64 = torch.float64
CHAIN = tuple(c for c in CANDIDATES if not c.startswith("TT"))
QUICK_CHAIN = ("registration", "geometric")
NOISE = 1e-4
MOVE_M = 2e-3


# ============================================================================== helpers
def row_errors(pred: torch.Tensor, y: torch.Tensor, form: str) -> torch.Tensor:
    """Per-row position error (m): RMS over the points, the frame origin for poses."""
    if form == "pose":
        return (pred[:, :3, 3] - y[:, :3, 3]).norm(dim=-1)
    if form == "point":
        return (pred - y).norm(dim=-1)
    return (pred - y).pow(2).sum(-1).mean(-1).sqrt()


def rms_mm(e: torch.Tensor) -> float:
    return float(e.pow(2).mean().sqrt()) * 1e3 if e.numel() else math.nan


def timed_update(
    cal: Calibration, th: torch.Tensor, y: torch.Tensor, chunk: int = 50
) -> dict[str, Any]:
    """``cal.update`` on row 0 (which also sets the detector up), then in chunks; the errors,
    alarms and the median ms per row over the chunks."""
    errors, changes, per_row = [], [], []
    starts = [0, 1] + list(range(1 + chunk, th.shape[0], chunk))
    for s, e in zip(starts, starts[1:] + [th.shape[0]], strict=True):
        t0 = time.perf_counter()
        up = cal.update(th[s:e], y[s:e])
        dt = time.perf_counter() - t0
        if s > 0:
            per_row.append(dt / up.errors.numel())
        errors.append(up.errors)
        changes += [s + c for c in up.changes]
    return {
        "errors": torch.cat(errors),
        "changes": changes,
        "ms_per_row": statistics.median(per_row) * 1e3 if per_row else math.nan,
    }


def urdf_check(cal: Calibration, val: tuple[torch.Tensor, torch.Tensor] | None) -> dict[str, Any]:
    """Export; read back (pk chain in float64, and pk's own float32 builder) against the URDF's
    chain and against ``predict``; the URDF-alone and full errors on ``val``."""
    import pytorch_kinematics as pk

    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "cal.urdf"
        rep = cal.to_urdf(path, validation=val)
        text = path.read_text()
    assert cal.chain is not None
    lo = torch.tensor(cal.chain.lower, dtype=F64)
    hi = torch.tensor(cal.chain.upper, dtype=F64)
    th = lo + (hi - lo) * torch.rand(
        500, lo.numel(), generator=torch.Generator().manual_seed(9), dtype=F64
    )
    pred = cal.predict(th)
    held = cal.chain.without_compliance().predict(th, scale=False)  # what the URDF holds
    worst = {"f64_vs_urdf": 0.0, "f32_vs_urdf": 0.0, "f64_vs_predict": 0.0}
    for i, link in enumerate(rep.end_links):
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            fk = load_urdf(text, link, "measurement_frame").fk(th)[:, :3, 3]
            pk_chain = pk.build_serial_chain_from_urdf(text.encode(), link, "measurement_frame")
        fk32 = pk_chain.to(dtype=F64).forward_kinematics(th).get_matrix()[:, :3, 3]
        want = (
            pred[:, :3, 3] if cal.form == "pose" else (pred if cal.form == "point" else pred[:, i])
        )
        mine = held[:, :3, 3] if cal.form == "pose" else held[:, i]
        worst["f64_vs_urdf"] = max(worst["f64_vs_urdf"], float((fk - mine).norm(dim=-1).max()))
        worst["f32_vs_urdf"] = max(worst["f32_vs_urdf"], float((fk32 - mine).norm(dim=-1).max()))
        worst["f64_vs_predict"] = max(
            worst["f64_vs_predict"], float((fk - want).norm(dim=-1).max())
        )
    return {
        "method": cal.method,
        "dropped": list(rep.dropped),
        "read_back_f64_m": worst["f64_vs_urdf"],
        "read_back_f32_builder_m": worst["f32_vs_urdf"],
        "read_back_vs_predict_m": worst["f64_vs_predict"],
        "deviation_max_mm": rep.deviation_max_mm,
        "deviation_rms_mm": rep.deviation_rms_mm,
        "validation": rep.validation,
    }


def prequential(cal: Calibration, th: torch.Tensor, y: torch.Tensor) -> dict[str, Any]:
    frozen = row_errors(cal.predict(th).to(F64), y, cal.form)
    run = timed_update(cal, th, y, chunk=th.shape[0])
    return {
        "n": int(th.shape[0]),
        "method": cal.method,
        "online_rmse_mm": rms_mm(run["errors"]),
        "frozen_rmse_mm": rms_mm(frozen),
        "online_second_half_mm": rms_mm(run["errors"][th.shape[0] // 2 :]),
        "frozen_second_half_mm": rms_mm(frozen[th.shape[0] // 2 :]),
        "alarms": run["changes"],
        "ms_per_row": run["ms_per_row"],
        "threshold": cal.online["threshold"] if cal.online else math.nan,
    }


# ============================================================================== shipped data
def franka(quick: bool) -> dict[str, Any]:
    data = load_franka_fr3()
    robot = load("panda")
    half = len(data) // 2
    th, y = data.theta, data.camera_poses
    methods = QUICK_CHAIN if quick else CHAIN
    cal = calibrate(robot, th[:half], y[:half], methods=methods, seed=0)
    geo = (
        cal
        if cal.method == "geometric"
        else calibrate(robot, th[:half], y[:half], methods=("geometric",))
    )
    chosen = urdf_check(cal, (th[half:], y[half:]))
    out = {
        "split": f"calibrated on rows 0-{half - 1}, updated through rows {half}-{len(data) - 1} (recorded order)",
        "urdf_chosen": chosen,
        "urdf_geometric": chosen if geo is cal else urdf_check(geo, (th[half:], y[half:])),
    }
    out["prequential"] = prequential(copy.deepcopy(cal), th[half:], y[half:])
    return out


def tiago(quick: bool) -> dict[str, Any] | None:
    from kbmap_torch.datasets.tiago_mocap import load_tiago_robot

    try:
        robot = load_tiago_robot()
    except FileNotFoundError as exc:  # example-robot-data (the TIAGo URDF) not installed
        print(f"TIAGo: skipped ({exc})")
        return None
    first, second = load_tiago_mocap("validation"), load_tiago_mocap("training")  # 11-26, 11-30
    assert float(first.t_start.max()) < float(second.t_start.min())  # time order
    o1, o2 = first.t_start.argsort(), second.t_start.argsort()
    th1, y1 = first.theta[o1], first.points[o1]
    th2, y2 = second.theta[o2], second.points[o2]
    methods = QUICK_CHAIN if quick else CHAIN
    cal = calibrate(robot, th1, y1, methods=methods, seed=0)
    geo = cal if cal.method == "geometric" else calibrate(robot, th1, y1, methods=("geometric",))
    return {
        "split": (
            f"calibrated on {first.session_id} ({len(first)} rows), updated through "
            f"{second.session_id} ({len(second)} rows) in time order; the confirmation "
            "sessions are not used"
        ),
        "urdf_chosen": urdf_check(cal, (th2, y2)),
        "urdf_geometric": urdf_check(geo, (th2, y2)),
        "prequential": prequential(copy.deepcopy(cal), th2, y2),
    }


# ============================================================================== synthetic drift
class Drift:
    """A perturbed Panda seen from a random frame; the tool moves by ``MOVE_M`` on request."""

    def __init__(self, seed: int = 0) -> None:
        self.robot = load("panda")
        g = torch.Generator().manual_seed(seed)
        self.gen = g
        self.geom = chain_geometry(self.robot)
        d = self.geom.n_joints
        tw = 2e-3 * torch.randn(d, 6, generator=g, dtype=F64)
        self.origins = self.geom.origins @ make_rigid(so3.exp(tw[:, :3]), tw[:, 3:])
        self.y = make_rigid(
            so3.exp(torch.randn(3, generator=g, dtype=F64)), torch.randn(3, generator=g, dtype=F64)
        )
        self.x = make_rigid(
            so3.exp(torch.randn(3, generator=g, dtype=F64)),
            0.1 * torch.randn(3, generator=g, dtype=F64),
        )
        self.points = 0.1 * torch.randn(3, 3, generator=g, dtype=F64)
        direction = torch.randn(3, generator=g, dtype=F64)
        self.move = MOVE_M * direction / direction.norm()

    def theta(self, n: int) -> torch.Tensor:
        lo, hi = self.robot.limits
        return lo + (hi - lo) * torch.rand(n, lo.numel(), generator=self.gen, dtype=F64)

    def measure(self, theta: torch.Tensor, form: str, moved: bool) -> torch.Tensor:
        t = torch.eye(4, dtype=F64).expand(theta.shape[0], 4, 4)
        for k in range(self.geom.n_joints):
            rot = so3.exp(self.geom.axes[k] * theta[:, k : k + 1])
            t = t @ self.origins[k] @ make_rigid(rot, torch.zeros(theta.shape[0], 3, dtype=F64))
        t = self.y @ t @ self.geom.end
        if form == "pose":
            x = self.x.clone()
            if moved:
                x[:3, 3] += self.move
            out = t @ x
            out[:, :3, 3] += NOISE * torch.randn(theta.shape[0], 3, generator=self.gen, dtype=F64)
            return out
        pts = (self.points + self.move) if moved else self.points
        pts = pts[:1] if form == "point" else pts
        out = torch.einsum("mij,nj->mni", t[:, :3, :3], pts) + t[:, None, :3, 3]
        out = out + NOISE * torch.randn(out.shape, generator=self.gen, dtype=F64)
        return out[:, 0] if form == "point" else out


def drift(form: str, quick: bool) -> dict[str, Any]:
    tr = Drift(1)
    n_cal, n, at, n_stat = (40, 90, 40, 60) if quick else (100, 3000, 1500, 4000)
    th = tr.theta(n_cal)
    cal = calibrate(tr.robot, th, tr.measure(th, form, False), methods=QUICK_CHAIN)
    stat = copy.deepcopy(cal)
    ts = tr.theta(n)
    ys = torch.cat([tr.measure(ts[:at], form, False), tr.measure(ts[at:], form, True)])
    frozen = row_errors(cal.predict(ts), ys, form)
    run = timed_update(cal, ts, ys)
    after = [c for c in run["changes"] if c >= at]
    th_s = tr.theta(n_stat)
    s_run = timed_update(stat, th_s, tr.measure(th_s, form, False))
    e = run["errors"]
    settle = at + 100 if not quick else at + 30
    return {
        "form": form,
        "rows": n,
        "move_at": at,
        "detected_at": after[0] if after else None,
        "delay_rows": (after[0] - at) if after else None,
        "alarms_before_move": [c for c in run["changes"] if c < at],
        "alarms_after_move": after,
        "online_before_mm": rms_mm(e[:at]),
        "frozen_before_mm": rms_mm(frozen[:at]),
        "settle_rows": settle - at,
        "online_after_mm": rms_mm(e[settle:]),
        "frozen_after_mm": rms_mm(frozen[settle:]),
        "stationary_rows": n_stat,
        "stationary_alarms": len(s_run["changes"]),
        "false_alarms_per_1000": 1000.0 * len(s_run["changes"]) / n_stat,
        "design_rate_per_1000": 1000.0 * float(stat.online["false_alarm_rate"]),
        "noise_mm": float(stat.online["noise_m"]) * 1e3,
        "ms_per_row": statistics.median([run["ms_per_row"], s_run["ms_per_row"]]),
    }


# ============================================================================== report
def _fmt_urdf(name: str, r: dict[str, Any]) -> str:
    v = r["validation"] or {}
    return (
        f"  {name:18s} {r['method']:30s} {r['read_back_f64_m']:9.1e} {r['read_back_f32_builder_m']:9.1e} "
        f"{r['read_back_vs_predict_m']:10.1e} {r['deviation_max_mm']:9.3f} {r['deviation_rms_mm']:8.3f} "
        f"{v.get('urdf_rmse_mm', math.nan):9.3f} {v.get('full_rmse_mm', math.nan):8.3f}"
        + (f"  {', '.join(r['dropped'])}" if r["dropped"] else "")
    )


def report(res: dict[str, Any]) -> str:
    lines = [
        "== URDF round trip: 500 configurations in the joint limits; the file read back by "
        "pytorch-kinematics (load_urdf: float64 chain; pk's own float32 builder) vs the URDF's "
        "chain and vs predict (m); URDF vs full model over the joint range (mm); held-out "
        "position RMSE (mm) of the URDF alone and of the full model on the update rows ==",
        f"  {'data':18s} {'model':30s} {'f64 back':>9s} {'f32 back':>9s} {'vs predict':>10s} "
        f"{'dev max':>9s} {'dev rms':>8s} {'URDF held':>9s} {'full':>8s}  not held",
    ]
    for data in ("franka", "tiago"):
        if res.get(data):
            for k in ("urdf_chosen", "urdf_geometric"):
                lines.append(_fmt_urdf(f"{data} {k.split('_')[1]}", res[data][k]))
    lines.append("== prequential errors on the shipped data (position RMS, mm) ==")
    lines.append(
        f"  {'data':8s} {'model':30s} {'n':>4s} {'online':>8s} {'frozen':>8s} {'2nd half on':>12s} {'frozen':>8s} {'ms/row':>7s}  alarms"
    )
    for data in ("franka", "tiago"):
        if res.get(data):
            p = res[data]["prequential"]
            lines.append(
                f"  {data:8s} {p['method']:30s} {p['n']:4d} {p['online_rmse_mm']:8.3f} {p['frozen_rmse_mm']:8.3f} "
                f"{p['online_second_half_mm']:12.3f} {p['frozen_second_half_mm']:8.3f} {p['ms_per_row']:7.2f}  {p['alarms']}"
            )
            lines.append(f"           {res[data]['split']}")
    lines.append(
        f"== synthetic drift: Panda, {NOISE * 1e3:.1f} mm noise per coordinate, tool moved by {MOVE_M * 1e3:.0f} mm =="
    )
    lines.append(
        f"  {'form':6s} {'rows':>5s} {'move':>5s} {'delay':>5s} {'before on/frozen':>17s} {'after on/frozen':>16s} "
        f"{'FA/1000 (design)':>17s} {'ms/row':>7s}  alarms before / after the move"
    )
    for r in res["drift"]:
        lines.append(
            f"  {r['form']:6s} {r['rows']:5d} {r['move_at']:5d} {str(r['delay_rows']):>5s} "
            f"{r['online_before_mm']:8.3f}/{r['frozen_before_mm']:<8.3f} {r['online_after_mm']:7.3f}/{r['frozen_after_mm']:<8.3f} "
            f"{r['false_alarms_per_1000']:7.2f} ({r['design_rate_per_1000']:.1f})    {r['ms_per_row']:7.2f}  "
            f"{r['alarms_before_move']} / {r['alarms_after_move'][:6]}"
        )
    lines.append(
        f"  'after' from {res['drift'][0]['settle_rows']} rows after the move; FA/1000 on a separate stationary stream of "
        f"{res['drift'][0]['stationary_rows']} rows; design: the detector's false_alarm_rate"
    )
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> dict[str, Any]:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument(
        "--quick", action="store_true", help="small sizes, the quick candidates, no TIAGo"
    )
    ap.add_argument("--json", default=None, help="also write the figures to this JSON file")
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    load1 = os.getloadavg()
    print(f"load average at the start (1/5/15 min): {load1[0]:.2f} {load1[1]:.2f} {load1[2]:.2f}")
    print(f"torch {torch.__version__}, 1 thread")
    res: dict[str, Any] = {"quick": args.quick, "load_start": list(load1)}
    res["franka"] = franka(args.quick)
    res["tiago"] = None if args.quick else tiago(args.quick)
    res["drift"] = [drift(f, args.quick) for f in ("point", "points", "pose")]
    res["load_end"] = list(os.getloadavg())
    print(report(res))
    print(f"load average at the end (1/5/15 min): {' '.join(f'{v:.2f}' for v in res['load_end'])}")
    if args.json:
        Path(args.json).write_text(json.dumps(res, indent=1, default=_plain))
    return res


def _plain(o: Any) -> Any:
    if isinstance(o, torch.Tensor):
        return o.tolist()
    raise TypeError(type(o).__name__)


if __name__ == "__main__":
    main()
