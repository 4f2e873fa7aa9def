r"""Joint compliance under gravity: ``θ' = θ + c ⊙ τ(θ)``, the lever of a load at the hand.

A real joint under load twists a little (gear and bearing compliance, backlash settling on one
side). For a lumped load at the hand (a tool point ``p(θ)``, nominal kinematics) the gravity
torque about joint ``k`` per unit weight is the lever

    τ_k(θ) = a_k · ((p(θ) - o_k) × g)          (metres)

with ``a_k`` the joint's world axis through ``o_k`` and ``g = (0, 0, -1)`` the unit gravity
direction of the robot's base frame (the URDF convention: base ``z`` up). The calibrated
model is evaluated at the deflected joints ``θ + c ⊙ τ(θ)``: one compliance ``c_k`` (rad per
metre of lever) per joint, a linear least-squares-like unknown fitted with the geometry
(:mod:`kbmap_torch.calibration.geometric`). Prismatic joints get ``τ = 0`` (a vertical
prismatic load never changes sign, so its deflection is a constant offset).

The same load bends each joint's bearing: the moment's part perpendicular to the axis,
``M⊥_k(θ)`` (:meth:`GravityLever.tilt_moments`, in the joint's frame after its motion), tilts
the distal chain by the small rotation ``exp(e_k M⊥_k)``: one isotropic tilt compliance
``e_k`` (rad per metre of moment) per revolute joint, fitted with the geometry (the
``"geometric + compliance + tilt"`` candidate; :class:`~.geometric.CompliantChain`).

:class:`GravityLever` computes ``τ (m, d)`` (differentiable in ``θ``: ``d`` small matrix
products per sample); :class:`CompliantModel` puts the deflection in front of any forward model
and gives the IK solvers its Jacobian ``J_f(θ') (I + diag(c) ∂τ/∂θ)``.
"""

from __future__ import annotations

from typing import Any

import torch
from torch import Tensor, nn

from ..tensor_train import ChainGeometry

__all__ = ["CompliantModel", "GravityLever"]

F64 = torch.float64


def _features(geometry: ChainGeometry, th: Tensor) -> list[Tensor]:
    """``[1, cos θ, sin θ]`` / ``[1, s]`` rows per joint (differentiable; ``th (m, d)``)."""
    out: list[Tensor] = []
    j = 0
    one = torch.ones_like(th[:, 0])
    for k, kind in enumerate(geometry.joint_types):
        if kind == "prismatic":
            lo, hi = geometry.prismatic_limits[j]
            j += 1
            out.append(torch.stack([one, (th[:, k] - (lo + hi) / 2) / ((hi - lo) / 2)], 1))
        else:
            out.append(torch.stack([one, th[:, k].cos(), th[:, k].sin()], 1))
    return out


class GravityLever(nn.Module):
    """Gravity levers ``τ (m, d)`` of a load at ``point`` (end frame) on the nominal chain.

    Args:
        geometry: the nominal chain (:func:`~kbmap_torch.tensor_train.chain_geometry`).
        point: ``(3,)`` the load point in the end frame (e.g. the tool or marker centroid).

    Call: ``theta (m, d) -> (m, d)`` metres (0 for prismatic joints), float64.
    """

    origins: Tensor
    axes: Tensor
    end: Tensor
    point: Tensor

    def __init__(self, geometry: ChainGeometry, point: Tensor) -> None:
        super().__init__()
        self.joint_types = tuple(geometry.joint_types)
        self.prismatic_limits = tuple(tuple(map(float, p)) for p in geometry.prismatic_limits)
        self.register_buffer("origins", geometry.origins.detach().to(F64).cpu().clone())
        self.register_buffer("axes", geometry.axes.detach().to(F64).cpu().clone())
        self.register_buffer("end", geometry.end.detach().to(F64).cpu().clone())
        self.register_buffer("point", point.detach().to(F64).cpu().reshape(3).clone())

    @property
    def geometry(self) -> ChainGeometry:
        return ChainGeometry(
            self.joint_types,
            self.origins,
            self.axes,
            self.end,
            self.prismatic_limits,  # type: ignore[arg-type]
        )

    def _loads(self, theta: Tensor) -> tuple[list[Tensor], list[Tensor], Tensor]:
        """Nominal joint frames before / after each joint's motion ``[(m, 4, 4)] * d`` and the
        load point ``p (m, 3)`` in the base frame."""
        g = self.geometry
        th = theta.to(self.origins.dtype)
        m = th.shape[0]
        cores = g.cores()
        phis = _features(g, th)
        t = torch.eye(4, dtype=th.dtype, device=th.device).expand(m, 4, 4)
        before: list[Tensor] = []
        after: list[Tensor] = []
        for k in range(g.n_joints):
            before.append(t @ g.origins[k])  # joint frame before its motion
            t = t @ torch.einsum("bj,jac->bac", phis[k], cores[k])
            after.append(t)
        te = t @ g.end
        return before, after, te[:, :3, :3] @ self.point + te[:, :3, 3]

    def forward(self, theta: Tensor) -> Tensor:
        g = self.geometry
        th = theta.to(self.origins.dtype)
        frames, _, p = self._loads(th)
        m = th.shape[0]
        grav = torch.tensor([0.0, 0.0, -1.0], dtype=th.dtype, device=th.device).expand(m, 3)
        cols = []
        for k, kind in enumerate(g.joint_types):
            if kind == "prismatic":
                cols.append(torch.zeros_like(th[:, 0]))
                continue
            fr = frames[k]
            axis = fr[:, :3, :3] @ g.axes[k]
            lever = torch.linalg.cross(p - fr[:, :3, 3], grav)
            cols.append((axis * lever).sum(-1))
        return torch.stack(cols, dim=1)

    def tilt_moments(self, theta: Tensor) -> Tensor:
        """``theta (m, d) -> (m, d, 3)``: the bending part of each joint's gravity moment.

        ``M_k = (p(θ) - o_k) × g`` (metres, per unit weight at the load point) in joint
        ``k``'s frame after its motion, minus its component along the joint axis (that one is
        :meth:`forward`'s lever): the moment the joint's bearing carries. Zero for prismatic
        joints. Float64, nominal kinematics.
        """
        g = self.geometry
        th = theta.to(self.origins.dtype)
        _, after, p = self._loads(th)
        m = th.shape[0]
        grav = torch.tensor([0.0, 0.0, -1.0], dtype=th.dtype, device=th.device).expand(m, 3)
        out = []
        for k, kind in enumerate(g.joint_types):
            if kind == "prismatic":
                out.append(torch.zeros(m, 3, dtype=th.dtype, device=th.device))
                continue
            fr = after[k]
            mom = torch.linalg.cross(p - fr[:, :3, 3], grav)
            local = (fr[:, :3, :3].mT @ mom[..., None])[..., 0]
            a = g.axes[k] / g.axes[k].norm()
            out.append(local - (local @ a)[:, None] * a)
        return torch.stack(out, dim=1)


