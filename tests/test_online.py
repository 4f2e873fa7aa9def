"""Online learning: NLMS, mini-batch NLMS, recursive least squares, and the Fig. 14 experiment.

Ground truths: closed-form DH kinematics (tests/reference.py), slow per-sample reference loops
written from the paper's update rule, and batch least squares (``fit_exact``).
"""

from __future__ import annotations

import importlib.util
import math
from pathlib import Path

import numerics
import pytest
import torch
from paper.tool_adaptation import (
    exact_model_on_grid,
    format_table,
    tool_adaptation,
    update_timings,
)
from reference import PAPER_2R, box, dh_fk

from kbmap_torch import KBMapDtypeError, KBMapLayer
from kbmap_torch import online as online_mod
from kbmap_torch._linear import FeatureRow
from kbmap_torch.online import RecursiveLeastSquares, minibatch_nlms, nlms_update

F64 = torch.float64
ARM3 = {"a": [0.2, 0.15, 0.1], "d": [0.05, 0.0, 0.02], "alpha": [math.pi / 2, -math.pi / 3, 0.4]}


@pytest.fixture(autouse=True)
def _one_thread():
    # The sequential updates are many small BLAS-2 calls; on the shared 2-core test machine,
    # 2 OpenMP threads competing with other processes made each call 10-30 ms (vs 0.2 ms).
    old = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(old)


def gen(seed: int = 0) -> torch.Generator:
    return torch.Generator().manual_seed(seed)


def pos3(theta: torch.Tensor, tool: float = 0.0) -> torch.Tensor:
    """Tool point ``tool`` metres along the end frame's x axis of the 3R arm."""
    t = dh_fk(theta, ARM3["a"], ARM3["d"], ARM3["alpha"])
    return t[..., :3, 3] + tool * t[..., :3, 0]


def exact_arm3(tool: float = 0.0) -> KBMapLayer:
    m = KBMapLayer("RRR", 3, dtype=F64)
    th = box(200, 3, math.pi, gen(11))
    m.fit_exact(th, pos3(th, tool))
    return m


def random_net(model: KBMapLayer, seed: int = 3) -> None:
    with torch.no_grad():
        model.control_net.copy_(0.3 * torch.randn(model.control_net.shape, generator=gen(seed)))


def nlms_reference(model: KBMapLayer, theta: torch.Tensor, target: torch.Tensor, mu0: float):
    """Paper III-B literally: per sample, per control point ``b_i -= μ (f - p) w_ij``."""
    g = model.control_net.detach().clone().to(F64)
    errs = []
    for j in range(theta.shape[0]):
        w = model.features(theta[j]).to(F64)  # dense reference features (N,)
        e = w @ g - target[j]
        errs.append(e)
        mu = mu0 / float(w @ w)
        for i in range(g.shape[0]):
            g[i] = g[i] - mu * e * w[i]
    return g, torch.stack(errs)


# ----------------------------------------------------------------------------- NLMS
@pytest.mark.parametrize("basis", ["spline", "bezier"])
def test_nlms_mu0_one_learns_the_presented_sample_exactly(basis: str) -> None:
    model = KBMapLayer("RRRRRR", 3, basis=basis, alpha=math.pi / 4, dtype=F64)
    random_net(model)
    theta = box(1, 6, 1.0, gen(1))[0]
    target = torch.tensor([0.3, -0.2, 0.5], dtype=F64)
    before = model(theta).detach()
    net0 = model.control_net.detach().clone()
    err = nlms_update(model, theta, target, mu0=1.0)
    assert err.shape == (3,)
    # one product wᵀG (N terms) and one step (3 operations per entry), on terms of the size of
    # |w|ᵀ|G| (before and after the step) plus the target
    w = model.features(theta[None])
    scale = max(numerics.dot_scale(w, net0), numerics.dot_scale(w, model.control_net)) + 0.5
    tol = numerics.roundoff(scale, ops=model.num_control_points + 3)
    torch.testing.assert_close(err, before - target, rtol=0, atol=tol)
    assert float((model(theta).detach() - target).abs().max()) <= tol


