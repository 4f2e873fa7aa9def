"""The λ that ``fit_exact(ridge="auto" | "gcv" | "loo")`` chooses, against brute force.

Issue 16: a GCV that picked a λ three grid points away from the minimum passed every test.
Here the scores are computed from scratch (no code shared with kbmap_torch/fit.py): for each λ
an explicit solve of the normal equations gives the hat matrix ``H = W (WᵀW + λI)⁻¹ Wᵀ``, the
GCV score is ``m ||(I - H) P||² / (m - tr H)²`` and the leave-one-out score refits without each
sample in turn. The candidates are the documented ones: λ = 0 and ``s_max² · 10^k`` for 81
values of ``k`` evenly spaced in ``[-30, 0]``, then a refinement on 21 log-spaced points between
the best grid point's two neighbours. So the chosen λ must be one of those 21 points, and the
best of them by the brute-force score.
"""

from __future__ import annotations

import math
import os

import numerics
import pytest
import torch
from reference import PAPER_2R, box, dh_fk

from kbmap_torch import KBMapLayer

F64 = torch.float64
N_GRID = 81


def gen(seed: int) -> torch.Generator:
    return torch.Generator().manual_seed(seed)


def _noisy_problem(m: int = 40, noise: float = 0.03, seed: int = 0):
    """A 2R arm (9 control points) from ``m`` samples with heavy position noise: the GCV and
    LOO minima are interior (λ > 0) and the feature matrix is well conditioned, so explicit
    normal-equation solves are accurate at every λ of the grid."""
    theta = box(m, 2, 1.0, gen(seed))
    target = dh_fk(theta, **PAPER_2R)[..., :3, 3]
    target = target + noise * torch.randn(m, 3, generator=gen(seed + 1), dtype=F64)
    weights = 0.5 + torch.rand(m, generator=gen(seed + 2), dtype=F64)
    return theta, target, weights


def _design(layer: KBMapLayer, theta, target, weights, prior):
    """Row-weighted design and residual target of ``min Σ w_j ||W_j G - P_j||² + λ||G - G0||²``."""
    w = layer.features(theta).detach().to(F64)
    r = target - w @ prior
    sq = weights.sqrt()[:, None]
    return w * sq, r * sq


def _solve_tol(w: torch.Tensor, r: torch.Tensor, g: torch.Tensor, lam: float = 0.0) -> float:
    """Two backward-stable solves of ``min ||W G - R||² + λ||G||²`` agree to twice the forward
    error ``κ u (||G|| + κ ||res|| / ||W||)`` (numerics.lstsq_residual); with λ > 0 the
    reference solves the normal equations, condition ``(s_max² + λ) / (s_min² + λ)``. Singular
    values at the default cut-off count as zero (their directions are not solved)."""
    s = torch.linalg.svdvals(w)
    s = s[s > torch.finfo(F64).eps * max(w.shape) * s[0]]
    kappa = float((s[0] ** 2 + lam) / (s[-1] ** 2 + lam)) if lam > 0 else float(s[0] / s[-1])
    res = float((w @ g - r).norm())
    return 2 * numerics.lstsq_residual(kappa, float(g.norm()), res, float(s[0]))


def _fit_g(w: torch.Tensor, r: torch.Tensor, lam: float) -> torch.Tensor:
    n = w.shape[1]
    if lam == 0.0:
        return torch.linalg.lstsq(w, r, driver="gelsd").solution
    return torch.linalg.solve(w.mT @ w + lam * torch.eye(n, dtype=F64), w.mT @ r)


def brute_gcv(w: torch.Tensor, r: torch.Tensor, lam: float) -> float:
    m, n = w.shape
    if lam == 0.0:
        hat = w @ torch.linalg.pinv(w)
    else:
        hat = w @ torch.linalg.solve(w.mT @ w + lam * torch.eye(n, dtype=F64), w.mT)
    res = r - hat @ r
    return float(m * (res**2).sum() / (m - torch.trace(hat)) ** 2)


def brute_loo(w: torch.Tensor, r: torch.Tensor, lam: float) -> float:
    m = w.shape[0]
    errs = []
    for j in range(m):  # refit without sample j, predict it
        keep = torch.arange(m) != j
        g = _fit_g(w[keep], r[keep], lam)
        errs.append(float(((w[j] @ g - r[j]) ** 2).sum()))
    return sum(errs) / m


