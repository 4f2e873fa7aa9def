"""Each stage of ``calibrate()`` on its own (calibration/pipeline.py, registration.py):
options and data → registration and outlier screen → candidates and choice → refit and result.

The whole pipeline is tested end to end in tests/test_calibration.py; here each stage gets
inputs built by hand and its output is checked against what the stage promises.
"""

from __future__ import annotations

import pytest
import torch
from truth import Truth

from kbmap_torch.calibration import CANDIDATES, chain_predict
from kbmap_torch.calibration.pipeline import _assemble, _fit_and_choose, _plan
from kbmap_torch.calibration.registration import _outliers, geometry_of, register

F64 = torch.float64
OPTIONS = {"methods": "auto", "folds": 3, "seed": 0, "progress": False, "checks": True}


def _options(**kw):
    return {**OPTIONS, "refit": "chosen", **kw}


def test_plan_reads_the_data_and_the_defaults() -> None:
    tr = Truth(20)
    th = tr.theta(12)
    plan = _plan(tr.robot, th, tr.measure(th, "points", 0.0), None, "unknown", None, _options())
    assert plan.form == "points" and plan.form_user == "points" and plan.n_points == 3
    assert plan.wanted == list(CANDIDATES) and plan.fit_base and plan.min_rows == 3
    assert plan.th.dtype == F64 and plan.y.shape == (12, 3, 3) and plan.val is None
    plan = _plan(tr.robot, th, tr.measure(th, "point", 0.0), None, "base", None, _options())
    assert plan.form == "points" and plan.form_user == "point" and plan.n_points == 1
    assert plan.y.shape == (12, 1, 3) and not plan.fit_base and plan.min_rows == 1
    plan = _plan(tr.robot, th, tr.measure(th, "pose", 0.0), None, "unknown", None, _options())
    assert plan.form == "pose" and plan.n_points == 0 and plan.y.shape == (12, 4, 4)


@pytest.mark.parametrize(
    ("option", "value", "message"),
    [
        ("refit", "some", "refit must be"),
        ("methods", "best", "methods: 'auto'"),
        ("methods", ["geometric", "magic"], r"unknown \['magic'\]"),
        ("methods", [], "methods: unknown"),
        ("folds", 1, "folds must be an int >= 2"),
        ("folds", True, "folds must be an int >= 2"),
        ("seed", 1.5, "seed must be an int"),
    ],
)
def test_plan_refuses_each_bad_option_by_name(option: str, value, message: str) -> None:
    tr = Truth(21)
    th = tr.theta(6)
    with pytest.raises(ValueError, match=message):
        _plan(
            tr.robot,
            th,
            tr.measure(th, "point", 0.0),
            None,
            "unknown",
            None,
            _options(**{option: value}),
        )


def test_plan_refuses_bad_frames_tools_validation_and_too_few_rows() -> None:
    tr = Truth(22)
    th = tr.theta(6)
    y = tr.measure(th, "points", 0.0)
    with pytest.raises(ValueError, match="frame must be"):
        _plan(tr.robot, th, y, None, "camera", None, _options())
    with pytest.raises(ValueError, match=r"tool: expected shape \(3, 3\)"):
        _plan(tr.robot, th, y, None, "unknown", torch.zeros(3), _options())
    with pytest.raises(ValueError, match="tool: contains NaN"):
        _plan(tr.robot, th, y, None, "unknown", torch.full((3, 3), float("nan")), _options())
    with pytest.raises(ValueError, match="validation measured: 2 points, training has 3"):
        _plan(tr.robot, th, y, (th, y[:, :2]), "unknown", None, _options())
    with pytest.raises(ValueError, match="validation: expected a pair"):
        _plan(tr.robot, th, y, (th,), "unknown", None, _options())
    with pytest.raises(ValueError, match="need at least 3 samples"):
        _plan(tr.robot, th[:2], y[:2], None, "unknown", None, _options())
    with pytest.raises(TypeError, match="robot: expected"):
        geometry_of("ur5")


