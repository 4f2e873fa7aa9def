"""``kbmap robots`` and ``kbmap fit``."""

from __future__ import annotations

import argparse
import json
import math
import time
from dataclasses import asdict
from pathlib import Path
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:  # pragma: no cover
    from ..robots import Robot

from ..evaluation import (
    RegionSpec,
    evaluate_on_robot,
    layer_for_data,
    load_robot,
    robot_metadata,
    sample_targets,
)
from ._shared import (
    _add_data_column_args,
    _add_robot_args,
    _Formatter,
    _non_negative_float,
    _non_negative_int,
    _parse_ridge,
    _positive_int,
    _region_arg,
    _same_file,
    _say,
    _stats_table,
    _wrap,
    add_common,
)


def cmd_robots(args: argparse.Namespace) -> int:
    """``kbmap robots``: the shipped arms, with DoF and joint types."""
    from ..robots import CATALOG, available, load

    titles = {k: v.title for k, v in CATALOG.items()}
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


def _output_path(args: argparse.Namespace, inputs: tuple[str, ...]) -> Path:
    """``--output`` as a path: a file (not a directory) in an existing directory, not one of
    the input files named by the flags ``inputs``."""
    out_path = Path(args.output)
    if out_path.is_dir():
        raise ValueError(f"--output {args.output!r} is a directory; give a file name")
    for flag in inputs:
        given = getattr(args, flag, None)
        if given is not None and _same_file(out_path, Path(given)):
            raise ValueError(
                f"--output {args.output!r} is also an input (--{flag} {given!r}): writing the "
                "model there would destroy it; choose another file name"
            )
    if not out_path.parent.exists():
        raise FileNotFoundError(f"--output: directory {str(out_path.parent)!r} does not exist")
    return out_path


def _training_set(
    args: argparse.Namespace,
    robot: Robot | None,
    outputs: str,
    region: RegionSpec,
    gen: Any,
    meta: dict[str, Any],
) -> tuple[Any, Any, Any]:
    """``(layer, theta, target)`` of ``kbmap fit``: from ``--data`` or sampled from the robot;
    what they are goes into ``meta`` and is said."""
    import torch

    from ..layer import KBMapLayer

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
    return layer, theta, target


def cmd_fit(args: argparse.Namespace) -> int:
    """``kbmap fit``: learn a KB-Map from robot samples or a data file, save it."""

    from ..io import save_model

    out_path = _output_path(args, ("data", "urdf"))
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
    from ..sampling import seeded_generator

    gen = seeded_generator(args.seed)
    region = args.region or RegionSpec("limits")
    layer, theta, target = _training_set(args, robot, outputs, region, gen, meta)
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


def add_robots_parser(sub: Any) -> None:
    """The ``robots`` subcommand."""
    p = sub.add_parser(
        "robots",
        help="list the shipped arms",
        description="List the shipped arms.",
        formatter_class=_Formatter,
    )
    p.add_argument("--json", action="store_true", help="print the list as JSON")
    p.set_defaults(func=cmd_robots)


def add_fit_parser(sub: Any) -> None:
    """The ``fit`` subcommand."""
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
    add_common(p)
    p.set_defaults(func=cmd_fit)
