"""Per-joint bases: closed forms against the literal paper constructions."""

from __future__ import annotations

import math

import numerics
import pytest
import torch

from kbmap_torch import basis

TH = torch.linspace(-math.pi + 1e-3, math.pi - 1e-3, 2001, dtype=torch.float64)
# A closed-form basis value: a trig evaluation of an angle ≤ π (u·π) and a few-term affine
# combination (≤ 8 roundings) of terms ≤ 1 (spline values ≤ 2/3): two such evaluations differ
# by at most this.
BASIS_TOL = numerics.roundoff(math.pi, ops=8)


@pytest.mark.parametrize("alpha", [0.2, math.pi / 4, math.pi / 3, 1.2, math.pi / 2, 2.0])
def test_bezier_half_angle_form_equals_tan_form(alpha: float) -> None:
    fast = basis.revolute_basis(TH, basis.bezier_matrix(alpha))
    ref = basis.bezier_basis_tan(TH, alpha)
    assert torch.allclose(fast, ref, atol=1e-11, rtol=0)


def test_spline_closed_form_equals_piecewise_construction() -> None:
    fast = basis.revolute_basis(TH, basis.spline_matrix())
    ref = basis.spline_basis_piecewise(TH)
    assert (fast - ref).abs().max() <= BASIS_TOL
    # partition of unity, range [0, 2/3] (MATH.md §3): exact but for the rounding
    assert torch.allclose(fast.sum(-1), torch.ones_like(TH), rtol=0, atol=BASIS_TOL)
    assert fast.min() >= -BASIS_TOL and fast.max() <= 2 / 3 + BASIS_TOL


def test_spline_piecewise_is_continuous_at_segment_borders() -> None:
    for b in (-math.pi / 3, math.pi / 3, math.pi - 1e-12):
        left = basis.spline_basis_piecewise(torch.tensor([b - 1e-9], dtype=torch.float64))
        right = basis.spline_basis_piecewise(torch.tensor([b + 1e-9], dtype=torch.float64))
        # continuous: the two sides 2e-9 apart differ by |φ'| · 2e-9 (|φ'| ≤ 2/3 for the
        # spline: φ = 1/3 + (2/3) cos(θ - c) on each piece) plus the rounding
        assert (left - right).abs().max() <= 2 / 3 * 2e-9 + BASIS_TOL


def test_bezier_end_points_at_plus_minus_alpha() -> None:
    # Appendix I: the centred parameter puts b0 at θ = -α and b2 at θ = +α (MATH.md §2).
    alpha = 0.9
    m = basis.bezier_matrix(alpha)
    phi = basis.revolute_basis(torch.tensor([-alpha, 0.0, alpha], dtype=torch.float64), m)
    tol = numerics.roundoff(float(m.abs().max()), ops=8)  # the matrix's terms set the scale
    assert torch.allclose(phi[0], torch.tensor([1.0, 0, 0], dtype=torch.float64), atol=tol)
    assert torch.allclose(phi[2], torch.tensor([0, 0, 1.0], dtype=torch.float64), atol=tol)


@pytest.mark.parametrize("name", ["spline", "bezier"])
def test_no_pole_at_pi_and_periodic(name: str) -> None:
    m = basis.revolute_matrix(name, math.pi / 4)
    th = torch.tensor([-math.pi, math.pi, 3 * math.pi, -5 * math.pi], dtype=torch.float64)
    phi = basis.revolute_basis(th, m)
    assert torch.isfinite(phi).all()
    # the same angle mod 2π: fl(5π) is off by u·5π, carried by the slope (|φ'| ≤ the
    # matrix's largest entry times 2: [1, cos, sin] has unit derivatives), plus the rounding
    scale = float(m.abs().max())
    tol = 2 * scale * numerics.roundoff(5 * math.pi) + numerics.roundoff(scale, ops=8)
    assert (phi - phi[0]).abs().max() <= tol
    if name == "bezier":  # MATH.md §3: weights at θ = π, α = 45°
        # (float64 constants: float32 ones were 6e-8 off, which the old default rtol=1e-5 hid)
        expected = torch.tensor(
            [1.7071067811865475, -2.414213562373095, 1.7071067811865475], dtype=torch.float64
        )
        assert torch.allclose(phi[0], expected, rtol=0, atol=tol)


@pytest.mark.parametrize("name", ["spline", "bezier"])
def test_revolute_derivative_matches_finite_differences(name: str) -> None:
    m = basis.revolute_matrix(name, 1.1)
    h = 1e-6
    num = (basis.revolute_basis(TH + h, m) - basis.revolute_basis(TH - h, m)) / (2 * h)
    assert torch.allclose(basis.revolute_basis(TH, m, derivative=True), num, atol=1e-8)


@pytest.mark.parametrize("form", ["affine", "quadratic"])
def test_prismatic_basis_and_derivative(form: str) -> None:
    u = torch.linspace(-0.5, 1.5, 41, dtype=torch.float64)
    lo, hi = torch.tensor(0.1, dtype=torch.float64), torch.tensor(0.6, dtype=torch.float64)
    phi = basis.prismatic_basis(u, lo, hi, form)
    # τ = (u - lo)/(hi - lo) ∈ [-1.2, 2.8] and its powers (≤ 8): a few roundings of terms ≤ 8
    assert torch.allclose(phi.sum(-1), torch.ones_like(u), rtol=0, atol=numerics.roundoff(8.0, 8))
    h = 1e-6
    num = basis.prismatic_basis(u + h, lo, hi, form) - basis.prismatic_basis(u - h, lo, hi, form)
    num = num / (2 * h)
    assert torch.allclose(basis.prismatic_basis(u, lo, hi, form, derivative=True), num, atol=1e-7)
    # the limits map to tau = 0 and 1
    ends = basis.prismatic_basis(torch.stack([lo, hi]), lo, hi, form)
    assert torch.allclose(ends[0, 0], torch.tensor(1.0, dtype=torch.float64))
    assert torch.allclose(ends[1, -1], torch.tensor(1.0, dtype=torch.float64))


def test_unknown_names_raise() -> None:
    with pytest.raises(ValueError, match="unknown revolute basis"):
        basis.revolute_matrix("nurbs")
    with pytest.raises(ValueError, match="unknown prismatic form"):
        basis.prismatic_basis(torch.zeros(2), 0.0, 1.0, "cubic")
    with pytest.raises(ValueError, match="alpha"):
        basis.bezier_matrix(math.pi)
