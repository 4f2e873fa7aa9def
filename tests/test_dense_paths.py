"""The large-batch evaluation paths of ``KBMapLayer`` against the literal contraction (float64).

* the chunked block path (``_contract_blocks``: Jacobian at B > ``_SMALL_BATCH``, d >= 6),
  including ragged last chunks and both finishing contractions (``bmm`` for blocks of more
  than 9 control points, fused multiply-adds for the small ones);
* the dispatch in ``_contract`` (which path runs at which B), value-only and with the Jacobian;
* gradients through the chunked path (it is differentiable in the control net).

Ground truth: ``_contract_reference`` (the literal factorised contraction), the dense features
``features(θ) @ G`` and ``torch.func.jacrev``; inputs far outside the training range (angles
up to ±4π, prismatic values 50 widths outside their limits), revolute + prismatic joints,
position (3) and pose (12) outputs, d = 2 ... 8.
"""

from __future__ import annotations

import pytest
import torch
from reference import box

import kbmap_torch.layer as layer_mod
from kbmap_torch import KBMapLayer

F64 = torch.float64


def gen(seed: int) -> torch.Generator:
    return torch.Generator().manual_seed(seed)


def _layer(types: str, out: int, prismatic: str = "affine", basis: str = "spline") -> KBMapLayer:
    limits = [(-0.3, 0.7)] * types.count("P")
    layer = KBMapLayer(
        types, out, basis=basis, alpha=1.1, prismatic=prismatic, prismatic_limits=limits, dtype=F64
    )
    with torch.no_grad():
        layer.control_net.normal_(generator=gen(len(types) + out))
    return layer


def _inputs(types: str, n: int, seed: int) -> torch.Tensor:
    """Angles in [-4π, 4π]; prismatic values up to 50 widths outside [-0.3, 0.7]."""
    theta = box(n, len(types), 4 * torch.pi, gen(seed))
    for k, t in enumerate(types):
        if t == "P":
            theta[:, k] = box(n, 1, 50.0, gen(seed + k), center=0.2)[:, 0]
    return theta


BLOCK_LAYOUTS = [
    ("RRRRRR", "affine", "spline"),  # blocks (2, 2, 2): all finished by multiply-adds
    ("RRRRRRR", "affine", "bezier"),  # (3, 2, 2): one bmm block, two multiply-add blocks
    ("RRPRRRR", "quadratic", "spline"),
    ("PRRRRRP", "affine", "spline"),  # prismatic blocks of 2 x 3 x 3 or 2 x 2 control points
    ("RRPRRRRP", "affine", "spline"),  # d = 8: blocks of 3
]


@pytest.mark.parametrize(("types", "prismatic", "basis"), BLOCK_LAYOUTS)
@pytest.mark.parametrize("out", [3, 12])
def test_chunked_block_path_equals_the_literal_contraction(
    types: str, prismatic: str, basis: str, out: int
) -> None:
    layer = _layer(types, out, prismatic, basis)
    theta = _inputs(types, 23, seed=len(types))
    v_ref, j_ref = layer._contract_reference(theta, True)
    assert torch.allclose(v_ref, layer.features(theta) @ layer.control_net, rtol=0, atol=1e-9)
    scale = float(j_ref.detach().abs().max())
    for chunk in (None, 1, 5, 23, 64):  # one chunk, ragged last chunk, chunk = B, > B
        v, j = layer._contract_blocks(theta, chunk=chunk)
        assert v.shape == v_ref.shape and j.shape == j_ref.shape
        assert torch.allclose(v, v_ref, rtol=0, atol=1e-12 * max(1.0, scale))
        assert torch.allclose(j, j_ref, rtol=0, atol=1e-12 * max(1.0, scale))


@pytest.mark.parametrize("types", ["RR", "RPR", "RRRPR", "RRRRRR", "RRRRPRR"])
def test_few_kernel_path_equals_the_literal_contraction_outside_the_range(types: str) -> None:
    layer = _layer(types, 12)
    theta = _inputs(types, 17, seed=3)
    v_ref, j_ref = layer._contract_reference(theta, True)
    v, j = layer._contract_small(theta, True)
    scale = max(1.0, float(j_ref.detach().abs().max()))
    assert torch.allclose(v, v_ref, rtol=0, atol=1e-12 * scale)
    assert torch.allclose(j, j_ref, rtol=0, atol=1e-12 * scale)


def test_dispatch_uses_each_path_at_its_batch_size(monkeypatch: pytest.MonkeyPatch) -> None:
    layer = _layer("RRPRRRR", 12)
    theta = _inputs("RRPRRRR", 40, seed=11)
    ref_v, ref_j = layer._contract_reference(theta, True)
    jac_rev = torch.func.vmap(torch.func.jacrev(layer))(theta)
    assert torch.allclose(ref_j, jac_rev, rtol=0, atol=1e-9)
    calls: list[str] = []
    for name in ("_contract_blocks", "_contract_small", "_contract_reference"):
        orig = getattr(layer_mod.KBMapLayer, name)

        def spy(self, *args, _orig=orig, _name=name, **kwargs):  # type: ignore[no-untyped-def]
            calls.append(_name)
            return _orig(self, *args, **kwargs)

        monkeypatch.setattr(layer_mod.KBMapLayer, name, spy)
    monkeypatch.setattr(layer_mod, "_SMALL_BATCH", 16)
    monkeypatch.setattr(layer_mod, "_SMALL_FORWARD", 16)
    monkeypatch.setattr(layer_mod, "_BLOCK_CHUNK", 7)
    value, jac = layer.forward_and_jacobian(theta)
    assert calls == ["_contract_blocks"]
    calls.clear()
    forward = layer(theta)
    assert calls == ["_contract_reference"]
    calls.clear()
    small_v, small_j = layer.forward_and_jacobian(theta[:16])
    assert calls == ["_contract_small"]
    for got, want in ((value, ref_v), (forward, ref_v), (jac, ref_j), (jac, jac_rev)):
        assert torch.allclose(
            got, want, rtol=0, atol=1e-12 * max(1.0, float(want.detach().abs().max()))
        )
    assert torch.allclose(small_j, ref_j[:16], rtol=0, atol=1e-9)


def test_gradients_flow_through_the_chunked_block_path() -> None:
    # d(sum of value and Jacobian entries · weights)/dG, chunked path vs literal contraction.
    layer = _layer("RRRRRRR", 3)
    theta = _inputs("RRRRRRR", 11, seed=5)
    wv = torch.randn(11, 3, generator=gen(1), dtype=F64)
    wj = torch.randn(11, 3, 7, generator=gen(2), dtype=F64)
    grads = []
    for fn in (
        lambda: layer._contract_blocks(theta, chunk=4),
        lambda: layer._contract_reference(theta, True),
    ):
        layer.control_net.grad = None
        v, j = fn()
        assert j is not None
        ((v * wv).sum() + (j * wj).sum()).backward()
        assert layer.control_net.grad is not None
        grads.append(layer.control_net.grad.clone())
    assert torch.allclose(grads[0], grads[1], rtol=0, atol=1e-10)