def _grid(w: torch.Tensor) -> list[float]:
    smax2 = float(torch.linalg.eigvalsh(w.mT @ w).max())  # s_max² without an SVD
    return [0.0] + [smax2 * 10.0 ** (-30 + 30 * k / (N_GRID - 1)) for k in range(N_GRID)]


@pytest.mark.parametrize("mode", ["auto", "gcv", "loo"])
@pytest.mark.parametrize("weighted", [False, True])
def test_chosen_ridge_is_the_brute_force_minimum(mode: str, weighted: bool) -> None:
    theta, target, weights = _noisy_problem(seed=3 if weighted else 0)
    layer = KBMapLayer("RR", 3, dtype=F64)
    prior = (
        0.01 * torch.randn(9, 3, generator=gen(7), dtype=F64)
        if weighted
        else torch.zeros(9, 3, dtype=F64)
    )
    if not weighted:
        weights = torch.ones_like(weights)
    rep = layer.fit_exact(
        theta,
        target,
        ridge=mode,
        prior=prior if weighted else None,
        sample_weight=weights if weighted else None,
    )
    w, r = _design(layer, theta, target, weights, prior)
    score = brute_loo if mode == "loo" else brute_gcv
    lams = _grid(w)
    scores = [score(w, r, lam) for lam in lams]
    i = min(range(len(lams)), key=scores.__getitem__)
    # the test problem is what it claims: an interior minimum that is clearly a minimum
    assert 2 <= i <= N_GRID - 2, i
    assert scores[i] < 0.99 * scores[0]
    assert scores[i] < 0.99 * min(scores[i - 3], scores[i + 3])
    lam = rep.ridge
    assert rep.ridge_mode == ("loo" if mode == "loo" else "gcv")
    assert lams[i - 1] * (1 - 1e-9) <= lam <= lams[i + 1] * (1 + 1e-9), (lams[i], lam)
    assert score(w, r, lam) <= scores[i] * (1 + 1e-9)
    lo, hi = math.log10(lams[i - 1]), math.log10(lams[i + 1])
    fine = [10.0 ** (lo + (hi - lo) * k / 20) for k in range(21)]
    assert min(abs(math.log10(lam) - math.log10(f)) for f in fine) < 1e-9, "not a refinement point"
    assert score(w, r, lam) <= min(score(w, r, f) for f in fine) * (1 + 1e-9)
    # and the written control net is the ridge solution at that λ (explicit solve)
    delta = _fit_g(w, r, lam)
    ref = prior + delta
    assert torch.allclose(
        layer.control_net.detach(), ref, rtol=0, atol=_solve_tol(w, r, delta, lam)
    )
    # the report's effective degrees of freedom is tr H at that λ
    hat_tr = torch.trace(
        w @ torch.linalg.solve(w.mT @ w + lam * torch.eye(9, dtype=F64), w.mT)
    ).item()
    # tr H from the SVD against a normal-equations solve: relative κ(WᵀW + λ) u
    s = torch.linalg.svdvals(w)
    kappa_ne = float((s[0] ** 2 + lam) / (s[-1] ** 2 + lam))
    assert math.isclose(rep.effective_dof, hat_tr, rel_tol=numerics.lstsq(kappa_ne, 1.0))


@pytest.mark.parametrize("mode", ["auto", "loo"])
def test_noise_free_data_choose_lambda_zero_and_stay_exact(mode: str) -> None:
    # λ = 0 is a candidate: with exact data its score is round-off and nothing beats it by
    # more than round-off (which may pick a negligible λ > 0)
    theta = box(30, 2, 1.0, gen(5))
    target = dh_fk(theta, **PAPER_2R)[..., :3, 3]
    layer = KBMapLayer("RR", 3, dtype=F64)
    rep = layer.fit_exact(theta, target, ridge=mode)
    w, r = _design(layer, theta, target, torch.ones(30, dtype=F64), torch.zeros(9, 3, dtype=F64))
    score = brute_loo if mode == "loo" else brute_gcv
    assert score(w, r, 0.0) < 1e-20
    assert rep.ridge <= 1e-12 * _grid(w)[-1]
    test = box(200, 2, math.pi, gen(6))
    err = (layer(test).detach() - dh_fk(test, **PAPER_2R)[..., :3, 3]).norm(dim=-1).max()
    # a zero-residual fit's forward error carried to the test points (√3: a 3-vector's norm)
    bound = numerics.fit_error(rep.condition_number, layer.features(test), layer.control_net)
    assert float(err) <= math.sqrt(3.0) * bound


