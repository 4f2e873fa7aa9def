"""The ``kbmap`` command: learn, evaluate and invert KB-Maps from a shell.

Subcommands (``kbmap <command> --help`` for the options of each)::

    kbmap robots                                 list the shipped arms
    kbmap fit  --robot panda --pose -o m.pt      learn a model from samples (or --data FILE)
    kbmap eval --model m.pt                      interpolation / extrapolation errors (mm)
    kbmap ik   --model m.pt --target X Y Z ...   solve IK on the learned model
    kbmap calibrate --robot panda --data F --measure pose -o cal.pt
                                                 calibrate a real robot from measurements
    kbmap demo [--out DIR] [--quick]             the README's end-to-end demonstration

Also ``python -m kbmap_torch.cli``. Bad input (a missing or malformed URDF, an unknown link, a
malformed data file, a model file for another robot ...) ends with one line
``kbmap: error: ...`` on stderr and exit status 1; warnings (e.g. an underdetermined fit) are
printed as ``kbmap: warning: ...`` and the command goes on.

This module parses arguments and prints; the library functions behind ``fit``/``eval``/``ik``
(regions, error statistics, evaluation on a robot or a data file, robot loading and model-file
metadata) live in :mod:`kbmap_torch.evaluation`, shared with :mod:`kbmap_torch.demo`. Heavy
imports (torch, pytorch-kinematics) happen inside the commands, so ``--help`` is fast.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
import warnings
from collections.abc import Callable, Sequence
from dataclasses import asdict
from pathlib import Path
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:  # pragma: no cover
    from .io import ModelFile
    from .robots import Robot

from .evaluation import (
    ErrorStats,
    RegionSpec,
    check_model_for_robot,
    default_joint_limits,
    evaluate_on_data,
    evaluate_on_robot,
    layer_for_data,
    load_robot,
    parse_region,
    robot_from_metadata,
    robot_metadata,
    sample_targets,
)

__all__ = ["build_parser", "main"]

PROG = "kbmap"


# =============================================================================== output
def _fmt(v: float | None, width: int = 10) -> str:
    if v is None:
        return " " * (width - 1) + "-"
    if v != 0 and (abs(v) < 1e-3 or abs(v) >= 1e6):
        return f"{v:{width}.2e}"
    return f"{v:{width}.3f}"


def _stats_table(rows: Sequence[tuple[str, ErrorStats]]) -> str:
    name_w = max([len("region")] + [len(n) for n, _ in rows])
    rot = any(s.rot_mean_deg is not None for _, s in rows)
    head = f"  {'region':<{name_w}}  {'samples':>7}  {'mean mm':>10}  {'median mm':>10}  {'max mm':>10}"
    if rot:
        head += f"  {'mean deg':>10}  {'max deg':>10}"
    lines = [head]
    for name, s in rows:
        line = (
            f"  {name:<{name_w}}  {s.n:>7d}  {_fmt(s.mean_mm)}  {_fmt(s.median_mm)}  "
            f"{_fmt(s.max_mm)}"
        )
        if rot:
            line += f"  {_fmt(s.rot_mean_deg)}  {_fmt(s.rot_max_deg)}"
        lines.append(line)
    return "\n".join(lines)


def _say(args: argparse.Namespace, *parts: Any) -> None:
    if not getattr(args, "json", False):
        print(*parts, flush=True)


def _parse_ridge(text: str) -> float | str:
    t = text.strip().lower()
    if t in ("auto", "gcv", "loo"):
        return t
    try:
        v = float(t)
    except ValueError:
        v = math.nan
    if not (math.isfinite(v) and v >= 0):
        raise argparse.ArgumentTypeError(f"expected auto, gcv, loo or a float >= 0, got {text!r}")
    return v


def _positive_int(text: str) -> int:
    try:
        v = int(text)
    except ValueError:
        v = 0
    if v < 1:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {text!r}")
    return v


def _positive_float(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        v = math.nan
    if not (math.isfinite(v) and v > 0):
        raise argparse.ArgumentTypeError(f"expected a number > 0, got {text!r}")
    return v


def _non_negative_int(text: str) -> int:
    try:
        v = int(text)
    except ValueError:
        v = -1
    if v < 0:
        raise argparse.ArgumentTypeError(f"expected an integer >= 0, got {text!r}")
    return v


def _non_negative_float(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        v = math.nan
    if not (math.isfinite(v) and v >= 0):
        raise argparse.ArgumentTypeError(f"expected a number >= 0, got {text!r}")
    return v


def _region_arg(text: str) -> RegionSpec:
    try:
        return parse_region(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


# =============================================================================== commands
def cmd_robots(args: argparse.Namespace) -> int:
    """``kbmap robots``: the shipped arms, with DoF and joint types."""
    from .robots import available, load

    try:
        from .robots._catalog import CATALOG

        titles = {k: v.title for k, v in CATALOG.items()}
    except ImportError:  # pragma: no cover - the catalog is an implementation detail
        titles = {}
    rows = []
    for name in available():
        r = load(name)
        rows.append(
            {
                "name": name,
                "dof": r.n_joints,
                "joints": r.joint_codes,
                "joint_types": list(r.joint_types),
                "end_link": r.end_link,
                "title": titles.get(name, r.name),
            }
        )
    if args.json:
        print(json.dumps(rows, indent=2))
        return 0
    print(f"{'name':<10} {'DoF':>3}  {'joints':<8}  {'end link':<9} description")
    for row in rows:
        print(
            f"{row['name']:<10} {row['dof']:>3}  {row['joints']:<8}  {row['end_link']:<9} "
            f"{row['title']}"
        )
    print("\nR = revolute, P = prismatic. Use with: kbmap fit --robot NAME ...")
    return 0


def _fit_from_data(args: argparse.Namespace, robot: Robot | None) -> tuple[Any, ...]:
    """``(layer, theta, target, table)`` for ``kbmap fit --data FILE``."""
    layer, table = layer_for_data(
        args.data,
        robot,
        outputs="pose" if args.pose else "position",
        basis=args.basis,
        joint_types=args.joint_types,
        joint_columns=args.joint_columns,
        target_columns=args.target_columns,
    )
    return layer, table.theta, table.target, table


def cmd_fit(args: argparse.Namespace) -> int:
    """``kbmap fit``: learn a KB-Map from robot samples or a data file, save it."""
    import torch

    from .io import save_model
    from .layer import KBMapLayer

    out_path = Path(args.output)
    if out_path.is_dir():
        raise ValueError(f"--output {args.output!r} is a directory; give a file name")
    for flag in ("data", "urdf"):
        given = getattr(args, flag, None)
        if given is not None and _same_file(out_path, Path(given)):
            raise ValueError(
                f"--output {args.output!r} is also an input (--{flag} {given!r}): writing the "
                "model there would destroy it; choose another file name"
            )
    if not out_path.parent.exists():
        raise FileNotFoundError(f"--output: directory {str(out_path.parent)!r} does not exist")
    robot: Robot | None = None
    meta: dict[str, Any] = {"created_by": "kbmap fit"}
    if args.urdf is not None or args.robot is not None:
        robot, source = load_robot(args.urdf, args.robot, args.end_link, args.root_link)
        meta.update(robot_metadata(robot, source))
        _say(
            args,
            f"robot: {robot.name} ({robot.n_joints} joints {robot.joint_codes}, "
            f"{robot.root_link} -> {robot.end_link})",
        )
    elif args.data is None:
        raise ValueError("give --robot NAME or --urdf PATH (and/or --data FILE)")
    outputs = "pose" if args.pose else "position"
    from .sampling import seeded_generator

    gen = seeded_generator(args.seed)
    region = args.region or RegionSpec("limits")
    if args.data is not None:
        for flag in ("joint_noise_deg", "position_noise_mm", "region"):
            if getattr(args, flag):
                raise ValueError(
                    f"--{flag.replace('_', '-')} applies to samples drawn from a robot, not to "
                    "--data"
                )
        layer, theta, target, table = _fit_from_data(args, robot)
        meta.update(
            data_file=str(Path(args.data).resolve()),
            joint_columns=list(table.joint_columns),
            target_columns=list(table.target_columns),
        )
        _say(
            args,
            f"data: {table.n_samples} samples from {args.data} (joints: "
            f"{', '.join(table.joint_columns)}; targets: {', '.join(table.target_columns)})",
        )
    else:
        assert robot is not None
        layer = KBMapLayer.from_robot(robot, outputs, basis=args.basis, dtype=torch.float64)
        n = args.samples or math.ceil(1.5 * layer.num_control_points)
        layer.check_fit_size(n)  # before drawing the samples (minutes for 14 joints)
        theta, target, _ = sample_targets(
            robot,
            n,
            region,
            outputs=outputs,
            joint_noise_deg=args.joint_noise_deg,
            position_noise_mm=args.position_noise_mm,
            generator=gen,
            show_progress=not args.no_progress,
        )
        meta.update(
            region=str(region),
            joint_noise_deg=args.joint_noise_deg,
            position_noise_mm=args.position_noise_mm,
        )
        noise = ""
        if args.joint_noise_deg or args.position_noise_mm:
            noise = (
                f", noise {args.joint_noise_deg:g} deg on joints / "
                f"{args.position_noise_mm:g} mm on positions"
            )
        _say(args, f"samples: {n} in {region.label}{noise}")
    _say(
        args,
        f"model: {layer.joint_codes} {outputs} ({layer.out_features} outputs), "
        f"{layer.num_control_points} control points, basis {layer.basis}",
    )
    t0 = time.perf_counter()
    report = layer.fit_exact(theta, target, ridge=args.ridge)
    fit_s = time.perf_counter() - t0
    meta.update(
        samples=int(theta.shape[0]),
        seed=args.seed,
        ridge=report.ridge,
        ridge_mode=report.ridge_mode,
        fit={
            "rank": report.rank,
            "condition_number": report.condition_number,
            "train_rmse": report.train_rmse,
            "train_max_error": report.train_max_error,
            "underdetermined": report.underdetermined,
        },
        train_theta_min=[float(v) for v in theta.min(0).values],
        train_theta_max=[float(v) for v in theta.max(0).values],
    )
    _say(
        args,
        f"fit: {fit_s:.2f} s, rank {report.rank}/{report.num_control_points}, "
        f"cond {report.condition_number:.3g}, ridge {report.ridge:.3g} ({report.ridge_mode}), "
        f"train max error {report.train_max_error * 1000:.3g} mm",
    )
    result: dict[str, Any] = {"model": str(out_path), "fit": meta["fit"], "fit_seconds": fit_s}
    if robot is not None and args.data is None and args.check_samples:
        stats = evaluate_on_robot(
            layer, robot, region, args.check_samples, generator=gen, show_progress=False
        )
        result["held_out"] = asdict(stats)
        _say(args, "held-out check (new noise-free samples of the training region):")
        _say(args, _stats_table([(region.label, stats)]))
    save_model(layer, out_path, metadata=meta)
    _say(args, f"saved {out_path}")
    if args.json:
        print(json.dumps(result, indent=2))
    return 0


def _same_file(a: Path, b: Path) -> bool:
    """``a`` and ``b`` name the same file (through links, ``..``, or hard links)."""
    try:
        if a.exists() and b.exists():
            return os.path.samefile(a, b)
    except OSError:
        pass
    return os.path.realpath(a) == os.path.realpath(b)


def cmd_calibrate(args: argparse.Namespace) -> int:
    """``kbmap calibrate``: fit and choose a calibrated model from measurements in a file."""
    from .calibration import (
        calibrate,
        calibration_report,
        plot_calibration_errors,
        read_measurements,
    )

    robot, source = load_robot(args.urdf, args.robot, args.end_link, args.root_link)
    kw = {
        "n_joints": robot.n_joints,
        "joint_names": robot.joint_names,
        "joint_columns": args.joint_columns,
        "columns": args.columns,
        "joint_types": robot.joint_codes,
        "units": args.units,
        "angles": args.angles,
        "quaternion": args.quaternion,
        "euler": args.euler,
        "euler_units": args.euler_units,
        "decimal_comma": args.decimal_comma,
    }
    theta, measured, cols = read_measurements(args.data, args.measure, **kw)
    validation = None
    if args.validation is not None:
        vt, vm, _ = read_measurements(args.validation, args.measure, **kw)
        validation = (vt, vm)
    rot = (
        f", orientation {args.quaternion or args.euler or 'matrix'}"
        if args.measure == "pose"
        else ""
    )
    _say(
        args,
        f"robot: {robot.name} ({robot.joint_codes}); {theta.shape[0]} samples from {args.data} "
        f"(positions read in {args.units}, joint angles in {args.angles}{rot}; converted to m, rad)",
    )
    if args.no_progress:
        what = "--validation" if validation is not None else f"{args.folds}-fold cross-validation"
        _say(args, f"{_stamp()} fitting the candidates, choosing on {what} ...")
    cal = calibrate(
        robot,
        theta,
        measured,
        validation=validation,
        frame=args.frame,
        folds=args.folds,
        seed=args.seed,
        methods="auto" if args.methods is None else [m.strip() for m in args.methods.split(",")],
        progress=not args.no_progress,
        checks=not args.no_checks,
    )
    lines = cols.pop("lines")
    cal.metadata.update({**robot_metadata(robot, source), **cols})
    if lines:
        cal.metadata["data_lines"] = lines
    cal.save(args.output)
    if args.json:
        print(json.dumps(calibration_report(cal), indent=2))
    else:
        print(cal)
    _say(args, f"wrote {args.output}")
    if args.plot:
        plot_calibration_errors(cal, args.plot, theta, measured)
        _say(args, f"wrote {args.plot}")
    return 0


def _stamp() -> str:
    """``HH:MM:SS`` local time, the prefix of the plain progress lines."""
    return time.strftime("%H:%M:%S")


def _eval_calibration(args: argparse.Namespace) -> int:
    from .calibration import Calibration, evaluate_file

    if args.data is None:
        raise ValueError("a calibration file is evaluated on measurements: give --data FILE")
    cal = Calibration.load(args.model)
    res = evaluate_file(cal, args.data, joint_columns=args.joint_columns, columns=args.columns)
    keys = ("n", "position_rmse_mm", "position_max_mm", "rotation_mean_deg", "rotation_max_deg")
    out = {k: res[k] for k in keys}
    if args.json:
        print(json.dumps(out, indent=2))
    else:
        _say(args, f"calibration: {args.model} ({cal.method}, {cal.form})")
        rot = (
            ""
            if cal.form != "pose"
            else f", rotation mean {out['rotation_mean_deg']:.4f} deg (max {out['rotation_max_deg']:.4f})"
        )
        print(
            f"{args.data}: {out['n']} samples, position RMSE {out['position_rmse_mm']:.3f} mm (max {out['position_max_mm']:.3f}){rot}"
        )
        print(_bound_coverage_line(res))
    return 0


def _bound_coverage_line(res: dict[str, Any]) -> str:
    """The error bound's coverage on new measurements (from :meth:`Calibration.errors`)."""
    cov = res.get("bound_coverage", math.nan)
    if not math.isfinite(cov):
        return "error bound: not available in this calibration file"
    med = float(res["bound_mm"].median())
    return (
        f"error bound (level {res['bound_level']:.2f}): holds for {cov:.1%} of the samples "
        f"(median bound {med:.3f} mm)"
    )


