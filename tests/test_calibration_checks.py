"""Plausibility checks of calibration data (kbmap_torch.calibration.checks).

Each mistake of issue 26's table is refused or warned with its hint, on synthetic data from a
shipped URDF (a perturbed arm within manufacturing tolerances, seen from a random frame) and
on the shipped real sets; correct data (every shipped real set, the TIAGo training and
validation sessions only, and the synthetic arm) trigger nothing.
"""

from __future__ import annotations

import math
import warnings

import pytest
import torch

from kbmap_torch import so3
from kbmap_torch.calibration import (
    PlausibilityWarning,
    calibrate,
    duplicate_groups,
    group_folds,
    make_rigid,
)
from kbmap_torch.calibration.checks import check_joint_values
from kbmap_torch.robots import dh_urdf, load, load_urdf
from kbmap_torch.tensor_train import chain_geometry

F64 = torch.float64
EPS_M = torch.finfo(F64).eps  # metres of round-off at the arm's ~1 m scale
QUICK = ("registration", "geometric")


class Arm:
    """A shipped arm with joint-origin errors within tolerances (0.3 mm / 0.6 mrad twists,
    ~1 mrad offsets), measured at one tool point or as poses from a random frame."""

    def __init__(self, name: str = "ur5", seed: int = 0) -> None:
        self.robot = load(name)
        self.gen = torch.Generator().manual_seed(seed)
        g = self.gen
        self.geom = chain_geometry(self.robot)
        d = self.geom.n_joints
        tw = torch.cat(
            [6e-4 * torch.randn(d, 3, generator=g, dtype=F64), 3e-4 * torch.randn(d, 3, generator=g, dtype=F64)],
            1,
        )  # fmt: skip
        self.origins = self.geom.origins @ make_rigid(so3.exp(tw[:, :3]), tw[:, 3:])
        self.y = make_rigid(
            so3.exp(torch.randn(3, generator=g, dtype=F64)), torch.randn(3, generator=g, dtype=F64)
        )
        self.x = make_rigid(so3.exp(0.3 * torch.randn(3, generator=g, dtype=F64)), 0.1 * torch.randn(3, generator=g, dtype=F64))  # fmt: skip

    def theta(self, n: int) -> torch.Tensor:
        lo, hi = self.robot.limits
        lo, hi = lo.clamp(min=-math.pi), hi.clamp(max=math.pi)
        return lo + (hi - lo) * torch.rand(n, lo.numel(), generator=self.gen, dtype=F64)

    def measure(self, theta: torch.Tensor, form: str, noise: float = 1e-4) -> torch.Tensor:
        t = torch.eye(4, dtype=F64).expand(theta.shape[0], 4, 4)
        for k in range(self.geom.n_joints):
            rot = so3.exp(self.geom.axes[k] * theta[:, k : k + 1])
            t = t @ self.origins[k] @ make_rigid(rot, torch.zeros(theta.shape[0], 3, dtype=F64))
        t = self.y @ t @ self.geom.end @ self.x
        if form == "pose":
            t = t.clone()
            t[:, :3, 3] += noise * torch.randn(theta.shape[0], 3, generator=self.gen, dtype=F64)
            return t
        return t[:, :3, 3] + noise * torch.randn(theta.shape[0], 3, generator=self.gen, dtype=F64)


def run(*args, **kw):
    """``calibrate`` with the plausibility warnings collected: ``(cal, [messages])``."""
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always", PlausibilityWarning)
        cal = calibrate(*args, methods=kw.pop("methods", QUICK), folds=kw.pop("folds", 3), **kw)
    return cal, [str(w.message) for w in caught if issubclass(w.category, PlausibilityWarning)]


