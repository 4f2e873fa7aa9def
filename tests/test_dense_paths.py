"""The large-batch evaluation paths of ``KBMapLayer`` against the literal contraction (float64).

* the chunked block backend (``contract_blocks``: Jacobian at B > ``SMALL_BATCH``, d >= 6),
  including ragged last chunks and both finishing contractions (``bmm`` for blocks of more
  than 9 control points, fused multiply-adds for the small ones);
* the backend choice (``select_backend``, a pure function: case by case) and the layer's use
  of it (which backend runs at which B), value-only and with the Jacobian;
* gradients through the chunked path (it is differentiable in the control net).

Ground truth: ``contract_reference`` (the literal factorised contraction), the dense features
``features(θ) @ G`` and ``torch.func.jacrev``; inputs far outside the training range (angles
up to ±4π, prismatic values 50 widths outside their limits), revolute + prismatic joints,
position (3) and pose (12) outputs, d = 2 ... 8.
"""

from __future__ import annotations

import numerics
import pytest
import torch
from reference import box, dh_fk, pose12

import kbmap_torch._backends.lowrank as lowrank_mod
import kbmap_torch._backends.select as select_mod
import kbmap_torch.layer as layer_mod
from kbmap_torch import KBMapLayer
from kbmap_torch._backends import Backend, contract_blocks, contract_lowrank, select_backend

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


def _blocks(
    layer: KBMapLayer, theta: torch.Tensor, chunk: int | None = None
) -> tuple[torch.Tensor, torch.Tensor]:
    """The block backend on ``layer``'s net (value and Jacobian)."""
    c = layer._eval_constants(theta.dtype, theta.device)
    value, jac = contract_blocks(layer.control_net, c, theta, True, chunk=chunk)
    assert jac is not None
    return value, jac


def _lowrank(
    layer: KBMapLayer, theta: torch.Tensor, factors: tuple[torch.Tensor, torch.Tensor], **kw: object
) -> tuple[torch.Tensor, torch.Tensor | None]:
    c = layer._eval_constants(theta.dtype, theta.device)
    return contract_lowrank(factors, c, theta, kw.pop("with_jacobian", True), **kw)  # type: ignore[arg-type]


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


def _spy_backends(monkeypatch: pytest.MonkeyPatch) -> list[str]:
    """Record which backend function the layer calls (by name), in order."""
    calls: list[str] = []
    for name in ("contract_blocks", "contract_small", "contract_reference", "contract_lowrank"):
        orig = getattr(layer_mod, name)

        def spy(*args, _orig=orig, _name=name, **kwargs):  # type: ignore[no-untyped-def]
            calls.append(_name)
            return _orig(*args, **kwargs)

        monkeypatch.setattr(layer_mod, name, spy)
    return calls


@pytest.mark.parametrize(("types", "prismatic", "basis"), BLOCK_LAYOUTS)
@pytest.mark.parametrize("out", [3, 12])
def test_chunked_block_path_equals_the_literal_contraction(
    types: str, prismatic: str, basis: str, out: int
) -> None:
    layer = _layer(types, out, prismatic, basis)
    theta = _inputs(types, 23, seed=len(types))
    v_ref, j_ref = layer._contract_reference(theta, True)
    vtol, jtol = numerics.layer_contraction(layer, theta)  # two orderings of the N-term sums
    assert torch.allclose(v_ref, layer.features(theta) @ layer.control_net, rtol=0, atol=vtol)
    for chunk in (None, 1, 5, 23, 64):  # one chunk, ragged last chunk, chunk = B, > B
        v, j = _blocks(layer, theta, chunk=chunk)
        assert v.shape == v_ref.shape and j.shape == j_ref.shape
        assert torch.allclose(v, v_ref, rtol=0, atol=vtol)
        assert torch.allclose(j, j_ref, rtol=0, atol=jtol)


@pytest.mark.parametrize("types", ["RR", "RPR", "RRRPR", "RRRRRR", "RRRRPRR"])
def test_few_kernel_path_equals_the_literal_contraction_outside_the_range(types: str) -> None:
    layer = _layer(types, 12)
    theta = _inputs(types, 17, seed=3)
    v_ref, j_ref = layer._contract_reference(theta, True)
    v, j = layer._contract_small(theta, True)
    vtol, jtol = numerics.layer_contraction(layer, theta)  # two orderings of the N-term sums
    assert torch.allclose(v, v_ref, rtol=0, atol=vtol)
    assert torch.allclose(j, j_ref, rtol=0, atol=jtol)


