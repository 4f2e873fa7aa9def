"""Exact (batch) learning: linear least squares for the control net (paper III-A), in float64.

``W G = P`` (eq. 6) with ``W (m, N)`` the feature matrix. Solved as a correction ``Δ`` to a prior
``G0`` (zero by default): ``G = G0 + argmin_Δ ||W Δ - (P - W G0)||² + λ ||Δ||²``.

- ``λ = 0``: ``torch.linalg.lstsq`` with the rank-revealing ``gelsd`` driver (SVD based); for
  an underdetermined system this is the minimum-norm ``Δ``, i.e. the solution closest to the
  prior (paper III-A: "the solution that lies closest to an a priori estimate").
- ``λ > 0``: ``Δ = V diag(s / (s² + λ)) Uᵀ R`` from one SVD ``W = U S Vᵀ``.
- ``λ = "auto"``/``"gcv"``: generalised cross-validation (Golub, Heath & Wahba 1979),
  ``GCV(λ) = m · RSS(λ) / (m - df(λ))²`` with ``df = Σ s²/(s² + λ)``, minimised over a log grid
  of λ and refined, all from the same SVD. ``"loo"``: exact leave-one-out residuals
  ``e_j / (1 - h_jj)`` (the hat matrix diagonal also comes from ``U``).

Conditioning (MATH.md §5): ``W`` of a 6-DoF map sampled in a ±45° box has a condition number of
~1e12, so everything here runs in float64 regardless of the model's dtype, and on the CPU
whatever the inputs' device (LAPACK's ``gelsd``/``gelsy`` have no CUDA counterpart, and the
small ridge-selection loops would be host-synchronised anyway); the caller copies the
``(N, o)`` result back to its module's device.
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass

import torch
from torch import Tensor

from ._batch import as_float_tensor, check_finite

__all__ = ["FitReport", "UnderdeterminedFitWarning", "solve_least_squares", "select_ridge"]

_RIDGE_MODES = ("auto", "gcv", "loo")


class UnderdeterminedFitWarning(UserWarning):
    """The data do not determine every control point; the result leans on the prior (or zero)."""


@dataclass(frozen=True)
class FitReport:
    """What a fit did, honestly.

    Attributes:
        n_samples: samples used (``m``).
        num_control_points: unknowns per output (``N``).
        rank: numerical rank of the (weighted) feature matrix.
        condition_number: ``s_max / s_min`` over its ``min(m, N)`` singular values (inf if rank
            deficient; NaN with the ``"gelsy"`` driver, which computes no singular values).
        ridge: the λ used (0 for plain least squares).
        ridge_mode: ``"fixed"``, ``"gcv"`` or ``"loo"``.
        train_rmse: root mean square of all residual entries (target units).
        train_max_error: largest per-sample Euclidean norm of the residual's first three entries
            (for a position or pose model: the position error, a distance; for other output
            layouts: of the first three outputs).
        underdetermined: ``rank < N``: the data leave directions to the prior.
        effective_dof: ``Σ s²/(s² + λ)`` (equals ``rank`` when λ = 0).
    """

    n_samples: int
    num_control_points: int
    rank: int
    condition_number: float
    ridge: float
    ridge_mode: str
    train_rmse: float
    train_max_error: float
    underdetermined: bool
    effective_dof: float

    def __str__(self) -> str:
        return (
            f"FitReport(m={self.n_samples}, N={self.num_control_points}, rank={self.rank}, "
            f"cond={self.condition_number:.3g}, ridge={self.ridge:.3g} ({self.ridge_mode}), "
            f"train_rmse={self.train_rmse:.3g}, train_max={self.train_max_error:.3g}"
            + (", UNDERDETERMINED" if self.underdetermined else "")
            + ")"
        )


def _gcv_scores(s2: Tensor, z2: Tensor, rss_perp: Tensor, m: int, lams: Tensor) -> Tensor:
    """GCV(λ) = m · RSS(λ) / (m − df(λ))² for each λ ≥ 0.

    ``s2 (k,)`` squared *significant* singular values, ``z2 (k,)`` squared row norms of ``Uᵀ R``
    on them, ``rss_perp`` the part of ``R`` outside their span (unfit at any λ). At λ = 0 this
    is the plain least-squares (pseudo-inverse) score, df = k.
    """
    lam = lams[:, None]
    f = lam / (s2[None, :] + lam)  # residual filter factors; 0 at λ = 0
    rss = (f**2 * z2[None, :]).sum(1) + rss_perp
    df = (s2[None, :] / (s2[None, :] + lam)).sum(1)
    return m * rss / (m - df).clamp_min(1e-12) ** 2


def _loo_scores(u: Tensor, s2: Tensor, z: Tensor, r: Tensor, lams: Tensor) -> Tensor:
    """Mean squared leave-one-out residual for each λ ≥ 0 (exact for ridge regression)."""
    out = []
    for lam in lams:
        filt = s2 / (s2 + lam)  # (k,)
        fitted = u @ (filt[:, None] * z)  # (m, out)
        h = (u**2 @ filt).clamp_max(1 - 1e-12)  # (m,) hat diagonal
        e = (r - fitted) / (1 - h)[:, None]
        out.append((e**2).sum(1).mean())
    return torch.stack(out)


def select_ridge(
    u: Tensor, s: Tensor, r: Tensor, mode: str = "gcv", n_grid: int = 81, rcond: float = 0.0
) -> tuple[float, Tensor]:
    """Choose λ ≥ 0 by GCV or LOO from an SVD ``W = U diag(s) Vᵀ`` and residual target ``r (m, o)``.

    Candidates: λ = 0 (plain least squares, so noise-free data keep their exact fit) and a log
    grid ``s_max² · [1e-30, 1]``, refined around the best grid point. Singular values at or
    below ``rcond · s_max`` count as zero (their directions stay at the prior).
    Returns ``(λ, scores_on_the_final_grid)``.
    """
    m = r.shape[0]
    smax2 = float(s.max() ** 2) if s.numel() else 0.0
    if smax2 == 0.0:
        raise ValueError("cannot choose a ridge: the feature matrix is zero (all weights zero?)")
    keep = s > rcond * s.max()
    u, s = u[:, keep], s[keep]
    s2 = s**2
    z = u.mT @ r  # (k, o)
    z2 = (z**2).sum(1)
    rss_perp = ((r - u @ z) ** 2).sum()  # computed directly: ||r||² - ||z||² cancels badly

    def scores(lams: Tensor) -> Tensor:
        if mode == "loo":
            return _loo_scores(u, s2, z, r, lams)
        return _gcv_scores(s2, z2, rss_perp, m, lams)

    lams = torch.cat(
        [
            torch.zeros(1, dtype=torch.float64),
            smax2 * torch.logspace(-30, 0, n_grid, dtype=torch.float64),
        ]
    )
    sc = scores(lams)
    i = int(torch.argmin(sc))
    if i == 0:  # λ = 0 wins: keep the exact least-squares solution
        return 0.0, sc
    lo = math.log10(float(lams[max(i - 1, 1)]))
    hi = math.log10(float(lams[min(i + 1, n_grid)]))
    fine = torch.logspace(lo, hi, 21, dtype=torch.float64)
    sc_f = scores(fine)
    j = int(torch.argmin(sc_f))
    return float(fine[j]), sc_f


_CPU = torch.device("cpu")


def _check_finite_matrix(x: Tensor, name: str, what: str) -> None:
    """``ValueError`` naming how many entries of ``x (m, k)`` are NaN/inf and in which rows
    (LAPACK would otherwise fail with an "INTERNAL ASSERT FAILED ... report a bug")."""
    bad = ~torch.isfinite(x)
    if bool(bad.any()):
        rows = torch.nonzero(bad.any(1)).flatten()
        shown = rows[:8].tolist()
        more = f", ... ({rows.numel()} rows)" if rows.numel() > 8 else ""
        raise ValueError(
            f"{name} holds {int(bad.sum())} NaN/inf value(s), in rows {shown}{more}: {what}"
        )


def _check_weights(sample_weight: Tensor, m: int) -> Tensor:
    sw = as_float_tensor(sample_weight, "sample_weight").to(device=_CPU, dtype=torch.float64)
    if sw.dim() == 2 and sw.shape[1] == 1:
        sw = sw[:, 0]
    if sw.dim() != 1 or sw.shape[0] != m:
        raise ValueError(f"sample_weight: expected shape ({m},), got {tuple(sw.shape)}")
    check_finite(sw, "sample_weight")
    if bool((sw < 0).any()):
        raise ValueError("sample_weight: weights must be non-negative")
    if not bool((sw > 0).any()):
        raise ValueError("sample_weight: all weights are zero")
    return sw


def _weighted(
    w: Tensor, p: Tensor, sample_weight: Tensor | None
) -> tuple[Tensor, Tensor, Tensor | None]:
    """The rows of positive weight of ``w (m, N)``, ``p (m, o)`` and the square roots of their
    weights ``(m', 1)`` (None without weights)."""
    if sample_weight is None:
        return w, p, None
    sw = _check_weights(sample_weight, w.shape[0])
    keep = sw > 0
    return w[keep], p[keep], sw[keep].sqrt()[:, None]


def _check_inputs(w: Tensor, p: Tensor, ridge: float | str, driver: str) -> None:
    _check_finite_matrix(
        w,
        "the feature matrix W",
        "the basis cannot represent these inputs (joint values far outside a prismatic "
        "joint's limits, or an unusable basis parameter)",
    )
    _check_finite_matrix(p, "target", "every target must be a finite number")
    if w.shape[0] == 0:
        raise ValueError("cannot fit from 0 samples")
    if isinstance(ridge, str):
        if ridge not in _RIDGE_MODES:
            raise ValueError(f"ridge must be a float >= 0 or one of {_RIDGE_MODES}, got {ridge!r}")
    elif isinstance(ridge, bool) or not (
        isinstance(ridge, (int, float)) and math.isfinite(ridge) and ridge >= 0
    ):
        raise ValueError(
            f"ridge must be a finite float >= 0 or one of {_RIDGE_MODES}, got {ridge!r}"
        )
    if driver not in ("gelsd", "gelsy"):
        raise ValueError(f"driver must be 'gelsd' or 'gelsy', got {driver!r}")


def _svd_solve(
    ww: Tensor, rw: Tensor, ridge: float | str, cut: float
) -> tuple[Tensor, Tensor, float, str, float]:
    """The ridge solve ``(W^T W + λ I)^{-1} W^T r`` from one SVD of ``ww (m, N)`` (λ fixed or
    chosen by GCV / LOO): ``(Δ (N, o), singular values, λ, mode, effective dof)``."""
    m = ww.shape[0]
    u, s, vh = torch.linalg.svd(ww, full_matrices=False)
    if isinstance(ridge, str):
        mode = "loo" if ridge == "loo" else "gcv"
        lam, _ = select_ridge(u, s, rw, mode=mode, rcond=cut)
        if m <= int((s > cut * s[0]).sum()):
            warnings.warn(
                f"ridge={ridge!r} with {m} samples for rank {int((s > cut * s[0]).sum())}: "
                "no residual degrees of freedom, so cross-validation cannot tell noise from "
                f"signal; λ = {lam:.3g} is a guess (use more samples or a fixed ridge)",
                UserWarning,
                stacklevel=4,  # the caller of fit_exact / of solve_least_squares' caller
            )
    else:
        lam, mode = float(ridge), "fixed"
    significant = s > cut * s[0]
    if lam > 0:
        filt = s / (s**2 + lam)
    else:
        filt = torch.where(significant, 1.0 / s, torch.zeros_like(s))
    delta = vh.mT @ (filt[:, None] * (u.mT @ rw))
    dof = float((s**2 / (s**2 + lam)).sum()) if lam > 0 else float(significant.sum())
    return delta, s, lam, mode, dof


def _lstsq_solve(ww: Tensor, rw: Tensor, cut: float, driver: str) -> tuple[Tensor, Tensor, int]:
    """``torch.linalg.lstsq`` (λ = 0): ``(Δ, singular values (gelsd; empty for gelsy), rank
    (gelsy's pivoted QR; -1 for gelsd))``."""
    try:
        sol = torch.linalg.lstsq(ww, rw, rcond=cut, driver=driver)
    except RuntimeError as exc:  # LAPACK argument errors surface as INTERNAL ASSERTs
        raise ValueError(
            f"least squares ({driver}) failed on a finite {ww.shape[0]} x {ww.shape[1]} "
            f"system: {str(exc).splitlines()[0][:200]}"
        ) from exc
    if driver == "gelsd":
        return sol.solution, sol.singular_values, -1
    return sol.solution, torch.empty(0, dtype=torch.float64), int(sol.rank)


def solve_least_squares(
    w: Tensor,
    target: Tensor,
    *,
    ridge: float | str = 0.0,
    prior: Tensor | None = None,
    sample_weight: Tensor | None = None,
    rcond: float | None = None,
    driver: str = "gelsd",
) -> tuple[Tensor, FitReport]:
    """Solve ``min_G Σ_j w_j ||W_j G - P_j||² + λ ||G - G0||²`` in float64 on the CPU.

    Args:
        w: ``(m, N)`` feature matrix.
        target: ``(m, o)`` targets.
        ridge: λ ≥ 0, or ``"auto"``/``"gcv"``/``"loo"`` (λ = 0 is a candidate, so noise-free
            data keep their exact fit).
        prior: ``(N, o)`` control net ``G0`` (default zero).
        sample_weight: ``(m,)`` non-negative weights, not all zero. Zero-weight samples are
            dropped before anything else (they change neither the solution nor the GCV score).
        rcond: relative singular value cut-off for the rank (default ``eps · max(m, N)``).
        driver: ``torch.linalg.lstsq`` driver for ``λ = 0``: ``"gelsd"`` (SVD; exact rank and
            condition number) or ``"gelsy"`` (QR with column pivoting, also rank-revealing and
            faster for many joints; the report's condition number is then NaN: not computed).

    Returns:
        ``(G (N, o) float64 on the CPU, FitReport)``. The report's errors are unweighted, over
        the samples with positive weight.

    Raises:
        ValueError: NaN/inf in ``w`` (e.g. a basis evaluated far outside its range) or in
            ``target``, bad ``ridge``/``driver``/``sample_weight``, or no samples.
    """
    w = w.detach().to(device=_CPU, dtype=torch.float64)
    p = target.detach().to(device=_CPU, dtype=torch.float64)
    m, n = w.shape
    _check_inputs(w, p, ridge, driver)
    g0 = (
        prior.detach().to(device=_CPU, dtype=torch.float64)
        if prior is not None
        else torch.zeros(n, p.shape[1], dtype=torch.float64)
    )
    w, p, sq = _weighted(w, p, sample_weight)
    m = w.shape[0]
    r = p - w @ g0
    ww, rw = (w * sq, r * sq) if sq is not None else (w, r)
    cut = rcond if rcond is not None else torch.finfo(torch.float64).eps * max(m, n)

    if isinstance(ridge, str) or ridge > 0:
        delta, sv, lam, mode, dof = _svd_solve(ww, rw, ridge, cut)
        qr_rank = -1
    else:
        delta, sv, qr_rank = _lstsq_solve(ww, rw, cut, driver)
        lam, mode, dof = 0.0, "fixed", math.nan
    if sv.numel():
        rank = int((sv > cut * sv[0]).sum())
        cond = float(sv[0] / sv[-1]) if float(sv[-1]) > 0 and rank == min(m, n) else math.inf
    else:  # gelsy: the rank comes from its pivoted QR; no singular values, no condition number
        rank, cond = qr_rank, math.nan
    if lam == 0:
        dof = float(rank)
    g = g0 + delta
    res = w @ g - p
    check_finite(res, "fit residual")
    rmse = float(res.pow(2).mean().sqrt())
    k = min(3, res.shape[1])
    max_err = float(res[:, :k].norm(dim=1).max())
    under = rank < n
    if under:
        warnings.warn(
            f"underdetermined fit: rank {rank} < {n} control points from {m} samples; "
            + (
                "the undetermined part stays at the prior"
                if prior is not None
                else "the minimum-norm solution is used"
            )
            + (f" (ridge {lam:.3g} regularises it)" if lam > 0 else ""),
            UnderdeterminedFitWarning,
            stacklevel=3,
        )
    report = FitReport(
        n_samples=m,
        num_control_points=n,
        rank=rank,
        condition_number=cond,
        ridge=lam,
        ridge_mode=mode,
        train_rmse=rmse,
        train_max_error=max_err,
        underdetermined=under,
        effective_dof=dof,
    )
    return g, report
