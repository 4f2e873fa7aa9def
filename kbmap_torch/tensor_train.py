r"""Tensor-train KB-Maps: exact forward kinematics of a d-joint chain from O(d) samples.

Why a KB-Map's control tensor has tensor-train rank ≤ 4 (MATH.md §8)
--------------------------------------------------------------------
A serial chain's forward kinematics is ``T(θ) = T_0 · A_1(θ_1) ⋯ A_d(θ_d) · T_end`` where each
``A_k`` is a 4x4 matrix *affine* in the joint's trigonometric features: for a URDF joint with
origin ``O_k`` and unit axis ``a_k`` (``K`` its cross-product matrix),

    revolute:   A_k = O_k · Rot(a_k, θ) = O_k · [(I + K²) + cos θ · (-K²) + sin θ · K]
    prismatic:  A_k = O_k · Trans(a_k · u) = O_k · [I + u · E(a_k)].

So every output ``f(θ) = L · C_1(θ_1) ⋯ C_d(θ_d) · R`` with ``C_k(θ_k) = Σ_j φ_j(θ_k) G_k[j]``
(``φ = [1, cos θ, sin θ]`` or ``[1, s]`` for a prismatic joint, ``s`` its position mapped to
[-1, 1]), ``G_k (n_k, 4, 4)`` the *cores*, ``L`` the left boundary (output rows of ``T_0``) and
``R`` the right boundary (``T_end`` times the tool point). A dense KB-Map stores the full
coefficient tensor ``(3,)*d + (out,)``: ``3^d`` control points and at least ``3^d`` samples to
fit them (the paper's own limitation). The cores hold ~``48·d`` numbers, evaluation is ``d``
small matrix products per sample, and every revolute/prismatic chain is represented exactly,
as well as deformations a rigid model cannot express (the cores are free 4x4 matrices).

The KB-Map bases are exact linear re-parametrisations of the trigonometric basis
(:func:`kbmap_torch.basis.revolute_matrix`: ``φ_KB = M · [1, cos, sin]``), so the cores convert
to a dense :class:`~kbmap_torch.KBMapLayer` exactly by one 3x3 change of basis per joint
(:meth:`TensorTrainKBMap.to_dense`), and back by TT-SVD (:meth:`TensorTrainKBMap.from_dense`).

Output layouts
--------------
The product ``M(θ) = L · C_1 ⋯ C_d · R`` is a ``(p, q)`` matrix per sample.

* ``"vector"``: ``L (out, r)``, ``R (r, 1)``: ``out`` outputs (3 for a position model).
* ``"pose"``: ``L (3, r)``, ``R (r, 4)``: ``M`` is the top 3x4 block of the end pose, returned in
  the 12-feature layout ``[x, y, z, R00, R01, ..., R22]`` of :mod:`kbmap_torch.pose`. A single
  right vector cannot produce the rotation columns, hence the ``(r, 4)`` right boundary.
* ``"points"``: ``L (3, r)``, ``R (r, n)``: ``n`` tool points of one rigid body (e.g. the four
  mocap markers of the TIAGo data), ``out = 3 n`` outputs ``[x1, y1, z1, x2, ...]``.

Fitting
-------
:meth:`TensorTrainKBMap.fit` is nonlinear least squares (the model is multilinear in the cores):
Levenberg-Marquardt on all parameters with the analytic parameter Jacobian, from several starts
(random rigid chains turned into cores, or the prior's cores), optionally after alternating-
least-squares (ALS) sweeps; the starts race (short budget each, the best continues) and the
one with the lowest objective is kept. A ridge toward a prior's cores, with the boundaries
free, turns the fit into a calibration method (:mod:`kbmap_torch.experiments.tiago`).
Everything runs in float64.
"""

from __future__ import annotations

import contextlib
import math
import time
import warnings
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from typing import Any

import torch
from torch import Tensor, nn

from . import basis as _basis
from ._batch import as_float_tensor, check_finite, check_last_dim, flatten, unflatten
from .layer import JointLayoutMixin, KBMapLayer, parse_joint_types
from .pose import POSE_FEATURES

__all__ = [
    "LAYOUTS",
    "ChainGeometry",
    "TTFitReport",
    "TensorTrainKBMap",
    "chain_geometry",
]

LAYOUTS = ("vector", "pose", "points")
"""Output layouts of a :class:`TensorTrainKBMap` (module docstring, "Output layouts")."""
_INITS = ("auto", "rigid", "random", "prior", "current")
F64 = torch.float64
# M (3, 4) flattened row-major -> pose features [x, y, z, R00, R01, R02, R10, ..., R22].
_POSE_INDEX = (3, 7, 11, 0, 1, 2, 4, 5, 6, 8, 9, 10)


# ============================================================================== report
@dataclass(frozen=True)
class TTFitReport:
    """What :meth:`TensorTrainKBMap.fit` did, honestly.

    Attributes:
        converged: the kept start's Levenberg-Marquardt run stopped at a stationary point
            (gradient test, or a negligible step / cost change while the gradient was small) or
            at the residual floor, not because it ran out of iterations or damping. A
            converged run can still be a poor local minimum: compare :attr:`train_rmse` with
            the noise level, or read :attr:`reached_tol`.
        reached_tol: the kept start's train RMSE (weighted by ``sample_weight`` if given) is
            ≤ :attr:`tol` (for noise-free data of a chain the model can represent: exact
            recovery; multi-start stops early then).
        tol: the train RMSE target (target units) used for :attr:`reached_tol`.
        train_rmse: root mean square of all residual entries (target units; unweighted, as
            :class:`kbmap_torch.FitReport`).
        train_max_error: largest per-sample Euclidean norm of the first three residual entries
            (a distance for position, pose and points layouts).
        objective: ``Σ residual² + ridge · ||penalised parameters − prior||²`` at the result.
        ridge: the λ used.
        restarts_tried: starts actually run (fewer than asked when one reached ``tol``).
        best_restart: index of the kept start (0-based).
        restart_rmse: train RMSE of every start tried, in order.
        restart_objective: the objective of every start tried.
        iterations: Levenberg-Marquardt iterations of the kept start.
        total_iterations: Levenberg-Marquardt iterations over all starts.
        stop_reason: why the kept start's LM stopped (``"residual_floor"``, ``"gtol"``,
            ``"ftol"``, ``"xtol"``, ``"max_iterations"``, ``"damping"``).
        n_samples: samples used.
        n_parameters: free numbers in the model (cores and boundaries; the TT gauge makes
            ``n_parameters - (d + 1) · r²`` of them identifiable at most).
        time_s: wall-clock seconds of the whole fit.
    """

    converged: bool
    reached_tol: bool
    tol: float
    train_rmse: float
    train_max_error: float
    objective: float
    ridge: float
    restarts_tried: int
    best_restart: int
    restart_rmse: tuple[float, ...]
    restart_objective: tuple[float, ...]
    iterations: int
    total_iterations: int
    stop_reason: str
    n_samples: int
    n_parameters: int
    time_s: float
    notes: tuple[str, ...] = field(default=())

    def __str__(self) -> str:
        return (
            f"TTFitReport(converged={self.converged}, reached_tol={self.reached_tol}, "
            f"train_rmse={self.train_rmse:.3g}, train_max={self.train_max_error:.3g}, "
            f"ridge={self.ridge:.3g}, restarts={self.restarts_tried} (best {self.best_restart}), "
            f"iterations={self.iterations}, stop={self.stop_reason}, m={self.n_samples}, "
            f"params={self.n_parameters}, time={self.time_s:.2f}s)"
        )


# ============================================================================== math kernels
# Shapes used below (B samples, p left rows, q right columns, r rank, n = features per joint):
#   cores G_k (n, r, r); left L (p, r); right R (r, q)
#   right states W_k (B, q, r) = (C_k ⋯ C_{d-1} R)^T  (k = 0..d, W_d = R^T)
#   left states  l_k (B, p, r) = L C_0 ⋯ C_{k-1}       (k = 0..d, l_0 = L)


def _wsum(y: Tensor, phi: Tensor) -> Tensor:
    """``y (B, q, n, r)``, ``phi (B, n) -> (B, q, r)``: ``Σ_j phi_j y[:, :, j]``."""
    out = y[:, :, 0] * phi[:, None, 0:1]
    for j in range(1, y.shape[2]):
        out = out + y[:, :, j] * phi[:, None, j : j + 1]
    return out


def _right_step(w: Tensor, core: Tensor, phi: Tensor) -> Tensor:
    """``W_k = C_k(θ_k) W_{k+1}`` on transposed batch-first states ``(B, q, r)``."""
    bsz, q, r = w.shape
    n = core.shape[0]
    # y[b, q, j, a] = Σ_c G[j, a, c] w[b, q, c]: one GEMM (B q, r) @ (r, n r)
    y = (w.reshape(bsz * q, r) @ core.permute(2, 0, 1).reshape(r, n * r)).view(bsz, q, n, r)
    return _wsum(y, phi)