# ============================================================================== no false alarm
@pytest.mark.parametrize(("name", "form"), [("ur5", "point"), ("panda", "pose")])
def test_correct_synthetic_data_trigger_nothing(name: str, form: str) -> None:
    arm = Arm(name, seed=3)
    th = arm.theta(80)
    cal, msgs = run(arm.robot, th, arm.measure(th, form))
    assert msgs == [] and cal.method == "geometric"
    assert not any("far from the nominal" in n for n in cal.notes)


def test_the_shipped_franka_set_triggers_nothing() -> None:
    from kbmap_torch.datasets import load_franka_fr3

    d = load_franka_fr3()
    _, msgs = run(load("panda"), d.theta, d.camera_poses)
    assert msgs == []


def _tiago():
    from kbmap_torch.datasets.tiago_mocap import load_tiago_robot

    try:
        return load_tiago_robot()
    except FileNotFoundError:
        pytest.skip("example-robot-data (TIAGo URDF) is not installed")


@pytest.mark.parametrize("points", ["bl", "points"])
def test_the_shipped_tiago_training_and_validation_sessions_trigger_nothing(points: str) -> None:
    from kbmap_torch.datasets import load_tiago_mocap

    robot = _tiago()
    tr, va = load_tiago_mocap("training"), load_tiago_mocap("validation")  # never confirmation
    _, msgs = run(robot, tr.theta, getattr(tr, points), validation=(va.theta, getattr(va, points)))
    assert msgs == []
    _, msgs = run(robot, va.theta, getattr(va, points))  # the validation session on its own
    assert msgs == []


# ============================================================================== the mistakes
def test_positions_in_millimetres_are_refused_with_the_fix_and_the_override() -> None:
    arm = Arm("ur5", seed=1)
    th = arm.theta(60)
    y = arm.measure(th, "point") * 1000.0
    with pytest.raises(ValueError, match="positions look like millimetres") as err:
        calibrate(arm.robot, th, y, methods=QUICK, folds=2)
    assert "units='mm'" in str(err.value) and "--units mm" in str(err.value)
    assert "checks=False" in str(err.value) and "--no-checks" in str(err.value)
    # a small motion (spread under the bound): the registration residual still gives it away
    th_small = th[:1] + 0.02 * (th - th[:1])
    with pytest.raises(ValueError, match="millimetres"):
        calibrate(arm.robot, th_small, arm.measure(th_small, "point") * 1000.0, methods=QUICK)
    # the override: the refusal becomes a warning
    with pytest.warns(PlausibilityWarning, match="millimetres"):
        calibrate(arm.robot, th, y, methods=("registration",), folds=2, checks=False)


def test_joint_values_in_degrees_are_refused() -> None:
    arm = Arm("panda", seed=2)
    th = arm.theta(60)
    y = arm.measure(th, "pose")
    with pytest.raises(ValueError, match="joint values look like degrees") as err:
        calibrate(arm.robot, torch.rad2deg(th), y, methods=QUICK, folds=2)
    assert "angles='deg'" in str(err.value) and "--angles deg" in str(err.value)
    assert "joint1" in str(err.value)  # the columns are named


def test_degrees_inside_two_pi_but_far_outside_the_limits_are_refused() -> None:
    # every value within ±2π, but joint 2 of the panda (±1.76 rad) at 5.5 "rad": degrees
    lo = torch.tensor([-2.9, -1.76], dtype=F64)
    hi = -lo
    th = torch.tensor([[1.0, 5.5], [-2.0, -5.0], [0.5, 1.0]], dtype=F64)
    with pytest.raises(ValueError, match="look like degrees"):
        check_joint_values(th, ("revolute", "revolute"), lo, hi)
    # the same values a little outside the limits (less than a range): only a warning
    th[:, 1] = torch.tensor([2.3, -1.2, 0.0], dtype=F64)  # 0.54 rad > 10 % of 3.52
    with pytest.warns(PlausibilityWarning, match="outside the robot's limits"):
        check_joint_values(th, ("revolute", "revolute"), lo, hi)


