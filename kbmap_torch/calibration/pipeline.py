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

import copy
import math
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import torch
from torch import Tensor, nn

from .. import so3
from .._batch import as_float_tensor
from ..pose import features_to_pose
from ..tensor_train import ChainGeometry, TensorTrainKBMap, chain_geometry
from .chains import CalibratedChain
from .checks import check_joint_origins, check_measurements, duplicate_groups, group_folds
from .compliance import CompliantModel, GravityLever, _features
from .frames import check_poses, hand_eye, make_rigid, register_points
from .geometric import (
    ChainFit,
    CompliantChain,
    Identification,
    _chain,
    chain_model,
    chain_predict,
    fit_chain,
)
from .selection import joint_scale, nearest_distance, one_standard_error, region_folds
from .uncertainty import ErrorBound

if TYPE_CHECKING:
    from .export import ExportReport
    from .update import CalibrationUpdate

__all__ = [
    "CANDIDATES",
    "Calibration",
    "CalibrationCandidate",
    "calibrate",
    "measurement_errors",
]

F64 = torch.float64
CANDIDATES = (
    "registration",
    "joint offsets",
    "geometric",
    "geometric + compliance",
    "geometric + compliance + tilt",
    "TT, nominal prior",
    "TT residual",
)
"""Candidate names, in fitting order (``methods=`` takes a subset)."""
#: λ grids (per-sample mean squared error in m² + λ · ||penalised||²).
GEOMETRIC_RIDGES = tuple(10.0 ** (-k / 2) for k in range(4, 15))  # 1e-2 .. 1e-7, half decades
TT_RIDGES = tuple(10.0 ** (-k / 2) for k in range(0, 11))  # 1 .. 1e-5
#: The λ path (large to small, warm-started) stops after this many values without improvement.
RIDGE_PATIENCE = 3
GEOMETRIC_SELECT_ROWS = 1000
TT_SELECT_ROWS = 300
TT_SELECT_ITERATIONS = 40
TT_FINAL_ROWS = 1200
_OUTLIER_FACTOR = 6.0
_OUTLIER_FLOOR_M = 1e-3
_SCREEN_RIDGE = 1e-4  # the geometric model of the second outlier screen
_PLAIN_EVERY_S = 10.0  # plain progress lines (not a terminal): at least this often
_FORMAT = "kbmap_torch.calibration/1"
BOUND_LEVEL = 0.95
"""The level of the error bound :meth:`Calibration.errors` reports the coverage of."""
_this = sys.modules[__name__]  # grids read at call time (benchmarks may widen them)


# ============================================================================== results
@dataclass(frozen=True)
class CalibrationCandidate:
    """One candidate's figures (``position_rmse_mm`` etc. on validation or in CV).

    Attributes:
        name: one of :data:`CANDIDATES`.
        n_parameters: free numbers of the model.
        position_rmse_mm: position RMSE over all held-out points (mm).
        position_max_mm: largest held-out position error (mm).
        rotation_mean_deg: mean held-out rotation error (deg; NaN unless poses).
        score: the selection score (mm; see the module docstring).
        seconds: wall-clock time of this candidate's fits.
        hyper: chosen hyper-parameters (e.g. ``{"ridge": 1e-5}``).
        note: why it was skipped, or empty.
        errors_mm: per-sample held-out position errors (mm; RMS over the points), in
            validation-row order, or for cross-validation in training-row order (rejected
            training and validation rows left out).
        region_rmse_mm, region_rotation_mean_deg, region_score: the same figures in region
            cross-validation (folds of nearby configurations held out together,
            :func:`~kbmap_torch.calibration.selection.region_folds`): what the choice and the
            ridge λ are made on; NaN with a validation set (then ``score`` is chosen on).

    With cross-validation the ``position_*``, ``rotation_mean_deg``, ``score`` and
    ``errors_mm`` figures are the random-row CV at the λ chosen on the region folds.
    """

    name: str
    n_parameters: int
    position_rmse_mm: float
    position_max_mm: float
    rotation_mean_deg: float
    score: float
    seconds: float
    hyper: dict[str, Any] = field(default_factory=dict)
    note: str = ""
    errors_mm: tuple[float, ...] = ()
    region_rmse_mm: float = math.nan
    region_rotation_mean_deg: float = math.nan
    region_score: float = math.nan

    @property
    def skipped(self) -> bool:
        return bool(self.note)

    @property
    def selection_score(self) -> float:
        """The score the choice is made on: ``region_score`` (CV) or ``score`` (validation)."""
        return self.score if math.isnan(self.region_score) else self.region_score

    def to_dict(self) -> dict[str, Any]:
        return {
            "name": self.name,
            "n_parameters": self.n_parameters,
            "position_rmse_mm": self.position_rmse_mm,
            "position_max_mm": self.position_max_mm,
            "rotation_mean_deg": self.rotation_mean_deg,
            "score": self.score,
            "seconds": self.seconds,
            "hyper": dict(self.hyper),
            "note": self.note,
            "errors_mm": list(self.errors_mm),
            "region_rmse_mm": self.region_rmse_mm,
            "region_rotation_mean_deg": self.region_rotation_mean_deg,
            "region_score": self.region_score,
        }


def _as_model_input(theta: Any, d: int, name: str = "theta") -> Tensor:
    th = as_float_tensor(theta, name).detach()
    if th.dim() == 0 or th.shape[-1] != d:
        raise ValueError(f"{name}: expected shape (..., {d}) ({d} joints), got {tuple(th.shape)}")
    return th


