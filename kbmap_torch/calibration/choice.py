"""Stages 3-5 of :func:`~kbmap_torch.calibration.calibrate`: every candidate fitted along one
ridge path on the selection splits (region folds or the validation set) and scored on the
random-row folds beside; the one-standard-error choice; the refit; the error bound."""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import Any

import torch
from torch import Tensor, nn

from ..tensor_train import TensorTrainKBMap
from .candidates import (
    CANDIDATES,
    GEOMETRIC_SELECT_ROWS,
    RIDGE_PATIENCE,
    TT_FINAL_ROWS,
    TT_SELECT_ITERATIONS,
    TT_SELECT_ROWS,
    _candidate_specs,
    _fit_tt,
    _model_predict,
    _Spec,
    _subsample,
)
from .chain import ChainFit, chain_model, chain_predict
from .checks import duplicate_groups, group_folds
from .compliance import CompliantModel
from .progress import _Progress
from .registration import _Setup
from .result import CalibrationCandidate, _row_errors
from .selection import joint_scale, nearest_distance, one_standard_error, region_folds
from .uncertainty import ErrorBound

F64 = torch.float64

_Split = tuple[Tensor, Tensor | None]  # (fit rows, held-out rows or None: the validation set)


@dataclass(frozen=True)
class _Score:
    """Pooled held-out errors of one candidate over a set of splits."""

    rmse_mm: float
    max_mm: float
    rot_deg: float
    score_mm: float
    per_mm: tuple[float, ...]  # per row: position error (RMS over the points), mm
    sq: Tensor  # (n,) per row: squared score, m²
    worst: Tensor  # (n,) per row: position error of the worst point (the origin for poses), m


@dataclass
class _Run:
    """What the candidates share while they are fitted and chosen (float64, CPU)."""

    setup: _Setup
    th: Tensor  # (m, d) kept training rows
    y: Tensor
    val: tuple[Tensor, Tensor] | None
    n_pts: int
    seed: int
    bar: _Progress
    select: list[_Split]  # region folds (CV) or the validation 'split': λ and the choice
    random: list[_Split]  # random-row folds (CV; reported beside); [] with validation
    selected_on: str
    clusters: Tensor  # (n,) fold of each scored row (each validation row its own)
    results: dict[str, CalibrationCandidate] = field(default_factory=dict)
    scores: dict[str, _Score] = field(default_factory=dict)  # on `select`
    random_scores: dict[str, _Score] = field(default_factory=dict)  # on `random`
    fold_fits: dict[str, list[ChainFit]] = field(default_factory=dict)  # on `select`
    random_fits: dict[str, list[ChainFit]] = field(default_factory=dict)
    hyper: dict[str, dict[str, Any]] = field(default_factory=dict)
    val_models: dict[str, nn.Module] = field(default_factory=dict)
    notes: list[str] = field(default_factory=list)

    @property
    def cv(self) -> bool:
        return self.val is None

    def held_theta(self, s: _Split) -> Tensor:
        return self.val[0] if self.val is not None else self.th[s[1]]

    def score(self, preds: list[Tensor], splits: list[_Split]) -> _Score:
        """Pooled held-out errors (validation: one 'split')."""
        form = self.setup.form
        if self.val is not None:
            pe, rot, worst = _row_errors(preds[0], self.val[1], form)
        else:
            n = self.th.shape[0]
            pe, worst = torch.zeros(n, dtype=F64), torch.zeros(n, dtype=F64)
            rot = torch.zeros(n, dtype=F64) if form == "pose" else None
            for p, s in zip(preds, splits, strict=True):
                q = _row_errors(p, self.y[s[1]], form)
                pe[s[1]], worst[s[1]] = q[0], q[2]
                if rot is not None and q[1] is not None:
                    rot[s[1]] = q[1]
        rmse = float(pe.mean().sqrt())
        per = tuple((pe.sqrt() * 1e3).tolist())
        sq = pe if rot is None else pe + (self.setup.rot_length * rot) ** 2
        rot_deg = math.nan if rot is None else float(torch.rad2deg(rot).mean())
        sc = float(sq.mean().sqrt())
        return _Score(rmse * 1e3, max(per), rot_deg, sc * 1e3, per, sq, worst)


