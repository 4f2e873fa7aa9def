"""Online learners: the contract beyond what tests/test_online.py pins (issue 16 mutation scan).

Float32 inputs are learned in float64 (the same result as float64 inputs of the same values),
the documented defaults are the defaults, the update counter counts, the covariance cap holds
the trace at the cap, the batch update returns each sample's own a-priori error, and bad input
names the argument. References: the batch ridge fit / explicit loops written here.
"""

from __future__ import annotations

import math

import numerics
import pytest
import torch
from reference import PAPER_2R, box, dh_fk

from kbmap_torch import KBMapLayer
from kbmap_torch.online import RecursiveLeastSquares, minibatch_nlms, nlms_update

F64 = torch.float64


def gen(seed: int) -> torch.Generator:
    return torch.Generator().manual_seed(seed)


def _data(m: int = 40, seed: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
    theta = box(m, 2, 1.0, gen(seed))
    return theta, dh_fk(theta, **PAPER_2R)[..., :3, 3]


def _model() -> KBMapLayer:
    layer = KBMapLayer("RR", 3, dtype=F64)
    with torch.no_grad():
        layer.control_net.normal_(generator=gen(9)).mul_(0.01)
    return layer


def test_float32_samples_are_learned_in_float64() -> None:
    theta, target = _data()
    t32, p32 = theta.float(), target.float()
    t64, p64 = t32.double(), p32.double()
    for learn in (
        lambda m, t, p: nlms_update(m, t, p),
        lambda m, t, p: minibatch_nlms(m, t, p, block_size=9, repeats=3),
        lambda m, t, p: RecursiveLeastSquares(m).update(t, p),
        lambda m, t, p: torch.stack(
            [RecursiveLeastSquares(m).update(t[j], p[j]) for j in range(3)]
        ),
    ):
        a, b = _model(), _model()
        ea, eb = learn(a, t32, p32), learn(b, t64, p64)
        assert ea.dtype == F64
        # the same float64 values either way: at most the rounding of one run against another
        # (the RLS bound covers the NLMS contractions, whose gain is below 1, too)
        tol, _, _ = numerics.rls_tolerances(a.features(t64), p64, 1e-6, net=a.control_net)
        assert torch.allclose(ea, eb, rtol=0, atol=tol)
        assert torch.allclose(a.control_net, b.control_net, rtol=0, atol=tol)


def test_documented_defaults() -> None:
    theta, target = _data()
    a, b = _model(), _model()
    minibatch_nlms(a, theta, target)
    minibatch_nlms(b, theta, target, block_size=27, repeats=10, mu0=0.5)
    assert torch.equal(a.control_net, b.control_net)
    a, b = _model(), _model()
    ra, rb = RecursiveLeastSquares(a), RecursiveLeastSquares(b, prior_strength=1e-6)
    assert ra.prior_strength == 1e-6 and ra.forgetting == 1.0
    assert ra.max_covariance_trace == 9 / 1e-6  # N / δ
    ra.update(theta, target)
    rb.update(theta, target)
    assert torch.equal(ra.control_net, rb.control_net)


def test_rls_batch_errors_and_update_count() -> None:
    theta, target = _data(12)
    model = _model()
    ref_model = _model()
    rls, ref = RecursiveLeastSquares(model), RecursiveLeastSquares(ref_model)
    errors = rls.update(theta, target)
    one_by_one = torch.stack([ref.update(theta[j], target[j]) for j in range(12)])
    tol, _, _ = numerics.rls_tolerances(model.features(theta), target, 1e-6, net=rls.control_net)
    assert torch.allclose(errors, one_by_one, rtol=0, atol=tol)
    # and each is the a-priori error of its own sample (one product of N = 9 terms)
    first = _model()(theta[0]).detach() - target[0]
    assert torch.allclose(errors[0], first, rtol=0, atol=numerics.roundoff(1.0, ops=9))
    assert rls.n_updates == 12 and ref.n_updates == 12
    rls.update(theta[0], target[0])
    assert rls.n_updates == 13
    rls.reset()
    assert rls.n_updates == 0


def test_covariance_cap_holds_the_trace_at_the_cap() -> None:
    theta = box(60, 2, math.radians(5), gen(3))
    target = dh_fk(theta, **PAPER_2R)[..., :3, 3]
    cap = 50.0
    rls = RecursiveLeastSquares(
        _model(), forgetting=0.9, prior_strength=1.0, max_covariance_trace=cap
    )
    for j in range(60):
        rls.update(theta[j], target[j])
        tr = float(rls.covariance.trace())
        assert tr <= cap * (1 + 1e-9)
    assert tr == pytest.approx(cap, rel=1e-9)  # the cap binds: held at the cap, not below it
    # a cap below 1 is a valid cap
    RecursiveLeastSquares(_model(), max_covariance_trace=0.5)
    for bad in (0.0, -1.0, math.nan):
        with pytest.raises(ValueError, match="^max_covariance_trace must be > 0"):
            RecursiveLeastSquares(_model(), max_covariance_trace=bad)


def test_bad_input_names_the_argument() -> None:
    theta, target = _data(5)
    model = _model()
    with pytest.raises(ValueError, match=r"^mu0 must lie in \(0, 2\).*, got 2\.0$"):
        nlms_update(model, theta, target, mu0=2.0)
    with pytest.raises(ValueError, match=r"^mu0 must be a float in \(0, 2\), got 'big'$"):
        nlms_update(model, theta, target, mu0="big")  # type: ignore[arg-type]
    with pytest.raises(
        TypeError,
        match=r"^model: expected a KBMapLayer \(a module linear in its control net, with "
        r"control_net, features, joint_bases, joint_types, basis_matrix\), got str$",
    ):
        nlms_update("model", theta, target)  # type: ignore[arg-type]
    for name in ("block_size", "repeats"):
        with pytest.raises(ValueError, match=f"^{name} must be a positive int, got 0$"):
            minibatch_nlms(model, theta, target, **{name: 0})  # type: ignore[arg-type]
    bad_t, bad_p = theta.clone(), target.clone()
    bad_t[1, 0], bad_p[2, 1] = math.nan, math.inf
    for learn in (nlms_update, lambda m, t, p: RecursiveLeastSquares(m).update(t, p)):
        with pytest.raises(ValueError, match="^theta"):
            learn(model, bad_t, target)
        with pytest.raises(ValueError, match="^target"):
            learn(model, theta, bad_p)
        with pytest.raises(TypeError, match="^theta"):
            learn(model, theta.long(), target)
        with pytest.raises(TypeError, match="^target"):
            learn(model, theta, target.long())
    rls = RecursiveLeastSquares(model)
    with pytest.raises(ValueError, match="^theta/target: contain NaN/inf values$"):
        rls.update(bad_t[1], target[1])


def test_rls_trace_is_recomputed_exactly_every_4096_updates() -> None:
    # The O(N) trace recurrence drifts; every _TRACE_REFRESH = 4096 updates trace(P) is
    # recomputed (from S in the square-root form) (mutation scan: only the deselected 10^5-update test reached this).
    # Here the tracked trace is corrupted on purpose after the first update: it must stay
    # wrong through update 4095 and be exact again at update 4096.
    from kbmap_torch import online

    assert online._TRACE_REFRESH == 4096
    model = KBMapLayer("R", 3, dtype=torch.float64)
    n = 4096
    theta = box(n, 1, math.pi, torch.Generator().manual_seed(5))
    target = torch.cat([torch.cos(theta), torch.sin(theta), 0.1 * theta], dim=-1)
    # the square-root form (the covariance form also re-reads the trace at every fold:
    # test_rls_kernel.py)
    rls = RecursiveLeastSquares(
        model, forgetting=0.999, prior_strength=1.0, max_covariance_trace=1e9, backend="potter"
    )
    rls.update(theta[0], target[0])
    rls._trace *= 1.5

    def exact() -> float:
        return float(rls.covariance.trace())

    rls.update(theta[1 : n - 1], target[1 : n - 1])
    assert rls.n_updates == n - 1
    assert abs(rls._trace - exact()) > 0.1 * exact()  # still off: no refresh before 4096
    rls.update(theta[n - 1], target[n - 1])
    assert rls.n_updates == n
    assert abs(rls._trace - exact()) <= 1e-12 * exact()  # refreshed


def test_nlms_refuses_an_overflowing_update_and_leaves_the_model_alone() -> None:
    # mutation scan: nlms_update's write-back without its NaN/inf check survived
    theta, target = _data(4)
    model = _model()
    before = model.control_net.detach().clone()
    huge = torch.full_like(target, 1e308)
    huge[1] = -1e308  # the second update overshoots past the float64 range
    with pytest.raises(
        ValueError, match=r"^the update overflowed: .*the model was left unchanged$"
    ):
        nlms_update(model, theta, huge)
    assert torch.equal(model.control_net.detach(), before)
