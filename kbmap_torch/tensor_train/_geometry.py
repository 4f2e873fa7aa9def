r"""Rigid chain geometry as tensor-train cores.

A serial chain is ``T(θ) = O_1 J_1(θ_1) ⋯ O_d J_d(θ_d) · T_end`` (joint origins ``O_k``, 4x4;
``J_k`` a rotation about or a translation along the joint axis). Each ``O_k J_k`` is affine in
the joint's features (``[1, cos θ, sin θ]`` or ``[1, s]``), so it is a core ``(n_k, 4, 4)``
(:func:`_joint_cores`); :class:`ChainGeometry` holds the origins and axes read from a
pytorch-kinematics chain (:func:`chain_geometry`) and turns them into cores, differentiably in
the origins. Cost: ``O(d)`` 4x4 products.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import torch
from torch import Tensor

from ..so3 import skew

__all__ = ["ChainGeometry", "chain_geometry"]

F64 = torch.float64


def _joint_cores(axis: Tensor, joint_type: str, center: float, half: float) -> Tensor:
    """The joint motion as cores over its features: ``(3, 4, 4)`` revolute, ``(2, 4, 4)`` prismatic.

    Revolute: ``Rot = a aᵀ + cos θ (I - a aᵀ) + sin θ K``, which for a unit axis is Rodrigues'
    ``I + sin θ K + (1 - cos θ) K²`` (``K² = a aᵀ - I``). This is also pytorch-kinematics' own
    formula, so a chain whose stored axis was normalised in float32 (``|a| - 1 ~ 1e-8``) is
    reproduced to round-off. Prismatic: ``Trans(a u) = I + u E`` with ``u = center + half · s``.
    The axis is used as stored (not re-normalised) for the same reason.
    """
    a = axis.to(F64).cpu()
    if joint_type == "revolute":
        aat = torch.outer(a, a)
        out = torch.zeros(3, 4, 4, dtype=F64)
        out[0, :3, :3] = aat
        out[0, 3, 3] = 1.0
        out[1, :3, :3] = torch.eye(3, dtype=F64) - aat
        out[2, :3, :3] = skew(a)
        return out
    e = torch.zeros(4, 4, dtype=F64)
    e[:3, 3] = a
    out = torch.zeros(2, 4, 4, dtype=F64)
    out[0] = torch.eye(4, dtype=F64) + center * e
    out[1] = half * e
    return out


def _random_rotation(gen: torch.Generator | None) -> Tensor:
    """A uniformly distributed rotation (normalised Gaussian quaternion)."""
    qv = torch.randn(4, generator=gen, dtype=F64)
    w, x, y, z = (qv / qv.norm()).tolist()
    return torch.tensor(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ],
        dtype=F64,
    )


def _chain_and_types(robot: Any) -> tuple[Any, tuple[str, ...], Tensor, Tensor]:
    """Accept a :class:`kbmap_torch.robots.Robot` or a pytorch-kinematics ``SerialChain``."""
    chain = getattr(robot, "chain", robot)
    frames = getattr(chain, "_serial_frames", None)
    if frames is None:
        raise ValueError(
            "from_robot: expected a kbmap_torch.robots.Robot or a pytorch_kinematics.SerialChain, "
            f"got {type(robot).__name__}"
        )
    if hasattr(robot, "joint_types"):
        types = tuple(robot.joint_types)
    else:
        types = tuple(f.joint.joint_type for f in frames if f.joint.joint_type != "fixed")
    lower = getattr(robot, "lower", None)
    upper = getattr(robot, "upper", None)
    if lower is None or upper is None:
        lo, hi = chain.get_joint_limits()
        lower, upper = torch.tensor(lo, dtype=F64), torch.tensor(hi, dtype=F64)
    if len(types) != chain.n_joints:
        raise ValueError(
            f"from_robot: {len(types)} joint types for a chain of {chain.n_joints} joints"
        )
    return chain, types, lower.to(F64).cpu(), upper.to(F64).cpu()


@dataclass(frozen=True)
class ChainGeometry:
    """A serial chain as joint origins and axes: ``T(θ) = O_1 J_1(θ_1) ⋯ O_d J_d(θ_d) · T_end``.

    ``J_k`` is ``Rot(axes[k], θ_k)`` or ``Trans(axes[k] · u_k)``. This is the rigid-body
    parametrisation behind :meth:`TensorTrainKBMap.from_robot` (core ``k`` is ``O_k · J_k`` over
    the joint's features), kept explicit so that a geometric calibration can perturb the
    origins (:meth:`cores` is differentiable in ``origins`` and ``prismatic_scale``) and still
    produce an exact TT model (:meth:`TensorTrainKBMap.from_geometry`).

    Attributes:
        joint_types: ``"revolute"`` / ``"prismatic"`` per joint.
        origins: ``(d, 4, 4)`` float64 joint origins ``O_k`` (fixed transforms since the
            previous joint, accumulated).
        axes: ``(d, 3)`` float64 joint axes in the joint frame (as stored by the chain).
        end: ``(4, 4)`` float64 transform after the last joint.
        prismatic_limits: ``(low, high)`` per prismatic joint (the feature's [-1, 1] range).
    """

    joint_types: tuple[str, ...]
    origins: Tensor
    axes: Tensor
    end: Tensor
    prismatic_limits: tuple[tuple[float, float], ...]

    @property
    def n_joints(self) -> int:
        return len(self.joint_types)

    def cores(
        self,
        origins: Tensor | None = None,
        prismatic_scale: Tensor | None = None,
        rank: int = 4,
    ) -> list[Tensor]:
        """Cores ``G_k = O_k · J_k`` (``(n_k, rank, rank)``; differentiable in the arguments).

        Args:
            origins: ``(d, 4, 4)`` replacement origins (default: :attr:`origins`).
            prismatic_scale: ``(d_p,)`` relative scale errors ``s``: prismatic joint ``k``
                moves by ``(1 + s) u`` (a transmission/encoder scale error).
            rank: ≥ 4; extra bond dimensions are zero.
        """
        if rank < 4:
            raise ValueError(f"cores: rank must be >= 4 (a rigid transform is 4x4), got {rank}")
        orig = self.origins if origins is None else origins
        if tuple(orig.shape) != (self.n_joints, 4, 4):
            raise ValueError(
                f"origins: expected shape ({self.n_joints}, 4, 4), got {tuple(orig.shape)}"
            )
        n_pri = sum(t == "prismatic" for t in self.joint_types)
        if prismatic_scale is not None and tuple(prismatic_scale.shape) != (n_pri,):
            raise ValueError(
                f"prismatic_scale: expected shape ({n_pri},), got {tuple(prismatic_scale.shape)}"
            )
        out: list[Tensor] = []
        j_pri = 0
        for k, kind in enumerate(self.joint_types):
            if kind == "prismatic":
                lo, hi = self.prismatic_limits[j_pri]
                jc = _joint_cores(self.axes[k], kind, (lo + hi) / 2, (hi - lo) / 2).to(orig)
                if prismatic_scale is not None:
                    # (1 + s) u: scales the translation part I + u E -> I + (1 + s) u E
                    eye = torch.eye(4, dtype=orig.dtype, device=orig.device)
                    jc = torch.stack(
                        [
                            eye + (1 + prismatic_scale[j_pri]) * (jc[0] - eye),
                            (1 + prismatic_scale[j_pri]) * jc[1],
                        ]
                    )
                j_pri += 1
            else:
                jc = _joint_cores(self.axes[k], kind, 0.0, 1.0).to(orig)
            g = torch.einsum("ab,jbc->jac", orig[k], jc)
            if rank > 4:
                g = torch.nn.functional.pad(g, (0, rank - 4, 0, rank - 4))
            out.append(g)
        return out


def chain_geometry(robot: Any) -> ChainGeometry:
    """The :class:`ChainGeometry` of a :class:`kbmap_torch.robots.Robot` or pk ``SerialChain``.

    The one chain walk (:meth:`TensorTrainKBMap.from_robot` builds on it): fixed transforms
    accumulate into the next joint's origin, the transform after the last joint is
    :attr:`ChainGeometry.end`.
    """
    chain, types, lower, upper = _chain_and_types(robot)
    statics = chain._static_offsets.to(F64)
    codes = tuple("prismatic" if t == "prismatic" else "revolute" for t in types)
    plims = []
    for k, t in enumerate(codes):
        if t == "prismatic":
            lo, hi = float(lower[k]), float(upper[k])
            ok = math.isfinite(lo) and math.isfinite(hi) and hi > lo
            plims.append((lo, hi) if ok else (0.0, 1.0))
    acc = torch.eye(4, dtype=F64)
    origins: list[Tensor] = []
    axes: list[Tensor] = []
    for f in chain._serial_frames:
        acc = acc @ statics[chain.frame_to_idx[f.name]]
        if f.joint.joint_type == "fixed":
            continue
        origins.append(acc)
        axes.append(f.joint.axis.to(F64).cpu())
        acc = torch.eye(4, dtype=F64)
    if len(origins) != len(codes):
        raise ValueError(
            f"chain_geometry: found {len(origins)} movable joints, joint_types has {len(codes)}"
        )
    return ChainGeometry(codes, torch.stack(origins), torch.stack(axes), acc, tuple(plims))
