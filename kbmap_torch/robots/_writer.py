"""Writing a serial chain as a kinematics-only URDF: one implementation for every producer
(:func:`~kbmap_torch.robots.dh_urdf`, the calibration export).

Each :class:`URDFJoint` is a constant origin (rotation, translation) from its parent link,
then the joint's motion about (revolute, continuous) or along (prismatic) its axis; values are
written with ``repr`` (round-trip) precision, rotations as URDF roll-pitch-yaw.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

__all__ = ["URDFJoint", "rpy_from_matrix", "write_urdf"]

JOINT_TYPES = ("revolute", "continuous", "prismatic", "fixed")


def _fmt(x: float) -> str:
    """``repr``-level (round-trip) precision; ``-0.0`` is written as ``0.0``."""
    return repr(float(x) + 0.0)


def _mul(a: Sequence[Sequence[float]], b: Sequence[Sequence[float]]) -> list[list[float]]:
    return [[sum(a[i][k] * b[k][j] for k in range(3)) for j in range(3)] for i in range(3)]


def rpy_from_matrix(r: Any) -> tuple[float, float, float]:
    """URDF ``(roll, pitch, yaw)`` of a rotation ``r`` (``3 x 3``: nested sequences or a
    tensor), ``r = Rz(yaw) Ry(pitch) Rx(roll)``.

    ``pitch = atan2(-r20, hypot(r00, r10))`` (accurate everywhere), ``yaw = atan2(r10, r00)``,
    then ``roll`` from ``Ry(pitch)ᵀ Rz(yaw)ᵀ r`` (a rotation about x up to round-off): near
    ``pitch = ±π/2`` yaw is poorly determined, but roll then absorbs its error, so the three
    angles rebuild ``r`` to round-off; at ``pitch = ±π/2`` exactly, yaw is 0.
    """
    m = [[float(v) for v in row] for row in r]  # a tensor row iterates as 0-d tensors
    cp = math.hypot(m[0][0], m[1][0])
    pitch = math.atan2(-m[2][0], cp)
    yaw = math.atan2(m[1][0], m[0][0]) if cp > 0.0 else 0.0
    cy, sy, cq, sq = math.cos(yaw), math.sin(yaw), math.cos(pitch), math.sin(pitch)
    rz_t = [[cy, sy, 0.0], [-sy, cy, 0.0], [0.0, 0.0, 1.0]]
    ry_t = [[cq, 0.0, -sq], [0.0, 1.0, 0.0], [sq, 0.0, cq]]
    rest = _mul(ry_t, _mul(rz_t, m))
    roll = math.atan2(rest[2][1] - rest[1][2], rest[1][1] + rest[2][2])
    return roll, pitch, yaw


@dataclass(frozen=True)
class URDFJoint:
    """One joint of a chain URDF.

    Attributes:
        name: the joint's name; type: ``"revolute"``, ``"continuous"``, ``"prismatic"`` or
            ``"fixed"``.
        parent, child: link names (links are declared in order of first appearance).
        rotation: ``3 x 3`` rotation of the joint origin in the parent link's frame.
        xyz: ``(3,)`` translation of the joint origin (metres).
        axis: ``(3,)`` joint axis in the joint frame (ignored for fixed joints).
        lower, upper: limits (rad or m); required for revolute and prismatic joints.
        effort, velocity: the URDF ``<limit>``'s effort and velocity (required by the
            schema, no role in kinematics); a continuous joint with them gets a ``<limit>``
            without a range.
    """

    name: str
    type: str
    parent: str
    child: str
    rotation: Sequence[Sequence[float]]
    xyz: Sequence[float]
    axis: Sequence[float] = (0.0, 0.0, 1.0)
    lower: float | None = None
    upper: float | None = None
    effort: float = 0.0
    velocity: float = 0.0


def _check_name(text: str, what: str) -> None:
    for ch in "<>&\"'":
        if ch in text:
            raise ValueError(f"{what} must not contain {ch!r}, got {text!r}")


def _joint_lines(j: URDFJoint) -> list[str]:
    if j.type not in JOINT_TYPES:
        raise ValueError(f"joint {j.name!r}: type must be one of {JOINT_TYPES}, got {j.type!r}")
    for what, v in (("name", j.name), ("parent", j.parent), ("child", j.child)):
        _check_name(v, f"joint {what}")
    vals = [float(v) for row in j.rotation for v in row] + [float(v) for v in j.xyz]
    if len(vals) != 12 or not all(math.isfinite(v) for v in vals):
        raise ValueError(f"joint {j.name!r}: origin needs a finite 3 x 3 rotation and (3,) xyz")
    xyz = " ".join(_fmt(v) for v in j.xyz)
    ang = " ".join(_fmt(v) for v in rpy_from_matrix(j.rotation))
    out = [
        f'  <joint name="{j.name}" type="{j.type}">',
        f'    <parent link="{j.parent}"/>',
        f'    <child link="{j.child}"/>',
        f'    <origin xyz="{xyz}" rpy="{ang}"/>',
    ]
    if j.type != "fixed":
        ax = (str(int(v)) if float(v).is_integer() else _fmt(v) for v in j.axis)  # "0 0 1"
        out.append(f'    <axis xyz="{" ".join(ax)}"/>')
    if j.type in ("revolute", "prismatic"):
        if j.lower is None or j.upper is None:
            raise ValueError(
                f"joint {j.name!r} is {j.type} and needs finite lower and upper limits"
            )
        if not j.lower < j.upper:
            raise ValueError(f"joint {j.name!r}: need lower < upper, got ({j.lower}, {j.upper})")
        rng = f'lower="{_fmt(j.lower)}" upper="{_fmt(j.upper)}"'
        out.append(f"    <limit {rng} {_effort_velocity(j)}/>")
    elif j.type == "continuous" and (j.effort or j.velocity):
        out.append(f"    <limit {_effort_velocity(j)}/>")
    out.append("  </joint>")
    return out


def _effort_velocity(j: URDFJoint) -> str:
    num = (str(int(v)) if float(v).is_integer() else _fmt(v) for v in (j.effort, j.velocity))
    return 'effort="{}" velocity="{}"'.format(*num)


def write_urdf(name: str, joints: Sequence[URDFJoint], *, comment: str | None = None) -> str:
    """The URDF document (no XML declaration) of the links and ``joints`` of one robot.

    Args:
        name: the ``<robot name>``.
        joints: the joints (a tree; for a chain, each joint's parent is the previous child).
        comment: optional text written as an XML comment before ``<robot>``; must not contain
            ``--``.

    Raises:
        ValueError: a name with XML special characters, an unknown joint type, a non-finite
            origin, missing or crossed limits, or a comment with ``--``.
    """
    _check_name(name, "name")
    if comment is not None and "--" in comment:
        raise ValueError("comment must not contain '--' (not allowed inside an XML comment)")
    lines: list[str] = []
    if comment is not None:
        lines.append("<!--")
        lines.extend(("  " + ln).rstrip() for ln in comment.strip("\n").splitlines())
        lines.append("-->")
    lines.append(f'<robot name="{name}">')
    links = list(dict.fromkeys(n for j in joints for n in (j.parent, j.child)))
    lines.extend(f'  <link name="{link}"/>' for link in links)
    for j in joints:
        lines.extend(_joint_lines(j))
    lines.append("</robot>")
    return "\n".join(lines) + "\n"
