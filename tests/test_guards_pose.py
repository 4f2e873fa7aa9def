"""Projection onto SO(3) through every public path: features_to_pose and the models' pose().

Issue 16: a projection without the determinant correction (the plain polar factor ``U Vᵀ``,
a reflection when ``det(m) < 0``) passed every test. The ground truths here are independent:
an SVD written out in the test, and the true chain's rotation (closed-form DH).

The model test uses a rotation block ``R(θ) C`` with ``C = diag(1, 0.6, -0.3)``: multilinear
in the joints' trigonometric terms like any chain's rotation, so a 12-output KB-Map fits it
exactly, and its SVD is ``(R diag(1, 1, -1)) diag(1, 0.6, 0.3) Iᵀ``. The nearest orthogonal
matrix is the reflection ``R diag(1, 1, -1)``; the nearest *rotation* is ``R`` itself.
"""

from __future__ import annotations

import pytest
import torch
from reference import PAPER_2R, box, dh_fk, pose12

from kbmap_torch import KBMapLayer, features_to_pose
from kbmap_torch.pose import project_to_so3

F64 = torch.float64
C = torch.diag(torch.tensor([1.0, 0.6, -0.3], dtype=F64))


def gen(seed: int) -> torch.Generator:
    return torch.Generator().manual_seed(seed)


def _special_procrustes_reference(m: torch.Tensor) -> torch.Tensor:
    u, _, vh = torch.linalg.svd(m)
    d = torch.ones(m.shape[:-1], dtype=m.dtype)
    d[..., 2] = torch.det(u @ vh)
    return (u * d[..., None, :]) @ vh


def _reflection_features(n: int, seed: int) -> torch.Tensor:
    """12 pose features whose 3x3 block has a negative determinant (distinct singular values)."""
    g = gen(seed)
    m = torch.randn(n, 3, 3, generator=g, dtype=F64)
    m = -m * torch.sign(torch.det(m))[:, None, None]
    p = torch.randn(n, 3, generator=g, dtype=F64)
    return torch.cat([p, m.flatten(-2)], dim=-1)


def _assert_proper_rotation(r: torch.Tensor) -> None:
    eye = torch.eye(3, dtype=r.dtype).expand_as(r)
    assert torch.allclose(r.mT @ r, eye, atol=1e-10)
    assert torch.allclose(torch.det(r), torch.ones(r.shape[:-2], dtype=r.dtype), atol=1e-10)


def test_features_to_pose_projects_a_reflection_block_onto_a_proper_rotation() -> None:
    f = _reflection_features(50, 0)
    t = features_to_pose(f)  # project=True is the default
    assert t.shape == (50, 4, 4)
    _assert_proper_rotation(t[:, :3, :3])
    m = f[:, 3:].reshape(50, 3, 3)
    assert torch.allclose(t[:, :3, :3], _special_procrustes_reference(m), atol=1e-10)
    assert torch.equal(t[:, :3, 3], f[:, :3])
    bottom = torch.tensor([0.0, 0.0, 0.0, 1.0], dtype=F64).expand(50, 4)
    assert torch.equal(t[:, 3], bottom)
    assert torch.allclose(project_to_so3(m), t[:, :3, :3], atol=1e-12)
    # without projection the block is passed through untouched
    raw = features_to_pose(f, project=False)
    assert torch.equal(raw[:, :3, :3], m)


def test_layer_pose_returns_the_nearest_rotation_not_the_nearest_reflection() -> None:
    theta = box(30, 2, 1.0, gen(1))
    t_true = dh_fk(theta, **PAPER_2R)
    target = pose12(t_true).clone()
    target[:, 3:] = (t_true[:, :3, :3] @ C).flatten(-2)
    layer = KBMapLayer("RR", 12, dtype=F64)
    layer.fit_exact(theta, target)
    test = box(100, 2, 1.5, gen(2))
    t_test = dh_fk(test, **PAPER_2R)
    pose = layer.pose(test)
    _assert_proper_rotation(pose[:, :3, :3])
    assert torch.allclose(pose[:, :3, :3], t_test[:, :3, :3], atol=1e-8)
    assert torch.allclose(pose[:, :3, 3], t_test[:, :3, 3], atol=1e-8)
    raw = layer.pose(test, project=False)[:, :3, :3]
    assert torch.allclose(raw, t_test[:, :3, :3] @ C, atol=1e-8)
    assert bool((torch.det(raw) < 0).all())


@pytest.mark.parametrize("dtype", [torch.float32, torch.float16])
def test_low_precision_projection_is_a_proper_rotation(dtype: torch.dtype) -> None:
    f = _reflection_features(20, 3)
    t = features_to_pose(f.to(dtype))
    assert t.dtype == dtype
    r = t[:, :3, :3].to(F64)
    ref = _special_procrustes_reference(f[:, 3:].reshape(20, 3, 3))
    tol = 1e-5 if dtype == torch.float32 else 5e-3
    assert torch.allclose(r, ref, atol=tol)
    assert bool((torch.det(r) > 0.99).all())
