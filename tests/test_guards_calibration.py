"""Tool and base frames (kbmap_torch.calibration.frames) on float32 models and float32 data.

Mutation scan (issue 16): every frame test used a float64 model, so dropping a ``.to(F64)`` or
a ``.to(model.dtype)`` (computing the frame algebra in float32, or returning float64 from a
float32 model) survived. Here a float32 copy of an exact float64 ARM4 model goes through each
function; the results must keep the model's dtype and equal the float64 path's to float32
round-off, and the frame algebra itself must be done in float64 (checked on a model whose
control net is exactly representable in float32, against the float64 result to 1e-12).
Ground truth: closed-form DH (tests/reference.py) and the float64 model.
"""

from __future__ import annotations

import copy
import functools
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

F64, F32 = torch.float64, torch.float32
ARM4 = {"a": [0.1, 0.3, 0.05, 0.12], "d": [0.2, 0.04, -0.1, 0.08], "alpha": [1.2, -0.4, 0.9, 2.0]}


def gen(seed: int) -> torch.Generator:
    return torch.Generator().manual_seed(seed)


def fk4(theta: torch.Tensor) -> torch.Tensor:
    return dh_fk(theta, ARM4["a"], ARM4["d"], ARM4["alpha"])


@pytest.fixture(scope="module")
def models() -> tuple[KBMapLayer, KBMapLayer]:
    return _models()


# Built once per process (scripts/mutation.py forks each mutant's test run from a process that
# already ran them) by layer / fit code only, which the "calibration" group does not mutate.
# Not so `compliant` below: it is a CompliantModel, mutated code.
@functools.cache
def _models() -> tuple[KBMapLayer, KBMapLayer]:
    """(float64 model, float32 model with the float64 model's net rounded to float32)."""
    m64 = KBMapLayer("RRRR", 12, dtype=F64)
    theta = box(200, 4, math.pi, gen(1))
    m64.fit_exact(theta, pose12(fk4(theta)))
    m32 = copy.deepcopy(m64).float()
    with torch.no_grad():  # make the float64 model's net exactly the float32 one
        m64.control_net.copy_(m32.control_net.double())
    return m64, m32


def _tool() -> torch.Tensor:
    t = torch.eye(4, dtype=F64)
    c, s = math.cos(0.7), math.sin(0.7)
    t[:3, :3] = torch.tensor([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]], dtype=F64)
    t[:3, 3] = torch.tensor([0.1, -0.05, 0.2], dtype=F64)
    return t.float().double()  # exactly representable in float32: both paths get the same T


@pytest.mark.parametrize("outputs", ["pose", "position"])
@pytest.mark.parametrize("point", [True, False])
def test_with_tool_offset_on_a_float32_model_computes_in_float64(models, outputs, point) -> None:
    m64, m32 = models
    t = _tool()[:3, 3] if point else _tool()
    ref = with_tool_offset(m64, t, outputs=outputs)
    got = with_tool_offset(m32, t.float(), outputs=outputs)
    assert got.dtype == F32 and got.control_net.dtype == F32
    assert got.out_features == (12 if outputs == "pose" else 3)
    # float64 algebra on the float32 net, rounded once: equal to the float64 result in float32
    torch.testing.assert_close(got.control_net, ref.control_net.float(), rtol=0, atol=0)


def test_with_base_transform_on_a_float32_model_computes_in_float64(models) -> None:
    m64, m32 = models
    for m_ref, m_in in ((m64, m32), (_position(m64), _position(m32))):
        ref = with_base_transform(m_ref, _tool())
        got = with_base_transform(m_in, _tool().float())
        assert got.dtype == F32 and got.out_features == m_in.out_features
        torch.testing.assert_close(got.control_net, ref.control_net.float(), rtol=0, atol=0)


