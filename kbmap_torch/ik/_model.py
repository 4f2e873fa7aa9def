"""The model protocol the IK solvers run on, and :class:`ChainModel` (a pytorch-kinematics chain).

A solver needs only ``forward``, a Jacobian and two sizes; :class:`~kbmap_torch.KBMapLayer`
satisfies the protocol as it is, and :class:`ChainModel` gives a true chain the same interface
so that solutions on a learned model and on the real robot are computed by the same code.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any, Protocol, runtime_checkable

import numpy as np
import torch
from torch import Tensor

from .. import so3
from .._batch import as_float_tensor, check_finite, check_last_dim, flatten, unflatten
from ..pose import POSE_FEATURES

__all__ = ["ChainModel", "IKModel", "NumpyKinematics", "evaluate", "numpy_kinematics"]


@runtime_checkable
class IKModel(Protocol):
    """What an IK solver needs from a forward model (``KBMapLayer`` satisfies it).

    * ``forward(theta (B, d)) -> (B, out_features)``;
    * ``jacobian(theta (B, d)) -> (B, out_features, d)``, or better
      ``forward_and_jacobian(theta) -> ((B, out_features), (B, out_features, d))`` (used when
      present: one pass for both);
    * ``n_joints`` (``d``) and ``out_features``: 3 for a position model, 12 for a full-pose
      model in the layout ``[x, y, z, R00, R01, R02, R10, ..., R22]`` (row-major rotation).

    Optional attributes the solvers read when present: ``dtype`` and ``device`` (the working
    precision and device; default ``torch.get_default_dtype()`` on the CPU) and
    ``joint_types`` (``"revolute"``/``"continuous"``/``"prismatic"`` per joint, used to tell
    continuous joints, which wrap, from prismatic ones, which clamp).
    """

    @property
    def n_joints(self) -> int: ...

    @property
    def out_features(self) -> int: ...

    def forward(self, theta: Tensor) -> Tensor: ...

    def jacobian(self, theta: Tensor) -> Tensor: ...


@runtime_checkable
class NumpyKinematics(Protocol):
    """A snapshot of a model's forward kinematics for numpy loops: valid until the model's
    parameters change (call ``model.numpy_kinematics()`` again then). CPU, no autograd.

    The optional capability behind the IK's small-problem route: a model offers it by a
    method ``numpy_kinematics() -> NumpyKinematics | None`` (``None`` when not eligible: not on
    the CPU, a dtype it cannot serve). Outputs equal the model's ``forward_and_jacobian`` to
    rounding. ``KBMapLayer`` offers it (:class:`kbmap_torch._small_eval.BoundSmallEvaluator`).
    Optional: ``snapshot_key``, an array whose bits determine every output (its control net);
    with it a tracking step reuses the last step's evaluation while the bits are unchanged.

    Attributes:
        dtype: ``float32`` or ``float64``, the model's; ``q`` and the outputs live in it.
        n_joints: ``d``.
        out_features: ``out``, the layout of ``model.forward`` (3 position, 12 pose, ...).
    """

    dtype: np.dtype[Any]
    n_joints: int
    out_features: int

    def valid(self, q: np.ndarray) -> bool:
        """Whether ``q (B, d)`` lies in the model's domain (finite, prismatic range)."""
        ...

    def evaluate(self, q: np.ndarray, jacobian: bool) -> tuple[np.ndarray, np.ndarray | None]:
        """``q (B, d) -> (f (B, out), J (B, out, d) or None)``."""
        ...

    def evaluate_one(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``q (d,) -> (f (out,), Jᵀ (d, out))`` (one row, the fewest numpy calls)."""
        ...


def numpy_kinematics(model: Any) -> NumpyKinematics | None:
    """``model.numpy_kinematics()`` if the model offers the capability, else ``None``."""
    get = getattr(model, "numpy_kinematics", None)
    return get() if callable(get) else None


def evaluate(model: Any, theta: Tensor) -> tuple[Tensor, Tensor]:
    """``theta (B, d) -> (f (B, out), J (B, out, d))`` through ``forward_and_jacobian`` if any."""
    fj = getattr(model, "forward_and_jacobian", None)
    if fj is not None:
        f, jac = fj(theta)
        return f, jac
    return model.forward(theta), model.jacobian(theta)


class ChainModel:
    """A pytorch-kinematics ``SerialChain`` seen through the :class:`IKModel` protocol.

    Args:
        chain_or_robot: a ``pytorch_kinematics.SerialChain``, or anything with a ``.chain``
            attribute holding one (a :class:`kbmap_torch.robots.Robot`; its ``joint_types``,
            ``lower`` and ``upper`` are then used too).
        outputs: ``"position"`` (3 outputs, the end-link origin) or ``"pose"`` (12 outputs,
            ``[x, y, z, R00, ..., R22]``, rotation row-major).

    The chain is used in its own dtype (inputs are cast to it; the chain is never modified).
    Jacobians come from pk's geometric Jacobian ``[v; ω]`` (one FK pass gives both the pose and
    the Jacobian): ``dp/dθ = v`` and, since ``dR/dθ_k = [ω_k]× R``,
    ``d vec(R)/dθ_k = vec([ω_k]× R)`` (row-major ``vec``), zero for prismatic joints.

    Attributes:
        chain: the serial chain.
        joint_types: ``(d,)`` ``"revolute"``/``"continuous"``/``"prismatic"`` (pk reports
            continuous joints as revolute; a Robot's own types are kept).
        lower, upper: ``(d,)`` joint limits (a Robot's finite sampling limits, else the chain's,
            possibly infinite); so a ``ChainModel`` can be passed as ``joint_limits`` too.
    """

    def __init__(self, chain_or_robot: Any, outputs: str = "position") -> None:
        if outputs not in ("position", "pose"):
            raise ValueError(f"outputs must be 'position' or 'pose', got {outputs!r}")
        robot = chain_or_robot if hasattr(chain_or_robot, "chain") else None
        chain = chain_or_robot.chain if robot is not None else chain_or_robot
        if not (hasattr(chain, "jacobian") and hasattr(chain, "forward_kinematics")):
            raise TypeError(
                "ChainModel: expected a pytorch_kinematics SerialChain or a Robot with a .chain, "
                f"got {type(chain_or_robot).__name__}"
            )
        self.chain = chain
        self.outputs = outputs
        self._out = 3 if outputs == "position" else POSE_FEATURES
        joints = chain.get_joints(exclude_fixed=True)
        self._d = len(joints)
        types: Sequence[str]
        if robot is not None and hasattr(robot, "joint_types"):
            types = tuple(robot.joint_types)
        else:
            types = tuple(
                "prismatic" if j.joint_type == "prismatic" else "revolute" for j in joints
            )
        if len(types) != self._d:
            raise ValueError(f"ChainModel: {len(types)} joint types for a {self._d}-joint chain")
        self.joint_types: tuple[str, ...] = tuple(types)
        if robot is not None and hasattr(robot, "lower") and hasattr(robot, "upper"):
            lower, upper = robot.lower, robot.upper
        else:
            lower, upper = chain.low, chain.high
        self.lower: Tensor = torch.as_tensor(lower).to(self.dtype).clone()
        self.upper: Tensor = torch.as_tensor(upper).to(self.dtype).clone()

    # ------------------------------------------------------------------ protocol
    @property
    def n_joints(self) -> int:
        return self._d

    @property
    def out_features(self) -> int:
        return self._out

    @property
    def dtype(self) -> torch.dtype:
        return self.chain.dtype  # type: ignore[no-any-return]

    @property
    def device(self) -> torch.device:
        return torch.device(self.chain.device)

    def __repr__(self) -> str:
        return f"ChainModel(n_joints={self._d}, outputs={self.outputs!r}, dtype={self.dtype})"

    def _prepare(self, theta: Any) -> tuple[Tensor, torch.Size]:
        t = as_float_tensor(theta, "theta")
        check_last_dim(t, self._d, "theta")
        check_finite(t, "theta")
        return flatten(t.to(dtype=self.dtype, device=self.device))

    def _features(self, m: Tensor) -> Tensor:
        if self._out == 3:
            return m[:, :3, 3]
        return torch.cat([m[:, :3, 3], m[:, :3, :3].reshape(-1, 9)], dim=-1)

    def forward(self, theta: Tensor) -> Tensor:
        """``theta (..., d) -> (..., out_features)`` from pk forward kinematics (differentiable)."""
        flat, batch = self._prepare(theta)
        if flat.shape[0] == 0:
            return flat.new_zeros(tuple(batch) + (self._out,))
        m = self.chain.forward_kinematics(flat).get_matrix()
        return unflatten(self._features(m), batch)

    __call__ = forward

    def forward_and_jacobian(self, theta: Tensor) -> tuple[Tensor, Tensor]:
        """``theta (..., d) -> ((..., out), (..., out, d))`` from one FK pass (pk ``jacobian``)."""
        flat, batch = self._prepare(theta)
        if flat.shape[0] == 0:
            return (
                flat.new_zeros(tuple(batch) + (self._out,)),
                flat.new_zeros(tuple(batch) + (self._out, self._d)),
            )
        jac6, m = self.chain.jacobian(flat, ret_eef_pose=True)  # (B, 6, d), (B, 4, 4)
        f = self._features(m)
        if self._out == 3:
            jac = jac6[:, :3]
        else:
            rot = m[:, :3, :3]
            omega = jac6[:, 3:].transpose(1, 2)  # (B, d, 3)
            drot = so3.skew(omega) @ rot[:, None]  # (B, d, 3, 3): [ω_k]× R
            jac = torch.cat([jac6[:, :3], drot.reshape(-1, self._d, 9).transpose(1, 2)], dim=1)
        return unflatten(f, batch), unflatten(jac, batch)

    def jacobian(self, theta: Tensor) -> Tensor:
        """``theta (..., d) -> (..., out_features, d)``."""
        return self.forward_and_jacobian(theta)[1]
