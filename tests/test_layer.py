"""KBMapLayer: exactness against closed-form DH and pytorch-kinematics ground truths (float64)."""

from __future__ import annotations

import math
import warnings

import numerics
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from reference import PAPER_2R, PAPER_6R, URDF_RRPR, box, dh_fk, outside_box, pose12

from kbmap_torch import KBMapLayer, UnderdeterminedFitWarning
from kbmap_torch._backends import contract_blocks

F64 = torch.float64


def gen(seed: int = 0) -> torch.Generator:
    return torch.Generator().manual_seed(seed)


def whole_range(n: int, d: int, seed: int = 1) -> torch.Tensor:
    return box(n, d, math.pi, gen(seed))


# Bounds (tests/numerics.py): a fit of a chain the layer represents exactly is off by its
# solve's forward error κ·u·‖c‖ carried to a point by ‖w(q)‖ (numerics.fit_error, which
# accounts for extrapolation: w grows outside the training box); two evaluations of the same
# contraction differ by the rounding of its N-term sums (numerics.contraction).
def fit_bound(layer: KBMapLayer, report, test: torch.Tensor, norm3: bool = False) -> float:
    """numerics.fit_error at ``test``; × √3 for the Euclidean norm of a 3-vector error."""
    b = numerics.fit_error(report.condition_number, layer.features(test), layer.control_net)
    return math.sqrt(3.0) * b if norm3 else b


def dfeatures(layer: KBMapLayer, theta: torch.Tensor) -> torch.Tensor:
    """``(n, d, N)``: ∂w/∂θ_k, the feature rows of the Jacobian's column k."""
    flat = theta.reshape(-1, theta.shape[-1]).detach()
    return torch.func.vmap(torch.func.jacfwd(layer.features))(flat).movedim(-1, -2)


def value_tol(layer: KBMapLayer, theta: torch.Tensor) -> float:
    """Two orderings of ``features(theta) @ control_net``."""
    flat = theta.reshape(-1, theta.shape[-1]).detach()
    return numerics.contraction(layer.features(flat), layer.control_net, layer.dtype)


def jac_tol(layer: KBMapLayer, theta: torch.Tensor) -> float:
    """Two orderings of the Jacobian's contraction ``∂w/∂θ @ control_net``."""
    return numerics.contraction(dfeatures(layer, theta), layer.control_net, layer.dtype)


# ----------------------------------------------------------------------------- exactness
@pytest.mark.parametrize("basis", ["spline", "bezier"])
@pytest.mark.parametrize("alpha", [0.3, math.pi / 4, math.pi / 3, 1.4])
def test_one_joint_circle_from_three_samples_in_30_degrees(basis: str, alpha: float) -> None:
    a, d, tw = 0.3, 0.1, 0.7
    theta = torch.tensor([[0.0], [math.radians(15)], [math.radians(30)]], dtype=F64)
    layer = KBMapLayer("R", 12, basis=basis, alpha=alpha, dtype=F64)
    rep = layer.fit_exact(theta, pose12(dh_fk(theta, [a], [d], [tw])))
    test = torch.linspace(-math.pi, math.pi, 721, dtype=F64)[:, None]
    err = (layer(test) - pose12(dh_fk(test, [a], [d], [tw]))).abs().max()
    assert err <= fit_bound(layer, rep, test)


def test_paper_2r_torus_from_nine_samples_in_0_160_degrees() -> None:
    grid = torch.linspace(0, math.radians(160), 3, dtype=F64)
    theta = torch.cartesian_prod(grid, grid)
    layer = KBMapLayer("RR", 3, dtype=F64)
    rep = layer.fit_exact(theta, dh_fk(theta, **PAPER_2R)[..., :3, 3])
    test = whole_range(5000, 2)
    err = (layer(test) - dh_fk(test, **PAPER_2R)[..., :3, 3]).norm(dim=-1).max()
    assert err <= fit_bound(layer, rep, test, norm3=True)


@pytest.mark.parametrize("outputs", [3, 12])
def test_paper_6r_from_2x729_samples_in_theta_in_45(outputs: int) -> None:
    d, delta = 6, math.radians(45)
    theta = box(2 * 3**d, d, delta, gen(0))
    target = pose12(dh_fk(theta, **PAPER_6R))[:, :outputs]
    layer = KBMapLayer("R" * d, outputs, dtype=F64)
    report = layer.fit_exact(theta, target)
    assert report.rank == 729 and not report.underdetermined
    for test in (outside_box(3000, d, delta, gen(2)), whole_range(3000, d)):
        err = layer(test) - pose12(dh_fk(test, **PAPER_6R))[:, :outputs]
        assert err[:, :3].norm(dim=-1).max() <= fit_bound(layer, report, test, norm3=True)
        assert err.abs().max() <= fit_bound(layer, report, test)


