r"""Measurements from data files (CSV / NPZ) for :func:`~kbmap_torch.calibration.calibrate`.

The command line (``kbmap calibrate``, ``kbmap eval --model cal.pt``) only parses arguments:
reading the measurement columns, evaluating a :class:`Calibration` on a file and drawing its
error figure live here.

Measurement columns (``columns=``; defaults in brackets), joints as in
:mod:`kbmap_torch.data_files` (the robot's joint names, else ``q1..qd``, ...):

* ``"point"``: three columns ``[x, y, z, else x1, y1, z1]``;
* ``"points"``: ``3 n`` columns ``x1, y1, z1, x2, ...`` [every consecutive ``x<i>, y<i>,
  z<i>`` group from 1];
* ``"pose"``: twelve columns ``x, y, z, R00, ..., R22`` [those names], or one *prefix* ``P``
  naming the first three rows of the 4x4 matrix, ``P_ij`` or ``Pij`` (``i`` in 0..2, ``j`` in
  0..3; e.g. ``cam_T`` for the shipped Franka file); with ``quaternion="wxyz"`` / ``"xyzw"``
  seven columns ``x, y, z`` and the quaternion in that order [``x, y, z, qw, qx, qy, qz`` /
  ``x, y, z, qx, qy, qz, qw``]; with ``euler="XYZ"`` (any convention of
  :func:`kbmap_torch.so3.from_euler`: upper case intrinsic, lower case extrinsic) six columns
  ``x, y, z`` and the three angles in the convention's order (no default: name them).

Units, as instruments write them (converted here to the library's metres and radians):
``units="m"`` or ``"mm"`` for the measured positions, ``angles="rad"`` or ``"deg"`` for the
revolute joint values (prismatic joints stay in metres), ``euler_units="deg"`` or ``"rad"``
for Euler angles (no default: say which). ``decimal_comma=True`` reads ``0,5`` in a ``;``- or
tab-delimited file.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from typing import Any

import torch
from torch import Tensor

from ..data_files import column_names, parse_columns, read_data
from .result import Calibration

__all__ = [
    "ANGLES",
    "MEASURES",
    "UNITS",
    "calibration_report",
    "is_calibration_file",
    "measurement_columns",
    "plot_calibration_errors",
    "read_measurements",
]

MEASURES = ("point", "points", "pose")
"""The measurement forms of a data file: one point, a rigid marker set, or a pose."""
UNITS = {"m": 1.0, "mm": 1e-3}
"""Position units of a measurement file and their factor to metres."""
ANGLES = ("rad", "deg")
"""Angle units of joint values and Euler angles."""
F64 = torch.float64


def measurement_columns(
    columns: Sequence[str],
    measure: str,
    spec: str | Sequence[str] | None = None,
    *,
    rotation: str = "matrix",
) -> tuple[str, ...]:
    """The file's measurement columns for ``measure`` (see the module docstring).

    Args:
        columns: the file's column names; measure: one of :data:`MEASURES`; spec: the
            columns asked for (names or ``"a,b,c"``; a prefix for a pose matrix), or ``None``.
        rotation: how a pose's orientation is written: ``"matrix"`` (12 columns),
            ``"wxyz"`` / ``"xyzw"`` (a quaternion: 7 columns) or ``"euler"`` (6 columns).

    Raises:
        ValueError: unknown ``measure``, or the columns cannot be found (the message lists the
            file's columns).
    """
    if measure not in MEASURES:
        raise ValueError(f"measure must be one of {MEASURES}, got {measure!r}")
    have = set(columns)
    names = parse_columns(spec)
    shown = f"(file columns: {list(columns)[:30]})"
    if measure == "pose" and rotation != "matrix":
        want = {"wxyz": 7, "xyzw": 7, "euler": 6}.get(rotation)
        if want is None:
            raise ValueError(f"rotation must be matrix, wxyz, xyzw or euler, got {rotation!r}")
        if names is None and rotation != "euler":
            names = ("x", "y", "z") + tuple(f"q{c}" for c in rotation)
            if not set(names) <= have:
                raise ValueError(
                    f"pose with a {rotation} quaternion: the file has no columns "
                    f"{', '.join(names)}; name the 7 columns (x, y, z, then the quaternion in "
                    f"{rotation} order) with --columns {shown}"
                )
        if names is None or len(names) != want:
            what = "the three Euler angles in the convention's order" if rotation == "euler" else (
                f"the quaternion in {rotation} order"
            )  # fmt: skip
            got = "none" if names is None else str(len(names))
            raise ValueError(
                f"pose with {'Euler angles' if rotation == 'euler' else 'a quaternion'}: name "
                f"the {want} columns with --columns: x, y, z, then {what} (got {got}) {shown}"
            )
        return tuple(names)
    if measure == "pose":
        prefix = names[0] if names is not None and len(names) == 1 else None
        if names is None:
            prefix = None
            names = ("x", "y", "z") + tuple(f"R{i}{j}" for i in range(3) for j in range(3))
            if not set(names) <= have:
                raise ValueError(
                    "pose: the file has no x, y, z, R00..R22 columns; name the 12 columns or a "
                    f"prefix P of P_00..P_23 with --columns, or give the orientation as a "
                    f"quaternion (--quaternion) or Euler angles (--euler) {shown}"
                )
        if prefix is not None:
            for sep in ("_", ""):
                block = [f"{prefix}{sep}{i}{j}" for i in range(3) for j in range(4)]
                if set(block) <= have:
                    # rows of [R | p] -> the project's order x, y, z, R00, ..., R22
                    return tuple(block[i * 4 + 3] for i in range(3)) + tuple(
                        block[i * 4 + j] for i in range(3) for j in range(3)
                    )
            raise ValueError(
                f"pose: no columns {prefix}_00..{prefix}_23 (or {prefix}00..{prefix}23) in the "
                f"file {shown}"
            )
        if len(names) != 12:
            raise ValueError(
                f"pose: expected 12 columns (x, y, z, R00..R22) or a prefix, got {len(names)}"
            )
        return tuple(names)
    if names is not None:
        if len(names) % 3 or (measure == "point" and len(names) != 3):
            raise ValueError(
                f"{measure}: expected {'3' if measure == 'point' else '3 n'} columns, got {len(names)}"
            )
        return tuple(names)
    if measure == "point":
        for cand in (("x", "y", "z"), ("x1", "y1", "z1")):
            if set(cand) <= have:
                return cand
        raise ValueError(
            f"point: no x, y, z or x1, y1, z1 columns; name them with --columns {shown}"
        )
    out: list[str] = []
    i = 1
    while {f"x{i}", f"y{i}", f"z{i}"} <= have:
        out += [f"x{i}", f"y{i}", f"z{i}"]
        i += 1
    if not out:
        raise ValueError(
            f"points: no x1, y1, z1, x2, ... columns; name them with --columns {shown}"
        )
    return tuple(out)


def _choice(value: Any, allowed: Sequence[str], name: str) -> str:
    if value not in allowed:
        raise ValueError(f"{name} must be one of {list(allowed)}, got {value!r}")
    return str(value)


def _rotation_format(
    measure: str, quaternion: str | None, euler: str | None, euler_units: str | None
) -> str:
    """How a pose's orientation is written: ``"matrix"``, ``"wxyz"`` / ``"xyzw"`` or
    ``"euler"``; ``ValueError`` for contradicting or incomplete options."""
    from .. import so3

    if quaternion is not None and euler is not None:
        raise ValueError("give the orientation as a quaternion or as Euler angles, not both")
    if (quaternion is not None or euler is not None) and measure != "pose":
        raise ValueError(f"quaternion / euler describe a pose's orientation, not a {measure!r}")
    rotation = "matrix"
    if quaternion is not None:
        rotation = _choice(quaternion, ("wxyz", "xyzw"), "quaternion")
    if euler is not None:
        if euler_units is None:
            raise ValueError(
                "Euler angles: say whether they are in degrees or radians (euler_units='deg' "
                "or 'rad'; kbmap calibrate --euler-units deg|rad)"
            )
        _choice(euler_units, ANGLES, "euler_units")
        so3.from_euler(torch.zeros(3, dtype=F64), euler, degrees=False)  # checks the convention
        rotation = "euler"
    elif euler_units is not None:
        raise ValueError("euler_units applies to Euler angles: give euler= as well")
    return rotation


def _measured(
    t: Tensor, measure: str, scale: float, rotation: str, euler: str | None, euler_units: str | None
) -> Tensor:
    """The table's measurement columns ``t (m, k)`` in :func:`calibrate`'s form (metres)."""
    from .. import so3

    m = t.shape[0]
    if measure == "point":
        meas = t * scale
    elif measure == "points":
        meas = t.reshape(m, -1, 3) * scale
    else:
        meas = torch.zeros(m, 4, 4, dtype=F64)
        meas[:, :3, 3] = t[:, :3] * scale
        if rotation == "matrix":
            meas[:, :3, :3] = t[:, 3:].reshape(m, 3, 3)
        elif rotation == "euler":
            assert euler is not None
            meas[:, :3, :3] = so3.from_euler(t[:, 3:], euler, degrees=euler_units == "deg")
        else:
            meas[:, :3, :3] = so3.from_quaternion(t[:, 3:], rotation)
        meas[:, 3, 3] = 1.0
    return meas


def read_measurements(
    path: str | os.PathLike[str],
    measure: str,
    *,
    n_joints: int,
    joint_names: Sequence[str] | None = None,
    joint_columns: str | Sequence[str] | None = None,
    columns: str | Sequence[str] | None = None,
    joint_types: str | Sequence[str] | None = None,
    units: str = "m",
    angles: str = "rad",
    quaternion: str | None = None,
    euler: str | None = None,
    euler_units: str | None = None,
    decimal_comma: bool = False,
) -> tuple[Tensor, Tensor, dict[str, Any]]:
    """Joint values and measurements of a data file, in :func:`calibrate`'s forms and units.

    Args:
        path: a CSV or NPZ file (:mod:`kbmap_torch.data_files`).
        measure: ``"point"``, ``"points"`` or ``"pose"``.
        n_joints: the robot's joint count; joint_names: its joint names (default columns).
        joint_columns: the joint columns in chain order; columns: the measurement columns (see
            the module docstring).
        joint_types: ``"RRPRRR"`` or names: which joints ``angles`` converts (default: all
            revolute).
        units: the positions' unit in the file, ``"m"`` or ``"mm"``.
        angles: the revolute joint values' unit in the file, ``"rad"`` or ``"deg"``.
        quaternion: ``"wxyz"`` or ``"xyzw"``: a pose's orientation is a quaternion in that
            component order (normalised here).
        euler: an Euler convention (``"XYZ"`` intrinsic, ``"xyz"`` extrinsic, ...): a pose's
            orientation is three Euler angles; euler_units: ``"deg"`` or ``"rad"`` (required
            with ``euler``).
        decimal_comma: the ``;``- or tab-delimited file writes ``0,5``.

    Returns:
        ``theta (m, d)`` (rad, m), ``measured`` ``(m, 3)``, ``(m, n, 3)`` or ``(m, 4, 4)``
        (metres; float64), and ``{"joint_columns", "columns", "read", "lines"}``: the names
        used and the reading options (to read the next file the same way), and the file line
        of each data row (CSV; empty for NPZ).

    Raises:
        ValueError: unknown options, an orientation option without ``measure="pose"``, both
            ``quaternion`` and ``euler``, or anything :func:`~kbmap_torch.data_files.read_data`
            refuses.
    """
    from .._joints import parse_joint_types

    _choice(units, tuple(UNITS), "units")
    _choice(angles, ANGLES, "angles")
    rotation = _rotation_format(measure, quaternion, euler, euler_units)
    types = parse_joint_types(joint_types) if joint_types is not None else ("revolute",) * n_joints
    if len(types) != n_joints:
        raise ValueError(f"joint_types: {len(types)} joints, expected {n_joints}")
    cols = measurement_columns(column_names(path), measure, columns, rotation=rotation)
    table = read_data(
        path,
        joint_columns=joint_columns,
        target_columns=list(cols),
        outputs=len(cols),
        n_joints=n_joints,
        joint_names=joint_names,
        decimal_comma=decimal_comma,
    )
    theta = table.theta.clone()
    if angles == "deg":
        rev = torch.tensor([t != "prismatic" for t in types])
        theta[:, rev] = torch.deg2rad(theta[:, rev])
    try:
        meas = _measured(table.target, measure, UNITS[units], rotation, euler, euler_units)
    except ValueError as exc:
        raise ValueError(f"{table.path}: {exc}") from None
    read = {
        "units": units,
        "angles": angles,
        "quaternion": quaternion,
        "euler": euler,
        "euler_units": euler_units,
        "decimal_comma": bool(decimal_comma),
    }
    info = {
        "joint_columns": list(table.joint_columns),
        "columns": list(cols),
        "read": read,
        "lines": list(table.lines),
    }
    return theta, meas, info


def calibration_report(cal: Calibration) -> dict[str, Any]:
    """Plain data for a JSON report (``kbmap calibrate --json``).

    Returns:
        ``{"method", "form", "n_samples", "n_joints", "selected_on", "rot_length_m",
        "chosen": {"n_parameters", "hyper", "position_rmse_mm", "position_max_mm",
        "rotation_mean_deg", "score"}, "base_transform": (4, 4) nested lists (measurement
        frame <- robot base; m), "tool": (3,) / (n, 3) points or (4, 4) transform in the end
        link's frame (m), "candidates": the per-candidate table (:meth:`CalibrationCandidate.
        to_dict`), "rejected" / "validation_rejected": ``[{"row", "line", "error_mm"}]`` (data
        rows from 0; file lines from 1 where known, else ``None``), "notes"}``.
    """
    lines = cal.metadata.get("data_lines") or []
    chosen = next(c for c in cal.candidates if c.name == cal.method)

    def rows(idx: Sequence[int], err: Sequence[float], with_lines: bool) -> list[dict[str, Any]]:
        return [
            {
                "row": int(i),
                "line": int(lines[i]) if with_lines and i < len(lines) else None,
                "error_mm": float(e),
            }
            for i, e in zip(idx, err, strict=True)
        ]

    return {
        "method": cal.method,
        "form": cal.form,
        "n_samples": cal.n_samples,
        "n_joints": cal.n_joints,
        "selected_on": cal.selected_on,
        "rot_length_m": cal.rot_length,
        "chosen": {
            "n_parameters": chosen.n_parameters,
            "hyper": dict(chosen.hyper),
            "position_rmse_mm": chosen.position_rmse_mm,
            "position_max_mm": chosen.position_max_mm,
            "rotation_mean_deg": chosen.rotation_mean_deg,
            "score": chosen.score,
        },
        "base_transform": cal.base_transform.detach().to(F64).cpu().tolist(),
        "tool": cal.tool.detach().to(F64).cpu().tolist(),
        "candidates": [c.to_dict() for c in cal.candidates],
        "rejected": rows(cal.rejected, cal.rejected_errors_mm, True),
        "validation_rejected": rows(
            cal.validation_rejected, cal.validation_rejected_errors_mm, False
        ),
        "notes": list(cal.notes),
    }


def is_calibration_file(path: str | os.PathLike[str]) -> bool:
    """Whether ``path`` was written by :meth:`Calibration.save` (loaded with weights_only)."""
    try:
        st = torch.load(str(path), map_location="cpu", weights_only=True)
    except Exception:
        return False
    return isinstance(st, dict) and str(st.get("format", "")).startswith("kbmap_torch.calibration")


def read_like_training(
    cal: Calibration,
    path: str | os.PathLike[str],
    *,
    joint_columns: str | Sequence[str] | None = None,
    columns: str | Sequence[str] | None = None,
) -> tuple[Tensor, Tensor]:
    """A data file read like the calibration's training file (its columns, units, angle and
    orientation formats by default, from ``cal.metadata``): ``theta (m, d)`` (rad, m) and the
    measurements in ``cal.form`` (metres), as :func:`read_measurements` returns them."""
    meta = cal.metadata
    th, meas, _ = read_measurements(
        path,
        cal.form,
        n_joints=cal.n_joints,
        joint_columns=joint_columns if joint_columns is not None else meta.get("joint_columns"),
        columns=columns if columns is not None else meta.get("columns"),
        joint_types=meta.get("joint_types"),
        **dict(meta.get("read") or {}),
    )
    return th, meas


def evaluate_file(
    cal: Calibration,
    path: str | os.PathLike[str],
    *,
    joint_columns: str | Sequence[str] | None = None,
    columns: str | Sequence[str] | None = None,
) -> dict[str, Any]:
    """:meth:`Calibration.errors` on a data file read like the training file
    (:func:`read_like_training`)."""
    return cal.errors(*read_like_training(cal, path, joint_columns=joint_columns, columns=columns))


def _held_out_rows(cal: Calibration) -> list[int]:
    """The data rows (training rows for CV, validation rows with a validation set) of the
    candidates' per-sample held-out errors, which leave the rejected rows out."""
    if cal.selected_on == "validation":
        n_val = len(next((c.errors_mm for c in cal.candidates if c.errors_mm), ()))
        gone = set(cal.validation_rejected)
        return [i for i in range(n_val + len(gone)) if i not in gone][:n_val]
    gone = set(cal.rejected)
    return [i for i in range(cal.n_samples) if i not in gone]


def plot_calibration_errors(
    cal: Calibration,
    path: str | os.PathLike[str],
    theta: Tensor | None = None,
    measured: Tensor | None = None,
) -> None:
    """The error figure of ``kbmap calibrate --plot``.

    Top: per-sample held-out position errors (mm) before (registration) and after (the chosen
    model), by data row (from 0; the validation rows with a validation set), the rejected rows
    (outliers) marked at their registration error. With the training data (``theta (m, d)``,
    ``measured`` as in :func:`calibrate`) and poses, below: the chosen model's rotation error
    (deg) on every training row (fitted, not held out), the rejected rows marked.

    Raises:
        ImportError: matplotlib (the ``plot`` extra) is not installed.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rot = cal.form == "pose" and theta is not None and measured is not None
    fig, axes = plt.subplots(2 if rot else 1, 1, figsize=(7, 6.5 if rot else 4), squeeze=False)
    ax = axes[0, 0]
    by = {c.name: c for c in cal.candidates if not c.skipped}
    rows = _held_out_rows(cal)
    for name, style in (("registration", "o"), (cal.method, "s")):
        if name in by and by[name].errors_mm:
            c = by[name]
            x = rows if len(rows) == len(c.errors_mm) else list(range(len(c.errors_mm)))
            label = f"{name} (RMSE {c.position_rmse_mm:.2f} mm)"
            ax.plot(x, c.errors_mm, style, ms=3, label=label)
    on_val = cal.selected_on == "validation"
    gone, gone_mm = (
        (cal.validation_rejected, cal.validation_rejected_errors_mm)
        if on_val
        else (cal.rejected, cal.rejected_errors_mm)
    )
    if gone:
        ax.plot(gone, gone_mm, "x", color="red", ms=7, label=f"rejected rows ({len(gone)})")
    ax.set(
        title=f"held-out position error per sample ({cal.selected_on})",
        xlabel="validation data row" if on_val else "data row",
        ylabel="mm",
    )
    if ax.lines:
        ax.legend()
    else:  # no candidate kept per-sample held-out errors: say so instead of an empty legend
        ax.text(0.5, 0.5, "no per-sample held-out errors in this calibration", ha="center",
                va="center", transform=ax.transAxes)  # fmt: skip
    if rot:
        assert theta is not None and measured is not None
        e = cal.errors(theta, measured)["rotation_deg"]
        ax2 = axes[1, 0]
        ax2.plot(range(len(e)), e.tolist(), "s", ms=3, label=f"{cal.method} (fitted rows)")
        if cal.rejected:
            ax2.plot(cal.rejected, e[list(cal.rejected)].tolist(), "x", color="red", ms=7,
                     label=f"rejected rows ({len(cal.rejected)})")  # fmt: skip
        ax2.set(title="rotation error per training sample", xlabel="data row", ylabel="deg")
        ax2.legend()
    fig.tight_layout()
    fig.savefig(str(path), dpi=120)
    plt.close(fig)