def test_column_weights_and_wrong_weights() -> None:
    theta, target, weights = _noisy_problem(seed=11)
    a, b = KBMapLayer("RR", 3, dtype=F64), KBMapLayer("RR", 3, dtype=F64)
    a.fit_exact(theta, target, ridge="auto", sample_weight=weights)
    b.fit_exact(theta, target, ridge="auto", sample_weight=weights[:, None])  # (m, 1) accepted
    assert torch.equal(a.control_net, b.control_net)
    # float32 weights are used as given, in float64 (not square-rooted in float32)
    w32 = weights.float()
    a.fit_exact(theta, target, ridge=1e-3, sample_weight=w32)
    b.fit_exact(theta, target, ridge=1e-3, sample_weight=w32.double())
    wd, rd = _design(b, theta, target, w32.double(), torch.zeros(9, 3, dtype=F64))
    tol = _solve_tol(wd, rd, b.control_net.detach(), 1e-3)  # one system solved twice
    assert torch.allclose(a.control_net, b.control_net, rtol=0, atol=tol)
    layer = KBMapLayer("RR", 3, dtype=F64)
    for bad in (weights[:-1], weights[:, None].expand(-1, 2), weights[None, :]):
        with pytest.raises(ValueError, match=r"^sample_weight: expected shape \(40,\)"):
            layer.fit_exact(theta, target, sample_weight=bad)
    bad = weights.clone()
    bad[3] = float("nan")
    with pytest.raises(ValueError, match="^sample_weight"):
        layer.fit_exact(theta, target, sample_weight=bad)
    bad[3] = -1.0
    with pytest.raises(ValueError, match="^sample_weight: weights must be non-negative$"):
        layer.fit_exact(theta, target, sample_weight=bad)
    with pytest.raises(ValueError, match="^sample_weight: all weights are zero$"):
        layer.fit_exact(theta, target, sample_weight=torch.zeros(40, dtype=F64))
    with pytest.raises(TypeError, match="sample_weight"):
        layer.fit_exact(theta, target, sample_weight=torch.ones(40, dtype=torch.long))


def test_select_ridge_cut_off_defaults_and_zero_matrix() -> None:
    from kbmap_torch.fit import select_ridge

    q, _ = torch.linalg.qr(torch.randn(30, 4, generator=gen(1), dtype=F64))
    r = torch.randn(30, 2, generator=gen(2), dtype=F64)
    s = torch.tensor([2.0, 1.0, 0.5, 0.1], dtype=F64)
    # the default cut-off is 0 (keep every non-zero singular value)
    assert select_ridge(q, s, r)[0] == select_ridge(q, s, r, rcond=0.0)[0]
    # singular values at or below rcond · s_max are dropped: the same as not passing them
    dropped = select_ridge(q, s, r, rcond=0.25)  # 0.5 = 0.25 · 2 exactly: dropped
    kept = select_ridge(q[:, :2], s[:2], r)
    assert dropped[0] == kept[0] and torch.equal(dropped[1], kept[1])
    assert select_ridge(q, s, r, rcond=0.2)[0] == select_ridge(q[:, :3], s[:3], r)[0]
    # an exactly zero singular value counts as zero with the default cut-off
    s0 = torch.tensor([2.0, 1.0, 0.5, 0.0], dtype=F64)
    lam0, sc0 = select_ridge(q, s0, r)
    assert lam0 == select_ridge(q[:, :3], s0[:3], r)[0] and torch.isfinite(sc0).all()
    for zero in (torch.zeros(4, dtype=F64), torch.zeros(0, dtype=F64)):
        with pytest.raises(ValueError, match="^cannot choose a ridge: the feature matrix is zero"):
            select_ridge(q[:, : zero.numel()], zero, r)


def test_fit_report_str() -> None:
    from kbmap_torch.fit import FitReport

    kw = dict(
        n_samples=40,
        num_control_points=9,
        rank=9,
        condition_number=280.0,
        ridge=0.0125,
        ridge_mode="gcv",
        train_rmse=0.001234,
        train_max_error=0.5,
        effective_dof=7.5,
    )
    text = (
        "FitReport(m=40, N=9, rank=9, cond=280, ridge=0.0125 (gcv), "
        "train_rmse=0.00123, train_max=0.5"
    )
    assert str(FitReport(underdetermined=False, **kw)) == text + ")"  # type: ignore[arg-type]
    assert str(FitReport(underdetermined=True, **kw)) == text + ", UNDERDETERMINED)"  # type: ignore[arg-type]


