"""Per-joint bases: the public contract that the layer's own calls do not exercise.

Mutation testing (issue 16, ``make mutation``) found mutants of kbmap_torch/basis.py that no
test killed because the layer always calls these functions with 1-D inputs, explicit keyword
values and matching dtypes: batch shapes ``(...)``, the defaults, dtype handling, angles
outside ``[-π, π]`` and the points where a spline segment's local parameter has its pole.
Ground truths: ``cos``/``sin`` written out here and the closed form on wrapped angles.
"""

from __future__ import annotations

import math

import numerics
import pytest
import torch

from kbmap_torch import basis

F64 = torch.float64


def _grid2d() -> torch.Tensor:
    return torch.linspace(-3.0, 3.0, 20, dtype=F64).reshape(4, 5)


def test_trig_features_batch_shape_and_default() -> None:
    th = _grid2d()
    f = basis.trig_features(th)  # derivative=False is the default
    assert f.shape == (4, 5, 3)
    ref = torch.stack([torch.ones_like(th), torch.cos(th), torch.sin(th)], dim=-1)
    assert torch.equal(f, ref)
    d = basis.trig_features(th, derivative=True)
    assert torch.equal(d, torch.stack([torch.zeros_like(th), -torch.sin(th), torch.cos(th)], -1))


@pytest.mark.parametrize("name", ["spline", "bezier"])
def test_revolute_basis_batch_shape_and_dtype(name: str) -> None:
    th = _grid2d()
    m64 = basis.revolute_matrix(name, 1.0)
    flat = basis.revolute_basis(th.flatten(), m64)
    assert torch.allclose(basis.revolute_basis(th, m64), flat.reshape(4, 5, 3), atol=0)
    m32 = basis.revolute_matrix(name, 1.0, dtype=torch.float32)
    assert m32.dtype == torch.float32
    scale = float(m64.abs().max())
    # one rounding of each entry to float32
    u32 = numerics.unit_roundoff(torch.float32)
    assert torch.allclose(m32.double(), m64, rtol=0, atol=u32 * scale)
    out32 = basis.revolute_basis(th.float(), m64)  # the matrix follows theta's dtype
    assert out32.dtype == torch.float32
    # float32 evaluation: θ cast (u32·|θ| through unit-derivative trig features, times the
    # matrix's entries, 3 of them) plus a few-term combination in float32
    th_max = float(th.abs().max())
    tol = 3 * scale * numerics.roundoff(th_max, 1, torch.float32)
    tol += numerics.roundoff(scale, 8, torch.float32)
    assert torch.allclose(out32.double(), basis.revolute_basis(th, m64), rtol=0, atol=tol)


def test_literal_references_accept_batch_shapes() -> None:
    th = _grid2d() * 0.9  # |θ| < π: the tan form has its pole at ±π
    for fn in (lambda t: basis.bezier_basis_tan(t, 0.8), basis.spline_basis_piecewise):
        out = fn(th)
        assert out.shape == (4, 5, 3)
        # the same formula on the same values (only the batch layout differs): a few-term
        # evaluation's rounding at most (the tan form's terms reach tan(0.9π/2)² ≈ 40)
        tol = numerics.roundoff(40.0, ops=8)
        assert torch.allclose(out, fn(th.flatten()).reshape(4, 5, 3), rtol=0, atol=tol)


@pytest.mark.parametrize("form", ["affine", "quadratic"])
def test_prismatic_basis_batch_shape(form: str) -> None:
    u = torch.linspace(0.1, 0.4, 20, dtype=F64).reshape(4, 5)
    for derivative in (False, True):
        out = basis.prismatic_basis(u, 0.1, 0.4, form, derivative=derivative)
        flat = basis.prismatic_basis(u.flatten(), 0.1, 0.4, form, derivative=derivative)
        assert out.shape == (4, 5, 2 if form == "affine" else 3)
        assert torch.allclose(out, flat.reshape(out.shape), atol=0)


def test_prismatic_basis_default_form_is_affine() -> None:
    u = torch.tensor([0.0, 0.25, 1.0], dtype=F64)
    assert torch.equal(basis.prismatic_basis(u, 0.0, 1.0), torch.stack([1 - u, u], dim=-1))


def test_bezier_matrix_refuses_alpha_zero() -> None:
    with pytest.raises(ValueError, match="alpha"):
        basis.bezier_matrix(0.0)


def test_spline_piecewise_wraps_any_angle_and_has_no_pole() -> None:
    # angles far outside [-π, π] and the antipodes of the segment centres (±π/3, π), where the
    # segment *not* chosen would have its tan pole: the literal construction equals the closed
    # form of the wrapped angle everywhere
    base = torch.tensor([-math.pi, -math.pi / 3, 0.0, math.pi / 3, 1.0, math.pi], dtype=F64)
    th = torch.cat([base + 2 * math.pi * k for k in (-2, -1, 0, 1, 2)] + [base + 0.5])
    ref = basis.revolute_basis(th, basis.spline_matrix())
    out = basis.spline_basis_piecewise(th)
    assert torch.isfinite(out).all()
    # the wrap of θ up to 5π + 0.5 costs u·|θ|, carried by the slope (|φ'| ≤ 2/3), plus two
    # few-term evaluations' rounding
    th_max = float(th.abs().max())
    tol = 2 / 3 * numerics.roundoff(th_max, ops=2) + numerics.roundoff(math.pi, ops=8)
    assert (out - ref).abs().max() <= tol
