"""``kbmap eval``, ``kbmap ik`` and ``kbmap demo``."""

from __future__ import annotations

import argparse
import json
import time
from dataclasses import asdict
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:  # pragma: no cover
    from ..io import ModelFile
    from ..robots import Robot

from ..evaluation import (
    ErrorStats,
    check_model_for_robot,
    default_joint_limits,
    evaluate_on_data,
    evaluate_on_robot,
    load_robot,
    parse_region,
    robot_from_metadata,
)
from ._shared import (
    _add_data_column_args,
    _add_robot_args,
    _Formatter,
    _non_negative_float,
    _positive_float,
    _positive_int,
    _region_arg,
    _say,
    _stats_table,
    _wrap,
    add_common,
)
from .calibrate import _eval_calibration


def _load(args: argparse.Namespace) -> ModelFile:
    """The model of a model file or of a calibration file (its chosen model, in the
    measurement frame; metadata from the calibration, marked ``"calibration"``)."""
    from ..calibration import Calibration, is_calibration_file
    from ..io import ModelFile, load_model_file

    if not is_calibration_file(args.model):
        return load_model_file(args.model)
    cal = Calibration.load(args.model)
    outputs = {"point": "position", "pose": "pose"}.get(cal.form, "custom")
    meta = {**cal.metadata, "calibration": cal.method}
    return ModelFile(model=cal.model, outputs=outputs, metadata=meta, path=str(args.model))


def cmd_eval(args: argparse.Namespace) -> int:
    """``kbmap eval``: interpolation/extrapolation errors against a robot, or errors on data."""

    from ..calibration import is_calibration_file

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
        from ..sampling import seeded_generator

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


def _ik_limits(
    args: argparse.Namespace, mf: ModelFile, calibrated: bool
) -> tuple[Any, Any, str, Robot | None]:
    """``kbmap ik``'s joint limits (lower, upper, where from) and the robot to verify on."""
    import torch

    model = mf.model
    d = model.n_joints
    robot: Robot | None = None
    if args.limits_from_robot is not None:
        robot, _ = load_robot(robot=args.limits_from_robot)
        check_model_for_robot(model, robot, mf.metadata)
        lower, upper = robot.lower.clone(), robot.upper.clone()
        limits_src = f"robot {args.limits_from_robot}"
    else:
        from ..io import joint_limits_from_metadata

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
    return lower, upper, limits_src, robot


def cmd_ik(args: argparse.Namespace) -> int:
    """``kbmap ik``: solve IK for position targets on the learned model."""
    import torch

    from ..ik import DampedLeastSquaresIK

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
    lower, upper, limits_src, robot = _ik_limits(args, mf, calibrated)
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
        from ..data_files import write_data

        write_data(args.output, q, targets, joint_columns=list(names))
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
    _print_ik(args, mf, calibrated, limits_src, targets, res, q, true_err, secs, list(names))
    return 0


def _print_ik(
    args: argparse.Namespace,
    mf: ModelFile,
    calibrated: bool,
    limits_src: str,
    targets: Any,
    res: Any,
    q: Any,
    true_err: Any,
    secs: float,
    names: list[str],
) -> None:
    """``kbmap ik``'s table: one row per target (converged, model / true error, q)."""
    model = mf.model
    n_conv = int(res.converged.sum())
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


def cmd_demo(args: argparse.Namespace) -> int:
    """``kbmap demo``: learn a shipped arm, report errors, solve IK, write a figure."""
    from ..demo import run_demo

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


def add_eval_parser(sub: Any) -> None:
    """The ``eval`` subcommand."""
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
    add_common(p)
    p.set_defaults(func=cmd_eval)


def add_ik_parser(sub: Any) -> None:
    """The ``ik`` subcommand."""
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
    add_common(p)
    p.set_defaults(func=cmd_ik)


def add_demo_parser(sub: Any) -> None:
    """The ``demo`` subcommand."""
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
    add_common(p, json_flag=False)
    p.set_defaults(func=cmd_demo)