def test_outliers_rule_median_factor_floor_and_minimum_kept() -> None:
    err = torch.tensor([1e-4, 2e-4, 1.5e-4, 5e-3, 1e-4], dtype=F64)
    bad = _outliers(err, 1)
    assert bad is not None and bad.tolist() == [False, False, False, True, False]
    assert _outliers(torch.tensor([1e-4, 5e-4], dtype=F64), 1) is None  # under the 1 mm floor
    assert _outliers(err, 5) is None  # would keep fewer than 5 rows


def test_register_recovers_the_frames_and_names_injected_outliers() -> None:
    tr = Truth(23, twist=0.0)
    tr.origins = tr.geom.origins  # nominal kinematics: the registration alone is exact
    th = tr.theta(30)
    y = tr.measure(th, "points", 0.0)
    y[[4, 17]] += torch.tensor([0.05, -0.03, 0.02], dtype=F64)  # two swapped-marker rows
    vt = tr.theta(10)
    vy = tr.measure(vt, "points", 0.0)
    vy[3] += 0.04
    plan = _plan(tr.robot, th, y, (vt, vy), "unknown", None, _options())
    reg = register(
        plan.geometry, plan.th, plan.y, plan.form, fit_base=True, tool_guess=None,
        validation=plan.val, robot=tr.robot, strict=True,
    )  # fmt: skip
    assert sorted(reg.rejected) == [4, 17] and reg.keep.sum() == 28
    assert all(e > 10.0 for e in reg.rejected.values())  # mm, the rows' registration errors
    assert list(reg.val_rejected) == [3] and reg.val is not None and reg.val[0].shape[0] == 9
    # The outliers did not pull the fit: on the kept rows the registration reproduces the
    # noise-free data (1 µm is 10^4 below the injected errors; not a precision claim).
    kept = reg.keep.nonzero()[:, 0]
    pred = chain_predict(plan.geometry, reg.fit, th[kept])
    assert float((pred - y[kept]).norm(dim=-1).max()) < 1e-6
    assert torch.equal(reg.setup.base0, reg.fit.base) and torch.equal(reg.setup.tool0, reg.fit.tool)
    assert reg.setup.rot_length > 0.05 and reg.plausibility == []


def _stages(tr: Truth, methods, refit: str = "chosen"):
    th = tr.theta(40)
    y = tr.measure(th, "point", 2e-5)
    plan = _plan(tr.robot, th, y, None, "unknown", None, _options(methods=methods, refit=refit))
    reg = register(
        plan.geometry, plan.th, plan.y, plan.form, fit_base=True, tool_guess=None,
        validation=None, robot=tr.robot, strict=True,
    )  # fmt: skip
    return plan, reg


def test_fit_and_choose_scores_every_wanted_candidate_and_chooses_by_one_se() -> None:
    tr = Truth(24, twist=3e-3)  # perturbed joint origins: registration alone cannot fit them
    plan, reg = _stages(tr, ["registration", "geometric"])
    run, chosen, note = _fit_and_choose(plan, reg)
    assert set(run.scores) == {"registration", "geometric"} and set(run.random_scores) == set(
        run.scores
    )
    assert chosen.name == "geometric" and note.startswith("choice: 'geometric'")
    assert run.scores["geometric"].score_mm < 0.1 * run.scores["registration"].score_mm
    assert run.selected_on == "3-fold region CV" and len(run.select) == len(run.random) == 3


def test_assemble_refits_into_the_result_with_the_plans_forms() -> None:
    tr = Truth(25, twist=3e-3)
    plan, reg = _stages(tr, ["registration", "geometric"], refit="all")
    run, chosen, note = _fit_and_choose(plan, reg)
    cal = _assemble(plan, reg, run, chosen, note, 0.0)
    assert cal.method == "geometric" and cal.form == "point" and cal.tool.shape == (3,)
    assert set(cal.models) == {"registration", "geometric"} and cal.models["geometric"] is cal.model
    assert cal.n_samples == 40 and cal.n_joints == 6 and cal.selected_on == "3-fold region CV"
    assert [c.name for c in cal.candidates] == ["registration", "geometric"]
    assert note in cal.notes and cal.bound is not None and cal.identification is not None
    th = tr.theta(20)
    err = (cal.predict(th) - tr.measure(th, "point", 0.0)).norm(dim=-1)
    assert float(err.max()) < 1e-3  # 20 µm noise, 40 rows: the refit predicts new rows
