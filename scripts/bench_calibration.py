"""Calibration on real data through the generic ``kbmap_torch.calibration.calibrate``.

* Franka FR3 eye-in-hand (114 camera poses in the checkerboard frame): ``calibrate(panda,
  theta, camera poses)`` with 5-fold cross-validation (seed 0); every candidate's CV position
  RMSE / max (mm) and mean rotation error (deg).
* TIAGo mocap, the frozen protocol: ``calibrate(tiago, training, validation=validation
  session)`` with the BL point (``(m, 3)``) and with the 4-marker body (``(m, 4, 3)``); the
  measurement form with the lower *validation* BL RMSE is the result; both are reported on the
  two confirmation sessions, beside upstream's quoted figures.
* Region splits (train on one region, test on the rest: Franka joint 1 / joint 4 below
  their median, a random half as control; TIAGo training <-> validation session): random-row
  vs region CV per candidate, the choice and every candidate's held-out error, the error
  bound's coverage and sharpness on the held-out rows.
* Franka: deviation of the calibrated models from the nominal one, on the measured
  configurations vs uniform in the joint limits, before / after region CV and identification.
* Planning: I-optimal (:func:`plan_poses`) vs D-optimal vs random subsets of a synthetic pool,
  each calibrated by ``calibrate()``, scored on disjoint rows.
* A figure of the per-sample errors before (registration: nominal kinematics + fitted frames)
  and after calibration (the chosen model): Franka held-out CV errors, TIAGo confirmation errors.

    python scripts/bench_calibration.py [--json PATH] [--plot PNG] [--quick] [--no-tiago-protocol]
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


def _held_out(cal: Calibration, th: torch.Tensor, y: torch.Tensor) -> dict[str, dict[str, float]]:
    """Every refitted candidate's position RMSE (mm) and mean rotation error (deg) on new rows."""
    out = {}
    for name, model in cal.models.items():
        one = Calibration(
            model=model,
            method=name,
            candidates=cal.candidates,
            base_transform=cal.base_transform,
            tool=cal.tool,
            form=cal.form,
            n_points=cal.n_points,
            n_joints=cal.n_joints,
        )
        e = one.errors(th, y)
        out[name] = {"rmse_mm": e["position_rmse_mm"], "rot_deg": e["rotation_mean_deg"]}
    return out


def _bound_figures(cal: Calibration, th: torch.Tensor, y: torch.Tensor) -> dict[str, float]:
    """Coverage (share of rows with error <= bound at 0.95) and sharpness (median bound /
    RMS error) of the chosen model's error bound on new rows."""
    err = cal.errors(th, y)
    pred = cal.predict(th).double()
    if cal.form == "pose":
        e = (pred[:, :3, 3] - y[:, :3, 3]).norm(dim=-1)
    elif cal.form == "points":
        e = (pred - y).norm(dim=-1).max(-1).values
    else:
        e = (pred - y).norm(dim=-1)
    b = cal.error_bound(th, 0.95).double()
    rms = float(e.pow(2).mean().sqrt())
    return {
        "coverage": float((e <= b).double().mean()),
        "median_bound_mm": float(b.median()) * 1e3,
        "rms_mm": rms * 1e3,
        "sharpness": float(b.median()) / rms,
        "n": int(e.numel()),
        "chosen_rmse_mm": err["position_rmse_mm"],
    }


