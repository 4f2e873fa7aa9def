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

__all__ = ["URDFJoint", "write_urdf"]

JOINT_TYPES = ("revolute", "continuous", "prismatic", "fixed")


def _fmt(x: float) -> str:
    """``repr``-level (round-trip) precision; ``-0.0`` is written as ``0.0``."""
    return repr(float(x) + 0.0)


def rpy(r: Sequence[Sequence[float]]) -> tuple[float, float, float]:
    """URDF roll-pitch-yaw of ``r = Rz(yaw) Ry(pitch) Rx(roll)``, robust at gimbal lock."""
    cp = math.hypot(r[0][0], r[1][0])
    pitch = math.atan2(-r[2][0], cp)
    if cp > 1e-12:
        return math.atan2(r[2][1], r[2][2]), pitch, math.atan2(r[1][0], r[0][0])
    # cos(pitch) = 0: only roll -/+ yaw is defined; put it all into roll (yaw = 0).
    if r[2][0] < 0.0:  # pitch = +pi/2: r[0][1] = sin(roll - yaw), r[1][1] = cos(roll - yaw)
        return math.atan2(r[0][1], r[1][1]), math.pi / 2, 0.0
    return math.atan2(-r[0][1], r[1][1]), -math.pi / 2, 0.0  # pitch = -pi/2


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
    ang = " ".join(_fmt(v) for v in rpy(j.rotation))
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
        # effort/velocity are required by the URDF schema; they play no role in kinematics.
        out.append(
            f'    <limit lower="{_fmt(j.lower)}" upper="{_fmt(j.upper)}" effort="0" velocity="0"/>'
        )
    out.append("  </joint>")
    return out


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
