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
  0..3; e.g. ``cam_T`` for the shipped Franka file).
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from typing import Any

import torch
from torch import Tensor

from ..data_files import column_names, parse_columns, read_data
from .pipeline import Calibration

__all__ = [
    "MEASURES",
    "is_calibration_file",
    "measurement_columns",
    "plot_calibration_errors",
    "read_measurements",
]

MEASURES = ("point", "points", "pose")
"""The measurement forms of a data file: one point, a rigid marker set, or a pose."""
F64 = torch.float64


def measurement_columns(
    columns: Sequence[str], measure: str, spec: str | Sequence[str] | None = None
) -> tuple[str, ...]:
    """The file's measurement columns for ``measure`` (see the module docstring).

    Raises:
        ValueError: unknown ``measure``, or the columns cannot be found.
    """
    if measure not in MEASURES:
        raise ValueError(f"measure must be one of {MEASURES}, got {measure!r}")
    have = set(columns)
    names = parse_columns(spec)
    if measure == "pose":
        prefix = names[0] if names is not None and len(names) == 1 else None
        if names is None:
            prefix = None
            names = ("x", "y", "z") + tuple(f"R{i}{j}" for i in range(3) for j in range(3))
            if not set(names) <= have:
                raise ValueError(
                    "pose: the file has no x, y, z, R00..R22 columns; name the 12 columns or a "
                    f"prefix P of P_00..P_23 with --columns (file columns: {list(columns)[:30]})"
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
                f"pose: no columns {prefix}_00..{prefix}_23 (or {prefix}00..{prefix}23) in the file"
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
        raise ValueError("point: no x, y, z or x1, y1, z1 columns; name them with --columns")
    out: list[str] = []
    i = 1
    while {f"x{i}", f"y{i}", f"z{i}"} <= have:
        out += [f"x{i}", f"y{i}", f"z{i}"]
        i += 1
    if not out:
        raise ValueError("points: no x1, y1, z1, x2, ... columns; name them with --columns")
    return tuple(out)


def read_measurements(
    path: str | os.PathLike[str],
    measure: str,
    *,
    n_joints: int,
    joint_names: Sequence[str] | None = None,
    joint_columns: str | Sequence[str] | None = None,
    columns: str | Sequence[str] | None = None,
) -> tuple[Tensor, Tensor, dict[str, Any]]:
    """Joint values and measurements of a data file, in :func:`calibrate`'s forms.

    Returns:
        ``theta (m, d)``, ``measured`` ``(m, 3)``, ``(m, n, 3)`` or ``(m, 4, 4)`` (float64), and
        ``{"joint_columns", "columns"}`` (the names used, to read the next file the same way).
    """
    cols = measurement_columns(column_names(path), measure, columns)
    table = read_data(
        path,
        joint_columns=joint_columns,
        target_columns=list(cols),
        outputs=len(cols),
        n_joints=n_joints,
        joint_names=joint_names,
    )
    t = table.target
    m = t.shape[0]
    if measure == "point":
        meas = t
    elif measure == "points":
        meas = t.reshape(m, -1, 3)
    else:
        meas = torch.zeros(m, 4, 4, dtype=F64)
        meas[:, :3, 3] = t[:, :3]
        meas[:, :3, :3] = t[:, 3:].reshape(m, 3, 3)
        meas[:, 3, 3] = 1.0
    return table.theta, meas, {"joint_columns": list(table.joint_columns), "columns": list(cols)}


def is_calibration_file(path: str | os.PathLike[str]) -> bool:
    """Whether ``path`` was written by :meth:`Calibration.save` (loaded with weights_only)."""
    try:
        st = torch.load(str(path), map_location="cpu", weights_only=True)
    except Exception:
        return False
    return isinstance(st, dict) and str(st.get("format", "")).startswith("kbmap_torch.calibration")


def evaluate_file(
    cal: Calibration,
    path: str | os.PathLike[str],
    *,
    joint_columns: str | Sequence[str] | None = None,
    columns: str | Sequence[str] | None = None,
) -> dict[str, Any]:
    """:meth:`Calibration.errors` on a data file read like the training file (its columns
    by default, from ``cal.metadata``)."""
    meta = cal.metadata
    th, meas, _ = read_measurements(
        path,
        cal.form,
        n_joints=cal.n_joints,
        joint_columns=joint_columns if joint_columns is not None else meta.get("joint_columns"),
        columns=columns if columns is not None else meta.get("columns"),
    )
    return cal.errors(th, meas)


def plot_calibration_errors(cal: Calibration, path: str | os.PathLike[str]) -> None:
    """Per-sample held-out position errors before (registration) and after (chosen model).

    Raises:
        ImportError: matplotlib (the ``plot`` extra) is not installed.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4))
    by = {c.name: c for c in cal.candidates if not c.skipped}
    for name, style in (("registration", "o"), (cal.method, "s")):
        if name in by and by[name].errors_mm:
            c = by[name]
            ax.plot(c.errors_mm, style, ms=3, label=f"{name} (RMSE {c.position_rmse_mm:.2f} mm)")
    ax.set(
        title=f"held-out position error per sample ({cal.selected_on})",
        xlabel="sample",
        ylabel="mm",
    )
    if ax.lines:
        ax.legend()
    else:  # no candidate kept per-sample held-out errors: say so instead of an empty legend
        ax.text(0.5, 0.5, "no per-sample held-out errors in this calibration", ha="center",
                va="center", transform=ax.transAxes)  # fmt: skip
    fig.tight_layout()
    fig.savefig(str(path), dpi=120)
    plt.close(fig)