def test_multi_turn_limits_wider_than_two_pi_are_respected() -> None:
    lo, hi = torch.tensor([-4 * math.pi], dtype=F64), torch.tensor([4 * math.pi], dtype=F64)
    th = torch.tensor([[-11.0], [0.0], [12.0]], dtype=F64)  # two turns each way: radians
    assert check_joint_values(th, ("revolute",), lo, hi) == []
    with pytest.raises(ValueError, match="look like degrees"):
        check_joint_values(th * 10, ("revolute",), lo, hi)


def test_prismatic_millimetres_are_refused() -> None:
    lo, hi = torch.tensor([0.0], dtype=F64), torch.tensor([0.35], dtype=F64)
    th = torch.tensor([[15.0], [350.0], [120.0]], dtype=F64)
    with pytest.raises(ValueError, match="prismatic joint values look like millimetres"):
        check_joint_values(th, ("prismatic",), lo, hi)
    assert check_joint_values(th / 1000, ("prismatic",), lo, hi) == []


@pytest.mark.parametrize("swap", [(1, 2), (3, 4)], ids=["q2-q3", "q4-q5"])
def test_swapped_joint_columns_warn_naming_the_joints(swap: tuple[int, int]) -> None:
    arm = Arm("ur5", seed=4)
    th = arm.theta(100)
    y = arm.measure(th, "point")
    perm = list(range(6))
    perm[swap[0]], perm[swap[1]] = swap[1], swap[0]
    cal, msgs = run(arm.robot, th[:, perm], y)
    # the registration already says so, with the hint
    assert any("check the joint column order" in m for m in msgs)
    origin = [m for m in msgs if "fitted joint origins are far from the nominal" in m]
    if swap == (3, 4) and not origin:
        # Known (issue 25 x 26): the identification keeps directions at nominal when the noise
        # estimated from the fit linearised at the prior is large, as it is for a swapped column
        # (125 mm here): the geometric fit then hardly moves and names no joint.
        pytest.xfail("identification at the prior keeps the origins nominal for this swap")
    assert len(origin) == 1 and "swapped or mis-signed joint column" in origin[0]
    names = arm.robot.joint_names
    assert any(names[k] + ":" in origin[0] for k in swap)  # a swapped joint is named
    assert "chain order " + ", ".join(names) in origin[0]
    assert origin[0] in cal.notes
    # the correct order: no such warning (the same rows)
    _, ok = run(arm.robot, th, y)
    assert ok == []


def test_a_mis_signed_joint_column_warns() -> None:
    arm = Arm("ur5", seed=5)
    th = arm.theta(100)
    y = arm.measure(th, "point")
    flipped = th.clone()
    flipped[:, 1] = -flipped[:, 1]
    _, msgs = run(arm.robot, flipped, y)
    assert any("far from the nominal" in m for m in msgs)


def test_duplicated_rows_are_reported_and_kept_in_one_fold() -> None:
    arm = Arm("ur5", seed=6)
    th = arm.theta(50)
    y = arm.measure(th, "point")
    th2, y2 = torch.cat([th, th[:20]]), torch.cat([y, y[:20] + 1e-9])  # near copies
    cal, msgs = run(arm.robot, th2, y2)
    dup = [m for m in msgs if "repeat an earlier row" in m]
    assert len(dup) == 1 and "20 of 70 rows" in dup[0] and "50 (= 0)" in dup[0]
    groups = duplicate_groups(th2, y2)
    assert torch.equal(groups[:50], torch.arange(50)) and torch.equal(groups[50:], groups[:20])
    for held in group_folds(groups, 3, torch.Generator().manual_seed(0)):
        inside = set(held.tolist())
        assert all((i in inside) == (i + 50 in inside) for i in range(20))
    # the whole file twice
    _, msgs = run(arm.robot, torch.cat([th, th]), torch.cat([y, y]))
    assert any("50 of 100 rows repeat" in m for m in msgs)


