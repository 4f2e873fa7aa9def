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

import math

import numerics
import pytest
import torch
from reference import PAPER_2R, box, dh_fk, pose12

from kbmap_torch import KBMapLayer, so3
from kbmap_torch.pose import features_to_pose, pose_to_features, project_to_so3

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


def _polar_tol(m: torch.Tensor, dtype: torch.dtype = F64) -> float:
    """Two computations of the special polar factor of ``m (..., 3, 3)``: condition
    ``s_1 / (s_2 + s_3 det(UVᵀ))`` (a reflection block flips the smallest direction: s_2 - s_3),
    twice the backward-stable forward error on unit-size entries."""
    s = torch.linalg.svdvals(m.to(F64))
    sign = torch.sign(torch.det(m.to(F64)))
    kappa = float((s[..., 0] / (s[..., 1] + sign * s[..., 2])).max())
    return 2 * numerics.lstsq(kappa, 1.0, dtype)


def _assert_proper_rotation(r: torch.Tensor) -> None:
    eye = torch.eye(3, dtype=r.dtype).expand_as(r)
    tol = numerics.roundoff(1.0, ops=27, dtype=r.dtype)  # 3x3 products of unit-size entries
    assert torch.allclose(r.mT @ r, eye, rtol=0, atol=tol)
    ones = torch.ones(r.shape[:-2], dtype=r.dtype)
    assert torch.allclose(torch.det(r), ones, rtol=0, atol=tol)


def test_features_to_pose_projects_a_reflection_block_onto_a_proper_rotation() -> None:
    f = _reflection_features(50, 0)
    t = features_to_pose(f)  # project=True is the default
    assert t.shape == (50, 4, 4)
    _assert_proper_rotation(t[:, :3, :3])
    m = f[:, 3:].reshape(50, 3, 3)
    tol = _polar_tol(m)
    assert torch.allclose(t[:, :3, :3], _special_procrustes_reference(m), rtol=0, atol=tol)
    assert torch.equal(t[:, :3, 3], f[:, :3])
    bottom = torch.tensor([0.0, 0.0, 0.0, 1.0], dtype=F64).expand(50, 4)
    assert torch.equal(t[:, 3], bottom)
    assert torch.allclose(project_to_so3(m), t[:, :3, :3], rtol=0, atol=tol)
    # without projection the block is passed through untouched
    raw = features_to_pose(f, project=False)
    assert torch.equal(raw[:, :3, :3], m)


def test_layer_pose_returns_the_nearest_rotation_not_the_nearest_reflection() -> None:
    theta = box(30, 2, 1.0, gen(1))
    t_true = dh_fk(theta, **PAPER_2R)
    target = pose12(t_true).clone()
    target[:, 3:] = (t_true[:, :3, :3] @ C).flatten(-2)
    layer = KBMapLayer("RR", 12, dtype=F64)
    rep = layer.fit_exact(theta, target)
    test = box(100, 2, 1.5, gen(2))
    t_test = dh_fk(test, **PAPER_2R)
    pose = layer.pose(test)
    _assert_proper_rotation(pose[:, :3, :3])
    # the fit's forward error e per entry (beyond the ±1 training box, via |w|); the block's
    # Frobenius error ≤ 3e reaches the special polar factor of R·C amplified by at most
    # 2 / (s_2 - s_3), with C's singular values 0.6 and 0.3 (the flipped one)
    e = numerics.fit_error(rep.condition_number, layer.features(test), layer.control_net)
    rot_tol = 2 * 3 * e / (0.6 - 0.3)
    assert torch.allclose(pose[:, :3, :3], t_test[:, :3, :3], rtol=0, atol=rot_tol)
    assert torch.allclose(pose[:, :3, 3], t_test[:, :3, 3], rtol=0, atol=e)
    raw = layer.pose(test, project=False)[:, :3, :3]
    assert torch.allclose(raw, t_test[:, :3, :3] @ C, rtol=0, atol=e)
    assert bool((torch.det(raw) < 0).all())


@pytest.mark.parametrize("dtype", [torch.float32, torch.float16])
def test_low_precision_projection_is_a_proper_rotation(dtype: torch.dtype) -> None:
    f = _reflection_features(20, 3)
    t = features_to_pose(f.to(dtype))
    assert t.dtype == dtype
    r = t[:, :3, :3].to(F64)
    ref = _special_procrustes_reference(f[:, 3:].reshape(20, 3, 3))
    # the polar factor's forward error in that dtype, plus the rounding of the input to it
    m = f[:, 3:].reshape(20, 3, 3)
    tol = _polar_tol(m, dtype) + numerics.lstsq(1.0, float(m.abs().max()), dtype)
    assert torch.allclose(r, ref, rtol=0, atol=tol)
    assert bool((torch.det(r) > 0.99).all())


