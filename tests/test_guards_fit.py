"""The λ that ``fit_exact(ridge="auto" | "gcv" | "loo")`` chooses, against brute force.

Issue 16: a GCV that picked a λ three grid points away from the minimum passed every test.
Here the scores are computed from scratch (no code shared with kbmap_torch/fit.py): for each λ
an explicit solve of the normal equations gives the hat matrix ``H = W (WᵀW + λI)⁻¹ Wᵀ``, the
GCV score is ``m ||(I - H) P||² / (m - tr H)²`` and the leave-one-out score refits without each
sample in turn. The candidates are the documented ones: λ = 0 and ``s_max² · 10^k`` for 81
values of ``k`` evenly spaced in ``[-30, 0]``, then a refinement between the best point's two
neighbours. So the chosen λ must lie between those neighbours and score no worse than the best
grid point.
"""

from __future__ import annotations

import math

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
    # and the written control net is the ridge solution at that λ (explicit solve)
    ref = prior + _fit_g(w, r, lam)
    assert torch.allclose(layer.control_net.detach(), ref, atol=1e-9)
    # the report's effective degrees of freedom is tr H at that λ
    hat_tr = torch.trace(
        w @ torch.linalg.solve(w.mT @ w + lam * torch.eye(9, dtype=F64), w.mT)
    ).item()
    assert math.isclose(rep.effective_dof, hat_tr, rel_tol=1e-9)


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
    assert float(err) <= 1e-10
