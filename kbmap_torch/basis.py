r"""Per-joint bases of a Kinematic Bézier Map: values and first derivatives.

A KB-Map's normalised weight of control point ``i`` is a product of per-joint vectors
(MATH.md §1): ``w_i(θ) = Π_k φ_{i_k}(θ_k)``. This module computes those vectors.

Revolute joints
---------------
*Bézier* (paper eq. 2-4). With ``τ(θ) = tan(θ/2) / (2 tan(α/2))`` and the *centred* Bernstein
parameter ``s = τ + 1/2`` (Appendix I: θ = 0 in the middle of the arc, end points at ±α), and
``γ = cos α``::

    φ(θ) = [B0(s), γ B1(s), B2(s)] / (B0(s) + γ B1(s) + B2(s)).

Multiplying numerator and denominator by ``4 tan²(α/2) cos²(θ/2)`` gives the half-angle form
(MATH.md §3) with ``t = tan(α/2)``, ``u = t cos(θ/2) - sin(θ/2)``, ``v = t cos(θ/2) + sin(θ/2)``::

    φ(θ) = [u², 2γ u v, v²] / (2 (1 - γ)),

whose denominator is a constant. Expanding the squares, ``φ(θ) = M_α · [1, cos θ, sin θ]`` for a
constant 3x3 matrix ``M_α`` (:func:`bezier_matrix`). Evaluating through ``M_α`` has no pole at
θ = ±π (``tan(θ/2)`` has one), is 2π-periodic (angles outside [-π, π] wrap for free) and costs
one ``cos``/``sin`` per joint. :func:`bezier_basis_tan` is the literal eq. (2)-(4) reference.

*Spline* (Appendix III). Three Bézier segments with α = π/3 centred at ``c = -2π/3, 0, 2π/3``;
segment ``k`` has Bézier points ``((c_{k-1}+c_k)/2, c_k, (c_k+c_{k+1})/2)``. (The shifts printed
in eq. 14 are inconsistent; MATH.md §4 gives the construction used here, implemented literally in
:func:`spline_basis_piecewise`.) Working the half-angle form through, the weight of control
point ``k`` is the same expression on all three segments::

    φ_k(θ) = (1 + cos(θ - c_k)) / 3,

so the spline basis is smooth, lies in [0, 2/3] and sums to 1. :func:`spline_matrix` gives its
``M`` matrix. Both bases span exactly ``span{1, cos θ, sin θ}`` (MATH.md §3).

Prismatic joints (Section II-E)
-------------------------------
``τ(u) = (u - l_low) / (l_up - l_low)``; *affine* ``[1 - τ, τ]`` (2 control points) or
*quadratic* ``[(1-τ)², 2τ(1-τ), τ²]`` (degree 2 with equal weights, 3 control points).
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

__all__ = [
    "REVOLUTE_BASES",
    "PRISMATIC_FORMS",
    "bezier_matrix",
    "spline_matrix",
    "revolute_matrix",
    "trig_features",
    "revolute_basis",
    "prismatic_basis",
    "bezier_basis_tan",
    "spline_basis_piecewise",
]

REVOLUTE_BASES = ("spline", "bezier")
"""Names of the revolute bases: the spline (Appendix III) and the rational Bézier form (eq. 2-4)."""
PRISMATIC_FORMS = ("affine", "quadratic")
"""Names of the prismatic forms: affine (2 control points) or quadratic (3; Section II-E)."""
SPLINE_CENTRES = (-2.0 * math.pi / 3.0, 0.0, 2.0 * math.pi / 3.0)


def bezier_matrix(alpha: float, dtype: torch.dtype = torch.float64) -> Tensor:
    """``M_α (3, 3)`` with ``φ_bezier(θ) = M_α @ [1, cos θ, sin θ]`` (half-angle form, see module doc)."""
    if not (0.0 < alpha < math.pi):
        raise ValueError(f"alpha must lie in (0, pi), got {alpha}")
    t2 = math.tan(alpha / 2.0) ** 2
    t = math.tan(alpha / 2.0)
    g = math.cos(alpha)
    den = 2.0 * (1.0 - g)
    # u² = t²(1+c)/2 - t s + (1-c)/2 ; v² = t²(1+c)/2 + t s + (1-c)/2 ; uv = t²(1+c)/2 - (1-c)/2
    m = [
        [(t2 + 1) / 2, (t2 - 1) / 2, -t],
        [g * (t2 - 1), g * (t2 + 1), 0.0],
        [(t2 + 1) / 2, (t2 - 1) / 2, t],
    ]
    return torch.tensor(m, dtype=dtype) / den


def spline_matrix(dtype: torch.dtype = torch.float64) -> Tensor:
    """``M (3, 3)`` with ``φ_spline(θ) = M @ [1, cos θ, sin θ]``: rows ``[1, cos c_k, sin c_k] / 3``."""
    rows = [[1.0, math.cos(c), math.sin(c)] for c in SPLINE_CENTRES]
    return torch.tensor(rows, dtype=dtype) / 3.0


def revolute_matrix(
    basis: str, alpha: float = math.pi / 3, dtype: torch.dtype = torch.float64
) -> Tensor:
    """The ``(3, 3)`` change of basis from ``[1, cos θ, sin θ]`` to the named KB-Map basis."""
    if basis == "spline":
        return spline_matrix(dtype)
    if basis == "bezier":
        return bezier_matrix(alpha, dtype)
    raise ValueError(f"unknown revolute basis {basis!r}; expected one of {REVOLUTE_BASES}")


def trig_features(theta: Tensor, derivative: bool = False) -> Tensor:
    """``theta (...) -> (..., 3)``: ``[1, cos θ, sin θ]``, or its derivative ``[0, -sin θ, cos θ]``."""
    c, s = torch.cos(theta), torch.sin(theta)
    if derivative:
        return torch.stack([torch.zeros_like(theta), -s, c], dim=-1)
    return torch.stack([torch.ones_like(theta), c, s], dim=-1)


def revolute_basis(theta: Tensor, matrix: Tensor, derivative: bool = False) -> Tensor:
    """``theta (...) -> (..., 3)``: per-joint weights ``φ(θ)`` (or ``dφ/dθ``) for a basis matrix."""
    return trig_features(theta, derivative) @ matrix.to(theta.dtype).mT


def prismatic_basis(
    u: Tensor,
    low: Tensor | float,
    high: Tensor | float,
    form: str = "affine",
    derivative: bool = False,
) -> Tensor:
    """``u (...) -> (..., 2)`` (affine) or ``(..., 3)`` (quadratic) with ``τ = (u - low)/(high - low)``.

    With ``derivative=True`` returns ``dφ/du`` (the inner derivative ``1/(high - low)`` included).
    """
    scale = 1.0 / (high - low)
    tau = (u - low) * scale
    if form == "affine":
        if derivative:
            dtau = torch.ones_like(tau) * scale
            return torch.stack([-dtau, dtau], dim=-1)
        return torch.stack([1.0 - tau, tau], dim=-1)
    if form == "quadratic":
        if derivative:
            dtau = torch.ones_like(tau) * scale
            return (
                torch.stack([-2.0 * (1.0 - tau), 2.0 - 4.0 * tau, 2.0 * tau], dim=-1)
                * dtau[..., None]
            )
        return torch.stack([(1.0 - tau) ** 2, 2.0 * tau * (1.0 - tau), tau**2], dim=-1)
    raise ValueError(f"unknown prismatic form {form!r}; expected one of {PRISMATIC_FORMS}")


# --------------------------------------------------------------------------------------------
# Literal references (slow, not used on any hot path): what the fast forms are tested against.
# --------------------------------------------------------------------------------------------
def _bernstein2(s: Tensor) -> Tensor:
    return torch.stack([(1 - s) ** 2, 2 * s * (1 - s), s**2], dim=-1)


def bezier_basis_tan(theta: Tensor, alpha: float) -> Tensor:
    """Literal paper eq. (2)-(4) for one joint: ``τ = tan(θ/2)/(2 tan(α/2))``, ``s = τ + 1/2``.

    Has a pole at θ = ±π (reference only; valid for |θ| < π).
    """
    g = math.cos(alpha)
    s = torch.tan(theta / 2) / (2 * math.tan(alpha / 2)) + 0.5
    b = _bernstein2(s) * torch.tensor([1.0, g, 1.0], dtype=theta.dtype)
    return b / b.sum(-1, keepdim=True)


def spline_basis_piecewise(theta: Tensor) -> Tensor:
    """Literal Appendix III construction (MATH.md §4): pick the segment, evaluate its Bézier.

    ``theta (...) -> (..., 3)``; reference only.
    """
    th = torch.remainder(theta + math.pi, 2 * math.pi) - math.pi
    out = torch.zeros(th.shape + (3,), dtype=th.dtype)
    alpha = math.pi / 3
    for k, c in enumerate(SPLINE_CENTRES):
        local = torch.remainder(th - c + math.pi, 2 * math.pi) - math.pi
        mask = local.abs() <= math.pi / 3 + 1e-15
        s = torch.tan(local / 2) / (2 * math.tan(alpha / 2)) + 0.5
        b0, b1, b2 = _bernstein2(s).unbind(-1)
        den = b0 + 0.5 * b1 + b2
        seg = torch.zeros_like(out)
        seg[..., (k - 1) % 3] = 0.5 * b0 / den
        seg[..., k] = 0.5 * (b0 + b1 + b2) / den
        seg[..., (k + 1) % 3] = 0.5 * b2 / den
        out = torch.where(mask[..., None], seg, out)
    return out