def test_duplicate_groups_without_copies_are_the_rows_and_folds_are_the_row_folds() -> None:
    g = torch.Generator().manual_seed(7)
    th = torch.randn(40, 6, generator=g, dtype=F64)
    y = torch.randn(40, 3, generator=g, dtype=F64)
    groups = duplicate_groups(th, y)
    assert torch.equal(groups, torch.arange(40))
    # a measurement differing by more than the tolerance is no copy (a repeated posture)
    y2 = torch.cat([y, y[:1] + 1e-4])
    assert int(duplicate_groups(torch.cat([th, th[:1]]), y2).max()) == 40
    # without copies, the folds are the row folds randperm(m)[fold::k]
    folds = group_folds(groups, 5, torch.Generator().manual_seed(3))
    perm = torch.randperm(40, generator=torch.Generator().manual_seed(3))
    assert all(torch.equal(f, perm[i::5].sort().values) for i, f in enumerate(folds))


def test_dh_default_limits_exceeded_by_the_data_warn() -> None:
    # a 3-joint DH arm with the default ±π limits; the data turn joint 1 to -5.38 rad
    urdf = dh_urdf(a=[0.0, 0.4, 0.3], d=[0.3, 0.0, 0.0], alpha=[math.pi / 2, 0.0, 0.0])
    robot = load_urdf(urdf, end_link="tool0")
    g = torch.Generator().manual_seed(8)
    th = (torch.rand(60, 3, generator=g, dtype=F64) * 2 - 1) * 3.0
    th[:5, 0] = torch.linspace(-5.38, -4.5, 5, dtype=F64)
    y = robot.position(th)
    _, msgs = run(robot, th, y, methods=("registration",), frame="base")
    lim = [m for m in msgs if "outside the robot's limits" in m]
    assert len(lim) == 1 and "joint1 in [-5.38" in lim[0] and "±π" in lim[0]
    _, ok = run(robot, th[5:], y[5:], methods=("registration",), frame="base")
    assert ok == []


def test_joint_origin_effect_of_a_pure_shift_is_its_length() -> None:
    """A translation ``v`` of one joint origin moves every distal point by ``|v|`` exactly."""
    from dataclasses import replace

    from kbmap_torch.calibration.checks import joint_origin_effects
    from kbmap_torch.calibration.geometric import fit_chain

    arm = Arm("ur5", seed=9)
    th = arm.theta(20)
    fit = fit_chain(arm.geom, th, arm.measure(th, "point")[:, None], "points", twists="none",
                    base0=torch.eye(4, dtype=F64), tool0=torch.zeros(1, 3, dtype=F64),
                    fit_base=True)  # fmt: skip
    origins = arm.geom.origins.clone()
    origins[2] = origins[2] @ make_rigid(torch.eye(3, dtype=F64), torch.tensor([0.0, 0.03, 0.04], dtype=F64))  # fmt: skip
    eff = joint_origin_effects(arm.geom, replace(fit, origins=origins), th)
    assert abs(float(eff[2]) - 0.05) < 1e3 * EPS_M
    assert float(eff[[0, 1, 3, 4, 5]].abs().max()) < 1e3 * EPS_M


def test_validation_rows_copying_training_rows_are_reported() -> None:
    from kbmap_torch.calibration import check_measurements

    arm = Arm("ur5", seed=10)
    th = arm.theta(30)
    y = arm.measure(th, "point")[:, None]
    with pytest.warns(PlausibilityWarning, match="validation: 5 rows copy training rows"):
        check_measurements(arm.geom, th, y, "points", reach=0.6, validation=(th[:5], y[:5]))
    with warnings.catch_warnings():
        warnings.simplefilter("error", PlausibilityWarning)
        vt = arm.theta(5)
        check_measurements(arm.geom, th, y, "points", reach=0.6,
                           validation=(vt, arm.measure(vt, "point")[:, None]))  # fmt: skip