def _svd_design(s: list[float], m: int = 30, seed: int = 0) -> torch.Tensor:
    """``W = U diag(s) Vᵀ (m, len(s))`` with random orthonormal ``U``, ``V``."""
    n = len(s)
    u, _ = torch.linalg.qr(torch.randn(m, n, generator=gen(seed), dtype=F64))
    v, _ = torch.linalg.qr(torch.randn(n, n, generator=gen(seed + 1), dtype=F64))
    return u @ torch.diag(torch.tensor(s, dtype=F64)) @ v.mT


def test_solve_least_squares_defaults_and_dtypes() -> None:
    from kbmap_torch.fit import solve_least_squares

    w = torch.randn(30, 6, generator=gen(0), dtype=F64)
    t = torch.randn(30, 2, generator=gen(1), dtype=F64)
    g, rep = solve_least_squares(w, t)  # ridge=0, gelsd
    assert torch.allclose(g, torch.linalg.pinv(w) @ t, rtol=0, atol=_solve_tol(w, t, g))
    assert rep.ridge == 0.0 and rep.ridge_mode == "fixed" and rep.rank == 6
    assert math.isfinite(rep.condition_number)  # gelsd computes it; gelsy would not
    _, rep_fixed = solve_least_squares(w, t, ridge=0.1)
    assert rep_fixed.ridge_mode == "fixed"
    # float32 inputs are solved in float64
    w32, t32 = w.float(), t.float()
    g32, _ = solve_least_squares(w32, t32)
    g64, _ = solve_least_squares(w32.double(), t32.double())
    tol = _solve_tol(w32.double(), t32.double(), g64)  # the same float64 system solved twice
    assert g32.dtype == F64 and torch.allclose(g32, g64, rtol=0, atol=tol)
    prior = 0.1 * torch.randn(6, 2, generator=gen(2), dtype=F64)
    gp32, _ = solve_least_squares(w, t, ridge=0.1, prior=prior.float())
    gp64, _ = solve_least_squares(w, t, ridge=0.1, prior=prior.float().double())
    tol = _solve_tol(w, t - w @ prior.float().double(), gp64 - prior.float().double(), 0.1)
    assert torch.allclose(gp32, gp64, rtol=0, atol=tol)
    with pytest.raises(ValueError, match="^cannot fit from 0 samples$"):
        solve_least_squares(w[:0], t[:0])
    with pytest.warns(UserWarning, match="underdetermined"):
        g1, rep1 = solve_least_squares(w[:1], t[:1])  # one sample is a (poor) fit, not an error
    # the minimum-norm solution interpolates its one sample: a 6-term dot product's rounding
    tol = numerics.roundoff(float((w[:1].abs() @ g1.abs()).max()) + float(t[:1].abs().max()), 6)
    assert rep1.rank == 1 and torch.allclose(w[:1] @ g1, t[:1], rtol=0, atol=tol)


def test_rank_cut_off_default_and_explicit() -> None:
    from kbmap_torch.fit import solve_least_squares

    # one exactly zero singular value next to a large s_max: the default cut-off
    # eps · max(m, N) · s_max drops it (its computed value is ~eps · s_max, not 0)
    w = _svd_design([1e3, 1.0, 0.5, 0.2, 0.1, 0.0])
    t = torch.randn(30, 2, generator=gen(3), dtype=F64)
    ref = torch.linalg.pinv(w, rtol=1e-10) @ t  # minimum-norm solution on the rank-5 part
    for ridge in (0.0, "auto"):
        with pytest.warns(UserWarning, match="underdetermined"):
            g, rep = solve_least_squares(w, t, ridge=ridge)
        assert rep.rank == 5
        if rep.ridge == 0.0:  # both solve the rank-5 part (condition 1e4)
            assert torch.allclose(g, ref, rtol=0, atol=_solve_tol(w, t, ref))
        assert float(g.norm()) < 10 * float(ref.norm())  # no 1/s blow-up on the zero direction
    # exact data in W's range: "auto" keeps λ = 0, and the zero direction stays at zero
    t_exact = w @ torch.randn(6, 2, generator=gen(4), dtype=F64)
    with pytest.warns(UserWarning, match="underdetermined"):
        g, rep = solve_least_squares(w, t_exact, ridge="auto")
    assert rep.ridge == 0.0 and rep.rank == 5 and rep.effective_dof == 5.0
    ref = torch.linalg.pinv(w, rtol=1e-10) @ t_exact
    assert torch.allclose(g, ref, rtol=0, atol=_solve_tol(w, t_exact, ref))
    # an explicit rcond is used: 0.3 · s_max cuts everything but s_max
    with pytest.warns(UserWarning, match="underdetermined"):
        _, rep = solve_least_squares(w, t, rcond=0.3)
    assert rep.rank == 1
    # a tiny but real singular value (1e-16 relative) is below the default cut-off too
    with pytest.warns(UserWarning, match="underdetermined"):
        _, rep = solve_least_squares(_svd_design([1.0, 1.0, 1.0, 1.0, 1.0, 1e-16]), t)
    assert rep.rank == 5