def cmd_plan(args: argparse.Namespace) -> int:
    """``kbmap plan``: which candidate configurations to measure (I-optimal, greedy)."""
    import csv

    from .calibration import Calibration, plan_poses
    from .data_files import read_joints

    if not str(args.output).lower().endswith(".csv"):
        raise ValueError(f"--output: expected a .csv file, got {args.output!r}")
    robot, _ = load_robot(args.urdf, args.robot, args.end_link, args.root_link)
    theta, cols = read_joints(
        args.candidates,
        n_joints=robot.n_joints,
        joint_names=robot.joint_names,
        joint_columns=args.joint_columns,
    )
    cal = Calibration.load(args.calibration) if args.calibration else None
    measure = args.measure if args.measure is not None else (cal.form if cal else "pose")
    rows = plan_poses(robot, theta, args.k, measure=measure, seed=args.seed, calibration=cal)
    with open(args.output, "w", newline="", encoding="utf-8") as fh:
        out = csv.writer(fh)
        out.writerow(["row", *cols])  # the candidate row (0-based) and its joint values
        for r in rows.tolist():
            out.writerow([r, *(repr(float(v)) for v in theta[r].tolist())])
    if args.json:
        print(json.dumps({"rows": rows.tolist(), "measure": measure}, indent=2))
    else:
        print(
            f"{len(rows)} of {theta.shape[0]} candidates to measure ({measure}): rows {rows.tolist()}"
        )
    _say(args, f"wrote {args.output}")
    return 0


