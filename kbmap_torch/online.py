r"""Online learning of a KB-Map's control net: NLMS, mini-batch NLMS, recursive least squares.

A KB-Map is linear in its control net, ``f(θ) = w(θ)ᵀ G`` with the feature row ``w(θ) (N,)``
(paper eq. 6), so every learner here is an online linear regression that updates ``G`` in
place while the robot works (paper III-B and the tool-use experiments, Fig. 14 and 18).

Gradient learning (paper III-B)
-------------------------------
:func:`nlms_update` is the normalised LMS (Widrow-Hoff) rule for one sample ``(θ_j, p_j)``::

    e_j = f(θ_j; G) - p_j,        b_i <- b_i - μ e_j w_ij,        μ = μ0 / ||w_j||²,

applied sample by sample in the order given. With ``μ0 = 1`` the presented sample is learned
exactly (``f(θ_j) = p_j`` afterwards). :func:`minibatch_nlms` is the paper's mini-batch
variant (IV-B-2): the samples are cut into blocks of ``k`` that are learned one after another,
each block being presented ``r`` times.

Exact online learning (beyond the paper)
----------------------------------------
:class:`RecursiveLeastSquares` keeps the exact minimiser of

    J_n(G) = Σ_{j≤n} λ^{n-j} ||w_jᵀ G - p_j||² + λ^n δ ||G - G_0||²_F

after every sample (``λ`` the forgetting factor, ``δ`` the prior strength, ``G_0`` the model's
control net when the learner was created). With ``λ = 1`` this is the ridge-regularised batch
least-squares fit of all data seen (``fit_exact(..., ridge=δ, prior=G_0)``); with ``λ < 1`` old
samples fade and the model tracks a drifting robot. It keeps the covariance ``P`` with its
rank-1 downdates pending (one read pass over ``P``'s upper triangle per sample, BLAS ``dsymv``;
see the class docstring), exactly symmetric, with definiteness checked at every step.

Everything runs in float64 internally (the feature matrix of a 6-DoF map sampled locally has a
condition number of ~1e12, MATH.md §5), whatever the model's dtype; the result is written back
into ``model.control_net`` under ``torch.no_grad()``. :class:`RecursiveLeastSquares` keeps its
state on the CPU whatever the model's device (the per-sample scalar work is host-side anyway),
and copies the net to the model after each update. An update that would write NaN/inf into the
model raises instead and leaves the model as it was; a learner refuses, before allocating, a
covariance larger than :func:`kbmap_torch._batch.memory_limit`.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING, Any

import numpy as np
import torch
from torch import Tensor

from . import _blas
from ._batch import (
    KBMapDtypeError,
    check_memory,
    unflatten,
)
from ._linear import (
    F64,
    FeatureRow,
    check_model,
    check_no_grad,
    features64,
    net_t,
    pairs,
    write_back,
)

if TYPE_CHECKING:  # pragma: no cover
    from .layer import KBMapLayer

try:  # the compiled single-sample step (an optional C extension, built at install when a C
    # compiler is there; else the same step runs in numpy)
    from ._ext import _rls_kernel
except ImportError:  # pragma: no cover - exercised by the wheel-less fallback tests via a flag
    _rls_kernel = None  # type: ignore[assignment]
# the compiled step's statuses that mean a NaN/inf input (kept: tests switch the module off)
_ST_BAD_INPUT = (_rls_kernel.ST_THETA, _rls_kernel.ST_TARGET) if _rls_kernel is not None else ()

try:  # bumps a tensor's autograd version counter as an in-place op does (torch >= 2.1)
    from torch.autograd.graph import increment_version as _increment_version
except ImportError:  # pragma: no cover - older torch: the copy_ write-back
    _increment_version = None  # type: ignore[assignment]

__all__ = ["RecursiveLeastSquares", "compiled_step_available", "minibatch_nlms", "nlms_update"]

_CPU = torch.device("cpu")
_ALPHA_MAX = 1e150
# Feature rows computed at once: (rows x N) float64 entries per chunk (2^22 -> 32 MiB).
_CHUNK_ENTRIES = 1 << 22
# Recompute trace(P) exactly every this many updates (the O(N) recurrence drifts; the covariance
# form also takes the exact O(N) trace at every fold, the square-root form's costs O(N²)).
_TRACE_REFRESH = 4096
# Rank-1 downdates of P kept pending before one GEMM folds them in (see `_step_cov`).
_PENDING = 32
# RecursiveLeastSquares(backend=...): see the class docstring.
_BACKENDS = ("auto", "compiled", "numpy", "potter", "reference", "reference-potter")


def compiled_step_available() -> bool:
    """Whether :class:`RecursiveLeastSquares` can run its compiled single-sample step (the C
    extension ``kbmap_torch._ext._rls_kernel`` was built at install and SciPy's BLAS is usable). If
    not, the same step runs in numpy (``scripts/bench_online.py`` times both)."""
    return _rls_kernel is not None and _blas.capsules("dsymv", "dgemv") is not None


def _check_mu0(mu0: float) -> float:
    try:
        mu = float(mu0)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"mu0 must be a float in (0, 2), got {mu0!r}") from exc
    # NLMS is stable for 0 < μ0 < 2 (the a-posteriori error is (1 - μ0) times the a-priori
    # one); the paper uses 0 < μ0 <= 1.
    if not (0.0 < mu < 2.0):
        raise ValueError(f"mu0 must lie in (0, 2) (the paper uses 0 < mu0 <= 1), got {mu0!r}")
    return mu


def _feature_chunks(model: KBMapLayer, theta: Tensor) -> list[tuple[int, Tensor]]:
    """Exact float64 feature rows ``[(start, W_chunk (b, N))]`` for ``theta (B, d)``, chunked."""
    n = model.num_control_points
    rows = max(1, _CHUNK_ENTRIES // n)
    return [(s, features64(model, theta[s : s + rows])) for s in range(0, theta.shape[0], rows)]


def _nlms_pass(w: Tensor, p: Tensor, g_t: Tensor, mu0: float, err_out: Tensor | None) -> None:
    """One sequential NLMS pass over rows of ``w (b, N)``/``p (b, out)``, updating ``g_t`` in place.

    ``g_t (out, N)`` is the *transposed* control net (contiguous: the matrix-vector product and
    the rank-1 update then run over contiguous rows, faster than on ``(N, out)``; the NLMS
    update is timed in docs/benchmarks.md, Online learning).
    ``err_out (b, out)`` receives the a-priori errors ``f(θ_j) - p_j`` if given.
    """
    # μ_j = μ0 / ||w_j||²; a KB-Map feature row sums to 1 (partition of unity), so ||w_j|| > 0.
    steps = (-mu0 / (w * w).sum(1)).tolist()
    for j in range(w.shape[0]):
        wj = w[j]
        e = torch.mv(g_t, wj).sub_(p[j])  # a-priori error f(θ_j; G) - p_j, (out,)
        if err_out is not None:
            err_out[j] = e
        g_t.addr_(e, wj, alpha=steps[j])  # b_i <- b_i - μ e_j w_ij for all i at once


# --------------------------------------------------------------------------- NLMS (III-B)
def nlms_update(model: KBMapLayer, theta: Tensor, target: Tensor, mu0: float = 1.0) -> Tensor:
    r"""Normalised LMS (paper III-B): present the samples one at a time, in the given order.

    For each sample ``j``: ``e_j = f(θ_j; G) - p_j``, then every control point moves as
    ``b_i <- b_i - (μ0 / ||w_j||²) e_j w_ij``. With ``μ0 = 1`` the sample is learned exactly.

    The feature rows are computed for the whole batch at once (float64, chunked for memory);
    the sequential loop only does the rank-1 update of a float64 copy of the net, which is
    written back into ``model.control_net`` once at the end (in place, under ``no_grad``).

    Args:
        model: the :class:`~kbmap_torch.KBMapLayer` to update.
        theta: ``(..., n_joints)`` joint values; a single sample ``(n_joints,)`` is fine. The
            leading dims are flattened in C order, which is the presentation order.
        target: ``(..., out_features)`` observed outputs, same leading dims as ``theta``.
        mu0: normalised step ``μ0`` in (0, 2); the paper uses ``0 < μ0 <= 1``.

    Returns:
        The a-priori errors ``f(θ_j; G_{j-1}) - p_j``, ``(..., out_features)`` float64: the
        error of each sample just before it was learned.
    """
    check_model(model)
    mu = _check_mu0(mu0)
    t, p, batch = pairs(model, theta, target)
    g_t = net_t(model)
    errors = torch.empty_like(p)
    for s, w in _feature_chunks(model, t):
        b = w.shape[0]
        _nlms_pass(w, p[s : s + b], g_t, mu, errors[s : s + b])
    write_back(model, g_t, check=True)
    return unflatten(errors, batch)


def minibatch_nlms(
    model: KBMapLayer,
    theta: Tensor,
    target: Tensor,
    *,
    block_size: int = 27,
    repeats: int = 10,
    mu0: float = 0.5,
) -> Tensor:
    r"""The paper's mini-batch NLMS (IV-B-2, Fig. 14; Fig. 18 uses blocks of 10).

    The samples, in the given order, are cut into consecutive blocks of ``block_size`` (the last
    block may be shorter); the blocks are learned one after another, and each block is presented
    ``repeats`` times, sample by sample with the NLMS rule of :func:`nlms_update` ("the data
    contained in the blocks are learned more intensively by being fed to the algorithm
    repeatedly"). The paper gives neither ``repeats`` nor ``μ0``; the defaults here (10 and
    0.5) are this implementation's choice. With ``μ0 = 1`` and many repeats a block converges to
    the projection of the net onto the block's interpolation constraints (Kaczmarz), which fits
    noise exactly; ``μ0 < 1`` averages it.

    Args:
        model: the layer to update (``control_net`` is written in place).
        theta: ``(..., n_joints)`` joint values (flattened in C order = presentation order).
        target: ``(..., out_features)`` observed outputs.
        block_size: samples per block ``k`` (paper: 27).
        repeats: presentations of each block ``r`` (1 gives plain NLMS).
        mu0: normalised step in (0, 2).

    Returns:
        The a-priori errors of each sample's *first* presentation, ``(..., out_features)``.
    """
    check_model(model)
    mu = _check_mu0(mu0)
    for name, val in (("block_size", block_size), ("repeats", repeats)):
        if not isinstance(val, int) or isinstance(val, bool) or val < 1:
            raise ValueError(f"{name} must be a positive int, got {val!r}")
    t, p, batch = pairs(model, theta, target)
    g_t = net_t(model)
    errors = torch.empty_like(p)
    # Whole blocks per feature chunk so a block's rows are computed once and re-used r times.
    per_chunk = max(1, _CHUNK_ENTRIES // (model.num_control_points * block_size)) * block_size
    for s in range(0, t.shape[0], per_chunk):
        w = features64(model, t[s : s + per_chunk])
        for b0 in range(0, w.shape[0], block_size):
            wb, pb = w[b0 : b0 + block_size], p[s + b0 : s + b0 + block_size]
            eb = errors[s + b0 : s + b0 + wb.shape[0]]
            for r in range(repeats):
                _nlms_pass(wb, pb, g_t, mu, eb if r == 0 else None)
    write_back(model, g_t, check=True)
    return unflatten(errors, batch)


# --------------------------------------------------------------------------- RLS
class RecursiveLeastSquares:
    r"""Exact online least squares for a KB-Map's control net (recursive least squares).

    After ``n`` samples the control net is the exact minimiser of

        J_n(G) = Σ_{j≤n} λ^{n-j} ||w_jᵀ G - p_j||² + λ^n δ ||G - G_0||²_F,

    where ``G_0`` is ``model.control_net`` when the learner is created (the prior), ``δ`` is
    ``prior_strength`` and ``λ`` is ``forgetting``. With ``λ = 1`` this equals
    ``model.fit_exact(all θ, all p, ridge=δ, prior=G_0)``; with ``λ < 1`` it equals the same fit
    with ``sample_weight = λ^{n-j}`` and ``ridge = λ^n δ`` for as long as the covariance cap
    below has not acted (with the default cap and ``N (1 - λ) > 1`` that is from the first
    update on; pass ``max_covariance_trace=math.inf`` for the exact weighted batch solution).

    The recursion keeps ``P = (Σ λ^{n-j} w_j w_jᵀ + λ^n δ I)^{-1}`` (``(N, N)`` float64,
    ``P_0 = I / δ``); for a sample ``(w, p)``::

        g = P w,   α = λ + wᵀ g,   e = Gᵀ w - p   (a-priori error)
        G <- G - g eᵀ / α                          (gain k = g / α)
        P <- (P - g gᵀ / α) / λ

    One sample costs one read pass over ``P`` (the matrix-vector product, ``2 N²`` flops): the
    rank-1 downdates are kept pending, ``P = σ (P_b - Uᵀ U)`` with up to 32 rows in ``U``
    (``u = g / √(α σ)``; ``O(N)`` extra work per pending row), and folded into ``P_b`` every 32
    samples (amortised ``N²`` flops at BLAS-3 speed). Same recursion, re-associated. Only the
    upper triangle of ``P_b`` is stored and read: the product is BLAS ``dsymv`` and the fold
    ``dsyrk`` (:mod:`kbmap_torch._blas`, SciPy's BLAS held at torch's thread count), half the
    memory traffic of ``torch.mv`` over all of ``P_b``. The square-root (Potter) form of the same recursion, used before, reads
    its ``N x N`` factor twice per sample (``Sᵀ w``, then ``S (Sᵀ w)``); this form reads half of
    ``P`` once.

    Forms: this covariance form is used with ``λ = 1`` or a finite cap, where the condition
    number of ``P`` stays bounded (``λ = 1``: ``P ≼ I/δ`` and ``P ≽ (n max|w|² + δ)^{-1}``).
    With ``λ < 1`` and ``max_covariance_trace=math.inf`` the unexcited directions may wind up
    without bound (``λ^{-n}``, condition numbers past ``1/ε``, where the covariance form loses
    definiteness), so that case runs the square-root (Potter) form of the same recursion
    instead, ``P = S Sᵀ`` with ``S`` updated as ``S <- (S - β g fᵀ)/√λ`` (``f = Sᵀ w``,
    ``β = 1/(α + √(λ α))``): positive semi-definite by construction, two read passes per sample.

    Symmetry and definiteness: the pending part ``Uᵀ U`` is symmetric by construction, and
    :attr:`covariance` mirrors the stored upper triangle, so it is exactly symmetric.
    Definiteness is not structural as in the square-root form, so it
    is checked: ``α = λ + wᵀ P w`` must exceed ``λ`` up to round-off (``wᵀ P w ≥ 0``), else a
    ``FloatingPointError`` is raised with the learner unchanged. The tests run 20 000 updates
    with forgetting and the covariance cap against an independent Potter square-root
    recursion (equal ``P`` and net, ``P`` symmetric with positive eigenvalues), and the
    ``λ = 1`` runs against the batch fit.

    Forgetting and wind-up: with ``λ < 1``, directions the data never excite have their
    covariance grow as ``λ^{-n}`` (estimator wind-up; a locally sampled 6-DoF map has many such
    directions). To keep long runs bounded, ``P`` is scaled down whenever ``trace(P)`` would
    exceed ``max_covariance_trace`` (the constant-trace safeguard); ``trace(P)`` is tracked in
    O(N) per update (a recurrence, re-read exactly from ``P`` at every fold). The default cap is
    the prior's trace ``N / δ``: forgetting never makes the learner more uncertain overall than
    it started. One update multiplies the trace by about
    ``1/λ`` and removes about ``1/δ``, so the default cap binds at once when ``N (1 - λ) > 1``
    (e.g. every ``λ < 0.9986`` for a 6-DoF map): the learner then tracks, but is no longer the
    exponentially weighted batch fit. With ``λ = 1`` the trace only decreases and the cap never
    acts.

    Speed: a single sample (:meth:`update` with ``theta (d,)``, or any leading shape holding
    one sample) skips the batch validation; every sample, alone or in a batch, runs the
    covariance-form step as one compiled call (``kbmap_torch/_ext/_rls_kernel.c``: the feature
    row from cached float64 constants, ``P w``, the checks, the net update, the new pending
    row, and the write-back of a CPU float64 model's net into the parameter's memory,
    autograd's version counter bumped as ``copy_`` would). Without the extension
    (:func:`compiled_step_available`) the same step runs on numpy views of the same buffers.
    Either way the pass over ``P`` dominates (``N = 729``: 2.1 MB for the triangle, about the
    L2 of a core; ``N = 2187``: 19 MB, memory bound). ``scripts/bench_online.py`` measures the
    routes against each other (docs/benchmarks.md). On cores shared with other work, prefer
    ``torch.set_num_threads(1)`` in a control loop: OpenMP threads competing with another
    process make passes stall (docs/benchmarks.md, Online learning: the p90/max of the
    2-thread rows).

    The learner owns the model's control net while in use: every :meth:`update` overwrites
    ``model.control_net`` with its own float64 state (cast to the model's dtype). If the net is
    changed elsewhere, call :meth:`reset` to restart from it.

    Args:
        model: the :class:`~kbmap_torch.KBMapLayer` to learn (any dtype; state is float64).
        forgetting: ``λ`` in (0, 1]; 1 keeps all data (exact batch equivalence).
        prior_strength: ``δ > 0``, the ridge weight toward the initial net (``P_0 = I / δ``). A
            small value means a weak prior: with fewer samples than control points the result
            then approaches the interpolating solution closest to the prior (paper III-A).
        max_covariance_trace: cap on ``trace(P)`` (``None``: ``N / δ``; ``math.inf``: no cap).
        backend: how each sample's step runs, chosen once (``"auto"``: the compiled
            covariance-form step when built, else the same step in numpy on BLAS ``dsymv``;
            the square-root form for ``λ < 1`` without a cap). The others exist for tests and
            ``scripts/bench_online.py``, which time and check them against each other:
            ``"compiled"`` (refused if not built), ``"numpy"``, ``"potter"`` (the square-root form), ``"reference"`` / ``"reference-potter"`` (the
            literal step on the materialised ``P`` / ``S``, in the form ``"auto"`` would use /
            in the square-root form).
    """

    def __init__(
        self,
        model: KBMapLayer,
        *,
        forgetting: float = 1.0,
        prior_strength: float = 1e-6,
        max_covariance_trace: float | None = None,
        backend: str = "auto",
    ) -> None:
        check_model(model)
        if backend not in _BACKENDS:
            raise ValueError(f"backend must be one of {_BACKENDS}, got {backend!r}")
        if backend == "compiled" and not compiled_step_available():
            raise ValueError(
                "backend='compiled': the compiled step is not available (the C extension "
                "kbmap_torch._ext._rls_kernel was not built at install, or SciPy's BLAS "
                "cannot be used); use backend='auto'"
            )
        if not _blas.available():  # pragma: no cover - SciPy and threadpoolctl are dependencies
            raise ImportError(
                "RecursiveLeastSquares needs SciPy's BLAS and threadpoolctl (declared "
                "dependencies of kbmap_torch): pip install scipy threadpoolctl"
            )
        self.backend = backend
        lam = float(forgetting)
        if not (0.0 < lam <= 1.0):
            raise ValueError(f"forgetting must lie in (0, 1], got {forgetting!r}")
        n = model.num_control_points
        check_memory(
            n * n,
            8,
            f"RecursiveLeastSquares on {model.n_joints} joints: the ({n}, {n}) float64 covariance",
            "use nlms_update/minibatch_nlms (memory O(N)) or a TensorTrainKBMap for this many "
            "joints",
        )
        self.model = model
        self.forgetting = lam
        self._feat = FeatureRow(model)
        dev = _CPU  # the state lives on the CPU in float64, whatever the model's device
        self._rank = min(_PENDING, n)
        self._g = torch.empty(n, dtype=F64, device=dev)
        self._x = torch.empty(self._rank, dtype=F64, device=dev)  # U w (square-root form)
        self._f = torch.empty(n, dtype=F64, device=dev)
        self._u = torch.empty(self._rank, n, dtype=F64, device=dev)  # replaced in reset
        self._v = torch.empty(0, n, dtype=F64, device=dev)  # square-root form only (reset)
        self._e = torch.empty(model.out_features, dtype=F64, device=dev)
        self.prior_strength = 1.0
        self.max_covariance_trace = math.inf
        self.reset(prior_strength, max_covariance_trace)

    def reset(
        self, prior_strength: float | None = None, max_covariance_trace: float | None = None
    ) -> None:
        """Restart from the model's current control net with ``P = I / prior_strength``.

        ``prior_strength=None`` keeps the current one; the cap is re-derived (``N / δ``) unless
        given.
        """
        delta = self.prior_strength if prior_strength is None else float(prior_strength)
        if not (math.isfinite(delta) and delta > 0.0):
            raise ValueError(f"prior_strength must be a finite float > 0, got {prior_strength!r}")
        n = self.model.num_control_points
        cap = n / delta if max_covariance_trace is None else float(max_covariance_trace)
        if math.isnan(cap) or cap <= 0.0:
            raise ValueError(
                f"max_covariance_trace must be > 0 (or None / inf), got {max_covariance_trace!r}"
            )
        self.prior_strength = delta
        self.max_covariance_trace = cap
        dev = _CPU
        self._net_t = net_t(self.model)  # (out, N): contiguous rows for mv / addr_
        self._prior = self._net_t.T.clone()
        # λ < 1 without a cap lets P wind up without bound (condition numbers past 1/ε, where
        # the covariance form loses definiteness): that case keeps the square-root form.
        be = self.backend
        self._sqrt_form = be in ("potter", "reference-potter") or (
            be in ("auto", "reference") and self.forgetting < 1.0 and not math.isfinite(cap)
        )
        # P_b (or S_b) and the pending rows U
        self._m = torch.zeros(n, n, dtype=F64, device=dev)
        self._u = torch.zeros(self._rank, n, dtype=F64, device=dev)
        # The covariance form reads only P_b's upper triangle with BLAS dsymv / dsyrk (half the
        # memory traffic of torch.mv; `_blas`): the lower triangle of `_m` is not kept, and
        # every read of P mirrors the upper one.
        self._mn, self._un, self._gn = self._m.numpy(), self._u.numpy(), self._g.numpy()
        if not self._sqrt_form:  # P_b w: `_blas.symv_upper` with P_b checked once, here
            self._symv_pb, self._threads = _blas.symv_upper_fn(self._mn), _blas.blas_threads()
        self._netn, self._en = self._net_t.numpy(), self._e.numpy()
        self._wb: tuple[Tensor, int, np.ndarray] | None = None
        self._cache_write_back()
        # The compiled step (`_rls_kernel`) on views of these same buffers: the covariance form
        # only (the square-root form stays Python).
        self._kernel: Any = None
        caps = _blas.capsules("dsymv", "dgemv") if not self._sqrt_form else None
        if caps is not None and _rls_kernel is not None and be in ("auto", "compiled"):
            self._wn = np.empty(n)  # the feature row (the kernel writes it, or it is copied in)
            basis = self._feat.basis_np if self._feat.all_revolute else None
            self._kernel = _rls_kernel.Stepper(
                self._mn, self._un, self._netn, self._en, self._gn, self._wn, basis,
                self.forgetting, *caps,
            )  # fmt: skip
        # The per-sample step, chosen once: every update (one sample or a batch) runs it.
        if be.startswith("reference"):
            self._row = self._row_reference
        elif self._kernel is not None:
            self._row = self._row_kernel
        elif self._sqrt_form:
            self._row = self._row_potter
        else:
            self._row = self._row_numpy
        if self._sqrt_form:
            self._m.diagonal().fill_(1.0 / math.sqrt(delta))  # S_b
            if self._v.shape[0] != self._rank:
                self._v = torch.empty(self._rank, n, dtype=F64, device=dev)
        else:
            self._m.diagonal().fill_(1.0 / delta)  # P_b
        # P = σ (P_b - Uᵀ U), or S = σ (S_b - Uᵀ V), with r pending rows (see the steps)
        self._sigma = 1.0
        self._pending = 0
        self._trace = n / delta
        self.n_updates = 0
        # The trace recurrence is only needed when λ < 1 with a finite cap (with λ = 1 the trace
        # never grows, so the cap cannot act).
        self._track_trace = self.forgetting < 1.0 and math.isfinite(cap)

    # ------------------------------------------------------------------ state
    @property
    def control_net(self) -> Tensor:
        """The current float64 control net ``(N, out_features)`` (a copy)."""
        return self._net_t.T.clone()

    @property
    def prior(self) -> Tensor:
        """The prior ``G_0 (N, out_features)`` float64 (the net at creation / last reset)."""
        return self._prior.clone()

    @property
    def covariance(self) -> Tensor:
        """``P (N, N)``: the inverse of the (weighted, regularised) information matrix (a copy,
        exactly symmetric)."""
        self._flush()
        if self._sqrt_form:
            return self._m @ self._m.T
        return _blas.mirror_upper(self._m)

    @property
    def sqrt_covariance(self) -> Tensor:
        """A square-root factor ``S (N, N)`` with ``P = S Sᵀ``: the Potter factor itself in the
        square-root form (``λ < 1`` without a cap), else the lower Cholesky factor of ``P``.

        Raises ``FloatingPointError`` if ``P`` is not numerically positive definite.
        """
        if self._sqrt_form:
            self._flush()
            return self._m.clone()
        s, info = torch.linalg.cholesky_ex(self.covariance)
        if int(info) != 0:
            raise FloatingPointError(
                "RecursiveLeastSquares: the covariance is not numerically positive definite"
            )
        return s

    def _flush(self) -> None:
        """Fold the pending downdates in: ``P_b <- σ (P_b - Uᵀ U)`` or ``S_b <- σ (S_b - Uᵀ V)``;
        then ``σ = 1``."""
        r = self._pending
        if r == 0 and self._sigma == 1.0:
            return
        sig, p = self._sigma, self._m
        if r and self._sqrt_form:
            p.addmm_(self._u[:r].T, self._v[:r], beta=sig, alpha=-sig)
        elif r:
            with self._threads:  # the upper triangle only: symmetric by construction
                _blas.syrk_upper(self._mn, self._un[:r], -sig, sig)
        else:
            p.mul_(sig)
        self._sigma, self._pending = 1.0, 0
        if self._track_trace and not self._sqrt_form:
            # After a fold P = P_b: its exact trace costs O(N). The recurrence between folds
            # cancels badly when one sample removes most of the trace (a wound-up direction
            # excited at last): measured 25% off after 3000 updates without this.
            self._trace = float(np.trace(self._mn))

    # ------------------------------------------------------------------ learning
    def update(self, theta: Tensor, target: Tensor) -> Tensor:
        """Learn one sample ``theta (n_joints,)``, ``target (out,)`` or a batch ``(..., n_joints)``.

        A batch is presented sample by sample in C order (so forgetting weights each sample),
        each sample by the same step as a single one: one sample in any leading shape
        (``(1, d)``, ``(1, 1, d)``) costs what ``(d,)`` costs, and a batch costs that per
        sample. Writes the new net into ``model.control_net``. If a sample fails part way
        through a batch (``FloatingPointError``: covariance wind-up or lost definiteness), the
        samples before it stay learned and the model holds exactly the learner's state (the
        message says how many). Inputs that require grad are refused (``ValueError``): the
        update is not differentiable.

        Returns:
            The a-priori errors ``f(θ_j; G_{j-1}) - p_j``, shape ``(..., out_features)``
            (``(out_features,)`` for a single sample), float64.
        """
        check_no_grad(theta, target, "RecursiveLeastSquares.update")
        if (
            isinstance(theta, Tensor)
            and isinstance(target, Tensor)
            and theta.dim() >= 1
            and theta.shape[:-1] == target.shape[:-1]
            and theta.shape[:-1].numel() == 1
        ):
            return self._update_one(theta, target)
        t, p, batch = pairs(self.model, theta, target)
        tn, pn = t.to(_CPU).numpy(), p.to(_CPU).numpy()
        errors = np.empty_like(pn)
        row = self._row
        for j in range(tn.shape[0]):
            try:
                row(tn[j], pn[j])
            except FloatingPointError as exc:
                # the failing step changed nothing: the model holds the state after sample j - 1
                raise FloatingPointError(
                    f"{exc} (after {j} of {tn.shape[0]} samples: the model holds the learner's "
                    "state after those)"
                ) from exc
            errors[j] = self._en
        return unflatten(torch.from_numpy(errors), batch)

    def _update_one(self, theta: Tensor, target: Tensor) -> Tensor:
        """The single-sample hot path: ``theta (..., d)``, ``target (..., out)`` holding one
        sample; minimal validation, one step. Returns the error in ``target``'s shape."""
        d, o = self.model.n_joints, self.model.out_features
        if theta.shape[-1] != d or target.shape[-1] != o:
            raise ValueError(
                f"single-sample update: expected theta (..., {d}) and target (..., {o}), "
                f"got {tuple(theta.shape)} and {tuple(target.shape)}"
            )
        if not (theta.is_floating_point() and target.is_floating_point()):
            raise KBMapDtypeError(
                f"theta and target must be floating point, got {theta.dtype}, {target.dtype}"
            )
        tn = theta.detach().to(dtype=F64, device=_CPU).reshape(d).numpy()
        pn = target.detach().to(dtype=F64, device=_CPU).reshape(o).numpy()
        self._row(tn, pn)
        return torch.from_numpy(self._en.reshape(target.shape).copy())

    # The per-sample steps (one is bound to ``_row`` in :meth:`reset`): ``tn (d,)``, ``pn (out,)``
    # float64 numpy; each checks finiteness, learns the sample, writes the model's net and
    # leaves the a-priori error in ``_en``. Nothing changes if one raises.
    def _check_row(self, tn: np.ndarray, pn: np.ndarray) -> None:
        # numpy: a fraction of the cost of two torch reductions and a host read-back (the
        # step: docs/benchmarks.md, Online learning)
        if not (np.isfinite(tn).all() and np.isfinite(pn).all()):
            raise ValueError("theta/target: contain NaN/inf values")

    def _row_numpy(self, tn: np.ndarray, pn: np.ndarray) -> None:
        """The covariance-form step in numpy (:meth:`_step_cov`)."""
        self._check_row(tn, pn)
        self._step_cov(self._feat.row(tn), pn)
        self._write_back_fast()

    def _row_potter(self, tn: np.ndarray, pn: np.ndarray) -> None:
        """The square-root form's step (:meth:`_step_sqrt`)."""
        self._check_row(tn, pn)
        self._step_sqrt(torch.from_numpy(self._feat.row(tn)), torch.from_numpy(pn))
        self._write_back_fast()

    def _row_reference(self, tn: np.ndarray, pn: np.ndarray) -> None:
        """The literal step on the materialised ``P`` (or ``S``): the tests' reference."""
        self._check_row(tn, pn)
        self._step_reference(torch.from_numpy(self._feat.row(tn)), torch.from_numpy(pn))
        self._write_back_fast()

    def _row_kernel(self, tn: np.ndarray, pn: np.ndarray) -> None:
        """The covariance-form step of :meth:`_step_cov` in one compiled call: feature row,
        ``g = P w``, the checks, the net update, the new pending row and (on a cached CPU
        float64 parameter, as :meth:`_write_back_fast`) the write-back; then the trace cap and
        the bookkeeping here. Nothing changes if it raises."""
        pv = self._param_view()
        view = pv[1] if pv is not None else None
        sig, kernel = self._sigma, self._kernel
        with self._threads:
            if self._feat.all_revolute:
                st, alpha, wpw, gg = kernel.step(tn, pn, self._pending, sig, view)
            else:
                np.copyto(self._wn, self._feat.row(tn))
                st, alpha, wpw, gg = kernel.step_row(pn, self._pending, sig, view)
        if st:  # (ST_OK is 0)
            if st in _ST_BAD_INPUT:
                raise ValueError("theta/target: contain NaN/inf values")
            self._check_alpha(alpha, wpw)  # raises: the kernel applies the same two tests
            raise AssertionError(f"_rls_kernel: unknown status {st}")  # pragma: no cover
        self._end_step(sig * self._scale_trace(alpha, gg))
        if pv is not None:
            _increment_version(pv[0])
        else:
            write_back(self.model, self._net_t)
            self._cache_write_back()

    def _write_back_fast(self) -> None:
        """:func:`_write_back` for the single-sample path: a CPU float64 net is written through
        a numpy view of the parameter's memory (cheaper than ``no_grad`` + ``copy_`` just
        after the pass over ``P``; the step: docs/benchmarks.md, Online learning), with
        autograd's version counter bumped as
        ``copy_`` would (a graph that saved the old net still refuses to backward)."""
        pv = self._param_view()
        if pv is not None:
            np.copyto(pv[1], self._netn.T)
            _increment_version(pv[0])
        else:
            write_back(self.model, self._net_t)
            self._cache_write_back()

    def _param_view(self) -> tuple[Tensor, np.ndarray] | None:
        """``(parameter, numpy view of it)`` if the cached view still is the model's net's
        memory, else None (then: the general write-back, and re-cache)."""
        wb = self._wb
        param = self.model._parameters.get("control_net")
        # The same Parameter on the same storage (`.double()`, `.to()` or `.data =` swap the
        # storage under the same object; the cached view keeps the old one alive, so its address
        # cannot be reused) and still float64.
        if wb is not None and param is wb[0] and param.data_ptr() == wb[1] and param.dtype is F64:
            return wb[0], wb[2]
        return None

    def _cache_write_back(self) -> None:
        """Cache a numpy view of the model's net if it is a CPU float64 tensor (else None)."""
        param = self.model._parameters.get("control_net")
        self._wb = None
        if (
            isinstance(param, Tensor)
            and param.device == _CPU
            and param.dtype == F64
            and param.layout == torch.strided
            and param.is_contiguous()  # (the compiled step writes it as a C array)
            and _increment_version is not None
        ):
            self._wb = (param, param.data_ptr(), param.detach().numpy())

    def _finish(
        self, wn: np.ndarray, pn: np.ndarray, gn: np.ndarray, wpw: float
    ) -> tuple[float, float]:
        """Shared tail of both steps: checks, net update, trace; returns ``(α, scale)``.

        ``scale`` multiplies ``P - g gᵀ / α`` (``1/λ``, times the cap factor).
        """
        alpha = self.forgetting + wpw
        self._check_alpha(alpha, wpw)
        # The O(out N) work in numpy on views of the same memory (a torch call's dispatch is
        # several times the arithmetic at this size); sizes stay below OpenBLAS's threading
        # threshold for position models, and none of it allocates more than an (out, N) temporary.
        e, net = self._en, self._netn
        np.subtract(np.dot(net, wn, out=e), pn, out=e)  # a-priori e = Gᵀ w - p
        net -= np.multiply.outer(e * (1.0 / alpha), gn)  # G <- G - g eᵀ / α
        return alpha, self._scale_trace(alpha, float(np.dot(gn, gn)) if self._track_trace else 0.0)

    def _check_alpha(self, alpha: float, wpw: float) -> None:
        """Refuse a step whose ``α = λ + wᵀPw`` is unusable (the compiled step, `_rls_kernel.c`,
        applies the same two tests)."""
        # Past ~1e150 the next products overflow to inf/NaN, and the learner's predictions mean
        # nothing long before: refuse while the state is finite. wᵀPw < 0 (beyond round-off)
        # means P lost definiteness: refuse too.
        if not (alpha < _ALPHA_MAX):
            raise FloatingPointError(
                "RecursiveLeastSquares: the covariance overflowed (forgetting wind-up?); "
                "set max_covariance_trace or call reset()"
            )
        if not wpw >= -1e-12 * (self.forgetting + abs(wpw)):
            raise FloatingPointError(
                f"RecursiveLeastSquares: the covariance lost definiteness (wᵀPw = {wpw:.3g}); "
                "call reset()"
            )

    def _scale_trace(self, alpha: float, gg: float) -> float:
        """The factor on ``P - g gᵀ / α`` (``1/λ``, times the cap factor); ``gg = |g|²``
        (read only when the trace is tracked), and the tracked trace updated."""
        lam = self.forgetting
        scale = 1.0 / lam
        if self._track_trace:
            # trace(P_new) = (trace(P) - |g|²/α) / λ; scale P down if it would exceed the cap.
            tr = (self._trace - gg / alpha) / lam
            if tr > self.max_covariance_trace:
                scale *= self.max_covariance_trace / tr
                tr = self.max_covariance_trace
            self._trace = tr
        return scale

    def _step_cov(self, wn: np.ndarray, pn: np.ndarray) -> None:
        """One covariance-form update with feature row ``wn (N,)`` and target ``pn (out,)``.

        ``P`` is kept as ``σ (P_b - Uᵀ U)`` with up to ``_PENDING`` rank-1 downdates pending
        (rows of ``U``), so one sample reads ``P_b`` once (``P_b w``) instead of reading and
        rewriting it; every ``_PENDING`` samples one GEMM folds the downdates in. The
        arithmetic is the recursion re-associated, not an approximation (tested against the
        literal step, an independent square-root recursion and the batch fit).
        """
        r, sig = self._pending, self._sigma
        gn = self._gn
        # g = P_b w from P_b's upper triangle (the step's one read pass, half of P_b), then the
        # pending rows, -Uᵀ (U w); BLAS threads held at torch's count (see `_blas`)
        with self._threads:
            self._symv_pb(wn, y=gn)
            if r:
                u = self._un[:r]
                gn -= np.dot(np.dot(u, wn), u)
        gn *= sig  # g = P w
        alpha, scale = self._finish(wn, pn, gn, float(np.dot(wn, gn)))
        # P_new = scale (P - g gᵀ/α) = scale σ (P_b - Uᵀ U - u uᵀ), u = g / √(α σ) (α, σ > 0)
        np.multiply(gn, 1.0 / math.sqrt(alpha * sig), out=self._un[r])
        self._end_step(sig * scale)

    def _step_sqrt(self, w: Tensor, p: Tensor) -> None:
        """The Potter square-root step (``λ < 1`` without a cap), ``S = σ (S_b - Uᵀ V)``.

        ``f = Sᵀ w``, ``α = λ + fᵀ f``, ``g = S f = P w``, then
        ``S <- scale^½ (S - β g fᵀ)`` with ``β = 1 / (α + √(λ α))`` (Potter 1963): ``P = S Sᵀ``
        stays positive semi-definite by construction however large its condition number. Two
        read passes over ``S_b`` per sample.
        """
        s, f, g = self._m, self._f, self._g
        r, sig = self._pending, self._sigma
        u, v, x = self._u[:r], self._v[:r], self._x[:r]
        torch.mv(s.T, w, out=f)
        if r:
            torch.mv(u, w, out=x)
            f.addmv_(v.T, x, alpha=-1.0)
        f.mul_(sig)  # f = Sᵀ w
        wpw = float(torch.dot(f, f))
        if not wpw < _ALPHA_MAX:  # before g = S f can overflow
            self._finish(w.numpy(), p.numpy(), g.numpy(), wpw)
        torch.mv(s, f, out=g)
        if r:
            torch.mv(v, f, out=x)
            g.addmv_(u.T, x, alpha=-1.0)
        g.mul_(sig)  # g = S f = P w
        alpha, scale = self._finish(w.numpy(), p.numpy(), g.numpy(), wpw)
        beta = 1.0 / (alpha + math.sqrt(self.forgetting * alpha))
        # S_new = √scale (S - β g fᵀ) = √scale σ (S_b - Uᵀ V - (β/σ) g fᵀ)
        torch.mul(g, beta / sig, out=self._u[r])
        self._v[r].copy_(f)
        self._end_step(sig * math.sqrt(scale))

    def _end_step(self, sigma: float) -> None:
        """Count the pending row, fold when full, refresh the tracked trace now and then."""
        self._pending += 1
        self._sigma = sigma
        if self._pending == self._rank:
            self._flush()
        self.n_updates += 1
        if self._track_trace and self.n_updates % _TRACE_REFRESH == 0:
            self._flush()
            m = self._m
            self._trace = float(m.pow(2).sum() if self._sqrt_form else m.diagonal().sum())

    def _step_reference(self, w: Tensor, p: Tensor) -> None:
        """The literal step on the materialised ``P`` (or ``S``): reference for :meth:`_step`."""
        self._flush()
        m = self._m
        if not self._sqrt_form:
            m.copy_(_blas.mirror_upper(m))  # materialise P (its upper triangle is unchanged)
        if self._sqrt_form:
            f = m.T @ w
            g = m @ f
            alpha, scale = self._finish(w.numpy(), p.numpy(), g.numpy(), float(f @ f))
            beta = 1.0 / (alpha + math.sqrt(self.forgetting * alpha))
            m.addr_(g, f, beta=math.sqrt(scale), alpha=-beta * math.sqrt(scale))
        else:
            g = m @ w
            alpha, scale = self._finish(w.numpy(), p.numpy(), g.numpy(), float(w @ g))
            m.addr_(g, g, beta=scale, alpha=-scale / alpha)
        self.n_updates += 1

    def __repr__(self) -> str:
        return (
            f"RecursiveLeastSquares(N={self.model.num_control_points}, "
            f"out={self.model.out_features}, forgetting={self.forgetting}, "
            f"prior_strength={self.prior_strength:.3g}, n_updates={self.n_updates})"
        )