def test_nlms_mu0_scales_the_a_posteriori_error() -> None:
    model = KBMapLayer("RRR", 3, dtype=F64)
    random_net(model)
    theta, target = box(1, 3, 2.0, gen(2))[0], torch.tensor([0.1, 0.2, 0.3], dtype=F64)
    w = model.features(theta[None])
    scale = numerics.dot_scale(w, model.control_net) + 0.3
    e0 = nlms_update(model, theta, target, mu0=0.3)
    # linear model: the error after the step is (1 - μ0) times the error before it
    scale = max(scale, numerics.dot_scale(w, model.control_net) + 0.3)
    tol = numerics.roundoff(scale, ops=model.num_control_points + 3)
    torch.testing.assert_close(model(theta).detach() - target, 0.7 * e0, rtol=0, atol=tol)


@pytest.mark.parametrize("mu0", [1.0, 0.3])
def test_nlms_batch_equals_the_per_sample_reference(mu0: float) -> None:
    model = KBMapLayer("RRPR", 3, prismatic_limits=[(0.0, 0.2)], dtype=F64)
    random_net(model)
    theta = box(40, 4, 1.5, gen(4))
    theta[:, 2] = theta[:, 2].abs() / 10
    target = torch.randn(40, 3, generator=gen(5), dtype=F64)
    g_ref, e_ref = nlms_reference(model, theta, target, mu0)
    errs = nlms_update(model, theta, target, mu0=mu0)
    # 40 steps of a contraction (|1 - μ0| < 1): the rounding of each step adds up at most
    w = model.features(theta)
    scale = max(numerics.dot_scale(w, g_ref), float(target.abs().max()))
    tol = numerics.roundoff(scale, ops=40 * (model.num_control_points + 3))
    torch.testing.assert_close(model.control_net.detach(), g_ref, rtol=0, atol=tol)
    torch.testing.assert_close(errs, e_ref, rtol=0, atol=tol)


def test_nlms_leading_batch_dims_are_presented_in_c_order() -> None:
    a, b = KBMapLayer("RR", 3, dtype=F64), KBMapLayer("RR", 3, dtype=F64)
    theta = box(6, 2, 3.0, gen(6))
    target = torch.randn(6, 3, generator=gen(7), dtype=F64)
    ea = nlms_update(a, theta.reshape(2, 3, 2), target.reshape(2, 3, 3))
    eb = nlms_update(b, theta, target)
    assert ea.shape == (2, 3, 3)
    torch.testing.assert_close(ea.reshape(6, 3), eb, rtol=0, atol=0)
    torch.testing.assert_close(a.control_net, b.control_net, rtol=0, atol=0)


def test_nlms_chunked_features_give_the_same_result(monkeypatch: pytest.MonkeyPatch) -> None:
    theta = box(50, 3, 2.0, gen(8))
    target = pos3(theta)
    a, b = KBMapLayer("RRR", 3, dtype=F64), KBMapLayer("RRR", 3, dtype=F64)
    nlms_update(a, theta, target)
    monkeypatch.setattr(online_mod, "_CHUNK_ENTRIES", 27 * 7)  # chunks of 7 rows
    nlms_update(b, theta, target)
    scale = max(numerics.dot_scale(a.features(theta), a.control_net), float(target.abs().max()))
    tol = numerics.roundoff(scale, ops=50 * (27 + 3))  # 50 steps (features in other chunks)
    torch.testing.assert_close(a.control_net, b.control_net, rtol=0, atol=tol)


def test_nlms_converges_on_many_samples() -> None:
    model = KBMapLayer("RRR", 3, dtype=F64)  # from zero
    theta = box(5000, 3, math.pi, gen(9))
    test = box(500, 3, math.pi, gen(10))
    errs = []
    for k in range(0, 5000, 1000):
        nlms_update(model, theta[k : k + 1000], pos3(theta[k : k + 1000]))
        errs.append(float((model(test).detach() - pos3(test)).norm(dim=-1).max()))
    assert all(b < a for a, b in zip(errs[:-1], errs[1:], strict=True)), errs
    # a convergence level, not a rounding bound: 1e-7 m is eight orders above float64 rounding
    # on this 0.5 m arm, and the error still falls by ~10x per 1000 samples here
    assert errs[-1] < 1e-7, errs  # whole joint range, 3R arm