def _left_step(lk: Tensor, core: Tensor, phi: Tensor) -> Tensor:
    """``l_{k+1} = l_k C_k(θ_k)``: ``(B, p, r) -> (B, p, r)``."""
    bsz, p, r = lk.shape
    n = core.shape[0]
    z = (lk.reshape(bsz * p, r) @ core.permute(1, 0, 2).reshape(r, n * r)).view(bsz, p, n, r)
    return _wsum(z, phi)


def _mix(y: Tensor, feats: Sequence[Tensor]) -> Tensor:
    """``y[0] + Σ_j y[1 + j] * feats[j]``: the feature-weighted sum over a core's slices.

    ``y (n, ..., B)``, ``feats`` the ``n - 1`` non-constant feature rows ``(B,)`` (every joint's
    first feature is the constant 1). Batch-last, so each term is one contiguous ``addcmul``.
    """
    out = y[0]
    for j, f in enumerate(feats):
        out = torch.addcmul(out, y[j + 1], f)
    return out


def _dmix(y: Tensor, dfeats: Sequence[Tensor]) -> Tensor:
    """``Σ_j y[1 + j] * dfeats[j]`` (the constant feature has zero derivative)."""
    out = y[1] * dfeats[0]
    for j, f in enumerate(dfeats[1:], start=1):
        out = torch.addcmul(out, y[j + 1], f)
    return out


def _evaluate_fast(
    left: Tensor,
    cores: Sequence[Tensor],
    right: Tensor,
    feats: Sequence[Sequence[Tensor]],
    dfeats: Sequence[Sequence[Tensor]] | None,
) -> tuple[Tensor, Tensor | None]:
    """Batch-last evaluation: ``M (p, q, B)`` and, with ``dfeats``, ``dM/dθ (d, p, q, B)``.

    ``feats[k]`` are joint ``k``'s non-constant feature rows ``(B,)`` (``[cos, sin]`` or
    ``[s]``), ``dfeats[k]`` their derivatives. Right sweep: ``W_k = C_k W_{k+1}`` as one GEMM
    ``(n r, r) @ (r, q B)`` plus feature-weighted sums, and ``U_k = C_k' W_{k+1}`` from the same
    GEMM. Left sweep (Jacobian only): ``l_{k+1} = l_k C_k``, and
    ``∂M/∂θ_k = l_k U_k`` (``l_0 = L``).
    """
    d = len(cores)
    r, q = right.shape
    p = left.shape[0]
    bsz = feats[0][0].shape[0]
    # Joint d-1 acts on the constant R: its slices G[j] R are constants.
    y = torch.einsum("jac,cq->jaq", cores[-1], right)[..., None]  # (n, r, q, 1)
    w = _mix(y, feats[-1]).expand(r, q, bsz) if feats[-1] else y[0].expand(r, q, bsz)
    us: list[Tensor] = [w] * d  # placeholders, overwritten when dfeats is given
    if dfeats is not None:
        us[d - 1] = _dmix(y, dfeats[-1])
    for k in range(d - 2, -1, -1):
        n = cores[k].shape[0]
        yk = (cores[k].reshape(n * r, r) @ w.reshape(r, -1)).view(n, r, q, bsz)
        if dfeats is not None:
            us[k] = _dmix(yk, dfeats[k])
        w = _mix(yk, feats[k])
    value = (left @ w.reshape(r, -1)).view(p, q, bsz)
    if dfeats is None:
        return value, None
    jac = value.new_empty(d, p, q, bsz)
    jac[0] = (left @ us[0].reshape(r, -1)).view(p, q, bsz)
    if d > 1:
        # l_1 = L C_0(θ_0): constants L G_0[j], stored (r, p, B) so each step is one GEMM.
        lc = torch.einsum("pa,jac->jcp", left, cores[0])[..., None]  # (n, r, p, 1)
        lk = _mix(lc, feats[0]).expand(r, p, bsz)
        for k in range(1, d):
            u = us[k]  # (r, q, B)
            acc = lk[0][:, None] * u[0][None]
            for a in range(1, r):  # Σ_a l[a, o, b] u[a, q, b]
                acc = torch.addcmul(acc, lk[a][:, None], u[a][None])
            jac[k] = acc
            if k < d - 1:
                n = cores[k].shape[0]
                gt = cores[k].permute(0, 2, 1).reshape(n * r, r)  # rows (j, c), cols a
                z = (gt @ lk.reshape(r, -1)).view(n, r, p, bsz)
                lk = _mix(z, feats[k])
    return value, jac


def _evaluate(
    left: Tensor,
    cores: Sequence[Tensor],
    right: Tensor,
    phis: Sequence[Tensor],
) -> Tensor:
    """Batch-first reference evaluation (used by the fit): ``M (B, p, q)``."""
    bsz = phis[0].shape[0]
    w = right.mT.expand(bsz, -1, -1)
    for k in range(len(cores) - 1, -1, -1):
        w = _right_step(w, cores[k], phis[k])
    return torch.einsum("pa,bqa->bpq", left, w)


def _states(
    left: Tensor, cores: Sequence[Tensor], right: Tensor, phis: Sequence[Tensor]
) -> tuple[list[Tensor], list[Tensor]]:
    """All left states ``l_0..l_d`` and right states ``W_0..W_d`` (for fitting)."""
    d = len(cores)
    bsz = phis[0].shape[0]
    ws = [right.mT.expand(bsz, -1, -1)]
    for k in range(d - 1, -1, -1):
        ws.append(_right_step(ws[-1], cores[k], phis[k]))
    ws.reverse()
    ls = [left.expand(bsz, -1, -1)]
    for k in range(d):
        ls.append(_left_step(ls[-1], cores[k], phis[k]))
    return ls, ws


def _core_design(lk: Tensor, phi: Tensor, wk1: Tensor) -> Tensor:
    """``dM[b, p, q] / dG_k[j, a, c] = l_k[b, p, a] φ_j w_{k+1}[b, q, c]``: ``(B p q, n r r)``."""
    bsz, p, r = lk.shape
    q = wk1.shape[1]
    n = phi.shape[1]
    t = torch.einsum("bpa,bj,bqc->bpqjac", lk, phi, wk1)
    return t.reshape(bsz * p * q, n * r * r)


@contextlib.contextmanager
def _single_thread() -> Iterator[None]:
    """Run the fit's small dense algebra on one thread (restored afterwards).

    The fit is hundreds of ~(400 x 400) factorisations; with several intra-op threads on a busy
    machine each one waits on thread synchronisation (measured 0.5 ms -> 15 ms per Cholesky).
    """
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(n)


# ============================================================================== geometry helpers
def _skew(a: Tensor) -> Tensor:
    x, y, z = a.unbind(-1)
    o = torch.zeros_like(x)
    return torch.stack(
        [torch.stack([o, -z, y], -1), torch.stack([z, o, -x], -1), torch.stack([-y, x, o], -1)], -2
    )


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
        out[2, :3, :3] = _skew(a)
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


# ============================================================================== rigid geometry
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

    Same walk as :meth:`TensorTrainKBMap.from_robot`: fixed transforms accumulate into the next
    joint's origin, the transform after the last joint is :attr:`ChainGeometry.end`.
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


