r"""``calibrate()``: the real robot from its measurements, choosing the model on held-out data.

Input: the nominal :class:`~kbmap_torch.robots.Robot`, joint values ``theta (m, d)`` and what
was measured, in the measurement's own frame (a camera, a laser tracker, a mocap system):

* ``(m, 3)``: one point on the end link (a marker, a reflector) -- form ``"point"``;
* ``(m, n, 3)``: the ``n`` points of a rigid marker body -- form ``"points"``;
* ``(m, 4, 4)``: the pose of a frame rigidly attached to the end link (a 6-D probe, a wrist
  camera's pose relative to a fixed target) -- form ``"pose"``.

Steps (all in float64 on the CPU; the result is copied to the robot's dtype and device):

1. **Frames.** Start values of the measurement frame ``Y`` and the tool ``X``: for poses the
   closed-form hand-eye solution of ``B_j = Y A_j X`` (:func:`~.frames.hand_eye`); for points
   alternating Kabsch (:func:`~.frames.register_points`) / linear tool solves from tool = 0.
   Then the registration (nominal kinematics + frames) by Levenberg-Marquardt.
2. **Outliers.** Rows whose registration error exceeds ``6 ×`` the median error (and 1 mm)
   are rejected, then once more with the full geometric model's errors (threshold ``6 ×``
   its median, at least 1 mm): a swapped marker or a mis-detected target is one such row.
   Rejected rows are reported by index (:attr:`Calibration.rejected`) and not used anywhere.
   Validation rows get the first rule against the final registration
   (:attr:`Calibration.validation_rejected`): candidates are scored on the others.
3. **Candidates**, each fitted and scored (:attr:`Calibration.candidates`):

   - ``registration``: nominal kinematics + frames (``6 + 3 n`` or 12 parameters);
   - ``joint offsets``: + one offset per joint;
   - ``geometric``: + a 6-D twist on every joint origin and the prismatic scales, ridge λ;
   - ``geometric + compliance``: + one gravity compliance per joint
     (:mod:`~.compliance`), ridge λ;
   - ``geometric + compliance + tilt``: + one bearing-tilt compliance per joint (the same
     gravity load bends the joint: the distal chain tilts by ``exp(e_k M⊥_k(θ))``), ridge λ;
     its model is a :class:`~.geometric.CompliantChain` (the chain product, not a TT);
   - ``TT, nominal prior``: a rank-4 tensor-train KB-Map, all cores free with a ridge toward
     the nominal cores, frames from the registration as start, λ chosen;
   - ``TT residual``: the same on top of the better of ``geometric`` and ``geometric +
     compliance`` (its cores as the prior, its compliance in front; a tilt has no TT form),
     λ chosen.

   Every λ is chosen inside, from a fixed half-decade grid walked from large to small
   (warm-started; stopped after ``RIDGE_PATIENCE`` values without improvement), on the data
   given: the ``validation`` set if there is one, else *region* cross-validation of the
   training rows (:func:`~.selection.region_folds`: k-means clusters of the configurations
   in normalised joint space, seeded by ``seed``, each held out whole, so a candidate is
   scored where it extrapolates); random-row k-fold CV at that λ is reported beside it.
   The geometric candidates keep the parameter combinations the data do not determine at
   nominal (``fit_chain(identify=True)``, :class:`~.geometric.Identification`).
4. **Choice**: the one-standard-error rule (:func:`~.selection.one_standard_error`): of the
   candidates whose held-out mean squared score exceeds the lowest by at most one standard
   error of the paired difference (clustered by region fold; per row on a validation set),
   the one with the fewest parameters. The score: the position RMSE (mm, over all points)
   for points; for poses ``sqrt(rmse_p² + (ℓ · rms_φ)²)`` with ``φ`` the rotation error (rad)
   and ``ℓ`` the arm's reach (the RMS distance of the nominal tool positions from the base
   origin): a rotation error counts like the position error it makes at the arm's reach. The
   same ``ℓ`` weighs rotations in every fit. With cross-validation the chosen candidate is
   refitted on all training rows (every candidate with ``refit="all"``).
5. **Error bound** (:meth:`Calibration.error_bound`, :mod:`~.uncertainty`): from the chosen
   candidate's held-out residuals (region and random folds, or validation) and their
   distances to the configurations they were not fitted on.

Cost (one thread: small dense problems gain nothing from more, and one thread makes a seed's
result bit-for-bit reproducible): geometric fits are O(m · P · d) per Levenberg-Marquardt iteration (``P ≤ 8 d + 12``);
a tensor-train fit is O(m · out · P_TT²) per iteration (``P_TT ≈ 48 d``), so TT fits use at
most ``TT_SELECT_ROWS`` rows while choosing and ``TT_FINAL_ROWS`` for the final model, and
cross-validated geometric fits at most ``GEOMETRIC_SELECT_ROWS`` (seeded subsamples; at 10+
residuals per parameter more rows change little but cost linearly; the chosen geometric
model is refitted on all rows).
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import torch
from torch import Tensor

from .._batch import as_float_tensor
from ..tensor_train import ChainGeometry
from .calibrated_chain import CalibratedChain
from .candidates import CANDIDATES, _candidate_specs
from .checks import check_joint_origins
from .choice import (
    _cap_notes,
    _choose,
    _error_bound,
    _evaluation_splits,
    _final_model,
    _fit_candidate,
    _planned_fits,
    _Run,
)
from .frames import check_poses
from .inputs import _prepare
from .progress import _Progress
from .registration import _Registered, geometry_of, register
from .result import BOUND_LEVEL, Calibration, CalibrationCandidate, measurement_errors

__all__ = [
    "BOUND_LEVEL",
    "CANDIDATES",
    "Calibration",
    "CalibrationCandidate",
    "calibrate",
    "measurement_errors",
]

F64 = torch.float64


def calibrate(
    robot: Any,
    theta: Any,
    measured: Any,
    *,
    validation: tuple[Any, Any] | None = None,
    frame: str = "unknown",
    tool: Any = None,
    methods: str | Sequence[str] = "auto",
    folds: int = 5,
    seed: int = 0,
    progress: bool = False,
    checks: bool = True,
    refit: str = "chosen",
) -> Calibration:
    r"""Calibrate ``robot`` from measurements; choose the model on held-out data.

    See the module docstring for the candidates, the choice and the cost.

    Args:
        robot: the nominal :class:`~kbmap_torch.robots.Robot` (or a pytorch-kinematics
            ``SerialChain``).
        theta: ``(m, d)`` joint values (rad, m).
        measured: ``(m, 3)`` one point, ``(m, n, 3)`` a rigid marker set or ``(m, 4, 4)`` poses
            of a frame on the end link, in the measurement frame (metres).
        validation: ``(theta_v, measured_v)`` to choose on; default k-fold CV on the training
            rows.
        frame: ``"unknown"`` (estimate the measurement frame) or ``"base"`` (the measurements
            are in the robot's base frame).
        tool: ``None`` (estimated) or a start guess ``(3,)``, ``(n, 3)`` or ``(4, 4)`` in the end
            link's frame.
        methods: ``"auto"`` (all of :data:`CANDIDATES`) or a subset of their names.
        folds: k of the cross-validation (≥ 2). seed: its fold assignment and subsamples.
        progress: show a progress bar (tqdm, the ``progress`` extra; else plain lines).
        checks: refuse implausible data (:mod:`~.checks`: joint values in degrees, positions
            in millimetres) with a ``ValueError`` naming the cause and the fix; ``False``
            turns the refusals into warnings. Exceeded joint limits, copied rows and joint
            origins far from the nominal ones are warnings either way.
        refit: ``"chosen"`` (with cross-validation only the chosen candidate is refitted on
            all rows) or ``"all"`` (every fitted candidate is, into
            :attr:`Calibration.models`: to compare them on new data).

    Returns:
        A :class:`Calibration`.

    Raises:
        ValueError: wrong shapes, NaN / inf rows, non-rigid poses (the row is named), unknown
            options, too few samples for every candidate, or (``checks``) implausible data.
    """
    # Small dense problems: threads only add synchronisation cost, and one thread makes the
    # reductions (hence the result for a seed) bit-for-bit reproducible.
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        options = {
            "methods": methods,
            "folds": folds,
            "seed": seed,
            "progress": progress,
            "checks": checks,
            "refit": refit,
        }
        return _calibrate(robot, theta, measured, validation, frame, tool, options)
    finally:
        torch.set_num_threads(threads)


@dataclass
class _Plan:
    """``calibrate``'s options, validated, and its data in float64 on the CPU (stage 1)."""

    geometry: ChainGeometry
    th: Tensor  # (m, d)
    y: Tensor  # (m, n, 3) points or (m, 4, 4) poses
    form_user: str  # "point", "points" or "pose"
    val: tuple[Tensor, Tensor] | None
    tool_guess: Tensor | None
    fit_base: bool
    wanted: list[str]
    folds: int
    seed: int
    progress: bool
    checks: bool
    refit: str
    out_dtype: torch.dtype
    out_device: torch.device
    robot: Any

    @property
    def form(self) -> str:
        """The internal form: ``"pose"`` or ``"points"`` (a single point is one of points)."""
        return "pose" if self.form_user == "pose" else "points"

    @property
    def n_points(self) -> int:
        return self.y.shape[1] if self.form == "points" else 0

    @property
    def min_rows(self) -> int:
        return 3 if self.fit_base else 1


def _check_options(
    frame: str, methods: str | Sequence[str], folds: int, seed: int, refit: str
) -> list[str]:
    """The candidate names wanted; ``ValueError`` naming a bad option."""
    if refit not in ("chosen", "all"):
        raise ValueError(f"refit must be 'chosen' or 'all', got {refit!r}")
    if frame not in ("unknown", "base"):
        raise ValueError(f"frame must be 'unknown' or 'base', got {frame!r}")
    if not isinstance(folds, int) or isinstance(folds, bool) or folds < 2:
        raise ValueError(f"folds must be an int >= 2, got {folds!r}")
    if not isinstance(seed, int) or isinstance(seed, bool):
        raise ValueError(f"seed must be an int, got {seed!r}")
    if isinstance(methods, str):
        if methods != "auto":
            raise ValueError(f"methods: 'auto' or a list of {CANDIDATES}, got {methods!r}")
        return list(CANDIDATES)
    wanted = list(methods)
    unknown = [m for m in wanted if m not in CANDIDATES]
    if unknown or not wanted:
        raise ValueError(f"methods: unknown {unknown}; expected names from {CANDIDATES}")
    return wanted


def _tool_guess(tool: Any, form_user: str, n_pts: int) -> Tensor | None:
    if tool is None:
        return None
    tg = as_float_tensor(tool, "tool").detach().to(F64).cpu()
    want = {"point": (3,), "points": (n_pts, 3), "pose": (4, 4)}[form_user]
    if tuple(tg.shape) != want:
        raise ValueError(f"tool: expected shape {want} for {form_user} data, got {tuple(tg.shape)}")
    if not bool(torch.isfinite(tg).all()):
        raise ValueError("tool: contains NaN or inf")
    return check_poses(tg[None], "tool")[0] if form_user == "pose" else tg.reshape(-1, 3)


def _plan(
    robot: Any,
    theta: Any,
    measured: Any,
    validation: tuple[Any, Any] | None,
    frame: str,
    tool: Any,
    options: dict[str, Any],
) -> _Plan:
    """Stage 1: every option and the data checked (``ValueError`` / ``TypeError``)."""
    wanted = _check_options(
        frame, options["methods"], options["folds"], options["seed"], options["refit"]
    )
    geometry = geometry_of(robot)
    d = geometry.n_joints
    th, y, form_user = _prepare(theta, measured, d, "training")
    val: tuple[Tensor, Tensor] | None = None
    if validation is not None:
        if not (isinstance(validation, (tuple, list)) and len(validation) == 2):
            raise ValueError("validation: expected a pair (theta, measured)")
        vt, vy, _ = _prepare(validation[0], validation[1], d, "validation", form_user)
        if form_user != "pose" and vy.shape[1] != y.shape[1]:
            raise ValueError(
                f"validation measured: {vy.shape[1]} points, training has {y.shape[1]}"
            )
        val = (vt, vy)
    lower = getattr(robot, "lower", None)
    plan = _Plan(
        geometry=geometry,
        th=th,
        y=y,
        form_user=form_user,
        val=val,
        tool_guess=_tool_guess(tool, form_user, y.shape[1] if form_user != "pose" else 0),
        fit_base=frame == "unknown",
        wanted=wanted,
        folds=options["folds"],
        seed=options["seed"],
        progress=options["progress"],
        checks=options["checks"],
        refit=options["refit"],
        out_dtype=getattr(robot, "dtype", F64),
        out_device=lower.device if isinstance(lower, Tensor) else torch.device("cpu"),
        robot=robot,
    )
    if th.shape[0] < plan.min_rows:
        raise ValueError(f"need at least {plan.min_rows} samples to calibrate, got {th.shape[0]}")
    return plan


def _fit_and_choose(plan: _Plan, reg: _Registered) -> tuple[_Run, CalibrationCandidate, str]:
    """Stages 3-4: every wanted candidate along its ridge path, then the one-SE choice."""
    tr = reg.keep.nonzero()[:, 0]
    th, y = plan.th[tr], plan.y[tr]
    run = _Run(
        setup=reg.setup,
        th=th,
        y=y,
        val=reg.val,
        n_pts=plan.n_points,
        seed=plan.seed,
        bar=_Progress(False, 0),
        **_evaluation_splits(th, y, reg.val, plan.folds, plan.seed),
    )
    specs = [c for c in _candidate_specs(reg.setup, plan.n_points) if c.name in plan.wanted]
    run.bar = _Progress(plan.progress, _planned_fits(specs, run, plan.refit))
    for spec in specs:
        _fit_candidate(run, spec)
    chosen, note = _choose(run)
    return run, chosen, note


def _assemble(
    plan: _Plan, reg: _Registered, run: _Run, chosen: CalibrationCandidate, note: str, t0: float
) -> Calibration:
    """Stage 5: the refit (the chosen candidate, or all), the frames, the bound, the notes."""
    final, src_fit = _final_model(run, chosen.name, reg.fit)
    models = {chosen.name: final} if run.cv else dict(run.val_models)
    if plan.refit == "all" and run.cv:
        models.update({n: _final_model(run, n, reg.fit)[0] for n in run.scores if n != chosen.name})
    _cap_notes(run)
    run.bar.close()
    geo_fit = src_fit if src_fit.twists == "full" else run.fold_fits.get("geometric", [None])[0]
    run.notes += reg.plausibility + check_joint_origins(  # a swapped joint column: origins far off
        plan.geometry,
        geo_fit,
        run.th,
        reach=reg.setup.rot_length,
        joint_names=getattr(plan.robot, "joint_names", None),
    )
    tool_t = src_fit.tool[0] if plan.form_user == "point" else src_fit.tool

    def to_out(mdl: Any) -> Any:
        return mdl.to(dtype=plan.out_dtype, device=plan.out_device)

    rej, vrej = reg.rejected, reg.val_rejected
    cal = Calibration(
        model=to_out(final),
        method=chosen.name,
        candidates=[run.results[n] for n in CANDIDATES if n in run.results],
        base_transform=to_out(src_fit.base),
        tool=to_out(tool_t),
        form=plan.form_user,
        n_points=plan.n_points,
        n_joints=plan.geometry.n_joints,
        rejected=sorted(rej),
        rejected_errors_mm=[rej[i] for i in sorted(rej)],
        validation_rejected=sorted(vrej),
        validation_rejected_errors_mm=[vrej[i] for i in sorted(vrej)],
        selected_on=run.selected_on,
        rot_length=reg.setup.rot_length,
        notes=run.notes + [note, f"time: {time.perf_counter() - t0:.1f} s"],
        n_samples=plan.th.shape[0],
        bound=_error_bound(run, chosen.name, final),
        identification=src_fit.identification,
        chain=CalibratedChain.from_fit(plan.geometry, src_fit, plan.robot, fit_base=plan.fit_base),
    )
    cal.models = {n: (cal.model if n == chosen.name else to_out(mm)) for n, mm in models.items()}
    return cal


def _calibrate(
    robot: Any,
    theta: Any,
    measured: Any,
    validation: tuple[Any, Any] | None,
    frame: str,
    tool: Any,
    options: dict[str, Any],
) -> Calibration:
    """The stages: options and data → registration and outlier screen → candidates on one
    ridge path each → choice → refit, frames and bound."""
    t0 = time.perf_counter()
    plan = _plan(robot, theta, measured, validation, frame, tool, options)
    reg = register(
        plan.geometry,
        plan.th,
        plan.y,
        plan.form,
        fit_base=plan.fit_base,
        tool_guess=plan.tool_guess,
        validation=plan.val,
        robot=robot,
        strict=plan.checks,
    )
    run, chosen, note = _fit_and_choose(plan, reg)
    return _assemble(plan, reg, run, chosen, note, t0)
