"""The compiled single-sample RLS step (`kbmap_torch/_ext/_rls_kernel.c`) against the numpy step.

Ground truths: the learner's numpy step (``backend="numpy"``; itself tested against the
literal step, an independent Potter recursion and the batch fit in test_online.py and
test_blas.py), the literal step on the materialised ``P`` (``backend="reference"``), and the
batch ridge fit. The lower triangle of ``P_b`` is NaN wherever only the upper one may be read.

The extension is optional (no C compiler at install, or the source tree on ``PYTHONPATH``):
without it these tests skip, except the check that `make test` built it
(``KBMAP_REQUIRE_COMPILED_STEP=1``, set by the Makefile) and the numpy fallback's own test.
"""

from __future__ import annotations

import math
import os

import numerics
import numpy as np
import pytest
import torch
from reference import box

from kbmap_torch import KBMapLayer, RecursiveLeastSquares, _blas
from kbmap_torch import online as online_mod
from kbmap_torch.online import compiled_step_available

F64 = torch.float64
pytestmark = pytest.mark.skipif(not _blas.available(), reason="scipy / threadpoolctl missing")
needs_kernel = pytest.mark.skipif(
    not compiled_step_available(),
    reason="the optional C extension kbmap_torch._ext._rls_kernel is not built here (no C "
    "compiler at install, or the source tree on PYTHONPATH): the numpy step runs instead",
)


def gen(seed: int) -> torch.Generator:
    return torch.Generator().manual_seed(seed)


def _pair(
    joints: str, seed: int = 4, ref_backend: str = "numpy", **kw
) -> tuple[RecursiveLeastSquares, RecursiveLeastSquares]:
    """(compiled, reference) learners on two identical models with a random prior net."""
    models = [KBMapLayer(joints, 3, dtype=F64) for _ in range(2)]
    with torch.no_grad():
        models[0].control_net.normal_(0.0, 0.3, generator=gen(seed))
    models[1].load_state_dict(models[0].state_dict())
    fast = RecursiveLeastSquares(models[0], **kw, backend="compiled")
    ref = RecursiveLeastSquares(models[1], **kw, backend=ref_backend)
    assert fast._kernel is not None and ref._kernel is None
    return fast, ref


def _state(r: RecursiveLeastSquares) -> tuple:
    return (
        r.control_net,
        r.model.control_net.detach().clone(),
        r.covariance,
        r._trace,
        r.n_updates,
        r._pending,
    )


def _assert_same(before: tuple, after: tuple) -> None:
    for a, b in zip(before, after, strict=True):
        assert torch.equal(a, b) if isinstance(a, torch.Tensor) else a == b


def test_the_compiled_step_is_built_here() -> None:
    # `make test` installs with a C compiler and sets KBMAP_REQUIRE_COMPILED_STEP=1: a silently
    # missing build would leave every other test here skipped. Elsewhere it is optional.
    if os.environ.get("KBMAP_REQUIRE_COMPILED_STEP") != "1" and not compiled_step_available():
        pytest.skip("the compiled step is not built here (optional; `make test` requires it)")
    assert compiled_step_available(), "make test: the C extension _rls_kernel was not built"
    assert RecursiveLeastSquares(KBMapLayer("RR", 3, dtype=F64))._kernel is not None
    # λ < 1 without a cap runs the square-root form, which has no compiled step
    sqrt = RecursiveLeastSquares(
        KBMapLayer("RR", 3, dtype=F64), forgetting=0.98, max_covariance_trace=math.inf
    )
    assert sqrt._sqrt_form and sqrt._kernel is None


@pytest.mark.parametrize("joints", ["RRRR", "RPRR"])  # the kernel's own row; a row copied in
@pytest.mark.parametrize(("forgetting", "cap"), [(1.0, None), (0.97, None), (0.999, 50.0)])
@needs_kernel
def test_compiled_step_equals_the_numpy_step(joints: str, forgetting: float, cap: float | None) -> None:  # fmt: skip
    # 150 samples cross four folds (every 32); the cap binds for (0.97, N/δ) and (0.999, 50).
    kw = dict(forgetting=forgetting, prior_strength=1e-3, max_covariance_trace=cap)
    fast, ref = _pair(joints, **kw)
    n = fast.model.num_control_points
    fast._m.numpy()[np.tril_indices(n, -1)] = np.nan  # the kernel never reads below
    theta = box(150, 4, 1.2, gen(5))
    big = torch.randn(3, 150, generator=gen(6), dtype=F64)  # targets as strided columns
    errs = [(fast.update(theta[j], big[:, j]), ref.update(theta[j], big[:, j])) for j in range(150)]
    sf, sr = _state(fast), _state(ref)
    tol, tol_p, _ = numerics.rls_tolerances(
        fast.model.features(theta), big.T, 1e-3, forgetting, net=sf[0]
    )
    for ef, er in errs:
        torch.testing.assert_close(ef, er, rtol=0, atol=tol)
    for a, b, t in zip(sf[:3], sr[:3], (tol, tol, tol_p), strict=True):
        torch.testing.assert_close(a, b, rtol=0, atol=t)
    assert sf[3] == pytest.approx(sr[3], abs=n * tol_p) and sf[4:] == sr[4:]  # trace: N entries
    torch.testing.assert_close(sf[1], sf[0], rtol=0, atol=0)  # the model holds the state
    cov = sf[2]
    assert torch.isfinite(cov).all() and torch.equal(cov, cov.T)


