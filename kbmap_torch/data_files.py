"""Data files: joint values and targets as named columns in CSV or NPZ files.

A data file is a table with one row per sample and named columns; some columns hold the joint
values (radians for revolute joints, metres for prismatic ones), others the targets (metres;
for a full-pose model the 12 features ``x, y, z, R00, R01, R02, R10, ..., R22``). Other columns
are ignored (the TIAGo mocap files shipped as package data in
:mod:`kbmap_torch.datasets.tiago_mocap` carry timestamps and marker statistics, for instance).

* CSV: a header line of column names, then one line per sample, comma separated. A header
  without a comma but with semicolons (or tabs) makes the file ``;``- (or tab-) delimited;
  numbers use a decimal point (``0.5``; a decimal comma is refused, naming the cell), unless
  ``decimal_comma=True`` (``--decimal-comma``) says the ``;``- or tab-delimited file writes
  ``0,5``.
* NPZ: one 1-D array per column, the array's name being the column name (``numpy.savez``);
  read with ``allow_pickle=False``.

Default columns (each overridable by passing the names):

* joints: the robot's joint names if a robot is given and the file has them all; else columns
  named ``q1, q2, ...`` or ``theta1, ...`` (also ``q_1``, ``theta_1``; numbered from 0 or 1,
  consecutive); else the columns whose name ends in ``joint`` or ``joint<N>`` (``arm_1_joint``,
  ``joint3``), in file order;
* position targets: ``x, y, z``, else ``x1, y1, z1``;
* pose targets: ``x, y, z, R00, R01, R02, R10, R11, R12, R20, R21, R22`` (case-insensitive).

Every value used must parse as a finite number: a NaN, an empty cell, a text cell, a row with
the wrong number of fields or a missing column is a ``ValueError`` naming the row and column.

Row numbering, in every message: *data rows* count the samples from 0 (the first line after
the header is data row 0; the index into ``theta``); *file lines* count the CSV file's lines
from 1 (the header is line 1, blank lines count). A CSV message names both (``line 12 (data row
10)``), an NPZ message the data row.
"""

from __future__ import annotations

import csv
import math
import os
import re
import zipfile
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from torch import Tensor

from ._batch import as_float_tensor

__all__ = [
    "DataTable",
    "POSE_COLUMNS",
    "column_names",
    "POSITION_COLUMNS",
    "default_joint_columns",
    "default_target_columns",
    "parse_columns",
    "read_data",
    "read_joints",
    "write_data",
]

POSITION_COLUMNS: tuple[str, ...] = ("x", "y", "z")
"""Default target columns of a position data file."""
POSE_COLUMNS: tuple[str, ...] = ("x", "y", "z") + tuple(
    f"R{i}{j}" for i in range(3) for j in range(3)
)
"""Default target columns of a pose data file: ``x, y, z, R00, R01, ..., R22`` (12 features)."""
_SUFFIXES = (".csv", ".npz")
_NUMBERED = re.compile(r"^(q|theta)_?(\d+)$", re.IGNORECASE)
_JOINTISH = re.compile(r"joint(_?\d+)?$", re.IGNORECASE)


@dataclass(frozen=True)
class DataTable:
    """Samples read from a data file.

    Attributes:
        theta: ``(m, d)`` float64 joint values.
        target: ``(m, k)`` float64 targets (``k = 3`` positions, 12 pose features, or the
            number of target columns asked for).
        joint_columns: the ``d`` column names ``theta`` came from, in order.
        target_columns: the ``k`` column names ``target`` came from.
        path: the file.
        lines: ``(m,)`` the file line (from 1) of each data row of a CSV file; empty for NPZ.
    """

    theta: Tensor
    target: Tensor
    joint_columns: tuple[str, ...]
    target_columns: tuple[str, ...]
    path: str
    lines: tuple[int, ...] = ()

    @property
    def n_samples(self) -> int:
        return int(self.theta.shape[0])


def parse_columns(spec: str | Sequence[str] | None) -> tuple[str, ...] | None:
    """``"a,b, c"`` or ``["a", "b"]`` -> ``("a", "b", "c")``; ``None`` stays ``None``."""
    if spec is None:
        return None
    items = spec.split(",") if isinstance(spec, str) else list(spec)
    names = tuple(str(s).strip() for s in items)
    if not names or any(not n for n in names):
        raise ValueError(f"column list {spec!r}: names must be non-empty, comma separated")
    dup = sorted({n for n in names if names.count(n) > 1})
    if dup:
        raise ValueError(f"column list {spec!r}: repeated column(s) {dup}")
    return names


