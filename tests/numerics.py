"""Tolerances that follow from the numerics (issue 23), for tests and their reviewers.

A check near the rounding level passes on one CPU and fails on the next (other BLAS code paths
block and vectorise sums differently; ``MKL_CBWR``, ``ATEN_CPU_CAPABILITY``): each bound here
is a first-order error estimate times a stated margin, never a number just above what one
machine printed. ``make test-numerics`` re-runs the sensitive tests on other code paths.

* :func:`roundoff`: two evaluations of the same formula in a different order (a fast path
  against its reference, a compiled step against numpy). Each of ``ops`` sequential
  operations contributes at most ``u`` relative to the magnitudes involved
  (Higham, *Accuracy and Stability of Numerical Algorithms*, §3.1: ``|fl(xᵀy) - xᵀy| ≤
  γ_n |x|ᵀ|y|``), so ``|a - b| ≤ 2 γ_ops · scale`` with ``scale`` the size of the terms summed
  (not of the result, which may cancel).
* :func:`recursion`: two implementations of the same ``steps``-step recursion (RLS forms and
  steps), first order in ``u`` with the gain of the state's condition number.
* :func:`lstsq`: the forward error of a least-squares fit with a zero (or tiny) residual by a
  backward-stable solver (QR / SVD), ``|δx| / |x| ≲ κ(W) · u`` times a modest function of the
  dimensions (Higham §20.1); on outputs of size ``scale``. Fits with a real residual add
  ``κ² u · |r| / |W||x|``, which callers with noise pass as their own scale.

The margin (default 10) absorbs the dimension-dependent constants, which no test tightens:
it is stated once here rather than chosen per test.
"""

from __future__ import annotations

import torch

F64 = torch.float64
MARGIN = 10.0


def unit_roundoff(dtype: torch.dtype = F64) -> float:
    """``u = ε / 2`` of a floating dtype (1.1e-16 for float64, 6.0e-8 for float32)."""
    return float(torch.finfo(dtype).eps) / 2.0


def gamma(n: int, dtype: torch.dtype = F64) -> float:
    """Higham's ``γ_n = n u / (1 - n u)``: the relative error bound of ``n`` sequential
    roundings."""
    nu = n * unit_roundoff(dtype)
    if nu >= 1.0:
        raise ValueError(f"gamma({n}): n u = {nu:.3g} >= 1, no bound")
    return nu / (1.0 - nu)


def recursion(
    condition_number: float,
    steps: int,
    scale: float,
    dtype: torch.dtype = F64,
    margin: float = MARGIN,
) -> float:
    """Bound on ``|a - b|`` between two implementations of the same ``steps``-step recursion
    (a recursive least-squares learner against its literal step, its compiled step, another
    form): each step adds a relative error ``u`` which later steps carry with gain up to the
    condition number of the state they multiply by (``P``'s for RLS, a normal-equations
    quantity: ``κ(P) = κ(W)²`` at worst), so ``margin · steps · κ · u · scale`` (first order)."""
    return margin * int(steps) * float(condition_number) * unit_roundoff(dtype) * float(scale)


def rls_tolerances(
    features: torch.Tensor,
    targets: torch.Tensor,
    prior_strength: float,
    forgetting: float = 1.0,
    net: torch.Tensor | None = None,
    margin: float = MARGIN,
) -> tuple[float, float, float]:
    """``(errors / net, covariance, condition bound)`` tolerances for two implementations of
    the same recursive least-squares run over ``features (n, N)`` / ``targets (n, out)``.

    ``P_n^{-1} = Σ λ^{n-j} w_j w_jᵀ + λ^n δ I``, so ``λ_max(P) ≤ 1 / (δ λ^n)`` and
    ``λ_min(P) ≥ 1 / (max|w|² Σ_k λ^k + δ)``: ``κ(P)`` is bounded a priori (a trace cap only
    rescales ``P``, which leaves ``κ`` alone). Values are compared on the scale of the
    targets plus the net's contribution ``max|G| · max|w|`` (``net``: the final net of the
    run; without it the targets' scale stands in for ``max|G|``).
    """
    n = int(features.shape[0])
    lam, delta = float(forgetting), float(prior_strength)
    w2 = float(features.pow(2).sum(-1).max())
    info_max = w2 * sum(lam**k for k in range(n)) + delta
    p_max = 1.0 / (delta * lam**n)
    kappa = info_max * p_max
    g = float(targets.abs().max()) if net is None else float(net.abs().max())
    scale = float(targets.abs().max()) + g * w2**0.5
    return (
        recursion(kappa, n, scale, margin=margin),
        recursion(kappa, n, p_max, margin=margin),
        kappa,
    )


def dot_scale(w: torch.Tensor, g: torch.Tensor) -> float:
    """The size of the terms summed in ``w @ g`` (``max |w| @ |g|``): the ``scale`` of
    :func:`roundoff` for a product with features ``w (..., N)`` and a net ``g (N, out)``."""
    return float((w.detach().abs().double() @ g.detach().abs().double()).max())