@needs_kernel
def test_compiled_step_equals_the_literal_step_and_the_batch_fit() -> None:
    # the literal step on the materialised P (an instance-level `_step` takes every sample)
    fast, lit = _pair("RRR", ref_backend="reference", prior_strength=1e-2)
    theta = box(80, 3, 2.5, gen(8))
    target = torch.randn(80, 3, generator=gen(9), dtype=F64)
    errs = [(fast.update(theta[j], target[j]), lit.update(theta[j], target[j])) for j in range(80)]
    tol, _, kappa = numerics.rls_tolerances(
        fast.model.features(theta), target, 1e-2, net=fast.control_net
    )
    for ef, el in errs:
        torch.testing.assert_close(ef, el, rtol=0, atol=tol)
    torch.testing.assert_close(fast.control_net, lit.control_net, rtol=0, atol=tol)
    # λ = 1: the exact ridge fit toward the prior of everything seen (the batch solve adds its
    # own least-squares error, κ(P) being that of its normal equations)
    model = KBMapLayer("RRR", 3, dtype=F64)
    model.fit_exact(theta, target, ridge=1e-2, prior=fast.prior)
    tol_fit = tol + numerics.lstsq(kappa, float(fast.control_net.abs().max()))
    torch.testing.assert_close(fast.control_net, model.control_net.detach(), rtol=0, atol=tol_fit)


@needs_kernel
def test_a_refused_step_changes_nothing_and_says_why() -> None:
    theta = box(40, 3, 1.0, gen(10))
    target = torch.randn(40, 3, generator=gen(11), dtype=F64)
    fast, ref = _pair("RRR")
    for j in range(37):  # pending rows in use, past one fold
        fast.update(theta[j], target[j])
        ref.update(theta[j], target[j])
    for r in (fast, ref):
        before = _state(r)
        bad_t, bad_p = theta[37].clone(), target[37].clone()
        bad_t[1], bad_p[2] = math.nan, math.inf
        for t, p in ((bad_t, target[37]), (theta[37], bad_p)):
            with pytest.raises(ValueError, match=r"^theta/target: contain NaN/inf values$"):
                r.update(t, p)
        _assert_same(before, _state(r))
    # lost definiteness: a P_b with a negative diagonal (as round-off could leave it)
    msgs = []
    for r in (fast, ref):
        r._flush()
        r._m.diagonal().mul_(-1.0)
        before = _state(r)
        with pytest.raises(FloatingPointError, match="lost definiteness") as info:
            r.update(theta[38], target[38])
        msgs.append(str(info.value).split("(")[0])
        _assert_same(before, _state(r))
    assert msgs[0] == msgs[1]
    # overflow: a prior so weak that α = λ + wᵀPw passes 1e150
    for r in _pair("RRR", prior_strength=1e-160):
        before = _state(r)
        with pytest.raises(FloatingPointError, match="the covariance overflowed"):
            r.update(theta[0], target[0])
        _assert_same(before, _state(r))


@needs_kernel
def test_the_tracked_trace_is_exact_at_every_fold() -> None:
    # The O(N) recurrence cancels badly under wind-up (25% off after 3000 updates was measured
    # on a 5-joint map): the covariance form re-reads the exact trace at every fold.
    rls = RecursiveLeastSquares(
        KBMapLayer("RRR", 3, dtype=F64), forgetting=0.99, max_covariance_trace=1e12
    )
    assert rls._track_trace and rls._rank == 27
    theta = box(60, 3, 1.0, gen(12))
    target = torch.randn(60, 3, generator=gen(13), dtype=F64)
    rls.update(theta[0], target[0])
    rls._trace *= 1.5  # corrupted: wrong until the fold at update 27, exact after it
    rls.update(theta[1:26], target[1:26])
    # trace(σ (P_b - Uᵀ U)) without folding (reading `covariance` folds, which re-reads it)
    exact = rls._sigma * (np.trace(rls._mn) - float((rls._un[: rls._pending] ** 2).sum()))
    assert abs(rls._trace - exact) > 0.1 * exact
    rls.update(theta[26], target[26])
    assert rls.n_updates == 27 and rls._pending == 0
    # the O(N) trace re-read at the fold is the sum of N stored diagonal entries
    assert rls._trace == pytest.approx(
        float(rls.covariance.trace()), rel=numerics.roundoff(1.0, ops=27)
    )


