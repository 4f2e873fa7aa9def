"""The :class:`Robot` record: a pytorch-kinematics serial chain plus joint types and limits."""

from __future__ import annotations

import copy
import dataclasses
from dataclasses import dataclass
from typing import Any

import torch
from torch import Tensor

from .._batch import (
    KBMapDtypeError,
    as_float_tensor,
    check_finite,
    check_last_dim,
    flatten,
    unflatten,
)
from ..pose import pose_to_features

__all__ = ["JointLimitWarning", "Robot", "URDFWarning"]


class URDFWarning(UserWarning):
    """Something in a URDF was accepted but may not mean what it says (e.g. a mimic joint)."""


class JointLimitWarning(URDFWarning):
    """A joint's sampling limits fell back to a default, or span more than a full turn."""


@dataclass(frozen=True, eq=False, repr=False)
class Robot:
    """A serial kinematic chain (built by :func:`kbmap_torch.robots.load_urdf`).

    Attributes:
        name: the URDF ``<robot name>``.
        chain: the ``pytorch_kinematics.SerialChain`` (in ``dtype``, on ``device``). The
            robot's own methods use a private copy made at construction, so changing this
            object in place (``robot.chain.to(dtype=...)``) does not change the robot: use
            :meth:`to` for a robot in another dtype or on another device.
        joint_names: ``(d,)`` movable joint names in chain order (the order of ``theta``).
        joint_types: ``(d,)`` each ``"revolute"``, ``"continuous"`` or ``"prismatic"``, read
            from the raw URDF (pytorch-kinematics reports continuous joints as revolute).
        lower: ``(d,)`` finite sampling limits (rad or m), see :func:`load_urdf` for the
            fallbacks.
        upper: ``(d,)`` finite sampling limits, ``upper > lower``.
        notes: human-readable notes on fallbacks and oddities met while loading.
        root_link: the chain's base link (poses are expressed in its frame).
        end_link: the end-effector link.

    Every method takes ``theta (..., d)`` with any number of leading batch dims (also a list
    or numpy array); it is cast to :attr:`dtype` and moved to :attr:`device`, where every
    output is. A wrong last dim, NaN/inf or an integer dtype raises ``ValueError``. On the
    ``meta`` device (shapes only) the outputs are empty tensors of the right shape and dtype.
    """

    name: str
    chain: Any
    joint_names: tuple[str, ...]
    joint_types: tuple[str, ...]
    lower: Tensor
    upper: Tensor
    notes: tuple[str, ...] = ()
    root_link: str = ""
    end_link: str = ""
    _fk_chain: Any = dataclasses.field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        d = len(self.joint_names)
        if len(self.joint_types) != d or self.lower.shape != (d,) or self.upper.shape != (d,):
            raise ValueError(
                "Robot: joint_names, joint_types, lower and upper must all have length d"
            )
        bad = set(self.joint_types) - {"revolute", "continuous", "prismatic"}
        if bad:
            raise ValueError(f"Robot: unsupported joint types {sorted(bad)}")
        if self.lower.dtype != self.upper.dtype or self.lower.device != self.upper.device:
            raise ValueError("Robot: lower and upper must share one dtype and device")
        # The methods run on a private copy in the robot's dtype/device: an in-place change of
        # the public chain (pk's ``chain.to`` mutates) cannot make them fail or lose precision.
        fk_chain = copy.deepcopy(self.chain).to(dtype=self.lower.dtype, device=self.lower.device)
        object.__setattr__(self, "_fk_chain", fk_chain)
        if self.lower.device.type == "meta":
            return  # shapes only: no values to check
        if not bool(torch.isfinite(self.lower).all() and torch.isfinite(self.upper).all()):
            raise ValueError("Robot: sampling limits must be finite")
        if not bool((self.upper > self.lower).all()):
            raise ValueError("Robot: need upper > lower for every joint")

    # ------------------------------------------------------------------ properties
    @property
    def n_joints(self) -> int:
        """``d``, the number of movable joints."""
        return len(self.joint_names)

    @property
    def dtype(self) -> torch.dtype:
        """Floating dtype of the chain, the limits and every output."""
        return self.lower.dtype

    @property
    def device(self) -> torch.device:
        """Device of the chain, the limits and every output."""
        return self.lower.device

    def to(
        self, dtype: torch.dtype | None = None, device: torch.device | str | None = None
    ) -> Robot:
        """A copy of this robot in ``dtype`` and/or on ``device`` (this one is not changed).

        Like ``Tensor.to`` but never in place (a :class:`Robot` is immutable). The copy is
        converted from this robot's chain: a float32 copy of a float64 robot rounds its
        origins once. ``device="meta"`` gives a shapes-only robot.
        """
        if dtype is None:
            dtype = self.dtype
        if not isinstance(dtype, torch.dtype) or not dtype.is_floating_point:
            raise ValueError(f"Robot.to: dtype must be a floating torch dtype, got {dtype!r}")
        dev = self.device if device is None else torch.device(device)
        chain = copy.deepcopy(self._fk_chain).to(dtype=dtype, device=dev)
        return dataclasses.replace(
            self,
            chain=chain,
            lower=self.lower.to(dtype=dtype, device=dev),
            upper=self.upper.to(dtype=dtype, device=dev),
        )

    @property
    def limits(self) -> tuple[Tensor, Tensor]:
        """``(lower, upper)``, each ``(d,)``."""
        return self.lower, self.upper

    @property
    def joint_codes(self) -> str:
        """The joint layout as a string, ``"R"`` for revolute/continuous, ``"P"`` for prismatic."""
        return "".join("P" if t == "prismatic" else "R" for t in self.joint_types)

    def __repr__(self) -> str:
        return (
            f"Robot(name={self.name!r}, n_joints={self.n_joints}, joints={self.joint_codes!r}, "
            f"root_link={self.root_link!r}, end_link={self.end_link!r}, dtype={self.dtype}"
            + (f", device={self.device}" if self.device.type != "cpu" else "")
            + ")"
        )

    # ------------------------------------------------------------------ kinematics
    def _prepare(self, theta: Any) -> tuple[Tensor, torch.Size]:
        if not isinstance(theta, Tensor):
            # Python/numpy numbers straight into the robot dtype: going through the default
            # dtype (float32) first would round the angles.
            try:
                theta = torch.as_tensor(theta, dtype=self.dtype)
            except (TypeError, ValueError, RuntimeError) as exc:
                raise KBMapDtypeError(
                    f"theta: expected a tensor or array of numbers, got {type(theta).__name__}"
                ) from exc
        t = as_float_tensor(theta, "theta")
        check_last_dim(t, self.n_joints, "theta")
        check_finite(t, "theta")
        return flatten(t.to(dtype=self.dtype, device=self.device))

    def fk(self, theta: Any) -> Tensor:
        """End-link pose in the root-link frame.

        Args:
            theta: ``(..., d)`` joint values (rad for revolute, m for prismatic joints).

        Returns:
            ``(..., 4, 4)`` homogeneous transforms.
        """
        flat, batch = self._prepare(theta)
        if flat.shape[0] == 0 or flat.device.type == "meta":
            return torch.empty(tuple(batch) + (4, 4), dtype=self.dtype, device=self.device)
        return unflatten(self._fk_chain.forward_kinematics(flat).get_matrix(), batch)

    def position(self, theta: Any) -> Tensor:
        """End-link position: ``theta (..., d) -> (..., 3)`` (metres)."""
        return self.fk(theta)[..., :3, 3]

    def pose_features(self, theta: Any) -> Tensor:
        """The 12 pose features ``[x, y, z, R00, R01, R02, R10, ..., R22]`` (rotation row-major).

        ``theta (..., d) -> (..., 12)``; the layout of :func:`kbmap_torch.pose.pose_to_features`.
        """
        return pose_to_features(self.fk(theta))

    def jacobian(self, theta: Any) -> Tensor:
        """Geometric Jacobian of the end link in the root frame (pytorch-kinematics).

        Args:
            theta: ``(..., d)`` joint values.

        Returns:
            ``(..., 6, d)``: rows ``[v; ω]`` (linear velocity of the end-link origin, then
            angular velocity), both in the root frame.
        """
        flat, batch = self._prepare(theta)
        if flat.shape[0] == 0 or flat.device.type == "meta":
            shape = tuple(batch) + (6, self.n_joints)
            return torch.empty(shape, dtype=self.dtype, device=self.device)
        return unflatten(self._fk_chain.jacobian(flat), batch)
