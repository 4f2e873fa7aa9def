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
   (warm-started; stopped after ``RIDGE_PATIENCE`` values without improvement), on the data given: the ``validation`` set if
   there is one, else k-fold cross-validation of the training rows (folds from ``seed``; the
   λ of each candidate is the one with the lowest CV error, and that CV error is reported).
4. **Choice**: the candidate with the lowest score: the position RMSE (mm, over all points)
   for points; for poses ``sqrt(rmse_p² + (ℓ · rms_φ)²)`` with ``φ`` the rotation error (rad)
   and ``ℓ`` the arm's reach (the RMS distance of the nominal tool positions from the base
   origin): a rotation error counts like the position error it makes at the arm's reach. The
   same ``ℓ`` weighs rotations in every fit. With cross-validation the chosen candidate is
   refitted on all training rows.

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
from typing import Any

import torch
from torch import Tensor, nn

from .. import so3
from .._batch import as_float_tensor
from ..pose import features_to_pose
from ..tensor_train import ChainGeometry, TensorTrainKBMap, chain_geometry
from .checks import check_joint_origins, check_measurements, duplicate_groups, group_folds
from .compliance import CompliantModel, GravityLever, _features
from .frames import check_poses, hand_eye, make_rigid, register_points
from .geometric import ChainFit, CompliantChain, _chain, chain_model, chain_predict, fit_chain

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

    @property
    def skipped(self) -> bool:
        return bool(self.note)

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
        selected_on: ``"validation"`` or ``"k-fold CV"``.
        rot_length: ``ℓ`` (m) of the pose score.
        notes: remarks (skipped candidates, caps).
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
    ) -> None:
        self.model = model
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
        #: Every fitted candidate's model (with a validation set; with cross-validation
        #: only the chosen one is refitted on all rows). Not saved.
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
            (m,) (NaN unless poses)}``.
        """
        return measurement_errors(self, theta, measured)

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
        )

    # ------------------------------------------------------------------ report
    def table(self) -> str:
        """The candidates table (one line each, the chosen one marked ``*``)."""
        pose = self.form == "pose"
        nw = max([24] + [len(c.name) for c in self.candidates])
        head = f"  {'candidate':{nw}s} {'params':>6s} {'rmse mm':>8s} {'max mm':>8s}"
        head += f" {'rot deg':>8s}" if pose else ""
        head += f" {'score':>7s} {'time s':>7s}  hyper-parameters / note"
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
            row += f" {c.score:7.3f} {c.seconds:7.2f}  {hyp}"
            lines.append(row)
        return "\n".join(lines)

    def __str__(self) -> str:
        what = {"point": "1 point", "points": f"{self.n_points} points", "pose": "poses"}[self.form]
        lines = [
            f"Calibration: {self.n_samples} samples of {what}, {self.n_joints} joints; "
            f"chosen: {self.method!r} (lowest {self.selected_on} score"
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
        lines.extend(self.notes)
        return "\n".join(lines)

    def __repr__(self) -> str:
        return (
            f"Calibration(method={self.method!r}, form={self.form!r}, n_samples={self.n_samples}, "
            f"rejected={list(self.rejected)})"
        )


# ============================================================================== model state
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
    pe, rot = _errors_raw(pred, y, "pose" if cal.form == "pose" else "points")
    pos_mm = pe.sqrt() * 1000.0
    rot_deg = torch.full_like(pos_mm, math.nan) if rot is None else torch.rad2deg(rot)
    return {
        "n": int(th.shape[0]),
        "position_rmse_mm": float(pe.mean().sqrt()) * 1000.0,
        "position_max_mm": float(pos_mm.max()) if pos_mm.numel() else math.nan,
        "position_mm": pos_mm,
        "rotation_mean_deg": float(rot_deg.mean()) if rot is not None else math.nan,
        "rotation_max_deg": float(rot_deg.max()) if rot is not None else math.nan,
        "rotation_deg": rot_deg,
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
    name: str, n_par: int, sc: tuple[Any, ...], seconds: float, hyper: dict[str, Any]
) -> CalibrationCandidate:
    return CalibrationCandidate(
        name=name,
        n_parameters=n_par,
        position_rmse_mm=sc[0],
        position_max_mm=sc[1],
        rotation_mean_deg=sc[2],
        score=sc[3],
        seconds=seconds,
        hyper=hyper,
        errors_mm=sc[4],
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
            robot, theta, measured, validation, frame, tool, methods, folds, seed, progress, checks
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
) -> Calibration:
    t_start = time.perf_counter()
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
    th_t, y_t = th[tr_idx], y[tr_idx]
    m = th_t.shape[0]
    gen = torch.Generator().manual_seed(seed)

    # ---- evaluation splits: (fit rows, score rows) pairs; indices into th_t
    if val is not None:
        splits: list[tuple[Tensor, Tensor | None]] = [(torch.arange(m), None)]
        selected_on = "validation"
    else:
        held_rows = group_folds(duplicate_groups(th_t, y_t), folds, gen)  # copies: one fold
        k = len(held_rows)
        splits = []
        for held in held_rows:
            mask = torch.ones(m, dtype=torch.bool)
            mask[held] = False
            splits.append((mask.nonzero()[:, 0], held))
        selected_on = f"{k}-fold CV"
    min_fit_rows = min(int(s[0].numel()) for s in splits)
    per_row = setup.out_rows(y_t)
    n_frames = (6 if fit_base else 0) + (6 if form == "pose" else 3 * n_pts)
    pri_count = sum(t == "prismatic" for t in geometry.joint_types)
    n_params = {
        "registration": n_frames,
        "joint offsets": n_frames + d,
        "geometric": n_frames + 6 * d + pri_count,
        "geometric + compliance": n_frames + 7 * d + pri_count,
        "geometric + compliance + tilt": n_frames + 8 * d + pri_count,
    }
    notes: list[str] = []

    plan = [w for w in CANDIDATES if w in wanted]
    n_fits = len(splits) * (
        sum(1 for w in plan if w in ("registration", "joint offsets"))
        + len(GEOMETRIC_RIDGES) * sum(1 for w in plan if w.startswith("geometric"))
        + len(TT_RIDGES) * sum(1 for w in plan if w.startswith("TT"))
    ) + (0 if val is not None else 1)
    bar = _Progress(progress, n_fits)

    def evaluate(preds: list[Tensor]) -> tuple[float, float, float, float, tuple[float, ...]]:
        """Pooled held-out errors over the splits (validation: one 'split'):
        rmse mm, max mm, rotation mean deg, score mm, per-sample errors mm."""
        if val is not None:
            pe, rot = _errors_raw(preds[0], val[1], form)
        else:
            pe = torch.zeros(m, dtype=F64)
            rot = torch.zeros(m, dtype=F64) if form == "pose" else None
            for p, s in zip(preds, splits, strict=True):
                q = _errors_raw(p, y_t[s[1]], form)
                pe[s[1]] = q[0]
                if rot is not None and q[1] is not None:
                    rot[s[1]] = q[1]
        rmse = float(pe.mean().sqrt())
        per = tuple((pe.sqrt() * 1e3).tolist())
        if rot is None:
            return rmse * 1e3, max(per), math.nan, rmse * 1e3, per
        sc = math.sqrt(rmse**2 + rot_length**2 * float(rot.pow(2).mean()))
        return rmse * 1e3, max(per), float(torch.rad2deg(rot).mean()), sc * 1e3, per

    def held_theta(s: tuple[Tensor, Tensor | None]) -> Tensor:
        return val[0] if val is not None else th_t[s[1]]

    results: dict[str, CalibrationCandidate] = {}
    fold_models: dict[str, list[nn.Module]] = {}
    fold_fits: dict[str, list[ChainFit]] = {}
    choices: dict[str, dict[str, Any]] = {}

    def skip(name: str, n_par: int, why: str) -> None:
        results[name] = CalibrationCandidate(
            name, n_par, math.nan, math.nan, math.nan, math.inf, 0.0, {}, why
        )
        notes.append(f"{name}: skipped ({why})")

    # ---- geometric families
    geo_specs: dict[str, tuple[str, bool | str, tuple[float, ...]]] = {
        "registration": ("none", False, (0.0,)),
        "joint offsets": ("offsets", False, (0.0,)),
        "geometric": ("full", False, _this.GEOMETRIC_RIDGES),
        "geometric + compliance": ("full", True, _this.GEOMETRIC_RIDGES),
        "geometric + compliance + tilt": ("full", "tilt", _this.GEOMETRIC_RIDGES),
    }
    for name, (twists, comp, ridges) in geo_specs.items():
        if name not in plan:
            continue
        need = n_params[name] if twists != "full" else n_frames
        if min_fit_rows * per_row < need:
            skip(
                name, n_params[name], f"{min_fit_rows} rows x {per_row} values < {need} parameters"
            )
            bar.skip(len(ridges) * len(splits), f"{name}: skipped")
            continue
        t0 = time.perf_counter()
        best: tuple[float, Any, float, list[ChainFit]] | None = None
        worse = 0
        per_split_x: list[Tensor | None] = [None] * len(splits)
        for lam in ridges:  # large to small, warm-started
            fits: list[ChainFit] = []
            preds: list[Tensor] = []
            for i, s in enumerate(splits):
                rows = s[0]
                if val is None:
                    gi = torch.Generator().manual_seed(seed + i)
                    rows = _subsample(s[0], GEOMETRIC_SELECT_ROWS, gi)
                f = setup.geom(th_t[rows], y_t[rows], twists, lam, comp, per_split_x[i])
                per_split_x[i] = f.x
                fits.append(f)
                preds.append(chain_predict(geometry, f, held_theta(s)))
                bar.step(f"{name} λ={lam:.0e}")
            sc = evaluate(preds)
            if best is None or sc[3] < best[0]:
                best, worse = (sc[3], sc, lam, fits), 0
            else:
                worse += 1
                if worse >= RIDGE_PATIENCE:
                    left = len(ridges) - 1 - ridges.index(lam)
                    bar.skip(left * len(splits), f"{name}: ridge sweep stopped")
                    break
        assert best is not None
        _, sc, lam, fits = best
        fold_fits[name] = fits
        fold_models[name] = [chain_model(geometry, f) for f in fits]
        hyper = {"ridge": lam} if len(ridges) > 1 else {}
        choices[name] = {"twists": twists, "compliance": comp, "ridge": lam}
        results[name] = _candidate(name, n_params[name], sc, time.perf_counter() - t0, hyper)

    # ---- tensor-train families
    tt_base: dict[str, str] = {}
    if "TT, nominal prior" in plan:
        if "registration" not in fold_models:
            fits = [setup.geom(th_t[s[0]], y_t[s[0]], "none", 0.0, False, None) for s in splits]
            fold_models["registration"] = [chain_model(geometry, f) for f in fits]
        tt_base["TT, nominal prior"] = "registration"
    if "TT residual" in plan:
        geo = [
            n
            for n in ("geometric", "geometric + compliance")
            if n in results and not results[n].skipped
        ]
        if geo:
            tt_base["TT residual"] = min(geo, key=lambda n: results[n].score)
        else:
            skip("TT residual", 0, "needs a fitted geometric candidate")
            bar.skip(len(_this.TT_RIDGES) * len(splits), "TT residual: skipped")
    for name, base_name in tt_base.items():
        probe = fold_models[base_name][0]
        tt0 = probe.model if isinstance(probe, CompliantModel) else probe
        assert isinstance(tt0, TensorTrainKBMap)
        n_par = tt0.num_parameters + (d if isinstance(probe, CompliantModel) else 0)
        if min_fit_rows * per_row < n_frames + 1:
            skip(name, n_par, f"{min_fit_rows} rows x {per_row} values")
            bar.skip(len(_this.TT_RIDGES) * len(splits), f"{name}: skipped")
            continue
        t0 = time.perf_counter()
        best_t: tuple[float, Any, float] | None = None
        worse = 0
        starts: list[nn.Module | None] = [None] * len(splits)
        for lam in _this.TT_RIDGES:  # large to small, warm-started
            preds = []
            for i, s in enumerate(splits):
                rows = _subsample(s[0], TT_SELECT_ROWS, torch.Generator().manual_seed(seed + i))
                mdl = _fit_tt(
                    fold_models[base_name][i],
                    th_t[rows],
                    y_t[rows],
                    setup,
                    lam,
                    starts[i],
                    TT_SELECT_ITERATIONS,
                )
                starts[i] = mdl
                preds.append(_model_predict(mdl, held_theta(s), setup, n_pts))
                bar.step(f"{name} λ={lam:.0e}")
            sc = evaluate(preds)
            if best_t is None or sc[3] < best_t[0]:
                best_t, worse = (sc[3], sc, lam), 0
                if val is not None:
                    fold_models[name] = [starts[0]]  # type: ignore[list-item]
            else:
                worse += 1
                if worse >= RIDGE_PATIENCE:
                    left = len(_this.TT_RIDGES) - 1 - _this.TT_RIDGES.index(lam)
                    bar.skip(left * len(splits), f"{name}: ridge sweep stopped")
                    break
        assert best_t is not None
        _, sc, lam = best_t
        choices[name] = {"prior": base_name, "ridge": lam}
        results[name] = _candidate(
            name, n_par, sc, time.perf_counter() - t0, {"ridge": lam, "prior": base_name}
        )
        if val is None:
            fold_models.pop(name, None)
    if any(m_ > TT_SELECT_ROWS for m_ in (int(s[0].numel()) for s in splits)) and tt_base:
        notes.append(
            f"TT candidates were chosen on fits to at most {TT_SELECT_ROWS} rows per split "
            f"(final fit: at most {TT_FINAL_ROWS})"
        )
    if val is None and any(int(s[0].numel()) > GEOMETRIC_SELECT_ROWS for s in splits):
        notes.append(
            f"geometric candidates were cross-validated on fits to at most "
            f"{GEOMETRIC_SELECT_ROWS} rows per split (final fit: all rows)"
        )

    fitted = [c for c in results.values() if not c.skipped and math.isfinite(c.score)]
    if not fitted:
        bar.close()
        raise ValueError(
            "no candidate could be fitted: " + "; ".join(notes) if notes else "no candidate fitted"
        )
    chosen = min(fitted, key=lambda c: c.score)
    # ---- final models
    models: dict[str, nn.Module] = {}
    if val is not None:
        models = {
            n: fold_models[n][0] for n in results if n in fold_models and not results[n].skipped
        }
        final = models[chosen.name]
    else:
        ch = choices[chosen.name]
        if chosen.name in geo_specs:
            fin = setup.geom(
                th_t, y_t, ch["twists"], ch["ridge"], ch["compliance"], fold_fits[chosen.name][0].x
            )
            final = chain_model(geometry, fin)
        else:
            bn = ch["prior"]
            if bn in geo_specs and bn in choices:
                cb = choices[bn]
                fin = setup.geom(
                    th_t, y_t, cb["twists"], cb["ridge"], cb["compliance"], fold_fits[bn][0].x
                )
            else:
                fin = setup.geom(th_t, y_t, "none", 0.0, False, None)
            rows = _subsample(torch.arange(m), TT_FINAL_ROWS, torch.Generator().manual_seed(seed))
            final = _fit_tt(
                chain_model(geometry, fin), th_t[rows], y_t[rows], setup, ch["ridge"], None, 200
            )
        bar.step("final fit")
        models = {chosen.name: final}
    bar.close()

    # frames of the chosen model (its own for geometric ones, its prior's for TT ones)
    frame_src = chosen.name if chosen.name in geo_specs else choices[chosen.name]["prior"]
    if val is None:
        src_fit = fin  # the final refit (of the chosen model or of its prior)
    elif frame_src in fold_fits:
        src_fit = fold_fits[frame_src][0]
    else:
        src_fit = reg
    base_t, tool_t = src_fit.base, src_fit.tool
    geo_fit = src_fit if src_fit.twists == "full" else fold_fits.get("geometric", [None])[0]
    notes += plausibility + check_joint_origins(  # a swapped joint column: origins far off
        geometry, geo_fit, th_t, reach=rot_length, joint_names=getattr(robot, "joint_names", None)
    )
    if form_user == "point":
        tool_t = tool_t[0]

    def to_out(mdl: nn.Module) -> nn.Module:
        return mdl.to(dtype=out_dtype, device=out_device)

    cal = Calibration(
        model=to_out(final),
        method=chosen.name,
        candidates=[results[n] for n in CANDIDATES if n in results],
        base_transform=base_t.to(dtype=out_dtype, device=out_device),
        tool=tool_t.to(dtype=out_dtype, device=out_device),
        form=form_user,
        n_points=n_pts if form == "points" else 0,
        n_joints=d,
        rejected=sorted(rejected),
        rejected_errors_mm=[rejected[i] for i in sorted(rejected)],
        validation_rejected=sorted(val_rejected),
        validation_rejected_errors_mm=[val_rejected[i] for i in sorted(val_rejected)],
        selected_on=selected_on,
        rot_length=rot_length,
        notes=notes + [f"time: {time.perf_counter() - t_start:.1f} s"],
        n_samples=m_all,
    )
    cal.models = {n: (final if n == chosen.name else to_out(mm)) for n, mm in models.items()}
    return cal
