"""Structured re-calibration: tool offsets and base transforms by control-net algebra.

Ground truth: closed-form DH kinematics (tests/reference.py) composed with the tool / base
transforms written out directly.
"""

from __future__ import annotations

import math

import pytest
import torch
from reference import box, dh_fk, pose12

from kbmap_torch import KBMapLayer
from kbmap_torch.calibration import (
    fit_base_transform,
    fit_tool_offset,
    with_base_transform,
    with_tool_offset,
)

F64 = torch.float64
# A 4R arm with offsets and non-right twists, so no entry of the pose is trivially zero.
ARM4 = {"a": [0.1, 0.3, 0.05, 0.12], "d": [0.2, 0.04, -0.1, 0.08], "alpha": [1.2, -0.4, 0.9, 2.0]}


def gen(seed: int = 0) -> torch.Generator:
    return torch.Generator().manual_seed(seed)


def fk4(theta: torch.Tensor) -> torch.Tensor:
    return dh_fk(theta, ARM4["a"], ARM4["d"], ARM4["alpha"])


def whole_range(n: int, seed: int) -> torch.Tensor:
    return box(n, 4, math.pi, gen(seed))


def random_rotation(seed: int) -> torch.Tensor:
    q, r = torch.linalg.qr(torch.randn(3, 3, generator=gen(seed), dtype=F64))
    q = q * torch.sign(torch.diagonal(r))
    return q if torch.det(q) > 0 else -q


def rigid(seed: int) -> torch.Tensor:
    t = torch.eye(4, dtype=F64)
    t[:3, :3] = random_rotation(seed)
    t[:3, 3] = torch.randn(3, generator=gen(seed + 100), dtype=F64)
    return t


@pytest.fixture(scope="module")
def pose_model() -> KBMapLayer:
    """Exact 12-output model of ARM4 (fitted from whole-range samples)."""
    m = KBMapLayer("RRRR", 12, dtype=F64)
    theta = whole_range(200, 1)
    m.fit_exact(theta, pose12(fk4(theta)))
    test = whole_range(300, 2)
    assert float((m(test).detach() - pose12(fk4(test))).abs().max()) < 1e-10
    return m


def pred(model: KBMapLayer, theta: torch.Tensor) -> torch.Tensor:
    with torch.no_grad():
        return model(theta)


# ----------------------------------------------------------------------------- sanity
@pytest.mark.parametrize(
    "layer",
    [
        KBMapLayer("RRR", 3, dtype=F64),
        KBMapLayer("RR", 3, basis="bezier", alpha=0.5, dtype=F64),
        KBMapLayer("RPR", 3, prismatic_limits=[(0.0, 0.4)], dtype=F64),
        KBMapLayer("RP", 3, prismatic_limits=[(-1.0, 1.0)], prismatic="quadratic", dtype=F64),
    ],
)
def test_features_are_a_partition_of_unity(layer: KBMapLayer) -> None:
    # with_base_transform translates every control point; that is exact only because of this.
    theta = box(200, layer.n_joints, 3.0, gen(3))
    torch.testing.assert_close(
        layer.features(theta).sum(-1), torch.ones(200, dtype=F64), rtol=0, atol=1e-13
    )


# ----------------------------------------------------------------------------- tool
def test_with_tool_offset_point_equals_the_tool_fk_on_the_whole_range(pose_model) -> None:
    t = torch.tensor([0.07, -0.2, 0.31], dtype=F64)
    test = whole_range(500, 4)
    tf = fk4(test)
    tool_pos = tf[..., :3, 3] + (tf[..., :3, :3] @ t)
    pos_model = with_tool_offset(pose_model, t, outputs="position")
    assert pos_model.out_features == 3 and pos_model.get_config()["joint_types"] == "RRRR"
    assert float((pred(pos_model, test) - tool_pos).norm(dim=-1).max()) < 1e-10
    full = with_tool_offset(pose_model, t)
    assert full.out_features == 12
    ref = pose12(tf).clone()
    ref[:, :3] = tool_pos  # same rotation, translated frame
    assert float((pred(full, test) - ref).abs().max()) < 1e-10


def test_with_tool_transform_equals_fk_times_the_tool(pose_model) -> None:
    tool = rigid(5)
    test = whole_range(500, 6)
    ref = pose12(fk4(test) @ tool)
    model = with_tool_offset(pose_model, tool)
    assert float((pred(model, test) - ref).abs().max()) < 1e-10
    pos = with_tool_offset(pose_model, tool, outputs="position")
    assert float((pred(pos, test) - ref[:, :3]).norm(dim=-1).max()) < 1e-10


