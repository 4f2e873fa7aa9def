r"""Tensor-train contractions: the value, the joint Jacobian and the fit's states and designs.

``f(θ) = L · C_1(θ_1) ⋯ C_d(θ_d) · R`` with ``C_k(θ_k) = Σ_j φ_j(θ_k) G_k[j]``. The fast path
(:func:`_evaluate_fast`, used by :class:`~kbmap_torch.TensorTrainKBMap`'s forward and Jacobian) is
batch-last: one right-to-left sweep of ``(n r, r) @ (r, q B)`` GEMMs, plus a left-to-right
sweep for ``∂f/∂θ``; cost ``O(d n r² q B)`` (``O(d n r² (p + q) B)`` with the Jacobian). The
batch-first reference (:func:`_evaluate`, :func:`_states`, :func:`_core_design`) is what the fit
uses and what the fast path is tested against.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import Tensor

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