class Calibration:
    """A calibrated robot in the measurement frame (returned by :func:`calibrate`).

    Attributes:
        model: the chosen model as an ``nn.Module`` in the measurement frame: ``theta (..., d)
            -> (..., 3)`` (one point), ``(..., 3 n)`` (``[x1, y1, z1, x2, ...]``) or
            ``(..., 12)`` (pose ``[x, y, z, R00, ..., R22]``); it has ``jacobian`` and works with
            :class:`~kbmap_torch.DampedLeastSquaresIK` (targets in the measurement frame).
        method: the chosen candidate's name.
        candidates: :class:`CalibrationCandidate` per candidate (skipped ones with a note).
        base_transform: ``(4, 4)`` measurement frame <- robot base (of the chosen model's
            start frames for TT models: the registration / geometric frame it started from).
        tool: ``(3,)``, ``(n, 3)`` points in the end-link frame or ``(4, 4)`` tool transform.
        form: ``"point"``, ``"points"`` or ``"pose"``; n_points: ``n`` (1 for a point, 0 pose).
        rejected: training row indices rejected as outliers; rejected_errors_mm: their
            registration errors.
        validation_rejected: validation row indices rejected by the same rule (their error
            under the registration fitted on the kept training rows); validation_rejected_errors_mm:
            those errors. Candidates are scored on the other validation rows.
        selected_on: ``"validation"`` or ``"k-fold region CV"``.
        rot_length: ``ℓ`` (m) of the pose score.
        notes: remarks (skipped candidates, caps, why the choice).
        bound: the :class:`~kbmap_torch.calibration.uncertainty.ErrorBound` behind
            :meth:`error_bound` (``None`` for files written before it existed).
        identification: the :class:`~kbmap_torch.calibration.geometric.Identification` of
            the chosen model's geometric fit (its own, or its TT prior's; ``None`` when that
            has no penalised parameters): how many parameter combinations the data determined,
            and the worst-determined ones.
    """

    def __init__(
        self,
        *,
        model: nn.Module,
        method: str,
        candidates: Sequence[CalibrationCandidate],
        base_transform: Tensor,
        tool: Tensor,
        form: str,
        n_points: int,
        n_joints: int,
        rejected: Sequence[int] = (),
        rejected_errors_mm: Sequence[float] = (),
        validation_rejected: Sequence[int] = (),
        validation_rejected_errors_mm: Sequence[float] = (),
        selected_on: str = "validation",
        rot_length: float = 0.0,
        notes: Sequence[str] = (),
        n_samples: int = 0,
        metadata: dict[str, Any] | None = None,
        bound: ErrorBound | None = None,
        identification: Identification | None = None,
        chain: CalibratedChain | None = None,
        online: dict[str, Any] | None = None,
    ) -> None:
        self.model = model
        #: The chain part (:class:`~.chains.CalibratedChain`: what a URDF holds and what
        #: :meth:`update` moves); ``None`` for files written before it existed.
        self.chain = chain
        #: The online-update state (:mod:`~.update`), plain data; ``None`` before the first.
        self.online = online
        self.bound = bound
        self.identification = identification
        self.method = method
        self.candidates = tuple(candidates)
        self.base_transform = base_transform
        self.tool = tool
        self.form = form
        self.n_points = int(n_points)
        self.n_joints = int(n_joints)
        self.rejected = tuple(int(i) for i in rejected)
        self.rejected_errors_mm = tuple(float(e) for e in rejected_errors_mm)
        self.validation_rejected = tuple(int(i) for i in validation_rejected)
        self.validation_rejected_errors_mm = tuple(float(e) for e in validation_rejected_errors_mm)
        self.selected_on = selected_on
        self.rot_length = float(rot_length)
        self.notes = tuple(notes)
        self.n_samples = int(n_samples)
        #: Plain data the caller attaches (the CLI: robot source, data columns); saved.
        self.metadata: dict[str, Any] = dict(metadata or {})
        #: Every fitted candidate's model (with a validation set, or ``calibrate(refit="all")``;
        #: else with cross-validation only the chosen one is refitted on all rows). Not saved.
        self.models: dict[str, nn.Module] = {}

    # ------------------------------------------------------------------ prediction
    @property
    def dtype(self) -> torch.dtype:
        return self.base_transform.dtype

    def predict(self, theta: Any) -> Tensor:
        """``theta (..., d)`` -> ``(..., 3)``, ``(..., n, 3)`` or ``(..., 4, 4)`` (as measured)."""
        return _predict(self.model, self.form, self.n_points, theta, self.n_joints)

    def errors(self, theta: Any, measured: Any) -> dict[str, Any]:
        """Errors of the model on new measurements (same form as in :func:`calibrate`).

        Returns:
            ``{"n", "position_rmse_mm", "position_max_mm", "position_mm" (m,) per-sample
            (RMS over the points), "rotation_mean_deg", "rotation_max_deg", "rotation_deg"
            (m,) (NaN unless poses), "bound_level"`` (:data:`BOUND_LEVEL`), ``"bound_mm"
            (m,)`` (:meth:`error_bound` at that level), ``"bound_coverage"`` (the share of
            samples whose worst-point position error is within it; NaN without a bound)}``.
        """
        return measurement_errors(self, theta, measured)

    def error_bound(self, theta: Any, level: float = 0.95) -> Tensor:
        """A bound (m) on the position error of each prediction (the measured point, the frame
        origin, the worst marker), calibrated on held-out residuals.

        It grows with the distance of ``theta`` from the measured configurations, as the
        held-out region-fold (or validation) errors grew with theirs; see
        :mod:`~kbmap_torch.calibration.uncertainty`. ``inf`` when too few rows were held out
        for ``level`` (``⌈(n + 1) level⌉ > n``).

        Args:
            theta: ``(m, d)`` joint values (rad, m).
            level: the share of predictions the bound is meant to hold for, in ``(0, 1)``.

        Returns:
            ``(m,)`` metres, in the calibration's dtype.

        Raises:
            ValueError: wrong shape or level, or no bound (a file from an older version).
        """
        if self.bound is None:
            raise ValueError("this calibration has no error bound (written by an older version)")
        th = _as_model_input(theta, self.n_joints)
        if th.dim() != 2:
            raise ValueError(f"theta: expected shape (m, {self.n_joints}), got {tuple(th.shape)}")
        _check_rows(th, "theta")
        return self.bound(th.to(F64).cpu(), level).to(dtype=self.dtype)

    # ------------------------------------------------------------------ export, update
    def to_urdf(
        self, path: str | Path, *, validation: tuple[Any, Any] | None = None
    ) -> ExportReport:
        """Write the calibrated chain as a URDF; see :func:`~.export.export_urdf`."""
        from .export import export_urdf

        return export_urdf(self, path, validation=validation)

    def parameter_table(self) -> dict[str, Any]:
        """The parameters as JSON-serialisable data; see :func:`~.export.parameter_table`."""
        from .export import parameter_table

        return parameter_table(self)

    def update(self, theta: Any, measured: Any, **options: Any) -> CalibrationUpdate:
        """Predict-then-update on new measurements (in place); ``options``: ``memory``,
        ``prior_m``, ``false_alarm_rate``, ``reference_errors``; see
        :func:`~.update.update_calibration`."""
        from .update import update_calibration

        return update_calibration(self, theta, measured, **options)

    # ------------------------------------------------------------------ persistence
    def state(self) -> dict[str, Any]:
        """Plain-data state (tensors, numbers, strings) for :meth:`save`."""
        return {
            "format": _FORMAT,
            "method": self.method,
            "candidates": [c.to_dict() for c in self.candidates],
            "base_transform": self.base_transform.detach().cpu(),
            "tool": self.tool.detach().cpu(),
            "form": self.form,
            "n_points": self.n_points,
            "n_joints": self.n_joints,
            "rejected": list(self.rejected),
            "rejected_errors_mm": list(self.rejected_errors_mm),
            "validation_rejected": list(self.validation_rejected),
            "validation_rejected_errors_mm": list(self.validation_rejected_errors_mm),
            "selected_on": self.selected_on,
            "rot_length": self.rot_length,
            "notes": list(self.notes),
            "n_samples": self.n_samples,
            "metadata": dict(self.metadata),
            "model": _model_state(self.model),
            "bound": None if self.bound is None else self.bound.state(),
            "identification": _identification_state(self.identification),
            "chain": None if self.chain is None else self.chain.state(),
            "online": self.online,
        }

    def save(self, path: str | Path) -> None:
        """Write the calibration (``torch.save`` of plain data; loads with ``weights_only``)."""
        torch.save(self.state(), str(path))

    @classmethod
    def load(cls, path: str | Path) -> Calibration:
        """Read a file written by :meth:`save` (``torch.load(weights_only=True)``).

        Raises:
            ValueError: the file is not a calibration file.
        """
        try:
            st = torch.load(str(path), map_location="cpu", weights_only=True)
        except FileNotFoundError:
            raise
        except Exception as exc:
            raise ValueError(f"{path}: not a kbmap_torch calibration file ({exc})") from exc
        if not isinstance(st, dict) or st.get("format") != _FORMAT:
            raise ValueError(f"{path}: not a kbmap_torch calibration file (format {_FORMAT})")
        cands = [
            CalibrationCandidate(
                **{**c, "hyper": dict(c.get("hyper", {})), "errors_mm": tuple(c["errors_mm"])}
            )
            for c in st["candidates"]
        ]
        return cls(
            model=_model_from_state(st["model"]),
            method=st["method"],
            candidates=cands,
            base_transform=st["base_transform"],
            tool=st["tool"],
            form=st["form"],
            n_points=st["n_points"],
            n_joints=st["n_joints"],
            rejected=st["rejected"],
            rejected_errors_mm=st["rejected_errors_mm"],
            validation_rejected=st.get("validation_rejected", ()),
            validation_rejected_errors_mm=st.get("validation_rejected_errors_mm", ()),
            selected_on=st["selected_on"],
            rot_length=st["rot_length"],
            notes=st["notes"],
            n_samples=st["n_samples"],
            metadata=st.get("metadata", {}),
            bound=None if st.get("bound") is None else ErrorBound.from_state(st["bound"]),
            identification=_identification_from_state(st.get("identification")),
            chain=None if st.get("chain") is None else CalibratedChain.from_state(st["chain"]),
            online=st.get("online"),
        )

    # ------------------------------------------------------------------ report
    def table(self) -> str:
        """The candidates table (one line each, the chosen one marked ``*``): with
        cross-validation the random-row figures, then ``region`` (position RMSE, mm) and
        ``r.score`` in region CV, on which the choice is made."""
        pose = self.form == "pose"
        region = self.selected_on.endswith("region CV")
        nw = max([24] + [len(c.name) for c in self.candidates])
        head = f"  {'candidate':{nw}s} {'params':>6s} {'rmse mm':>8s} {'max mm':>8s}"
        head += f" {'rot deg':>8s}" if pose else ""
        head += f" {'score':>7s} {'region':>7s} {'r.score':>7s}" if region else f" {'score':>7s}"
        head += f" {'time s':>7s}  hyper-parameters / note"
        lines = [head]
        for c in self.candidates:
            mark = "*" if c.name == self.method else " "
            if c.skipped:
                lines.append(f"{mark} {c.name:{nw}s} {c.n_parameters:6d}  skipped: {c.note}")
                continue
            hyp = ", ".join(
                f"{k}={v:.3g}" if isinstance(v, float) else f"{k}={v}" for k, v in c.hyper.items()
            )
            row = f"{mark} {c.name:{nw}s} {c.n_parameters:6d} {c.position_rmse_mm:8.3f} {c.position_max_mm:8.3f}"
            row += f" {c.rotation_mean_deg:8.4f}" if pose else ""
            row += f" {c.score:7.3f}"
            row += f" {c.region_rmse_mm:7.3f} {c.region_score:7.3f}" if region else ""
            row += f" {c.seconds:7.2f}  {hyp}"
            lines.append(row)
        return "\n".join(lines)

    def __str__(self) -> str:
        what = {"point": "1 point", "points": f"{self.n_points} points", "pose": "poses"}[self.form]
        lines = [
            f"Calibration: {self.n_samples} samples of {what}, {self.n_joints} joints; "
            f"chosen: {self.method!r} ({self.selected_on} score, one-SE rule"
            + (
                f"; score = sqrt(rmse² + (ℓ·rot)²), ℓ = {self.rot_length:.3f} m"
                if self.form == "pose"
                else ""
            )
            + ")",
            self.table(),
        ]
        file_lines = self.metadata.get("data_lines") or []  # the CLI: the file line per row
        if self.rejected:
            lines.append(
                "rejected training data rows (outliers; rows from 0"
                + (", file lines from 1" if file_lines else "")
                + "): "
                + ", ".join(
                    f"{i} ({f'line {file_lines[i]}, ' if i < len(file_lines) else ''}{e:.1f} mm)"
                    for i, e in zip(self.rejected, self.rejected_errors_mm, strict=True)
                )
            )
        if self.validation_rejected:
            lines.append(
                "rejected validation data rows (outliers; rows from 0): "
                + ", ".join(
                    f"{i} ({e:.1f} mm)"
                    for i, e in zip(
                        self.validation_rejected, self.validation_rejected_errors_mm, strict=True
                    )
                )
            )
        idn = self.identification
        if idn is not None:
            lines.append(
                f"identification: {idn.n_determined} of {idn.n_directions} parameter "
                f"combinations determined (noise {idn.noise_m * 1e3:.3f} mm, threshold "
                f"{idn.threshold:.2f} σ), the others kept at nominal; least determined: "
                + "; ".join(idn.worst)
            )
        lines.extend(self.notes)
        return "\n".join(lines)

    def __repr__(self) -> str:
        return (
            f"Calibration(method={self.method!r}, form={self.form!r}, n_samples={self.n_samples}, "
            f"rejected={list(self.rejected)})"
        )


