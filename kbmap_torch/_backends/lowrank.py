"""The low-rank backend: a net that is low rank at its dtype's rounding level, through its factors.

If ``G (N_a, N_b · out)`` equals ``U_r V_r`` up to the unit round-off of the module's dtype
(float64 range finder + SVD, cached per net: :class:`LowRankCache`) and ``r`` is small enough
to be cheaper, value and Jacobian are contracted through the factors
(:func:`contract_lowrank`). Value: per sample ``s = U_rᵀ F_A``, ``M = V_r F_B`` (two GEMMs),
then ``r`` multiply-adds. Jacobian (:func:`_jacobian`): the last joint of group A is summed out
of the output of one GEMM with ``U_r`` (so group A needs the Khatri-Rao rows of ``d_a - 1``
joints only), giving ``s`` and its ``d_a`` derivatives ``S``; then ``M = V_r F_B`` and
``T = sᵀ V_r`` (GEMMs with a constant operand) and, per sample, ``[f; ∂f/∂θ_A] = S M`` and
``∂f/∂θ_B = F_B'ᵀ T`` (one batched product with a block-diagonal left operand). A float32 model
of a rigid chain fitted from exact data qualifies (rank ≤ 12 for a full pose); full-rank nets
never do. Its gain over the block backend and pytorch-kinematics' Jacobian is measured by
``scripts/bench_core.py`` (docs/benchmarks.md).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
from torch import Tensor

from ._common import TABLE_COLS, EvalConstants, features_x, kr_t

__all__ = ["LOWRANK_CHUNK", "LOWRANK_JAC_CHUNK", "LowRankCache", "contract_lowrank"]

# Samples per chunk of the value, chosen by timing chunk sizes at B = 10 000 (panda pose,
# float32, 1 thread; then the value and Jacobian shared it): 1024 and 2048 level, smaller and
# larger chunks (256, 512, 3334, 10 000) slower. The low-rank path's rows:
# docs/benchmarks.md, Throughput and latency (scripts/bench_core.py).
LOWRANK_CHUNK = 1024
# Chunk and sub-chunk of the Jacobian: the Khatri-Rao rows and the sum over joint d_a - 1 run
# per chunk (fewer, larger element-wise kernels), the GEMMs for M = V_r F_B and T = sᵀ V_r
# (r · out and N_b · out floats per sample) and the batched product per sub-chunk, so they stay
# in cache. Chosen by timing the pairs against each other (panda pose, float32, B = 10 000,
# 1 thread, medians of interleaved runs in one process): chunk/sub 2048/256 was the fastest of
# 1024-4096 / 128-512, and one product in place beat two products copied into the outputs at
# the pairs tried. The low-rank path's rows: docs/benchmarks.md, Throughput and latency.
LOWRANK_JAC_CHUNK = 2048
_LOWRANK_SUB = 256
# The factored path is taken when its rank r satisfies r * (cost per rank) < this share of one
# forward GEMM's work (see `LowRankCache.factors`).
_LOWRANK_MAX_SHARE = 1.0

LowRank = tuple[Tensor, Tensor]  # ((U_r diag(s))ᵀ (r, N_a), V_r (r · out, N_b))


def _split(net64: Tensor, max_rank: int, eps: float) -> LowRank | None:
    """The factors of finite float64 ``G (N_a, N_b · out)`` if exact to ``eps`` (module doc)."""
    na, nbo = net64.shape
    norm = float(torch.linalg.matrix_norm(net64))
    tol = eps * norm
    # Randomised range finder first (Halko et al. 2011): project G on the range of G Ω (Ω
    # Gaussian, fixed seed, max_rank + 4 columns). A net of higher rank leaves a residual above
    # tol and is refused at the cost of two thin GEMMs and a QR instead of an SVD of G; the SVD
    # then runs on the small projection. The residual counts as discarded (in the tail below).
    k = min(max_rank + 4, na)
    omega = torch.randn(nbo, k, generator=torch.Generator().manual_seed(0), dtype=net64.dtype)
    q = torch.linalg.qr(net64 @ omega).Q  # (N_a, k)
    proj = q.T @ net64  # (k, N_b · out)
    resid = float(torch.linalg.matrix_norm(net64 - q @ proj))
    if resid > tol:
        return None
    ub, sv, vh = torch.linalg.svd(proj, full_matrices=False)
    # tail[r] = (Σ_{i ≥ r} s_i² + resid²)^½: all that rank r discards (Frobenius)
    tail = (sv.pow(2).flip(0).cumsum(0).flip(0) + resid**2).sqrt()
    keep = int((tail > tol).sum())  # tail is non-increasing
    if not (1 <= keep <= max_rank and bool(torch.isfinite(sv).all())):
        return None
    u = q @ ub
    return (u[:, :keep] * sv[:keep]).T.contiguous(), vh[:keep]


class LowRankCache:
    """The rank-revealing split of one module's net, cached with a copy of the net it was
    computed from: :meth:`factors` compares the net with that copy (one ``torch.equal`` over
    ``N · out`` entries) and recomputes on any change, however the net was changed (in place,
    ``.data`` swapped, ``load_state_dict``, ``.to()``)."""

    def __init__(self) -> None:
        self._cached: tuple[Tensor, LowRank | None] | None = None

    def factors(self, net: Tensor, c: EvalConstants) -> LowRank | None:
        """``G (N_a, N_b · out) = U_r V_r`` if exact to the rounding level of ``net``'s dtype
        and cheap enough, else ``None``.

        ``G`` in float64 is projected on an orthonormal ``Q (N_a, r_max + 4)`` spanning ``G Ω``
        (refused if the residual ``G - Q Qᵀ G`` exceeds the tolerance below) and ``Qᵀ G`` has
        the SVD ``Σ_i s_i u_i v_iᵀ``. The rank ``r`` is the smallest with
        ``(Σ_{i>r} s_i² + ||G - Q Qᵀ G||²_F)^½ ≤ ε ||G||_F``, ``ε`` the unit round-off of the
        dtype (float32: 6e-8; float64: 1.1e-16), so the discarded part changes an output by at
        most ``ε ||w(θ)||₂ ||G||_F`` (Cauchy-Schwarz; the dense evaluation's own rounding is of
        the order ``ε Σ_i |w_i| |G_i|``). Returns ``((U_r diag(s))ᵀ (r, N_a), V_r (r · out,
        N_b))`` (``V_r`` rows ordered ``(rank, output)``) in the net's dtype, or ``None`` when
        ``r`` exceeds the rank at which the factored contraction stops being cheaper:
        ``r · ((1 + d_a) N_a + (1 + d_b) N_b · out) ≤ N · out`` (one forward GEMM's MACs; the
        block backend needs three), i.e. ``r ≤ 15`` for 7 joints and 12 outputs, ``r ≤ 9`` for
        3. A rigid 7R chain's full-pose KB-Map fitted from exact data has rank 12 at this cut in
        float32 and qualifies; its position model (also rank 12) does not; a net fitted from
        noisy data is full rank and keeps the dense backends.
        """
        net = net.detach()
        cached = self._cached
        if (
            cached is not None
            and cached[0].dtype == net.dtype
            and cached[0].device == net.device
            and cached[0].shape == net.shape
            and torch.equal(cached[0], net)
        ):
            return cached[1]
        out, na, nb = net.shape[1], c.na, c.nb
        per_rank = (1 + c.da) * na + (1 + c.db) * nb * out
        max_rank = int(_LOWRANK_MAX_SHARE * na * nb * out / per_rank)
        factors: LowRank | None = None
        if 1 <= max_rank < min(na, nb * out) and net.device.type != "meta":
            g64 = net.to(device="cpu", dtype=torch.float64).reshape(na, nb * out)
            # NaN/inf in the net: the dense paths propagate them
            split = (
                _split(g64, max_rank, torch.finfo(net.dtype).eps / 2)
                if bool(torch.isfinite(g64).all())
                else None
            )
            if split is not None:
                ua, vh = split
                keep = ua.shape[0]
                vb = vh.reshape(keep, nb, out).permute(0, 2, 1).reshape(keep * out, nb)
                factors = (
                    ua.to(dtype=net.dtype, device=net.device),
                    vb.contiguous().to(dtype=net.dtype, device=net.device),
                )
        self._cached = (net.clone(), factors)
        return factors


def kr_rows_t(
    phis: Sequence[Tensor],
    dphis: Sequence[Tensor] | None,
    lo: int,
    hi: int,
    bc: int,
    rows_first: bool = False,
) -> Tensor:
    """Feature-major Khatri-Rao rows of joints ``[lo, hi)``: ``(N_g, 1 + hi - lo, chunk)``
    (``(1 + hi - lo, N_g, chunk)`` if ``rows_first``), row 0 the value
    ``φ_lo ⊗ ... ⊗ φ_{hi-1}``, row ``1 + j`` with ``φ'`` for joint ``lo + j`` (prefix ⊗
    ``φ'`` ⊗ suffix products); ``(N_g, 1, chunk)`` (the value) without ``dphis``."""
    n = hi - lo
    if n == 0:
        return phis[0].new_ones(1, 1, bc)
    if dphis is None:
        only = phis[lo]
        for k in range(lo + 1, hi):
            only = kr_t(only, phis[k])
        return only.view(-1, 1, bc)
    prefix: list[Tensor | None] = [None] * n  # prefix[j] = φ_lo ⊗ ... ⊗ φ_{lo+j-1}
    for j in range(n - 1):
        p, f = prefix[j], phis[lo + j]
        prefix[j + 1] = f if p is None else kr_t(p, f)
    suffix: list[Tensor | None] = [None] * (n + 1)  # suffix[j] = φ_{lo+j} ⊗ ... ⊗ φ_{hi-1}
    for j in range(n - 1, 0, -1):
        s_, f = suffix[j + 1], phis[lo + j]
        suffix[j] = f if s_ is None else kr_t(f, s_)
    ng = math.prod(ph.shape[0] for ph in phis[lo:hi])
    rows = phis[lo].new_empty((1 + n, ng, bc) if rows_first else (ng, 1 + n, bc))
    for j in range(-1, n):  # j = -1: the value row; else the row of φ' for joint lo + j
        dest = rows[1 + j] if rows_first else rows[:, 1 + j]
        if j < 0:  # value = prefix[n - 1] ⊗ φ_{hi-1}
            p, s_ = prefix[n - 1], phis[hi - 1]
            if p is None:
                dest.copy_(s_)
            else:
                torch.mul(p[:, None, :], s_[None], out=dest.view(-1, s_.shape[0], bc))
            continue
        p, s_, f = prefix[j], suffix[j + 1], dphis[lo + j]
        if s_ is None:  # the last joint: prefix ⊗ φ' written in place
            if p is None:
                dest.copy_(f)
            else:
                torch.mul(p[:, None, :], f[None], out=dest.view(-1, f.shape[0], bc))
        else:  # (prefix ⊗ φ') ⊗ suffix, the last product written in place
            row = f if p is None else kr_t(p, f)
            torch.mul(row[:, None, :], s_[None], out=dest.view(-1, s_.shape[0], bc))
    return rows


