"""``fit_exact(prior=...)``: what the prior may be, and that it is used in float64.

Mutation scan (issue 16): ``KBMapLayer._prior_net``'s checks survived (a prior layer of
another layout, a float32 prior layer or tensor, a NaN prior, the argument names in the
messages). The ground truth for the regularised fit is the stacked least-squares problem
``[W; √λ I] G = [P; √λ G_prior]`` solved in the test.
"""

from __future__ import annotations

import math

import numerics
import pytest
import torch
from reference import PAPER_2R, box, dh_fk

from kbmap_torch import KBMapLayer

F64 = torch.float64


def gen(seed: int) -> torch.Generator:
    return torch.Generator().manual_seed(seed)


def _data(m: int = 30) -> tuple[torch.Tensor, torch.Tensor]:
    theta = box(m, 2, 1.0, gen(3))
    target = dh_fk(theta, **PAPER_2R)[..., :3, 3]
    return theta, target + 0.01 * torch.randn(m, 3, generator=gen(4), dtype=F64)


def _reference(theta: torch.Tensor, target: torch.Tensor, lam: float, prior: torch.Tensor):
    w = KBMapLayer("RR", 3, dtype=F64).features(theta, dtype=F64)
    a = torch.cat([w, math.sqrt(lam) * torch.eye(w.shape[1], dtype=F64)])
    b = torch.cat([target, math.sqrt(lam) * prior])
    return torch.linalg.lstsq(a, b, driver="gelsd").solution


@pytest.mark.parametrize("kind", ["tensor", "float32 tensor", "list", "layer", "float32 layer"])
def test_every_form_of_prior_is_used_in_float64(kind: str) -> None:
    theta, target = _data()
    # a prior exactly representable in float32, so every form means the same numbers
    prior = (0.3 * torch.randn(9, 3, generator=gen(5), dtype=F64)).float().double()
    lam = 0.5
    ref = _reference(theta, target, lam, prior)
    if kind == "tensor":
        given: object = prior.clone().requires_grad_(True)
    elif kind == "float32 tensor":
        given = prior.float()
    elif kind == "list":
        given = prior.tolist()
    else:
        given = KBMapLayer("RR", 3, dtype=F64 if kind == "layer" else torch.float32)
        with torch.no_grad():
            given.control_net.copy_(prior)
    layer = KBMapLayer("RR", 3, dtype=F64)
    rep = layer.fit_exact(theta, target, ridge=lam, prior=given)  # type: ignore[arg-type]
    # the library's solve and the stacked reference: two backward-stable solves of one ridge
    # problem (condition of the stacked matrix, a real residual: noise and ridge)
    w = KBMapLayer("RR", 3, dtype=F64).features(theta, dtype=F64)
    a = torch.cat([w, math.sqrt(lam) * torch.eye(w.shape[1], dtype=F64)])
    b = torch.cat([target, math.sqrt(lam) * prior])
    s = torch.linalg.svdvals(a)
    res = float((a @ ref - b).norm())
    tol = 2 * numerics.lstsq_residual(float(s[0] / s[-1]), float(ref.norm()), res, float(s[0]))
    torch.testing.assert_close(layer.control_net.detach(), ref, rtol=0, atol=tol)
    assert rep.ridge == lam
    # the prior is pulled toward: a huge λ returns the prior itself
    layer.fit_exact(theta, target, ridge=1e12, prior=given)  # type: ignore[arg-type]
    # not rounding: the ridge's pull leaves G - G_prior = (WᵀW + λ)⁻¹ Wᵀ (P - W G_prior), at
    # most ‖Wᵀ (P - W G_prior)‖ / λ (entrywise below its norm); 2x for the solve's rounding
    pull = float((w.mT @ (target - w @ prior)).norm()) / 1e12
    torch.testing.assert_close(layer.control_net.detach(), prior, rtol=0, atol=2 * pull)


def test_bad_priors_are_named() -> None:
    theta, target = _data()
    layer = KBMapLayer("RR", 3, dtype=F64)
    with pytest.raises(ValueError, match=r"prior layer has another layout \(.*'RRR'.*\) than"):
        layer.fit_exact(theta, target, prior=KBMapLayer("RRR", 3, dtype=F64))
    with pytest.raises(ValueError, match="prior layer has another layout"):
        layer.fit_exact(theta, target, prior=KBMapLayer("RR", 12, dtype=F64))
    with pytest.raises(ValueError, match=r"prior: expected shape \(9, 3\), got \(9, 2\)"):
        layer.fit_exact(theta, target, prior=torch.zeros(9, 2, dtype=F64))
    bad = torch.zeros(9, 3, dtype=F64)
    bad[2, 1] = math.nan
    with pytest.raises(ValueError, match=r"prior: contains 1 NaN/inf"):
        layer.fit_exact(theta, target, prior=bad)
    with pytest.raises((ValueError, TypeError), match=r"^prior: expected"):
        layer.fit_exact(theta, target, prior="zeros")  # type: ignore[arg-type]
    # a refused prior leaves the layer alone
    assert float(layer.control_net.detach().abs().max()) == 0.0


def test_prismatic_limits_keep_float64_values_in_every_spelling() -> None:
    # mutation scan: a float32 parse of the (m, 2) / flat spellings (0.1 -> 0.10000000149) survived
    want = ((0.1, 0.3), (-0.7, 1.9))
    for spelling in (
        [[0.1, 0.3], [-0.7, 1.9]],
        [0.1, 0.3, -0.7, 1.9],
        ((0.1, 0.3), (-0.7, 1.9)),
        {2: (0.1, 0.3), 3: (-0.7, 1.9)},
    ):
        layer = KBMapLayer("RRPP", 3, prismatic_limits=spelling)
        assert layer.prismatic_limits == want, spelling
