"""The block backend: value and Jacobian for large batches, without a small-inner-dimension GEMM.

The joints are cut into blocks ``D`` of at most 3 (``EvalConstants.blocks``, ``d >= 6``). For
each block, the Khatri-Rao features ``F_C (N_C, B)`` of the *other* joints (a prefix product
times a suffix product) contract ``G`` permuted to ``(N_C, N_D · out)`` in one GEMM with
``K = N_C ≥ 81``; the block's value and derivative rows ``[F_D; F_D'] (1 + |D|, N_D)`` then
finish value and ``∂f/∂θ_D``. Cost: one ``B · N · out`` GEMM per block (3 for d = 7). The
few-kernel backend's two GEMMs are fewer flops, but one has ``K = 27`` (d = 7) and runs at a
markedly lower rate, and its ``(B, 81, out)`` intermediate needs a ``(4, 81, out)``-per-sample
contraction that ``bmm`` runs slowly. The measured gain: ``scripts/bench_core.py``
("KB-Map (dense block)" rows, docs/benchmarks.md).

The batch is processed in chunks of ``chunk`` samples (default :data:`BLOCK_CHUNK`) so the
intermediates (``(243, chunk)`` features, ``(chunk, N_D · out)`` GEMM outputs) stay in cache and
their allocations are reused. The finishing contraction is a ``bmm`` for a block of
``N_D > 9`` control points; small blocks (``N_D ≤ 9``, where ``bmm`` of ``(1 + |D|, N_D) @
(N_D, out)`` matrices is dispatch-bound) are finished in the feature-major layout by ``N_D``
fused multiply-adds over the contiguous batch dimension.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

from ._common import TABLE_COLS, EvalConstants, features_x, kr_t

__all__ = ["BLOCK_CHUNK", "contract_blocks"]

# Samples per chunk (intermediates cache resident; measured at B = 10 000).
BLOCK_CHUNK = 1024
# Blocks with at most this many control points are finished by fused multiply-adds, not bmm.
_FMA_MAX_ND = 9


def _block_nets(net: Tensor, c: EvalConstants) -> list[Tensor]:
    """Per block: ``G`` permuted to ``(N_C, N_D · out)``, or its transpose (small blocks)."""
    assert c.blocks is not None
    d, out = len(c.sizes), net.shape[1]
    g = net.view(*c.sizes, out)
    nets = []
    for lo, hi in c.blocks:
        n_d = math.prod(c.sizes[lo:hi])
        g_perm = g.permute([*range(lo), *range(hi, d), *range(lo, hi), d])
        g_perm = g_perm.reshape(-1, n_d * out)
        nets.append(g_perm if n_d > _FMA_MAX_ND else g_perm.T.contiguous())
    return nets


def _prefix_suffix(
    phis: list[Tensor], c: EvalConstants
) -> tuple[dict[int, Tensor], dict[int, Tensor]]:
    """Khatri-Rao products ``F_[0, lo)`` and ``F_[hi, d)`` at the block edges (feature-major)."""
    assert c.blocks is not None
    d = len(c.sizes)
    starts = {lo for lo, _ in c.blocks}
    ends = {hi for _, hi in c.blocks}
    prefix: dict[int, Tensor] = {}
    suffix: dict[int, Tensor] = {}
    acc: Tensor | None = None
    for k in range(max(starts)):
        acc = phis[k] if acc is None else kr_t(acc, phis[k])
        if k + 1 in starts:
            prefix[k + 1] = acc  # F_[0, k] (rows, chunk)
    acc = None
    for k in range(d - 1, min(ends) - 1, -1):
        acc = phis[k] if acc is None else kr_t(phis[k], acc)
        if k in ends:
            suffix[k] = acc  # F_[k, d)
    return prefix, suffix


def contract_blocks(
    net: Tensor, c: EvalConstants, theta: Tensor, with_jacobian: bool, chunk: int | None = None
) -> tuple[Tensor, Tensor | None]:
    """``net (N, out)``, ``theta (B, d)`` -> value ``(B, out)`` and the Jacobian ``(B, out, d)``
    (computed whether asked or not: the backend serves Jacobian batches); ``chunk`` samples at a
    time (default :data:`BLOCK_CHUNK`)."""
    assert c.blocks is not None
    bsz, d, out = theta.shape[0], len(c.sizes), net.shape[1]
    step = BLOCK_CHUNK if chunk is None else max(1, int(chunk))
    nets = _block_nets(net, c)
    x = features_x(theta, c)
    # Results are written chunk by chunk into batch-major outputs (one transposing copy).
    value_out = theta.new_empty(bsz, out)
    jac_out = theta.new_empty(bsz, d, out)
    for s0 in range(0, bsz, step):
        xc = x[s0 : s0 + step]
        bc = xc.shape[0]
        # Feature-major layout ``(rows, chunk)``: every Khatri-Rao multiply, gather and product
        # below runs over a contiguous last dim (a last dim of 3 defeats vectorisation), and
        # the GEMMs take the transposed operand for free.
        table_t = torch.addmm(c.bias[:, None], c.weight.T, xc.T)
        phis = [table_t[TABLE_COLS * k : TABLE_COLS * k + c.sizes[k]] for k in range(d)]
        prefix, suffix = _prefix_suffix(phis, c)
        first = True
        for (lo, hi), idx, g in zip(c.blocks, c.block_index, nets, strict=True):
            pre, suf = prefix.get(lo), suffix.get(hi)
            fc = pre if suf is None else (suf if pre is None else kr_t(pre, suf))
            assert fc is not None
            n_d, n_rows = math.prod(c.sizes[lo:hi]), 1 + hi - lo
            rows = table_t.index_select(0, idx).view(hi - lo, -1, bc).prod(0)
            if n_d > _FMA_MAX_ND:
                td = (fc.T @ g).view(bc, n_d, out)
                # (chunk, 1 + |D|, out): batch-major like the outputs
                od = torch.bmm(rows.T.contiguous().view(bc, n_rows, n_d), td)
            else:
                td = (g @ fc).view(n_d, out, bc)
                r3 = rows.view(n_rows, n_d, bc)
                acc = r3[:, 0, None, :] * td[0]
                for j in range(1, n_d):
                    acc = acc.addcmul_(r3[:, j, None, :], td[j])
                od = acc.permute(2, 0, 1)  # (1 + |D|, out, chunk) -> (chunk, 1 + |D|, out)
            if first:
                value_out[s0 : s0 + bc] = od[:, 0]
                first = False
            jac_out[s0 : s0 + bc, lo:hi] = od[:, 1:]
    return value_out, (jac_out.transpose(1, 2) if with_jacobian else None)