def contract_lowrank(
    factors: LowRank,
    c: EvalConstants,
    theta: Tensor,
    with_jacobian: bool,
    chunk: int | None = None,
) -> tuple[Tensor, Tensor | None]:
    """``factors`` (the net ``G = U_r V_r``, :meth:`LowRankCache.factors`), ``theta (B, d)`` ->
    value ``(B, out)`` and (if asked) the Jacobian ``(B, out, d)``, chunk by chunk (default
    :data:`LOWRANK_JAC_CHUNK` / :data:`LOWRANK_CHUNK`).

    With ``s = U_rᵀ F_A (r,)`` and ``M = V_r F_B (r, out)`` per sample, ``f = sᵀ M``. Value
    only (:func:`_value`): two GEMMs and ``r`` multiply-adds, ``r (N_a + N_b · out)`` MACs per
    sample instead of the dense ``N · out``. With the Jacobian: :func:`_jacobian`.
    """
    default = LOWRANK_JAC_CHUNK if with_jacobian else LOWRANK_CHUNK
    step = default if chunk is None else max(1, int(chunk))
    if with_jacobian:
        return _jacobian(theta, factors, c, step)
    return _value(theta, factors, c, step), None


def _value(theta: Tensor, factors: LowRank, c: EvalConstants, step: int) -> Tensor:
    """``f = sᵀ M`` in the feature-major layout: ``theta (B, d) -> (B, out)``."""
    ua, vb = factors
    r = ua.shape[0]
    bsz, d, out = theta.shape[0], len(c.sizes), vb.shape[0] // r
    x = features_x(theta, c)
    value_out = theta.new_empty(bsz, out)
    for s0 in range(0, bsz, step):
        xc = x[s0 : s0 + step]
        bc = xc.shape[0]
        table_t = torch.addmm(c.bias[:, None], c.weight.T, xc.T)  # (7d, chunk)
        phis = [table_t[TABLE_COLS * k : TABLE_COLS * k + c.sizes[k]] for k in range(d)]
        fa = kr_rows_t(phis, None, 0, c.da, bc).view(c.na, bc)
        fb = kr_rows_t(phis, None, c.da, d, bc).view(c.nb, bc)
        sa = ua @ fa  # (r, chunk)
        mb = (vb @ fb).view(r, out, bc)
        acc = sa[0][None] * mb[0]
        for i in range(1, r):
            acc.addcmul_(sa[i][None], mb[i])
        value_out[s0 : s0 + bc] = acc.T
    return value_out