class CompliantModel(nn.Module):
    """``f(θ + c ⊙ τ(θ))``: a forward model behind the gravity-compliance deflection.

    Args:
        model: the forward model (``n_joints``, ``out_features``, ``forward``,
            ``forward_and_jacobian``; e.g. a :class:`~kbmap_torch.TensorTrainKBMap`).
        lever: the :class:`GravityLever` ``τ``.
        compliance: ``(d,)`` ``c`` (rad per metre of lever).

    Shapes: ``theta (..., d) -> (..., out_features)``; satisfies :class:`~kbmap_torch.IKModel`.
    """

    compliance: Tensor

    def __init__(self, model: Any, lever: GravityLever, compliance: Tensor) -> None:
        super().__init__()
        self.model = model
        self.lever = lever
        self.register_buffer("compliance", compliance.detach().to(F64).cpu().reshape(-1).clone())
        if self.compliance.numel() != model.n_joints:
            raise ValueError(
                f"compliance: expected {model.n_joints} values, got {self.compliance.numel()}"
            )

    @property
    def n_joints(self) -> int:
        return int(self.model.n_joints)

    @property
    def out_features(self) -> int:
        return int(self.model.out_features)

    @property
    def joint_types(self) -> tuple[str, ...]:
        return tuple(self.model.joint_types)

    @property
    def joint_codes(self) -> str:
        """``"RRP..."``: one letter per joint (R revolute, P prismatic)."""
        return "".join("P" if t == "prismatic" else "R" for t in self.joint_types)

    @property
    def prismatic_limits(self) -> tuple[tuple[float, float], ...]:
        """``(lo, hi)`` of each prismatic joint (m), as the wrapped model's."""
        return tuple(tuple(p) for p in self.model.prismatic_limits)  # type: ignore[misc]

    @property
    def dtype(self) -> torch.dtype:
        return self.model.dtype  # type: ignore[no-any-return]

    @property
    def device(self) -> torch.device:
        return self.model.device  # type: ignore[no-any-return]

    def corrected(self, theta: Tensor) -> Tensor:
        """``theta (m, d) -> (m, d)``: ``θ + c ⊙ τ(θ)`` (in ``theta``'s dtype)."""
        c = self.compliance
        th64 = theta.to(dtype=c.dtype, device=c.device)
        out = th64 + self.lever(th64) * c
        return out.to(dtype=theta.dtype, device=theta.device)

    def forward(self, theta: Tensor) -> Tensor:
        """``theta (..., d) -> (..., out_features)``."""
        lead = theta.shape[:-1]
        th = theta.reshape(-1, theta.shape[-1])
        return self.model(self.corrected(th)).reshape(*lead, -1)

    def forward_and_jacobian(self, theta: Tensor) -> tuple[Tensor, Tensor]:
        """``theta (B, d) -> (f (B, out), J (B, out, d))`` by the chain rule."""
        lead = theta.shape[:-1]
        th = theta.reshape(-1, theta.shape[-1])
        c = self.compliance
        th64 = th.detach().to(dtype=c.dtype, device=c.device)
        d = th64.shape[1]

        def one(t: Tensor) -> Tensor:
            return self.lever(t[None])[0]

        dtau = torch.func.vmap(torch.func.jacfwd(one))(th64)  # (B, d, d)
        dcorr = torch.eye(d, dtype=c.dtype, device=c.device) + c[:, None] * dtau
        corr = (th64 + self.lever(th64) * c).to(dtype=th.dtype, device=th.device)
        fj = getattr(self.model, "forward_and_jacobian", None)
        if fj is not None:
            f, jf = fj(corr)
        else:
            f, jf = self.model(corr), self.model.jacobian(corr)
        jac = jf @ dcorr.to(dtype=jf.dtype, device=jf.device)
        return f.reshape(*lead, -1), jac.reshape(*lead, *jac.shape[-2:])

    def jacobian(self, theta: Tensor) -> Tensor:
        """``theta (B, d) -> (B, out, d)``."""
        return self.forward_and_jacobian(theta)[1]

    def with_model(self, model: Any) -> CompliantModel:
        """The same deflection in front of another model."""
        return CompliantModel(model, self.lever, self.compliance)