def test_nlms_on_a_float32_model_works_in_float64_and_writes_back() -> None:
    m32, m64 = KBMapLayer("RRR", 3, dtype=torch.float32), KBMapLayer("RRR", 3, dtype=F64)
    theta = box(300, 3, math.pi, gen(12))
    nlms_update(m32, theta, pos3(theta))
    nlms_update(m64, theta, pos3(theta))
    assert m32.control_net.dtype == torch.float32
    # the float32 net is re-read (rounded to float32) at each of the 300 steps: at most one
    # float32 rounding of the net's size per step
    scale = float(m64.control_net.detach().abs().max())
    tol = numerics.roundoff(scale, ops=300, dtype=torch.float32)
    torch.testing.assert_close(m32.control_net.double(), m64.control_net.detach(), atol=tol, rtol=0)


# ----------------------------------------------------------------------------- mini-batch
def test_minibatch_equals_blocks_of_repeated_nlms() -> None:
    theta = box(23, 3, 1.0, gen(15))
    target = torch.randn(23, 3, generator=gen(16), dtype=F64)
    a, b = KBMapLayer("RRR", 3, dtype=F64), KBMapLayer("RRR", 3, dtype=F64)
    random_net(a), random_net(b)
    errs = minibatch_nlms(a, theta, target, block_size=5, repeats=3, mu0=0.7)
    first = []
    for s in range(0, 23, 5):  # blocks 5, 5, 5, 5, 3
        for r in range(3):
            e = nlms_update(b, theta[s : s + 5], target[s : s + 5], mu0=0.7)
            if r == 0:
                first.append(e)
    # 23 x 3 NLMS steps in the same order, the features of each block computed at once
    scale = max(numerics.dot_scale(a.features(theta), a.control_net), float(target.abs().max()))
    tol = numerics.roundoff(scale, ops=69 * (27 + 3))
    torch.testing.assert_close(a.control_net, b.control_net, rtol=0, atol=tol)
    torch.testing.assert_close(errs, torch.cat(first), rtol=0, atol=tol)


def test_minibatch_with_one_repeat_is_plain_nlms() -> None:
    theta, target = box(30, 2, 2.0, gen(17)), torch.randn(30, 3, generator=gen(18), dtype=F64)
    a, b = KBMapLayer("RR", 3, dtype=F64), KBMapLayer("RR", 3, dtype=F64)
    minibatch_nlms(a, theta, target, block_size=7, repeats=1, mu0=0.4)
    nlms_update(b, theta, target, mu0=0.4)
    scale = max(numerics.dot_scale(a.features(theta), a.control_net), float(target.abs().max()))
    tol = numerics.roundoff(scale, ops=30 * (9 + 3))  # 30 steps in the same order
    torch.testing.assert_close(a.control_net, b.control_net, rtol=0, atol=tol)


def test_minibatch_many_repeats_converge_to_the_closest_interpolant() -> None:
    # Kaczmarz: cycling NLMS (μ0 = 1) over a consistent underdetermined block converges to the
    # projection of the starting net onto {G : W G = P}, i.e. the min-norm change from it.
    model = KBMapLayer("RR", 3, dtype=F64)
    random_net(model)
    prior = model.control_net.detach().clone()
    theta = box(4, 2, math.pi, gen(22))  # a well-conditioned block (Kaczmarz converges fast)
    target = torch.randn(4, 3, generator=gen(20), dtype=F64)
    minibatch_nlms(model, theta, target, block_size=4, repeats=500, mu0=1.0)
    ref = KBMapLayer("RR", 3, dtype=F64)
    with pytest.warns(UserWarning, match="underdetermined"):
        ref.fit_exact(theta, target, prior=prior)
    torch.testing.assert_close(model.control_net, ref.control_net, rtol=0, atol=1e-9)


# ----------------------------------------------------------------------------- RLS
def test_feature_row_matches_the_layer_features() -> None:
    for layer in (
        KBMapLayer("RRRRRR", 3, dtype=F64),
        KBMapLayer("RRR", 3, basis="bezier", alpha=0.7, dtype=torch.float32),
        KBMapLayer("RPR", 3, prismatic_limits=[(-0.1, 0.3)], prismatic="quadratic"),
        KBMapLayer("PRP", 3, prismatic_limits=[(0.0, 1.0), (0.2, 0.5)]),
    ):
        fr = FeatureRow(layer)
        theta = box(4, layer.n_joints, 2.5, gen(21))
        ref = layer.features(theta, dtype=torch.float64)
        # the same products of d per-joint basis values (each a 3-term sum, |φ| <= 1) in
        # another order: 3 d roundings on terms of size 1
        tol = numerics.roundoff(1.0, ops=3 * layer.n_joints)
        for j in range(4):
            row = torch.from_numpy(fr.row(theta[j].numpy()))
            torch.testing.assert_close(row, ref[j], rtol=tol, atol=tol)


