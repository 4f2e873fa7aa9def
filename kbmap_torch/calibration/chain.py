r"""The fitted geometric model and the models it becomes (:func:`chain_model`).

:class:`ChainFit` is what :func:`~kbmap_torch.calibration.geometric.fit_chain` returns (the
calibrated joint origins, prismatic scales, frames, compliances and tilts; its
:class:`Identification`); :func:`chain_predict` evaluates it (the fit's own chain product,
:func:`_chain`); :func:`chain_model` turns it into a model in the measurement frame: an exact
:class:`~kbmap_torch.TensorTrainKBMap` for a rigid chain, wrapped in a
:class:`~kbmap_torch.calibration.CompliantModel` with compliances, and a
:class:`CompliantChain` (the chain product with the bearing tilts, not a tensor train) with
tilts. ``CompliantChain``'s value and joint Jacobian are the closed form of
:mod:`~kbmap_torch.calibration._kinematics` (torch, or numpy for small batches and
:meth:`CompliantChain.numpy_kinematics`).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from torch import Tensor, nn

from .._batch import as_float_tensor, check_last_dim
from ..so3 import exp_array
from ..tensor_train import ChainGeometry, TensorTrainKBMap, numpy_route
from ._kinematics import ChainConstants, ChainNumpyKinematics, chain_terms
from .compliance import CompliantModel, GravityLever, _features

__all__ = [
    "ChainFit",
    "CompliantChain",
    "Identification",
    "chain_model",
    "chain_predict",
]

F64 = torch.float64


def _np_dtype(dtype: torch.dtype) -> np.dtype:
    """The numpy dtype of a floating torch dtype (float32 / float64)."""
    return np.dtype(str(dtype).removeprefix("torch."))


@dataclass(frozen=True)
class ChainFit:
    """One fitted geometric model (float64, CPU).

    Attributes:
        form: ``"points"`` (tool ``(n, 3)``) or ``"pose"`` (tool ``(4, 4)``).
        twists: ``"none"``, ``"offsets"`` or ``"full"``.
        origins: ``(d, 4, 4)`` calibrated joint origins ``O_k Δ_k``.
        joint_twists: ``(d, 6)`` ``[ω, v]`` per joint.
        prismatic_scale: ``(d_p,)`` (zeros unless ``twists="full"``).
        compliance: ``(d,)`` ``c`` or ``None``; lever: the :class:`GravityLever` used.
        base: ``(4, 4)`` ``Y``; tool: ``(n, 3)`` points or ``(4, 4)`` ``X``.
        ridge: λ; n_parameters: free numbers; objective: the final objective.
        x: the solver's parameter vector (a warm start for the next λ).
        tilt: ``(d,)`` bearing-tilt compliances ``e`` (rad per metre of moment) or ``None``.
        identification: the :class:`Identification` of the penalised parameters when the fit
            kept the undetermined directions at the prior (``fit_chain(identify=True)``),
            else ``None``.
    """

    form: str
    twists: str
    origins: Tensor
    joint_twists: Tensor
    prismatic_scale: Tensor
    compliance: Tensor | None
    lever: GravityLever | None
    base: Tensor
    tool: Tensor
    ridge: float
    n_parameters: int
    objective: float
    x: Tensor
    tilt: Tensor | None = None
    identification: Identification | None = None


@dataclass(frozen=True)
class Identification:
    """Which combinations of the penalised parameters the data determine (see :func:`fit_chain`).

    Attributes:
        n_directions: penalised parameters (twists, prismatic scales, compliances, tilts).
        n_determined: directions estimated from the data; the other ``n_directions -
            n_determined`` stay at the prior (0: the nominal value).
        noise_m: the estimated noise ``σ̂`` (m) of one position component (the rotation
            components of poses are whitened by their own).
        threshold: ``κ = sqrt(2 ln n_directions)``: a direction is determined when the
            whitened data's projection on it exceeds ``κ``.
        singular_values: ``(n_directions,)`` of the whitened identification Jacobian (frames
            projected out), descending (per unit parameter: rad or m).
        worst: the least-determined combinations, weakest first, each a text such as
            ``"0.71 joint 6 origin z - 0.70 joint 7 origin z"`` (largest components).
    """

    n_directions: int
    n_determined: int
    noise_m: float
    threshold: float
    singular_values: Tensor
    worst: tuple[str, ...]


def _chain(
    g: ChainGeometry,
    origins: Tensor,
    scale: Tensor | None,
    base: Tensor,
    tool: Tensor,
    form: str,
    phis: list[Tensor],
    tilt_vectors: Tensor | None = None,
) -> Tensor:
    """``(m, n, 3)`` points or ``(m, 3, 4)`` pose blocks of the chain (differentiable);
    ``tilt_vectors (m, d, 3)``: rotation vectors of the bearing tilts after each joint."""
    cores = g.cores(origins, scale)
    if form == "points":
        right = g.end @ torch.cat([tool.T, torch.ones(1, tool.shape[0], dtype=tool.dtype)], 0)
    else:
        right = g.end @ tool
    m = phis[0].shape[0]
    w = right.expand(m, *right.shape)
    tilts = _tilt_matrices(tilt_vectors)
    for k in range(g.n_joints - 1, -1, -1):
        if tilts is not None:
            w = tilts[:, k] @ w
        w = torch.einsum("bj,jac->bac", phis[k], cores[k]) @ w
    out = base[:3] @ w  # (m, 3, q)
    return out.transpose(1, 2) if form == "points" else out


def _tilt_matrices(vectors: Tensor | None) -> Tensor | None:
    """``(m, d, 3)`` rotation vectors -> ``(m, d, 4, 4)`` homogeneous rotations (or ``None``)."""
    if vectors is None:
        return None
    m, d = vectors.shape[:2]
    rot, _ = exp_array(vectors)  # exp([w]×), accurate near 0
    # out of place (vmap / forward-mode autograd of CompliantChain.jacobian)
    col = torch.zeros(m, d, 3, 1, dtype=rot.dtype, device=rot.device)
    row = torch.tensor([0.0, 0.0, 0.0, 1.0], dtype=rot.dtype, device=rot.device)
    return torch.cat([torch.cat([rot, col], -1), row.expand(m, d, 1, 4)], -2)


def chain_predict(geometry: ChainGeometry, fit: ChainFit, theta: Tensor) -> Tensor:
    """``theta (m, d)`` -> ``(m, n, 3)`` points or ``(m, 3, 4)`` pose blocks of a fit."""
    th = theta.to(F64)
    if fit.compliance is not None:
        assert fit.lever is not None
        th = th + fit.lever(th) * fit.compliance
    scale = fit.prismatic_scale if fit.prismatic_scale.numel() else None
    tv = None
    if fit.tilt is not None:
        assert fit.lever is not None
        tv = fit.lever.tilt_moments(theta.to(F64)) * fit.tilt[:, None]
    with torch.no_grad():
        return _chain(
            geometry, fit.origins, scale, fit.base, fit.tool, fit.form, _features(geometry, th), tv
        )


class CompliantChain(nn.Module):
    r"""A calibrated chain with joint compliance and bearing tilt under gravity.

    ``M(θ) = Y · Π_k (O_k Δ_k J_k(θ'_k) B_k(θ)) · right`` with ``θ' = θ + c ⊙ τ(θ)`` and
    ``B_k = exp(e_k M⊥_k(θ))`` the tilt of joint ``k``'s bearing under the gravity moment
    (:class:`~kbmap_torch.calibration.GravityLever`, nominal kinematics). Not a tensor train
    (the tilt couples the joints), so it is evaluated as the chain product itself, with its
    joint Jacobian in closed form (:mod:`~kbmap_torch.calibration._kinematics`: prefix and
    suffix products, the lever's and the tilt's derivatives analytic); in numpy for a small
    CPU batch without autograd (:meth:`numpy_kinematics`, the IK's small route too).

    Args:
        geometry: the nominal chain (its joint types, axes, end and prismatic limits).
        fit: a :class:`ChainFit` (origins, prismatic scales, frames, ``compliance``,
            ``tilt``).

    Shapes: ``theta (..., d) -> (..., out_features)``: ``3 n`` (``[x1, y1, z1, x2, ...]``)
    for points, 12 (``[x, y, z, R00, ..., R22]``) for a pose; satisfies
    :class:`~kbmap_torch.ik.IKModel`.
    """

    origins: Tensor
    prismatic_scale: Tensor
    base: Tensor
    tool: Tensor
    compliance: Tensor
    tilt: Tensor

    def __init__(self, geometry: ChainGeometry, fit: ChainFit) -> None:
        super().__init__()
        if fit.lever is None:
            raise ValueError("CompliantChain: the fit has no gravity lever")
        d = geometry.n_joints
        self.form = fit.form
        self.joint_types_ = tuple(geometry.joint_types)
        self.lever = fit.lever
        self.register_buffer("origins", fit.origins.detach().to(F64).cpu().clone())
        self.register_buffer("prismatic_scale", fit.prismatic_scale.detach().to(F64).cpu().clone())
        self.register_buffer("base", fit.base.detach().to(F64).cpu().clone())
        self.register_buffer("tool", fit.tool.detach().to(F64).cpu().clone())
        zero = torch.zeros(d, dtype=F64)
        for name, v in (("compliance", fit.compliance), ("tilt", fit.tilt)):
            t = zero if v is None else v.detach().to(F64).cpu().reshape(-1).clone()
            if t.numel() != d:
                raise ValueError(f"CompliantChain: {name} has {t.numel()} values, expected {d}")
            self.register_buffer(name, t)
        self._cache: tuple[tuple[Any, ...], ChainConstants, dict[Any, ChainConstants]] | None = None
        self._numpy_kin: ChainNumpyKinematics | None = None

    @property
    def n_joints(self) -> int:
        return len(self.joint_types_)

    @property
    def joint_types(self) -> tuple[str, ...]:
        return self.joint_types_

    @property
    def joint_codes(self) -> str:
        """``"RRP..."``: one letter per joint (R revolute, P prismatic)."""
        return "".join("P" if t == "prismatic" else "R" for t in self.joint_types_)

    @property
    def prismatic_limits(self) -> tuple[tuple[float, float], ...]:
        """``(lo, hi)`` of each prismatic joint (m), the nominal chain's."""
        return tuple((float(a), float(b)) for a, b in self.lever.prismatic_limits)

    @property
    def out_features(self) -> int:
        return 12 if self.form == "pose" else 3 * int(self.tool.shape[0])

    @property
    def dtype(self) -> torch.dtype:
        return self.origins.dtype

    @property
    def device(self) -> torch.device:
        return self.origins.device

    def _constants(self) -> tuple[tuple[Any, ...], ChainConstants, dict[Any, ChainConstants]]:
        """``(key, numpy constants, {(dtype, device): torch constants})`` of the buffers,
        rebuilt when a buffer's storage or in-place version changes."""
        key = tuple((b.data_ptr(), b._version) for b in self.buffers())
        cached = self._cache
        if cached is None or cached[0] != key:
            cached = self._cache = (key, ChainConstants.build(self), {})
        return cached

    def numpy_kinematics(self) -> ChainNumpyKinematics | None:
        """The value and Jacobian in numpy (``kbmap_torch.ik.NumpyKinematics``; ``None`` off the
        CPU): :func:`~kbmap_torch.calibration._kinematics.chain_terms` on a snapshot of the
        buffers (take it again after changing them). Detached (no autograd)."""
        if self.device.type != "cpu":
            return None
        _, consts, _ = self._constants()
        nk = self._numpy_kin
        if nk is None or nk.constants is not consts or nk.dtype != _np_dtype(self.dtype):
            nk = self._numpy_kin = ChainNumpyKinematics(
                consts, _np_dtype(self.dtype), self.n_joints
            )
        return nk

    def _evaluate(self, theta: Tensor, jacobian: bool) -> tuple[Tensor, Tensor | None]:
        """``theta (..., d)`` -> ``(..., out)`` and ``(..., out, d)`` (or ``None``): numpy for a
        small CPU batch without autograd (:func:`~kbmap_torch.tensor_train.numpy_route`), else
        the same closed form in torch (differentiable; the Jacobian's input detached)."""
        th = as_float_tensor(theta, "theta")
        check_last_dim(th, self.n_joints, "theta")
        lead = th.shape[:-1]
        flat = th.reshape(-1, self.n_joints)
        out: tuple[Tensor, Tensor | None] | None = None
        if numpy_route(flat, self.origins, self.n_joints):
            nk = self.numpy_kinematics()
            q = flat.detach().numpy()
            if nk is not None and nk.valid(q):
                fn, jn = nk.evaluate(q, jacobian)
                out = torch.from_numpy(fn), None if jn is None else torch.from_numpy(jn)
        if out is None:
            x = flat.to(dtype=self.dtype, device=self.device)
            out = self._torch_path(x.detach() if jacobian else x, jacobian)
        f, j = out
        f = f.to(dtype=th.dtype).reshape(*lead, -1)
        return f, None if j is None else j.to(dtype=th.dtype).reshape(*lead, *j.shape[-2:])

    def _torch_path(self, x: Tensor, jacobian: bool) -> tuple[Tensor, Tensor | None]:
        """:func:`~kbmap_torch.calibration._kinematics.chain_terms` in torch on ``x (B, d)``
        (the buffers' dtype and device; differentiable)."""
        _, consts, on = self._constants()
        dev = (x.dtype, x.device)
        if dev not in on:
            on[dev] = consts.on(torch, x)
        return chain_terms(torch, on[dev], x, jacobian)  # type: ignore[no-any-return]

    def forward(self, theta: Tensor) -> Tensor:
        """``theta (..., d) -> (..., out_features)``."""
        return self._evaluate(theta, False)[0]

    def forward_and_jacobian(self, theta: Tensor) -> tuple[Tensor, Tensor]:
        """``theta (..., d) -> (f (..., out), J (..., out, d))``: the closed form (prefix /
        suffix products, the lever's and the tilt's derivatives analytic)."""
        f, j = self._evaluate(theta, True)
        assert j is not None
        return f, j

    def jacobian(self, theta: Tensor) -> Tensor:
        """``theta (B, d) -> (B, out, d)``."""
        return self.forward_and_jacobian(theta)[1]


def chain_model(
    geometry: ChainGeometry, fit: ChainFit
) -> TensorTrainKBMap | CompliantModel | CompliantChain:
    """The fit as an exact :class:`~kbmap_torch.TensorTrainKBMap` in the measurement frame.

    ``layout="vector"`` (3 outputs) for one point, ``"points"`` (``3 n``) for several,
    ``"pose"`` (12) for a pose; wrapped in a :class:`CompliantModel` when the fit has
    compliances; a :class:`CompliantChain` (not a tensor train) when it has bearing tilts.
    Float64 on the CPU.
    """
    if fit.tilt is not None:
        return CompliantChain(geometry, fit)
    scale = fit.prismatic_scale if fit.prismatic_scale.numel() else None
    tt: TensorTrainKBMap
    if fit.form == "points":
        pts = fit.tool[0] if fit.tool.shape[0] == 1 else fit.tool
        tt = TensorTrainKBMap.from_geometry(
            geometry,
            left=fit.base[:3],
            points=pts,
            origins=fit.origins,
            prismatic_scale=scale,
            dtype=F64,
        )
    else:
        tt = TensorTrainKBMap(
            geometry.joint_types,
            12,
            rank=4,
            prismatic_limits=list(geometry.prismatic_limits) or None,
            layout="pose",
            dtype=F64,
        )
        cores = geometry.cores(fit.origins, scale)
        tt._set_params(fit.base[:3], cores, geometry.end @ fit.tool)
    if fit.compliance is None:
        return tt
    assert fit.lever is not None
    return CompliantModel(tt, fit.lever, fit.compliance)