@pytest.mark.parametrize("form", ["affine", "quadratic"])
def test_mixed_prismatic_revolute_chain_is_exact_from_minimum_samples(form: str) -> None:
    types = "RPRP"
    a, dd, alpha = (
        [0.1, 0.05, 0.2, 0.0],
        [0.2, 0.1, 0.0, 0.05],
        [math.pi / 2, -math.pi / 2, 0.3, 0.0],
    )
    limits = [(0.0, 0.4), (-0.1, 0.3)]
    layer = KBMapLayer(types, 12, prismatic=form, prismatic_limits=limits, dtype=F64)
    expected_n = 3**2 * 2**2 if form == "affine" else 3**4
    assert layer.num_control_points == expected_n

    def sample(n: int, seed: int, scale: float = 1.0) -> torch.Tensor:
        g = gen(seed)
        q = torch.empty(n, 4, dtype=F64)
        q[:, [0, 2]] = (2 * torch.rand(n, 2, generator=g, dtype=F64) - 1) * math.pi * scale
        for j, (lo, hi) in zip([1, 3], limits, strict=True):
            q[:, j] = lo + (hi - lo) * torch.rand(n, generator=g, dtype=F64)
        return q

    theta = sample(expected_n, 0, scale=0.5)
    rep = layer.fit_exact(theta, pose12(dh_fk(theta, a, dd, alpha, types)))
    assert rep.rank == expected_n
    test = sample(3000, 1)
    test[:, [1, 3]] *= 2.0  # prismatic extrapolation beyond the range as well
    err = (layer(test) - pose12(dh_fk(test, a, dd, alpha, types))).abs().max()
    assert err <= fit_bound(layer, rep, test)


def test_matches_pytorch_kinematics_chain_from_urdf() -> None:
    pk = pytest.importorskip("pytorch_kinematics")
    chain = pk.build_serial_chain_from_urdf(URDF_RRPR.encode(), "tool").to(dtype=F64)
    layer = KBMapLayer("RRPR", 12, prismatic_limits=[(0.0, 0.2)], dtype=F64)
    g = gen(3)
    theta = torch.rand(int(1.5 * layer.num_control_points), 4, generator=g, dtype=F64)
    theta[:, [0, 1, 3]] = (theta[:, [0, 1, 3]] - 0.5) * 1.5
    theta[:, 2] *= 0.2
    rep = layer.fit_exact(theta, pose12(chain.forward_kinematics(theta).get_matrix()))
    test = whole_range(2000, 4, seed=5)
    test[:, 2] = test[:, 2] / math.pi * 0.3
    truth = pose12(chain.forward_kinematics(test).get_matrix())
    assert (layer(test) - truth).abs().max() <= fit_bound(layer, rep, test)


@settings(max_examples=15, deadline=None)
@given(
    types=st.text(alphabet="RP", min_size=1, max_size=4),
    seed=st.integers(0, 2**31 - 1),
)
def test_random_dh_chains_are_recovered_exactly(types: str, seed: int) -> None:
    g = gen(seed)
    n = len(types)
    a = (torch.rand(n, generator=g) * 0.4).tolist()
    dd = (torch.rand(n, generator=g) * 0.4 - 0.2).tolist()
    alpha = ((torch.rand(n, generator=g) * 2 - 1) * math.pi).tolist()
    n_p = types.count("P")
    layer = KBMapLayer(types, 12, prismatic_limits=[(0.0, 0.5)] * n_p, dtype=F64)
    theta = box(2 * layer.num_control_points, n, math.radians(60), g)
    theta[:, [k for k, t in enumerate(types) if t == "P"]] = (
        theta[:, [k for k, t in enumerate(types) if t == "P"]].abs() / math.radians(60) * 0.5
    )
    rep = layer.fit_exact(theta, pose12(dh_fk(theta, a, dd, alpha, types)))
    test = whole_range(500, n, seed=seed % 1000)
    err = (layer(test) - pose12(dh_fk(test, a, dd, alpha, types))).abs().max()
    assert err <= fit_bound(layer, rep, test)


# ----------------------------------------------------------------------------- fast vs reference
@pytest.mark.parametrize("types", ["R", "RR", "RPR", "RRRRRRR", "PRRRP"])
@pytest.mark.parametrize("out", [3, 12])
def test_forward_equals_dense_features(types: str, out: int) -> None:
    layer = KBMapLayer(types, out, dtype=F64)
    with torch.no_grad():
        layer.control_net.normal_(generator=gen(0))
    theta = whole_range(64, len(types))
    want = layer.features(theta) @ layer.control_net
    assert torch.allclose(layer(theta), want, rtol=0, atol=value_tol(layer, theta))