def test_auto_ridge_is_exactly_zero_for_exact_data_and_warnings_point_at_the_caller() -> None:
    theta = box(30, 2, 1.0, gen(5))
    target = dh_fk(theta, **PAPER_2R)[..., :3, 3]
    rep = KBMapLayer("RR", 3, dtype=F64).fit_exact(theta, target, ridge="auto")
    assert rep.ridge == 0.0 and rep.effective_dof == 9.0
    with pytest.warns(UserWarning, match=r"rank 9: no residual degrees of freedom") as rec:
        KBMapLayer("RR", 3, dtype=F64).fit_exact(theta[:9], target[:9], ridge="auto")
    assert [r.category for r in rec.list] == [UserWarning]
    first = rec.list[0].filename
    with pytest.warns(UserWarning, match="underdetermined") as rec:
        KBMapLayer("RR", 3, dtype=F64).fit_exact(theta[:5], target[:5])
    # stacklevel: the warning points at the user's call, not into the library (not checked
    # under mutmut, whose trampolines add a stack frame to every library call)
    if "MUTANT_UNDER_TEST" not in os.environ:
        assert first == __file__ and rec.list[0].filename == __file__


def test_float32_joint_values_are_fitted_in_float64() -> None:
    # the exact features are computed in float64 whatever theta's dtype (a float32 feature
    # matrix would cost ~7 digits of a fit that is otherwise exact to round-off)
    theta, target, _ = _noisy_problem(seed=13)
    th32 = theta.float()
    a, b = KBMapLayer("RR", 3, dtype=F64), KBMapLayer("RR", 3, dtype=F64)
    a.fit_exact(th32, target)
    b.fit_exact(th32.double(), target)
    wd = b.features(th32.double()).detach()
    tol = _solve_tol(wd, target, b.control_net.detach())  # one float64 system solved twice
    assert torch.allclose(a.control_net, b.control_net, rtol=0, atol=tol)


def test_bad_sample_weight_type_names_the_argument() -> None:
    # mutation scan: the argument name passed to as_float_tensor was not pinned
    layer = KBMapLayer("RR", 3, dtype=F64)
    theta, target, _ = _noisy_problem(m=12)
    with pytest.raises((TypeError, ValueError), match=r"^sample_weight: "):
        layer.fit_exact(theta, target, sample_weight="heavy")  # type: ignore[arg-type]


def test_non_finite_inputs_name_the_matrix_the_count_and_the_first_eight_rows() -> None:
    # mutation scan: the row cap (8) and both matrices' names were not pinned
    from kbmap_torch.fit import solve_least_squares

    w = torch.randn(12, 4, generator=gen(3), dtype=torch.float64)
    p = torch.randn(12, 2, generator=gen(4), dtype=torch.float64)
    bad = p.clone()
    bad[[0, 2, 3, 4, 5, 6, 7, 8, 10], 1] = math.nan
    bad[2, 0] = math.inf
    with pytest.raises(
        ValueError,
        match=r"^target holds 10 NaN/inf value\(s\), in rows \[0, 2, 3, 4, 5, 6, 7, 8\], \.\.\. "
        r"\(9 rows\): every target must be a finite number$",
    ):
        solve_least_squares(w, bad)
    bad = p.clone()
    bad[[1, 3], 0] = math.nan
    with pytest.raises(ValueError, match=r"^target holds 2 NaN/inf value\(s\), in rows \[1, 3\]: "):
        solve_least_squares(w, bad)
    ww = w.clone()
    ww[5, 2] = -math.inf
    with pytest.raises(
        ValueError,
        match=r"^the feature matrix W holds 1 NaN/inf value\(s\), in rows \[5\]: the basis cannot "
        r"represent these inputs \(joint values far outside a prismatic joint's limits, or an "
        r"unusable basis parameter\)$",
    ):
        solve_least_squares(ww, p)
