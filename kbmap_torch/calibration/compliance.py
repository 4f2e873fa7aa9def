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

from ..tensor_train import ChainGeometry, numpy_route
from ._kinematics import CompliantNumpyKinematics, LeverConstants, lever_terms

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
        self._cache: tuple[tuple[Any, ...], LeverConstants, dict[Any, LeverConstants]] | None = None

    @property
    def geometry(self) -> ChainGeometry:
        return ChainGeometry(
            self.joint_types,
            self.origins,
            self.axes,
            self.end,
            self.prismatic_limits,  # type: ignore[arg-type]
        )

    def _constants(self, like: Tensor) -> LeverConstants:
        """The nominal chain as arrays on ``like``'s side (torch: its dtype and device), rebuilt
        when a buffer's storage or in-place version changes."""
        try:
            key = tuple((b.data_ptr(), b._version) for b in self.buffers())
        except RuntimeError:  # storage-less buffers (torch.func transforms): no cache
            return LeverConstants.build(self).on(torch, like)
        cached = self._cache
        if cached is None or cached[0] != key:
            cached = self._cache = (key, LeverConstants.build(self), {})
        on = cached[2]
        dev = (like.dtype, like.device)
        if dev not in on:
            on[dev] = cached[1].on(torch, like)
        return on[dev]

    def numpy_constants(self) -> LeverConstants:
        """The float64 numpy constants of :func:`~._kinematics.lever_terms` (a snapshot)."""
        self._constants(self.origins)
        assert self._cache is not None
        return self._cache[1]

    def terms(
        self, theta: Tensor, jacobian: bool = False, moments: bool = False
    ) -> tuple[Tensor, Tensor | None, Tensor | None, Tensor | None]:
        """``theta (m, d)`` -> ``τ (m, d)``, ``∂τ/∂θ (m, d, d)``, the bearing moments
        ``(m, d, 3)`` and their derivatives ``(m, d, d, 3)`` (``[.., k, j, ..]``: of joint
        ``k``'s term in ``θ_j``), the closed form of :func:`~._kinematics.lever_terms` (float64,
        differentiable); the derivatives only with ``jacobian``, the moments only with
        ``moments`` (else ``None``)."""
        th = theta.to(self.origins.dtype)
        return lever_terms(torch, self._constants(th), th, jacobian, moments)

    def forward(self, theta: Tensor) -> Tensor:
        return self.terms(theta)[0]

    def tilt_moments(self, theta: Tensor) -> Tensor:
        """``theta (m, d) -> (m, d, 3)``: the bending part of each joint's gravity moment.

        ``M_k = (p(θ) - o_k) × g`` (metres, per unit weight at the load point) in joint
        ``k``'s frame after its motion, minus its component along the joint axis (that one is
        :meth:`forward`'s lever): the moment the joint's bearing carries. Zero for prismatic
        joints. Float64, nominal kinematics.
        """
        v = self.terms(theta, moments=True)[2]
        assert v is not None
        return v


class CompliantModel(nn.Module):
    """``f(θ + c ⊙ τ(θ))``: a forward model behind the gravity-compliance deflection.

    Args:
        model: the forward model (``n_joints``, ``out_features``, ``forward``,
            ``forward_and_jacobian``; e.g. a :class:`~kbmap_torch.TensorTrainKBMap`).
        lever: the :class:`GravityLever` ``τ``.
        compliance: ``(d,)`` ``c`` (rad per metre of lever).

    Shapes: ``theta (..., d) -> (..., out_features)``; satisfies :class:`~kbmap_torch.ik.IKModel`.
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
        self._numpy_kin: CompliantNumpyKinematics | None = None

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
        """``theta (..., d) -> (..., out_features)`` (a small CPU batch without autograd in
        numpy: :meth:`numpy_kinematics`)."""
        lead = theta.shape[:-1]
        th = theta.reshape(-1, theta.shape[-1])
        fast = self._small(th, False)
        if fast is not None:
            return fast[0].reshape(*lead, -1)
        return self.model(self.corrected(th)).reshape(*lead, -1)

    def numpy_kinematics(self) -> CompliantNumpyKinematics | None:
        """The value and Jacobian in numpy (``kbmap_torch.ik.NumpyKinematics``): the lever's
        closed form in front of the wrapped model's own ``numpy_kinematics()``; ``None`` when
        that model has none (or is off the CPU). A snapshot: take it again after a change."""
        get = getattr(self.model, "numpy_kinematics", None)
        inner = get() if get is not None and self.compliance.is_cpu else None
        if inner is None:
            return None
        lever = self.lever.numpy_constants()
        nk = self._numpy_kin
        if nk is None or nk.inner is not inner or nk.lever is not lever or nk.key != self._key():
            nk = CompliantNumpyKinematics(lever, self.compliance.numpy().copy(), inner)
            nk.key = self._key()
            self._numpy_kin = nk
        return nk

    def _key(self) -> tuple[int, int]:
        c = self.compliance
        return c.data_ptr(), c._version

    def _small(self, theta: Tensor, jacobian: bool) -> tuple[Tensor, Tensor | None] | None:
        """The numpy path for a small CPU batch ``(B, d)`` without autograd
        (:func:`~kbmap_torch.tensor_train.numpy_route`, the wrapped model's parameters
        counted), else ``None``."""
        like = next(iter(self.model.parameters()), self.compliance)
        if not numpy_route(theta, like, self.n_joints, tuple(self.model.parameters())):
            return None
        nk = self.numpy_kinematics()
        q = theta.detach().numpy()
        if nk is None or not nk.valid(q):
            return None
        f, j = nk.evaluate(q, jacobian)
        return torch.from_numpy(f), None if j is None else torch.from_numpy(j)

    def forward_and_jacobian(self, theta: Tensor) -> tuple[Tensor, Tensor]:
        """``theta (B, d) -> (f (B, out), J (B, out, d))``: ``J_f(θ') (I + diag(c) ∂τ/∂θ)``
        with the lever's closed-form derivative (numpy for a small CPU batch, as
        :meth:`forward`)."""
        lead = theta.shape[:-1]
        th = theta.reshape(-1, theta.shape[-1])
        fast = self._small(th, True)
        if fast is None:
            fast = self._torch_path(th)
        assert fast[1] is not None
        return fast[0].reshape(*lead, -1), fast[1].reshape(*lead, *fast[1].shape[-2:])

    def _torch_path(self, th: Tensor) -> tuple[Tensor, Tensor]:
        """Value and Jacobian in torch on ``th (B, d)`` (the wrapped model's own path)."""
        c = self.compliance
        th64 = th.detach().to(dtype=c.dtype, device=c.device)
        tau, dtau, _, _ = self.lever.terms(th64, jacobian=True)
        assert dtau is not None
        d = th64.shape[1]
        dcorr = torch.eye(d, dtype=c.dtype, device=c.device) + c[:, None] * dtau
        corr = (th64 + tau * c).to(dtype=th.dtype, device=th.device)
        fj = getattr(self.model, "forward_and_jacobian", None)
        if fj is not None:
            f, jf = fj(corr)
        else:
            f, jf = self.model(corr), self.model.jacobian(corr)
        return f, jf @ dcorr.to(dtype=jf.dtype, device=jf.device)

    def jacobian(self, theta: Tensor) -> Tensor:
        """``theta (B, d) -> (B, out, d)``."""
        return self.forward_and_jacobian(theta)[1]

    def with_model(self, model: Any) -> CompliantModel:
        """The same deflection in front of another model."""
        return CompliantModel(model, self.lever, self.compliance)
