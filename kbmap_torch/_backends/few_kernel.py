"""The few-kernel backend (small and medium batches): a constant number of kernels whatever ``d``.

Every joint's ``φ`` and ``φ'`` are affine in ``(cos θ, sin θ)`` (prismatic: ``(τ, τ²)``), so one
``addmm`` gives a table of all of them and one gather + product gives every Khatri-Rao row
(:mod:`._common`); then two GEMMs and two ``bmm``. About 10 kernels for the value, 14 with the
Jacobian: small batches are dispatch-bound, so the kernel count is the cost. Tested against
:func:`.reference.contract_reference` (tests/test_layer.py, tests/test_dense_paths.py).
"""

from __future__ import annotations

import torch
from torch import Tensor

from ._common import EvalConstants, features_x

__all__ = ["contract_small"]


def contract_small(
    net: Tensor, c: EvalConstants, theta: Tensor, with_jacobian: bool
) -> tuple[Tensor, Tensor | None]:
    """``net (N, out)``, ``theta (B, d)`` -> value ``(B, out)`` and, if asked, ``(B, out, d)``.

    ``G`` viewed as ``(N_a, N_b, out)``; one gather + product gives ``F_A``, ``F_B`` and, with
    the Jacobian, the derivative rows ``F_A' (B, d_a, N_a)``, ``F_B' (B, d_b, N_b)``. Value and
    group-B Jacobian: ``[F_B; F_B'] · (F_A @ G)``; group A: ``F_A' · (F_B @ Gᵀ)``.
    """
    bsz = theta.shape[0]
    # Feature-major table (7d, B): the gather copies whole rows of length B and the product
    # reduces over the outer dim (both vectorise over B); at B = 1 the transposes are free.
    table_t = torch.addmm(c.bias[:, None], c.weight.T, features_x(theta, c).T)
    idx = c.index_jac if with_jacobian else c.index_val
    rows = table_t.index_select(0, idx).view(c.n_factors, -1, bsz).prod(0).T.contiguous()
    na, nb, out, da, db = c.na, c.nb, net.shape[1], c.da, c.db
    ta = (rows[:, :na] @ net.view(na, nb * out)).view(bsz, nb, out)
    if not with_jacobian:
        return torch.bmm(rows[:, None, na : na + nb], ta)[:, 0], None
    off = (1 + da) * na
    rows_b = rows[:, off:].view(bsz, 1 + db, nb)
    vb = torch.bmm(rows_b, ta)  # (B, 1 + d_b, out): value, then group-B derivatives
    g_t = net.view(na, nb, out).transpose(0, 1).reshape(nb, na * out)
    h = (rows_b[:, 0] @ g_t).view(bsz, na, out)
    jac_a = torch.bmm(rows[:, na:off].view(bsz, da, na), h)
    return vb[:, 0], torch.cat([jac_a, vb[:, 1:]], dim=1).transpose(1, 2)