def _load(args: argparse.Namespace) -> ModelFile:
    """The model of a model file or of a calibration file (its chosen model, in the
    measurement frame; metadata from the calibration, marked ``"calibration"``)."""
    from .calibration import Calibration, is_calibration_file
    from .io import ModelFile, load_model_file

    if not is_calibration_file(args.model):
        return load_model_file(args.model)
    cal = Calibration.load(args.model)
    outputs = {"point": "position", "pose": "pose"}.get(cal.form, "custom")
    meta = {**cal.metadata, "calibration": cal.method}
    return ModelFile(model=cal.model, outputs=outputs, metadata=meta, path=str(args.model))


def cmd_eval(args: argparse.Namespace) -> int:
    """``kbmap eval``: interpolation/extrapolation errors against a robot, or errors on data."""

    from .calibration import is_calibration_file

    if is_calibration_file(args.model):
        return _eval_calibration(args)
    mf = _load(args)
    model = mf.model
    _say(args, f"model: {args.model} ({model.joint_codes}, {mf.outputs})")
    rows: list[tuple[str, ErrorStats]] = []
    if args.data is not None:
        rows = _eval_data(args, mf)
    else:
        if args.urdf is not None or args.robot is not None:
            robot, _ = load_robot(args.urdf, args.robot, args.end_link, args.root_link)
        else:
            found = robot_from_metadata(mf.metadata)
            if found is None:
                raise ValueError(
                    "eval needs --robot NAME, --urdf PATH --end-link E or --data FILE (the "
                    "model file does not name a robot that can be found)"
                )
            robot = found
        check_model_for_robot(model, robot, mf.metadata)
        region = args.region or parse_region(str(mf.metadata.get("region", "limits")))
        from .sampling import seeded_generator

        gen = seeded_generator(args.seed)
        show = not args.no_progress
        _say(args, f"robot: {robot.name}; training region: {region.label}")
        interp = evaluate_on_robot(
            model, robot, region, args.samples, generator=gen, show_progress=show
        )
        ext_region = region.extrapolation()
        extrap = evaluate_on_robot(
            model, robot, ext_region, args.samples, generator=gen, show_progress=show
        )
        rows = [
            (f"interpolation: {region.label}", interp),
            (f"extrapolation: {ext_region.label}", extrap),
        ]
    if args.json:
        print(json.dumps({name: asdict(s) for name, s in rows}, indent=2))
    else:
        print(_stats_table(rows))
    return 0