@pytest.mark.parametrize("types", ["R", "RRR", "RPRRP", "RRRRRRR"])
@pytest.mark.parametrize("basis", ["spline", "bezier"])
def test_jacobian_matches_jacrev_and_finite_differences(types: str, basis: str) -> None:
    layer = KBMapLayer(types, 12, basis=basis, alpha=1.0, dtype=F64)
    with torch.no_grad():
        layer.control_net.normal_(generator=gen(1))
    theta = whole_range(16, len(types), seed=2)
    jac = layer.jacobian(theta)
    assert jac.shape == (16, 12, len(types))
    ref = torch.func.vmap(torch.func.jacrev(layer))(theta)
    assert torch.allclose(jac, ref, rtol=0, atol=jac_tol(layer, theta))
    h = 1e-6
    eye = torch.eye(len(types), dtype=F64)
    fd = torch.stack(
        [
            (layer(theta + h * eye[k]) - layer(theta - h * eye[k])) / (2 * h)
            for k in range(len(types))
        ],
        dim=-1,
    )
    assert torch.allclose(jac, fd, atol=1e-7)
    value, jac2 = layer.forward_and_jacobian(theta)
    assert torch.allclose(value, layer(theta)) and torch.allclose(jac2, jac)


LAYOUTS = [
    ("R", "affine", "spline"),
    ("RPR", "quadratic", "bezier"),
    ("PRRRP", "affine", "spline"),
    ("RRRRRR", "affine", "bezier"),
    ("RRRRRRR", "affine", "spline"),
    ("RRPRRRRR", "quadratic", "spline"),
]


def _random_layer(types: str, prismatic: str, basis: str, out: int = 12) -> KBMapLayer:
    limits = [(-0.3, 0.7)] * types.count("P")
    layer = KBMapLayer(
        types, out, basis=basis, alpha=1.1, prismatic=prismatic, prismatic_limits=limits, dtype=F64
    )
    with torch.no_grad():
        layer.control_net.normal_(generator=gen(5))
    return layer


@pytest.mark.parametrize(("types", "prismatic", "basis"), LAYOUTS)
def test_fast_paths_equal_the_literal_contraction(types: str, prismatic: str, basis: str) -> None:
    # The few-kernel path (small batches) and the block path (large batches, d >= 6) against
    # the literal factorised contraction and the dense features, float64, angles beyond ±π.
    layer = _random_layer(types, prismatic, basis)
    for n in (1, 7, 40):
        theta = box(n, len(types), 4.0, gen(n))
        v_ref, j_ref = layer._contract_reference(theta, True)
        v_dense = layer.features(theta) @ layer.control_net
        vtol, jtol = value_tol(layer, theta), jac_tol(layer, theta)
        assert torch.allclose(v_ref, v_dense, rtol=0, atol=vtol)
        v, j = layer._contract_small(theta, True)
        v_only, none = layer._contract_small(theta, False)
        assert none is None
        for got, want, tol in ((v, v_ref, vtol), (v_only, v_ref, vtol), (j, j_ref, jtol)):
            assert torch.allclose(got, want, rtol=0, atol=tol)
        c = layer._eval_constants(F64, theta.device)
        if c.blocks is not None:
            vb, jb = contract_blocks(layer.control_net, c, theta, True)
            assert jb is not None
            assert torch.allclose(vb, v_ref, rtol=0, atol=vtol)
            assert torch.allclose(jb, j_ref, rtol=0, atol=jtol)


def test_large_batches_take_the_block_path_and_agree(monkeypatch: pytest.MonkeyPatch) -> None:
    import kbmap_torch.layer as layer_mod

    layer = _random_layer("RRRRRRR", "affine", "spline")
    theta = whole_range(30, 7, seed=3)
    small = layer.forward_and_jacobian(theta)
    called = []
    monkeypatch.setattr("kbmap_torch._backends.select.SMALL_BATCH", 8)
    orig = layer_mod.contract_blocks
    monkeypatch.setattr(layer_mod, "contract_blocks", lambda *a: called.append(1) or orig(*a))
    big = layer.forward_and_jacobian(theta)
    assert called  # the dispatch really used the block path
    vtol, jtol = value_tol(layer, theta), jac_tol(layer, theta)
    for a, b, tol in zip(small, big, (vtol, jtol), strict=True):
        assert torch.allclose(a, b, rtol=0, atol=tol)
    ref = torch.func.vmap(torch.func.jacrev(layer))(theta)
    assert torch.allclose(big[1], ref, rtol=0, atol=jtol)


@pytest.mark.parametrize(("types", "prismatic", "basis"), LAYOUTS[:4])
@pytest.mark.parametrize("shape", [(), (1,), (3, 1, 2)])
def test_fast_jacobian_matches_jacrev_for_any_batch_shape(
    types: str, prismatic: str, basis: str, shape: tuple[int, ...]
) -> None:
    layer = _random_layer(types, prismatic, basis, out=5)
    d = len(types)
    theta = box(max(1, math.prod(shape)), d, 3.5, gen(9)).reshape(*shape, d)
    value, jac = layer.forward_and_jacobian(theta)
    assert value.shape == shape + (5,) and jac.shape == shape + (5, d)
    flat = theta.reshape(-1, d)
    ref = torch.func.vmap(torch.func.jacrev(layer))(flat).reshape(shape + (5, d))
    vtol, jtol = value_tol(layer, theta), jac_tol(layer, theta)
    assert torch.allclose(jac, ref, rtol=0, atol=jtol)
    assert torch.allclose(layer.jacobian(theta), ref, rtol=0, atol=jtol)
    ref_v = (layer.features(flat) @ layer.control_net).reshape(shape + (5,))
    assert torch.allclose(value, ref_v, rtol=0, atol=vtol)
    assert torch.allclose(layer(theta), ref_v, rtol=0, atol=vtol)


