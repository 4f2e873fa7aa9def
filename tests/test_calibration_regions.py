"""Region cross-validation, the one-SE choice, unidentified directions, the error bound, planning.

Independent references: the clustered standard error and the greedy gains are recomputed here
by brute force (explicit inverses, no Woodbury); coverage is checked on region splits of the
shipped Franka data with a binomial margin.
"""

from __future__ import annotations

import math

import pytest
import torch
from truth import Truth

from kbmap_torch.calibration import (
    Calibration,
    ErrorBound,
    calibrate,
    fit_chain,
    identification_jacobian,
    joint_scale,
    nearest_distance,
    one_standard_error,
    plan_poses,
    region_folds,
)
from kbmap_torch.calibration.registration import _nominal_a, _start_frames
from kbmap_torch.tensor_train import chain_geometry

F64 = torch.float64


def gen(seed: int) -> torch.Generator:
    return torch.Generator().manual_seed(seed)


# ----------------------------------------------------------------------------- region folds
def test_region_folds_partition_the_rows_and_recover_separated_blobs() -> None:
    g = gen(0)
    centres = torch.tensor([[0.0, 0.0, 0.0], [5.0, 0.0, 0.0], [0.0, 5.0, 5.0]], dtype=F64)
    label = torch.arange(60) % 3
    th = centres[label] + 0.1 * torch.randn(60, 3, generator=g, dtype=F64)
    folds = region_folds(th, 3, seed=1)
    rows = torch.cat(folds).sort().values
    assert torch.equal(rows, torch.arange(60))  # disjoint and covering
    assert sorted(tuple(sorted(set(label[f].tolist()))) for f in folds) == [(0,), (1,), (2,)]
    assert all(torch.equal(f, f.sort().values) for f in folds)
    assert [f.tolist() for f in region_folds(th, 3, seed=1)] == [f.tolist() for f in folds]


def test_region_folds_and_distances_bad_input() -> None:
    th = torch.zeros(4, 2, dtype=F64)
    with pytest.raises(ValueError, match="k must be an int >= 2"):
        region_folds(th, 1)
    with pytest.raises(ValueError, match="cannot make 5 folds"):
        region_folds(th, 5)
    with pytest.raises(ValueError, match="at least one configuration"):
        nearest_distance(th, th[:0], torch.ones(2, dtype=F64))
    assert torch.equal(joint_scale(th), torch.ones(2, dtype=F64))  # constant joints: scale 1


def test_nearest_distance_is_the_brute_force_minimum() -> None:
    g = gen(2)
    q, r = torch.randn(7, 3, generator=g, dtype=F64), torch.randn(11, 3, generator=g, dtype=F64)
    s = torch.tensor([0.5, 2.0, 1.0], dtype=F64)
    want = torch.tensor([min(float(((a - b) / s).norm()) for b in r) for a in q], dtype=F64)
    torch.testing.assert_close(nearest_distance(q, r, s), want, rtol=1e-14, atol=1e-14)


# ----------------------------------------------------------------------------- one-SE rule
def _clustered_se(diff: torch.Tensor, clusters: torch.Tensor) -> float:
    """Reference: the cluster-robust standard error of a mean, written out per cluster."""
    n, mean = diff.numel(), float(diff.mean())
    groups = sorted(set(clusters.tolist()))
    tot = sum(
        (float(diff[clusters == c].sum()) - int((clusters == c).sum()) * mean) ** 2 for c in groups
    )
    return math.sqrt(tot * len(groups) / (len(groups) - 1)) / n


def test_one_standard_error_prefers_fewer_parameters_within_the_noise() -> None:
    g = gen(3)
    clusters = torch.arange(40) // 8  # 5 folds of 8 rows
    best = 1.0 + 0.1 * torch.rand(40, generator=g, dtype=F64)
    sign = 1.0 - 2.0 * (clusters % 2).to(F64)  # +, -, +, -, + per fold
    close = best + 0.002 + 0.01 * sign  # mean +0.004, fold-to-fold spread 0.02
    far = best + 1.0  # clearly worse
    ch = one_standard_error([best, close, far], [300, 50, 10], clusters)
    for i, s in enumerate((best, close, far)):
        se = _clustered_se(s - best, clusters)
        assert float(ch.standard_errors[i]) == pytest.approx(se, rel=1e-12, abs=1e-15)
        assert float(ch.differences[i]) == pytest.approx(float((s - best).mean()), rel=1e-12)
    assert float(ch.differences[1]) <= float(ch.standard_errors[1])  # the set-up: within 1 SE
    assert ch.best == 0 and ch.chosen == 1
    # the same differences counted as independent rows: a smaller SE, outside it (the folds
    # share their error, which is why the SE is clustered by fold)
    rows = one_standard_error([best, close], [300, 50], torch.arange(40))
    assert float(rows.standard_errors[1]) < float(rows.differences[1]) and rows.chosen == 0
    # a candidate far outside one SE is never chosen, however few its parameters
    assert one_standard_error([best, far], [300, 1], clusters).chosen == 0
    with pytest.raises(ValueError, match="clusters"):
        one_standard_error([best], [1], clusters[:3])


