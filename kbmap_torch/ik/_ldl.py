r"""The damped step of a large batch in batch-last layout: ``JᵀWJ``, ``JᵀWe`` and an ``LDLᵀ`` solve.

Why: on the CPU, torch's batched ``(m, d, d)`` LU (``linalg.solve_ex``) factors one small
matrix at a time (a fixed cost per matrix), and the batched ``(m, d, k) @ (m, k, d)`` product
``JᵀWJ`` costs about as much again. With the batch as the *last*, contiguous axis, each entry of
every matrix is one contiguous row of ``m`` numbers, so both become a few dozen vectorised
elementwise operators whose cost grows with ``m`` at memory speed rather than per matrix.
Timed on real slots of a 1000-target panda pose solve (``d = 7``, one thread, the whole step
with its active-set re-solve): faster than the per-matrix step at 2000 rows in float32 and, by
less, in float64; *slower* at 256 rows (each operator has a fixed cost), so the step switches
at :data:`BATCH_LAST_ROWS`. The IK batch rows run with it (docs/benchmarks.md, Inverse
kinematics); no committed row isolates it.

Math. ``H = JᵀWJ + diag(λ diag(JᵀWJ) + μ)`` is symmetric positive definite (``μ > 0``), so the
``LDLᵀ`` factorisation without pivoting exists and is backward stable (for SPD matrices the
growth factor is 1); ``D_j > 0`` for every pivot is checked and reported as ``ok``, like
``solve_ex``'s ``info == 0``. Column ``j``: ``v_k = L_jk D_k`` (``k < j``),
``D_j = H_jj - Σ_k L_jk v_k``, ``L_ij = (H_ij - Σ_k L_ik v_k) / D_j`` (``i > j``); then
``L z = g``, ``x = L⁻ᵀ (z / D)``. Tested against ``torch.linalg.solve`` and against the
row-major LU strategy of ``_lm.py`` (``tests/test_ik_steps.py``).
"""

from __future__ import annotations

from torch import Tensor

__all__ = ["BATCH_LAST_ROWS", "gauss_newton_terms", "ldl_solve"]

#: rows from which the damped step (``_small.TorchProblem.solver``) runs batch-last in float32
#: (twice as many in float64, where the per-matrix path is relatively cheaper; measured as in
#: the docstring).
BATCH_LAST_ROWS = 1024


def gauss_newton_terms(je: Tensor, w: Tensor, e: Tensor) -> tuple[Tensor, Tensor]:
    """``(JᵀWJ (d, d, m), JᵀWe (d, m))`` from ``je (m, k, d)``, ``w (k,)``, ``e (m, k)``."""
    jt = je.permute(1, 2, 0).contiguous()  # (k, d, m)
    jwt = jt * w[:, None, None]
    a = (jt[:, :, None, :] * jwt[:, None, :, :]).sum(0)  # (d, d, m)
    g = (jwt * e.T[:, None, :]).sum(0)  # (d, m)
    return a, g


def ldl_solve(h: Tensor, g: Tensor) -> tuple[Tensor, Tensor]:
    """Solve ``H x = g`` for symmetric positive definite ``h (d, d, m)``, ``g (d, m)``
    (batch last); returns ``(x (d, m), ok (m,))`` with ``ok`` = every pivot positive and
    finite. Only the lower triangle of ``h`` is read."""
    d, m = h.shape[0], h.shape[-1]
    low = h.new_zeros(d, d, m)  # L (unit diagonal not stored)
    piv = h.new_empty(d, m)
    for j in range(d):
        if j:
            v = low[j, :j] * piv[:j]  # (j, m)
            col = h[j:, j] - (low[j:, :j] * v).sum(1)  # (d - j, m)
        else:
            col = h[:, 0]
        piv[j] = col[0]
        if j + 1 < d:
            low[j + 1 :, j] = col[1:] / col[0]
    z = h.new_empty(d, m)
    z[0] = g[0]
    for i in range(1, d):
        z[i] = g[i] - (low[i, :i] * z[:i]).sum(0)
    z = z / piv
    x = h.new_empty(d, m)
    x[d - 1] = z[d - 1]
    for i in range(d - 2, -1, -1):
        x[i] = z[i] - (low[i + 1 :, i] * x[i + 1 :]).sum(0)
    ok = (piv > 0).all(0) & piv.isfinite().all(0)
    return x, ok