def test_fast_input_path_still_refuses_bad_values() -> None:
    layer = KBMapLayer("RRR", 3, dtype=F64)
    for bad in (math.nan, math.inf, -math.inf):
        theta = torch.zeros(4, 3, dtype=F64)
        theta[2, 1] = bad
        with pytest.raises(ValueError, match="NaN/inf"):
            layer(theta)
        with pytest.raises(ValueError, match="NaN/inf"):
            layer.forward_and_jacobian(theta)
    # finite values whose sum overflows are accepted (the cheap check falls back to the full one)
    huge = torch.full((2, 3), 1e308, dtype=F64)
    assert torch.isfinite(layer(huge)).all()
    with pytest.raises(ValueError, match="expected shape"):
        layer(torch.zeros(4, 2, dtype=F64))


@pytest.mark.parametrize("shape", [(), (1,), (3, 1, 2)])
def test_any_leading_batch_dims(shape: tuple[int, ...]) -> None:
    layer = KBMapLayer("RPR", 5, dtype=F64)
    with torch.no_grad():
        layer.control_net.normal_(generator=gen(0))
    theta = torch.rand(*shape, 3, generator=gen(1), dtype=F64)
    assert layer(theta).shape == shape + (5,)
    assert layer.features(theta).shape == shape + (layer.num_control_points,)
    assert layer.jacobian(theta).shape == shape + (5, 3)
    flat = layer(theta.reshape(-1, 3)).reshape(shape + (5,))
    assert torch.allclose(layer(theta), flat)


@pytest.mark.parametrize("basis", ["spline", "bezier"])
def test_stable_and_continuous_at_plus_minus_pi_and_wraps(basis: str) -> None:
    d = 3
    layer = KBMapLayer("R" * d, 3, basis=basis, alpha=math.pi / 4, dtype=F64)
    theta = box(100, d, math.radians(50), gen(0))
    arm = {k: v[:d] for k, v in PAPER_6R.items()}
    rep = layer.fit_exact(theta, dh_fk(theta, **arm)[..., :3, 3])
    # rows: each joint at exactly ±π and a hair either side of it
    hair = 1e-9
    q = torch.tensor(  # float64: float32(π) is 8.7e-8 off π, which the slope would carry
        [[math.pi] * d, [-math.pi] * d, [math.pi - hair] * d, [-math.pi + hair] * d], dtype=F64
    )
    out = layer(q)
    assert torch.isfinite(out).all()
    # extrapolated exactly (beyond the ±50° training box)
    fit = fit_bound(layer, rep, q)
    assert (out - dh_fk(q, **arm)[..., :3, 3]).abs().max() <= fit
    # ±π are the same pose, reached continuously: rows differ by |J|·hair per joint (first
    # order) plus the fit's error at each of the two rows (the arm itself is 2π-periodic)
    slope = float(layer.jacobian(q).detach().abs().sum(-1).max())
    assert (out - out[0]).abs().max() <= slope * hair + 2 * fit
    qs = whole_range(50, d)
    # θ + 2π is rounded by u·3π per joint, which the slope carries to the output
    shift = float(layer.jacobian(qs).detach().abs().sum(-1).max()) * numerics.roundoff(3 * math.pi)
    tol = value_tol(layer, qs) + shift
    assert torch.allclose(layer(qs + 2 * math.pi), layer(qs), rtol=0, atol=tol)
    assert torch.isfinite(layer.jacobian(q)).all()


def test_float32_module_evaluates_float64_fit() -> None:
    d = 6
    theta = box(2 * 3**d, d, math.radians(90), gen(0))
    target = dh_fk(theta, **PAPER_6R)[..., :3, 3]
    layer32 = KBMapLayer("R" * d, 3, dtype=torch.float32)
    assert layer32.dtype == torch.float32
    rep = layer32.fit_exact(theta, target)  # float64 theta into a float32 module
    # the solve itself ran in float64: its residual is the float64 fit error, far below float32's
    # (a float32 solve would be off by 5e8 times more)
    feats64 = KBMapLayer("R" * d, 3, dtype=F64).features(theta)
    fit64 = math.sqrt(3.0) * numerics.fit_error(rep.condition_number, feats64, layer32.control_net)
    assert rep.train_max_error <= fit64
    test = box(2000, d, math.radians(90), gen(1))
    out = layer32(test)  # float64 input cast to float32
    assert out.dtype == torch.float32
    err = (out.double() - dh_fk(test, **PAPER_6R)[..., :3, 3]).norm(dim=-1).max()
    # float32 evaluation of the float64 fit: the contraction's rounding (which includes storing
    # the net in float32) plus the input cast (u32·π per joint, through the slope)
    slope = float(layer32.jacobian(test.float()).detach().abs().sum(-1).max())
    tol = value_tol(layer32, test.float()) + slope * numerics.roundoff(math.pi, 1, torch.float32)
    assert err <= math.sqrt(3.0) * tol + fit64
    # a float32 module moved to float64 re-derives its constants exactly
    layer64 = layer32.to(F64)
    assert layer64.basis_matrix.dtype == F64