# ============================================================================== model state
def _identification_state(ident: Identification | None) -> dict[str, Any] | None:
    if ident is None:
        return None
    return {
        "n_directions": ident.n_directions,
        "n_determined": ident.n_determined,
        "noise_m": ident.noise_m,
        "threshold": ident.threshold,
        "singular_values": ident.singular_values.cpu(),
        "worst": list(ident.worst),
    }


def _identification_from_state(st: dict[str, Any] | None) -> Identification | None:
    if st is None:
        return None
    return Identification(
        int(st["n_directions"]),
        int(st["n_determined"]),
        float(st["noise_m"]),
        float(st["threshold"]),
        st["singular_values"],
        tuple(st["worst"]),
    )


def _lever_state(lv: Any) -> dict[str, Any]:
    """A :class:`GravityLever`'s layout and tensors as plain data (model files)."""
    return {
        "joint_types": list(lv.joint_types),
        "prismatic_limits": [list(p) for p in lv.prismatic_limits],
        "origins": lv.origins.cpu(),
        "axes": lv.axes.cpu(),
        "end": lv.end.cpu(),
        "point": lv.point.cpu(),
    }


def _model_state(model: nn.Module) -> dict[str, Any]:
    if isinstance(model, CompliantChain):
        lv = model.lever
        return {
            "kind": "compliant chain",
            "form": model.form,
            "lever": _lever_state(lv),
            "buffers": {k: v.detach().cpu() for k, v in model.named_buffers() if "." not in k},
            "dtype": str(model.dtype).replace("torch.", ""),
        }
    tt = model.model if isinstance(model, CompliantModel) else model
    if not isinstance(tt, TensorTrainKBMap):
        raise TypeError(f"cannot save a {type(tt).__name__} model")
    cfg = tt.get_config()
    out: dict[str, Any] = {
        "config": {
            **cfg,
            "prismatic_limits": [list(map(float, p)) for p in cfg["prismatic_limits"]],
        },
        # tensors only: the layout (``_extra_state``) is stored under "config" and checked on load
        "state": {k: v.detach().cpu() for k, v in tt.state_dict().items() if isinstance(v, Tensor)},
        "dtype": str(tt.dtype).replace("torch.", ""),
        "compliance": None,
    }
    if isinstance(model, CompliantModel):
        lv = model.lever
        out["compliance"] = {**_lever_state(lv), "c": model.compliance.cpu()}
    return out