def _eval_data(args: argparse.Namespace, mf: ModelFile) -> list[tuple[str, ErrorStats]]:
    robot = None
    if args.urdf is not None or args.robot is not None:
        robot, _ = load_robot(args.urdf, args.robot, args.end_link, args.root_link)
    return evaluate_on_data(
        mf.model,
        args.data,
        metadata=mf.metadata,
        robot=robot,
        joint_columns=args.joint_columns,
        target_columns=args.target_columns,
    )


def cmd_ik(args: argparse.Namespace) -> int:
    """``kbmap ik``: solve IK for position targets on the learned model."""
    import torch

    from .ik import DampedLeastSquaresIK

    mf = _load(args)
    model = mf.model
    d = model.n_joints
    calibrated = "calibration" in mf.metadata
    if mf.outputs == "custom":
        raise ValueError(
            f"{args.model}: the model predicts {model.out_features} values (a marker set); "
            "kbmap ik solves for one point or a pose"
        )
    vals = args.target
    if len(vals) % 3:
        raise ValueError(f"--target takes X Y Z triples (metres), got {len(vals)} numbers")
    targets = torch.tensor(vals, dtype=torch.float64).reshape(-1, 3)
    if not bool(torch.isfinite(targets).all()):
        raise ValueError("--target: values must be finite numbers")
    robot: Robot | None = None
    if args.limits_from_robot is not None:
        robot, _ = load_robot(robot=args.limits_from_robot)
        check_model_for_robot(model, robot, mf.metadata)
        lower, upper = robot.lower.clone(), robot.upper.clone()
        limits_src = f"robot {args.limits_from_robot}"
    else:
        from .io import joint_limits_from_metadata

        stored = joint_limits_from_metadata(mf.metadata, d)
        if stored is not None:
            lower = torch.tensor(stored[0], dtype=torch.float64)
            upper = torch.tensor(stored[1], dtype=torch.float64)
            limits_src = f"model file ({mf.metadata.get('robot', 'robot')})"
        else:
            lower, upper = default_joint_limits(model)
            limits_src = "default (revolute ±180°, prismatic: the model's range)"
        if not args.no_verify and not calibrated:  # a calibration is in the measurement frame
            try:  # verification is a bonus: a robot that cannot be found again is skipped
                robot = robot_from_metadata(mf.metadata)
            except (ValueError, OSError):
                robot = None
            if robot is not None and robot.joint_codes != model.joint_codes:
                robot = None
    solver = DampedLeastSquaresIK(
        model,
        joint_limits=(lower.to(model.dtype), upper.to(model.dtype)),
        num_restarts=args.restarts,
        pos_tol=args.tol_mm / 1000.0,
        seed=args.seed,
    )
    t0 = time.perf_counter()
    res = solver.solve(targets.to(model.dtype))
    secs = time.perf_counter() - t0
    q = res.q.detach().to(torch.float64)
    true_err = None
    if robot is not None and not args.no_verify:
        true_err = torch.linalg.vector_norm(robot.position(q) - targets, dim=-1) * 1000.0
    names = mf.metadata.get("joint_names") or [f"q{k + 1}" for k in range(d)]
    if args.output is not None:
        from .data_files import write_data

        write_data(args.output, q, targets, joint_columns=list(names))
    n_conv = int(res.converged.sum())
    if args.json:
        print(
            json.dumps(
                {
                    "targets": targets.tolist(),
                    "q": q.tolist(),
                    "joint_names": list(names),
                    "converged": res.converged.tolist(),
                    "model_error_mm": (res.err_pos.to(torch.float64) * 1000).tolist(),
                    "true_error_mm": None if true_err is None else true_err.tolist(),
                    "seconds": secs,
                },
                indent=2,
            )
        )
        return 0
    where = f"calibration {mf.metadata.get('calibration')!r}, targets in the measurement frame; "
    print(
        f"model: {args.model} ({model.joint_codes}, {mf.outputs}; {where if calibrated else ''}"
        f"joint limits: {limits_src})"
    )
    head = f"  {'#':>3}  {'target x y z (m)':<26}  {'conv':<4}  {'model mm':>9}"
    if true_err is not None:
        head += f"  {'true mm':>9}"
    print(head + "  q (rad): " + " ".join(names))
    for i in range(targets.shape[0]):
        x = " ".join(f"{v:8.4f}" for v in targets[i].tolist())
        line = (
            f"  {i:>3}  {x:<26}  {'yes' if bool(res.converged[i]) else 'NO':<4}  "
            f"{float(res.err_pos[i]) * 1000:9.4f}"
        )
        if true_err is not None:
            line += f"  {float(true_err[i]):9.4f}"
        print(line + "  " + " ".join(f"{v:+.4f}" for v in q[i].tolist()))
    print(
        f"{n_conv}/{targets.shape[0]} converged (tolerance {args.tol_mm:g} mm on the model) in "
        f"{secs:.2f} s"
        + ("; 'true mm' = error of the solution on the true chain" if true_err is not None else "")
    )
    if args.output is not None:
        print(f"solutions written to {args.output}")
    return 0