def test_default_dtype_and_casting() -> None:
    layer = KBMapLayer("RR")
    assert layer.dtype == torch.get_default_dtype()
    assert layer(torch.zeros(2, dtype=F64)).dtype == layer.dtype


# ----------------------------------------------------------------------------- torch integration
def test_vmap_jacrev_and_autograd() -> None:
    layer = KBMapLayer("RRR", 3, dtype=F64)
    with torch.no_grad():
        layer.control_net.normal_(generator=gen(0))
    theta = whole_range(8, 3).requires_grad_(True)
    assert torch.allclose(torch.func.vmap(layer)(theta), layer(theta))
    layer(theta).sum().backward()
    assert theta.grad is not None and layer.control_net.grad is not None
    # gradient w.r.t. the control net is the feature matrix (linear model)
    assert torch.allclose(layer.control_net.grad[:, 0], layer.features(theta.detach()).sum(0))


def test_state_dict_roundtrip_and_buffers() -> None:
    a = KBMapLayer("RPR", 3, prismatic_limits=[(0.1, 0.5)], dtype=F64)
    with torch.no_grad():
        a.control_net.normal_(generator=gen(0))
    b = KBMapLayer(**a.get_config(), dtype=F64)
    b.load_state_dict(a.state_dict())
    theta = whole_range(10, 3)
    assert torch.equal(a(theta), b(theta))
    assert [n for n, _ in a.named_parameters()] == ["control_net"]
    assert {n for n, _ in a.named_buffers()} == {"basis_matrix", "prismatic_low", "prismatic_high"}
    # derived constants are not persistent: a state dict holds the control net and the layout
    # (extra state), so a layer with another basis refuses it (issue 13: it used to load and be
    # off by decimetres) and forward and fit_exact cannot disagree
    assert list(a.state_dict()) == ["control_net", "_extra_state"]
    assert a.state_dict()["_extra_state"] == a.get_config()
    c = KBMapLayer("RPR", 3, prismatic_limits=[(0.1, 0.5)], basis="bezier", alpha=0.7, dtype=F64)
    with pytest.raises(ValueError, match="another layout"):
        c.load_state_dict(a.state_dict())
    target = torch.randn(60, 3, generator=gen(4), dtype=F64)
    rep = c.fit_exact(whole_range(60, 3, seed=6), target)
    assert torch.allclose(
        c(whole_range(60, 3, seed=6)), c.features(whole_range(60, 3, seed=6)) @ c.control_net
    )
    assert rep.rank == c.num_control_points == 18


def test_torch_compile_matches_eager() -> None:
    layer = KBMapLayer("RRRR", 3, dtype=torch.float32)
    with torch.no_grad():
        layer.control_net.normal_(generator=gen(0))
    theta = whole_range(32, 4).float()
    compiled = torch.compile(layer, backend="eager" if not _has_cc() else "inductor")
    assert torch.allclose(compiled(theta), layer(theta), rtol=0, atol=value_tol(layer, theta))


def _has_cc() -> bool:
    import shutil

    return shutil.which("gcc") is not None or shutil.which("cc") is not None


# ----------------------------------------------------------------------------- fitting
def test_prior_and_underdetermined_fit_warns_and_stays_closest_to_prior() -> None:
    d = 3
    theta = box(100, d, math.radians(60), gen(0))
    truth = KBMapLayer("RRR", 3, dtype=F64)
    truth.fit_exact(theta, dh_fk(theta, **{k: v[:3] for k, v in PAPER_6R.items()})[..., :3, 3])
    prior = truth.control_net.detach().clone() + 0.01
    few = theta[:10]
    layer = KBMapLayer("RRR", 3, dtype=F64)
    with pytest.warns(UnderdeterminedFitWarning, match="underdetermined"):
        rep = layer.fit_exact(few, truth(few).detach(), prior=prior)
    assert rep.underdetermined and rep.rank == 10
    # interpolates the 10 samples (to the float64 solve's error at them)
    assert rep.train_max_error <= fit_bound(layer, rep, few, norm3=True)
    # minimum-norm correction: the change from the prior lies in the row space of W
    w = layer.features(few)
    delta = layer.control_net.detach() - prior
    proj = w.mT @ torch.linalg.lstsq(w.mT, delta).solution
    # both solves are backward stable on W (condition rep.condition_number) with scale ‖delta‖
    tol = 2 * numerics.lstsq(rep.condition_number, float(delta.norm()))
    assert torch.allclose(proj, delta, rtol=0, atol=tol)
    # prior given as a layer is equivalent
    layer2 = KBMapLayer("RRR", 3, dtype=F64)
    prior_layer = KBMapLayer("RRR", 3, dtype=F64)
    with torch.no_grad():
        prior_layer.control_net.copy_(prior)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UnderdeterminedFitWarning)
        layer2.fit_exact(few, truth(few).detach(), prior=prior_layer)
    assert torch.allclose(layer2.control_net, layer.control_net)


