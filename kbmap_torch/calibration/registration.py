"""Stage 2 of :func:`~kbmap_torch.calibration.calibrate`: the frames' start values, the
registration (nominal kinematics + measurement frame + tool) and the outlier screen."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import torch
from torch import Tensor

from .. import so3
from ..tensor_train import ChainGeometry, chain_geometry
from .chain import ChainFit, _chain, chain_predict
from .checks import check_measurements
from .compliance import GravityLever, _features
from .frames import hand_eye, make_rigid, register_points
from .geometric import fit_chain

F64 = torch.float64

_OUTLIER_FACTOR = 6.0
_OUTLIER_FLOOR_M = 1e-3
_SCREEN_RIDGE = 1e-4  # the geometric model of the second outlier screen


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


def geometry_of(robot: Any) -> ChainGeometry:
    """The nominal chain of a :class:`~kbmap_torch.robots.Robot` or a pytorch-kinematics
    ``SerialChain``; ``TypeError`` for anything else."""
    try:
        return chain_geometry(robot)
    except (ValueError, AttributeError) as exc:
        raise TypeError(
            f"robot: expected a kbmap_torch.robots.Robot or a pytorch-kinematics SerialChain ({exc})"
        ) from exc


@dataclass
class _Registered:
    """The registration stage's result: the shared set-up (frames from the registration on
    the kept rows), the registration fit, which training rows were kept, the rejected rows
    with their errors (mm), the screened validation set and the plausibility notes."""

    setup: _Setup
    fit: ChainFit
    keep: Tensor  # (m,) bool
    rejected: dict[int, float]
    val: tuple[Tensor, Tensor] | None
    val_rejected: dict[int, float]
    plausibility: list[str]


def _row_error(pred: Tensor, y: Tensor, form: str, rot_length: float) -> Tensor:
    """Per row: ``sqrt(position² + (ℓ · rotation)²)`` (m), the outlier screen's error."""
    if form == "pose":
        pe = (pred[:, :3, 3] - y[:, :3, 3]).pow(2).sum(-1)
        rot = so3.angle_between(so3.project(pred[:, :3, :3]), y[:, :3, :3])
        return (pe + (rot_length * rot) ** 2).sqrt()
    return (pred - y).pow(2).sum(-1).mean(-1).sqrt()


def _outliers(err: Tensor, min_kept: int) -> Tensor | None:
    """Rows whose error exceeds ``_OUTLIER_FACTOR`` × the median (and ``_OUTLIER_FLOOR_M``);
    ``None`` when there are none or fewer than ``min_kept`` rows would remain."""
    bad = err > max(_OUTLIER_FACTOR * float(err.median()), _OUTLIER_FLOOR_M)
    if not bool(bad.any()) or int((~bad).sum()) < min_kept:
        return None
    return bad


def _screen(
    setup: _Setup,
    fit: ChainFit,
    th: Tensor,
    y: Tensor,
    keep: Tensor,
    rejected: dict[int, float],
    min_kept: int,
) -> bool:
    """Reject the kept rows that are outliers under ``fit`` (in place); whether any were."""
    idx = keep.nonzero()[:, 0]
    err = _row_error(
        chain_predict(setup.geometry, fit, th[idx]), y[idx], setup.form, setup.rot_length
    )
    bad = _outliers(err, min_kept)
    if bad is None:
        return False
    for i, e in zip(idx[bad].tolist(), err[bad].tolist(), strict=True):
        rejected[int(i)] = e * 1000.0
        keep[int(i)] = False
    return True


def register(
    geometry: ChainGeometry,
    th: Tensor,
    y: Tensor,
    form: str,
    *,
    fit_base: bool,
    tool_guess: Tensor | None,
    validation: tuple[Tensor, Tensor] | None,
    robot: Any,
    strict: bool,
) -> _Registered:
    """Stage 2 of ``calibrate``: start frames, the registration, the plausibility checks
    (:func:`~.checks.check_measurements`; refusals raise) and two outlier screens (the
    registration's errors, then the full geometric model's); the validation rows screened by
    the first rule against the final registration."""
    a = _nominal_a(geometry, th)
    base0, tool0 = _start_frames(a, y, form, fit_base, tool_guess)
    rot_length = _reach(a, tool0, form)
    lever_point = tool0[:3, 3] if form == "pose" else tool0.mean(0)
    setup = _Setup(
        geometry,
        form,
        fit_base,
        base0,
        tool0,
        GravityLever(geometry, lever_point),
        rot_length,
        geometry.n_joints,
    )
    reg = setup.geom(th, y, "none", 0.0, False, None)
    setup.base0, setup.tool0 = reg.base, reg.tool
    plausibility = check_measurements(  # units, angles, limits, copies (refusals: ValueError)
        geometry, th, y, form, reach=rot_length, registration=reg, validation=validation,
        lower=getattr(robot, "lower", None), upper=getattr(robot, "upper", None),
        joint_names=getattr(robot, "joint_names", None), strict=strict,
    )  # fmt: skip
    m = th.shape[0]
    min_kept = 3 if fit_base else 1
    keep = torch.ones(m, dtype=torch.bool)
    rejected: dict[int, float] = {}
    screens = [reg] + ([None] if m >= 8 else [])
    for fit in screens:
        if fit is None:  # the second screen: the full geometric model's errors
            fit = setup.geom(th[keep], y[keep], "full", _SCREEN_RIDGE, False, None)
        if _screen(setup, fit, th, y, keep, rejected, min_kept):
            reg = setup.geom(th[keep], y[keep], "none", 0.0, False, None)
            setup.base0, setup.tool0 = reg.base, reg.tool
    setup.lever = GravityLever(
        geometry, setup.tool0[:3, 3] if form == "pose" else setup.tool0.mean(0)
    )
    val, val_rejected = validation, {}
    if val is not None:
        verr = _row_error(chain_predict(geometry, reg, val[0]), val[1], form, rot_length)
        vbad = _outliers(verr, 1)
        if vbad is not None:
            val_rejected = {int(i): float(verr[i]) * 1000.0 for i in vbad.nonzero()[:, 0].tolist()}
            val = (val[0][~vbad], val[1][~vbad])
    return _Registered(setup, reg, keep, rejected, val, val_rejected, plausibility)