def _evaluation_splits(
    th: Tensor, y: Tensor, val: tuple[Tensor, Tensor] | None, folds: int, seed: int
) -> dict[str, Any]:
    """The splits of :class:`_Run`: region folds (k-means, :func:`.selection.region_folds`)
    to choose on and random-row folds to report beside; or the validation set. Copied rows
    stay in one fold either way (equal configurations share a cluster; the random folds are
    :func:`.checks.group_folds` of :func:`.checks.duplicate_groups`)."""
    m = th.shape[0]
    if val is not None:
        n_val = val[0].shape[0]
        return {
            "select": [(torch.arange(m), None)],
            "random": [],
            "selected_on": "validation",
            "clusters": torch.arange(n_val),
        }
    gen = torch.Generator().manual_seed(seed)
    random: list[_Split] = []
    held_rows = group_folds(duplicate_groups(th, y), folds, gen)
    k = len(held_rows)
    for held in held_rows:
        mask = torch.ones(m, dtype=torch.bool)
        mask[held] = False
        random.append((mask.nonzero()[:, 0], held))
    select: list[_Split] = []
    clusters = torch.zeros(m, dtype=torch.long)
    for j, held in enumerate(region_folds(th, k, seed)):
        mask = torch.ones(m, dtype=torch.bool)
        mask[held] = False
        select.append((mask.nonzero()[:, 0], held))
        clusters[held] = j
    return {
        "select": select,
        "random": random,
        "selected_on": f"{len(select)}-fold region CV",
        "clusters": clusters,
    }


def _planned_fits(cands: list[_Spec], run: _Run, refit: str) -> int:
    per = len(run.select) * sum(len(c.ridges) for c in cands)
    finals = (len(cands) if refit == "all" else 1) if run.cv else 0
    return per + len(run.random) * len(cands) + finals


def _skip(run: _Run, spec: _Spec, n_par: int, why: str) -> None:
    run.results[spec.name] = CalibrationCandidate(
        spec.name, n_par, math.nan, math.nan, math.nan, math.inf, 0.0, {}, why
    )
    run.notes.append(f"{spec.name}: skipped ({why})")
    run.bar.skip(len(spec.ridges) * len(run.select) + len(run.random), f"{spec.name}: skipped")


def _ridge_path(
    run: _Run, spec: _Spec, fit_one: Any, splits: list[_Split]
) -> tuple[float, _Score, list[Any]]:
    """Walk ``spec.ridges`` from large to small (each split warm-started from its previous
    fit), stopping after ``RIDGE_PATIENCE`` values without improvement; the best λ, its score
    on ``splits`` and its per-split fits. ``fit_one(i, split, λ, previous) -> (fit, pred)``."""
    best: tuple[float, _Score, list[Any]] | None = None
    worse = 0
    prev: list[Any] = [None] * len(splits)
    for j, lam in enumerate(spec.ridges):
        preds = []
        for i, s in enumerate(splits):
            prev[i], p = fit_one(i, s, lam, prev[i])
            preds.append(p)
            run.bar.step(f"{spec.name} λ={lam:.0e}")
        sc = run.score(preds, splits)
        if best is None or sc.score_mm < best[1].score_mm:
            best, worse = (lam, sc, list(prev)), 0
            continue
        worse += 1
        if worse >= RIDGE_PATIENCE:
            left = len(spec.ridges) - 1 - j
            run.bar.skip(left * len(splits), f"{spec.name}: ridge sweep stopped")
            break
    assert best is not None
    return best


def _one_pass(
    run: _Run, spec: _Spec, fit_one: Any, lam: float, starts: list[Any]
) -> tuple[_Score, list[Any]]:
    """The random-row folds at the chosen λ (warm-started from the region folds' fits)."""
    fits, preds = [], []
    for i, s in enumerate(run.random):
        f, p = fit_one(i, s, lam, starts[i % len(starts)])
        fits.append(f)
        preds.append(p)
        run.bar.step(f"{spec.name} random-row CV")
    return run.score(preds, run.random), fits


def _geometric_fitter(run: _Run, spec: _Spec) -> Any:
    g = run.setup.geometry

    def fit_one(i: int, s: _Split, lam: float, prev: ChainFit | None) -> tuple[ChainFit, Tensor]:
        rows = s[0]
        if run.cv:
            rows = _subsample(
                rows, GEOMETRIC_SELECT_ROWS, torch.Generator().manual_seed(run.seed + i)
            )
        x0 = None if prev is None else prev.x
        f = run.setup.geom(run.th[rows], run.y[rows], spec.twists, lam, spec.compliance, x0)
        return f, chain_predict(g, f, run.held_theta(s))

    return fit_one


def _tt_prior(run: _Run, spec: _Spec) -> str | None:
    """The candidate whose fold models a TT candidate starts from (``None``: none fitted)."""
    if spec.prior == "registration":
        return "registration"
    geo = [n for n in ("geometric", "geometric + compliance") if n in run.scores]
    return min(geo, key=lambda n: run.scores[n].score_mm) if geo else None