def region_split(
    label: str, robot: Any, th: torch.Tensor, y: torch.Tensor, train: torch.Tensor, methods: Any
) -> dict[str, Any]:
    """``calibrate`` on the rows ``train`` (bool mask), every candidate refitted, scored on the
    other rows (never seen by the calibration)."""
    t0 = time.perf_counter()
    cal = calibrate(robot, th[train], y[train], methods=methods, refit="all")
    held = _held_out(cal, th[~train], y[~train])
    fitted = [c for c in cal.candidates if not c.skipped]
    best = min(held, key=lambda n: held[n]["rmse_mm"])
    geo = held.get("geometric", {}).get("rmse_mm", math.nan)
    ch = held[cal.method]["rmse_mm"]
    print(
        f"\n=== region split: {label} ({int(train.sum())} train / {int((~train).sum())} test rows)"
    )
    print(
        f"  {'candidate':30s} {'params':>6s} {'randCV':>8s} {'regionCV':>8s} {'held mm':>8s}"
        + (f" {'held deg':>8s}" if cal.form == "pose" else "")
    )
    for c in fitted:
        h = held[c.name]
        mark = "*" if c.name == cal.method else " "
        print(
            f"{mark} {c.name:30s} {c.n_parameters:6d} {c.score:8.3f} {c.region_score:8.3f} "
            f"{h['rmse_mm']:8.3f}" + (f" {h['rot_deg']:8.4f}" if cal.form == "pose" else "")
        )
    lowest_random = min(fitted, key=lambda c: c.score).name
    bound = _bound_figures(cal, th[~train], y[~train])
    print(
        f"  chosen {cal.method!r}: held-out {ch:.3f} mm; best {best!r} {held[best]['rmse_mm']:.3f} mm "
        f"(chosen / best = {ch / held[best]['rmse_mm']:.3f}); geometric {geo:.3f} mm; "
        f"the old rule (lowest random-row CV) would choose {lowest_random!r}: "
        f"{held[lowest_random]['rmse_mm']:.3f} mm"
    )
    print(
        f"  error bound (0.95): coverage {bound['coverage']:.3f} of {bound['n']} rows, median bound "
        f"{bound['median_bound_mm']:.2f} mm = {bound['sharpness']:.2f} x RMS error "
        f"{bound['rms_mm']:.2f} mm (position of the {cal.form} origin / worst point)"
    )
    return {
        "label": label,
        "chosen": cal.method,
        "lowest_random_cv": lowest_random,
        "best_held_out": best,
        "held_out": held,
        "candidates": [c.to_dict() for c in cal.candidates],
        "bound": bound,
        "time_s": time.perf_counter() - t0,
    }


