"""Calibration on real data through the generic ``kbmap_torch.calibration.calibrate``.

* Franka FR3 eye-in-hand (114 camera poses in the checkerboard frame): ``calibrate(panda,
  theta, camera poses)`` with 5-fold cross-validation (seed 0); every candidate's CV position
  RMSE / max (mm) and mean rotation error (deg).
* TIAGo mocap, the frozen protocol: ``calibrate(tiago, training, validation=validation
  session)`` with the BL point (``(m, 3)``) and with the 4-marker body (``(m, 4, 3)``); the
  measurement form with the lower *validation* BL RMSE is the result; both are reported on the
  two confirmation sessions, beside upstream's quoted figures.
* A figure of the per-sample errors before (registration: nominal kinematics + fitted frames)
  and after calibration (the chosen model): Franka held-out CV errors, TIAGo confirmation errors.

    python scripts/bench_calibration.py [--json PATH] [--plot PNG] [--quick]
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from typing import Any

import torch

from kbmap_torch.calibration import Calibration, calibrate
from kbmap_torch.datasets import load_franka_fr3
from kbmap_torch.robots import load

TARGET_TIAGO_MM = 2.2
TARGET_FRANKA_MM = 1.3
TARGET_FRANKA_DEG = 0.15
QUICK_METHODS = ("registration", "joint offsets")


def franka(methods: Any) -> tuple[Calibration, float]:
    data = load_franka_fr3()
    t0 = time.perf_counter()
    cal = calibrate(load("panda"), data.theta, data.camera_poses, folds=5, seed=0, methods=methods)
    return cal, time.perf_counter() - t0


def speed(m: int = 3000) -> dict[str, Any]:
    """One ``calibrate`` call on ``m`` synthetic poses of a perturbed UR5 (5-fold CV)."""
    from kbmap_torch import so3
    from kbmap_torch.calibration import make_rigid
    from kbmap_torch.tensor_train import chain_geometry

    g = torch.Generator().manual_seed(0)
    robot = load("ur5")
    geom = chain_geometry(robot)
    tw = 2e-3 * torch.randn(geom.n_joints, 6, generator=g, dtype=torch.float64)
    origins = geom.origins @ make_rigid(so3.exp(tw[:, :3]), tw[:, 3:])
    lo, hi = robot.limits
    th = lo + (hi - lo) * torch.rand(m, 6, generator=g, dtype=torch.float64)
    t = torch.eye(4, dtype=torch.float64).expand(m, 4, 4)
    zero = torch.zeros(m, 3, dtype=torch.float64)
    for k in range(6):
        t = t @ origins[k] @ make_rigid(so3.exp(geom.axes[k] * th[:, k : k + 1]), zero)
    y_frame = make_rigid(
        so3.exp(torch.tensor([0.3, -1.0, 0.5], dtype=torch.float64)),
        torch.tensor([1.0, 0.2, -0.3], dtype=torch.float64),
    )
    tool = make_rigid(
        so3.exp(torch.tensor([0.0, 1.5, 0.0], dtype=torch.float64)),
        torch.tensor([0.05, 0.0, 0.1], dtype=torch.float64),
    )
    meas = y_frame @ t @ geom.end @ tool
    meas[:, :3, 3] += 2e-4 * torch.randn(m, 3, generator=g, dtype=torch.float64)
    t0, c0 = time.perf_counter(), time.process_time()
    cal = calibrate(robot, th, meas)
    wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    print(f"\n=== speed: calibrate() on {m} synthetic UR5 poses (0.2 mm noise), 5-fold CV")
    print(cal)
    print(f"wall {wall:.1f} s, process CPU {cpu:.1f} s (target: <= 60 s on 2 cores)")
    return {"m": m, "wall_s": wall, "cpu_s": cpu, "chosen": cal.method}


def tiago(methods: Any) -> dict[str, Any] | None:
    from paper.tiago import format_tiago_table, run_tiago_protocol

    try:
        runs = {m: run_tiago_protocol(measure=m, methods=methods) for m in ("bl", "points")}
    except FileNotFoundError as exc:  # example-robot-data (the TIAGo URDF) not installed
        print(f"TIAGo: skipped ({exc})")
        return None
    best = min(runs, key=lambda m: runs[m].rows["chosen (ours)"]["validation"])
    for m, r in runs.items():
        print(
            f"\n--- TIAGo, measured = {m!r}"
            + (" (lower validation RMSE: the result)" if m == best else "")
        )
        print(format_tiago_table(r))
        print(r.calibration.table())
        print(f"time: {r.time_s:.1f} s")
    return {"runs": runs, "best": best}


def main(argv: list[str] | None = None) -> dict[str, Any]:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--json", metavar="PATH", help="write the results as JSON")
    parser.add_argument("--plot", metavar="PNG", help="write the per-sample error figure")
    parser.add_argument(
        "--quick", action="store_true", help=f"only the candidates {QUICK_METHODS} (seconds)"
    )
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    methods: Any = QUICK_METHODS if args.quick else "auto"

    cal_f, t_f = franka(methods)
    print("=== Franka FR3 eye-in-hand: camera pose in the board frame, 114 samples, 5-fold CV")
    print(cal_f)
    print(f"time: {t_f:.1f} s")
    ch = next(c for c in cal_f.candidates if c.name == cal_f.method)
    print(
        f"Franka chosen ({cal_f.method}): CV position RMSE {ch.position_rmse_mm:.3f} mm "
        f"(target <= {TARGET_FRANKA_MM}), rotation mean {ch.rotation_mean_deg:.4f} deg "
        f"(target <= {TARGET_FRANKA_DEG})"
    )
    out: dict[str, Any] = {
        "franka": {
            "candidates": [c.to_dict() for c in cal_f.candidates],
            "chosen": cal_f.method,
            "rejected": list(cal_f.rejected),
            "time_s": t_f,
            "quick": args.quick,
        }
    }
    ti = tiago(methods)
    if ti is not None:
        best = ti["runs"][ti["best"]]
        conf = best.rows["chosen (ours)"]["confirmation"]
        mean = sum(conf) / len(conf)
        print(
            f"\nTIAGo chosen (measured={ti['best']!r}, {best.calibration.method}): confirmation "
            f"RMSE {conf[0]:.2f} / {conf[1]:.2f} mm, mean {mean:.2f} mm (target <= {TARGET_TIAGO_MM})"
        )
        out["tiago"] = {
            "measure": ti["best"],
            "confirmation_mean_mm": mean,
            "runs": {m: r.to_json() for m, r in ti["runs"].items()},
        }
    if not args.quick:
        out["speed"] = speed()
    if args.plot:
        plot(cal_f, ti, args.plot)
        print(f"wrote {args.plot}")
    if args.json:
        with open(args.json, "w", encoding="utf-8") as fh:
            json.dump(out, fh, indent=2, default=float)
        print(f"wrote {args.json}")
    return out


def plot(cal_f: Calibration, ti: dict[str, Any] | None, path: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from kbmap_torch.datasets import load_tiago_mocap, tiago_mocap_sessions

    n = 1 if ti is None else 2
    fig, axes = plt.subplots(1, n, figsize=(6 * n, 4), squeeze=False)
    ax = axes[0, 0]
    by = {c.name: c for c in cal_f.candidates}
    for name, style in (("registration", "o"), (cal_f.method, "s")):
        e = by[name].errors_mm
        ax.plot(
            range(len(e)), e, style, ms=3, label=f"{name} (RMSE {by[name].position_rmse_mm:.2f} mm)"
        )
    ax.set(
        title="Franka FR3: held-out (5-fold CV) camera position error", xlabel="sample", ylabel="mm"
    )
    ax.legend()
    if ti is not None:
        ax = axes[0, 1]
        r = ti["runs"][ti["best"]]
        cal = r.calibration
        sessions = [load_tiago_mocap(i) for i in tiago_mocap_sessions("confirmation")]
        th = torch.cat([s.theta for s in sessions])
        bl = torch.cat([s.bl for s in sessions])
        for name, model, style in (
            ("registration", cal.models.get("registration"), "o"),
            (cal.method, cal.model, "s"),
        ):
            if model is None:
                continue
            with torch.no_grad():
                e = (model(th)[:, :3].double() - bl).norm(dim=1) * 1000
            rmse = float(e.pow(2).mean().sqrt())
            ax.plot(range(len(e)), e.tolist(), style, ms=3, label=f"{name} (RMSE {rmse:.2f} mm)")
        ax.set(title="TIAGo: BL error on the confirmation sessions", xlabel="posture", ylabel="mm")
        ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


if __name__ == "__main__":
    res = main()
    sys.exit(
        0
        if all(
            math.isfinite(c["position_rmse_mm"]) or c["note"] for c in res["franka"]["candidates"]
        )
        else 1
    )