def test_one_standard_error_within_one_se_takes_the_simpler_model() -> None:
    clusters = torch.arange(6)
    a = torch.tensor([1.0, 1.0, 1.0, 1.0, 1.0, 1.0], dtype=F64)
    b = torch.tensor([0.0, 2.0, 0.0, 2.0, 0.0, 2.1], dtype=F64)  # mean 1.0167, SE ~0.45
    ch = one_standard_error([a, b], [100, 5], clusters)
    assert ch.best == 0 and ch.chosen == 1


# ----------------------------------------------------------------------------- identification
def _frames(tr: Truth, th: torch.Tensor, y: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    return _start_frames(_nominal_a(tr.geom, th), y, "pose", True, None)


def test_pure_noise_determines_almost_no_direction_and_they_stay_at_nominal() -> None:
    tr = Truth(11, twist=0.0)
    tr.origins = tr.geom.origins.clone()  # the measured robot is the nominal one
    th = tr.theta(80)
    y = tr.measure(th, "pose", 1e-4)
    b0, t0 = _frames(tr, th, y)
    fit = fit_chain(tr.geom, th, y, "pose", base0=b0, tool0=t0, rot_length=0.5, identify=True)
    ident = fit.identification
    assert ident is not None and ident.n_directions == 36
    # white noise passes κ = sqrt(2 ln 36) with probability 2 (1 - Φ(κ)) = 0.0075 per
    # direction: 0.27 expected of 36; P(>= 4) < 3e-4 (Poisson)
    assert ident.n_determined <= 3
    assert len(ident.worst) == 3 and all("joint" in w for w in ident.worst)
    assert ident.noise_m == pytest.approx(1e-4, rel=0.25)  # 80 x 12 components, ±5 σ of χ²
    # the fitted twists lie in the determined directions: nothing elsewhere
    assert float(fit.joint_twists.abs().max()) < 1e-4 * 3


def test_identified_fit_recovers_a_real_perturbation() -> None:
    tr = Truth(12, twist=2e-3)
    th, test = tr.theta(100), tr.theta(200)
    y, y_test = tr.measure(th, "pose", 2e-5), tr.measure(test, "pose", 0.0)
    b0, t0 = _frames(tr, th, y)
    kw = {"base0": b0, "tool0": t0, "rot_length": 0.5}
    fit = fit_chain(tr.geom, th, y, "pose", identify=True, **kw)
    reg = fit_chain(tr.geom, th, y, "pose", twists="none", **kw)
    assert fit.identification is not None and fit.identification.n_determined > 0

    def rmse(f: object) -> float:
        from kbmap_torch.calibration import chain_predict

        p = chain_predict(tr.geom, f, test)  # type: ignore[arg-type]
        return float((p[:, :3, 3] - y_test[:, :3, 3]).norm(dim=1).pow(2).mean().sqrt())

    assert rmse(fit) < 0.05 * rmse(reg)  # the perturbation is identified, not held at nominal


# ----------------------------------------------------------------------------- error bound
def test_error_bound_quantile_rank_growth_and_state() -> None:
    g = gen(5)
    dist = torch.rand(99, generator=g, dtype=F64)
    err = (1e-3 + 2e-3 * dist) * torch.rand(99, generator=g, dtype=F64)
    ref = torch.randn(10, 3, generator=g, dtype=F64)
    b = ErrorBound.fit(err, dist, ref, joint_scale(ref))
    assert b.a >= 0 and b.b > 0
    s = (b.a + b.b * dist.pow(2)).sqrt()
    ratios = (err / s).sort().values
    assert b.quantile(0.95) == float(ratios[math.ceil(100 * 0.95) - 1])  # the 95th of 99
    assert b.quantile(0.995) == math.inf  # ⌈100 · 0.995⌉ = 100 > 99
    near, far = ref[:1] + 0.01, ref[:1] + 10.0
    assert float(b(far)[0]) > float(b(near)[0])  # grows away from the measured configurations
    again = ErrorBound.from_state(b.state())
    torch.testing.assert_close(again(far), b(far), rtol=0, atol=0)
    # the floor: no held-out row sits at distance 0; a measured configuration's new
    # measurement is at least as wrong as the model is on its own training rows
    hi = ErrorBound.fit(err, dist, ref, joint_scale(ref), floor=1e-4)
    assert hi.a == 1e-4 and hi.b >= 0.0
    assert float(hi(ref[:1])[0]) == pytest.approx(hi.quantile(0.95) * 1e-2, rel=1e-14)
    with pytest.raises(ValueError, match="level"):
        b.quantile(1.0)
    with pytest.raises(ValueError, match="equal shapes"):
        ErrorBound.fit(err, dist[:3], ref, joint_scale(ref))


def _franka_split(joint: int) -> tuple[object, torch.Tensor, torch.Tensor, torch.Tensor]:
    from kbmap_torch.datasets import load_franka_fr3
    from kbmap_torch.robots import load

    d = load_franka_fr3()
    th, y = d.theta.double(), d.camera_poses.double()
    return load("panda"), th, y, th[:, joint] < th[:, joint].median()


@pytest.mark.parametrize("joint", [0, 3])
def test_error_bound_covers_a_held_out_region_of_the_franka_data(joint: int, tmp_path) -> None:
    robot, th, y, tr = _franka_split(joint)
    methods = ("registration", "joint offsets", "geometric")
    cal = calibrate(robot, th[tr], y[tr], methods=methods)
    assert cal.selected_on == "5-fold region CV"
    for c in cal.candidates:
        assert math.isfinite(c.region_score) and c.region_score == pytest.approx(c.selection_score)
    assert any(n.startswith("choice:") for n in cal.notes)
    res = cal.errors(th[~tr], y[~tr])
    err = (cal.predict(th[~tr])[:, :3, 3] - y[~tr][:, :3, 3]).norm(dim=1)
    bound = cal.error_bound(th[~tr])
    n = int(err.numel())
    # coverage: a true share ≥ 0.95 gives fewer than 0.95 - 3 sd (binomial, n = 58) with
    # probability < 0.2 %; sharpness: the target (median bound ≤ 3 x RMS error)
    margin = 3.0 * math.sqrt(0.95 * 0.05 / n)
    assert float((err <= bound).double().mean()) >= 0.95 - margin
    assert float(bound.median()) <= 3.0 * float(err.pow(2).mean().sqrt())
    assert res["bound_coverage"] == pytest.approx(float((err <= bound).double().mean()))
    cal.save(tmp_path / "c.pt")
    again = Calibration.load(tmp_path / "c.pt")
    torch.testing.assert_close(again.error_bound(th[~tr]), bound, rtol=0, atol=0)
    if cal.method.startswith("geometric"):  # the chosen model's identification, saved
        assert cal.identification is not None and again.identification is not None
        assert again.identification.n_determined == cal.identification.n_determined


def test_error_bound_bad_input_and_old_files() -> None:
    tr = Truth(6)
    th = tr.theta(40)
    cal = calibrate(tr.robot, th, tr.measure(th, "point", 1e-4), methods=("registration",))
    with pytest.raises(ValueError, match="theta"):
        cal.error_bound(torch.zeros(3, 2))
    with pytest.raises(ValueError, match="level"):
        cal.error_bound(th, level=1.5)
    with pytest.raises(ValueError, match="NaN"):
        cal.error_bound(torch.full((2, 6), math.nan))
    cal.bound = None  # a file written before the bound existed
    with pytest.raises(ValueError, match="no error bound"):
        cal.error_bound(th)
    assert math.isnan(cal.errors(th, tr.measure(th, "point", 0.0))["bound_coverage"])


def test_refit_all_fills_every_model_and_bad_refit() -> None:
    tr = Truth(7)
    th = tr.theta(40)
    y = tr.measure(th, "point", 1e-4)
    cal = calibrate(tr.robot, th, y, methods=("registration", "joint offsets"), refit="all")
    assert set(cal.models) == {"registration", "joint offsets"}
    with pytest.raises(ValueError, match="refit"):
        calibrate(tr.robot, th, y, methods=("registration",), refit="some")


# ----------------------------------------------------------------------------- planning
def _trace_gain(jac: torch.Tensor, info: torch.Tensor, a: torch.Tensor, j: int) -> float:
    """Reference: tr(M⁻¹ A) - tr((M + J_jᵀ J_j)⁻¹ A) with explicit inverses."""
    new = info + jac[j].T @ jac[j]
    return float(torch.trace(torch.linalg.inv(info) @ a) - torch.trace(torch.linalg.inv(new) @ a))


@pytest.mark.parametrize("measure", ["point", "points", "pose"])
def test_plan_poses_greedy_picks_match_brute_force(measure: str) -> None:
    tr = Truth(8)
    cands = tr.theta(40)
    k = 6
    rows = plan_poses(tr.robot, cands, k, measure=measure)
    assert rows.dtype == torch.long and rows.shape == (k,) and len(set(rows.tolist())) == k
    jac = identification_jacobian(tr.robot, cands, measure=measure)
    a = torch.einsum("jqp,jqr->pr", jac, jac) / cands.shape[0]
    p = a.shape[0]
    info = 1e-9 * float(a.trace()) / p * torch.eye(p, dtype=F64)
    for r in rows.tolist()[:3]:  # the first picks, where the gains are well separated
        gains = [_trace_gain(jac, info, a, j) for j in range(cands.shape[0])]
        best = max(
            g for j, g in enumerate(gains) if j not in rows.tolist()[: rows.tolist().index(r)]
        )
        assert gains[r] == pytest.approx(best, rel=1e-6)
        info = info + jac[r].T @ jac[r]
    assert torch.equal(plan_poses(tr.robot, cands, k, measure=measure), rows)  # deterministic


def test_plan_poses_d_optimal_and_continuing_from_a_calibration() -> None:
    tr = Truth(9)
    cands = tr.theta(30)
    d_rows = plan_poses(tr.robot, cands, 5, criterion="D")
    jac = identification_jacobian(tr.robot, cands, measure="pose")
    a = torch.einsum("jqp,jqr->pr", jac, jac) / 30
    info = 1e-9 * float(a.trace()) / a.shape[0] * torch.eye(a.shape[0], dtype=F64)
    first = [float(torch.linalg.slogdet(info + jac[j].T @ jac[j]).logabsdet) for j in range(30)]
    assert int(d_rows[0]) == max(range(30), key=lambda j: first[j])
    th = tr.theta(40)
    cal = calibrate(tr.robot, th, tr.measure(th, "pose", 1e-4), methods=("registration",))
    nxt = plan_poses(tr.robot, cands, 5, calibration=cal)
    assert nxt.shape == (5,) and len(set(nxt.tolist())) == 5


def test_plan_poses_bad_input() -> None:
    tr = Truth(10)
    cands = tr.theta(10)
    with pytest.raises(ValueError, match="k must be"):
        plan_poses(tr.robot, cands, 11)
    with pytest.raises(ValueError, match="k must be"):
        plan_poses(tr.robot, cands, 0)
    with pytest.raises(ValueError, match="measure"):
        plan_poses(tr.robot, cands, 2, measure="laser")
    with pytest.raises(ValueError, match="criterion"):
        plan_poses(tr.robot, cands, 2, criterion="A")
    with pytest.raises(ValueError, match="candidates"):
        plan_poses(tr.robot, cands[:, :3], 2)
    with pytest.raises(ValueError, match="NaN"):
        plan_poses(tr.robot, torch.full((3, 6), math.nan, dtype=F64), 2)
    with pytest.raises(TypeError, match="robot"):
        plan_poses("ur5", cands, 2)
    th = tr.theta(30)
    cal = calibrate(tr.robot, th, tr.measure(th, "point", 1e-4), methods=("registration",))
    with pytest.raises(ValueError, match="form"):
        plan_poses(tr.robot, cands, 2, measure="pose", calibration=cal)
    with pytest.raises(TypeError, match="Calibration"):
        plan_poses(tr.robot, cands, 2, calibration=object())  # type: ignore[arg-type]


def test_cli_plan_writes_the_chosen_rows(tmp_path, capsys) -> None:
    from kbmap_torch.cli import main

    tr = Truth(13)
    cands = tr.theta(25)
    src = tmp_path / "cands.csv"
    src.write_text(
        "q1,q2,q3,q4,q5,q6\n"
        + "\n".join(",".join(repr(float(v)) for v in r) for r in cands.tolist())
    )
    out = tmp_path / "rows.csv"
    assert (
        main(["plan", "--robot", "ur5", "--candidates", str(src), "-k", "4", "-o", str(out)]) == 0
    )
    lines = out.read_text().strip().splitlines()
    assert lines[0].startswith("row,") and len(lines) == 5
    rows = [int(ln.split(",")[0]) for ln in lines[1:]]
    assert rows == plan_poses(tr.robot, cands, 4).tolist()
    assert float(lines[1].split(",")[1]) == float(cands[rows[0], 0])  # exact round trip
    assert (
        main(
            [
                "plan",
                "--robot",
                "ur5",
                "--candidates",
                str(src),
                "-k",
                "4",
                "-o",
                str(tmp_path / "r.txt"),
            ]
        )
        == 1
    )
    capsys.readouterr()


def test_evaluation_splits_hold_out_each_row_once_per_kind() -> None:
    from kbmap_torch.calibration.choice import _evaluation_splits

    th = torch.randn(30, 4, generator=gen(14), dtype=F64)
    sp = _evaluation_splits(th, torch.zeros(30, 3, dtype=F64), None, 5, 0)
    for kind in ("select", "random"):
        held = torch.cat([s[1] for s in sp[kind]]).sort().values
        assert torch.equal(held, torch.arange(30)), kind
        for fit, out in sp[kind]:  # fit rows are the complement of the held-out ones
            assert torch.equal(torch.cat([fit, out]).sort().values, torch.arange(30))
    for j, (_, out) in enumerate(sp["select"]):
        assert bool((sp["clusters"][out] == j).all())
    assert sp["selected_on"] == f"{len(sp['select'])}-fold region CV"
    val = (th[:7], torch.zeros(7, 1, 3, dtype=F64))
    sv = _evaluation_splits(th, torch.zeros(30, 3, dtype=F64), val, 5, 0)
    assert sv["random"] == [] and sv["selected_on"] == "validation"
    assert torch.equal(sv["clusters"], torch.arange(7)) and sv["select"][0][1] is None


def test_cli_eval_prints_the_bound_coverage(tmp_path, capsys) -> None:
    from pathlib import Path

    from kbmap_torch.calibration import read_measurements
    from kbmap_torch.cli import main
    from kbmap_torch.robots import load

    fr3 = Path(__file__).resolve().parents[1] / "kbmap_torch" / "datasets" / "franka_fr3"
    csv = str(fr3 / "calib_data.csv")
    th, meas, cols = read_measurements(csv, "pose", n_joints=7, columns="cam_T")
    cal = calibrate(load("panda"), th[:60], meas[:60], methods=("registration",), folds=2)
    cal.metadata.update(cols)
    cal.save(tmp_path / "cal.pt")
    assert main(["eval", "--model", str(tmp_path / "cal.pt"), "--data", csv]) == 0
    line = capsys.readouterr().out.strip().splitlines()[-1]
    cov = cal.errors(th, meas)["bound_coverage"]
    assert line.startswith("error bound (level 0.95): holds for") and f"{cov:.1%}" in line
    cal.bound = None
    cal.save(tmp_path / "old.pt")
    assert main(["eval", "--model", str(tmp_path / "old.pt"), "--data", csv]) == 0
    assert "not available" in capsys.readouterr().out


def test_identification_does_not_move_with_round_off_of_the_input() -> None:
    """The determined directions of the Franka set (joint 1 below its median: a Jacobian with
    20 exactly confounded directions) are the same after a 1e-15 rad change of the joint
    values: the ranges are taken by SVD with the numerical-rank cut, not by a QR whose extra
    columns are round-off (which moved the noise estimate, hence the cut, run to run)."""
    from kbmap_torch.calibration.registration import _reach

    robot, th, y, tr = _franka_split(0)
    th, y = th[tr], y[tr]
    geom = chain_geometry(robot)
    a = _nominal_a(geom, th)
    b0, t0 = _start_frames(a, y, "pose", True, None)
    rl = _reach(a, t0, "pose")
    reg = fit_chain(geom, th, y, "pose", base0=b0, tool0=t0, twists="none", rot_length=rl)
    kw = {"base0": reg.base, "tool0": reg.tool, "rot_length": rl, "ridge": 1e-3, "iterations": 1}
    counts = []
    for k in range(3):
        noise = 1e-15 * torch.randn(th.shape, generator=gen(20 + k), dtype=F64)
        fit = fit_chain(geom, th + (noise if k else 0.0), y, "pose", identify=True, **kw)
        assert fit.identification is not None
        counts.append(fit.identification.n_determined)
    assert counts[1:] == counts[:1] * 2