def test_with_tool_offset_keeps_dtype_and_leaves_the_model_alone() -> None:
    m = KBMapLayer("RR", 12, dtype=torch.float32)
    with torch.no_grad():
        m.control_net.normal_(generator=gen(7))
    before = m.control_net.detach().clone()
    out = with_tool_offset(m, torch.tensor([0.1, 0.0, 0.0]))
    assert out.dtype == torch.float32 and out is not m
    torch.testing.assert_close(m.control_net, before, rtol=0, atol=0)


@pytest.mark.parametrize("n", [1, 2])
def test_fit_tool_offset_is_exact_from_noise_free_samples(pose_model, n: int) -> None:
    t_true = torch.tensor([0.15, 0.02, -0.08], dtype=F64)
    theta = whole_range(n, 8)
    tf = fk4(theta)
    x = tf[..., :3, 3] + tf[..., :3, :3] @ t_true
    t = fit_tool_offset(pose_model, theta, x)
    assert t.shape == (3,)
    torch.testing.assert_close(t, t_true, rtol=0, atol=1e-10)


def test_fit_tool_offset_averages_noise(pose_model) -> None:
    t_true = torch.tensor([0.2, 0.0, 0.05], dtype=F64)
    theta = whole_range(2000, 9)
    tf = fk4(theta)
    x = tf[..., :3, 3] + tf[..., :3, :3] @ t_true
    x = x + 0.005 * torch.randn(x.shape, generator=gen(10), dtype=F64)  # 5 mm per axis
    t = fit_tool_offset(pose_model, theta.reshape(40, 50, 4), x.reshape(40, 50, 3))
    assert float((t - t_true).norm()) < 1e-3  # ~5 mm / sqrt(2000) per axis


def test_tool_offset_errors(pose_model) -> None:
    pos_model = KBMapLayer("RRRR", 3, dtype=F64)
    with pytest.raises(ValueError, match="needs a model with 12 outputs"):
        with_tool_offset(pos_model, torch.zeros(3, dtype=F64))
    with pytest.raises(ValueError, match="needs a model with 12 outputs"):
        fit_tool_offset(pos_model, torch.zeros(2, 4, dtype=F64), torch.zeros(2, 3, dtype=F64))
    with pytest.raises(ValueError, match=r"tool point \(3,\) or a tool transform \(4, 4\)"):
        with_tool_offset(pose_model, torch.zeros(2, dtype=F64))
    bad = torch.eye(4, dtype=F64)
    bad[:3, :3] = torch.diag(torch.tensor([1.0, 1.0, 2.0], dtype=F64))
    with pytest.raises(ValueError, match="not a rotation"):
        with_tool_offset(pose_model, bad)
    bad = torch.eye(4, dtype=F64)
    bad[3, 0] = 1.0
    with pytest.raises(ValueError, match="last row"):
        with_tool_offset(pose_model, bad)
    with pytest.raises(ValueError, match="NaN"):
        with_tool_offset(pose_model, torch.tensor([0.0, math.nan, 0.0], dtype=F64))
    with pytest.raises(ValueError, match="outputs"):
        with_tool_offset(pose_model, torch.zeros(3, dtype=F64), outputs="orientation")
    with pytest.raises(ValueError, match=r"positions: expected shape \(\.\.\., 3\)"):
        fit_tool_offset(pose_model, torch.zeros(2, 4, dtype=F64), torch.zeros(2, 2, dtype=F64))
    with pytest.raises(ValueError, match="same batch shape"):
        fit_tool_offset(pose_model, torch.zeros(2, 4, dtype=F64), torch.zeros(3, 3, dtype=F64))
    with pytest.raises(ValueError, match="at least 1 sample"):
        fit_tool_offset(pose_model, torch.zeros(0, 4, dtype=F64), torch.zeros(0, 3, dtype=F64))
    zero = KBMapLayer("RRRR", 12, dtype=F64)  # rotation part identically zero
    with pytest.raises(ValueError, match="do not determine t"):
        fit_tool_offset(zero, torch.zeros(2, 4, dtype=F64), torch.zeros(2, 3, dtype=F64))
    with pytest.raises(TypeError, match="KBMapLayer"):
        with_tool_offset(torch.nn.Linear(2, 2), torch.zeros(3))  # type: ignore[arg-type]