# ============================================================================== the module
class TensorTrainKBMap(JointLayoutMixin, nn.Module):
    r"""A KB-Map whose control tensor is a tensor train: ``f(θ) = L · C_1(θ_1) ⋯ C_d(θ_d) · R``.

    Args:
        joint_types: ``"RRPRRR"`` or a sequence of ``"revolute"``/``"prismatic"``
            (``"continuous"`` counts as revolute), one per joint, in chain order.
        out_features: outputs per sample; 3 for a position model, 12 for a full-pose model
            (``[x, y, z, R00, ..., R22]``), ``3 n`` for ``layout="points"``.
        rank: the tensor-train rank ``r`` (4 represents every rigid chain exactly; larger
            ranks represent more, at ``n r²`` numbers per core).
        prismatic_limits: ``(low, high)`` per prismatic joint (a sequence of pairs in chain
            order, or ``(d_p, 2)``); the joint's feature is ``s = (2u - low - high) / (high -
            low)`` (the [-1, 1] image of the range, for conditioning). Default ``(0, 1)``.
        layout: ``"auto"`` (``"pose"`` when ``out_features == 12``, else ``"vector"``),
            ``"vector"``, ``"pose"`` or ``"points"``; see the module docstring.
        dtype: the module's floating dtype (default ``torch.get_default_dtype()``).

    Parameters: ``left (p, r)``, ``cores[k] (n_k, r, r)`` (``n_k = 3`` for a revolute joint
    over ``[1, cos θ, sin θ]``, 2 for a prismatic joint over ``[1, s]``), ``right (r, q)``.
    A fresh module is zero; build it with :meth:`fit`, :meth:`from_robot` or :meth:`from_dense`.

    Shapes: ``theta (..., d) -> (..., out_features)``; any leading batch dims; ``theta`` of any
    floating dtype is cast to the module's dtype.
    """

    left: nn.Parameter
    right: nn.Parameter
    prismatic_center: Tensor
    prismatic_half: Tensor
    out_index: Tensor

    def __init__(
        self,
        joint_types: str | Sequence[str],
        out_features: int = 3,
        *,
        rank: int = 4,
        prismatic_limits: Any = None,
        layout: str = "auto",
        dtype: torch.dtype | None = None,
    ) -> None:
        super().__init__()
        self.joint_types: tuple[str, ...] = parse_joint_types(joint_types)
        if not isinstance(out_features, int) or isinstance(out_features, bool) or out_features < 1:
            raise ValueError(f"out_features must be a positive int, got {out_features!r}")
        if not isinstance(rank, int) or isinstance(rank, bool) or rank < 1:
            raise ValueError(f"rank must be a positive int, got {rank!r}")
        if layout == "auto":
            layout = "pose" if out_features == POSE_FEATURES else "vector"
        if layout not in LAYOUTS:
            raise ValueError(f"unknown layout {layout!r}; expected 'auto' or one of {LAYOUTS}")
        if layout == "pose" and out_features != POSE_FEATURES:
            raise ValueError(f"layout='pose' needs out_features=12, got {out_features}")
        if layout == "points" and out_features % 3:
            raise ValueError(
                f"layout='points' needs out_features = 3 * n_points, got {out_features}"
            )
        dtype = dtype if dtype is not None else torch.get_default_dtype()
        if not dtype.is_floating_point:
            raise ValueError(f"dtype must be a floating dtype, got {dtype}")
        self.out_features = out_features
        self.rank = rank
        self.layout = layout
        self._rev = [k for k, t in enumerate(self.joint_types) if t == "revolute"]
        self._pri = [k for k, t in enumerate(self.joint_types) if t == "prismatic"]
        self.prismatic_limits: tuple[tuple[float, float], ...] = self._parse_limits(
            prismatic_limits
        )
        if layout == "vector":
            self._p, self._q = out_features, 1
            index = list(range(out_features))
        elif layout == "pose":
            self._p, self._q = 3, 4
            index = list(_POSE_INDEX)
        else:
            self._p, self._q = 3, out_features // 3
            # output 3 i + a  <->  M[a, i]  (flattened row-major: a * q + i)
            index = [a * self._q + i for i in range(self._q) for a in range(3)]
        self._identity_index = index == list(range(out_features))
        self.register_buffer("out_index", torch.tensor(index, dtype=torch.long), persistent=False)
        self.register_buffer(
            "prismatic_center", torch.empty(len(self._pri), dtype=dtype), persistent=False
        )
        self.register_buffer(
            "prismatic_half", torch.empty(len(self._pri), dtype=dtype), persistent=False
        )
        self._reset_constants()
        self.sizes: tuple[int, ...] = tuple(3 if t == "revolute" else 2 for t in self.joint_types)
        self.left = nn.Parameter(torch.zeros(self._p, rank, dtype=dtype))
        self.cores = nn.ParameterList(
            [nn.Parameter(torch.zeros(n, rank, rank, dtype=dtype)) for n in self.sizes]
        )
        self.right = nn.Parameter(torch.zeros(rank, self._q, dtype=dtype))

    # ------------------------------------------------------------------ configuration
    def _parse_limits(self, limits: Any) -> tuple[tuple[float, float], ...]:
        n = len(self._pri)
        if limits is None:
            pairs: list[tuple[float, float]] = [(0.0, 1.0)] * n
        else:
            try:
                arr = (
                    torch.as_tensor(limits, dtype=F64).reshape(-1, 2)
                    if len(limits)
                    else torch.zeros(0, 2)
                )
            except (TypeError, ValueError, RuntimeError) as exc:
                raise ValueError(
                    f"prismatic_limits: expected (low, high) pairs, got {limits!r}"
                ) from exc
            pairs = [(float(a), float(b)) for a, b in arr.tolist()]
        if len(pairs) != n:
            raise ValueError(
                f"prismatic_limits: expected {n} (low, high) pairs, one per prismatic joint, got {len(pairs)}"
            )
        for k, (lo, hi) in zip(self._pri, pairs, strict=True):
            if not (math.isfinite(lo) and math.isfinite(hi) and hi > lo):
                raise ValueError(
                    f"prismatic_limits for joint {k}: need finite low < high, got ({lo}, {hi})"
                )
        return tuple(pairs)

    def _reset_constants(self) -> None:
        ref = self.prismatic_center
        c = torch.tensor([(a + b) / 2 for a, b in self.prismatic_limits], dtype=F64)
        h = torch.tensor([(b - a) / 2 for a, b in self.prismatic_limits], dtype=F64)
        self.prismatic_center = c.to(dtype=ref.dtype, device=ref.device)
        self.prismatic_half = h.to(dtype=ref.dtype, device=ref.device)

    def _apply(self, fn: Any, recurse: bool = True) -> TensorTrainKBMap:  # type: ignore[override]
        # A dtype change would otherwise keep float32-rounded prismatic constants.
        super()._apply(fn, recurse)
        if self.prismatic_center.is_floating_point():
            self._reset_constants()
        return self

    def get_config(self) -> dict[str, Any]:
        """The constructor arguments (JSON-compatible) that rebuild this module's layout."""
        return {
            "joint_types": self.joint_codes,
            "out_features": self.out_features,
            "rank": self.rank,
            "prismatic_limits": [list(p) for p in self.prismatic_limits],
            "layout": self.layout,
        }

    @property
    def num_parameters(self) -> int:
        """Numbers stored: ``p r + Σ n_k r² + r q`` (vs ``3^d_r 2^d_p · out`` for a dense KB-Map)."""
        return sum(int(p.numel()) for p in self.parameters())

    @property
    def dtype(self) -> torch.dtype:
        return self.left.dtype

    @property
    def device(self) -> torch.device:
        return self.left.device

    def extra_repr(self) -> str:
        return (
            f"joint_types={self.joint_codes!r}, out_features={self.out_features}, rank={self.rank}, "
            f"layout={self.layout!r}"
            + (f", prismatic_limits={self.prismatic_limits}" if self._pri else "")
            + f", num_parameters={self.num_parameters}"
        )

    # ------------------------------------------------------------------ evaluation
    def _prepare(self, theta: Any, dtype: torch.dtype | None = None) -> tuple[Tensor, torch.Size]:
        t = as_float_tensor(theta, "theta")
        check_last_dim(t, self.n_joints, "theta")
        check_finite(t, "theta")
        t = t.to(dtype=dtype or self.dtype, device=self.device)
        return flatten(t)

    def _joint_features(self, theta: Tensor, center: Tensor, half: Tensor) -> list[Tensor]:
        """Batch-first feature rows ``[(B, n_k)]`` (``[1, cos, sin]`` or ``[1, s]``), for fitting."""
        c, s = torch.cos(theta), torch.sin(theta)
        one = torch.ones_like(theta)
        rev = torch.stack([one, c, s], dim=-1)  # (B, d, 3); prismatic columns replaced below
        phis: list[Tensor] = [rev[:, k] for k in range(self.n_joints)]
        for j, k in enumerate(self._pri):
            phis[k] = torch.stack([one[:, k], (theta[:, k] - center[j]) / half[j]], dim=-1)
        return phis

    def _fast_features(
        self, theta: Tensor, derivative: bool
    ) -> tuple[list[list[Tensor]], list[list[Tensor]] | None]:
        """Batch-last non-constant feature rows per joint: ``[cos, sin]`` or ``[s]`` (each ``(B,)``)."""
        tt = theta.T.contiguous()  # (d, B)
        c, s = torch.cos(tt), torch.sin(tt)
        feats: list[list[Tensor]] = [[c[k], s[k]] for k in range(self.n_joints)]
        dfeats: list[list[Tensor]] | None = (
            [[-s[k], c[k]] for k in range(self.n_joints)] if derivative else None
        )
        if self._pri:
            center, half = self.prismatic_center.to(theta), self.prismatic_half.to(theta)
            for j, k in enumerate(self._pri):
                feats[k] = [(tt[k] - center[j]) / half[j]]
                if dfeats is not None:
                    dfeats[k] = [(1.0 / half[j]).expand(tt.shape[1])]
        return feats, dfeats

    def _to_out(self, m: Tensor) -> Tensor:
        """``(B, p, q, ...) -> (B, out, ...)`` in the layout's output order."""
        flat = m.reshape((m.shape[0], self._p * self._q) + tuple(m.shape[3:]))
        return flat if self._identity_index else flat[:, self.out_index]

    def _from_out(self, y: Tensor) -> Tensor:
        """``(B, out) -> (B, p, q)``: targets into the product's matrix layout."""
        m = torch.empty(y.shape[0], self._p * self._q, dtype=y.dtype, device=y.device)
        m[:, self.out_index.to(y.device)] = y
        return m.view(-1, self._p, self._q)

    def forward(self, theta: Tensor) -> Tensor:
        """``theta (..., n_joints) -> (..., out_features)``: ``d`` small matrix products per sample."""
        t, batch = self._prepare(theta)
        feats, _ = self._fast_features(t, False)
        value, _ = _evaluate_fast(self.left, list(self.cores), self.right, feats, None)
        return unflatten(self._to_out(value.permute(2, 0, 1)), batch)

    def jacobian(self, theta: Tensor) -> Tensor:
        """Analytic Jacobian: ``theta (..., n_joints) -> (..., out_features, n_joints)``."""
        return self.forward_and_jacobian(theta)[1]

    def forward_and_jacobian(self, theta: Tensor) -> tuple[Tensor, Tensor]:
        """Both in one right-to-left and one left-to-right sweep.

        ``∂f/∂θ_k = L C_1 ⋯ C_{k-1} C_k'(θ_k) C_{k+1} ⋯ C_d R``: the right sweep also forms
        ``C_k' W_{k+1}``, the left sweep the prefixes.

        Returns:
            ``(..., out_features)`` and ``(..., out_features, n_joints)``.
        """
        t, batch = self._prepare(theta)
        feats, dfeats = self._fast_features(t, True)
        value, jac = _evaluate_fast(self.left, list(self.cores), self.right, feats, dfeats)
        assert jac is not None
        out = self._to_out(value.permute(2, 0, 1))
        return unflatten(out, batch), unflatten(self._to_out(jac.permute(3, 1, 2, 0)), batch)

    def pose(self, theta: Tensor, project: bool = True) -> Tensor:
        """For a pose-layout model: ``theta (..., n_joints) -> (..., 4, 4)``."""
        if self.layout != "pose":
            raise ValueError(f"pose() needs a layout='pose' model, this one is {self.layout!r}")
        from .pose import features_to_pose

        return features_to_pose(self(theta), project=project)

    # ------------------------------------------------------------------ conversions
    def _params64(self) -> tuple[Tensor, list[Tensor], Tensor]:
        return (
            self.left.detach().to(F64).cpu(),
            [c.detach().to(F64).cpu() for c in self.cores],
            self.right.detach().to(F64).cpu(),
        )

    def _set_params(self, left: Tensor, cores: Sequence[Tensor], right: Tensor) -> None:
        with torch.no_grad():
            self.left.copy_(left.to(self.left))
            for p, c in zip(self.cores, cores, strict=True):
                p.copy_(c.to(p))
            self.right.copy_(right.to(self.right))

    def _change_of_basis(self, k: int, basis: str, alpha: float) -> Tensor:
        """``M_k`` with ``φ_KB(θ_k) = M_k @ φ_TT(θ_k)`` (float64; n_k x n_k)."""
        if self.joint_types[k] == "revolute":
            return _basis.revolute_matrix(basis, alpha, F64)
        # affine [1 - τ, τ] with τ = (s + 1) / 2  =>  [[1/2, -1/2], [1/2, 1/2]] @ [1, s]
        return torch.tensor([[0.5, -0.5], [0.5, 0.5]], dtype=F64)

    def to_dense(self, *, basis: str = "spline", alpha: float = math.pi / 3) -> KBMapLayer:
        """The exact dense :class:`KBMapLayer` (``3^d_r 2^d_p`` control points) of this model.

        Each core is re-expressed in the KB-Map basis (``G_KB[i] = Σ_l M⁻¹[l, i] G[l]``) and the
        train contracted; prismatic joints use the affine form with the same limits. Memory is
        ``3^d · out`` numbers: refused above 5e7.
        """
        n_points = math.prod(self.sizes)
        if n_points * self.out_features > 5e7:
            raise ValueError(
                f"to_dense: {n_points} control points x {self.out_features} outputs is too large"
            )
        layer = KBMapLayer(
            self.joint_types,
            self.out_features,
            basis=basis,
            alpha=alpha,
            prismatic_limits=list(self.prismatic_limits) if self._pri else None,
            prismatic="affine",
            dtype=self.dtype,
        )
        left, cores, right = self._params64()
        acc = left  # (p, N_so_far * r) -> carried as (p, N, r)
        acc = acc[:, None, :]
        for k, g in enumerate(cores):
            minv = torch.linalg.inv(self._change_of_basis(k, layer.basis, layer.alpha))
            h = torch.einsum("li,lac->iac", minv, g)  # core over the KB basis
            acc = torch.einsum("pna,iac->pnic", acc, h).reshape(acc.shape[0], -1, g.shape[2])
        m = torch.einsum("pnc,cq->npq", acc, right)  # (N, p, q)
        net = m.reshape(m.shape[0], -1)[:, self.out_index]
        with torch.no_grad():
            layer.control_net.copy_(net.to(layer.control_net))
        return layer

    @classmethod
    def from_dense(
        cls,
        layer: KBMapLayer,
        rank: int = 4,
        *,
        layout: str = "auto",
        dtype: torch.dtype | None = None,
    ) -> TensorTrainKBMap:
        """TT-SVD of a dense KB-Map's control tensor (exact when its TT ranks are ≤ ``rank``).

        Warns (``UserWarning``) with the relative Frobenius error when truncation discards more
        than 1e-10 of the tensor's norm.

        The control net is first re-expressed over the trigonometric basis (a per-joint change
        of basis), then split left to right by truncated SVDs; bonds of lower rank are padded
        with zeros. A rigid chain's KB-Map is reproduced exactly with ``rank=4``.

        Raises:
            ValueError: for a ``prismatic="quadratic"`` layer (its degree-2 joints have no
                affine cores).
        """
        if not isinstance(layer, KBMapLayer):
            raise ValueError(f"from_dense: expected a KBMapLayer, got {type(layer).__name__}")
        if layer.prismatic != "affine" and any(t == "prismatic" for t in layer.joint_types):
            raise ValueError(
                "from_dense: prismatic='quadratic' layers are not supported (degree-2 prismatic "
                "joints have no affine cores); use prismatic='affine'"
            )
        model = cls(
            layer.joint_types,
            layer.out_features,
            rank=rank,
            prismatic_limits=list(layer.prismatic_limits) if layer.prismatic_limits else None,
            layout=layout,
            dtype=dtype if dtype is not None else layer.dtype,
        )
        net = layer.control_net.detach().to(F64).cpu()  # (N, out)
        n_ctrl = net.shape[0]
        m = torch.empty(n_ctrl, model._p * model._q, dtype=F64)
        m[:, model.out_index] = net
        t = m.reshape(*layer.sizes, model._p, model._q)
        d = model.n_joints
        # over the TT basis: T[l...] = Σ_i Π_k M_k[i_k, l_k] G[i...]
        for k in range(d):
            mk = model._change_of_basis(k, layer.basis, layer.alpha)
            t = torch.movedim(torch.tensordot(t, mk, dims=([k], [0])), -1, k)
        # order (p, n_1, ..., n_d, q) and sweep left to right
        t = torch.movedim(t, d, 0)  # (p, n_1..n_d, q)
        p, q = model._p, model._q
        total = float((t**2).sum())
        u, s, vh = torch.linalg.svd(t.reshape(p, -1), full_matrices=False)
        r0 = min(rank, s.numel())
        discarded = float((s[r0:] ** 2).sum())
        left = torch.zeros(p, rank, dtype=F64)
        left[:, :r0] = u[:, :r0]
        rest = (s[:r0, None] * vh[:r0]).reshape(r0, -1)  # (r_prev, n_k ... q)
        cores = []
        r_prev = r0
        for k in range(d):
            nk = layer.sizes[k]
            u, s, vh = torch.linalg.svd(rest.reshape(r_prev * nk, -1), full_matrices=False)
            rk = min(rank, s.numel())
            discarded += float((s[rk:] ** 2).sum())
            g = torch.zeros(nk, rank, rank, dtype=F64)
            g[:, :r_prev, :rk] = u[:, :rk].reshape(r_prev, nk, rk).permute(1, 0, 2)
            cores.append(g)
            rest = s[:rk, None] * vh[:rk]
            r_prev = rk
        right = torch.zeros(rank, q, dtype=F64)
        right[:r_prev] = rest.reshape(r_prev, q)
        model._set_params(left, cores, right)
        # Each truncated SVD discards an orthogonal part, so the relative Frobenius error of the
        # whole control tensor is sqrt(Σ discarded σ² / ||T||²): say so instead of hiding it.
        rel = math.sqrt(discarded / total) if total > 0 else 0.0
        if rel > 1e-10:
            warnings.warn(
                f"from_dense: the control tensor has TT rank > {rank}; truncation discards "
                f"{rel:.3g} of its norm (relative Frobenius error), so the TT model is approximate",
                UserWarning,
                stacklevel=2,
            )
        return model

    @classmethod
    def from_robot(
        cls,
        robot: Any,
        outputs: str = "position",
        *,
        rank: int = 4,
        tool: Any = None,
        dtype: torch.dtype | None = None,
    ) -> TensorTrainKBMap:
        """The exact nominal model of a serial chain, as cores (the prior for calibration).

        Walks the chain's frames: fixed transforms accumulate into the next joint's origin
        ``O_k``; joint ``k`` becomes ``O_k · Rot(axis_k, θ)`` (or ``O_k · Trans(axis_k u)``) as
        cores; the transform after the last joint goes into the right boundary. Geometry is
        taken from pytorch-kinematics' own offsets (parsed in float32 by pk, so compare against
        the pk chain, not the URDF text).

        Args:
            robot: a :class:`kbmap_torch.robots.Robot` or a ``pytorch_kinematics.SerialChain``.
            outputs: ``"position"`` (3 outputs, the end-link origin or ``tool``), ``"pose"``
                (12 outputs), or ``"points"`` (``tool (n, 3)`` points in the end frame,
                ``3 n`` outputs).
            rank: ≥ 4; extra bond dimensions are zero.
            tool: ``(3,)`` (position) or ``(n, 3)`` (points) tool point(s) in the end frame.
            dtype: the module's dtype (default: the default dtype).
        """
        if outputs not in ("position", "pose", "points"):
            raise ValueError(f"outputs must be 'position', 'pose' or 'points', got {outputs!r}")
        if rank < 4:
            raise ValueError(f"from_robot needs rank >= 4 (a rigid transform is 4x4), got {rank}")
        chain, types, lower, upper = _chain_and_types(robot)
        frames = chain._serial_frames
        statics = chain._static_offsets.to(F64)
        codes = tuple("prismatic" if t == "prismatic" else "revolute" for t in types)
        # A prismatic joint's feature s maps its range to [-1, 1]; without finite limits (pk
        # reports (0, 0) or ±inf) fall back to (0, 1) m, as KBMapLayer does.
        plims = []
        for k, t in enumerate(codes):
            if t == "prismatic":
                lo, hi = float(lower[k]), float(upper[k])
                ok = math.isfinite(lo) and math.isfinite(hi) and hi > lo
                plims.append((lo, hi) if ok else (0.0, 1.0))
        if tool is None:
            tools = torch.zeros(1, 3, dtype=F64)
        else:
            tools = as_float_tensor(tool, "tool").to(F64).reshape(-1, 3)
        if outputs == "position":
            if tools.shape[0] != 1:
                raise ValueError(
                    f"tool: expected shape (3,) for outputs='position', got {tuple(tools.shape)}"
                )
            out, layout = 3, "vector"
        elif outputs == "pose":
            if tool is not None:
                raise ValueError(
                    "tool: not used with outputs='pose' (append it to the chain instead)"
                )
            out, layout = POSE_FEATURES, "pose"
        else:
            out, layout = 3 * tools.shape[0], "points"
        model = cls(
            codes, out, rank=rank, prismatic_limits=plims or None, layout=layout, dtype=dtype
        )
        acc = torch.eye(4, dtype=F64)
        cores: list[Tensor] = []
        j_pri = 0
        for f in frames:
            acc = acc @ statics[chain.frame_to_idx[f.name]]
            jt = f.joint.joint_type
            if jt == "fixed":
                continue
            if len(cores) >= len(codes):
                raise ValueError("from_robot: the chain has more movable joints than joint_types")
            kind = codes[len(cores)]
            if (jt == "prismatic") != (kind == "prismatic"):
                raise ValueError(
                    f"from_robot: joint {f.joint.name!r} is {jt} but joint_types says {kind}"
                )
            if kind == "prismatic":
                lo, hi = model.prismatic_limits[j_pri]
                j_pri += 1
                jc = _joint_cores(f.joint.axis, kind, (lo + hi) / 2, (hi - lo) / 2)
            else:
                jc = _joint_cores(f.joint.axis, kind, 0.0, 1.0)
            cores.append(torch.einsum("ab,jbc->jac", acc, jc))
            acc = torch.eye(4, dtype=F64)
        if len(cores) != len(codes):
            raise ValueError(
                f"from_robot: found {len(cores)} movable joints, joint_types has {len(codes)}"
            )
        t_end = acc
        left = torch.zeros(3, rank, dtype=F64)
        left[:, :3] = torch.eye(3, dtype=F64)
        if layout == "pose":
            right4 = t_end
        else:
            pts = torch.cat([tools.T, torch.ones(1, tools.shape[0], dtype=F64)], dim=0)  # (4, n)
            right4 = t_end @ pts
        right = torch.zeros(rank, right4.shape[1], dtype=F64)
        right[:4] = right4
        big = []
        for g in cores:
            gg = torch.zeros(g.shape[0], rank, rank, dtype=F64)
            gg[:, :4, :4] = g
            big.append(gg)
        model._set_params(left, big, right)
        return model

    @classmethod
    def from_geometry(
        cls,
        geometry: ChainGeometry,
        *,
        left: Tensor | None = None,
        points: Tensor | None = None,
        origins: Tensor | None = None,
        prismatic_scale: Tensor | None = None,
        rank: int = 4,
        dtype: torch.dtype | None = None,
    ) -> TensorTrainKBMap:
        """The exact TT model of a (possibly perturbed) rigid chain with a base frame and points.

        ``f(θ) = left · O_1 J_1(θ_1) ⋯ O_d J_d(θ_d) · T_end · [points; 1]``.

        Args:
            geometry: the chain (:func:`chain_geometry`).
            left: ``(3, 4)`` output rows of the base transform (default ``[I | 0]``).
            points: ``(3,)`` one tool point (``layout="vector"``, 3 outputs) or ``(n, 3)``
                points of the end body (``layout="points"``, ``3 n`` outputs); default the
                end-frame origin.
            origins, prismatic_scale: as :meth:`ChainGeometry.cores`.
            rank: ≥ 4.
            dtype: the module's dtype (default: the default dtype).
        """
        lft = torch.eye(3, 4, dtype=F64) if left is None else as_float_tensor(left, "left").to(F64)
        if tuple(lft.shape) != (3, 4):
            raise ValueError(f"left: expected shape (3, 4), got {tuple(lft.shape)}")
        if points is None:
            pts, layout = torch.zeros(1, 3, dtype=F64), "vector"
        else:
            pts = as_float_tensor(points, "points").to(F64)
            layout = "vector" if pts.dim() == 1 else "points"
            pts = pts.reshape(-1, 3)
        if layout == "vector" and pts.shape[0] != 1:
            raise ValueError(f"points: expected (3,) or (n, 3), got {tuple(pts.shape)}")
        cores = geometry.cores(
            None if origins is None else origins.detach().to(F64),
            None if prismatic_scale is None else prismatic_scale.detach().to(F64),
            rank=rank,
        )
        model = cls(
            geometry.joint_types,
            3 * pts.shape[0],
            rank=rank,
            prismatic_limits=list(geometry.prismatic_limits) or None,
            layout=layout,
            dtype=dtype,
        )
        left_r = torch.zeros(3, rank, dtype=F64)
        left_r[:, :4] = lft
        hom = torch.cat([pts.T, torch.ones(1, pts.shape[0], dtype=F64)], dim=0)  # (4, n)
        right = torch.zeros(rank, pts.shape[0], dtype=F64)
        right[:4] = geometry.end.to(F64) @ hom
        model._set_params(left_r, cores, right)
        return model

    # ------------------------------------------------------------------ fitting
    def fit(
        self,
        theta: Tensor,
        target: Tensor,
        *,
        prior: TensorTrainKBMap | None = None,
        ridge: float = 0.0,
        restarts: int | None = None,
        max_iterations: int = 200,
        als_sweeps: int = 0,
        init: str = "auto",
        tol: float | None = None,
        generator: torch.Generator | None = None,
        sample_weight: Tensor | None = None,
    ) -> TTFitReport:
        r"""Nonlinear least squares for all cores and boundaries, in float64; writes the result.

        Minimises ``Σ_j w_j ||f(θ_j) - y_j||² + λ · P(cores)`` where, with a ``prior``,
        ``P = Σ_k ||G_k - G_k^prior||²_F`` (the boundaries, i.e. the output frame and the tool
        point(s), stay free: calibration toward a nominal model), and without one
        ``P = ||all parameters||²`` (weight decay, balanced across the train).

        Each start: optional ALS sweeps (each core, then the boundaries, solved exactly with the
        others fixed), then Levenberg-Marquardt on all parameters with the analytic parameter
        Jacobian, the step ``δ = -(JᵀJ + λD + μI)⁻¹ (Jᵀe + λD(x - x_prior))`` (Nielsen's damping
        update; without a prior each accepted step is followed by a norm-balancing gauge move).
        Starts race: each gets up to 60 LM iterations, the one with the lowest objective then
        continues to ``max_iterations``; the race stops as soon as one start reaches ``tol``.

        Measured (noise-free positions, samples uniform in the joint limits, 16 random rigid
        starts of ≤ 150 LM iterations each; exact = whole-range max error ≤ 2e-9 m): iiwa14
        from 120 samples 14/16 starts exact (7/16 with 4 ALS sweeps first, so ALS is off by
        default: it drives starts into "swamps" where LM crawls), panda 120: 15/16, a random
        6R chain 120: 16/16, 9R 240: 10/16, 10R 300: 11/16.

        Args:
            theta: ``(m, n_joints)`` joint values.
            target: ``(m, out_features)`` observations.
            prior: a :class:`TensorTrainKBMap` of the same joint layout and rank (any output
                layout) whose cores the fit is pulled toward.
            ridge: λ ≥ 0 (in target units², like :meth:`KBMapLayer.fit_exact`).
            restarts: starts to try (default 8 without a prior, 1 with one). Start 0 is
                ``init``; further starts are random rigid chains.
            max_iterations: Levenberg-Marquardt iterations per start.
            als_sweeps: ALS sweeps before LM (left-to-right plus right-to-left counts as one;
                default 0, see above).
            init: ``"auto"`` (``"prior"`` if a prior is given else ``"rigid"``), ``"rigid"``
                (random rigid chains turned into cores), ``"random"`` (Gaussian cores),
                ``"prior"`` or ``"current"`` (this module's parameters).
            tol: train RMSE (target units) counted as an exact fit; default
                ``1e-9 · RMS(target)``.
            generator: a seeded ``torch.Generator`` for the random starts (deterministic).
            sample_weight: ``(m,)`` non-negative weights.

        Returns:
            A :class:`TTFitReport`.
        """
        t0 = time.perf_counter()
        th = as_float_tensor(theta, "theta").to(F64).cpu()
        if th.dim() != 2 or th.shape[1] != self.n_joints:
            raise ValueError(f"theta: expected shape (m, {self.n_joints}), got {tuple(th.shape)}")
        y = as_float_tensor(target, "target").to(F64).cpu()
        if y.dim() != 2 or y.shape[1] != self.out_features:
            raise ValueError(
                f"target: expected shape (m, {self.out_features}), got {tuple(y.shape)}"
            )
        if y.shape[0] != th.shape[0]:
            raise ValueError(f"theta has {th.shape[0]} samples but target has {y.shape[0]}")
        if th.shape[0] == 0:
            raise ValueError("cannot fit from 0 samples")
        check_finite(th, "theta")
        check_finite(y, "target")
        if not (isinstance(ridge, (int, float)) and not isinstance(ridge, bool)) or not (
            math.isfinite(ridge) and ridge >= 0
        ):
            raise ValueError(f"ridge must be a finite float >= 0, got {ridge!r}")
        if init not in _INITS:
            raise ValueError(f"unknown init {init!r}; expected one of {_INITS}")
        if not isinstance(max_iterations, int) or max_iterations < 0:
            raise ValueError(f"max_iterations must be an int >= 0, got {max_iterations!r}")
        if not isinstance(als_sweeps, int) or als_sweeps < 0:
            raise ValueError(f"als_sweeps must be an int >= 0, got {als_sweeps!r}")
        prior_cores: list[Tensor] | None = None
        if prior is not None:
            if not isinstance(prior, TensorTrainKBMap):
                raise ValueError(f"prior: expected a TensorTrainKBMap, got {type(prior).__name__}")
            if prior.joint_types != self.joint_types or prior.rank != self.rank:
                raise ValueError(
                    f"prior has joints {prior.joint_codes!r} / rank {prior.rank}, this model "
                    f"{self.joint_codes!r} / rank {self.rank}"
                )
            if prior.prismatic_limits != self.prismatic_limits:
                raise ValueError(
                    f"prior has prismatic_limits {prior.prismatic_limits}, this model {self.prismatic_limits}"
                )
            prior_cores = [c.detach().to(F64).cpu() for c in prior.cores]
        if init == "auto":
            init = "prior" if prior is not None else "rigid"
        if init == "prior" and prior is None:
            raise ValueError("init='prior' needs a prior")
        if restarts is None:
            restarts = 1 if init in ("prior", "current") else 8
        if not isinstance(restarts, int) or restarts < 1:
            raise ValueError(f"restarts must be an int >= 1, got {restarts!r}")
        sw = None
        if sample_weight is not None:
            sw = as_float_tensor(sample_weight, "sample_weight").to(F64).cpu().reshape(-1)
            if sw.shape[0] != th.shape[0]:
                raise ValueError(
                    f"sample_weight: expected {th.shape[0]} weights, got {sw.shape[0]}"
                )
            check_finite(sw, "sample_weight")
            if bool((sw < 0).any()):
                raise ValueError("sample_weight: weights must be non-negative")
            if not bool((sw > 0).any()):
                raise ValueError("sample_weight: all weights are zero")

        problem = _Problem(self, th, y, sw, prior_cores, float(ridge))
        tol_eff = float(tol) if tol is not None else 1e-9 * problem.scale
        if not (math.isfinite(tol_eff) and tol_eff >= 0):
            raise ValueError(f"tol must be a finite float >= 0, got {tol!r}")

        with _single_thread():
            return self._fit_starts(
                problem, prior, init, restarts, als_sweeps, max_iterations, tol_eff, generator, t0
            )

    def _fit_starts(
        self,
        problem: _Problem,
        prior: TensorTrainKBMap | None,
        init: str,
        restarts: int,
        als_sweeps: int,
        max_iterations: int,
        tol_eff: float,
        gen: torch.Generator | None,
        t0: float,
    ) -> TTFitReport:
        # Race the starts: each gets a short probe budget; the best (lowest objective) then
        # continues to max_iterations. Good starts converge quadratically within the probe;
        # starts in a "swamp" crawl and are left behind.
        probe = min(max_iterations, 60)
        runs: list[_LM] = []
        results: list[_StartResult] = []
        for i in range(restarts):
            kind = init if i == 0 else "rigid"
            if kind == "prior":
                assert prior is not None
                x0 = problem.start_from(prior, boundaries=True)
            elif kind == "current":
                x0 = problem.start_from(self)
            else:
                x0 = problem.random_start(kind, gen)
            if als_sweeps > 0:
                x0 = problem.als(x0, als_sweeps)
            run = _LM(problem, x0, tol_eff)
            run.run(probe)
            runs.append(run)
            results.append(run.result())
            if results[-1].weighted_rmse <= tol_eff:
                break
        best_i = min(range(len(runs)), key=lambda i: results[i].objective)
        if results[best_i].weighted_rmse > tol_eff and not runs[best_i].done:
            runs[best_i].run(max_iterations - probe)
            results[best_i] = runs[best_i].result()
        best = results[best_i]
        left, cores, right = problem.unpack(best.x, unscale=True)
        self._set_params(left, cores, right)
        return TTFitReport(
            converged=best.converged,
            reached_tol=best.weighted_rmse <= tol_eff,
            tol=tol_eff,
            train_rmse=best.rmse,
            train_max_error=best.max_error,
            objective=best.objective,
            ridge=problem.ridge,
            restarts_tried=len(results),
            best_restart=best_i,
            restart_rmse=tuple(r.rmse for r in results),
            restart_objective=tuple(r.objective for r in results),
            iterations=best.iterations,
            total_iterations=sum(r.iterations for r in runs),
            stop_reason=best.reason,
            n_samples=problem.m,
            n_parameters=self.num_parameters,
            time_s=time.perf_counter() - t0,
        )