def _prior_fits(run: _Run, name: str, splits: list[_Split], random: bool) -> list[ChainFit]:
    store = run.random_fits if random else run.fold_fits
    if name not in store:  # the registration, when it is not a candidate itself
        store[name] = [
            run.setup.geom(run.th[s[0]], run.y[s[0]], "none", 0.0, False, None) for s in splits
        ]
    return store[name]


def _tt_fitter(run: _Run, base: list[ChainFit]) -> Any:
    g = run.setup.geometry
    priors = [chain_model(g, f) for f in base]

    def fit_one(i: int, s: _Split, lam: float, prev: nn.Module | None) -> tuple[nn.Module, Tensor]:
        rows = _subsample(s[0], TT_SELECT_ROWS, torch.Generator().manual_seed(run.seed + i))
        mdl = _fit_tt(
            priors[i], run.th[rows], run.y[rows], run.setup, lam, prev, TT_SELECT_ITERATIONS
        )
        return mdl, _model_predict(mdl, run.held_theta(s), run.setup, run.n_pts)

    return fit_one


def _fit_candidate(run: _Run, spec: _Spec) -> None:
    """Fit and score one candidate on the selection splits (λ path) and the random folds."""
    per_row = run.setup.out_rows(run.y)
    min_fit_rows = min(int(s[0].numel()) for s in run.select + run.random)
    n_frames = _candidate_specs(run.setup, run.n_pts)[0].n_parameters
    n_par, prior = spec.n_parameters, None
    if spec.tt:
        prior = _tt_prior(run, spec)
        if prior is None:
            return _skip(run, spec, 0, "needs a fitted geometric candidate")
        probe = chain_model(run.setup.geometry, _prior_fits(run, prior, run.select, False)[0])
        tt0 = probe.model if isinstance(probe, CompliantModel) else probe
        assert isinstance(tt0, TensorTrainKBMap)
        n_par = tt0.num_parameters + (run.setup.d if isinstance(probe, CompliantModel) else 0)
    need = n_par if spec.twists in ("none", "offsets") and not spec.tt else n_frames + int(spec.tt)
    if min_fit_rows * per_row < need:
        return _skip(
            run, spec, n_par, f"{min_fit_rows} rows x {per_row} values < {need} parameters"
        )
    t0 = time.perf_counter()
    if prior is None:
        fitter, rfitter = _geometric_fitter(run, spec), _geometric_fitter(run, spec)
    else:
        fitter = _tt_fitter(run, _prior_fits(run, prior, run.select, False))
        rfitter = _tt_fitter(run, _prior_fits(run, prior, run.random, True)) if run.cv else None
    lam, sel, fits = _ridge_path(run, spec, fitter, run.select)
    rand = sel
    if run.cv:
        rand, rfits = _one_pass(run, spec, rfitter, lam, fits)
        run.random_scores[spec.name] = rand
        if not spec.tt:
            run.random_fits[spec.name] = rfits
    if not spec.tt:
        run.fold_fits[spec.name] = fits
    if not run.cv:
        run.val_models[spec.name] = fits[0] if spec.tt else chain_model(run.setup.geometry, fits[0])
    hyper: dict[str, Any] = {"ridge": lam} if len(spec.ridges) > 1 else {}
    if prior is not None:
        hyper["prior"] = prior
    run.hyper[spec.name] = hyper
    run.scores[spec.name] = sel
    run.results[spec.name] = _candidate(
        spec.name, n_par, rand, sel if run.cv else None, time.perf_counter() - t0, hyper
    )
    return None


def _choose(run: _Run) -> tuple[CalibrationCandidate, str]:
    """The one-standard-error choice (:func:`.selection.one_standard_error`) on the
    selection splits; a text saying what was chosen and why."""
    fitted = [run.results[n] for n in CANDIDATES if n in run.scores]
    if not fitted:
        run.bar.close()
        why = "; ".join(run.notes) if run.notes else "no candidate fitted"
        raise ValueError(f"no candidate could be fitted: {why}")
    ch = one_standard_error(
        [run.scores[c.name].sq for c in fitted], [c.n_parameters for c in fitted], run.clusters
    )
    chosen, best = fitted[ch.chosen], fitted[ch.best]
    sel = {c.name: run.scores[c.name].score_mm for c in fitted}
    if ch.chosen == ch.best:
        note = f"choice: {chosen.name!r}, the lowest {run.selected_on} score ({sel[chosen.name]:.3f} mm)"
    else:
        note = (
            f"choice: {chosen.name!r} ({chosen.n_parameters} parameters, {run.selected_on} score "
            f"{sel[chosen.name]:.3f} mm) is within one standard error of the lowest, "
            f"{best.name!r} ({best.n_parameters} parameters, {sel[best.name]:.3f} mm): "
            f"mean squared score difference {float(ch.differences[ch.chosen]) * 1e6:.3g} mm² "
            f"≤ SE {float(ch.standard_errors[ch.chosen]) * 1e6:.3g} mm² (fewer parameters win)"
        )
    return chosen, note