def region_splits(methods: Any, quick: bool) -> list[dict[str, Any]]:
    """Franka: train on joint 1 (then joint 4) below its median, test on the rest; a random
    half as the control. TIAGo (BL point): training session -> validation session and back
    (the confirmation sessions are not read)."""
    data = load_franka_fr3()
    panda = load("panda")
    th, y = data.theta.double(), data.camera_poses.double()
    out = []
    for j in (0,) if quick else (0, 3):
        train = th[:, j] < th[:, j].median()
        out.append(
            region_split(f"Franka, joint {j + 1} below median", panda, th, y, train, methods)
        )
    if quick:
        return out
    g = torch.Generator().manual_seed(0)
    train = torch.zeros(th.shape[0], dtype=torch.bool)
    train[torch.randperm(th.shape[0], generator=g)[: th.shape[0] // 2]] = True
    out.append(region_split("Franka, random half (control)", panda, th, y, train, methods))
    try:
        from kbmap_torch.datasets import load_tiago_mocap
        from kbmap_torch.datasets.tiago_mocap import load_tiago_robot

        robot = load_tiago_robot()
    except FileNotFoundError as exc:
        print(f"TIAGo region splits: skipped ({exc})")
        return out
    a, b = load_tiago_mocap("training"), load_tiago_mocap("validation")
    th2 = torch.cat([a.theta, b.theta]).double()
    y2 = torch.cat([a.bl, b.bl]).double()
    first = torch.arange(th2.shape[0]) < a.theta.shape[0]
    out.append(
        region_split("TIAGo BL, training -> validation session", robot, th2, y2, first, methods)
    )
    out.append(
        region_split("TIAGo BL, validation -> training session", robot, th2, y2, ~first, methods)
    )
    return out


#: λ that random-row CV chose on the full Franka set before region CV (the previous
#: docs/benchmarks/bench_calibration.txt): the "before" models of the deviation table.
BEFORE_RIDGES = {
    "geometric": 1e-3,
    "geometric + compliance": 3.16e-5,
    "geometric + compliance + tilt": 1e-7,
}
GEOMETRIC_FAMILY = tuple(BEFORE_RIDGES)


def _positions(model: Any, th: torch.Tensor) -> torch.Tensor:
    with torch.no_grad():
        return model(th.to(torch.float64))[..., :3].double()


def deviation(quick: bool) -> dict[str, Any]:
    """Franka: how far each calibrated model moves the predicted camera position from the
    nominal kinematics (the registration), on the measured configurations and over uniform
    configurations in the joint limits; before (λ of random-row CV, every direction free)
    and after (λ of region CV, undetermined directions kept at nominal)."""
    from kbmap_torch.calibration import GravityLever, chain_model, fit_chain, hand_eye
    from kbmap_torch.tensor_train import chain_geometry

    data = load_franka_fr3()
    robot = load("panda")
    th, y = data.theta.double(), data.camera_poses.double()
    names = GEOMETRIC_FAMILY[:1] if quick else GEOMETRIC_FAMILY
    cal = calibrate(robot, th, y, methods=("registration",) + names, refit="all")
    lo, hi = (t.double() for t in robot.limits)
    g = torch.Generator().manual_seed(1)
    uni = lo + (hi - lo) * torch.rand(
        500 if quick else 2000, th.shape[1], generator=g, dtype=torch.float64
    )
    geom = chain_geometry(robot)
    a = robot.fk(th)  # nominal end-link poses (m, 4, 4)
    b0, t0 = hand_eye(a, y)  # the start frames calibrate() takes for poses
    rl = max(float((a @ t0)[:, :3, 3].pow(2).sum(-1).mean().sqrt()), 0.05)  # its reach ℓ
    reg = fit_chain(geom, th, y, "pose", base0=b0, tool0=t0, twists="none", rot_length=rl)
    lever = GravityLever(geom, reg.tool[:3, 3])
    kw = {"base0": reg.base, "tool0": reg.tool, "rot_length": rl, "iterations": 60}

    def dev(model: Any, ref: Any, q: torch.Tensor) -> torch.Tensor:
        return (_positions(model, q) - _positions(ref, q)).norm(dim=-1) * 1e3

    print(
        "\n=== Franka: predicted camera position minus the nominal model's (registration), mm: "
        "on the 114 measured configurations vs uniform in the joint limits"
    )
    print(
        f"  {'model':30s} {'':6s} {'ridge':>8s} {'meas med':>8s} {'meas max':>8s} {'unif med':>8s} {'unif p95':>8s} {'unif max':>8s}"
    )
    rows = []
    by = {c.name: c for c in cal.candidates}
    for name in names:
        comp = {"geometric": False, "geometric + compliance": True}.get(name, "tilt")
        before = fit_chain(geom, th, y, "pose", twists="full", lever=lever if comp else None,
                           tilt=comp == "tilt", ridge=BEFORE_RIDGES[name], **kw)  # fmt: skip
        for when, model, ref, lam in (
            ("before", chain_model(geom, before), chain_model(geom, reg), BEFORE_RIDGES[name]),
            ("after", cal.models[name], cal.models["registration"], by[name].hyper["ridge"]),
        ):
            dm, du = dev(model, ref, th), dev(model, ref, uni)
            row = {
                "model": name,
                "when": when,
                "ridge": lam,
                "measured_median_mm": float(dm.median()),
                "measured_max_mm": float(dm.max()),
                "uniform_median_mm": float(du.median()),
                "uniform_p95_mm": float(du.quantile(0.95)),
                "uniform_max_mm": float(du.max()),
            }
            rows.append(row)
            print(
                f"  {name:30s} {when:6s} {lam:8.2g} {row['measured_median_mm']:8.2f} "
                f"{row['measured_max_mm']:8.2f} {row['uniform_median_mm']:8.2f} "
                f"{row['uniform_p95_mm']:8.2f} {row['uniform_max_mm']:8.2f}"
            )
    if cal.identification is not None:
        idn = cal.identification
        print(
            f"  chosen {cal.method!r}: {idn.n_determined} of {idn.n_directions} directions "
            f"determined; least determined: {'; '.join(idn.worst)}"
        )
    return {"rows": rows, "chosen": cal.method}


PLAN_METHODS = ("joint offsets", "geometric")


def _synthetic_panda(m: int, gen: torch.Generator) -> tuple[Any, Any]:
    """``(theta (m, 7), truth)``: uniform configurations of the shipped Panda URDF and a
    function giving their camera-like poses on a perturbed copy (1 mm / 1 mrad per joint
    origin, unknown measurement frame and tool)."""
    from kbmap_torch import so3
    from kbmap_torch.calibration import make_rigid
    from kbmap_torch.tensor_train import chain_geometry

    robot = load("panda")
    geom = chain_geometry(robot)
    d = geom.n_joints
    tw = 1e-3 * torch.randn(d, 6, generator=gen, dtype=torch.float64)
    origins = geom.origins @ make_rigid(so3.exp(tw[:, :3]), tw[:, 3:])
    lo, hi = (t.double() for t in robot.limits)
    th = lo + (hi - lo) * torch.rand(m, d, generator=gen, dtype=torch.float64)
    y_frame = make_rigid(
        so3.exp(torch.tensor([0.2, -0.4, 0.3]).double()), torch.tensor([0.8, 0.1, -0.2]).double()
    )
    tool = make_rigid(
        so3.exp(torch.tensor([0.0, 1.2, 0.0]).double()), torch.tensor([0.03, 0.0, 0.08]).double()
    )

    def truth(q: torch.Tensor, noise: bool, g: torch.Generator) -> torch.Tensor:
        t = torch.eye(4, dtype=torch.float64).expand(q.shape[0], 4, 4)
        zero = torch.zeros(q.shape[0], 3, dtype=torch.float64)
        for k in range(d):
            t = t @ origins[k] @ make_rigid(so3.exp(geom.axes[k].double() * q[:, k : k + 1]), zero)
        out = y_frame @ t @ geom.end @ tool
        if noise:  # 0.1 mm / 0.1 mrad
            e = 1e-4 * torch.randn(q.shape[0], 6, generator=g, dtype=torch.float64)
            out = out @ make_rigid(so3.exp(e[:, :3]), e[:, 3:])
        return out

    return robot, (th, truth)


def planning(quick: bool) -> dict[str, Any]:
    """Planned (I-optimal) vs D-optimal vs random subsets of a candidate pool, each calibrated
    by ``calibrate()`` and scored on disjoint uniform configurations (position RMSE, mm)."""
    from kbmap_torch.calibration import plan_poses

    gen = torch.Generator().manual_seed(7)
    n_pool, n_test = (300, 200) if quick else (2000, 500)
    robot, (th, truth) = _synthetic_panda(n_pool + n_test, gen)
    pool, test = th[:n_pool], th[n_pool:]
    meas = truth(pool, True, gen)
    test_y = truth(test, True, gen)
    methods = QUICK_METHODS if quick else PLAN_METHODS
    ks = (12,) if quick else (12, 20, 30)
    n_random = 2 if quick else 10

    def score(idx: torch.Tensor) -> float:
        cal = calibrate(robot, pool[idx], meas[idx], methods=methods)
        return float(cal.errors(test, test_y)["position_rmse_mm"])

    print(
        f"\n=== planning: synthetic Panda (1 mm / 1 mrad origin errors, 0.1 mm / 0.1 mrad noise), "
        f"pool {n_pool}, test {n_test} disjoint rows, calibrate(methods={list(methods)}); "
        f"position RMSE on the test rows, mm"
    )
    print(
        f"  {'k':>3s} {'I-opt':>7s} {'D-opt':>7s} {'random med (min-max)':>22s} {'random 1.5k med':>16s}"
    )
    rows = []
    for k in ks:
        t0 = time.perf_counter()
        i_opt = score(plan_poses(robot, pool, k, measure="pose"))
        t_plan = time.perf_counter() - t0
        d_opt = score(plan_poses(robot, pool, k, measure="pose", criterion="D"))
        rnd, rnd15 = [], []
        for r in range(n_random):
            g = torch.Generator().manual_seed(100 + r)
            perm = torch.randperm(n_pool, generator=g)
            rnd.append(score(perm[:k]))
            rnd15.append(score(perm[: round(1.5 * k)]))
        med = float(torch.tensor(rnd).quantile(0.5))
        med15 = float(torch.tensor(rnd15).quantile(0.5))
        print(
            f"  {k:3d} {i_opt:7.3f} {d_opt:7.3f} {med:9.3f} ({min(rnd):.3f}-{max(rnd):.3f}) {med15:16.3f}"
        )
        rows.append(
            {
                "k": k,
                "i_optimal_mm": i_opt,
                "d_optimal_mm": d_opt,
                "random_mm": rnd,
                "random_median_mm": med,
                "random_1_5k_mm": rnd15,
                "random_1_5k_median_mm": med15,
                "plan_and_calibrate_s": t_plan,
            }
        )
    return {"pool": n_pool, "test": n_test, "methods": list(methods), "rows": rows}


def planning_franka(
    quick: bool, ks: tuple[int, ...] | None = None, n_random: int | None = None
) -> dict[str, Any]:
    """The same on real data: subsets of a random half of the Franka poses (the pool, also
    the region of interest), each calibrated by ``calibrate()``, scored on the other half
    (``ks``, ``n_random``: override the subset sizes and the number of random subsets)."""
    from kbmap_torch.calibration import plan_poses

    data = load_franka_fr3()
    robot = load("panda")
    th, y = data.theta.double(), data.camera_poses.double()
    perm = torch.randperm(th.shape[0], generator=torch.Generator().manual_seed(3))
    pool, test = perm[: th.shape[0] // 2], perm[th.shape[0] // 2 :]
    methods = QUICK_METHODS if quick else PLAN_METHODS
    ks = ks or ((12,) if quick else (12, 20, 30))
    n_random = n_random or (2 if quick else 10)

    def score(idx: torch.Tensor) -> float:
        cal = calibrate(robot, th[pool[idx]], y[pool[idx]], methods=methods)
        return float(cal.errors(th[test], y[test])["position_rmse_mm"])

    print(
        f"\n=== planning on the Franka data: pool = {pool.numel()} measured poses, test = the "
        f"other {test.numel()}; calibrate(methods={list(methods)}); position RMSE, mm"
    )
    print(
        f"  {'k':>3s} {'I-opt':>7s} {'D-opt':>7s} {'random med (min-max)':>22s} {'random 1.5k med':>16s}"
    )
    rows = []
    for k in ks:
        i_opt = score(plan_poses(robot, th[pool], k, measure="pose"))
        d_opt = score(plan_poses(robot, th[pool], k, measure="pose", criterion="D"))
        rnd, rnd15 = [], []
        for r in range(n_random):
            p = torch.randperm(pool.numel(), generator=torch.Generator().manual_seed(100 + r))
            rnd.append(score(p[:k]))
            rnd15.append(score(p[: round(1.5 * k)]))
        med = float(torch.tensor(rnd).quantile(0.5))
        med15 = float(torch.tensor(rnd15).quantile(0.5))
        print(
            f"  {k:3d} {i_opt:7.3f} {d_opt:7.3f} {med:9.3f} ({min(rnd):.3f}-{max(rnd):.3f}) {med15:16.3f}"
        )
        rows.append(
            {
                "k": k,
                "i_optimal_mm": i_opt,
                "d_optimal_mm": d_opt,
                "random_mm": rnd,
                "random_median_mm": med,
                "random_1_5k_mm": rnd15,
                "random_1_5k_median_mm": med15,
            }
        )
    return {
        "pool": int(pool.numel()),
        "test": int(test.numel()),
        "methods": list(methods),
        "rows": rows,
    }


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
    parser.add_argument(
        "--no-tiago-protocol",
        action="store_true",
        help="skip the TIAGo protocol (it reports on the confirmation sessions)",
    )
    args = parser.parse_args(argv)
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        return _run(args)
    finally:  # tests call main() in-process: leave the thread count as it was
        torch.set_num_threads(threads)


def _run(args: argparse.Namespace) -> dict[str, Any]:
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
    out["region_splits"] = region_splits(methods, args.quick)
    out["deviation"] = deviation(args.quick)
    out["planning"] = planning(args.quick)
    if not args.quick:
        out["planning_franka"] = planning_franka(args.quick)
    ti = None if args.no_tiago_protocol else tiago(methods)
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