def _check_suffix(path: Path) -> str:
    suffix = path.suffix.lower()
    if suffix not in _SUFFIXES:
        raise ValueError(
            f"data file {str(path)!r}: unknown type {path.suffix or '(no suffix)'!r}; expected "
            "a .csv or .npz file"
        )
    return suffix


# --------------------------------------------------------------------------------- raw tables
def _delimiter(lines: list[str]) -> str:
    """``","``, or ``";"``/tab when the header line has no comma but holds one of them."""
    header = next((ln for ln in lines if ln.strip()), "")
    if "," not in header:
        for sep in (";", "\t"):
            if sep in header:
                return sep
    return ","


def _read_csv(path: Path) -> tuple[list[str], list[list[str]], list[int], str]:
    """``(header, rows of strings, file line of each row, delimiter)``; validates the field
    counts."""
    try:
        text = path.read_text(encoding="utf-8-sig")
    except UnicodeDecodeError as exc:
        raise ValueError(f"data file {str(path)!r} is not UTF-8 text: {exc}") from exc
    lines = text.splitlines()
    sep = _delimiter(lines)
    reader = csv.reader(lines, delimiter=sep)
    header: list[str] | None = None
    rows: list[list[str]] = []
    line_of: list[int] = []
    for lineno, row in enumerate(reader, start=1):
        if not row or all(not c.strip() for c in row):
            continue  # blank lines are not samples
        if header is None:
            header = [c.strip() for c in row]
            if any(not c for c in header):
                raise ValueError(f"{path}: line {lineno}: the header has an empty column name")
            dup = sorted({c for c in header if header.count(c) > 1})
            if dup:
                raise ValueError(f"{path}: line {lineno}: repeated column name(s) {dup}")
            try:
                float(header[0])
            except ValueError:
                pass
            else:
                raise ValueError(
                    f"{path}: line {lineno} looks like numbers, not a header of column names"
                )
            continue
        if len(row) != len(header):
            raise ValueError(
                f"{path}: line {lineno} has {len(row)} fields, the header has {len(header)}"
            )
        rows.append(row)
        line_of.append(lineno)
    if header is None:
        raise ValueError(f"data file {str(path)!r} is empty (no header line)")
    return header, rows, line_of, sep


def _read_npz(path: Path) -> dict[str, np.ndarray]:
    with open(path, "rb") as fh:
        magic = fh.read(6)
    if magic == b"\x93NUMPY":
        raise ValueError(
            f"{path}: is a .npy file (one array), not an .npz archive of named columns; write "
            "the columns with numpy.savez(path, q1=..., x=...) or kbmap_torch.data_files.write_data"
        )
    try:
        with np.load(path, allow_pickle=False) as npz:
            cols = {k: np.asarray(npz[k]) for k in npz.files}
    except ValueError as exc:  # object arrays need pickle: refused
        raise ValueError(f"{path}: cannot read NPZ safely (allow_pickle=False): {exc}") from exc
    except (OSError, EOFError, zipfile.BadZipFile) as exc:
        raise ValueError(f"{path}: not a readable NPZ file: {exc}") from exc
    if not cols:
        raise ValueError(f"data file {str(path)!r} holds no arrays")
    n = None
    for k, a in cols.items():
        if a.ndim != 1:
            raise ValueError(
                f"{path}: array {k!r} has shape {a.shape}; an NPZ data file holds one 1-D array "
                "per column"
            )
        if n is None:
            n = a.shape[0]
        elif a.shape[0] != n:
            raise ValueError(f"{path}: column {k!r} has {a.shape[0]} rows, the others {n}")
    return cols


def _read_table(
    path: str | os.PathLike[str], decimal_comma: bool = False
) -> tuple[tuple[str, ...], int, _Columns]:
    """``(column names, number of rows, column accessor)`` of a CSV or NPZ data file."""
    p = Path(os.fspath(path))
    suffix = _check_suffix(p)
    if not p.exists():
        raise FileNotFoundError(f"data file not found: {str(p)!r}")
    if not p.is_file():
        raise ValueError(f"data path is not a file: {str(p)!r}")
    if suffix == ".csv":
        header, rows, lines, sep = _read_csv(p)
        if decimal_comma and sep == ",":
            raise ValueError(
                f"{p}: decimal commas need a ';'- or tab-delimited file, this one is "
                "comma-separated"
            )
        access = _Columns(
            p, header=header, rows=rows, lines=lines, delimiter=sep, decimal_comma=decimal_comma
        )
        return tuple(header), len(rows), access
    cols = _read_npz(p)
    n = next(iter(cols.values())).shape[0]
    return tuple(cols), n, _Columns(p, arrays=cols)