def test_ridge_solution_matches_augmented_lstsq_reference() -> None:
    d = 2
    theta = box(30, d, 1.0, gen(0))
    target = dh_fk(theta, **PAPER_2R)[..., :3, 3] + 0.001 * torch.randn(
        30, 3, generator=gen(1), dtype=F64
    )
    layer = KBMapLayer("RR", 3, dtype=F64)
    prior = torch.randn(9, 3, generator=gen(2), dtype=F64) * 0.01
    weights = torch.rand(30, generator=gen(3), dtype=F64) + 0.5
    lam = 0.05
    rep = layer.fit_exact(theta, target, ridge=lam, prior=prior, sample_weight=weights)
    assert rep.ridge == lam
    w = layer.features(theta) * weights.sqrt()[:, None]
    a = torch.cat([w, math.sqrt(lam) * torch.eye(9, dtype=F64)])
    b = torch.cat([target * weights.sqrt()[:, None], math.sqrt(lam) * prior])
    ref = torch.linalg.lstsq(a, b).solution
    # two backward-stable solves of the same ridge problem (it has a residual: noise, ridge)
    kappa = float(torch.linalg.cond(a))
    res = float((a @ ref - b).norm())
    tol = 2 * numerics.lstsq_residual(kappa, float(ref.norm()), res, float(torch.linalg.norm(a, 2)))
    assert torch.allclose(layer.control_net, ref, rtol=0, atol=tol)


def test_auto_ridge_on_noisy_data_beats_plain_lstsq() -> None:
    # Paper Fig. 11 set-up: 6R arm, sigma = 2 degrees on the training angles, Theta_in(45°).
    d, delta = 6, math.radians(45)
    test = box(2000, d, delta, gen(9))
    truth_test = dh_fk(test, **PAPER_6R)[..., :3, 3]

    def mean_err(m: int, ridge: float | str, seed: int) -> float:
        theta = box(m, d, delta, gen(seed))
        target = dh_fk(theta, **PAPER_6R)[..., :3, 3]
        noisy = theta + math.radians(2) * torch.randn(m, d, generator=gen(seed + 100), dtype=F64)
        layer = KBMapLayer("R" * d, 3, dtype=F64)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", UnderdeterminedFitWarning)
            layer.fit_exact(noisy, target, ridge=ridge)
        return float((layer(test).detach() - truth_test).norm(dim=-1).mean())

    plain, auto = mean_err(729, 0.0, 0), mean_err(729, "auto", 0)
    assert auto < 0.1 * plain  # plain lstsq interpolates the noise at m = 3^d (MATH.md §6)
    assert auto < 0.06  # well below the ~51 mm error the noise itself causes
    plain_big, auto_big = mean_err(4 * 729, 0.0, 1), mean_err(4 * 729, "auto", 1)
    assert auto_big <= 1.05 * plain_big


def test_loo_ridge_runs_and_reports() -> None:
    theta = box(60, 2, 1.0, gen(0))
    target = dh_fk(theta, **PAPER_2R)[..., :3, 3] + 1e-3 * torch.randn(
        60, 3, generator=gen(1), dtype=F64
    )
    rep = KBMapLayer("RR", 3, dtype=F64).fit_exact(theta, target, ridge="loo")
    assert rep.ridge_mode == "loo" and rep.ridge > 0 and 0 < rep.effective_dof < 9