def _lever_from_state(lv: dict[str, Any]) -> GravityLever:
    """The inverse of :func:`_lever_state`."""
    geom = ChainGeometry(
        tuple(lv["joint_types"]),
        lv["origins"],
        lv["axes"],
        lv["end"],
        tuple(tuple(p) for p in lv["prismatic_limits"]),
    )
    return GravityLever(geom, lv["point"])


def _model_from_state(st: dict[str, Any]) -> nn.Module:
    if st.get("kind") == "compliant chain":
        b = st["buffers"]
        lever = _lever_from_state(st["lever"])
        geom = lever.geometry
        n = len(geom.joint_types)
        fit = ChainFit(
            form=st["form"],
            twists="full",
            origins=b["origins"],
            joint_twists=torch.zeros(n, 6, dtype=F64),
            prismatic_scale=b["prismatic_scale"],
            compliance=b["compliance"],
            lever=lever,
            base=b["base"],
            tool=b["tool"],
            ridge=0.0,
            n_parameters=0,
            objective=0.0,
            x=torch.zeros(0, dtype=F64),
            tilt=b["tilt"],
        )
        return CompliantChain(geom, fit).to(dtype=getattr(torch, st["dtype"]))
    cfg = dict(st["config"])
    dtype = getattr(torch, st["dtype"])
    tt = TensorTrainKBMap(
        cfg.pop("joint_types"),
        cfg.pop("out_features"),
        rank=cfg.pop("rank"),
        prismatic_limits=cfg.pop("prismatic_limits") or None,
        layout=cfg.pop("layout"),
        dtype=dtype,
    )
    tt.load_state_dict({**st["state"], "_extra_state": tt.get_extra_state()})
    c = st["compliance"]
    if c is None:
        return tt
    return CompliantModel(tt, _lever_from_state(c), c["c"])


# ============================================================================== input checks
def _form_of(measured: Tensor, name: str) -> str:
    if measured.dim() == 2 and measured.shape[1] == 3:
        return "point"
    if measured.dim() == 3 and tuple(measured.shape[1:]) == (4, 4):
        return "pose"
    if measured.dim() == 3 and measured.shape[2] == 3 and measured.shape[1] >= 1:
        return "points"
    raise ValueError(
        f"{name}: expected (m, 3) points, (m, n, 3) marker sets or (m, 4, 4) poses, "
        f"got shape {tuple(measured.shape)}"
    )