def test_dispatch_uses_each_path_at_its_batch_size(monkeypatch: pytest.MonkeyPatch) -> None:
    layer = _layer("RRPRRRR", 12)
    theta = _inputs("RRPRRRR", 40, seed=11)
    ref_v, ref_j = layer._contract_reference(theta, True)
    jac_rev = torch.func.vmap(torch.func.jacrev(layer))(theta)
    vtol, jtol = numerics.layer_contraction(layer, theta)  # two orderings of the N-term sums
    assert torch.allclose(ref_j, jac_rev, rtol=0, atol=jtol)
    calls = _spy_backends(monkeypatch)
    monkeypatch.setattr(select_mod, "SMALL_BATCH", 16)
    monkeypatch.setattr(select_mod, "SMALL_FORWARD", 16)
    monkeypatch.setattr("kbmap_torch._backends.blocks.BLOCK_CHUNK", 7)
    value, jac = layer.forward_and_jacobian(theta)
    assert calls == ["contract_blocks"]
    calls.clear()
    forward = layer(theta)
    assert calls == ["contract_reference"]
    calls.clear()
    small_v, small_j = layer.forward_and_jacobian(theta[:16])
    assert calls == ["contract_small"]
    for got, want, tol in (
        (value, ref_v, vtol),
        (forward, ref_v, vtol),
        (jac, ref_j, jtol),
        (jac, jac_rev, jtol),
    ):
        assert torch.allclose(got, want, rtol=0, atol=tol)
    assert torch.allclose(small_j, ref_j[:16], rtol=0, atol=jtol)


def test_gradients_flow_through_the_chunked_block_path() -> None:
    # d(sum of value and Jacobian entries · weights)/dG, chunked path vs literal contraction.
    layer = _layer("RRRRRRR", 3)
    theta = _inputs("RRRRRRR", 11, seed=5)
    wv = torch.randn(11, 3, generator=gen(1), dtype=F64)
    wj = torch.randn(11, 3, 7, generator=gen(2), dtype=F64)
    grads = []
    for fn in (
        lambda: _blocks(layer, theta, chunk=4),
        lambda: layer._contract_reference(theta, True),
    ):
        layer.control_net.grad = None
        v, j = fn()
        assert j is not None
        ((v * wv).sum() + (j * wj).sum()).backward()
        assert layer.control_net.grad is not None
        grads.append(layer.control_net.grad.clone())
    # dG = Σ_b w(θ_b) ⊗ wv_b + Σ_b,k ∂w/∂θ_k ⊗ wj_bk: two orderings of 11·(1 + 7) terms each
    feats = layer.features(theta).detach()
    dfeats = torch.func.vmap(torch.func.jacfwd(layer.features))(theta).detach()  # (11, N, 7)
    scale = feats.abs().mT @ wv.abs() + torch.einsum("bnk,bok->no", dfeats.abs(), wj.abs())
    tol = numerics.roundoff(float(scale.max()), ops=11 * 8)
    assert torch.allclose(grads[0], grads[1], rtol=0, atol=tol)


# ----------------------------------------------------------------------------- low-rank path
PANDA_DH = {  # the Franka Panda's modified-DH numbers written as a standard-DH test chain
    "a": [0.0, 0.0, 0.0825, -0.0825, 0.0, 0.088, 0.0],
    "d": [0.333, 0.0, 0.316, 0.0, 0.384, 0.0, 0.107],
    "alpha": [
        -torch.pi / 2,
        torch.pi / 2,
        torch.pi / 2,
        -torch.pi / 2,
        torch.pi / 2,
        torch.pi / 2,
        0.0,
    ],
}


def _chain_pose(q: torch.Tensor) -> torch.Tensor:
    return pose12(dh_fk(q, PANDA_DH["a"], PANDA_DH["d"], PANDA_DH["alpha"]))


