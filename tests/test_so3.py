"""kbmap_torch.so3 against independent references (SVD projection, Rodrigues, finite gradients)."""

from __future__ import annotations

import math

import numerics
import pytest
import torch

from kbmap_torch import so3
from kbmap_torch.pose import project_to_so3

F64 = torch.float64


def _random_rotations(n: int, seed: int = 0) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    q, r = torch.linalg.qr(torch.randn(n, 3, 3, generator=g, dtype=F64))
    q = q * torch.sign(torch.diagonal(r, dim1=-2, dim2=-1))[..., None, :]
    return q * torch.det(q)[..., None, None]


def _rodrigues(w: torch.Tensor) -> torch.Tensor:
    """Independent reference: exp([w]x) by the matrix exponential."""
    k = torch.zeros(w.shape[:-1] + (3, 3), dtype=w.dtype)
    k[..., 0, 1], k[..., 0, 2], k[..., 1, 2] = -w[..., 2], w[..., 1], -w[..., 0]
    return torch.linalg.matrix_exp(k - k.mT)


@pytest.mark.parametrize("shape", [(), (1,), (3, 1, 2)])
def test_project_is_a_proper_rotation_even_for_a_reflection_neighbourhood(shape):
    g = torch.Generator().manual_seed(1)
    m = torch.randn(shape + (3, 3), generator=g, dtype=F64)
    # flip the sign so that the nearest orthogonal matrix is a reflection for every input
    m = m * torch.sign(torch.det(m))[..., None, None] * -1.0
    r = so3.project(m)
    assert r.shape == m.shape
    eye = torch.eye(3, dtype=F64).expand_as(r)
    # an orthogonal factor to round-off: 3x3 products of unit-size entries (27 roundings)
    assert torch.allclose(r.mT @ r, eye, rtol=0, atol=numerics.roundoff(1.0, ops=27))
    assert torch.all(torch.det(r) > 0.999)
    # the reference: U diag(1, 1, det(U V^T)) V^T from an SVD
    u, _, vh = torch.linalg.svd(m)
    d = torch.ones(shape + (3,), dtype=F64)
    d[..., 2] = torch.det(u @ vh)
    ref = (u * d[..., None, :]) @ vh
    # the special polar factor's condition: ‖m‖ / (s_2 + s_3 det(UVᵀ)) (a flip on the smallest
    # singular direction makes it s_2 - s_3), on unit-size outputs
    s = torch.linalg.svdvals(m)
    kappa = float((s[..., 0] / (s[..., 1] + s[..., 2] * d[..., 2])).max())
    tol = 2 * numerics.lstsq(kappa, 1.0)
    assert torch.allclose(r, ref, rtol=0, atol=tol)
    assert torch.allclose(project_to_so3(m), ref, rtol=0, atol=tol)


def test_project_gradient_is_finite_at_a_rotation():
    r = _random_rotations(4).requires_grad_()
    out = project_to_so3(r)
    (
        out * torch.randn(out.shape, generator=torch.Generator().manual_seed(52), dtype=out.dtype)
    ).sum().backward()
    assert r.grad is not None and torch.isfinite(r.grad).all()
    assert torch.autograd.gradcheck(so3.project, (_random_rotations(3, 5).requires_grad_(),))


def test_exp_log_against_rodrigues_including_near_pi():
    g = torch.Generator().manual_seed(2)
    axis = torch.nn.functional.normalize(torch.randn(50, 3, generator=g, dtype=F64), dim=-1)
    angle = torch.linspace(0.0, math.pi - 1e-9, 50, dtype=F64)[:, None]
    w = axis * angle
    r = so3.exp(w)
    # two closed forms of exp (unit-size entries, sin/cos of angles ≤ π, ≈ 16 roundings)
    assert torch.allclose(r, _rodrigues(w), rtol=0, atol=numerics.roundoff(math.pi, ops=16))
    w_back = so3.log(r)
    assert torch.allclose(so3.exp(w_back), r, atol=1e-9)
    assert torch.allclose(w_back.norm(dim=-1), angle[:, 0], atol=1e-7)


def test_skew_vee_and_angle():
    g = torch.Generator().manual_seed(3)
    a, b = torch.randn(2, 7, 3, generator=g, dtype=F64)
    assert torch.allclose(so3.skew(a) @ b[..., None], torch.linalg.cross(a, b)[..., None])
    assert torch.allclose(so3.vee(so3.skew(a)), a)
    r = _random_rotations(7)
    w = torch.tensor([0.0, 0.0, 0.3], dtype=F64)
    assert torch.allclose(so3.angle_between(r @ _rodrigues(w), r), torch.full((7,), 0.3, dtype=F64))


def test_polar_newton_schulz_converges_near_a_rotation():
    r = _random_rotations(5)
    noisy = r + 1e-4 * torch.randn(5, 3, 3, dtype=F64, generator=torch.Generator().manual_seed(4))
    # Newton-Schulz converges quadratically from 1e-4 ((1e-4)^(2^3) after its 3 steps: nil);
    # what is left is the rounding of 3 steps of two 3x3 products each (54 roundings)
    tol = numerics.roundoff(1.0, ops=54)
    assert torch.allclose(so3.polar_newton_schulz(noisy), so3.project(noisy), rtol=0, atol=tol)


def test_bad_shapes_are_refused():
    with pytest.raises(ValueError, match=r"\(\.\.\., 3, 3\)"):
        so3.project(torch.zeros(3, 4))
    with pytest.raises(ValueError, match=r"\(\.\.\., 3\)"):
        so3.exp(torch.zeros(2, 4))
    with pytest.raises(TypeError):
        so3.log([[1, 0, 0]])  # type: ignore[arg-type]
