"""Output formatting, argument types and the option groups the ``kbmap`` subcommands share."""

from __future__ import annotations

import argparse
import math
import os
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:  # pragma: no cover
    pass

from ..evaluation import (
    ErrorStats,
    RegionSpec,
    parse_region,
)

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


def add_common(p: argparse.ArgumentParser, json_flag: bool = True) -> None:
    """``--seed``, ``--no-progress`` and (``json_flag``) ``--json``: every subcommand has them."""
    p.add_argument("--seed", type=int, default=0, help="random seed")
    p.add_argument("--no-progress", action="store_true", help="no progress bars (tqdm)")
    if json_flag:
        p.add_argument("--json", action="store_true", help="print the result as JSON")


def _same_file(a: Path, b: Path) -> bool:
    """``a`` and ``b`` name the same file (through links, ``..``, or hard links)."""
    try:
        if a.exists() and b.exists():
            return os.path.samefile(a, b)
    except OSError:
        pass
    return os.path.realpath(a) == os.path.realpath(b)