def cmd_demo(args: argparse.Namespace) -> int:
    """``kbmap demo``: learn a shipped arm, report errors, solve IK, write a figure."""
    from .demo import run_demo

    run_demo(
        args.robot or ("puma560" if args.quick else "iiwa14"),
        out_dir=args.out,
        quick=args.quick,
        region=str(args.region),
        joint_noise_deg=args.joint_noise_deg,
        seed=args.seed,
        show_progress=not args.no_progress,
        figure=not args.no_figure,
    )
    return 0


# =============================================================================== parser
_DESCRIPTION = """\
Learn, evaluate and invert robot kinematics with Kinematic Bezier Maps.

  kbmap robots                                  list the shipped arms
  kbmap fit --robot panda --pose -o panda.pt    learn from samples of a shipped arm
  kbmap eval --model panda.pt                   interpolation / extrapolation errors (mm)
  kbmap ik --model panda.pt --target 0.4 0 0.5  IK on the learned model
  kbmap demo                                    the whole story in one command
"""


class _Formatter(argparse.RawDescriptionHelpFormatter):
    """Keeps the descriptions' line breaks; shows a default only where it says something."""

    def _get_help_string(self, action: argparse.Action) -> str:
        text = action.help or ""
        if (
            "default" in text
            or not action.option_strings
            or action.default in (None, False, argparse.SUPPRESS)
        ):
            return text
        return text + " (default: %(default)s)"


def _wrap(*paragraphs: str) -> str:
    """Descriptions: prose paragraphs wrapped at 88 columns; lines starting with two spaces
    (command examples) kept as they are."""
    import textwrap

    out = []
    for para in paragraphs:
        if para.startswith("  "):
            out.append(para)
        else:
            out.append(textwrap.fill(" ".join(para.split()), 88))
    return "\n\n".join(out)


def _add_robot_args(p: argparse.ArgumentParser, required_note: str = "") -> None:
    g = p.add_argument_group("robot" + required_note)
    src = g.add_mutually_exclusive_group()
    src.add_argument("--urdf", metavar="PATH", help="URDF file of the robot")
    src.add_argument("--robot", metavar="NAME", help="a shipped arm (see `kbmap robots`)")
    g.add_argument(
        "--end-link",
        metavar="E",
        help="end-effector link (required with --urdf; shipped arms default to theirs)",
    )
    g.add_argument("--root-link", metavar="R", help="base link (default: the URDF's root)")


