"""Inverse kinematics on the calibrated Franka FR3 models (issue 27, item 1), one process.

``calibrate()`` on the shipped Franka FR3 eye-in-hand data, once per run (``refit="all"``),
gives the three calibrated model classes: ``"geometric"`` (:class:`TensorTrainKBMap`),
``"geometric + compliance + tilt"`` (:class:`CompliantChain`) and ``"TT residual"``
(:class:`CompliantModel`); the dense :class:`KBMapLayer` of the same arm is the
``"geometric"`` model converted exactly (``to_dense``). Then, on 1 torch thread, medians:

* the kinematics: ``forward`` and ``forward_and_jacobian`` at B = 1 and at the batch IK's
  size (no autograd), interleaved across the models;
* the rule of the small-batch numpy route (``kbmap_torch.tensor_train.numpy_route``): the
  tensor train's numpy route against its torch path at B = 1 ... 4 ``SMALL_BATCH``;
* the IK table: :class:`DampedLeastSquaresIK` (8 restarts, 1 mm / 0.01 rad) on the measured
  camera poses, one target per call (median over targets, models interleaved) and all 114
  targets in one call; success = the fraction converged.

Whether each model takes the IK's small numpy route (the ``numpy_kinematics()`` capability)
is printed beside the table.

    python scripts/bench_calibrated_ik.py [--quick] [--json PATH] [--txt PATH]
"""

from __future__ import annotations

import argparse
import contextlib
import io
import json
import statistics
import time
from pathlib import Path
from typing import Any

import torch
from bench.timing import compare, format_table

from kbmap_torch import DampedLeastSquaresIK
from kbmap_torch.calibration import calibrate
from kbmap_torch.datasets import load_franka_fr3
from kbmap_torch.robots import load
from kbmap_torch.tensor_train import SMALL_BATCH

ROOT = Path(__file__).resolve().parent.parent
CLASSES = {
    "geometric": "TensorTrainKBMap",
    "geometric + compliance + tilt": "CompliantChain",
    "TT residual": "CompliantModel",
}
DENSE = "dense (geometric, to_dense)"
METHODS = ("registration", "geometric", "geometric + compliance") + tuple(CLASSES)[1:]


def models(quick: bool) -> tuple[dict[str, Any], Any, float]:
    """The calibrated models (and the dense layer), the robot and the fit time (s)."""
    data = load_franka_fr3()
    robot = load("panda")
    t0 = time.perf_counter()
    cal = calibrate(
        robot, data.theta, data.camera_poses, folds=2 if quick else 5, seed=0,
        methods=METHODS, refit="all",
    )  # fmt: skip
    fit_s = time.perf_counter() - t0
    out = {name: cal.models[name] for name in CLASSES}
    for name, cls in CLASSES.items():
        if type(out[name]).__name__ != cls:
            raise RuntimeError(f"{name}: expected a {cls}, got {type(out[name]).__name__}")
    out[DENSE] = out["geometric"].to_dense()
    return out, robot, fit_s


def kinematics(ms: dict[str, Any], batch: int, quick: bool) -> list[dict[str, Any]]:
    """B = 1 forward / forward + Jacobian and forward + Jacobian at ``batch`` (µs, ms)."""
    g = torch.Generator().manual_seed(0)
    lo, hi = load("panda").limits
    th = lo + (hi - lo) * torch.rand(batch, 7, generator=g, dtype=torch.float64)
    one = th[:1]
    fns: dict[str, Any] = {}
    for name, m in ms.items():
        fns[f"{name}|fwd"] = lambda m=m: m(one)
        fns[f"{name}|fj"] = lambda m=m: m.forward_and_jacobian(one)
        fns[f"{name}|fjB"] = lambda m=m: m.forward_and_jacobian(th)
    t = compare(fns, repeats=3 if quick else 9, min_time=0.02 if quick else 0.1)
    return [
        {
            "model": name,
            "class": type(m).__name__,
            "forward_us": t[f"{name}|fwd"].median * 1e6,
            "forward_jacobian_us": t[f"{name}|fj"].median * 1e6,
            "forward_jacobian_batch_ms": t[f"{name}|fjB"].median * 1e3,
        }
        for name, m in ms.items()
    ]


def route_gain(tt: Any, quick: bool) -> list[dict[str, Any]]:
    """The tensor train's numpy route (the module call) against its torch path, per B."""
    g = torch.Generator().manual_seed(1)
    rows = []
    for b in (1, 16, SMALL_BATCH, 4 * SMALL_BATCH):
        th = torch.randn(b, 7, generator=g, dtype=torch.float64)
        nk = tt.numpy_kinematics()
        t = compare(
            {
                "numpy": lambda th=th, nk=nk: nk.evaluate(th.numpy(), True),
                "torch": lambda th=th: tt._torch_path(th, True),
            },
            repeats=3 if quick else 7,
            min_time=0.02 if quick else 0.1,
        )
        rows.append(
            {
                "batch": b,
                "numpy_us": t["numpy"].median * 1e6,
                "torch_us": t["torch"].median * 1e6,
                "routed": b <= SMALL_BATCH,
            }
        )
    return rows


def _small_route(model: Any) -> bool:
    """Whether the IK's small numpy route serves ``model``: it offers the ``NumpyKinematics``
    capability (``kbmap_torch.ik.NumpyKinematics``) on this device and dtype."""
    offer = getattr(model, "numpy_kinematics", None)
    return offer is not None and offer() is not None