def roundoff(scale: float, ops: int = 1, dtype: torch.dtype = F64, margin: float = MARGIN) -> float:
    """Bound on ``|a - b|`` for two orderings of the same ``ops``-deep computation whose terms
    have magnitude ``scale``: ``margin · 2 γ_ops · scale``."""
    return margin * 2.0 * gamma(max(int(ops), 1), dtype) * float(scale)


def lstsq(
    condition_number: float, scale: float, dtype: torch.dtype = F64, margin: float = MARGIN
) -> float:
    """Forward-error bound of a backward-stable zero-residual least-squares fit on outputs of
    size ``scale``: ``margin · κ · u · scale``."""
    return margin * float(condition_number) * unit_roundoff(dtype) * float(scale)


def _rows(a: torch.Tensor, n: int) -> torch.Tensor:
    return a.detach().reshape(-1, n).to(F64)


def fit_error(
    condition_number: float,
    features: torch.Tensor,
    coefficients: torch.Tensor,
    dtype: torch.dtype = F64,
    margin: float = MARGIN,
) -> float:
    """Bound on ``|w(q)·ĉ - f(q)|`` for a zero-residual fit ``ĉ`` of a function ``f`` the model
    represents exactly, evaluated at points ``q`` with feature rows ``features (..., N)``.

    The solve's forward error per output column is ``‖δc_j‖ ≤ κ u ‖c_j‖`` (:func:`lstsq`; it
    covers the rounding of the training targets and features too, as backward errors), and
    Cauchy–Schwarz carries it to a point: ``|w(q)·δc_j| ≤ ‖w(q)‖ ‖δc_j‖``. So the bound is
    ``margin · κ · u · max_q ‖w(q)‖ · max_j ‖c_j‖``: far outside the training region the
    features grow and amplify the coefficient error by ``‖w(q)‖``, which this accounts for.
    ``coefficients (N, outputs)`` is the fitted control net; ``dtype`` the solve's.
    """
    n = features.shape[-1]
    w_norm = float(_rows(features, n).norm(dim=-1).max())
    c_norm = float(coefficients.detach().reshape(n, -1).to(F64).norm(dim=0).max())
    return lstsq(condition_number, w_norm * c_norm, dtype, margin)


def contraction(
    features: torch.Tensor,
    coefficients: torch.Tensor,
    dtype: torch.dtype = F64,
    margin: float = MARGIN,
) -> float:
    """Bound on ``|a - b|`` for two evaluations of ``features @ coefficients`` (``(..., N)`` by
    ``(N, outputs)``) that sum the ``N`` products in another order or factorisation (a fast path
    against the dense reference): :func:`roundoff` with ``ops = N`` on the scale
    ``max |features| @ |coefficients|``, the size of the terms summed (Higham §3.1)."""
    n = features.shape[-1]
    scale = float(
        (_rows(features, n).abs() @ coefficients.detach().reshape(n, -1).to(F64).abs()).max()
    )
    return roundoff(scale, n, dtype, margin)


def lstsq_residual(
    condition_number: float,
    solution_norm: float,
    residual_norm: float,
    matrix_norm: float,
    dtype: torch.dtype = F64,
    margin: float = MARGIN,
) -> float:
    """Forward-error bound of a backward-stable least-squares solve with a real residual
    ``r = b - A x``: ``‖δx‖ ≤ margin · κ u (‖x‖ + κ ‖r‖ / ‖A‖)`` (Higham §20.1, Theorem 20.1:
    the residual term scales with κ²). With ``residual_norm = 0`` it is :func:`lstsq` on
    ``scale = ‖x‖``."""
    kappa = float(condition_number)
    scale = float(solution_norm) + kappa * float(residual_norm) / float(matrix_norm)
    return lstsq(kappa, scale, dtype, margin)


def layer_contraction(layer, theta: torch.Tensor) -> tuple[float, float]:  # noqa: ANN001
    """:func:`contraction` bounds of a ``KBMapLayer``'s value and Jacobian at ``theta``:
    ``features(θ) @ control_net`` and ``∂features/∂θ_k @ control_net`` (the feature rows of the
    Jacobian's column k, by forward-mode autodiff). For fast paths against the reference."""
    flat = theta.reshape(-1, theta.shape[-1]).detach()
    net = layer.control_net
    value = contraction(layer.features(flat), net, layer.dtype)
    dfeat = torch.func.vmap(torch.func.jacfwd(layer.features))(flat).movedim(-1, -2)
    return value, contraction(dfeat, net, layer.dtype)


def central_difference(
    scale: float,
    third: float,
    h: float,
    ops: int = 1,
    dtype: torch.dtype = F64,
    margin: float = MARGIN,
) -> float:
    """Bound on ``|(f(x + h) - f(x - h)) / 2h - f'(x)|`` for an ``f`` evaluated in ``ops``-deep
    arithmetic on terms of size ``scale``, with ``|f'''| ≤ third`` near ``x``: Taylor's
    remainder ``h² third / 6`` plus the two evaluations' rounding over ``2h``
    (``2 γ_ops scale / 2h``), times the margin."""
    return margin * (h * h * float(third) / 6.0 + gamma(max(int(ops), 1), dtype) * float(scale) / h)