# ----------------------------------------------------------------------------- base
@pytest.mark.parametrize("outputs", [3, 12])
def test_fit_base_transform_recovers_a_random_rigid_transform(pose_model, outputs: int) -> None:
    model = (
        pose_model
        if outputs == 12
        else with_tool_offset(pose_model, torch.zeros(3, dtype=F64), outputs="position")
    )
    base = rigid(11)
    theta = whole_range(30, 12)
    x_cam = fk4(theta)[..., :3, 3] @ base[:3, :3].T + base[:3, 3]
    est = fit_base_transform(model, theta, x_cam)
    torch.testing.assert_close(est, base, rtol=0, atol=1e-10)


def test_fit_base_transform_with_noise_and_three_samples(pose_model) -> None:
    base = rigid(13)
    theta = whole_range(3, 14)
    x_cam = fk4(theta)[..., :3, 3] @ base[:3, :3].T + base[:3, 3]
    torch.testing.assert_close(
        fit_base_transform(pose_model, theta, x_cam), base, rtol=0, atol=1e-10
    )
    theta = whole_range(3000, 15)
    x_cam = fk4(theta)[..., :3, 3] @ base[:3, :3].T + base[:3, 3]
    x_cam = x_cam + 0.002 * torch.randn(x_cam.shape, generator=gen(16), dtype=F64)
    est = fit_base_transform(pose_model, theta, x_cam)
    assert float((est[:3, :3] - base[:3, :3]).abs().max()) < 1e-3
    assert float((est[:3, 3] - base[:3, 3]).norm()) < 1e-3
    # a proper rotation, not a reflection
    assert abs(float(torch.det(est[:3, :3])) - 1.0) < 1e-12


def test_with_base_transform_is_exact_on_the_whole_range(pose_model) -> None:
    base = rigid(17)
    test = whole_range(500, 18)
    ref = base @ fk4(test)
    moved = with_base_transform(pose_model, base)
    assert float((pred(moved, test) - pose12(ref)).abs().max()) < 1e-10
    pos = with_tool_offset(pose_model, torch.zeros(3, dtype=F64), outputs="position")
    moved_pos = with_base_transform(pos, base)
    assert moved_pos.out_features == 3
    assert float((pred(moved_pos, test) - ref[..., :3, 3]).norm(dim=-1).max()) < 1e-10


def test_fit_then_apply_base_transform_round_trip(pose_model) -> None:
    base = rigid(19)
    theta = whole_range(20, 20)
    x_cam = fk4(theta)[..., :3, 3] @ base[:3, :3].T + base[:3, 3]
    cam_model = with_base_transform(pose_model, fit_base_transform(pose_model, theta, x_cam))
    test = whole_range(200, 21)
    x_test = fk4(test)[..., :3, 3] @ base[:3, :3].T + base[:3, 3]
    assert float((pred(cam_model, test)[:, :3] - x_test).norm(dim=-1).max()) < 1e-9


def test_base_transform_errors(pose_model) -> None:
    theta = whole_range(5, 22)
    with pytest.raises(ValueError, match="at least 3 sample"):
        fit_base_transform(pose_model, theta[:2], torch.zeros(2, 3, dtype=F64))
    same = theta[:1].expand(5, 4)
    with pytest.raises(ValueError, match="collinear"):
        fit_base_transform(pose_model, same, torch.zeros(5, 3, dtype=F64))
    line = KBMapLayer("RRRR", 3, dtype=F64)
    with torch.no_grad():
        line.control_net[:, 0] = torch.linspace(0, 1, 81, dtype=F64)  # predictions on the x axis
    with pytest.raises(ValueError, match="collinear"):
        fit_base_transform(line, theta, torch.randn(5, 3, generator=gen(23), dtype=F64))
    with pytest.raises(ValueError, match="needs a model with 3 or 12 outputs"):
        fit_base_transform(KBMapLayer("RRRR", 6, dtype=F64), theta, torch.zeros(5, 3, dtype=F64))
    with pytest.raises(ValueError, match="needs a model with 3 or 12 outputs"):
        with_base_transform(KBMapLayer("RRRR", 6, dtype=F64), torch.eye(4, dtype=F64))
    with pytest.raises(ValueError, match=r"transform: expected shape \(4, 4\)"):
        with_base_transform(pose_model, torch.eye(3, dtype=F64))
    reflect = torch.diag(torch.tensor([1.0, 1.0, -1.0, 1.0], dtype=F64))
    with pytest.raises(ValueError, match="not a rotation"):
        with_base_transform(pose_model, reflect)
    with pytest.raises(ValueError, match=r"theta: expected shape \(\.\.\., 4\)"):
        fit_base_transform(pose_model, torch.zeros(5, 3, dtype=F64), torch.zeros(5, 3, dtype=F64))