@pytest.mark.parametrize(
    ("forgetting", "cap"), [(1.0, None), (0.97, None), (0.97, math.inf), (0.999, 50.0)]
)
def test_rls_pending_corrections_equal_the_literal_potter_step(
    forgetting: float, cap: float | None
) -> None:
    # The fast step keeps S = σ (S_b - Uᵀ V) with corrections pending; the literal step updates
    # S at once. 150 samples cross several folds (every 32); reading S mid-way folds early.
    model_a, model_b = KBMapLayer("RRRR", 3, dtype=F64), KBMapLayer("RRRR", 3, dtype=F64)
    random_net(model_a)
    model_b.load_state_dict(model_a.state_dict())
    kw = dict(forgetting=forgetting, prior_strength=1e-3, max_covariance_trace=cap)
    fast = RecursiveLeastSquares(model_a, **kw)
    literal = RecursiveLeastSquares(model_b, **kw, backend="reference")
    theta = box(150, 4, 1.0, gen(50))
    target = torch.randn(150, 3, generator=gen(51), dtype=F64)
    for j in range(150):
        ea, eb = fast.update(theta[j], target[j]), literal.update(theta[j], target[j])
        torch.testing.assert_close(ea, eb, rtol=1e-9, atol=1e-9)
        if j == 70:  # a read in the middle of a pending run
            torch.testing.assert_close(
                fast.sqrt_covariance, literal.sqrt_covariance, rtol=1e-9, atol=1e-9
            )
    torch.testing.assert_close(fast.control_net, literal.control_net, rtol=1e-9, atol=1e-9)
    torch.testing.assert_close(fast.covariance, literal.covariance, rtol=1e-9, atol=1e-6)
    assert fast._trace == pytest.approx(literal._trace, rel=1e-9)


@pytest.mark.parametrize("delta", [1e-3, 1e-8])
def test_rls_equals_the_batch_ridge_fit_toward_the_prior(delta: float) -> None:
    model = KBMapLayer("RRR", 3, dtype=F64)
    random_net(model)
    prior = model.control_net.detach().clone()
    theta = box(60, 3, 1.2, gen(22))
    target = pos3(theta, tool=0.1) + 0.005 * torch.randn(60, 3, generator=gen(23), dtype=F64)
    rls = RecursiveLeastSquares(model, prior_strength=delta)
    errs = [rls.update(theta[:25], target[:25])]  # a batch ...
    errs += [rls.update(theta[j], target[j])[None] for j in range(25, 60)]  # ... then singles
    assert torch.cat(errs).shape == (60, 3)
    ref = KBMapLayer("RRR", 3, dtype=F64)
    ref.fit_exact(theta, target, ridge=delta, prior=prior)
    test = box(500, 3, math.pi, gen(24))
    assert (
        float((model(test).detach() - ref(test).detach()).norm(dim=-1).max()) < 1e-6
    )  # metres, whole range
    torch.testing.assert_close(rls.control_net, model.control_net.detach(), rtol=0, atol=0)


def test_rls_6dof_underdetermined_equals_the_batch_fit() -> None:
    model = KBMapLayer("RRRRRR", 3, dtype=F64)
    random_net(model)
    prior = model.control_net.detach().clone()
    theta = box(120, 6, math.radians(45), gen(25))
    target = torch.randn(120, 3, generator=gen(26), dtype=F64)
    rls = RecursiveLeastSquares(model, prior_strength=1e-4)
    for j in range(120):
        rls.update(theta[j], target[j])
    ref = KBMapLayer("RRRRRR", 3, dtype=F64)
    with pytest.warns(UserWarning, match="underdetermined"):
        ref.fit_exact(theta, target, ridge=1e-4, prior=prior)
    test = box(300, 6, math.radians(45), gen(27))
    assert float((model(test).detach() - ref(test).detach()).norm(dim=-1).max()) < 1e-6


