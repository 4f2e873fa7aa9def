"""``kbmap calibrate`` and ``kbmap plan``."""

from __future__ import annotations

import argparse
import json
import math
import time
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:  # pragma: no cover
    pass

from ..evaluation import (
    load_robot,
    robot_metadata,
)
from ._shared import (
    _add_robot_args,
    _add_unit_args,
    _Formatter,
    _positive_int,
    _say,
    _wrap,
    add_common,
)


def cmd_calibrate(args: argparse.Namespace) -> int:
    """``kbmap calibrate``: fit and choose a calibrated model from measurements in a file."""
    from ..calibration import (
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
    from ..calibration import Calibration, evaluate_file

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

    from ..calibration import Calibration, plan_poses
    from ..data_files import read_joints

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


def add_calibrate_parser(sub: Any) -> None:
    """The ``calibrate`` subcommand."""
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
    add_common(p)
    p.set_defaults(func=cmd_calibrate)


def add_plan_parser(sub: Any) -> None:
    """The ``plan`` subcommand."""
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
    add_common(p)
    p.set_defaults(func=cmd_plan)