def _check_rows(t: Tensor, name: str) -> None:
    bad = (~torch.isfinite(t)).reshape(t.shape[0], -1).any(1)
    if bool(bad.any()):
        rows = bad.nonzero()[:, 0].tolist()
        more = f" (and {len(rows) - 5} more)" if len(rows) > 5 else ""
        raise ValueError(f"{name}: row(s) {rows[:5]}{more} contain NaN or inf; drop or repair them")


def _prepare(
    theta: Any, measured: Any, d: int, label: str, form: str | None = None
) -> tuple[Tensor, Tensor, str]:
    th = as_float_tensor(theta, f"{label} theta").detach().to(F64).cpu()
    if th.dim() != 2 or th.shape[1] != d:
        raise ValueError(
            f"{label} theta: expected shape (m, {d}) ({d} joints), got {tuple(th.shape)}"
        )
    y = as_float_tensor(measured, f"{label} measured").detach().to(F64).cpu()
    f = _form_of(y, f"{label} measured")
    if form is not None and f != form:
        raise ValueError(f"{label} measured: form {f!r} differs from the training data's {form!r}")
    if y.shape[0] != th.shape[0]:
        raise ValueError(f"{label}: theta has {th.shape[0]} rows but measured has {y.shape[0]}")
    _check_rows(th, f"{label} theta")
    _check_rows(y, f"{label} measured")
    if f == "pose":
        y = check_poses(y, f"{label} measured")
    elif f == "point":
        y = y[:, None, :]
    return th, y, f


# ============================================================================== evaluation
def _predict(model: nn.Module, form: str, n_points: int, theta: Any, d: int) -> Tensor:
    th = _as_model_input(theta, d)
    p = next(iter(model.buffers()), None)
    params = list(model.parameters())
    ref = params[0] if params else p
    assert ref is not None
    with torch.no_grad():
        out = model(th.to(dtype=ref.dtype, device=ref.device))
    if form == "point":
        return out
    if form == "points":
        return out.reshape(*out.shape[:-1], n_points, 3)
    return features_to_pose(out, project=True)


def _errors_raw(pred: Tensor, y: Tensor, form: str) -> tuple[Tensor, Tensor | None]:
    """Per-sample squared position error (mean over points, m²) and rotation angle (rad)."""
    if form == "pose":
        pe = (pred[:, :3, 3] - y[:, :3, 3]).pow(2).sum(-1)
        rot = so3.angle_between(so3.project(pred[:, :3, :3]), y[:, :3, :3])
        return pe, rot
    return (pred - y).pow(2).sum(-1).mean(-1), None


def measurement_errors(cal: Calibration, theta: Any, measured: Any) -> dict[str, Any]:
    """Errors of a :class:`Calibration` on new measurements; see :meth:`Calibration.errors`."""
    th, y, _ = _prepare(theta, measured, cal.n_joints, "eval", cal.form)
    pred = cal.predict(th).to(F64).cpu()
    if cal.form == "point":
        pred = pred[:, None]
    pe, rot, worst = _row_errors(pred, y, "pose" if cal.form == "pose" else "points")
    pos_mm = pe.sqrt() * 1000.0
    bound = torch.full_like(pos_mm, math.nan)
    if cal.bound is not None:
        bound = cal.bound(th, BOUND_LEVEL) * 1000.0
    cover = float((worst * 1000.0 <= bound).to(F64).mean()) if cal.bound is not None else math.nan
    rot_deg = torch.full_like(pos_mm, math.nan) if rot is None else torch.rad2deg(rot)
    return {
        "n": int(th.shape[0]),
        "position_rmse_mm": float(pe.mean().sqrt()) * 1000.0,
        "position_max_mm": float(pos_mm.max()) if pos_mm.numel() else math.nan,
        "position_mm": pos_mm,
        "rotation_mean_deg": float(rot_deg.mean()) if rot is not None else math.nan,
        "rotation_max_deg": float(rot_deg.max()) if rot is not None else math.nan,
        "rotation_deg": rot_deg,
        "bound_level": BOUND_LEVEL,
        "bound_mm": bound,
        "bound_coverage": cover,
    }


# ============================================================================== the set-up
@dataclass
class _Setup:
    """Everything the candidates share (float64, CPU)."""

    geometry: ChainGeometry
    form: str  # "points" or "pose" (internal; a single point is points with n = 1)
    fit_base: bool
    base0: Tensor
    tool0: Tensor
    lever: GravityLever
    rot_length: float
    d: int

    def out_rows(self, y: Tensor) -> int:
        return y.shape[1] * 3 if self.form == "points" else 12

    def geom(
        self,
        th: Tensor,
        y: Tensor,
        twists: str,
        ridge: float,
        compliance: bool | str,
        x0: Tensor | None,
    ) -> ChainFit:
        """``compliance``: ``False``, ``True`` (joint compliance) or ``"tilt"`` (+ bearing tilt)."""
        return fit_chain(
            self.geometry,
            th,
            y,
            self.form,
            base0=self.base0,
            tool0=self.tool0,
            fit_base=self.fit_base,
            twists=twists,
            lever=self.lever if compliance else None,
            tilt=compliance == "tilt",
            ridge=ridge,
            rot_length=self.rot_length,
            x0=x0,
            iterations=60 if x0 is None else 30,
            identify=twists == "full",
        )


def _nominal_a(geometry: ChainGeometry, th: Tensor) -> Tensor:
    """Nominal end-link poses ``(m, 4, 4)`` in the base frame."""
    blk = _chain(
        geometry,
        geometry.origins,
        None,
        torch.eye(4, dtype=F64),
        torch.eye(4, dtype=F64),
        "pose",
        _features(geometry, th),
    )
    return torch.cat(
        [blk, torch.tensor([[[0.0, 0, 0, 1]]], dtype=F64).expand(th.shape[0], 1, 4)], 1
    )