def test_rls_with_a_vanishing_prior_learns_the_arm_exactly() -> None:
    model = KBMapLayer("RRR", 3, dtype=F64)  # prior: zero net
    theta = box(100, 3, math.pi, gen(28))
    rls = RecursiveLeastSquares(model, prior_strength=1e-12)
    rls.update(theta, pos3(theta))
    test = box(500, 3, math.pi, gen(29))
    assert float((model(test).detach() - pos3(test)).norm(dim=-1).max()) < 1e-6


def test_rls_forgetting_equals_the_exponentially_weighted_fit() -> None:
    lam, delta, n = 0.95, 1e-2, 80
    model = KBMapLayer("RR", 3, dtype=F64)
    random_net(model)
    prior = model.control_net.detach().clone()
    theta = box(n, 2, math.pi, gen(30))
    target = torch.randn(n, 3, generator=gen(31), dtype=F64)
    rls = RecursiveLeastSquares(
        model, forgetting=lam, prior_strength=delta, max_covariance_trace=math.inf
    )
    rls.update(theta, target)
    weights = lam ** torch.arange(n - 1, -1, -1, dtype=F64)
    ref = KBMapLayer("RR", 3, dtype=F64)
    ref.fit_exact(theta, target, ridge=delta * lam**n, prior=prior, sample_weight=weights)
    torch.testing.assert_close(model.control_net, ref.control_net, rtol=0, atol=1e-9)


def test_rls_forgetting_tracks_a_changed_tool() -> None:
    theta_a, theta_b = box(300, 3, math.pi, gen(32)), box(300, 3, math.pi, gen(33))
    test = box(500, 3, math.pi, gen(34))
    errors = {}
    for lam in (1.0, 0.97):
        model = exact_arm3(tool=0.0)
        rls = RecursiveLeastSquares(model, forgetting=lam, prior_strength=1e-6)
        rls.update(theta_a, pos3(theta_a, tool=0.1))  # first tool
        rls.update(theta_b, pos3(theta_b, tool=0.25))  # tool changed
        errors[lam] = float((model(test).detach() - pos3(test, tool=0.25)).norm(dim=-1).max())
    assert errors[0.97] < 1e-3, errors  # tracks the new tool (0.97^300 ~ 1e-4 of the old data)
    assert errors[1.0] > 100 * errors[0.97], errors  # without forgetting it averages both tools


def test_rls_covariance_cap_prevents_forgetting_windup() -> None:
    # Data from a ±5° box excite some directions very weakly; with λ < 1 their covariance grows
    # like λ^-n. With the default cap trace(P) stays at most N / δ and S stays finite.
    theta = box(3000, 3, math.radians(5), gen(35))
    traces = {}
    for cap in (None, math.inf):
        model = exact_arm3()
        rls = RecursiveLeastSquares(
            model, forgetting=0.98, prior_strength=1e-4, max_covariance_trace=cap
        )
        rls.update(theta, pos3(theta))
        traces[cap] = float(rls.covariance.trace())
        assert bool(torch.isfinite(rls.sqrt_covariance).all())
    assert traces[None] <= 27 / 1e-4 * (1 + 1e-9)
    assert traces[math.inf] > 1e3 * 27 / 1e-4  # the wind-up the cap prevents


def test_rls_long_run_stays_symmetric_positive_definite_and_exact() -> None:
    # 10^5 single-sample updates (a 2R model keeps this fast); compare with one batch solve.
    n, delta = 100_000, 1e-6
    model = KBMapLayer("RR", 3, dtype=F64)
    a = PAPER_2R
    theta = box(n, 2, math.pi, gen(36))
    x = dh_fk(theta, a["a"], a["d"], a["alpha"])[..., :3, 3]
    target = x + 0.002 * torch.randn(n, 3, generator=gen(37), dtype=F64)
    rls = RecursiveLeastSquares(model, prior_strength=delta)
    rls.update(theta, target)
    assert rls.n_updates == n
    s = rls.sqrt_covariance
    p = rls.covariance
    torch.testing.assert_close(p, p.T, rtol=0, atol=0)  # symmetric by construction
    assert float(torch.linalg.svdvals(s).min()) > 0  # P = S Sᵀ positive definite
    w = model.features(theta, dtype=torch.float64)
    info = w.T @ w + delta * torch.eye(9, dtype=F64)
    torch.testing.assert_close(p @ info, torch.eye(9, dtype=F64), rtol=0, atol=1e-8)
    ref = KBMapLayer("RR", 3, dtype=F64)
    ref.fit_exact(theta, target, ridge=delta)
    test = box(500, 2, math.pi, gen(38))
    assert float((model(test).detach() - ref(test).detach()).norm(dim=-1).max()) < 1e-9


