"""Joint limits as the IK solvers use them: the counts, masks and sampling ranges, pinned.

Mutation scan (issue 16): ``JointLimits.violations`` and ``at_bound`` were only ever given
joints well inside or far outside their limits, so ``<`` vs ``<=``, ``+ tol`` vs ``- tol`` and
``&`` vs ``|`` all survived. Here joints sit exactly on, just inside and just outside a bound,
with and without a tolerance, next to continuous joints (never at a bound, never violating).
The expected values are written out by hand from the documented rules.

Also: the small-problem loop (ik/_small.py) against the general loop with non-default
position / orientation weights (every other test used 1 and 1, so a cost ``Σ e² / w`` instead
of ``Σ w e²`` survived), and the weights themselves.
"""

from __future__ import annotations

import functools
import math

import pytest
import torch
from learned import fast_and_general

from kbmap_torch import KBMapLayer
from kbmap_torch.ik import DampedLeastSquaresIK, JointLimits, Stopping
from kbmap_torch.robots import load

F64 = torch.float64


def _limits() -> JointLimits:
    # joint 0: revolute [-1, 2]; 1: continuous (span 2π); 2: prismatic [0, 0.5];
    # 3: revolute typed continuous although its limits are narrow
    lo = torch.tensor([-1.0, -math.pi, 0.0, -0.5], dtype=F64)
    hi = torch.tensor([2.0, math.pi, 0.5, 0.5], dtype=F64)
    return JointLimits((lo, hi), 4, ["revolute", "revolute", "prismatic", "continuous"])


def test_wrap_mask_and_clamp_bounds() -> None:
    lim = _limits()
    assert lim.wrap.tolist() == [False, True, False, True]
    assert lim.clamp_lo.tolist() == [-1.0, -math.inf, 0.0, -math.inf]
    assert lim.clamp_hi.tolist() == [2.0, math.inf, 0.5, math.inf]
    # "on a bound" tolerance: 1e3 eps * max(span, 1) (round-off of a clamp, nothing more)
    eps = torch.finfo(F64).eps
    torch.testing.assert_close(
        lim.bound_tol,
        torch.tensor([3e3 * eps, 2e3 * math.pi * eps, 1e3 * eps, 1e3 * eps], dtype=F64),
        rtol=1e-12,
        atol=0,
    )
    assert lim.bounded


def test_violations_counts_joints_strictly_outside_and_skips_continuous_ones() -> None:
    lim = _limits()
    q = torch.tensor(
        [
            [-1.0, 0.0, 0.0, 0.0],  # exactly on the lower bounds: no violation
            [2.0, 0.0, 0.5, 0.0],  # exactly on the upper bounds: no violation
            [-1.0 - 1e-12, 0.0, 0.25, 0.0],  # just below: one
            [2.0 + 1e-12, 10.0, 0.6, 3.0],  # above (continuous joints far out do not count)
            [-3.0, -10.0, -0.1, -3.0],  # two below
            [0.5, 0.0, 0.25, 0.0],  # inside
        ],
        dtype=F64,
    )
    assert lim.violations(q).tolist() == [0, 0, 1, 2, 2, 0]
    # with a tolerance: a joint within tol of its limit is not a violation, beyond it is
    q_tol = torch.tensor(
        [
            [-1.05, 0.0, 0.55, 0.0],  # both within 0.1
            [-1.15, 0.0, 0.65, 0.0],  # both beyond 0.1
            [-1.15, 0.0, 0.55, 0.0],  # one beyond
        ],
        dtype=F64,
    )
    assert lim.violations(q_tol, tol=0.1).tolist() == [0, 2, 1]
    assert lim.violations(q_tol).tolist() == [2, 2, 2]
    assert lim.violations(q[0]).shape == ()


def test_at_bound_is_on_a_bound_to_round_off_only() -> None:
    lim = _limits()
    tol = lim.bound_tol
    q = torch.stack(
        [
            lim.clamp_lo.nan_to_num(neginf=0.0),  # on the lower bounds
            lim.clamp_hi.nan_to_num(posinf=0.0),  # on the upper bounds
            torch.tensor([-1.0, 0.0, 0.0, 0.0], dtype=F64) + 0.5 * tol,  # within tol
            torch.tensor([2.0, 0.0, 0.5, 0.0], dtype=F64) - 0.5 * tol,
            torch.tensor([-1.0, 0.0, 0.0, 0.0], dtype=F64) + 4 * tol,  # beyond tol
            torch.tensor([2.0, 0.0, 0.5, 0.0], dtype=F64) - 4 * tol,
            torch.tensor([0.5, math.pi, 0.25, -math.pi], dtype=F64),  # inside / continuous
        ]
    )
    got = lim.at_bound(q)
    on = [True, False, True, False]
    off = [False, False, False, False]
    assert got.tolist() == [on, on, on, on, off, off, off]
    assert got.dtype == torch.bool and got.shape == (7, 4)