def test_batch_shapes_through_pose_and_so3() -> None:
    f = _reflection_features(10, 4).reshape(2, 5, 12)
    t = features_to_pose(f)
    assert t.shape == (2, 5, 4, 4)
    assert torch.allclose(t, features_to_pose(f.reshape(10, 12)).reshape(2, 5, 4, 4), atol=0)
    assert torch.equal(pose_to_features(t), torch.cat([f[..., :3], t[..., :3, :3].flatten(-2)], -1))
    assert torch.equal(pose_to_features(t[..., :3, :]), pose_to_features(t))  # (..., 3, 4)
    w = torch.randn(2, 5, 3, generator=gen(5), dtype=F64)
    k = so3.skew(w)
    assert k.shape == (2, 5, 3, 3)
    v = torch.randn(2, 5, 3, generator=gen(6), dtype=F64)
    cross_tol = numerics.roundoff(float((w.abs() * v.abs()).sum(-1).max()), ops=3)  # 3-term sums
    assert torch.allclose(
        (k @ v[..., None])[..., 0], torch.linalg.cross(w, v), rtol=0, atol=cross_tol
    )
    assert torch.allclose(so3.vee(k), w, atol=0)
    r1, r2 = so3.exp(w), so3.exp(v)
    ang = so3.angle_between(r1, r2)
    assert ang.shape == (2, 5)
    ref = torch.arccos(
        ((torch.diagonal(r1 @ r2.mT, dim1=-2, dim2=-1).sum(-1) - 1) / 2).clamp(-1, 1)
    )
    # acos amplifies the trace's rounding δ (27 roundings on unit entries) by 1/sin θ, and by
    # √(2δ) at θ → 0 or π: the reference, not the library, bounds the agreement
    delta = numerics.roundoff(1.0, ops=27)
    assert torch.allclose(ang, ref, rtol=0, atol=math.sqrt(2 * delta))
    # a single vector (..., 3) with no batch dims
    assert so3.exp(w[0, 0]).shape == (3, 3) and so3.skew(w[0, 0]).shape == (3, 3)
    assert torch.allclose(so3.exp(w[0, 0]), r1[0, 0], atol=0)


def test_low_precision_project_keeps_the_dtype() -> None:
    m = _reflection_features(4, 7)[:, 3:].reshape(4, 3, 3)
    for dtype in (torch.float16, torch.bfloat16):
        out = so3.project(m.to(dtype))
        assert out.dtype == dtype
        assert bool((torch.det(out.double()) > 0.95).all())


def test_bad_input_names_the_argument() -> None:
    good = torch.eye(3, dtype=F64)
    bad_m, bad_w = torch.zeros(3, 4), torch.zeros(2, 4)
    cases = [
        (lambda: so3.project(bad_m), "m"),
        (lambda: so3.log(bad_m), "r"),
        (lambda: so3.vee(bad_m), "m"),
        (lambda: so3.angle_between(bad_m, good), "r1"),
        (lambda: so3.angle_between(good, bad_m), "r2"),
        (lambda: so3.exp(bad_w), "w"),
        (lambda: so3.skew(bad_w), "w"),
        (lambda: so3.exp(torch.tensor(1.0)), "w"),
    ]
    for call, name in cases:
        with pytest.raises(ValueError, match=rf"^{name}: expected shape \(\.\.\., 3"):
            call()
    with pytest.raises(TypeError, match=r"^m: expected a torch\.Tensor, got list$"):
        so3.project([[1.0, 0.0, 0.0]] * 3)  # type: ignore[arg-type]
    with pytest.raises(TypeError, match=r"^w: expected a torch\.Tensor, got tuple$"):
        so3.exp((0.0, 0.0, 0.0))  # type: ignore[arg-type]
    with pytest.raises(
        ValueError, match=r"^features: expected shape \(\.\.\., 12\), got \(2, 11\)$"
    ):
        features_to_pose(torch.zeros(2, 11))
    with pytest.raises(ValueError, match=r"^features:"):
        features_to_pose(torch.zeros(2, 12, dtype=torch.long))
    with pytest.raises(
        ValueError, match=r"^pose: expected shape \(\.\.\., 4, 4\), got \(2, 4, 3\)$"
    ):
        pose_to_features(torch.zeros(2, 4, 3))
    with pytest.raises(ValueError, match=r"^pose: expected shape"):
        pose_to_features(torch.zeros(4))
    with pytest.raises(ValueError, match=r"^pose:"):
        pose_to_features(torch.zeros(2, 4, 4, dtype=torch.long))