def test_rls_on_a_float32_model_keeps_float64_state() -> None:
    model = KBMapLayer("RRR", 3, dtype=torch.float32)
    theta = box(100, 3, math.pi, gen(39))
    rls = RecursiveLeastSquares(model, prior_strength=1e-10)
    for j in range(100):
        rls.update(theta[j].float(), pos3(theta[j]).float())
    assert rls.control_net.dtype == F64 and model.control_net.dtype == torch.float32
    torch.testing.assert_close(model.control_net, rls.control_net.float(), rtol=0, atol=0)
    test = box(200, 3, math.pi, gen(40))
    assert float((model(test).detach().double() - pos3(test)).norm(dim=-1).max()) < 1e-4


def test_rls_reset_restarts_from_the_current_net() -> None:
    model = exact_arm3()
    rls = RecursiveLeastSquares(model, prior_strength=1e-3)
    theta = box(10, 3, 1.0, gen(41))
    rls.update(theta, pos3(theta, tool=0.2))
    rls.reset()
    assert rls.n_updates == 0
    torch.testing.assert_close(rls.prior, model.control_net.detach(), rtol=0, atol=0)
    torch.testing.assert_close(rls.covariance, 1e3 * torch.eye(27, dtype=F64), rtol=1e-14, atol=0)


# ----------------------------------------------------------------------------- bad input
def test_bad_inputs_raise_clear_errors() -> None:
    model = KBMapLayer("RRR", 3, dtype=F64)
    th, p = torch.zeros(4, 3, dtype=F64), torch.zeros(4, 3, dtype=F64)
    with pytest.raises(ValueError, match=r"theta: expected shape \(\.\.\., 3\)"):
        nlms_update(model, torch.zeros(4, 2, dtype=F64), p)
    with pytest.raises(ValueError, match=r"target: expected shape \(\.\.\., 3\)"):
        nlms_update(model, th, torch.zeros(4, 12, dtype=F64))
    with pytest.raises(ValueError, match="same batch shape"):
        nlms_update(model, th, torch.zeros(5, 3, dtype=F64))
    with pytest.raises(ValueError, match="NaN"):
        nlms_update(model, th, torch.full((4, 3), math.nan, dtype=F64))
    with pytest.raises(ValueError, match="mu0"):
        nlms_update(model, th, p, mu0=0.0)
    with pytest.raises(ValueError, match="mu0"):
        nlms_update(model, th, p, mu0=2.5)
    with pytest.raises(KBMapDtypeError):
        nlms_update(model, torch.zeros(4, 3, dtype=torch.int64), p)
    with pytest.raises(ValueError, match="block_size"):
        minibatch_nlms(model, th, p, block_size=0)
    with pytest.raises(ValueError, match="repeats"):
        minibatch_nlms(model, th, p, repeats=1.5)  # type: ignore[arg-type]
    with pytest.raises(TypeError, match="KBMapLayer"):
        nlms_update(torch.nn.Linear(3, 3, device="meta"), th, p)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="forgetting"):
        RecursiveLeastSquares(model, forgetting=1.5)
    with pytest.raises(ValueError, match="forgetting"):
        RecursiveLeastSquares(model, forgetting=0.0)
    with pytest.raises(ValueError, match="prior_strength"):
        RecursiveLeastSquares(model, prior_strength=0.0)
    with pytest.raises(ValueError, match="max_covariance_trace"):
        RecursiveLeastSquares(model, forgetting=0.9, max_covariance_trace=-1.0)
    rls = RecursiveLeastSquares(model)
    with pytest.raises(ValueError, match="single-sample update"):
        rls.update(torch.zeros(3, dtype=F64), torch.zeros(2, dtype=F64))
    with pytest.raises(ValueError, match="NaN"):
        rls.update(torch.tensor([0.0, math.nan, 0.0], dtype=F64), torch.zeros(3, dtype=F64))
    with pytest.raises(ValueError, match="floating point"):
        rls.update(torch.zeros(3, dtype=torch.int64), torch.zeros(3, dtype=F64))
    with pytest.raises(ValueError, match="same batch shape"):
        rls.update(th, torch.zeros(3, 3, dtype=F64))
    assert rls.n_updates == 0  # nothing was learned from bad input
    torch.testing.assert_close(model.control_net, torch.zeros(27, 3, dtype=F64), rtol=0, atol=0)