def _jacobian(
    theta: Tensor, factors: LowRank, c: EvalConstants, step: int
) -> tuple[Tensor, Tensor]:
    """Value ``(B, out)`` and Jacobian ``(B, out, d)`` through ``G = U_r V_r``.

    Joint ``m = d_a - 1`` (the last of group A) is split off group A: ``A' = [0, m)``, with
    Khatri-Rao rows ``[F_A'; F_A''] ((1 + m), N_A')`` (value and derivative rows, as for
    group B), and ``U_r`` viewed as ``(n_m, r, N_A')``. Per chunk (``b`` a sample):

    * ``Y = U_r [F_A'; F_A''] (n_m, r, 1 + m)`` (one GEMM, ``K = N_A'``, constant left
      operand) and ``S = [Σ_j φ_m,j Y_j ; Σ_j φ_m,j' Y_j[:, 0]] (1 + d_a, r)``:
      ``s = U_rᵀ F_A`` and its ``d_a`` derivatives, without the ``N_a``-wide rows;
    * ``M = V_r F_B (r, out)`` and ``T = sᵀ V_r (N_b, out)`` (two GEMMs with the constant
      factor as right operand, batch-major results);
    * ``[f; ∂f/∂θ_A] = S M`` and ``∂f/∂θ_B = F_B'ᵀ T`` as one batched product per sample,
      ``[[S, 0], [0, F_B'ᵀ]] (1 + d, r + N_b) @ [M; T] (r + N_b, out)``, written in place
      into the result ``(B, 1 + d, out)``; value and Jacobian are returned as its views
      (``(B, out)`` and ``(B, out, d)``, not contiguous, as :func:`.blocks.contract_blocks`'s
      Jacobian).

    MACs per sample: ``r (d_a N_a + 2 N_b · out) + (1 + d) (r + N_b) out`` (d = 7,
    12 outputs, r = 12: 15 k, a quarter of it the zero blocks) instead of
    ``r ((1 + d_a) N_a + (1 + d_b) N_b · out)`` (20 k) for contracting every derivative
    row with ``V_r``, and no ``r``-term multiply-add sweep over the ``(1 + d, out)``
    outputs. The element-wise products (the Khatri-Rao rows, the sum over ``φ_m``) run
    feature-major (contiguous over the chunk), the per-sample products batch-major; two
    transposing copies per sub-chunk fill the blocks of the left operand. The zero blocks
    cost MACs but save copying two products' results into the outputs (measured faster);
    an input that overflows ``M`` or ``T`` to inf gets NaN (0 · inf) in the other rows.
    """
    ua, vb = factors
    r = ua.shape[0]
    bsz, d, out = theta.shape[0], len(c.sizes), vb.shape[0] // r
    da, na, nb = c.da, c.na, c.nb
    m = da - 1  # the joint split off group A
    n_m = c.sizes[m]
    n_ap = na // n_m  # N_A': control points of joints [0, m)
    # U_r (r, N_A' · n_m) -> (n_m · r, N_A'); V_r (r · out, N_b) -> (N_b, r · out) and
    # (r, N_b · out): rows ordered as the GEMM outputs are consumed below.
    u_mix = ua.view(r, n_ap, n_m).permute(2, 0, 1).reshape(n_m * r, n_ap)
    v3 = vb.view(r, out, nb)
    v_m = v3.permute(2, 0, 1).reshape(nb, r * out)
    v_t = v3.permute(0, 2, 1).reshape(r, nb * out)
    x = features_x(theta, c)
    # res[b] = [f; ∂f/∂θ_0; ...; ∂f/∂θ_{d-1}] (1 + d, out), per sub-chunk one batched
    # product lhs @ rhs with lhs = [[S, 0], [0, F_B']] (1 + d, r + N_b), rhs = [M; T]
    # (r + N_b, out): ~2x the products' MACs of two separate ones, but written in place
    # (measured faster than two products whose results are copied into the outputs).
    res = theta.new_empty(bsz, 1 + d, out)
    sub = min(_LOWRANK_SUB, step, bsz)
    lhs = theta.new_zeros(sub, 1 + d, r + nb)
    rhs = theta.new_empty(sub, r + nb, out)
    for s0 in range(0, bsz, step):
        xc = x[s0 : s0 + step]
        bc = xc.shape[0]
        table_t = torch.addmm(c.bias[:, None], c.weight.T, xc.T)  # (7d, chunk)
        phis = [table_t[TABLE_COLS * k : TABLE_COLS * k + c.sizes[k]] for k in range(d)]
        dphis = [table_t[TABLE_COLS * k + 3 : TABLE_COLS * k + 3 + c.sizes[k]] for k in range(d)]
        # Khatri-Rao rows (N_A', 1 + m, chunk) and (1 + d_b, N_b, chunk)
        rows_a = kr_rows_t(phis, dphis, 0, m, bc)
        rows_b = kr_rows_t(phis, dphis, da, d, bc, rows_first=True)
        y = (u_mix @ rows_a.view(n_ap, -1)).view(n_m, r, 1 + m, bc)
        # S (1 + d_a, r, chunk): [s, ∂s/∂θ_0 .. ∂s/∂θ_{m-1}, ∂s/∂θ_m]
        s_fm = theta.new_empty(1 + da, r, bc)
        s_a, s_m = s_fm[: 1 + m], s_fm[1 + m]
        p, dp = phis[m], dphis[m]
        torch.mul(y[0].transpose(0, 1), p[0], out=s_a)
        torch.mul(y[0, :, 0], dp[0], out=s_m)
        for j in range(1, n_m):
            s_a.addcmul_(y[j].transpose(0, 1), p[j])
            s_m.addcmul_(y[j, :, 0], dp[j])
        f_b, s_t = rows_b[0].T, s_fm[0].T  # (chunk, N_b), (chunk, r)
        # Sub-chunks keep M and T (r · out and N_b · out floats per sample) in cache.
        for t0 in range(0, bc, sub):
            t1 = min(bc, t0 + sub)
            n = t1 - t0
            lh, rh = lhs[:n], rhs[:n]
            # the blocks of lhs, batch-major (transposing copies); its zeros stay zero
            lh[:, : 1 + da, :r].copy_(s_fm[:, :, t0:t1].permute(2, 0, 1))
            lh[:, 1 + da :, r:].copy_(rows_b[1:, :, t0:t1].permute(2, 0, 1))
            rh2 = rh.view(n, (r + nb) * out)
            torch.mm(f_b[t0:t1], v_m, out=rh2[:, : r * out])  # M per sample
            torch.mm(s_t[t0:t1], v_t, out=rh2[:, r * out :])  # T per sample
            torch.bmm(lh, rh, out=res[s0 + t0 : s0 + t1])
    return res[:, 0], res[:, 1:].transpose(1, 2)