# ----------------------------------------------------------------------------- bad input
def test_bad_input_raises_clear_errors() -> None:
    with pytest.raises(ValueError, match="unknown joint type"):
        KBMapLayer("RX")
    with pytest.raises(ValueError, match="unknown basis"):
        KBMapLayer("RR", basis="nurbs")
    with pytest.raises(ValueError, match="unknown prismatic form"):
        KBMapLayer("RP", prismatic="cubic")
    with pytest.raises(ValueError, match="prismatic_limits"):
        KBMapLayer("RP", prismatic_limits=[(0.5, 0.1)])
    with pytest.raises(ValueError, match="alpha"):
        KBMapLayer("RR", basis="bezier", alpha=4.0)
    layer = KBMapLayer("RRR", 3, dtype=F64)
    with pytest.raises(ValueError, match=r"\(\.\.\., 3\)"):
        layer(torch.zeros(5, 2, dtype=F64))
    with pytest.raises(ValueError, match="NaN"):
        layer(torch.tensor([0.0, float("nan"), 0.0]))
    with pytest.raises(TypeError, match="floating"):
        layer(torch.zeros(4, 3, dtype=torch.long))
    with pytest.raises(ValueError, match="floating"):  # KBMapDtypeError is both
        layer(torch.zeros(4, 3, dtype=torch.int32))
    with pytest.raises(ValueError, match="samples"):
        layer.fit_exact(torch.zeros(5, 3, dtype=F64), torch.zeros(4, 3, dtype=F64))
    with pytest.raises(ValueError, match="target"):
        layer.fit_exact(torch.zeros(5, 3, dtype=F64), torch.zeros(5, 2, dtype=F64))
    with pytest.raises(ValueError, match="NaN"):
        layer.fit_exact(torch.zeros(5, 3, dtype=F64), torch.full((5, 3), float("inf"), dtype=F64))
    with pytest.raises(ValueError, match="ridge"):
        layer.fit_exact(torch.zeros(5, 3, dtype=F64), torch.zeros(5, 3, dtype=F64), ridge="magic")
    with pytest.raises(ValueError, match="ridge"):
        layer.fit_exact(torch.zeros(5, 3, dtype=F64), torch.zeros(5, 3, dtype=F64), ridge=-1.0)
    with pytest.raises(ValueError, match="prior"):
        layer.fit_exact(
            torch.zeros(5, 3, dtype=F64), torch.zeros(5, 3, dtype=F64), prior=torch.zeros(3, 3)
        )
    with pytest.raises(ValueError, match="12-output"):
        layer.pose(torch.zeros(3, dtype=F64))


def test_gelsy_driver_matches_gelsd_reference() -> None:
    theta = box(400, 4, 1.2, gen(0))
    target = torch.randn(400, 3, generator=gen(1), dtype=F64)
    a, b = KBMapLayer("RRRR", 3, dtype=F64), KBMapLayer("RRRR", 3, dtype=F64)
    ra = a.fit_exact(theta, target)
    rb = b.fit_exact(theta, target, driver="gelsy")
    # two backward-stable solvers of one system with a real residual (random targets)
    w = a.features(theta)
    tol = 2 * numerics.lstsq_residual(
        ra.condition_number,
        float(a.control_net.detach().norm()),
        float((w @ a.control_net.detach() - target).norm()),
        float(torch.linalg.norm(w, 2)),
    )
    assert torch.allclose(a.control_net, b.control_net, rtol=0, atol=tol)
    assert ra.rank == rb.rank == 81 and math.isfinite(ra.condition_number)
    assert math.isnan(rb.condition_number)  # not computed by the QR driver: said, not faked
    with pytest.raises(ValueError, match="driver"):
        a.fit_exact(theta, target, driver="gelss")


def test_python_lists_are_not_rounded_to_float32() -> None:
    layer = KBMapLayer("R", 3, dtype=F64)
    with torch.no_grad():
        layer.control_net.normal_(generator=gen(0))
    assert torch.equal(layer([0.3]), layer(torch.tensor([0.3], dtype=F64)))


def test_gcv_and_loo_scores_match_brute_force() -> None:
    from kbmap_torch.fit import _gcv_scores, _loo_scores

    theta = box(40, 2, 1.0, gen(0))
    w = KBMapLayer("RR", 3, dtype=F64).features(theta)
    r = torch.randn(40, 3, generator=gen(1), dtype=F64)
    u, s, vh = torch.linalg.svd(w, full_matrices=False)
    z = u.mT @ r
    rss_perp = (r**2).sum() - (z**2).sum()
    lams = torch.tensor([0.0, 1e-4, 1e-2, 1.0], dtype=F64)
    # the references solve normal equations (WᵀW + λ), condition ≤ κ(W)²: relative error κ² u
    rel = numerics.lstsq(float(s[0] / s[-1]) ** 2, 1.0)
    gcv = _gcv_scores(s**2, (z**2).sum(1), rss_perp, 40, lams)
    loo = _loo_scores(u, s**2, z, r, lams)
    for k, lam in enumerate(lams.tolist()):
        hat = w @ torch.linalg.pinv(w.mT @ w + lam * torch.eye(9, dtype=F64)) @ w.mT
        res = r - hat @ r
        ref_gcv = 40 * (res**2).sum() / (40 - torch.trace(hat)) ** 2
        assert torch.allclose(gcv[k], ref_gcv, rtol=rel, atol=0)
        errs = []
        for j in range(40):  # refit without sample j
            keep = torch.arange(40) != j
            a = w[keep].mT @ w[keep] + lam * torch.eye(9, dtype=F64)
            g = torch.linalg.lstsq(a, w[keep].mT @ r[keep]).solution
            errs.append(((w[j] @ g - r[j]) ** 2).sum())
        assert torch.allclose(loo[k], torch.stack(errs).mean(), rtol=rel, atol=0)