# ----------------------------------------------------------------------------- experiment
def test_exact_model_on_grid_equals_the_least_squares_fit() -> None:
    for basis in ("spline", "bezier"):
        grid_model = exact_model_on_grid(KBMapLayer("RRR", 3, basis=basis, dtype=F64), pos3)
        test = box(500, 3, math.pi, gen(42))
        assert float((grid_model(test).detach() - pos3(test)).norm(dim=-1).max()) < 1e-12
    with pytest.raises(ValueError, match="revolute"):
        exact_model_on_grid(KBMapLayer("RP", 3, dtype=F64), pos3)


def test_tool_adaptation_small_run() -> None:
    rows = tool_adaptation(deltas_deg=(20.0,), checkpoints=(5, 30), n_test=200, seed=1)
    assert len(rows) == 1 + 4 * 2
    by = {(r["method"], r["n_samples"]): r for r in rows}
    init = by[("initial", 0)]
    # exact model without the tool: every test point is off by exactly the 200 mm extension
    assert abs(init["mean_mm"] - 200.0) < 1e-6 and abs(init["max_mm"] - 200.0) < 1e-6
    assert init["extrap_mean_mm"] is not None and abs(init["extrap_mean_mm"] - 200.0) < 1e-6
    assert 10.0 < init["noise_mm"] < 200.0  # σ = 2° on a ~1.4 m arm
    for method in ("nlms", "minibatch", "rls", "tool_offset"):
        assert by[(method, 30)]["mean_mm"] < 0.8 * init["mean_mm"], method
    assert by[("tool_offset", 30)]["mean_mm"] < by[("rls", 30)]["mean_mm"]
    text = format_table(rows)
    assert "tool_offset" in text and len(text.splitlines()) == len(rows) + 2
    two = tool_adaptation(
        deltas_deg=(20.0,), checkpoints=(5,), n_test=50, methods=("rls",), n_runs=2, seed=1
    )
    assert [r["n_runs"] for r in two] == [2, 2] and two[1]["mean_mm_sd"] > 0
    with pytest.raises(ValueError, match="methods"):
        tool_adaptation(methods=("sgd",))
    with pytest.raises(ValueError, match="n_runs"):
        tool_adaptation(n_runs=0)
    with pytest.raises(ValueError, match="checkpoints"):
        tool_adaptation(checkpoints=(10, 5))


def test_update_timings_reports_every_case() -> None:
    rows = update_timings((2, 3), n_updates=5, warmup=1, threads=1)
    assert [(r["n_joints"], r["method"]) for r in rows] == [
        (2, "rls"),
        (2, "nlms"),
        (3, "rls"),
        (3, "nlms"),
    ]
    assert all(r["threads"] == 1 and 0 < r["median_ms"] <= r["p90_ms"] <= r["max_ms"] for r in rows)


def test_bench_script_quick_runs(capsys: pytest.CaptureFixture[str]) -> None:
    path = Path(__file__).resolve().parents[1] / "scripts" / "bench_online.py"
    spec = importlib.util.spec_from_file_location("bench_online", path)
    assert spec is not None and spec.loader is not None
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    mod.main(["--quick", "--threads", "1"])
    out = capsys.readouterr().out
    assert "single-sample update time" in out and "tool_offset" in out
    assert " 6   729    rls       1" in out and " 7  2187   nlms       1" in out


# ----------------------------------------------------------------------------- covariance form
def _potter_reference(
    w: torch.Tensor, target: torch.Tensor, g0: torch.Tensor, lam: float, delta: float, cap: float
) -> tuple[torch.Tensor, torch.Tensor]:
    """An independent Potter square-root RLS (no pending corrections): final net and P = S Sᵀ."""
    n = w.shape[1]
    s = torch.eye(n, dtype=F64) / math.sqrt(delta)
    g_net = g0.clone()
    for wj, pj in zip(w, target, strict=True):
        f = s.T @ wj
        alpha = lam + float(f @ f)
        g = s @ f
        g_net -= torch.outer(g, g_net.T @ wj - pj) / alpha
        scale = 1.0 / lam
        tr = (float((s * s).sum()) - float(g @ g) / alpha) / lam
        if tr > cap:
            scale *= cap / tr
        beta = 1.0 / (alpha + math.sqrt(lam * alpha))
        s = math.sqrt(scale) * (s - beta * torch.outer(g, f))
    return g_net, s @ s.T