def _position(m: KBMapLayer) -> KBMapLayer:
    out = KBMapLayer("RRRR", 3, dtype=m.dtype)
    with torch.no_grad():
        out.control_net.copy_(m.control_net[:, :3])
    return out


def test_fit_tool_offset_on_a_float32_model(models) -> None:
    m64, m32 = models
    t_true = torch.tensor([0.15, 0.02, -0.08], dtype=F64)
    theta = box(50, 4, math.pi, gen(8))
    tf = fk4(theta)
    x = tf[..., :3, 3] + tf[..., :3, :3] @ t_true
    t64 = fit_tool_offset(m64, theta, x)
    t32 = fit_tool_offset(m32, theta.float(), x.float())
    assert t64.dtype == F64 and t32.dtype == F32 and t32.shape == (3,)
    torch.testing.assert_close(t64, t_true, rtol=0, atol=1e-6)
    torch.testing.assert_close(t32.double(), t_true, rtol=0, atol=1e-5)


def test_fit_base_transform_on_a_float32_model(models) -> None:
    m64, m32 = models
    base = _tool()
    theta = box(40, 4, math.pi, gen(9))
    y = fk4(theta)[..., :3, 3]
    x = y @ base[:3, :3].T + base[:3, 3]
    for m, th, xx, tol in ((m64, theta, x, 1e-6), (m32, theta.float(), x.float(), 1e-5)):
        t = fit_base_transform(m, th, xx)
        assert t.dtype == m.dtype and t.shape == (4, 4)
        torch.testing.assert_close(t.double(), base, rtol=0, atol=tol)


def test_one_unbatched_sample_is_accepted(models) -> None:
    # theta (d,) and positions (3,): one sample without a batch axis (mutation scan: a
    # `dim() == 1` refusal survived)
    m64, _ = models
    t_true = torch.tensor([0.15, 0.02, -0.08], dtype=F64)
    theta = box(1, 4, math.pi, gen(12))[0]
    tf = fk4(theta)
    t = fit_tool_offset(m64, theta, tf[:3, 3] + tf[:3, :3] @ t_true)
    torch.testing.assert_close(t, t_true, rtol=0, atol=1e-6)  # the net is rounded to float32


def test_messages_name_the_function_and_the_argument(models) -> None:
    m64, _ = models
    theta = box(5, 4, math.pi, gen(13))
    x = torch.zeros(5, 3, dtype=F64)
    bad_t = torch.eye(4, dtype=F64)
    bad_t[0, 0] = 2.0
    cases = [
        (lambda: with_tool_offset(_position(m64), torch.zeros(3)), r"^with_tool_offset: needs"),
        (lambda: fit_tool_offset(_position(m64), theta, x), r"^fit_tool_offset: needs"),
        (
            lambda: fit_base_transform(KBMapLayer("RRRR", 5), theta, x),
            r"^fit_base_transform: needs",
        ),
        (lambda: with_base_transform(KBMapLayer("RRRR", 5), bad_t), r"^with_base_transform: needs"),
        (lambda: with_tool_offset(m64, "t"), r"^t: "),
        (lambda: with_tool_offset(m64, torch.tensor([0.0, math.nan, 0.0])), r"^t: contains"),
        (lambda: with_tool_offset(m64, bad_t), r"^t: the rotation block is not a rotation"),
        (lambda: with_base_transform(m64, "T"), r"^transform: "),
        (lambda: with_base_transform(m64, bad_t), r"^transform: the rotation block"),
        (lambda: fit_tool_offset(m64, "q", x), r"^theta: "),
        (lambda: fit_tool_offset(m64, theta, "x"), r"^positions: "),
        (lambda: fit_tool_offset(m64, theta[:, :3], x), r"^theta: expected shape \(\.\.\., 4\)"),
        (lambda: fit_tool_offset(m64, theta * math.nan, x), r"^theta: contains"),
        (lambda: fit_tool_offset(m64, theta, x * math.nan), r"^positions: contains"),
        (lambda: fit_base_transform(m64, theta[:2], x[:2]), r"need at least 3 sample\(s\), got 2$"),
    ]
    for call, match in cases:
        with pytest.raises((TypeError, ValueError), match=match):
            call()
    with pytest.raises(TypeError, match=r"expected a KBMapLayer, got str"):
        with_tool_offset("model", torch.zeros(3))  # type: ignore[arg-type]


