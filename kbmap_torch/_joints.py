"""Joint layouts: ``"RRP"`` or ``["revolute", "prismatic", ...]`` parsed into one canonical form.

A layout is a tuple of ``"revolute"`` / ``"prismatic"`` (``"continuous"`` counts as revolute),
one per joint in chain order; its code string (``"RRPRRR"``) names it in model files and
messages. Shared by the model classes, the model-file format and the CLI.
"""

from __future__ import annotations

from collections.abc import Sequence

__all__ = ["JointLayoutMixin", "parse_joint_types"]

_JOINT_ALIASES = {
    "r": "revolute",
    "revolute": "revolute",
    "continuous": "revolute",
    "p": "prismatic",
    "prismatic": "prismatic",
}


def parse_joint_types(joint_types: str | Sequence[str]) -> tuple[str, ...]:
    """``"RRP"`` or ``["revolute", "prismatic", ...]`` -> ``("revolute", "revolute", "prismatic")``.

    ``"continuous"`` is accepted as revolute. Raises ``ValueError`` on anything else.
    """
    if isinstance(joint_types, str):
        items: Sequence[str] = list(joint_types)
    elif isinstance(joint_types, Sequence):
        items = list(joint_types)
    else:
        raise TypeError(
            f"joint_types: expected a string like 'RRP' or a sequence, got {type(joint_types).__name__}"
        )
    if len(items) == 0:
        raise ValueError("joint_types: at least one joint is required")
    out = []
    for k, jt in enumerate(items):
        if not isinstance(jt, str) or jt.lower() not in _JOINT_ALIASES:
            raise ValueError(
                f"joint_types[{k}] = {jt!r}: unknown joint type; expected 'R'/'revolute'/'continuous' "
                "or 'P'/'prismatic'"
            )
        out.append(_JOINT_ALIASES[jt.lower()])
    return tuple(out)


class JointLayoutMixin:
    """``joint_codes`` and ``n_joints`` from a ``joint_types`` tuple (shared by the model classes)."""

    joint_types: tuple[str, ...]

    @property
    def joint_codes(self) -> str:
        """The joint layout as a string, e.g. ``"RRPRRR"``."""
        return "".join("R" if t == "revolute" else "P" for t in self.joint_types)

    @property
    def n_joints(self) -> int:
        """Number of joints ``d``."""
        return len(self.joint_types)
