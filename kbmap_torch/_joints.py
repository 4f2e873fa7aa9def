"""Joint layouts: ``"RRP"`` or ``["revolute", "prismatic", ...]`` parsed into one canonical form.

A layout is a tuple of ``"revolute"`` / ``"prismatic"`` (``"continuous"`` counts as revolute),
one per joint in chain order; its code string (``"RRPRRR"``) names it in model files and
messages. Shared by the model classes, the model-file format and the CLI.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import torch

__all__ = [
    "HALF_DTYPES",
    "JointLayoutMixin",
    "check_layout_state",
    "check_module_dtype",
    "parse_joint_types",
]

HALF_DTYPES = (torch.float16, torch.bfloat16)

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
    """``joint_codes`` and ``n_joints`` from a ``joint_types`` tuple, and the layout carried in
    the state dict as ``_extra_state`` (shared by the model classes, which define ``get_config``).
    """

    joint_types: tuple[str, ...]

    def get_config(self) -> dict[str, Any]:  # pragma: no cover - defined by the model classes
        raise NotImplementedError

    def get_extra_state(self) -> dict[str, Any]:
        """The layout (:meth:`get_config`), stored in the state dict as ``_extra_state``."""
        return self.get_config()

    def set_extra_state(self, state: Any) -> None:
        """Refuse (``ValueError``) a state dict written by a module of another layout."""
        check_layout_state(self.get_config(), state, type(self).__name__)

    @property
    def joint_codes(self) -> str:
        """The joint layout as a string, e.g. ``"RRPRRR"``."""
        return "".join("R" if t == "revolute" else "P" for t in self.joint_types)

    @property
    def n_joints(self) -> int:
        """Number of joints ``d``."""
        return len(self.joint_types)


def check_module_dtype(dtype: torch.dtype, who: str) -> None:
    """Refuse non-floating and half-precision module dtypes with a message saying why."""
    if not isinstance(dtype, torch.dtype) or not dtype.is_floating_point:
        raise ValueError(f"{who}: dtype must be a floating dtype, got {dtype}")
    if dtype in HALF_DTYPES:
        raise ValueError(
            f"{who}: dtype {str(dtype).replace('torch.', '')} is not supported: the basis, the "
            "pose projection and the IK's linear algebra need float32 or float64 (a float16 "
            "net also rounds control points to ~1e-3 relative); use float32"
        )


def check_layout_state(mine: Mapping[str, Any], state: Any, who: str) -> None:
    """``ValueError`` naming the differing keys unless ``state`` (a state dict's extra state,
    see ``get_extra_state``) describes the layout ``mine`` (both from ``get_config()``)."""
    if not isinstance(state, Mapping):
        raise ValueError(f"{who}.load_state_dict: the layout (_extra_state) must be a dict")
    diff = [
        f"{k}: file {state.get(k)!r}, this module {mine.get(k)!r}"
        for k in sorted(set(mine) | set(state))
        if _as_lists(state.get(k)) != _as_lists(mine.get(k))
    ]
    if diff:
        raise ValueError(
            f"{who}.load_state_dict: the state was saved from a module of another layout ("
            + "; ".join(diff)
            + "); build the module with that layout to load it"
        )


def _as_lists(x: Any) -> Any:
    """Tuples as lists, so a layout read back from a file compares equal to get_config()."""
    if isinstance(x, (list, tuple)):
        return [_as_lists(v) for v in x]
    return x