def _low_rank_layer(types: str, out: int, rank: int, prismatic: str = "affine") -> KBMapLayer:
    """A float64 layer whose net is exactly ``U V`` at the A|B cut (rank ``rank``)."""
    layer = _layer(types, out, prismatic)
    c = layer._eval_constants(F64, torch.device("cpu"))
    u = torch.randn(c.na, rank, generator=gen(7), dtype=F64)
    v = torch.randn(rank, c.nb * out, generator=gen(8), dtype=F64)
    with torch.no_grad():
        layer.control_net.copy_((u @ v).reshape(-1, out))
    return layer


def _factors(layer: KBMapLayer) -> tuple[torch.Tensor, torch.Tensor]:
    """``(U_r diag(s))ᵀ (r, N_a)`` and ``V_r`` as ``(r · out, N_b)``, from a plain SVD."""
    c = layer._eval_constants(layer.dtype, torch.device("cpu"))
    out = layer.out_features
    g = layer.control_net.detach().reshape(c.na, c.nb * out)
    u, s, vh = torch.linalg.svd(g, full_matrices=False)
    r = int((s > 1e-9 * s[0]).sum())
    vb = vh[:r].reshape(r, c.nb, out).permute(0, 2, 1).reshape(r * out, c.nb)
    return (u[:, :r] * s[:r]).T.contiguous(), vb.contiguous()


@pytest.mark.parametrize(
    ("types", "out", "prismatic"),
    [
        ("RRRRRRR", 12, "affine"),
        ("RRPRRRR", 12, "quadratic"),
        ("PRRRRP", 3, "affine"),
        ("RRPRRR", 12, "affine"),  # the joint mixed into group A's GEMM is prismatic (2 points)
        ("RPR", 4, "affine"),  # and here group A is that joint alone
        ("RR", 5, "affine"),
    ],
)
def test_low_rank_path_equals_the_literal_contraction(
    types: str, out: int, prismatic: str, monkeypatch: pytest.MonkeyPatch
) -> None:
    layer = _low_rank_layer(types, out, rank=3, prismatic=prismatic)
    theta = _inputs(types, 29, seed=4)
    with torch.no_grad():
        v_ref, j_ref = layer._contract_reference(theta, True)
    factors = _factors(layer)
    assert factors[0].shape[0] == 3
    # the factors come from an SVD of the net (backward stable: a perturbation of u·|C|, carried
    # like the contraction's own rounding), hence 2x the two orderings' bound
    vtol, jtol = (2 * t for t in numerics.layer_contraction(layer, theta))
    for chunk, sub in ((None, 256), (1, 256), (6, 4), (29, 4), (29, 7), (64, 256)):
        monkeypatch.setattr(lowrank_mod, "_LOWRANK_SUB", sub)  # ragged sub-chunks of T = s^T V
        v, j = _lowrank(layer, theta, factors, chunk=chunk)
        assert j is not None
        assert v.shape == v_ref.shape and j.shape == j_ref.shape
        assert torch.allclose(v, v_ref, rtol=0, atol=vtol)
        assert torch.allclose(j, j_ref, rtol=0, atol=jtol)
        v_only, none = _lowrank(layer, theta, factors, chunk=chunk, with_jacobian=False)
        assert none is None and torch.allclose(v_only, v_ref, rtol=0, atol=vtol)


