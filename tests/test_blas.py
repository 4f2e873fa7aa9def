"""The symmetric BLAS kernels (`kbmap_torch._blas`) and the RLS step that uses them.

Ground truths: dense numpy products of the full symmetric matrix, and the RLS's torch route
(``torch.mv`` over all of ``P``), itself tested against the literal step and the batch fit in
test_online.py. The lower triangle is filled with NaN wherever only the upper one may be read.
"""

from __future__ import annotations

import math

import numerics
import numpy as np
import pytest
import torch
from reference import box
from threadpoolctl import threadpool_info

from kbmap_torch import KBMapLayer, RecursiveLeastSquares, _blas

F64 = torch.float64
pytestmark = pytest.mark.skipif(not _blas.available(), reason="scipy / threadpoolctl missing")


def gen(seed: int) -> torch.Generator:
    return torch.Generator().manual_seed(seed)


def _sym(n: int, seed: int) -> np.ndarray:
    a = np.random.default_rng(seed).standard_normal((n, n))
    return a + a.T


def _nan_below(a: np.ndarray) -> np.ndarray:
    p = a.copy()
    p[np.tril_indices(a.shape[0], -1)] = np.nan
    return p


@pytest.mark.parametrize("n", [1, 7, 243])
def test_symv_upper_reads_only_the_upper_triangle(n: int) -> None:
    a = _sym(n, n)
    p = _nan_below(a)
    w = np.random.default_rng(1).standard_normal(n)
    out = np.full(n, np.nan)
    with _blas.blas_threads():
        res = _blas.symv_upper(p, w, out)
    assert res is out
    # a dot product of n terms in another order: γ_n on the sum of |a_ij w_j|
    tol = numerics.roundoff(float((np.abs(a) @ np.abs(w)).max()), ops=n)
    np.testing.assert_allclose(out, a @ w, rtol=0, atol=tol)


def test_syrk_upper_updates_the_upper_triangle_in_place() -> None:
    n, r = 50, 6
    a = _sym(n, 2)
    u = np.random.default_rng(3).standard_normal((r, n))
    p = _nan_below(a)
    with _blas.blas_threads():
        _blas.syrk_upper(p, u, -0.7, 1.3)
    want = 1.3 * a - 0.7 * (u.T @ u)
    iu = np.triu_indices(n)
    # r products and two scalings per entry, on terms of |1.3 a| + |0.7 uᵀu|
    tol = numerics.roundoff(
        float((1.3 * np.abs(a) + 0.7 * np.abs(u).T @ np.abs(u)).max()), ops=r + 2
    )
    np.testing.assert_allclose(p[iu], want[iu], rtol=0, atol=tol)
    assert np.isnan(p[np.tril_indices(n, -1)]).all()  # never written
    full = _blas.mirror_upper(torch.from_numpy(p))
    torch.testing.assert_close(full, torch.from_numpy(want), rtol=0, atol=tol)
    assert torch.equal(full, full.T)  # exactly symmetric


def test_kernels_refuse_arrays_they_cannot_use() -> None:
    p = np.eye(4)
    with pytest.raises(ValueError, match="C-contiguous float64"):
        _blas.symv_upper(p.astype(np.float32), np.ones(4), np.empty(4))
    with pytest.raises(ValueError, match="C-contiguous float64"):
        _blas.symv_upper(np.asfortranarray(_sym(4, 0))[:, :], np.ones(4), np.empty(4))
    with pytest.raises(ValueError, match=r"w \(4,\)"):
        _blas.symv_upper(p, np.ones(3), np.empty(4))
    with pytest.raises(ValueError, match=r"\(r, 4\)"):
        _blas.syrk_upper(p, np.ones((2, 5)), 1.0, 1.0)


def _blas_counts() -> list[int]:
    return [int(i["num_threads"]) for i in threadpool_info() if i["user_api"] == "blas"]


def test_blas_threads_follows_torch_and_restores() -> None:
    before = _blas_counts()
    old = torch.get_num_threads()
    try:
        for n in (1, 2):
            torch.set_num_threads(n)
            with _blas.blas_threads():
                assert set(_blas_counts()) == {n}
            assert _blas_counts() == before
    finally:
        torch.set_num_threads(old)