def column_names(path: str | os.PathLike[str]) -> tuple[str, ...]:
    """The column names of a CSV or NPZ data file (validates the whole file)."""
    return _read_table(path)[0]


class _Columns:
    """Numeric access to named columns with row/column-naming errors."""

    def __init__(
        self,
        path: Path,
        *,
        header: list[str] | None = None,
        rows: list[list[str]] | None = None,
        lines: list[int] | None = None,
        arrays: dict[str, np.ndarray] | None = None,
        delimiter: str = ",",
        decimal_comma: bool = False,
    ) -> None:
        self.path = path
        self.delimiter = delimiter
        self.decimal_comma = decimal_comma
        self.header = header
        self.rows = rows
        self.lines = lines or []
        self.arrays = arrays

    def get(self, name: str) -> np.ndarray:
        if self.arrays is not None:
            a = self.arrays[name]
            if a.dtype.kind not in "fiu":
                raise ValueError(f"{self.path}: column {name!r} is not numeric (dtype {a.dtype})")
            out = a.astype(np.float64)
            bad = np.flatnonzero(~np.isfinite(out))
            if bad.size:
                raise ValueError(
                    f"{self.path}: column {name!r}, data row {int(bad[0])}: {out[bad[0]]} is not "
                    f"a finite number ({bad.size} such value(s) in the column)"
                )
            return out
        assert self.header is not None and self.rows is not None
        j = self.header.index(name)
        out = np.empty(len(self.rows), dtype=np.float64)
        for i, row in enumerate(self.rows):
            cell = row[j].strip()
            where = f"{self.path}: line {self.lines[i]} (data row {i}), column {name!r}"
            try:
                v = float(cell.replace(",", ".") if self.decimal_comma else cell)
            except ValueError:
                shown = cell if cell else "(empty)"
                hint = ""
                if self.delimiter != "," and "," in cell:
                    sep = "tab" if self.delimiter == "\t" else repr(self.delimiter)
                    hint = (
                        f" (the file is {sep}-delimited; for decimal commas pass "
                        "decimal_comma=True / --decimal-comma)"
                    )
                raise ValueError(f"{where}: {shown!r} is not a number{hint}") from None
            if not math.isfinite(v):
                raise ValueError(f"{where}: {cell!r} is not a finite number")
            out[i] = v
        return out


# --------------------------------------------------------------------------------- defaults
def _find(columns: Sequence[str], wanted: Sequence[str]) -> tuple[str, ...] | None:
    """The file's spelling of ``wanted`` (exact match first, then case-insensitive)."""
    if all(w in columns for w in wanted):
        return tuple(wanted)
    lower = {c.lower(): c for c in columns}
    if len(lower) == len(columns) and all(w.lower() in lower for w in wanted):
        return tuple(lower[w.lower()] for w in wanted)
    return None


def default_joint_columns(
    columns: Sequence[str],
    n_joints: int | None = None,
    joint_names: Sequence[str] | None = None,
) -> tuple[str, ...]:
    """The joint columns to use when none are named (see the module docstring).

    Raises:
        ValueError: none of the rules finds ``n_joints`` columns.
    """
    if joint_names:
        found = _find(columns, list(joint_names))
        if found is not None:
            return found
    groups: dict[str, list[tuple[int, str]]] = {}
    for c in columns:
        m = _NUMBERED.match(c)
        if m:
            groups.setdefault(m.group(1).lower(), []).append((int(m.group(2)), c))
    for prefix in ("q", "theta"):
        items = sorted(groups.get(prefix, []))
        nums = [k for k, _ in items]
        if items and nums == list(range(nums[0], nums[0] + len(nums))) and nums[0] in (0, 1):
            if n_joints is None or len(items) == n_joints:
                return tuple(c for _, c in items)
    joints = tuple(c for c in columns if _JOINTISH.search(c))
    if joints and (n_joints is None or len(joints) == n_joints):
        return joints
    want = f"{n_joints} " if n_joints is not None else ""
    names = f"the robot's joint names ({', '.join(joint_names)}), " if joint_names else ""
    raise ValueError(
        f"cannot tell which columns hold the {want}joint values: expected {names}columns "
        f"q1..qd or theta1..thetad, or columns named *joint / *joint<N>; the file has columns "
        f"{_show(columns)}; name them with --joint-columns / joint_columns="
    )


