"""The literal factorised contraction: the reference every other backend is tested against.

``G`` viewed as ``(N_a, N_b, out)`` (groups A, B of :class:`~._common.EvalConstants`). Value:
``T_A = F_A @ G`` (GEMM), then ``F_B · T_A``. Jacobian, group B joints: ``F_B' · T_A``; group A
joints: ``F_A' · H`` with ``H = F_B @ Gᵀ`` (a second GEMM). So the Jacobian costs two forward
GEMMs, not d. The per-joint vectors come from :mod:`kbmap_torch.basis` itself (not the table
of the fast backends). Also the value-only backend at large batches (``"literal"`` in
:mod:`.select`: measured faster than the few-kernel gather there).
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import Tensor

from ._common import EvalConstants, joint_bases, khatri_rao

__all__ = ["contract_reference", "group_products"]


def group_products(
    phis: Sequence[Tensor], dphis: Sequence[Tensor] | None, lo: int, hi: int
) -> tuple[Tensor, Tensor | None]:
    """Khatri-Rao product of joints ``[lo, hi)``: ``(B, N_g)``, and ``(B, hi - lo, N_g)``
    derivative rows (row ``j``: joint ``lo + j`` takes ``φ'``) if ``dphis`` is given."""
    bsz = phis[0].shape[0]
    if lo == hi:
        one = phis[0].new_ones(bsz, 1)
        return one, (one.new_zeros(bsz, 0, 1) if dphis is not None else None)
    if dphis is None:
        return khatri_rao([phis[k] for k in range(lo, hi)]), None
    n = hi - lo
    factors = []
    for k in range(lo, hi):
        # rows: [value, d/dθ_lo, ..., d/dθ_{hi-1}]; joint k contributes φ' only to its own row
        p, dp = phis[k][:, None, :], dphis[k][:, None, :]
        parts = [p.expand(-1, 1 + k - lo, -1), dp, p.expand(-1, hi - k - 1, -1)]
        factors.append(torch.cat(parts, dim=1))
    rows = khatri_rao(factors)  # (B, 1 + n, N_g)
    return rows[:, 0], rows[:, 1 : 1 + n]


def contract_reference(
    net: Tensor, c: EvalConstants, theta: Tensor, with_jacobian: bool
) -> tuple[Tensor, Tensor | None]:
    """``net (N, out)``, ``theta (B, d)`` -> value ``(B, out)`` and, if asked, the Jacobian
    ``(B, out, d)``."""
    phis, dphis = joint_bases(
        theta,
        c.basis_matrix,
        c.prismatic_low,
        c.prismatic_high,
        c.rev,
        c.pri,
        c.prismatic,
        with_jacobian,
    )
    d = len(c.sizes)
    fa, dfa = group_products(phis, dphis, 0, c.da)
    fb, dfb = group_products(phis, dphis, c.da, d)
    na, nb, out = fa.shape[-1], fb.shape[-1], net.shape[1]
    bsz = theta.shape[0]
    g = net.view(na, nb, out)
    ta = (fa @ g.reshape(na, nb * out)).view(bsz, nb, out)
    value = torch.bmm(fb[:, None, :], ta)[:, 0]
    if not with_jacobian:
        return value, None
    assert dfa is not None and dfb is not None
    h = (fb @ g.transpose(0, 1).reshape(nb, na * out)).view(bsz, na, out)
    jac_a = torch.bmm(dfa, h)  # (B, d_a, out)
    jac_b = torch.bmm(dfb, ta)  # (B, d_b, out)
    return value, torch.cat([jac_a, jac_b], dim=1).transpose(1, 2)
