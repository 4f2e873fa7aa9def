"""Per-joint bases: the public contract that the layer's own calls do not exercise.

Mutation testing (issue 16, ``make mutation``) found mutants of kbmap_torch/basis.py that no
test killed because the layer always calls these functions with 1-D inputs, explicit keyword
values and matching dtypes: batch shapes ``(...)``, the defaults, dtype handling, angles
outside ``[-π, π]`` and the points where a spline segment's local parameter has its pole.
Ground truths: ``cos``/``sin`` written out here and the closed form on wrapped angles.
"""

from __future__ import annotations

import math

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
    assert torch.allclose(m32.double(), m64, atol=1e-7)
    out32 = basis.revolute_basis(th.float(), m64)  # the matrix follows theta's dtype
    assert out32.dtype == torch.float32
    assert torch.allclose(out32.double(), basis.revolute_basis(th, m64), atol=1e-6)


def test_literal_references_accept_batch_shapes() -> None:
    th = _grid2d() * 0.9  # |θ| < π: the tan form has its pole at ±π
    for fn in (lambda t: basis.bezier_basis_tan(t, 0.8), basis.spline_basis_piecewise):
        out = fn(th)
        assert out.shape == (4, 5, 3)
        assert torch.allclose(out, fn(th.flatten()).reshape(4, 5, 3), atol=1e-15)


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
    assert (out - ref).abs().max() < 1e-12