# ============================================================================== the solver
@dataclass
class _StartResult:
    x: Tensor
    objective: float
    rmse: float
    weighted_rmse: float
    max_error: float
    iterations: int
    reason: str
    converged: bool


class _Problem:
    """One least-squares problem in float64, on targets scaled to unit RMS.

    Scaling the targets by ``1/s`` only scales the left boundary (``f = L C ⋯ R``), so the cores
    and the ridge penalty on them are unchanged; λ is converted to ``λ / s²``.
    """

    def __init__(
        self,
        model: TensorTrainKBMap,
        theta: Tensor,
        target: Tensor,
        sample_weight: Tensor | None,
        prior_cores: list[Tensor] | None,
        ridge: float,
    ) -> None:
        self.model = model
        self.m = theta.shape[0]
        self.scale = float(target.pow(2).mean().sqrt().clamp_min(1e-300))
        self.y = model._from_out(target / self.scale)  # (m, p, q)
        self.sqrt_w = None if sample_weight is None else sample_weight.sqrt()
        center = model.prismatic_center.to(F64).cpu()
        half = model.prismatic_half.to(F64).cpu()
        self.phis = model._joint_features(theta, center, half)
        self.p, self.q, self.r = model._p, model._q, model.rank
        self.sizes = model.sizes
        shapes = [(self.p, self.r)] + [(n, self.r, self.r) for n in self.sizes] + [(self.r, self.q)]
        self.shapes = shapes
        self.numels = [math.prod(s) for s in shapes]
        self.offsets = [0]
        for n in self.numels:
            self.offsets.append(self.offsets[-1] + n)
        self.n_params = self.offsets[-1]
        self.ridge = ridge
        self.lam = ridge / self.scale**2
        # Penalised entries and their prior values.
        self.pen = torch.zeros(self.n_params, dtype=F64)
        self.x_prior = torch.zeros(self.n_params, dtype=F64)
        if prior_cores is not None:
            self.pen[self.offsets[1] : self.offsets[-2]] = 1.0
            self.x_prior[self.offsets[1] : self.offsets[-2]] = torch.cat(
                [c.reshape(-1) for c in prior_cores]
            )
        else:
            self.pen[:] = 1.0
        self.has_prior = prior_cores is not None

    # --------------------------------------------------------------- packing
    def pack(self, left: Tensor, cores: Sequence[Tensor], right: Tensor) -> Tensor:
        return torch.cat([left.reshape(-1)] + [c.reshape(-1) for c in cores] + [right.reshape(-1)])

    def unpack(self, x: Tensor, unscale: bool = False) -> tuple[Tensor, list[Tensor], Tensor]:
        parts = [
            x[a:b].view(s)
            for a, b, s in zip(self.offsets[:-1], self.offsets[1:], self.shapes, strict=True)
        ]
        left = parts[0] * (self.scale if unscale else 1.0)
        return left, parts[1:-1], parts[-1]

    def start_from(self, model: TensorTrainKBMap, boundaries: bool = False) -> Tensor:
        """Start at ``model``'s parameters; with ``boundaries`` (or another output layout) keep
        only its cores and solve the boundaries linearly (a prior's output frame and tool point
        are not this data's)."""
        left, cores, right = model._params64()
        if (
            boundaries
            or model.layout != self.model.layout
            or model.out_features != self.model.out_features
        ):
            left = torch.zeros(self.p, self.r, dtype=F64)
            right = torch.zeros(self.r, self.q, dtype=F64)
            right[-1 if self.r < 4 else 3] = 1.0
            x = self.pack(left, cores, right)
            return self._fit_boundaries(x, fresh=True)
        return self.pack(left / self.scale, cores, right)

    def random_start(self, kind: str, gen: torch.Generator | None) -> Tensor:
        r, d = self.r, len(self.sizes)
        cores = []
        if r < 4:  # a rigid transform needs rank 4
            kind = "random"
        if kind == "random":
            for n in self.sizes:
                cores.append(torch.randn(n, r, r, generator=gen, dtype=F64) / math.sqrt(n * r))
        else:
            # A random rigid chain: random joint frames, link lengths such that the end point
            # moves over ~unit RMS (the targets are scaled to unit RMS).
            link = 1.0 / math.sqrt(d)
            for n in self.sizes:
                o = torch.eye(4, dtype=F64)
                o[:3, :3] = _random_rotation(gen)
                o[:3, 3] = torch.randn(3, generator=gen, dtype=F64) * link
                kind_k = "revolute" if n == 3 else "prismatic"
                jc = _joint_cores(torch.tensor([0.0, 0.0, 1.0], dtype=F64), kind_k, 0.0, link)
                g = torch.zeros(n, r, r, dtype=F64)
                g[:, :4, :4] = torch.einsum("ab,jbc->jac", o, jc)
                if r > 4:
                    # Extra bond dimensions: small random couplings (exactly zero ones would be
                    # a saddle: no gradient ever reaches them).
                    extra = 0.1 * torch.randn(n, r, r, generator=gen, dtype=F64)
                    extra[:, :4, :4] = 0.0
                    g = g + extra
                cores.append(g)
        left = torch.zeros(self.p, r, dtype=F64)
        right = torch.randn(r, self.q, generator=gen, dtype=F64) * 0.3
        right[4:] *= 0.3
        right[min(3, r - 1)] = 1.0  # the homogeneous coordinate of the tool point(s)
        x = self.pack(left, cores, right)
        return self._fit_boundaries(x, fresh=True)

    # --------------------------------------------------------------- residuals
    def _weighted(self, rows: Tensor) -> Tensor:
        """Apply sqrt sample weights to ``(m, ...)`` rows."""
        if self.sqrt_w is None:
            return rows
        return rows * self.sqrt_w.view((-1,) + (1,) * (rows.dim() - 1))

    def residual(self, x: Tensor) -> Tensor:
        left, cores, right = self.unpack(x)
        val = _evaluate(left, cores, right, self.phis)
        return self._weighted(val - self.y).reshape(-1)

    def residual_and_jacobian(self, x: Tensor) -> tuple[Tensor, Tensor]:
        left, cores, right = self.unpack(x)
        ls, ws = _states(left, cores, right, self.phis)
        m, p, q = self.m, self.p, self.q
        val = torch.einsum("bpa,bqa->bpq", ls[0], ws[0])
        e = self._weighted(val - self.y).reshape(-1)
        blocks = []
        # dM[b,p,q]/dL[p',a] = δ_pp' W_0[b,q,a]
        eye_p = torch.eye(p, dtype=F64)
        blocks.append(torch.einsum("xy,bqa->bxqya", eye_p, ws[0]).reshape(m * p * q, -1))
        for k in range(len(cores)):
            blocks.append(_core_design(ls[k], self.phis[k], ws[k + 1]))
        # dM[b,p,q]/dR[c,q'] = δ_qq' l_d[b,p,c]
        eye_q = torch.eye(q, dtype=F64)
        blocks.append(torch.einsum("bpc,xy->bpxcy", ls[-1], eye_q).reshape(m * p * q, -1))
        jac = torch.cat(blocks, dim=1)
        if self.sqrt_w is not None:
            jac = jac * self.sqrt_w.repeat_interleave(p * q)[:, None]
        return e, jac

    def objective(self, x: Tensor, e: Tensor | None = None) -> float:
        if e is None:
            e = self.residual(x)
        pen = (
            self.lam * float((self.pen * (x - self.x_prior)).pow(2).sum()) if self.lam > 0 else 0.0
        )
        return float(e.pow(2).sum()) + pen

    def errors(self, x: Tensor) -> tuple[float, float, float]:
        """Train RMSE, max error (both unweighted) and weighted RMSE, in target units.

        The weighted RMSE is ``sqrt(Σ w_j ||e_j||² / (out · Σ w_j))`` (the fitted objective's
        data term, normalised); it equals the RMSE without sample weights.
        """
        left, cores, right = self.unpack(x)
        val = _evaluate(left, cores, right, self.phis)
        res = self.model._to_out(val - self.y) * self.scale  # (m, out)
        rmse = float(res.pow(2).mean().sqrt())
        maxe = float(res[:, :3].norm(dim=1).max()) if res.shape[1] >= 3 else float(res.abs().max())
        if self.sqrt_w is None:
            return rmse, maxe, rmse
        w = self.sqrt_w.pow(2)
        wsum = float(w.sum())
        wrmse = (
            math.sqrt(float((w[:, None] * res.pow(2)).sum()) / (res.shape[1] * wsum))
            if wsum > 0
            else 0.0
        )
        return rmse, maxe, wrmse

    # --------------------------------------------------------------- linear sub-problems
    def _solve_block(
        self, a: Tensor, b: Tensor, x_old: Tensor, pen: Tensor, x_pri: Tensor
    ) -> Tensor:
        """``min ||a z - b||² + λ ||pen (z - x_pri)||² + ε ||z - x_old||²`` (ε keeps it solvable)."""
        h = a.T @ a
        g = a.T @ b
        lam = self.lam
        reg = lam * pen
        eps = 1e-12 * float(h.diagonal().abs().max().clamp_min(1e-300))
        h = h + torch.diag(reg + eps)
        g = g + reg * x_pri + eps * x_old
        sol, info = torch.linalg.cholesky_ex(h)
        if int(info) != 0:
            return torch.linalg.lstsq(h, g[:, None]).solution[:, 0]
        return torch.cholesky_solve(g[:, None], sol)[:, 0]

    def _fit_boundaries(self, x: Tensor, fresh: bool = False) -> Tensor:
        """Solve the left then the right boundary exactly with the cores fixed (alternating twice)."""
        for _ in range(2 if fresh else 1):
            x = self._solve_left(x)
            x = self._solve_right(x)
        return x

    def _solve_left(self, x: Tensor) -> Tensor:
        left, cores, right = self.unpack(x)
        _, ws = _states(left, cores, right, self.phis)
        m, p, q = self.m, self.p, self.q
        a = torch.einsum("xy,bqa->bxqya", torch.eye(p, dtype=F64), ws[0]).reshape(m * p * q, -1)
        a = self._weighted_rows(a)
        b = self._weighted(self.y).reshape(-1)
        sl = slice(self.offsets[0], self.offsets[1])
        x = x.clone()
        x[sl] = self._solve_block(a, b, x[sl], self.pen[sl], self.x_prior[sl])
        return x

    def _solve_right(self, x: Tensor) -> Tensor:
        left, cores, right = self.unpack(x)
        ls, _ = _states(left, cores, right, self.phis)
        m, p, q = self.m, self.p, self.q
        a = torch.einsum("bpc,xy->bpxcy", ls[-1], torch.eye(q, dtype=F64)).reshape(m * p * q, -1)
        a = self._weighted_rows(a)
        b = self._weighted(self.y).reshape(-1)
        sl = slice(self.offsets[-2], self.offsets[-1])
        x = x.clone()
        x[sl] = self._solve_block(a, b, x[sl], self.pen[sl], self.x_prior[sl])
        return x

    def _weighted_rows(self, a: Tensor) -> Tensor:
        if self.sqrt_w is None:
            return a
        return a * self.sqrt_w.repeat_interleave(self.p * self.q)[:, None]

    def als(self, x: Tensor, sweeps: int) -> Tensor:
        """Alternating least squares: each core solved exactly with the others fixed."""
        d = len(self.sizes)
        b = self._weighted(self.y).reshape(-1)
        for _ in range(sweeps):
            for order in (range(d), range(d - 1, -1, -1)):
                for k in order:
                    left, cores, right = self.unpack(x)
                    ls, ws = _states(left, cores, right, self.phis)
                    a = self._weighted_rows(_core_design(ls[k], self.phis[k], ws[k + 1]))
                    sl = slice(self.offsets[k + 1], self.offsets[k + 2])
                    x = x.clone()
                    x[sl] = self._solve_block(a, b, x[sl], self.pen[sl], self.x_prior[sl])
                    if not self.has_prior:
                        x = self._balance(x)
                x = self._fit_boundaries(x)
        return x

    def _balance(self, x: Tensor) -> Tensor:
        """Rescale cores and boundaries to equal norms (a gauge move: f is unchanged)."""
        left, cores, right = self.unpack(x)
        norms = [left.norm()] + [c.norm() for c in cores] + [right.norm()]
        if any(float(n) == 0.0 or not math.isfinite(float(n)) for n in norms):
            return x
        logs = torch.stack([n.log() for n in norms])
        target = logs.mean()
        factors = (target - logs).exp()
        parts = (
            [left * factors[0]]
            + [c * f for c, f in zip(cores, factors[1:-1], strict=True)]
            + [right * factors[-1]]
        )
        return self.pack(parts[0], parts[1:-1], parts[-1])

    # --------------------------------------------------------------- Levenberg-Marquardt
    def gradient(self, x: Tensor, e: Tensor, jac: Tensor) -> Tensor:
        return jac.T @ e + self.lam * self.pen * (x - self.x_prior)