def test_auto_ridge_keeps_noise_free_fits_exact() -> None:
    d, delta = 6, math.radians(45)
    # λ = 0 is a candidate, so cross-validation keeps an exact fit exact (2 x 3^6 samples:
    # with m = N there are no residual degrees of freedom and the choice is only a guess)
    theta = box(2 * 729, d, delta, gen(0))
    target = dh_fk(theta, **PAPER_6R)[..., :3, 3]
    test = whole_range(2000, d)
    truth = dh_fk(test, **PAPER_6R)[..., :3, 3]
    for ridge in ("auto", "loo"):
        layer = KBMapLayer("R" * d, 3, dtype=F64)
        rep = layer.fit_exact(theta, target, ridge=ridge)
        assert rep.ridge <= 1e-20  # λ = 0 (or the grid's negligible bottom) was chosen
        err = float((layer(test).detach() - truth).norm(dim=-1).max())
        assert err <= fit_bound(layer, rep, test, norm3=True)
    with pytest.warns(UserWarning, match="no residual degrees of freedom"):
        KBMapLayer("R" * d, 3, dtype=F64).fit_exact(theta[:729], target[:729], ridge="auto")


def test_zero_weight_samples_change_nothing() -> None:
    theta = box(60, 3, 1.0, gen(0))
    arm = {k: v[:3] for k, v in PAPER_6R.items()}
    target = dh_fk(theta, **arm)[..., :3, 3] + 0.002 * torch.randn(
        60, 3, generator=gen(1), dtype=F64
    )
    junk_theta, junk_target = (
        box(40, 3, 3.0, gen(2)),
        torch.randn(40, 3, generator=gen(3), dtype=F64),
    )
    for ridge in (0.0, "auto", "loo", 1e-3):
        a, b = KBMapLayer("RRR", 3, dtype=F64), KBMapLayer("RRR", 3, dtype=F64)
        ra = a.fit_exact(theta, target, ridge=ridge)
        weights = torch.cat([torch.ones(60, dtype=F64), torch.zeros(40, dtype=F64)])
        rb = b.fit_exact(
            torch.cat([theta, junk_theta]),
            torch.cat([target, junk_target]),
            ridge=ridge,
            sample_weight=weights,
        )
        # one system (zero-weight rows are dropped) solved twice: two solves' forward errors
        w = a.features(theta)
        tol = 2 * numerics.lstsq_residual(
            ra.condition_number,
            float(a.control_net.detach().norm()),
            float((w @ a.control_net.detach() - target).norm()),
            float(torch.linalg.norm(w, 2)),
        )
        assert torch.allclose(a.control_net, b.control_net, rtol=0, atol=tol), ridge
        assert ra.ridge == pytest.approx(rb.ridge) and rb.n_samples == 60
        assert rb.train_rmse == pytest.approx(ra.train_rmse)


def test_condition_number_matches_torch_linalg_cond() -> None:
    theta = box(200, 4, 0.8, gen(0))
    layer = KBMapLayer("RRRR", 3, dtype=F64)
    rep = layer.fit_exact(theta, torch.randn(200, 3, generator=gen(1), dtype=F64))
    ref = float(torch.linalg.cond(layer.features(theta)))
    # two SVDs: each singular value is off by u·s_max, i.e. s_min (and κ) relatively by κ·u
    assert rep.condition_number == pytest.approx(ref, rel=2 * numerics.lstsq(ref, 1.0), abs=0)


def test_fit_input_validation() -> None:
    layer = KBMapLayer("RR", 3, dtype=F64)
    theta, target = box(20, 2, 1.0, gen(0)), torch.zeros(20, 3, dtype=F64)
    with pytest.raises(ValueError, match="all weights are zero"):
        layer.fit_exact(theta, target, sample_weight=torch.zeros(20, dtype=F64))
    with pytest.raises(ValueError, match="sample_weight"):
        layer.fit_exact(theta, target, sample_weight=torch.ones(4, 5, dtype=F64))
    with pytest.raises(ValueError, match="non-negative"):
        layer.fit_exact(theta, target, sample_weight=-torch.ones(20, dtype=F64))
    with pytest.raises(ValueError, match=r"theta: expected shape \(m, 2\)"):
        layer.fit_exact(theta[None], target)
    with pytest.raises(ValueError, match="ridge"):
        layer.fit_exact(theta, target, ridge=True)
    with pytest.raises(ValueError, match="driver"):
        layer.fit_exact(theta, target, ridge=0.1, driver="bogus")
    for bad in ([0.0, 1.0, 2.0], 0.5, "ab", [(0, 1, 2)], {1: (0, 1, 2)}):
        with pytest.raises(ValueError, match="prismatic_limits"):
            KBMapLayer("RP", prismatic_limits=bad)
