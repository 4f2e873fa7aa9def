r"""Geometric calibration: a small twist on every joint origin, frames, prismatic scale, compliance.

The nominal chain (:class:`~kbmap_torch.tensor_train.ChainGeometry`) is
``T(θ) = O_1 J_1(θ_1) ⋯ O_d J_d(θ_d) T_end``. The calibrated chain, seen in the measurement
frame, is

    M(θ) = [Y]_{3×4} · O_1 Δ_1 J_1(θ'_1) ⋯ O_d Δ_d J_d(θ'_d) · T_end · X,     Δ_k = [[exp ω_k, v_k], [0, 1]]

with ``Y`` the base transform (measurement <- robot base; identity for ``frame="base"``),
``X`` the tool: ``[p_1 … p_n; 1 … 1]`` (``(4, n)``, the measured points in the end frame) or a
rigid ``(4, 4)`` (a measured pose), ``θ' = θ + c ⊙ τ(θ)`` the compliance deflection
(:mod:`~kbmap_torch.calibration.compliance`) and prismatic joints moving by ``(1 + s_k) u``.
Parameter sets (``twists``):

* ``"none"``: registration only (``Y``, ``X``);
* ``"offsets"``: ``Δ_k`` a rotation about joint ``k``'s own axis (a translation along it for a
  prismatic joint): the joint offsets, one number per joint;
* ``"full"``: all six twist components per joint (joint offsets included) and the prismatic
  scales ``s``.

Fit (:func:`fit_chain`): ``min Σ_j w_j e_j / Σ_j w_j + λ (||ξ||² + ||s||² + ||c||²)`` with the
per-sample squared error ``e_j`` = mean over the points of ``||Δp||²``, or for poses
``||Δp||² + (ℓ² / 2) ||ΔR||²_F`` (``||ΔR||_F ≈ √2 · angle``: a rotation error ``φ`` counts like a
position error ``ℓ φ``, ``ℓ`` the arm's reach, see :mod:`~kbmap_torch.calibration.pipeline`).
The frames are not penalised. Levenberg-Marquardt with the forward-mode autograd Jacobian
(``≤ 6 d + d + d_p + 12`` parameters): per iteration one batched chain evaluation per
parameter, O(m · P · d) work, and a ``P × P`` solve. Everything in float64 on the CPU.

The result converts exactly to a :class:`~kbmap_torch.TensorTrainKBMap` (:func:`chain_model`):
the cores of a rigid chain, so the model extrapolates like one.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import torch
from torch import Tensor

from .. import so3
from ..tensor_train import ChainGeometry, TensorTrainKBMap
from .compliance import CompliantModel, GravityLever, _features
from .frames import make_rigid

__all__ = ["ChainFit", "TWISTS", "chain_model", "chain_predict", "fit_chain"]

F64 = torch.float64
TWISTS = ("none", "offsets", "full")


def _twist(xi: Tensor) -> Tensor:
    """``(6,) [ω, v] -> (4, 4) [[exp ω, v], [0, 1]]``."""
    return make_rigid(so3.exp(xi[:3]), xi[3:])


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


class _Problem:
    """Residual of :func:`fit_chain` as a function of the parameter vector."""

    def __init__(
        self,
        geometry: ChainGeometry,
        theta: Tensor,
        target: Tensor,
        form: str,
        *,
        base0: Tensor,
        tool0: Tensor,
        fit_base: bool,
        twists: str,
        lever: GravityLever | None,
        ridge: float,
        weights: Tensor | None,
        rot_length: float,
    ) -> None:
        self.g = geometry
        self.th = theta
        self.y = target
        self.form = form
        self.base0 = base0
        self.tool0 = tool0
        self.twists = twists
        d = geometry.n_joints
        self.pri = [k for k, t in enumerate(geometry.joint_types) if t == "prismatic"]
        n_tw = {"none": 0, "offsets": d, "full": 6 * d}[twists]
        n_s = len(self.pri) if twists == "full" else 0
        n_c = d if lever is not None else 0
        n_b = 6 if fit_base else 0
        n_t = 6 if form == "pose" else 3 * tool0.shape[0]
        self.sizes = [n_tw, n_s, n_c, n_b, n_t]
        self.offs = [0]
        for z in self.sizes:
            self.offs.append(self.offs[-1] + z)
        self.n_pen = self.offs[3]
        self.tau = None if lever is None else lever(theta)
        m = theta.shape[0]
        w = torch.ones(m, dtype=F64) if weights is None else weights.to(F64)
        n_rows = target.shape[1] if form == "points" else 1
        self.sw = (w / w.sum() / n_rows).sqrt()
        self.sqrt_lam = math.sqrt(ridge)
        self.rot_w = rot_length / math.sqrt(2.0)
        # Offsets: the twist of joint k is δ_k times this unit twist (rotation about / move
        # along the joint's own axis).
        unit = torch.zeros(d, 6, dtype=F64)
        for k, kind in enumerate(geometry.joint_types):
            col = slice(3, 6) if kind == "prismatic" else slice(0, 3)
            unit[k, col] = geometry.axes[k].to(F64)
        self.unit = unit
        self.phis0 = None if lever is not None else _features(geometry, theta)

    @property
    def n(self) -> int:
        return self.offs[-1]

    def unpack(self, x: Tensor) -> tuple[Tensor, Tensor, Tensor, Tensor | None, Tensor, Tensor]:
        o = self.offs
        d = self.g.n_joints
        if self.twists == "full":
            tw = x[o[0] : o[1]].reshape(d, 6)
        elif self.twists == "offsets":
            tw = x[o[0] : o[1]][:, None] * self.unit
        else:
            tw = torch.zeros(d, 6, dtype=F64)
        origins = torch.stack([self.g.origins[k] @ _twist(tw[k]) for k in range(d)])
        sc = x[o[1] : o[2]] if self.sizes[1] else torch.zeros(len(self.pri), dtype=F64)
        comp = x[o[2] : o[3]] if self.sizes[2] else None
        if self.sizes[3]:
            b = x[o[3] : o[4]]
            base = make_rigid(so3.exp(b[:3]) @ self.base0[:3, :3], self.base0[:3, 3] + b[3:])
        else:
            base = self.base0
        t = x[o[4] : o[5]]
        tool = self.tool0 @ _twist(t) if self.form == "pose" else self.tool0 + t.reshape(-1, 3)
        return origins, sc, tw, comp, base, tool

    def predict(self, x: Tensor) -> Tensor:
        origins, sc, _, comp, base, tool = self.unpack(x)
        th = self.th
        if comp is not None:
            assert self.tau is not None
            phis = _features(self.g, th + self.tau * comp)
        else:
            assert self.phis0 is not None
            phis = self.phis0
        return _chain(self.g, origins, sc if self.pri else None, base, tool, self.form, phis)

    def residual(self, x: Tensor) -> Tensor:
        pred = self.predict(x)
        if self.form == "points":
            e = (pred - self.y) * self.sw[:, None, None]
            body = e.reshape(-1)
        else:
            e = (pred - self.y[:, :3, :]) * self.sw[:, None, None]
            body = torch.cat([e[:, :, 3].reshape(-1), self.rot_w * e[:, :, :3].reshape(-1)])
        return torch.cat([body, self.sqrt_lam * x[: self.n_pen]])


def _chain(
    g: ChainGeometry,
    origins: Tensor,
    scale: Tensor | None,
    base: Tensor,
    tool: Tensor,
    form: str,
    phis: list[Tensor],
) -> Tensor:
    """``(m, n, 3)`` points or ``(m, 3, 4)`` pose blocks of the chain (differentiable)."""
    cores = g.cores(origins, scale)
    if form == "points":
        right = g.end @ torch.cat([tool.T, torch.ones(1, tool.shape[0], dtype=tool.dtype)], 0)
    else:
        right = g.end @ tool
    m = phis[0].shape[0]
    w = right.expand(m, *right.shape)
    for k in range(g.n_joints - 1, -1, -1):
        w = torch.einsum("bj,jac->bac", phis[k], cores[k]) @ w
    out = base[:3] @ w  # (m, 3, q)
    return out.transpose(1, 2) if form == "points" else out


def _levenberg_marquardt(
    fun: Callable[[Tensor], Tensor],
    x0: Tensor,
    *,
    iterations: int,
    tol: float = 1e-12,
) -> tuple[Tensor, float]:
    """Minimise ``||fun(x)||²`` (Nielsen's damping); forward-mode autograd Jacobian."""
    x = x0.clone()
    r = fun(x)
    cost = float(r @ r)
    mu, nu = None, 2.0
    jac_fn = torch.func.jacfwd(fun)
    for _ in range(iterations):
        jac = jac_fn(x)
        jtj = jac.T @ jac
        g = jac.T @ r
        diag = jtj.diagonal().clamp_min(1e-12)
        if mu is None:
            mu = 1e-3 * float(diag.max())
        improved = False
        for _ in range(20):
            step = torch.linalg.solve(jtj + mu * torch.diag(diag), -g)
            x_new = x + step
            r_new = fun(x_new)
            c_new = float(r_new @ r_new)
            pred = float(-(step @ g) - 0.5 * step @ (jtj @ step))
            if math.isfinite(c_new) and c_new < cost:
                rho = (cost - c_new) / max(pred, 1e-300)
                mu *= max(1.0 / 3.0, 1.0 - (2.0 * rho - 1.0) ** 3)
                nu = 2.0
                small = cost - c_new <= tol * max(cost, 1e-300)
                x, r, cost = x_new, r_new, c_new
                improved = True
                break
            mu *= nu
            nu *= 2.0
        if not improved or small or float(step.norm()) <= tol * (1.0 + float(x.norm())):
            break
    return x, cost


def fit_chain(
    geometry: ChainGeometry,
    theta: Tensor,
    target: Tensor,
    form: str,
    *,
    base0: Tensor,
    tool0: Tensor,
    fit_base: bool = True,
    twists: str = "full",
    lever: GravityLever | None = None,
    ridge: float = 0.0,
    weights: Tensor | None = None,
    rot_length: float = 0.5,
    x0: Tensor | None = None,
    iterations: int = 50,
) -> ChainFit:
    """Fit a geometric model of the chain to measurements (see the module docstring).

    Args:
        geometry: the nominal chain.
        theta: ``(m, d)`` joint values.
        target: ``(m, n, 3)`` points (``form="points"``) or ``(m, 4, 4)`` poses (``"pose"``),
            in the measurement frame.
        form: ``"points"`` or ``"pose"``.
        base0: ``(4, 4)`` start (or fixed value, ``fit_base=False``) of ``Y``.
        tool0: ``(n, 3)`` start points or ``(4, 4)`` start tool transform.
        fit_base: estimate ``Y`` (``False``: the measurements are in the base frame).
        twists: ``"none"``, ``"offsets"`` or ``"full"``.
        lever: a :class:`GravityLever` to fit one compliance per joint with, or ``None``.
        ridge: λ ≥ 0 on the twists, scales and compliances.
        weights: ``(m,)`` non-negative sample weights.
        rot_length: ``ℓ`` (m) weighting rotation errors of poses.
        x0: warm-start parameter vector (from a :class:`ChainFit` with the same set-up).
        iterations: Levenberg-Marquardt iterations.
    """
    if twists not in TWISTS:
        raise ValueError(f"twists must be one of {TWISTS}, got {twists!r}")
    if form not in ("points", "pose"):
        raise ValueError(f"form must be 'points' or 'pose', got {form!r}")
    if not (math.isfinite(ridge) and ridge >= 0):
        raise ValueError(f"ridge must be a finite float >= 0, got {ridge!r}")
    prob = _Problem(
        geometry,
        theta.to(F64),
        target.to(F64),
        form,
        base0=base0.to(F64),
        tool0=tool0.to(F64),
        fit_base=fit_base,
        twists=twists,
        lever=lever,
        ridge=float(ridge),
        weights=weights,
        rot_length=rot_length,
    )
    start = torch.zeros(prob.n, dtype=F64) if x0 is None else x0.to(F64).clone()
    if start.shape != (prob.n,):
        raise ValueError(f"x0: expected shape ({prob.n},), got {tuple(start.shape)}")
    x, cost = _levenberg_marquardt(prob.residual, start, iterations=iterations)
    with torch.no_grad():
        origins, sc, tw, comp, base, tool = prob.unpack(x)
    return ChainFit(
        form=form,
        twists=twists,
        origins=origins.detach(),
        joint_twists=tw.detach().clone(),
        prismatic_scale=sc.detach().clone(),
        compliance=None if comp is None else comp.detach().clone(),
        lever=lever,
        base=base.detach(),
        tool=tool.detach(),
        ridge=float(ridge),
        n_parameters=prob.n,
        objective=cost,
        x=x.detach(),
    )


def chain_predict(geometry: ChainGeometry, fit: ChainFit, theta: Tensor) -> Tensor:
    """``theta (m, d)`` -> ``(m, n, 3)`` points or ``(m, 3, 4)`` pose blocks of a fit."""
    th = theta.to(F64)
    if fit.compliance is not None:
        assert fit.lever is not None
        th = th + fit.lever(th) * fit.compliance
    scale = fit.prismatic_scale if fit.prismatic_scale.numel() else None
    with torch.no_grad():
        return _chain(
            geometry, fit.origins, scale, fit.base, fit.tool, fit.form, _features(geometry, th)
        )


def chain_model(geometry: ChainGeometry, fit: ChainFit) -> TensorTrainKBMap | CompliantModel:
    """The fit as an exact :class:`~kbmap_torch.TensorTrainKBMap` in the measurement frame.

    ``layout="vector"`` (3 outputs) for one point, ``"points"`` (``3 n``) for several,
    ``"pose"`` (12) for a pose; wrapped in a :class:`CompliantModel` when the fit has
    compliances. Float64 on the CPU.
    """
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