def _start_frames(
    a: Tensor, y: Tensor, form: str, fit_base: bool, tool_guess: Tensor | None
) -> tuple[Tensor, Tensor]:
    """Start values of ``Y`` and the tool from nominal end poses ``a`` and measurements."""
    eye = torch.eye(4, dtype=F64)
    if form == "pose":
        if fit_base:
            try:
                yb, x = hand_eye(a, y)
            except ValueError:
                yb, x = eye, eye
            if tool_guess is not None:
                x = tool_guess
                yb = register_points((a @ x)[:, :3, 3], y[:, :3, 3]) if a.shape[0] >= 3 else yb
            return yb, x
        if tool_guess is not None:
            return eye, tool_guess
        r_x = so3.project((a[:, :3, :3].mT @ y[:, :3, :3]).sum(0))
        p_x = torch.linalg.lstsq(
            a[:, :3, :3].reshape(-1, 3), (y[:, :3, 3] - a[:, :3, 3]).reshape(-1, 1)
        ).solution[:, 0]
        return eye, make_rigid(r_x, p_x)
    n = y.shape[1]
    pts = torch.zeros(n, 3, dtype=F64) if tool_guess is None else tool_guess.reshape(n, 3)
    yb = eye
    ra, pa = a[:, :3, :3], a[:, :3, 3]
    for _ in range(30 if fit_base else 1):
        if fit_base:
            src = (torch.einsum("mij,nj->mni", ra, pts) + pa[:, None]).reshape(-1, 3)
            try:
                yb = register_points(src, y.reshape(-1, 3))
            except ValueError:
                break
        # R_Y (R_A p_i + p_A) + t_Y = y_i  ->  R_A p_i = R_Yᵀ (y_i - t_Y) - p_A
        rhs = (y - yb[:3, 3]) @ yb[:3, :3] - pa[:, None]  # (m, n, 3)
        new = torch.stack(
            [
                torch.linalg.lstsq(ra.reshape(-1, 3), rhs[:, i].reshape(-1, 1)).solution[:, 0]
                for i in range(n)
            ]
        )
        if float((new - pts).abs().max()) < 1e-12:
            pts = new
            break
        pts = new
    return yb, pts


def _reach(a: Tensor, tool: Tensor, form: str) -> float:
    if form == "pose":
        p = (a @ tool)[:, :3, 3]
    else:
        p = torch.einsum("mij,j->mi", a[:, :3, :3], tool.mean(0)) + a[:, :3, 3]
    return max(float(p.pow(2).sum(-1).mean().sqrt()), 0.05)


# ============================================================================== TT candidates
def _tt_target(y: Tensor, form: str, c: float) -> Tensor:
    if form == "points":
        return y.reshape(y.shape[0], -1)
    p = y[:, :3, 3] / c
    return torch.cat([p, y[:, :3, :3].reshape(-1, 9)], dim=1)


def _scaled(tt: TensorTrainKBMap, factor: float) -> TensorTrainKBMap:
    """A pose TT whose translation column is multiplied by ``factor`` (a copy)."""
    out = copy.deepcopy(tt)
    with torch.no_grad():
        out.right[:, 3] *= factor
    return out


def _fit_tt(
    prior_model: nn.Module,
    th: Tensor,
    y: Tensor,
    setup: _Setup,
    ridge: float,
    start: nn.Module | None,
    iterations: int,
) -> nn.Module:
    """TT with a ridge toward ``prior_model``'s cores (behind its compliance, if any)."""
    comp = prior_model if isinstance(prior_model, CompliantModel) else None
    prior = comp.model if comp is not None else prior_model
    assert isinstance(prior, TensorTrainKBMap)
    th_c = th if comp is None else comp.corrected(th)
    c = setup.rot_length / math.sqrt(2.0) if setup.form == "pose" else 1.0
    tgt = _tt_target(y, setup.form, c)
    n_rows = y.shape[1] if setup.form == "points" else 1
    lam = ridge * th.shape[0] * (n_rows if setup.form == "points" else 1.0 / c**2)
    pri = _scaled(prior, 1.0 / c) if setup.form == "pose" else prior
    model = TensorTrainKBMap(
        prior.joint_types,
        prior.out_features,
        rank=prior.rank,
        prismatic_limits=list(prior.prismatic_limits) or None,
        layout=prior.layout,
        dtype=F64,
    )
    init = "prior"
    if start is not None:
        st = start.model if isinstance(start, CompliantModel) else start
        assert isinstance(st, TensorTrainKBMap)
        s2 = _scaled(st, 1.0 / c) if setup.form == "pose" else st
        model.load_state_dict(s2.state_dict())
        init = "current"
    model.fit(th_c, tgt, prior=pri, ridge=lam, init=init, max_iterations=iterations)
    if setup.form == "pose":
        with torch.no_grad():
            model.right[:, 3] *= c
    return model if comp is None else comp.with_model(model)


# ============================================================================== the driver
class _Progress:
    """A tqdm bar on a terminal; else (a log file, a pipe, no tqdm) plain timestamped lines
    ``[HH:MM:SS] calibrate: k/total what``: one per candidate, a skipped sweep, every
    ``_PLAIN_EVERY_S`` seconds within a candidate, and the last."""

    def __init__(self, enabled: bool, total: int) -> None:
        self.bar: Any = None
        self.enabled = enabled
        self.n = 0
        self.total = total
        self.last_t = -math.inf
        self.last_what = ""
        self.shown = -1
        if enabled and sys.stderr.isatty():
            try:
                from tqdm.auto import tqdm

                self.bar = tqdm(total=total, desc="calibrate", unit="fit", file=sys.stderr)
            except ImportError:  # the optional `progress` extra; fall back to plain lines
                self.bar = None

    def _line(self, what: str, force: bool = False) -> None:
        now = time.monotonic()
        head = what.split(" λ=")[0]
        if force or head != self.last_what or now - self.last_t >= _PLAIN_EVERY_S:
            stamp = time.strftime("%H:%M:%S")
            print(f"[{stamp}] calibrate: {self.n}/{self.total} {what}", file=sys.stderr, flush=True)
            self.last_t, self.last_what, self.shown = now, head, self.n

    def step(self, what: str) -> None:
        self.n += 1
        if self.bar is not None:
            self.bar.set_postfix_str(what, refresh=False)
            self.bar.update(1)
        elif self.enabled:
            self._line(what, force=self.n >= self.total)

    def skip(self, k: int, what: str) -> None:
        """Counts ``k`` planned fits that will not run (a ridge sweep stopped early, a
        candidate skipped), so the bar still ends at its total."""
        if k <= 0:
            return
        self.n += k
        if self.bar is not None:
            self.bar.set_postfix_str(what, refresh=False)
            self.bar.update(k)
        elif self.enabled:
            self._line(what, force=True)

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()
        elif self.enabled and self.shown != self.n:
            self._line("done", force=True)