# ----------------------------------------------------------------------------- compliance
@pytest.fixture(scope="module")
def compliant():
    from kbmap_torch.calibration import CompliantModel, GravityLever
    from kbmap_torch.robots import load
    from kbmap_torch.tensor_train import TensorTrainKBMap, chain_geometry

    robot = load("ur5")
    lever = GravityLever(chain_geometry(robot), torch.tensor([0.0, 0.0, 0.1], dtype=F64))
    tt = TensorTrainKBMap.from_robot(robot, "pose", dtype=F64)
    c = torch.tensor([0.0, 0.05, 0.03, 0.02, 0.01, 0.0], dtype=F64)
    lo, hi = robot.limits
    theta = lo + (hi - lo) * torch.rand(5, 6, generator=gen(21), dtype=F64)
    return CompliantModel(tt, lever, c), theta


class _NoFastJacobian(torch.nn.Module):
    """The same model seen without ``forward_and_jacobian`` (the chain rule's other branch)."""

    def __init__(self, model) -> None:
        super().__init__()
        self.inner = model
        self.n_joints, self.out_features = model.n_joints, model.out_features

    def forward(self, theta: torch.Tensor) -> torch.Tensor:
        return self.inner(theta)

    def jacobian(self, theta: torch.Tensor) -> torch.Tensor:
        return self.inner.forward_and_jacobian(theta)[1]


def test_compliant_model_batch_shapes_and_jacobian_paths(compliant) -> None:
    # mutation scan: only (m, d) inputs and a model with forward_and_jacobian were tested
    model, theta = compliant
    f, jac = model.forward_and_jacobian(theta)
    torch.testing.assert_close(model.jacobian(theta), jac, rtol=0, atol=0)
    f1, j1 = model.forward_and_jacobian(theta[2])  # unbatched (d,)
    assert f1.shape == (12,) and j1.shape == (12, 6)
    torch.testing.assert_close(f1, f[2], rtol=0, atol=1e-14)
    torch.testing.assert_close(j1, jac[2], rtol=0, atol=1e-14)
    grid = theta[:4].reshape(2, 2, 6)  # two batch axes
    assert model(grid).shape == (2, 2, 12)
    torch.testing.assert_close(model(grid).reshape(4, 12), f[:4], rtol=0, atol=1e-14)
    torch.testing.assert_close(model(theta[1]), f[1], rtol=0, atol=1e-14)
    other = model.with_model(_NoFastJacobian(model.model))
    assert other.lever is model.lever and torch.equal(other.compliance, model.compliance)
    f2, j2 = other.forward_and_jacobian(theta)
    torch.testing.assert_close(f2, f, rtol=0, atol=1e-14)
    torch.testing.assert_close(j2, jac, rtol=0, atol=1e-14)


def test_compliant_model_float32_joints_are_deflected_in_float64(compliant) -> None:
    model, theta = compliant
    th32 = theta.float()
    c32 = model.corrected(th32)
    assert c32.dtype == torch.float32
    # the deflection itself is computed in float64, then rounded once
    torch.testing.assert_close(c32, model.corrected(th32.double()).float(), rtol=0, atol=0)
    from kbmap_torch.calibration import CompliantModel

    assert model.compliance.dtype == F64
    with pytest.raises(ValueError, match=r"^compliance: expected 6 values, got 5"):
        CompliantModel(model.model, model.lever, torch.zeros(5))
    half = CompliantModel(model.model, model.lever, model.compliance.float())
    assert half.compliance.dtype == F64
