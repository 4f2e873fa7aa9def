r"""The result of :func:`~kbmap_torch.calibration.calibrate`: :class:`Calibration` (prediction,
errors on new measurements, the error bound, save / load, the report) and
:class:`CalibrationCandidate`; the checks of measured data shared by fitting and evaluation."""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import torch
from torch import Tensor, nn

from .. import so3
from ..pose import features_to_pose
from .calibrated_chain import CalibratedChain
from .chain import Identification
from .inputs import _as_model_input, _check_rows, _prepare
from .model_state import (
    identification_from_state,
    identification_state,
    model_from_state,
    model_state,
)
from .uncertainty import ErrorBound

if TYPE_CHECKING:
    from .export import ExportReport
    from .update import CalibrationUpdate

F64 = torch.float64

__all__ = ["BOUND_LEVEL", "Calibration", "CalibrationCandidate", "measurement_errors"]

_FORMAT = "kbmap_torch.calibration/1"
BOUND_LEVEL = 0.95
"""The level of the error bound :meth:`Calibration.errors` reports the coverage of."""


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
        #: The chain part (:class:`~.calibrated_chain.CalibratedChain`: what a URDF holds and what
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
            "model": model_state(self.model),
            "bound": None if self.bound is None else self.bound.state(),
            "identification": identification_state(self.identification),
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
            model=model_from_state(st["model"]),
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
            identification=identification_from_state(st.get("identification")),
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


# ============================================================================== input checks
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


def _row_errors(pred: Tensor, y: Tensor, form: str) -> tuple[Tensor, Tensor | None, Tensor]:
    """:func:`_errors_raw` and the worst point's position error (m) per row."""
    pe, rot = _errors_raw(pred, y, form)
    worst = pe.sqrt() if form == "pose" else (pred - y).norm(dim=-1).max(-1).values
    return pe, rot, worst