@pytest.mark.parametrize(("forgetting", "cap"), [(1.0, None), (0.97, None), (0.999, 50.0)])
def test_rls_symmetric_route_equals_the_literal_step_on_the_full_matrix(
    forgetting: float, cap: float | None
) -> None:
    # 150 samples cross four folds (every 32); the single-sample and the batch path both run.
    kw = dict(forgetting=forgetting, prior_strength=1e-3, max_covariance_trace=cap)
    models = [KBMapLayer("RRRR", 3, dtype=F64) for _ in range(2)]
    with torch.no_grad():
        models[0].control_net.copy_(0.3 * torch.randn(81, 3, generator=gen(4), dtype=F64))
    models[1].load_state_dict(models[0].state_dict())
    fast = RecursiveLeastSquares(models[0], **kw)
    # the literal step on the materialised (full, mirrored) P: torch's addr_ on all N² entries
    ref = RecursiveLeastSquares(models[1], **kw, backend="reference")
    assert not fast._sqrt_form and not ref._sqrt_form
    fast._m.numpy()[np.tril_indices(81, -1)] = np.nan  # the route never reads below
    theta = box(150, 4, 1.2, gen(5))
    target = torch.randn(150, 3, generator=gen(6), dtype=F64)
    errs = [(fast.update(theta[j], target[j]), ref.update(theta[j], target[j])) for j in range(100)]
    errs.append((fast.update(theta[100:], target[100:]), ref.update(theta[100:], target[100:])))
    tol, tol_p, _ = numerics.rls_tolerances(
        models[0].features(theta), target, 1e-3, forgetting, net=fast.control_net
    )
    for ef, er in errs:
        torch.testing.assert_close(ef, er, rtol=0, atol=tol)
    torch.testing.assert_close(fast.control_net, ref.control_net, rtol=0, atol=tol)
    torch.testing.assert_close(models[0].control_net, models[1].control_net, rtol=0, atol=tol)
    cov = fast.covariance
    assert torch.isfinite(cov).all() and torch.equal(cov, cov.T)
    torch.testing.assert_close(cov, ref.covariance, rtol=0, atol=tol_p)
    assert fast._trace == pytest.approx(ref._trace, abs=81 * tol_p)  # the sum of N entries


def test_rls_write_back_keeps_autograd_honest_and_follows_a_replaced_net() -> None:
    model = KBMapLayer("RRR", 3, dtype=F64)
    rls = RecursiveLeastSquares(model)
    theta = box(3, 3, 1.0, gen(7))
    out = (model.control_net**2).sum()  # a graph that saved the net
    v0 = model.control_net._version
    rls.update(theta[0], torch.ones(3, dtype=F64))
    assert model.control_net._version > v0
    with pytest.raises(RuntimeError, match="modified by an inplace operation"):
        out.backward()
    torch.testing.assert_close(model.control_net.detach(), rls.control_net, rtol=0, atol=0)
    # a new Parameter object (load_state_dict keeps it; assignment replaces it): written too
    model.control_net = torch.nn.Parameter(torch.zeros(27, 3, dtype=F64))
    rls.update(theta[1], torch.ones(3, dtype=F64))
    torch.testing.assert_close(model.control_net.detach(), rls.control_net, rtol=0, atol=0)
    # conversions swap the storage under the same Parameter: every update still lands in the model
    for conv in (torch.nn.Module.float, torch.nn.Module.double):
        conv(model)
        rls.update(theta[2], torch.ones(3, dtype=F64))
        torch.testing.assert_close(
            model.control_net.detach().double(), rls.control_net, rtol=0, atol=1e-6
        )
    assert model.control_net.dtype == F64
    rls.update(theta[0], torch.zeros(3, dtype=F64))
    torch.testing.assert_close(model.control_net.detach(), rls.control_net, rtol=0, atol=0)
    # a float32 model takes the copy_ write-back
    m32 = KBMapLayer("RRR", 3)
    r32 = RecursiveLeastSquares(m32)
    assert r32._wb is None
    r32.update(theta[2].float(), torch.ones(3))
    torch.testing.assert_close(m32.control_net.detach(), r32.control_net.float(), rtol=0, atol=0)
    assert math.isfinite(float(m32.control_net.detach().abs().sum()))