def test_sampling_ranges_for_infinite_and_continuous_limits() -> None:
    inf = math.inf
    lo = torch.tensor([-inf, 1.0, -inf, -inf, 0.0], dtype=F64)
    hi = torch.tensor([2.0, inf, inf, inf, 1.0], dtype=F64)
    lim = JointLimits((lo, hi), 5, ["prismatic", "prismatic", "prismatic", "revolute", "revolute"])
    # prismatic: infinite bound -> other bound -/+ 1, both infinite -> [-1, 1]; a revolute with
    # infinite limits is continuous around 0; a narrow revolute is sampled in its limits
    assert lim._sample_lo.tolist() == [1.0, 1.0, -1.0, -math.pi, 0.0]
    assert (lim._sample_lo + lim._sample_span).tolist() == [2.0, 2.0, 1.0, math.pi, 1.0]
    assert lim.wrap.tolist() == [False, False, False, True, False]
    q = lim.sample((20000,), torch.Generator().manual_seed(0))
    assert q.shape == (20000, 5) and q.dtype == F64
    torch.testing.assert_close(q.min(0).values, lim._sample_lo, rtol=0, atol=1e-3)
    torch.testing.assert_close(
        q.max(0).values, lim._sample_lo + lim._sample_span, rtol=0, atol=1e-3
    )
    # centres: finite mid-point, one-sided: bound ± π, none: 0
    assert lim.centre.tolist() == [2.0 - math.pi, 1.0 + math.pi, 0.0, 0.0, 0.5]


def test_project_wraps_around_the_centre_and_clamps_the_rest() -> None:
    lo = torch.tensor([0.0, -1.0], dtype=F64)
    hi = torch.tensor([2 * math.pi, 1.0], dtype=F64)
    lim = JointLimits((lo, hi), 2)  # joint 0 spans a full turn: continuous, centre π
    q = torch.tensor([[-0.5, -3.0], [7.0, 3.0], [math.pi, 0.5]], dtype=F64)
    want = torch.tensor(
        [[2 * math.pi - 0.5, -1.0], [7.0 - 2 * math.pi, 1.0], [math.pi, 0.5]], dtype=F64
    )
    torch.testing.assert_close(lim.project(q), want, rtol=0, atol=1e-15)
    # wrapped into [c - π, c + π) = [0, 2π)
    assert float(lim.project(torch.tensor([2 * math.pi, 0.0], dtype=F64))[0]) == 0.0