def _model_predict(model: nn.Module, th: Tensor, setup: _Setup, n: int) -> Tensor:
    with torch.no_grad():
        out = model(th).to(F64)
    if setup.form == "points":
        return out.reshape(th.shape[0], n, 3)
    return features_to_pose(out, project=False)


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


def _subsample(idx: Tensor, cap: int, gen: torch.Generator) -> Tensor:
    if idx.numel() <= cap:
        return idx
    return idx[torch.randperm(idx.numel(), generator=gen)[:cap]].sort().values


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
        return _calibrate(
            robot,
            theta,
            measured,
            validation,
            frame,
            tool,
            methods,
            folds,
            seed,
            progress,
            checks,
            refit,
        )
    finally:
        torch.set_num_threads(threads)


def _calibrate(
    robot: Any,
    theta: Any,
    measured: Any,
    validation: tuple[Any, Any] | None,
    frame: str,
    tool: Any,
    methods: str | Sequence[str],
    folds: int,
    seed: int,
    progress: bool,
    checks: bool = True,
    refit: str = "chosen",
) -> Calibration:
    t_start = time.perf_counter()
    if refit not in ("chosen", "all"):
        raise ValueError(f"refit must be 'chosen' or 'all', got {refit!r}")
    # ---- options
    if frame not in ("unknown", "base"):
        raise ValueError(f"frame must be 'unknown' or 'base', got {frame!r}")
    if isinstance(methods, str):
        if methods != "auto":
            raise ValueError(f"methods: 'auto' or a list of {CANDIDATES}, got {methods!r}")
        wanted = list(CANDIDATES)
    else:
        wanted = list(methods)
        unknown = [m for m in wanted if m not in CANDIDATES]
        if unknown or not wanted:
            raise ValueError(f"methods: unknown {unknown}; expected names from {CANDIDATES}")
    if not isinstance(folds, int) or isinstance(folds, bool) or folds < 2:
        raise ValueError(f"folds must be an int >= 2, got {folds!r}")
    if not isinstance(seed, int) or isinstance(seed, bool):
        raise ValueError(f"seed must be an int, got {seed!r}")
    try:
        geometry = chain_geometry(robot)
    except (ValueError, AttributeError) as exc:
        raise TypeError(
            f"robot: expected a kbmap_torch.robots.Robot or a pytorch-kinematics SerialChain ({exc})"
        ) from exc
    d = geometry.n_joints
    out_dtype = getattr(robot, "dtype", F64)
    lower = getattr(robot, "lower", None)
    out_device = lower.device if isinstance(lower, Tensor) else torch.device("cpu")

    th, y, form_user = _prepare(theta, measured, d, "training")
    form = "pose" if form_user == "pose" else "points"
    n_pts = y.shape[1] if form == "points" else 0
    val: tuple[Tensor, Tensor] | None = None
    if validation is not None:
        if not (isinstance(validation, (tuple, list)) and len(validation) == 2):
            raise ValueError("validation: expected a pair (theta, measured)")
        vt, vy, _ = _prepare(validation[0], validation[1], d, "validation", form_user)
        if form == "points" and vy.shape[1] != n_pts:
            raise ValueError(f"validation measured: {vy.shape[1]} points, training has {n_pts}")
        val = (vt, vy)
    tool_guess: Tensor | None = None
    if tool is not None:
        tg = as_float_tensor(tool, "tool").detach().to(F64).cpu()
        want = {"point": (3,), "points": (n_pts, 3), "pose": (4, 4)}[form_user]
        if tuple(tg.shape) != want:
            raise ValueError(
                f"tool: expected shape {want} for {form_user} data, got {tuple(tg.shape)}"
            )
        if not bool(torch.isfinite(tg).all()):
            raise ValueError("tool: contains NaN or inf")
        tool_guess = check_poses(tg[None], "tool")[0] if form == "pose" else tg.reshape(-1, 3)
    m_all = th.shape[0]
    min_rows = 3 if frame == "unknown" else 1
    if m_all < min_rows:
        raise ValueError(f"need at least {min_rows} samples to calibrate, got {m_all}")

    # ---- frames and registration on all training rows
    fit_base = frame == "unknown"
    a = _nominal_a(geometry, th)
    base0, tool0 = _start_frames(a, y, form, fit_base, tool_guess)
    rot_length = _reach(a, tool0, form)
    lever_point = tool0[:3, 3] if form == "pose" else tool0.mean(0)
    setup = _Setup(
        geometry, form, fit_base, base0, tool0, GravityLever(geometry, lever_point), rot_length, d
    )
    reg = setup.geom(th, y, "none", 0.0, False, None)
    setup.base0, setup.tool0 = reg.base, reg.tool
    plausibility = check_measurements(  # units, angles, limits, copies (refusals: ValueError)
        geometry, th, y, form, reach=rot_length, registration=reg, validation=val,
        lower=getattr(robot, "lower", None), upper=getattr(robot, "upper", None),
        joint_names=getattr(robot, "joint_names", None), strict=checks,
    )  # fmt: skip
    keep = torch.ones(m_all, dtype=torch.bool)
    rejected: dict[int, float] = {}

    def per_sample_err(pred: Tensor, yy: Tensor) -> Tensor:
        pe, rot = _errors_raw(pred, yy, form)
        e = pe if rot is None else pe + (rot_length * rot) ** 2
        return e.sqrt()

    def screen(fit: ChainFit) -> bool:
        idx = keep.nonzero()[:, 0]
        err = per_sample_err(chain_predict(geometry, fit, th[idx]), y[idx])
        thr = max(_OUTLIER_FACTOR * float(err.median()), _OUTLIER_FLOOR_M)
        bad = err > thr
        if not bool(bad.any()) or int((~bad).sum()) < min_rows:
            return False
        for i, e in zip(idx[bad].tolist(), err[bad].tolist(), strict=True):
            rejected[int(i)] = e * 1000.0
            keep[int(i)] = False
        return True

    if screen(reg):
        reg = setup.geom(th[keep], y[keep], "none", 0.0, False, None)
        setup.base0, setup.tool0 = reg.base, reg.tool
    if m_all >= 8 and screen(setup.geom(th[keep], y[keep], "full", _SCREEN_RIDGE, False, None)):
        reg = setup.geom(th[keep], y[keep], "none", 0.0, False, None)
        setup.base0, setup.tool0 = reg.base, reg.tool
    setup.lever = GravityLever(
        geometry, setup.tool0[:3, 3] if form == "pose" else setup.tool0.mean(0)
    )
    # The validation rows get the first screen's rule against the final registration (fitted
    # on the kept training rows): a gross outlier there would distort every choice made on it.
    val_rejected: dict[int, float] = {}
    if val is not None:
        verr = per_sample_err(chain_predict(geometry, reg, val[0]), val[1])
        vthr = max(_OUTLIER_FACTOR * float(verr.median()), _OUTLIER_FLOOR_M)
        vbad = verr > vthr
        if bool(vbad.any()) and int((~vbad).sum()) >= 1:
            for i in vbad.nonzero()[:, 0].tolist():
                val_rejected[int(i)] = float(verr[i]) * 1000.0
            val = (val[0][~vbad], val[1][~vbad])
    tr_idx = keep.nonzero()[:, 0]
    run = _Run(
        setup=setup,
        th=th[tr_idx],
        y=y[tr_idx],
        val=val,
        n_pts=n_pts,
        seed=seed,
        bar=_Progress(False, 0),
        **_evaluation_splits(th[tr_idx], y[tr_idx], val, folds, seed),
    )
    cands = [c for c in _candidate_specs(setup, n_pts) if c.name in wanted]
    run.bar = _Progress(progress, _planned_fits(cands, run, refit))
    for spec in cands:
        _fit_candidate(run, spec)
    chosen, choice_note = _choose(run)
    final, src_fit = _final_model(run, chosen.name, reg)
    models = {chosen.name: final} if run.cv else dict(run.val_models)
    if refit == "all" and run.cv:
        models.update({n: _final_model(run, n, reg)[0] for n in run.scores if n != chosen.name})
    _cap_notes(run)
    run.bar.close()
    base_t, tool_t = src_fit.base, src_fit.tool
    geo_fit = src_fit if src_fit.twists == "full" else run.fold_fits.get("geometric", [None])[0]
    run.notes += plausibility + check_joint_origins(  # a swapped joint column: origins far off
        geometry, geo_fit, run.th, reach=rot_length, joint_names=getattr(robot, "joint_names", None)
    )
    if form_user == "point":
        tool_t = tool_t[0]

    def to_out(mdl: nn.Module) -> nn.Module:
        return mdl.to(dtype=out_dtype, device=out_device)

    cal = Calibration(
        model=to_out(final),
        method=chosen.name,
        candidates=[run.results[n] for n in CANDIDATES if n in run.results],
        base_transform=base_t.to(dtype=out_dtype, device=out_device),
        tool=tool_t.to(dtype=out_dtype, device=out_device),
        form=form_user,
        n_points=n_pts if form == "points" else 0,
        n_joints=d,
        rejected=sorted(rejected),
        rejected_errors_mm=[rejected[i] for i in sorted(rejected)],
        validation_rejected=sorted(val_rejected),
        validation_rejected_errors_mm=[val_rejected[i] for i in sorted(val_rejected)],
        selected_on=run.selected_on,
        rot_length=rot_length,
        notes=run.notes + [choice_note, f"time: {time.perf_counter() - t_start:.1f} s"],
        n_samples=m_all,
        bound=_error_bound(run, chosen.name, final),
        identification=src_fit.identification,
        chain=CalibratedChain.from_fit(geometry, src_fit, robot, fit_base=fit_base),
    )
    cal.models = {n: (cal.model if n == chosen.name else to_out(mm)) for n, mm in models.items()}
    return cal