def ik_table(ms: dict[str, Any], robot: Any, quick: bool) -> list[dict[str, Any]]:
    """One target per call (median over the targets, models interleaved) and one call for all."""
    poses = load_franka_fr3().camera_poses.to(torch.float64)
    n_one = 16 if quick else poses.shape[0]
    solvers = {
        name: DampedLeastSquaresIK(
            m, joint_limits=robot, num_restarts=8, pos_tol=1e-3, rot_tol=1e-2
        )
        for name, m in ms.items()
    }
    times: dict[str, list[float]] = {name: [] for name in ms}
    ok: dict[str, list[bool]] = {name: [] for name in ms}
    for s in solvers.values():
        s.solve(poses[0])  # warm-up
    for rep in range(1 if quick else 3):
        for i in range(n_one):
            for name, s in solvers.items():
                t0 = time.perf_counter()
                res = s.solve(poses[i])
                times[name].append(time.perf_counter() - t0)
                if rep == 0:
                    ok[name].append(bool(res.converged))
    rows = []
    for name, s in solvers.items():
        batch_t = []
        for _ in range(1 if quick else 3):
            t0 = time.perf_counter()
            res = s.solve(poses)
            batch_t.append(time.perf_counter() - t0)
        rows.append(
            {
                "model": name,
                "class": type(ms[name]).__name__,
                "one_target_ms": statistics.median(times[name]) * 1e3,
                "one_target_success": sum(ok[name]) / len(ok[name]),
                "batch_s": statistics.median(batch_t),
                "batch_success": float(res.converged.double().mean()),
                "n_targets": int(poses.shape[0]),
                "small_numpy_route": _small_route(ms[name]),
            }
        )
    return rows


def report(res: dict[str, Any]) -> str:
    """The printed tables."""
    dense = next(r for r in res["ik"] if r["model"] == DENSE)
    kin = format_table(
        ["model", "class", "forward B=1 (µs)", "fwd + Jacobian B=1 (µs)",
         f"fwd + Jacobian B={res['batch_rows']} (ms)"],
        [[r["model"], r["class"], r["forward_us"], r["forward_jacobian_us"],
          r["forward_jacobian_batch_ms"]] for r in res["kinematics"]],
    )  # fmt: skip
    gain = format_table(
        ["B", "numpy route (µs)", "torch path (µs)", "torch / numpy", "routed"],
        [[r["batch"], r["numpy_us"], r["torch_us"], r["torch_us"] / r["numpy_us"], r["routed"]]
         for r in res["route"]],
    )  # fmt: skip
    ik = format_table(
        ["`cal.model`", "class", "one target per call (ms)", "x dense",
         f"{dense['n_targets']} targets (s)", "x dense", "success (one / batch)",
         "IK small numpy route"],
        [[r["model"], r["class"], r["one_target_ms"], r["one_target_ms"] / dense["one_target_ms"],
          r["batch_s"], r["batch_s"] / dense["batch_s"],
          f"{r['one_target_success']:.2f} / {r['batch_success']:.2f}", r["small_numpy_route"]]
         for r in res["ik"]],
    )  # fmt: skip
    return "\n".join(
        [
            "=== Calibrated Franka FR3 models: kinematics and IK (1 thread, medians)",
            f"calibrate(): {res['fit_s']:.1f} s; load: {res['load']}",
            "",
            "--- kinematics (no autograd; the module calls)",
            kin,
            "",
            f"--- the small-batch rule (TensorTrainKBMap: numpy route for B <= {SMALL_BATCH})",
            gain,
            "",
            "--- DampedLeastSquaresIK, 8 restarts, 1 mm / 0.01 rad, measured camera poses"
            + (f" (one-target rows: first {res['n_one']})" if res["quick"] else ""),
            ik,
        ]
    )


def main(argv: list[str] | None = None) -> dict[str, Any]:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="2-fold CV, 16 one-target calls")
    parser.add_argument("--json", metavar="PATH", help="JSON results (default: docs/benchmarks)")
    parser.add_argument(
        "--txt", metavar="PATH", help="the printed tables (default: docs/benchmarks)"
    )
    args = parser.parse_args(argv)
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        return _run(args)
    finally:  # tests call main() in-process: leave the thread count as it was
        torch.set_num_threads(threads)


def _run(args: argparse.Namespace) -> dict[str, Any]:
    with contextlib.redirect_stdout(io.StringIO()):  # calibrate's progress lines
        ms, robot, fit_s = models(args.quick)
    batch_rows = 8 * 114
    res: dict[str, Any] = {
        "quick": args.quick,
        "fit_s": fit_s,
        "batch_rows": batch_rows,
        "n_one": 16 if args.quick else 114,
        "load": _load(),
        "kinematics": kinematics(ms, batch_rows, args.quick),
        "route": route_gain(ms["geometric"], args.quick),
        "ik": ik_table(ms, robot, args.quick),
    }
    text = report(res)
    print(text)
    bench = ROOT / "docs" / "benchmarks"
    txt = args.txt or (None if args.quick else str(bench / "bench_calibrated_ik.txt"))
    js = args.json or (None if args.quick else str(bench / "bench_calibrated_ik.json"))
    if txt:
        Path(txt).write_text(text + "\n")
    if js:
        Path(js).write_text(json.dumps(res, indent=1) + "\n")
    return res


def _load() -> str:
    try:
        with open("/proc/loadavg") as f:
            return " ".join(f.read().split()[:3])
    except OSError:
        return "unknown"


if __name__ == "__main__":
    main()