def default_target_columns(columns: Sequence[str], outputs: str = "position") -> tuple[str, ...]:
    """``x,y,z`` (else ``x1,y1,z1``) for positions; ``x,y,z,R00..R22`` for poses."""
    if outputs == "pose":
        found = _find(columns, POSE_COLUMNS)
        if found is not None:
            return found
        raise ValueError(
            f"cannot find the 12 pose target columns {', '.join(POSE_COLUMNS)}; the file has "
            f"columns {_show(columns)}; name them with --target-columns / target_columns="
        )
    if outputs != "position":
        raise ValueError(f"outputs must be 'position' or 'pose', got {outputs!r}")
    for cand in (POSITION_COLUMNS, ("x1", "y1", "z1")):
        found = _find(columns, cand)
        if found is not None:
            return found
    raise ValueError(
        f"cannot find the position target columns (x, y, z or x1, y1, z1); the file has "
        f"columns {_show(columns)}; name them with --target-columns / target_columns="
    )


def _show(columns: Sequence[str], k: int = 30) -> str:
    shown = ", ".join(columns[:k])
    return shown + (f", ... ({len(columns)} in all)" if len(columns) > k else "")


# --------------------------------------------------------------------------------- reading
def read_data(
    path: str | os.PathLike[str],
    *,
    joint_columns: str | Sequence[str] | None = None,
    target_columns: str | Sequence[str] | None = None,
    outputs: str | int = "position",
    n_joints: int | None = None,
    joint_names: Sequence[str] | None = None,
    decimal_comma: bool = False,
) -> DataTable:
    """Read joint values and targets from a CSV or NPZ data file.

    Args:
        path: ``*.csv`` or ``*.npz`` (see the module docstring for the layouts).
        joint_columns: the joint columns, in chain order (names or ``"a,b,c"``); default:
            see :func:`default_joint_columns`.
        target_columns: the target columns (default: see :func:`default_target_columns`).
        outputs: ``"position"`` (3 target columns), ``"pose"`` (12) or an int (that many,
            ``target_columns`` required unless it is 3 or 12).
        n_joints: the expected number of joint columns (e.g. the model's), checked.
        joint_names: the robot's joint names, the first default for ``joint_columns``.
        decimal_comma: the (``;``- or tab-delimited) CSV file writes decimal commas (``0,5``).

    Returns:
        A :class:`DataTable` with ``theta (m, d)`` and ``target (m, k)`` in float64 (the
        file's own units; the library's are rad / m) and the file line of each data row.

    Raises:
        FileNotFoundError: no such file.
        ValueError: unknown file type, malformed file, missing or repeated columns, a wrong
            number of joint or target columns, or a value that is not a finite number.
    """
    columns, n_rows, access = _read_table(path, decimal_comma)
    where = str(access.path)
    if isinstance(outputs, str):
        if outputs not in ("position", "pose"):
            raise ValueError(f"outputs must be 'position', 'pose' or an int, got {outputs!r}")
        k = 3 if outputs == "position" else 12
    elif isinstance(outputs, int) and not isinstance(outputs, bool) and outputs >= 1:
        k = outputs
    else:
        raise ValueError(f"outputs must be 'position', 'pose' or a positive int, got {outputs!r}")

    jcols = parse_columns(joint_columns)
    if jcols is None:
        jcols = default_joint_columns(columns, n_joints, joint_names)
    tcols = parse_columns(target_columns)
    if tcols is None:
        if k == 3:
            tcols = default_target_columns(columns, "position")
        elif k == 12:
            tcols = default_target_columns(columns, "pose")
        else:
            raise ValueError(f"{k} target columns: name them with --target-columns")
    for kind, names in (("joint", jcols), ("target", tcols)):
        missing = [c for c in names if c not in columns]
        if missing:
            raise ValueError(
                f"{where}: {kind} column(s) {missing} not found; the file has columns "
                f"{_show(columns)}"
            )
    both = sorted(set(jcols) & set(tcols))
    if both:
        raise ValueError(f"{where}: column(s) {both} are used both as joints and as targets")
    if n_joints is not None and len(jcols) != n_joints:
        raise ValueError(
            f"{where}: {len(jcols)} joint columns ({', '.join(jcols)}), but the model/robot has "
            f"{n_joints} joints"
        )
    if len(tcols) != k:
        what = {3: "a position model (x, y, z)", 12: "a full-pose model (x, y, z, R00..R22)"}
        raise ValueError(
            f"{where}: {len(tcols)} target columns ({', '.join(tcols)}), but "
            f"{what.get(k, f'{k} outputs')} needs {k}"
        )
    if n_rows == 0:
        raise ValueError(f"{where}: the file has a header but no data rows")
    theta = np.stack([access.get(c) for c in jcols], axis=1)
    target = np.stack([access.get(c) for c in tcols], axis=1)
    return DataTable(
        theta=torch.from_numpy(theta),
        target=torch.from_numpy(target),
        joint_columns=tuple(jcols),
        target_columns=tuple(tcols),
        path=where,
        lines=tuple(access.lines),
    )