def _add_data_column_args(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--joint-columns",
        metavar="A,B,...",
        help="joint columns of --data in chain order (default: the robot's joint names, "
        "else q1..qd / theta1..thetad, else columns named *joint)",
    )
    p.add_argument(
        "--target-columns",
        metavar="X,Y,Z",
        help="target columns of --data (default: x,y,z or x1,y1,z1; with --pose x,y,z,R00,...,R22)",
    )


def _add_unit_args(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("units and formats of the data file (converted to metres, radians)")
    g.add_argument(
        "--units", choices=("m", "mm"), default="m", help="unit of the measured positions"
    )
    g.add_argument(
        "--angles",
        choices=("rad", "deg"),
        default="rad",
        help="unit of the revolute joint values (prismatic joints: metres)",
    )
    rot = g.add_mutually_exclusive_group()
    rot.add_argument(
        "--quaternion",
        choices=("wxyz", "xyzw"),
        help="pose orientation as a quaternion in this component order (columns x,y,z,qw,qx,"
        "qy,qz / x,y,z,qx,qy,qz,qw, or name 7 with --columns)",
    )
    rot.add_argument(
        "--euler",
        metavar="CONV",
        help="pose orientation as Euler angles: XYZ, ZYX, ZXZ, ... intrinsic (upper case, "
        "about the rotated axes) or xyz, zyx, ... extrinsic (lower case, about the fixed "
        "axes); name 6 columns x,y,z,A1,A2,A3 with --columns, angles in the convention's "
        "order; needs --euler-units",
    )
    g.add_argument("--euler-units", choices=("deg", "rad"), help="unit of the Euler angles")
    g.add_argument(
        "--decimal-comma",
        action="store_true",
        help="the ';'- or tab-delimited file writes decimal commas (0,5)",
    )


def build_parser() -> argparse.ArgumentParser:
    """The ``kbmap`` argument parser (subcommands robots, fit, eval, ik, demo)."""
    parser = argparse.ArgumentParser(
        prog=PROG, description=_DESCRIPTION, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    from_version = "unknown"
    try:
        from importlib.metadata import version

        from_version = version("kbmap_torch")
    except Exception:  # pragma: no cover - not installed as a distribution
        pass
    parser.add_argument("--version", action="version", version=f"%(prog)s {from_version}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")

    def common(p: argparse.ArgumentParser, json_flag: bool = True) -> None:
        p.add_argument("--seed", type=int, default=0, help="random seed")
        p.add_argument("--no-progress", action="store_true", help="no progress bars (tqdm)")
        if json_flag:
            p.add_argument("--json", action="store_true", help="print the result as JSON")

    # ---- robots
    p = sub.add_parser(
        "robots",
        help="list the shipped arms",
        description="List the shipped arms.",
        formatter_class=_Formatter,
    )
    p.add_argument("--json", action="store_true", help="print the list as JSON")
    p.set_defaults(func=cmd_robots)

    # ---- fit
    p = sub.add_parser(
        "fit",
        help="learn a model from samples or a data file",
        formatter_class=_Formatter,
        description=_wrap(
            "Learn a KB-Map of a robot's forward kinematics by exact least squares and save it.",
            "  kbmap fit --robot panda --pose --region shrink:0.5 -o panda.pt\n"
            "  kbmap fit --urdf arm.urdf --end-link tool0 --samples 2000 -o arm.pt\n"
            "  kbmap fit --data samples.csv --joint-types RRRRRR -o arm.pt",
            "Sampled targets are the true FK of the sampled joint values; --joint-noise-deg "
            "corrupts the joint values the model sees (the paper's protocol). With fewer samples "
            "than control points the fit warns and uses the minimum-norm solution.",
        ),
    )
    _add_robot_args(p)
    src = p.add_mutually_exclusive_group()
    src.add_argument(
        "--samples",
        type=_positive_int,
        metavar="N",
        help="samples drawn from the robot (default: 1.5 x control points)",
    )
    src.add_argument("--data", metavar="FILE", help="learn from a CSV or NPZ data file instead")
    _add_data_column_args(p)
    p.add_argument(
        "--joint-types",
        metavar="RRP..",
        help="joint layout for --data without a robot (R revolute, P prismatic)",
    )
    p.add_argument(
        "--region",
        type=_region_arg,
        default=None,
        metavar="R",
        help="where to sample: limits | whole | in:DEG | out:DEG | shrink:F (default: limits)",
    )
    p.add_argument(
        "--joint-noise-deg",
        type=_non_negative_float,
        default=0.0,
        metavar="S",
        help="Gaussian noise (deg) on the sampled joint values",
    )
    p.add_argument(
        "--position-noise-mm",
        type=_non_negative_float,
        default=0.0,
        metavar="S",
        help="Gaussian noise (mm) on the sampled positions",
    )
    p.add_argument("--pose", action="store_true", help="learn the full pose (12 outputs)")
    p.add_argument("--basis", choices=("spline", "bezier"), default="spline", help="revolute basis")
    p.add_argument(
        "--ridge",
        type=_parse_ridge,
        default=0.0,
        metavar="auto|FLOAT",
        help="ridge λ (0: exact least squares; auto = GCV, advisable with noisy data)",
    )
    p.add_argument(
        "--check-samples",
        type=_non_negative_int,
        default=500,
        metavar="N",
        help="held-out samples for a quick error check after fitting (0: none)",
    )
    p.add_argument("-o", "--output", required=True, metavar="model.pt", help="model file to write")
    common(p)
    p.set_defaults(func=cmd_fit)

    # ---- calibrate
    p = sub.add_parser(
        "calibrate",
        help="calibrate a real robot from measurements (points, marker sets or poses)",
        formatter_class=_Formatter,
        description=_wrap(
            "Fit the candidates of kbmap_torch.calibration.calibrate (registration only, joint "
            "offsets, full geometric, geometric + gravity compliance, tensor-train models) to "
            "measurements in an unknown frame (camera, tracker, mocap), choose on --validation "
            "or by k-fold cross-validation, print the candidates table and write the result.",
            "Measurement columns (--columns): point: x,y,z (default x,y,z or x1,y1,z1); points: "
            "x1,y1,z1,x2,... (default: every x<i>,y<i>,z<i> group); pose: the 12 columns "
            "x,y,z,R00..R22 (default) or a prefix P of P_00..P_23 (rows 0-2 of the 4x4 pose), "
            "or with --quaternion / --euler the positions and the orientation's 4 / 3 columns.",
            "Units: positions in metres (--units mm for millimetres), revolute joint values in "
            "radians (--angles deg), prismatic joint values in metres; Euler angles as "
            "--euler-units says. Implausible data are refused with the likely cause (joint "
            "values beyond ±2π or far outside the limits: degrees; positions out of proportion "
            "to the arm's reach: millimetres; --no-checks to go on); exceeded joint limits, "
            "copied rows and fitted joint origins far from the nominal ones (a swapped joint "
            "column) are warnings. Data rows are numbered from 0, file lines from 1.",
        ),
    )
    _add_robot_args(p, " (required)")
    p.add_argument("--data", required=True, metavar="FILE", help="training measurements (CSV/NPZ)")
    p.add_argument("--validation", metavar="FILE", help="measurements to choose on (default: CV)")
    p.add_argument(
        "--measure", required=True, choices=("point", "points", "pose"), help="what was measured"
    )
    p.add_argument("--columns", metavar="A,B,...", help="measurement columns (see above)")
    p.add_argument(
        "--joint-columns",
        metavar="A,B,...",
        help="joint columns in chain order (default: the robot's joint names, else q1..qd, ...)",
    )
    _add_unit_args(p)
    p.add_argument(
        "--no-checks",
        action="store_true",
        help="do not refuse implausible data (joint values that look like degrees, positions "
        "that look like millimetres): warn instead",
    )
    p.add_argument(
        "--frame",
        choices=("unknown", "base"),
        default="unknown",
        help="measurement frame: estimated, or the robot's base frame",
    )
    p.add_argument("--folds", type=_positive_int, default=5, metavar="K", help="CV folds")
    p.add_argument(
        "--methods",
        metavar="A,B,...",
        help="candidates to fit, comma separated (default: all; names as in the table)",
    )
    p.add_argument("-o", "--output", required=True, metavar="cal.pt", help="calibration file")
    p.add_argument("--plot", metavar="PNG", help="figure of per-sample errors before/after")
    common(p)
    p.set_defaults(func=cmd_calibrate)

    # ---- eval
    p = sub.add_parser(
        "eval",
        help="interpolation / extrapolation errors of a model",
        formatter_class=_Formatter,
        description=_wrap(
            "Errors (mm; degrees for pose models) of a saved model against a robot's "
            "true FK, inside its training region (interpolation) and outside it (extrapolation: "
            "Θ_out(δ) for in:δ, else the whole joint space with revolute joints in ±180°), or on "
            "a data file. The robot defaults to the one named in the model file. Data files "
            "hold joint values in radians (prismatic: metres) and targets in metres; a "
            "calibration file's data are read in the units and formats it was calibrated "
            "with (--units, --angles, --euler, ... of kbmap calibrate)."
        ),
    )
    p.add_argument("--model", required=True, metavar="model.pt", help="model or calibration file")
    _add_robot_args(p)
    p.add_argument("--data", metavar="FILE", help="evaluate on a CSV or NPZ data file instead")
    _add_data_column_args(p)
    p.add_argument(
        "--columns",
        metavar="A,B,...",
        help="measurement columns of --data for a calibration file (default: its training columns)",
    )
    p.add_argument(
        "--samples", type=_positive_int, default=1000, metavar="N", help="samples per region"
    )
    p.add_argument(
        "--region",
        type=_region_arg,
        default=None,
        metavar="R",
        help="interpolation region (default: the model's training region, else limits)",
    )
    common(p)
    p.set_defaults(func=cmd_eval)

    # ---- plan
    p = sub.add_parser(
        "plan",
        help="choose which candidate configurations to measure for a calibration",
        formatter_class=_Formatter,
        description=_wrap(
            "Greedy I-optimal choice of k rows of --candidates (reachable configurations, "
            "also the region of interest): the measurements that most lower the mean "
            "prediction variance of the geometric calibration model over the candidates. "
            "With --calibration, the next measurements after the ones it was fitted on. "
            "Writes the chosen rows (0-based) and their joint values as CSV."
        ),
    )
    _add_robot_args(p, " (required)")
    p.add_argument("--candidates", required=True, metavar="FILE", help="CSV/NPZ of configurations")
    p.add_argument(
        "--joint-columns",
        metavar="A,B,...",
        help="joint columns of --candidates (default: the robot's joint names, else q1..qd)",
    )
    p.add_argument("-k", type=_positive_int, required=True, metavar="N", help="rows to choose")
    p.add_argument(
        "--measure",
        choices=("point", "points", "pose"),
        default=None,
        help="what will be measured (default: the calibration's form, else pose)",
    )
    p.add_argument("--calibration", metavar="cal.pt", help="continue from this calibration")
    p.add_argument("-o", "--output", required=True, metavar="rows.csv", help="output CSV")
    common(p)
    p.set_defaults(func=cmd_plan)

    # ---- ik
    p = sub.add_parser(
        "ik",
        help="solve IK on a learned model",
        formatter_class=_Formatter,
        description=_wrap(
            "Damped-least-squares IK for position targets on the learned model. Joint "
            "limits come from --limits-from-robot, else from the model file, else ±180° per "
            "revolute joint. If the model file names its robot, the solutions are also checked "
            "on the true chain ('true mm')."
        ),
    )
    p.add_argument(
        "--model",
        required=True,
        metavar="model.pt",
        help="model or calibration file (targets in its measurement frame)",
    )
    p.add_argument(
        "--target",
        type=float,
        nargs="+",
        action="extend",
        required=True,
        metavar="X Y Z",
        help="target position(s) in metres: X Y Z [X Y Z ...] (a calibration: in its measurement frame)",
    )
    p.add_argument("--limits-from-robot", metavar="NAME", help="joint limits of a shipped arm")
    p.add_argument(
        "--restarts", type=_positive_int, default=8, metavar="N", help="random restarts per target"
    )
    p.add_argument(
        "--tol-mm", type=_positive_float, default=0.1, metavar="MM", help="position tolerance"
    )
    p.add_argument("--no-verify", action="store_true", help="skip the check on the true chain")
    p.add_argument("--output", metavar="FILE", help="write the solutions as CSV/NPZ")
    common(p)
    p.set_defaults(func=cmd_ik)

    # ---- demo
    p = sub.add_parser(
        "demo",
        help="learn a shipped arm, report errors, solve IK, write a figure",
        formatter_class=_Formatter,
        description=_wrap(
            "Learn a shipped arm's full-pose kinematics from samples in a sub-range of "
            "its joint limits, measure interpolation and extrapolation errors over the whole joint "
            "range, solve IK on the learned model and verify the solutions on the true chain, and "
            "write a figure (needs matplotlib) and the model to --out."
        ),
    )
    p.add_argument(
        "--robot",
        metavar="NAME",
        help="shipped arm to learn (default: iiwa14; puma560 with --quick)",
    )
    p.add_argument("--out", default="demo_out", metavar="DIR", help="output directory")
    p.add_argument(
        "--quick", action="store_true", help="a 6-joint arm, smaller evaluation and IK batches"
    )
    p.add_argument(
        "--region",
        type=_region_arg,
        default=parse_region("shrink:0.5"),
        metavar="R",
        help="training region",
    )
    p.add_argument(
        "--joint-noise-deg",
        type=_non_negative_float,
        default=0.0,
        metavar="S",
        help="Gaussian noise (deg) on the training joint values",
    )
    p.add_argument("--no-figure", action="store_true", help="do not write the figure")
    common(p, json_flag=False)
    p.set_defaults(func=cmd_demo)
    return parser


# =============================================================================== entry point
TRACEBACK_ENV = "KBMAP_TRACEBACK"


def _one_line(exc: BaseException) -> str:
    text = " ".join(str(exc).split())
    if isinstance(exc, KeyError):  # pragma: no cover - str(KeyError) is the quoted key
        text = f"missing key {text}"
    return text or type(exc).__name__


def main(argv: Sequence[str] | None = None) -> int:
    """Run ``kbmap`` with ``argv`` (default ``sys.argv[1:]``); returns the exit status.

    0 on success, 1 for any error (one line ``kbmap: error: ...`` on stderr, no traceback;
    an unexpected exception type is named in it, and ``KBMAP_TRACEBACK=1`` re-raises it),
    2 for command-line usage errors (argparse), 130 when interrupted.
    """
    parser = build_parser()
    args = parser.parse_args(argv)
    if getattr(args, "func", None) is None:
        parser.print_help()
        return 2

    def show(message: Warning | str, category: type[Warning], *rest: Any, **kw: Any) -> None:
        print(f"{PROG}: warning: {' '.join(str(message).split())}", file=sys.stderr, flush=True)

    func: Callable[[argparse.Namespace], int] = args.func
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", DeprecationWarning)
            warnings.simplefilter("default")
            warnings.filterwarnings("ignore", category=DeprecationWarning)
            warnings.showwarning = show
            return func(args)
    except BrokenPipeError:  # e.g. `kbmap robots | head`: stop quietly (Python docs' recipe)
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
        return 141
    except (ValueError, TypeError, OSError) as exc:
        print(f"{PROG}: error: {_one_line(exc)}", file=sys.stderr, flush=True)
        return 1
    except KeyboardInterrupt:
        print(f"{PROG}: interrupted", file=sys.stderr)
        return 130
    except Exception as exc:  # anything else is still one line, never a traceback
        if os.environ.get(TRACEBACK_ENV):
            raise
        print(
            f"{PROG}: error: {type(exc).__name__}: {_one_line(exc)} (set {TRACEBACK_ENV}=1 "
            "for the traceback)",
            file=sys.stderr,
            flush=True,
        )
        return 1


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