@needs_kernel
def test_a_non_contiguous_net_is_written_back_too() -> None:
    model = KBMapLayer("RRR", 3, dtype=F64)
    model.control_net = torch.nn.Parameter(torch.zeros(3, 27, dtype=F64).T)  # (27, 3) strided
    rls = RecursiveLeastSquares(model, prior_strength=1e-2)
    assert rls._wb is None  # the general write-back, not the kernel's
    theta = box(5, 3, 1.0, gen(16))
    for j in range(5):
        rls.update(theta[j], torch.ones(3, dtype=F64))
    torch.testing.assert_close(model.control_net.detach(), rls.control_net, rtol=0, atol=0)


def test_without_the_extension_the_numpy_step_runs(monkeypatch: pytest.MonkeyPatch) -> None:
    theta = box(40, 3, 1.0, gen(14))
    target = torch.randn(40, 3, generator=gen(15), dtype=F64)
    fast = RecursiveLeastSquares(KBMapLayer("RRR", 3, dtype=F64), prior_strength=1e-2)
    monkeypatch.setattr(online_mod, "_rls_kernel", None)
    assert not compiled_step_available()
    slow = RecursiveLeastSquares(KBMapLayer("RRR", 3, dtype=F64), prior_strength=1e-2)
    assert slow._kernel is None
    errs = [(fast.update(theta[j], target[j]), slow.update(theta[j], target[j])) for j in range(40)]
    tol, _, _ = numerics.rls_tolerances(
        fast.model.features(theta), target, 1e-2, net=fast.control_net
    )
    for ef, es in errs:
        torch.testing.assert_close(ef, es, rtol=0, atol=tol)
    torch.testing.assert_close(fast.control_net, slow.control_net, rtol=0, atol=tol)


@needs_kernel
def test_the_stepper_refuses_buffers_and_arguments_it_cannot_use() -> None:
    from kbmap_torch._ext import _rls_kernel

    caps = _blas.capsules("dsymv", "dgemv")
    assert caps is not None
    n = 9

    def bufs(**over):
        b = dict(
            pb=np.eye(n), u=np.zeros((4, n)), net=np.zeros((3, n)), e=np.zeros(3),
            g=np.zeros(n), w=np.zeros(n), basis=np.eye(3),
        )  # fmt: skip
        b.update(over)
        return b

    st = _rls_kernel.Stepper(**bufs(), forgetting=1.0, dsymv=caps[0], dgemv=caps[1])
    for over, msg in (
        (dict(pb=np.eye(n, dtype=np.float32)), "pb must be a 2-d float64"),
        (dict(u=np.zeros((n, 4)).T), "u must be a writable C-contiguous float64"),
        (dict(net=np.zeros((3, n + 1))), "expected pb"),
        (dict(g=np.zeros(n - 1)), "expected pb"),
        (dict(basis=np.eye(2)), "basis must be"),
        (
            dict(
                pb=np.eye(8), u=np.zeros((4, 8)), net=np.zeros((3, 8)), g=np.zeros(8), w=np.zeros(8)
            ),
            "3\\*\\*n_joints",
        ),  # fmt: skip
    ):
        with pytest.raises(ValueError, match=msg):
            _rls_kernel.Stepper(**bufs(**over), forgetting=1.0, dsymv=caps[0], dgemv=caps[1])
    ro = np.zeros(3)
    ro.flags.writeable = False
    with pytest.raises(ValueError, match="e must be a writable"):
        _rls_kernel.Stepper(**bufs(e=ro), forgetting=1.0, dsymv=caps[0], dgemv=caps[1])
    with pytest.raises(TypeError, match="dsymv must be a PyCapsule"):
        _rls_kernel.Stepper(**bufs(), forgetting=1.0, dsymv=None, dgemv=caps[1])
    with pytest.raises(ValueError, match="forgetting"):
        _rls_kernel.Stepper(**bufs(), forgetting=1.5, dsymv=caps[0], dgemv=caps[1])
    th, p = np.zeros(2), np.zeros(3)
    for args, exc, msg in (
        ((np.zeros(3), p, 0, 1.0, None), ValueError, r"theta must be a \(2,\)"),
        ((th, np.zeros(3, dtype=np.float32), 0, 1.0, None), ValueError, "target must be a"),
        ((th, p, 4, 1.0, None), ValueError, "pending count 4 outside"),
        ((th, p, 0, 0.0, None), ValueError, "sigma must be"),
        ((th, p, 0, 1.0, np.zeros((3, n))), ValueError, r"param must be \(N, out\)"),
        ((th, p, 0), TypeError, "takes 5 arguments"),
    ):
        with pytest.raises(exc, match=msg):
            st.step(*args)
    assert st.step(th, p, 0, 1.0, np.zeros((n, 3)))[0] == _rls_kernel.ST_OK
    w = np.ones(n)
    bare = _rls_kernel.Stepper(**bufs(basis=None, w=w), forgetting=1.0, dsymv=caps[0], dgemv=caps[1])  # fmt: skip
    with pytest.raises(ValueError, match="has no basis"):
        bare.step(th, p, 0, 1.0, None)
    assert bare.step_row(p, 0, 1.0, None)[0] == _rls_kernel.ST_OK
    w[3] = math.nan  # a non-finite row given to step_row is refused before anything changes
    assert bare.step_row(p, 1, 1.0, None)[0] == _rls_kernel.ST_THETA