def read_joints(
    path: str | os.PathLike[str],
    *,
    n_joints: int,
    joint_names: Sequence[str] | None = None,
    joint_columns: str | Sequence[str] | None = None,
) -> tuple[Tensor, tuple[str, ...]]:
    """Only the joint values ``(m, d)`` (float64) of a CSV or NPZ file, and the columns used
    (chosen as in :func:`read_data`; e.g. candidate configurations to plan measurements on).

    Raises:
        FileNotFoundError: no such file.
        ValueError: as :func:`read_data`, for the joint columns.
    """
    columns, n_rows, access = _read_table(path)
    where = str(access.path)
    jcols = parse_columns(joint_columns)
    if jcols is None:
        jcols = default_joint_columns(columns, n_joints, joint_names)
    missing = [c for c in jcols if c not in columns]
    if missing:
        raise ValueError(
            f"{where}: joint column(s) {missing} not found; the file has columns {_show(columns)}"
        )
    if len(jcols) != n_joints:
        raise ValueError(
            f"{where}: {len(jcols)} joint columns, but the robot has {n_joints} joints"
        )
    if n_rows == 0:
        raise ValueError(f"{where}: the file has a header but no data rows")
    theta = np.stack([access.get(c) for c in jcols], axis=1)
    return torch.from_numpy(theta), tuple(jcols)


# --------------------------------------------------------------------------------- writing
def write_data(
    path: str | os.PathLike[str],
    theta: Tensor,
    target: Tensor,
    *,
    joint_columns: str | Sequence[str] | None = None,
    target_columns: str | Sequence[str] | None = None,
) -> None:
    """Write ``theta (m, d)`` and ``target (m, k)`` as a CSV or NPZ data file.

    Values are written exactly (CSV: the shortest decimal that round-trips), so :func:`read_data` returns the
    same float64 numbers. Default names: ``q1..qd``; ``x, y, z`` (k = 3) or
    ``x, y, z, R00..R22`` (k = 12), else ``y1..yk``.

    Raises:
        ValueError: shapes, names or the file type do not fit, or NaN/inf values.
    """
    p = Path(os.fspath(path))
    suffix = _check_suffix(p)
    th = as_float_tensor(theta, "theta").detach().to(torch.float64).cpu()
    tg = as_float_tensor(target, "target").detach().to(torch.float64).cpu()
    if th.dim() != 2 or tg.dim() != 2 or th.shape[0] != tg.shape[0]:
        raise ValueError(
            f"theta and target must be (m, d) and (m, k), got {tuple(th.shape)} and "
            f"{tuple(tg.shape)}"
        )
    for name, t in (("theta", th), ("target", tg)):
        if not bool(torch.isfinite(t).all()):
            raise ValueError(f"{name}: contains NaN/inf values")
    d, k = th.shape[1], tg.shape[1]
    jcols = parse_columns(joint_columns) or tuple(f"q{i + 1}" for i in range(d))
    if target_columns is not None:
        tcols = parse_columns(target_columns)
        assert tcols is not None
    else:
        tcols = {3: POSITION_COLUMNS, 12: POSE_COLUMNS}.get(k, tuple(f"y{i + 1}" for i in range(k)))
    if len(jcols) != d or len(tcols) != k:
        raise ValueError(
            f"{len(jcols)} joint names for {d} joints / {len(tcols)} target names for {k} targets"
        )
    names = jcols + tcols
    if len(set(names)) != len(names):
        raise ValueError(f"repeated column names in {names}")
    data = torch.cat([th, tg], dim=1).numpy()
    if suffix == ".npz":
        # The archive numpy.savez writes, built directly: savez(**columns) would take a column
        # named "allow_pickle" (or "file") as its own argument.
        with zipfile.ZipFile(p, "w", compression=zipfile.ZIP_STORED, allowZip64=True) as zf:
            for i, n in enumerate(names):
                with zf.open(f"{n}.npy", "w", force_zip64=True) as member:
                    np.lib.format.write_array(member, data[:, i].copy(), allow_pickle=False)
        return
    with open(p, "w", newline="", encoding="utf-8") as fh:
        w = csv.writer(fh)
        w.writerow(names)
        for row in data:
            w.writerow([repr(float(v)) for v in row])