@pytest.mark.parametrize(("lam", "cap"), [(0.995, None), (0.99, 40.0)])
def test_rls_covariance_form_long_run_equals_the_square_root_recursion(
    lam: float, cap: float | None
) -> None:
    # 20 000 single-sample updates with forgetting on locally sampled data (±30°: a badly
    # conditioned information matrix); with cap=40 the trace cap binds again and again.
    n_up, delta = 20_000, 1e-3
    model = KBMapLayer("RRRR", 3, dtype=F64)
    random_net(model)
    g0 = model.control_net.detach().clone()
    theta = box(n_up, 4, math.radians(30), gen(60))
    target = torch.randn(n_up, 3, generator=gen(61), dtype=F64)
    rls = RecursiveLeastSquares(
        model, forgetting=lam, prior_strength=delta, max_covariance_trace=cap
    )
    assert not rls._sqrt_form  # a finite cap: the covariance form
    for j in range(n_up):
        rls.update(theta[j], target[j])
    w = model.features(theta, dtype=torch.float64)
    cap_value = 81 / delta if cap is None else cap
    g_ref, p_ref = _potter_reference(w, target, g0, lam, delta, cap_value)
    p = rls.covariance
    torch.testing.assert_close(p, p.T, rtol=0, atol=0)  # exactly symmetric
    eig = torch.linalg.eigvalsh(p)
    assert float(eig.min()) > 0.0, float(eig.min())
    torch.testing.assert_close(p, p_ref, rtol=0, atol=1e-9 * float(p_ref.abs().max()))
    torch.testing.assert_close(rls.control_net, g_ref, rtol=0, atol=1e-8)
    torch.testing.assert_close(rls.sqrt_covariance @ rls.sqrt_covariance.T, p, rtol=0, atol=1e-9)


def test_rls_square_root_form_runs_where_p_may_wind_up() -> None:
    # λ < 1 without a cap keeps the Potter form (P may wind up past 1/ε); both forms agree on
    # a well-conditioned run, and the fast steps equal their literal steps.
    model = KBMapLayer("RRR", 3, dtype=F64)
    random_net(model)
    theta, target = box(200, 3, math.pi, gen(62)), torch.randn(200, 3, generator=gen(63), dtype=F64)
    learners = {}
    for name, cap, force in (
        ("sqrt", math.inf, False),
        ("cov", 1e12, False),
        ("lit", math.inf, True),
    ):
        m = KBMapLayer("RRR", 3, dtype=F64)
        m.load_state_dict(model.state_dict())
        learners[name] = RecursiveLeastSquares(
            m,
            forgetting=0.97,
            prior_strength=1e-2,
            max_covariance_trace=cap,
            backend="reference-potter" if force else "auto",
        )
    assert learners["sqrt"]._sqrt_form and not learners["cov"]._sqrt_form
    assert learners["lit"]._sqrt_form
    for j in range(200):
        errs = [r.update(theta[j], target[j]) for r in learners.values()]
        for e in errs[1:]:
            torch.testing.assert_close(e, errs[0], rtol=1e-8, atol=1e-8)
    for r in learners.values():
        torch.testing.assert_close(r.control_net, learners["sqrt"].control_net, rtol=0, atol=1e-8)
        torch.testing.assert_close(r.covariance, learners["sqrt"].covariance, rtol=1e-8, atol=1e-10)


def test_rls_refuses_a_covariance_that_lost_definiteness() -> None:
    model = KBMapLayer("RR", 3, dtype=F64)
    rls = RecursiveLeastSquares(model, prior_strength=1.0)
    rls._m.copy_(-torch.eye(9, dtype=F64))  # an indefinite P (as round-off could leave it)
    before = rls.control_net
    with pytest.raises(FloatingPointError, match="lost definiteness"):
        rls.update(torch.zeros(2, dtype=F64), torch.ones(3, dtype=F64))
    torch.testing.assert_close(rls.control_net, before, rtol=0, atol=0)