def test_float32_chain_model_takes_the_low_rank_path_at_rounding_level(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    # An exact full-pose model of a rigid 7R chain has rank <= 12 at the 4|3 cut (the left
    # factor is the first 3 rows of a product of 4 x 4 link transforms). Fitted in float64 its
    # tail singular values are ~1e-13 of the norm: low rank at float32's rounding level (the
    # float32 module takes the factored path) but not at float64's (it keeps the dense path).
    theta_fit = box(2400, 7, torch.pi, gen(0))
    model64 = KBMapLayer("R" * 7, 12, dtype=F64)
    model64.fit_exact(theta_fit, _chain_pose(theta_fit), driver="gelsy")
    assert model64._lowrank_factors() is None
    model32 = KBMapLayer("R" * 7, 12, dtype=torch.float32)
    with torch.no_grad():
        model32.control_net.copy_(model64.control_net)
    factors = model32._lowrank_factors()
    assert factors is not None and factors[0].shape[0] == 12
    assert model32._lowrank_factors() is factors  # cached while the net is unchanged

    monkeypatch.setattr(select_mod, "SMALL_FORWARD", 300)  # the forward's dispatch too
    theta = box(600, 7, torch.pi, gen(1))  # B > SMALL_BATCH
    calls = _spy_backends(monkeypatch)
    with torch.no_grad():
        v32, j32 = model32.forward_and_jacobian(theta.float())
        f32 = model32(theta.float())
    assert calls == ["contract_lowrank", "contract_lowrank"]
    with torch.no_grad():
        vb32, jb32 = _blocks(model32, theta.float())
    calls.clear()
    with torch.no_grad():
        v_ref, j_ref = model64._contract_reference(theta, True)
    v_true = _chain_pose(theta)
    j_true = torch.func.vmap(torch.func.jacrev(_chain_pose))(theta)
    # the float64 fit's forward error at the test points (gelsy reports no κ: computed here)
    kappa = float(torch.linalg.cond(model64.features(theta_fit)))
    net = model64.control_net
    assert torch.allclose(
        v_ref, v_true, rtol=0, atol=numerics.fit_error(kappa, model64.features(theta), net)
    )
    dfeats = torch.func.vmap(torch.func.jacfwd(model64.features))(theta).movedim(-1, -2)
    assert torch.allclose(j_ref, j_true, rtol=0, atol=numerics.fit_error(kappa, dfeats, net))
    # float32 rounding of the dense path: the contraction's bound in float32
    f32_tols = (
        numerics.contraction(model64.features(theta), net, torch.float32),
        numerics.contraction(dfeats, net, torch.float32),
    )
    # Exactness does not drop: within 2x of the dense float32 path's own rounding error.
    for got, dense, ref, f32_tol in (
        (v32, vb32, v_ref, f32_tols[0]),
        (f32, vb32, v_ref, f32_tols[0]),
        (j32, jb32, j_ref, f32_tols[1]),
    ):
        err = float((got.double() - ref).abs().max())
        dense_err = float((dense.double() - ref).abs().max())
        assert 0 < dense_err <= f32_tol
        assert err <= 2 * dense_err
    # With an autograd graph to record (the net requires grad), the dense path runs.
    calls.clear()
    v_g, _ = model32.forward_and_jacobian(theta.float())
    f_g = model32(theta.float())
    assert calls == ["contract_blocks", "contract_reference"]
    assert v_g.requires_grad and f_g.requires_grad


def test_full_rank_net_keeps_the_dense_path_and_the_cache_follows_the_net() -> None:
    model = _layer("RRRRRRR", 12)  # a random (full-rank) net
    model32 = model.to(torch.float32)
    assert model32._lowrank_factors() is None
    theta = _inputs("RRRRRRR", 530, seed=9).float()
    low = _low_rank_layer("RRRRRRR", 12, rank=2)
    with torch.no_grad():
        model32.control_net.copy_(low.control_net)  # an in-place change: new version
        factors = model32._lowrank_factors()
        assert factors is not None and factors[0].shape[0] == 2
        v, j = model32.forward_and_jacobian(theta)
        v_ref, j_ref = low._contract_reference(theta.double(), True)
        # float32 against float64: the contraction's float32 bound (the float64 side is 5e8x
        # more accurate; the inputs are float32 on both sides)
        th64 = theta.double()
        dfeats = torch.func.vmap(torch.func.jacfwd(low.features))(th64).movedim(-1, -2)
        vtol = numerics.contraction(low.features(th64), low.control_net, torch.float32)
        jtol = numerics.contraction(dfeats, low.control_net, torch.float32)
        assert float((v.double() - v_ref).abs().max()) <= vtol
        assert float((j.double() - j_ref).abs().max()) <= jtol
        model32.control_net.normal_(generator=gen(3))  # full rank again
        assert model32._lowrank_factors() is None
        v2, j2 = model32.forward_and_jacobian(theta)
        v2_ref, j2_ref = _blocks(model32, theta)
        assert torch.equal(v2, v2_ref) and torch.equal(j2, j2_ref)
        # a swapped-in tensor (not an in-place change) is seen too; a NaN net keeps the dense
        # path (its NaN propagate) and is never factored
        model32.control_net.data = low.control_net.detach().float().clone()
        assert model32._lowrank_factors() is not None
        model32.control_net.data = torch.full_like(model32.control_net, float("nan"))
        assert model32._lowrank_factors() is None
        v3, j3 = model32.forward_and_jacobian(theta)
        assert bool(v3.isnan().all()) and bool(j3.isnan().all())


# ----------------------------------------------------------------------------- backend choice
_FREE = {"native": True, "cpu": True, "graph": False, "traced": False, "low_rank": False}


@pytest.mark.parametrize(
    ("batch", "jac", "d", "changes", "want"),
    [
        # the numpy backend: small native CPU batches without a graph, not traced
        (1, False, 7, {}, Backend.NUMPY),
        (32, True, 7, {}, Backend.NUMPY),
        (33, True, 7, {}, Backend.FEW_KERNEL),
        (0, False, 7, {}, Backend.FEW_KERNEL),
        (1, False, 7, {"native": False}, Backend.FEW_KERNEL),
        (1, False, 7, {"cpu": False}, Backend.FEW_KERNEL),
        (1, True, 7, {"graph": True}, Backend.FEW_KERNEL),
        (1, True, 7, {"traced": True}, Backend.FEW_KERNEL),
        (1, True, 1, {}, Backend.NUMPY),
        # the Jacobian at large batches: low rank when the net factors, else block (d >= 6)
        (512, True, 7, {"low_rank": True}, Backend.FEW_KERNEL),
        (513, True, 7, {}, Backend.BLOCK),
        (513, True, 7, {"low_rank": True}, Backend.LOW_RANK),
        (513, True, 7, {"low_rank": True, "graph": True}, Backend.BLOCK),
        (513, True, 7, {"low_rank": True, "traced": True}, Backend.BLOCK),
        (513, True, 7, {"low_rank": True, "cpu": False}, Backend.LOW_RANK),
        (513, True, 5, {}, Backend.FEW_KERNEL),
        (513, True, 5, {"low_rank": True}, Backend.LOW_RANK),
        (10_000, True, 1, {"low_rank": True}, Backend.FEW_KERNEL),
        (10_000, True, 6, {}, Backend.BLOCK),
        # value only: low rank above SMALL_FORWARD when the net factors, else literal
        (2048, False, 7, {"low_rank": True}, Backend.FEW_KERNEL),
        (2049, False, 7, {}, Backend.LITERAL),
        (2049, False, 7, {"low_rank": True}, Backend.LOW_RANK),
        (2049, False, 7, {"low_rank": True, "graph": True}, Backend.LITERAL),
        (2049, False, 1, {"low_rank": True}, Backend.LITERAL),
        (2049, True, 3, {}, Backend.FEW_KERNEL),
    ],
)
def test_select_backend_case_by_case(
    batch: int, jac: bool, d: int, changes: dict[str, bool], want: Backend
) -> None:
    assert select_backend(batch, jac, d, **(_FREE | changes)) is want


def test_the_layer_asks_select_backend_and_falls_back_when_the_net_does_not_factor(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    # The layer passes what it knows of the call; a LOW_RANK answer is confirmed by the split
    # (a random net has none: the block backend runs, as select_backend says with low_rank=False).
    layer = _layer("RRRRRRR", 12)
    asked: list[tuple[int, bool, dict[str, bool]]] = []

    def spy(batch: int, jac: bool, d: int, **kw: bool) -> Backend:
        asked.append((batch, jac, kw))
        return select_backend(batch, jac, d, **kw)

    monkeypatch.setattr(layer_mod, "select_backend", spy)
    calls = _spy_backends(monkeypatch)
    theta = _inputs("RRRRRRR", 600, seed=2)
    with torch.no_grad():
        layer.forward_and_jacobian(theta)
        layer(theta[:3])
    assert calls == ["contract_blocks"]  # the numpy backend ran the second call
    assert asked[0] == (600, True, _FREE | {"low_rank": True})
    assert asked[1] == (600, True, _FREE | {"native": False, "cpu": False})
    assert asked[2] == (3, False, _FREE | {"low_rank": True})
    layer.control_net.requires_grad_(True)
    layer(theta[:3].float())  # converted (not native), a graph to record
    assert asked[3][2] == _FREE | {"native": False, "graph": True, "low_rank": True}
    assert calls[-1] == "contract_small"