@pytest.mark.parametrize(
    ("limits", "match"),
    [
        ((torch.zeros(3), torch.ones(2)), r"expected lower and upper of shape \(3,\)"),
        ((torch.ones(3), torch.zeros(3)), r"need lower < upper, violated for joints \[0, 1, 2\]"),
        ((torch.tensor([0.0, math.nan, 0.0]), torch.ones(3)), "contains NaN"),
        (torch.zeros(3, 3), r"expected \(d, 2\), got \(3, 3\)"),
        (3, "expected a \\(lower, upper\\) pair .* got int"),
        (None, "joint_limits is required"),
    ],
)
def test_bad_limits_are_named(limits: object, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        JointLimits(limits, 3)


def test_bad_joint_types_are_named() -> None:
    lim = (torch.zeros(2), torch.ones(2))
    with pytest.raises(ValueError, match="joint_types: expected 2 entries, got 3"):
        JointLimits(lim, 2, ["revolute"] * 3)
    with pytest.raises(ValueError, match=r"joint_types: unknown types \['spherical'\]"):
        JointLimits(lim, 2, ["revolute", "spherical"])
    # case-insensitive types
    assert JointLimits(lim, 2, ["PRISMATIC", "Revolute"]).joint_types == ("prismatic", "revolute")


# Built once per process, not per pytest session (as in test_ik.py): scripts/mutation.py forks
# each mutant's test run from a process that already ran them. Built by robots / layer / fit
# code only, which the "ik" mutation group does not mutate.
@functools.cache
def _arm6():
    return load("paper_6r")


@functools.cache
def _pose6() -> KBMapLayer:
    arm6 = _arm6()
    g = torch.Generator().manual_seed(0)
    theta = arm6.lower + (arm6.upper - arm6.lower) * torch.rand(1100, 6, generator=g, dtype=F64)
    model = KBMapLayer.from_robot(arm6, "pose", dtype=F64)
    model.fit_exact(theta, arm6.pose_features(theta))
    return model


@pytest.fixture(scope="module")
def arm6():
    return _arm6()


@pytest.fixture(scope="module")
def pose6(arm6) -> KBMapLayer:
    return _pose6()


def test_task_weights(arm6, pose6) -> None:
    solver = DampedLeastSquaresIK(
        pose6, joint_limits=arm6, position_weight=2.5, orientation_weight=0.3
    )
    task = solver.task(arm6.fk(torch.zeros(2, 6, dtype=F64)))
    assert task.weight_geometric.tolist() == [2.5] * 3 + [0.3] * 3
    assert task.weight.tolist() == [2.5] * 3 + [0.15] * 9
    pos = solver.task(torch.zeros(2, 3, dtype=F64))
    assert pos.weight_geometric.tolist() == [2.5] * 3 and pos.weight.tolist() == [2.5] * 3


@pytest.mark.parametrize(("n", "warm"), [(1, True), (1, False), (2, True)])
def test_small_path_matches_the_general_loop_with_unequal_weights(arm6, pose6, n, warm) -> None:
    kw = {
        "position_weight": 4.0,
        "orientation_weight": 0.05,
        "num_restarts": 6,
        "seed": 3,
        "stopping": Stopping(max_iterations=40),
    }
    fast, general = fast_and_general(pose6, arm6, **kw)
    g = torch.Generator().manual_seed(11)
    q_true = arm6.lower + (arm6.upper - arm6.lower) * torch.rand(n, 6, generator=g, dtype=F64)
    target = arm6.fk(q_true)
    q0 = (q_true + 0.3).clamp(arm6.lower, arm6.upper) if warm else None
    a, b = fast.solve(target, q0), general.solve(target, q0)
    assert torch.equal(a.converged, b.converged) and bool(a.converged.all())
    torch.testing.assert_close(a.q, b.q, rtol=0, atol=1e-9)
    if not warm:  # cold: every restart runs the same iteration (warm: the others are skipped)
        assert torch.equal(a.converged_all, b.converged_all)
        assert a.iterations == b.iterations
        torch.testing.assert_close(a.q_all, b.q_all, rtol=0, atol=1e-9)


@pytest.mark.parametrize("case", ["far", "out_of_reach", "on_bounds", "one_joint_far"])
def test_single_warm_start_matches_the_general_loop_in_hard_cases(arm6, pose6, case) -> None:
    # The one-row warm-start loop (Python-scalar damping and counters) on starts that need
    # rejected steps, damping increases, stalls, the bound-holding re-solve and the iteration
    # limit: the same trajectory, iteration count and failure count as the general loop
    # (mutation scan: tracking tests converge in a few accepted steps, so a rejected step
    # that decreased the damping, `break` for `continue`, or `it - 1` survived).
    kw = {"num_restarts": 1, "seed": 3, "stopping": Stopping(max_iterations=25)}
    fast, general = fast_and_general(pose6, arm6, **kw)
    g = torch.Generator().manual_seed(5)
    q = arm6.lower + (arm6.upper - arm6.lower) * torch.rand(1, 6, generator=g, dtype=F64)
    target = arm6.fk(q)
    if case == "far":
        q0 = (q + 1.5).clamp(arm6.lower, arm6.upper)
    elif case == "out_of_reach":
        target = target.clone()
        target[:, :3, 3] *= 5.0
        q0 = q
    elif case == "on_bounds":
        q0 = arm6.upper[None].clone()
    else:
        q0 = q.clone()
        q0[:, 1] += 2.5
        q0 = q0.clamp(arm6.lower, arm6.upper)
    a, b = fast.solve(target, q0), general.solve(target, q0)
    assert torch.equal(a.converged_all, b.converged_all)
    assert a.iterations == b.iterations and a.linear_solve_failures == b.linear_solve_failures
    torch.testing.assert_close(a.q_all, b.q_all, rtol=0, atol=1e-9)
    assert a.iterations > 5  # steps were rejected and the damping raised on the way


def test_messages_name_the_argument(arm6, pose6) -> None:
    # mutation scan: the argument names in these messages ("XXpos_tolXX", "XXq0XX", the pose
    # model's form of the targets message) were not pinned
    for kw, msg in (
        ({"pos_tol": -1.0}, r"^pos_tol must be a positive finite float, got -1\.0$"),
        ({"rot_tol": math.nan}, r"^rot_tol must be a positive finite float, got nan$"),
        ({"num_restarts": 0}, r"^num_restarts must be a positive int, got 0$"),
    ):
        with pytest.raises(ValueError, match=msg):
            DampedLeastSquaresIK(pose6, joint_limits=arm6, **kw)
    solver = DampedLeastSquaresIK(pose6, joint_limits=arm6)
    with pytest.raises(
        ValueError,
        match=r"^targets: expected \(\.\.\., 3\) positions or \(\.\.\., 4, 4\) poses, got shape "
        r"\(2, 5\)$",
    ):
        solver.solve(torch.zeros(2, 5, dtype=F64))
    target = arm6.fk(torch.zeros(2, 6, dtype=F64))
    with pytest.raises(TypeError, match=r"^q0: expected a tensor or array of floats, got str$"):
        solver.solve(target, q0="abc")