class _LM:
    """A resumable Levenberg-Marquardt run on ``||e(x)||² + λ ||pen ⊙ (x - x_prior)||²``.

    Step (Nielsen's damping update, μ I damping because the TT gauge makes ``JᵀJ`` singular):
    ``(JᵀJ + λ diag(pen) + μ I) δ = -(Jᵀe + λ pen ⊙ (x - x_prior))``; accept when the gain
    ratio ``ρ = actual / predicted decrease > 0``.
    """

    def __init__(self, problem: _Problem, x: Tensor, tol: float) -> None:
        self.pb = problem
        self.x = x
        self.floor = (tol / problem.scale) ** 2 * problem.m * problem.model.out_features * 1e-2
        self.e, self.jac = problem.residual_and_jacobian(x)
        self.cost = problem.objective(x, self.e)
        self.mu = -1.0
        self.nu = 2.0
        self.iterations = 0
        self.reason = "max_iterations"
        self.done = False
        self._n_small = 0

    def run(self, n: int) -> None:
        pb = self.pb
        pen_l = pb.lam * pb.pen
        eye = torch.eye(pb.n_params, dtype=F64)
        for _ in range(n):
            if self.done:
                return
            g = pb.gradient(self.x, self.e, self.jac)
            if self.cost <= self.floor:
                self.reason, self.done = "residual_floor", True
                return
            if float(g.abs().max()) <= 1e-13 * max(1.0, self.cost):
                self.reason, self.done = "gtol", True
                return
            h = self.jac.T @ self.jac + torch.diag(pen_l)
            if self.mu < 0:
                self.mu = 1e-3 * float(h.diagonal().max())
            self.iterations += 1
            while True:
                chol, info = torch.linalg.cholesky_ex(h + self.mu * eye)
                if int(info) == 0:
                    delta = -torch.cholesky_solve(g[:, None], chol)[:, 0]
                    x_new = self.x + delta
                    e_new = pb.residual(x_new)
                    cost_new = pb.objective(x_new, e_new)
                    # predicted decrease of the objective (no 1/2 factor): -2 δᵀg - δᵀHδ
                    pred = float(-2.0 * (delta @ g) - delta @ (h @ delta))
                    actual = self.cost - cost_new
                    rho = actual / pred if pred > 0 else -1.0
                    if rho > 0 and math.isfinite(cost_new):
                        break
                self.mu *= self.nu
                self.nu *= 2.0
                if self.mu > 1e30:
                    self.reason, self.done = "damping", True
                    return
            self.mu *= max(1.0 / 3.0, 1.0 - (2.0 * rho - 1.0) ** 3)
            self.nu = 2.0
            small_step = float(delta.norm()) <= 1e-12 * (float(self.x.norm()) + 1e-12)
            small_change = actual <= 1e-12 * self.cost
            if not pb.has_prior:
                # Gauge move (f unchanged, weight decay not increased): equal norms along the
                # train keep JᵀJ well scaled; measured 14/16 vs 12/16 exact recoveries (7R).
                x_new = pb._balance(x_new)
                cost_new = pb.objective(x_new)
            self.x, self.cost = x_new, cost_new
            self.e, self.jac = pb.residual_and_jacobian(self.x)
            self._n_small = self._n_small + 1 if (small_step or small_change) else 0
            if self._n_small >= 3:
                self.reason, self.done = "ftol", True
                return

    def result(self) -> _StartResult:
        pb = self.pb
        rmse, maxe, wrmse = pb.errors(self.x)
        # Converged: stopped at a stationary point or at the residual floor. For "ftol" (three
        # negligible steps in a row) and "damping" also require a small gradient, so that a
        # crawl does not count.
        converged = self.reason in ("residual_floor", "gtol")
        if self.reason in ("ftol", "damping"):
            g = pb.gradient(self.x, self.e, self.jac)
            converged = float(g.abs().max()) <= 1e-6 * max(1.0, math.sqrt(self.cost))
        return _StartResult(
            x=self.x,
            objective=self.cost * pb.scale**2,
            rmse=rmse,
            weighted_rmse=wrmse,
            max_error=maxe,
            iterations=self.iterations,
            reason=self.reason,
            converged=converged,
        )


# ============================================================================== benchmark
def benchmark_rows(model: TensorTrainKBMap, theta: Tensor, *, repeats: int = 5) -> dict[str, float]:
    """Median throughput (samples/s) of ``forward`` and ``forward_and_jacobian`` on ``theta``.

    ``theta (B, d)`` in the model's dtype; timed with :func:`kbmap_torch.benchmarks.time_call`
    (under ``torch.no_grad()``).
    """
    from .benchmarks import time_call

    t = theta.to(model.dtype)
    n = t.shape[0]
    fwd = time_call(lambda: model.forward(t), repeats=repeats, min_time=0.0)
    jac = time_call(lambda: model.forward_and_jacobian(t), repeats=repeats, min_time=0.0)
    return {"forward": fwd.rate(n), "jacobian": jac.rate(n)}