@pytest.mark.parametrize("shape", [(), (5,), (2, 3)])
@pytest.mark.parametrize("rows", [3, 4])
def test_pose_to_features_any_batch_shape_3x4_or_4x4(shape: tuple[int, ...], rows: int) -> None:
    # An unbatched (4, 4) pose and a one-axis batch (5, 4, 4) are valid inputs too (mutation
    # scan: `dim() < 3` and `shape[:+2]` survived tests that used two batch axes only).
    theta = box(max(1, int(torch.tensor(shape).prod())), 2, 1.0, gen(4))
    full = dh_fk(theta, **PAPER_2R).reshape(shape + (4, 4))
    feats = pose_to_features(full[..., :rows, :])
    assert feats.shape == shape + (12,)
    torch.testing.assert_close(feats, pose12(full), rtol=0, atol=0)
    torch.testing.assert_close(features_to_pose(feats, project=False), full, rtol=0, atol=0)


@pytest.mark.parametrize("shape", [(4,), (2, 5, 4), (2, 4, 3), (4, 5)])
def test_pose_to_features_refuses_a_matrix_that_is_not_3x4_or_4x4(shape: tuple[int, ...]) -> None:
    with pytest.raises(ValueError, match=r"pose: expected shape \(\.\.\., 4, 4\)"):
        pose_to_features(torch.zeros(shape, dtype=F64))


def _shepperd_reference(m: torch.Tensor) -> torch.Tensor:
    """Shepperd's symmetric 4 x 4 matrix ``K = 4 q qᵀ`` of a rotation, written out by entries."""
    (m00, m01, m02), (m10, m11, m12), (m20, m21, m22) = m.tolist()
    return torch.tensor(
        [
            [1 + m00 + m11 + m22, m21 - m12, m02 - m20, m10 - m01],
            [m21 - m12, 1 + m00 - m11 - m22, m10 + m01, m02 + m20],
            [m02 - m20, m10 + m01, 1 - m00 + m11 - m22, m12 + m21],
            [m10 - m01, m02 + m20, m12 + m21, 1 - m00 - m11 + m22],
        ],
        dtype=F64,
    )


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_shepperd_map_built_afresh_is_the_textbook_matrix(dtype: torch.dtype) -> None:
    # so3 caches the map per (dtype, device): clear the cache so the construction runs here
    # (mutation scan: with the cache filled by earlier tests, no test ever ran it).
    so3._SHEPPERD.clear()
    s = so3._shepperd_map(dtype, torch.device("cpu"))
    assert s.shape == (10, 16) and s.dtype == dtype
    m = torch.randn(3, 3, generator=gen(9), dtype=F64)  # any matrix: the map is linear
    got = (torch.cat([torch.ones(1, dtype=F64), m.reshape(9)]) @ s.double()).reshape(4, 4)
    torch.testing.assert_close(got, _shepperd_reference(m), rtol=0, atol=1e-6)
    assert so3._SHEPPERD[(dtype, torch.device("cpu"))] is s


def test_log_fast_on_each_of_shepperds_four_branches() -> None:
    # Rotations whose largest quaternion entry is w (small angle), x, y or z (angle near π
    # about that axis), checked against the exact w = angle * axis; cache cleared first.
    so3._SHEPPERD.clear()
    axes = torch.tensor([[0.6, 0.0, 0.8], [1.0, 0.1, -0.2], [0.1, -1.0, 0.3], [-0.2, 0.3, 1.0]])
    axes = torch.nn.functional.normalize(axes.double(), dim=-1)
    angles = torch.tensor([0.4, math.pi - 0.05, math.pi - 0.3, 3.0], dtype=F64)
    w = axes * angles[:, None]
    r = so3.exp(w)
    # Shepperd picks the best-conditioned quaternion entry (≥ 1/2), so the angle 2 atan2 and
    # the axis are well conditioned: 3x3 sums on unit-size entries, on angles ≤ π
    torch.testing.assert_close(so3.log_fast(r), w, rtol=0, atol=numerics.roundoff(math.pi, 27))
    so3._SHEPPERD.clear()
    tol32 = numerics.roundoff(math.pi, 27, torch.float32)
    torch.testing.assert_close(so3.log_fast(r.float()), w.float(), rtol=0, atol=tol32)
