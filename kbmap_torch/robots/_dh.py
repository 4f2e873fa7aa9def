"""Denavit-Hartenberg tables -> kinematics-only URDF text (:func:`dh_urdf`).

DH arms go through the same URDF -> pytorch-kinematics path as every other robot, so the
shipped arms and user tables share one FK implementation.

How a DH row becomes a URDF joint (``M_i`` is the joint motion: ``Rz(q)`` for a revolute,
``Tz(q)`` for a prismatic joint, identity for a fixed row):

* standard DH, ``A_i = Rz(θ_i + off_i) Tz(d_i) Tx(a_i) Rx(α_i)``. Because ``Rz`` and ``Tz``
  commute, ``A_i = M_i C_i`` with the constant ``C_i = Rz(off_i) Tz(d_i) Tx(a_i) Rx(α_i)``, so
  ``T = A_1 ⋯ A_N = M_1 C_1 M_2 C_2 ⋯ M_N C_N``: joint ``i`` gets origin ``C_{i-1}``
  (``C_0 = I``) and a fixed joint ``tool0_joint`` carries the remaining ``C_N``. ``link_i``
  is DH frame ``i-1`` moved by joint ``i``; ``tool0`` is DH frame ``N``.
* modified DH (Craig), ``A_i = Rx(α_{i-1}) Tx(a_{i-1}) Rz(θ_i + off_i) Tz(d_i)``; row ``i``
  of the table holds ``(a_{i-1}, d_i, α_{i-1}, off_i)`` as in Craig's tables. Here
  ``A_i = D_i M_i`` with ``D_i = Rx(α_{i-1}) Tx(a_{i-1}) Rz(off_i) Tz(d_i)``: joint ``i`` gets
  origin ``D_i``, ``link_i`` is DH frame ``i`` and ``tool0_joint`` is the identity. A final
  flange transform (Franka's ``d = 0.107``) is a trailing ``"fixed"`` row.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

from ._writer import URDFJoint, write_urdf

__all__ = ["dh_urdf"]

END_LINK = "tool0"
_CONVENTIONS = ("standard", "modified")
_TYPE_CODES = {
    "r": "revolute",
    "revolute": "revolute",
    "c": "continuous",
    "continuous": "continuous",
    "p": "prismatic",
    "prismatic": "prismatic",
    "f": "fixed",
    "fixed": "fixed",
}

Matrix3 = list[list[float]]


def _cs(angle: float) -> tuple[float, float]:
    """``(cos, sin)`` with trigonometric round-off at multiples of π/2 snapped to exact 0."""
    c, s = math.cos(angle), math.sin(angle)
    c = 0.0 if abs(c) < 1e-15 else c
    s = 0.0 if abs(s) < 1e-15 else s
    return c, s


def _matmul(a: Matrix3, b: Matrix3) -> Matrix3:
    return [[sum(a[i][k] * b[k][j] for k in range(3)) for j in range(3)] for i in range(3)]


def _rot_x(angle: float) -> Matrix3:
    c, s = _cs(angle)
    return [[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]]


def _rot_z(angle: float) -> Matrix3:
    c, s = _cs(angle)
    return [[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]


def _floats(values: Sequence[float] | None, n: int, name: str, default: float) -> list[float]:
    if values is None:
        return [default] * n
    out = [float(v) for v in values]
    if len(out) != n:
        raise ValueError(f"{name}: expected {n} values (one per DH row), got {len(out)}")
    bad = [k + 1 for k, v in enumerate(out) if not math.isfinite(v)]
    if bad:
        raise ValueError(f"{name}: non-finite value(s) in row(s) {bad}")
    return out


def _types(joint_types: str | Sequence[str] | None, n: int) -> list[str]:
    if joint_types is None:
        return ["revolute"] * n
    items = list(joint_types)
    if len(items) != n:
        raise ValueError(f"joint_types: expected {n} entries (one per DH row), got {len(items)}")
    out = []
    for k, t in enumerate(items):
        key = str(t).strip().lower()
        if key not in _TYPE_CODES:
            raise ValueError(
                f"joint_types[{k}]: unknown joint type {t!r}; expected revolute/continuous/"
                "prismatic/fixed (or R/C/P/F)"
            )
        out.append(_TYPE_CODES[key])
    return out


def _limits(
    values: Sequence[float | None] | None, types: list[str], name: str
) -> list[float | None]:
    """Per-row limits; ``values`` may have one entry per row or one per movable joint."""
    n = len(types)
    movable = [k for k, t in enumerate(types) if t != "fixed"]
    if values is None:
        return [None] * n
    vals = list(values)
    if len(vals) == n:
        rows = vals
    elif len(vals) == len(movable):
        rows = [None] * n
        for k, v in zip(movable, vals, strict=True):
            rows[k] = v
    else:
        raise ValueError(
            f"{name}: expected {n} values (one per DH row) or {len(movable)} (one per movable "
            f"joint), got {len(vals)}"
        )
    out: list[float | None] = []
    for k, v in enumerate(rows):
        if v is None:
            out.append(None)
            continue
        f = float(v)
        if not math.isfinite(f):
            raise ValueError(f"{name}[{k}]: limits must be finite, got {f}")
        out.append(f)
    return out


def _origins(
    convention: str, a_: list[float], d_: list[float], alpha_: list[float], off_: list[float]
) -> list[tuple[Matrix3, tuple[float, float, float]]]:
    """The constant transforms (rotation, translation) placed before each joint and before
    ``tool0`` (``N + 1`` of them)."""
    n = len(a_)
    origins: list[tuple[Matrix3, tuple[float, float, float]]] = []
    identity: tuple[Matrix3, tuple[float, float, float]] = (_rot_z(0.0), (0.0, 0.0, 0.0))
    if convention == "standard":
        prev = identity
        for k in range(n):
            origins.append(prev)
            c, s = _cs(off_[k])
            # C_k = Rz(off) Tz(d) Tx(a) Rx(alpha): rotation Rz(off) Rx(alpha), rpy (alpha, 0, off).
            prev = (_matmul(_rot_z(off_[k]), _rot_x(alpha_[k])), (a_[k] * c, a_[k] * s, d_[k]))
        origins.append(prev)
    else:
        for k in range(n):
            ca, sa = _cs(alpha_[k])
            # D_k = Rx(alpha) Tx(a) Rz(off) Tz(d): position Rx(alpha) (a, 0, d).
            rot = _matmul(_rot_x(alpha_[k]), _rot_z(off_[k]))
            origins.append((rot, (a_[k], -d_[k] * sa, d_[k] * ca)))
        origins.append(identity)

    return origins


def dh_urdf(
    a: Sequence[float],
    d: Sequence[float],
    alpha: Sequence[float],
    theta_offset: Sequence[float] | None = None,
    joint_types: str | Sequence[str] | None = None,
    convention: str = "standard",
    name: str = "dh_robot",
    lower: Sequence[float | None] | None = None,
    upper: Sequence[float | None] | None = None,
    *,
    comment: str | None = None,
) -> str:
    """A kinematics-only URDF for a Denavit-Hartenberg table (SI units: metres, radians).

    The URDF has links ``base_link``, ``link1`` … ``linkN`` and the end link ``tool0``; row
    ``i`` becomes joint ``joint{i}`` (parent ``link{i-1}`` or ``base_link``, child ``link{i}``)
    and the fixed joint ``tool0_joint`` connects ``linkN`` to ``tool0``. ``tool0`` is the DH
    end frame ``N`` in both conventions (see the module docstring for the construction). Joint
    origins are written with ``repr`` precision; pytorch-kinematics parses them in float32
    (~1e-8 m), which :func:`kbmap_torch.robots.load_urdf` undoes.

    Args:
        a: ``(N,)`` link lengths ``a_i`` (modified convention: ``a_{i-1}``), metres.
        d: ``(N,)`` link offsets ``d_i``, metres. For a prismatic row the joint variable is
            added to ``d_i``.
        alpha: ``(N,)`` link twists ``α_i`` (modified: ``α_{i-1}``), radians.
        theta_offset: ``(N,)`` constant angle offsets (default 0). For a revolute row the joint
            angle is ``θ_i = q_i + offset_i``; for prismatic and fixed rows ``θ_i = offset_i``.
        joint_types: one of ``"revolute"``, ``"continuous"``, ``"prismatic"``, ``"fixed"`` per
            row, or a string of codes such as ``"RRPRRR"`` (``R``/``C``/``P``/``F``). Default:
            all revolute. A ``"fixed"`` row is a constant transform (e.g. a flange).
        convention: ``"standard"`` (Denavit-Hartenberg / Paul / Corke) or ``"modified"``
            (Craig).
        name: the URDF ``<robot name>``.
        lower, upper: joint limits, one value per row or one per movable joint (``None`` for
            the default). Defaults: revolute ``[-π, π]``; continuous joints get no
            ``<limit>``; a prismatic joint needs both (``ValueError`` otherwise). Limits of
            fixed rows are ignored.
        comment: optional text written as an XML comment before ``<robot>`` (e.g. the source
            of the parameters); must not contain ``--``.

    Returns:
        The URDF document as a string (no XML declaration).

    Raises:
        ValueError: on mismatched lengths, non-finite values, an unknown joint type or
            convention, missing prismatic limits, ``lower >= upper``, or no movable joint.
    """
    if convention not in _CONVENTIONS:
        raise ValueError(f"convention must be one of {_CONVENTIONS}, got {convention!r}")
    n = len(a)
    if n == 0:
        raise ValueError("dh_urdf: the DH table is empty")
    a_ = _floats(a, n, "a", 0.0)
    d_ = _floats(d, n, "d", 0.0)
    alpha_ = _floats(alpha, n, "alpha", 0.0)
    off_ = _floats(theta_offset, n, "theta_offset", 0.0)
    types = _types(joint_types, n)
    if all(t == "fixed" for t in types):
        raise ValueError("dh_urdf: the DH table has no movable joint (all rows are fixed)")
    lo_ = _limits(lower, types, "lower")
    hi_ = _limits(upper, types, "upper")
    origins = _origins(convention, a_, d_, alpha_, off_)
    joints = []
    for k in range(n):
        jt = types[k]
        lo, hi = lo_[k], hi_[k]
        if jt == "revolute":
            lo = -math.pi if lo is None else lo
            hi = math.pi if hi is None else hi
        elif jt == "prismatic" and (lo is None or hi is None):
            raise ValueError(f"joint{k + 1} is prismatic and needs finite lower and upper limits")
        if jt in ("revolute", "prismatic") and not lo < hi:  # type: ignore[operator]
            raise ValueError(f"joint{k + 1}: need lower < upper, got ({lo}, {hi})")
        joints.append(
            URDFJoint(
                f"joint{k + 1}", jt, "base_link" if k == 0 else f"link{k}", f"link{k + 1}",
                origins[k][0], origins[k][1],
                lower=lo if jt in ("revolute", "prismatic") else None,
                upper=hi if jt in ("revolute", "prismatic") else None,
            )
        )  # fmt: skip
    joints.append(URDFJoint(f"{END_LINK}_joint", "fixed", f"link{n}", END_LINK, *origins[n]))
    return write_urdf(name, joints, comment=comment)