def _final_model(run: _Run, name: str, reg: ChainFit) -> tuple[nn.Module, ChainFit]:
    """Candidate ``name`` refitted on all training rows (CV) or its validation fit; and the
    geometric fit its frames come from (its own, or its TT prior's)."""
    specs = {s.name: s for s in _candidate_specs(run.setup, run.n_pts)}
    spec = specs[name]
    h = run.hyper[name]
    src = name if not spec.tt else h["prior"]
    if not run.cv:
        fits = run.fold_fits.get(src)
        return run.val_models[name], (fits[0] if fits else reg)
    if src in run.hyper:
        s = specs[src]
        fin = run.setup.geom(
            run.th,
            run.y,
            s.twists,
            run.hyper[src].get("ridge", 0.0),
            s.compliance,
            run.fold_fits[src][0].x,
        )
    else:
        fin = run.setup.geom(run.th, run.y, "none", 0.0, False, None)
    if spec.tt:
        m = run.th.shape[0]
        rows = _subsample(torch.arange(m), TT_FINAL_ROWS, torch.Generator().manual_seed(run.seed))
        final = _fit_tt(
            chain_model(run.setup.geometry, fin),
            run.th[rows],
            run.y[rows],
            run.setup,
            h["ridge"],
            None,
            200,
        )
    else:
        final = chain_model(run.setup.geometry, fin)
    run.bar.step(f"final fit: {name}")
    return final, fin


def _cap_notes(run: _Run) -> None:
    """Notes on the row caps of the cross-validated fits."""
    specs = {s.name: s for s in _candidate_specs(run.setup, run.n_pts)}
    if (
        run.cv
        and any(int(s[0].numel()) > TT_SELECT_ROWS for s in run.select)
        and any(specs[n].tt for n in run.scores)
    ):
        run.notes.append(
            f"TT candidates were chosen on fits to at most {TT_SELECT_ROWS} rows per split "
            f"(final fit: at most {TT_FINAL_ROWS})"
        )
    if run.cv and any(int(s[0].numel()) > GEOMETRIC_SELECT_ROWS for s in run.select):
        run.notes.append(
            f"geometric candidates were cross-validated on fits to at most "
            f"{GEOMETRIC_SELECT_ROWS} rows per split (final fit: all rows)"
        )


def _error_bound(run: _Run, name: str, final: nn.Module) -> ErrorBound:
    """The chosen candidate's bound from its held-out worst-point errors and their distances
    to the rows each was fitted on: the region and the random-row folds (CV: extrapolation
    and interpolation), or the validation rows; floored by the final model's mean squared
    worst-point error on the training rows."""
    scale = joint_scale(run.th)
    fitted = _model_predict(final, run.th, run.setup, run.n_pts)
    floor = float(_row_errors(fitted, run.y, run.setup.form)[2].pow(2).mean())
    if run.val is not None:
        dist = nearest_distance(run.val[0], run.th, scale)
        return ErrorBound.fit(run.scores[name].worst, dist, run.th, scale, floor)
    errs, dists = [], []
    for splits, sc in ((run.select, run.scores[name]), (run.random, run.random_scores[name])):
        dist = torch.zeros(run.th.shape[0], dtype=F64)
        for s in splits:
            assert s[1] is not None
            dist[s[1]] = nearest_distance(run.th[s[1]], run.th[s[0]], scale)
        errs.append(sc.worst)
        dists.append(dist)
    return ErrorBound.fit(torch.cat(errs), torch.cat(dists), run.th, scale, floor)


def _candidate(
    name: str,
    n_par: int,
    sc: _Score,
    region: _Score | None,
    seconds: float,
    hyper: dict[str, Any],
) -> CalibrationCandidate:
    nan = math.nan
    return CalibrationCandidate(
        name=name,
        n_parameters=n_par,
        position_rmse_mm=sc.rmse_mm,
        position_max_mm=sc.max_mm,
        rotation_mean_deg=sc.rot_deg,
        score=sc.score_mm,
        seconds=seconds,
        hyper=hyper,
        errors_mm=sc.per_mm,
        region_rmse_mm=nan if region is None else region.rmse_mm,
        region_rotation_mean_deg=nan if region is None else region.rot_deg,
        region_score=nan if region is None else region.score_mm,
    )