# ============================================================================== choosing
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


def _row_errors(pred: Tensor, y: Tensor, form: str) -> tuple[Tensor, Tensor | None, Tensor]:
    """:func:`_errors_raw` and the worst point's position error (m) per row."""
    pe, rot = _errors_raw(pred, y, form)
    worst = pe.sqrt() if form == "pose" else (pred - y).norm(dim=-1).max(-1).values
    return pe, rot, worst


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


@dataclass(frozen=True)
class _Spec:
    """One candidate: name, parameter count and how it is fitted."""

    name: str
    n_parameters: int
    ridges: tuple[float, ...]
    twists: str = "none"  # geometric family: the fit_chain set-up
    compliance: bool | str = False
    prior: str = ""  # TT family: "registration" or "best geometric"

    @property
    def tt(self) -> bool:
        return bool(self.prior)


def _candidate_specs(setup: _Setup, n_pts: int) -> list[_Spec]:
    """The candidates of :data:`CANDIDATES`, in order (their parameter counts)."""
    d = setup.d
    n_frames = (6 if setup.fit_base else 0) + (6 if setup.form == "pose" else 3 * n_pts)
    pri = sum(t == "prismatic" for t in setup.geometry.joint_types)
    g = _this.GEOMETRIC_RIDGES
    return [
        _Spec("registration", n_frames, (0.0,)),
        _Spec("joint offsets", n_frames + d, (0.0,), "offsets"),
        _Spec("geometric", n_frames + 6 * d + pri, g, "full"),
        _Spec("geometric + compliance", n_frames + 7 * d + pri, g, "full", True),
        _Spec("geometric + compliance + tilt", n_frames + 8 * d + pri, g, "full", "tilt"),
        _Spec("TT, nominal prior", 0, _this.TT_RIDGES, prior="registration"),
        _Spec("TT residual", 0, _this.TT_RIDGES, prior="best geometric"),
    ]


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
