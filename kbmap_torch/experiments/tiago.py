r"""Calibration on real measurements: TIAGo torso + arm, Qualisys motion capture (Nov 2021).

Data: :mod:`kbmap_torch.datasets.tiago_mocap` (Thanh Nguyen / CNRS / Toward, figaroh-examples,
Apache-2.0). Protocol (the data's own, v1, frozen; upstream
``docs/development/tiago-mocap-heldout-protocol.md``):

1. fit on the training session only (37 postures);
2. choose every hyper-parameter (ridge, targets, ...) on the validation session only;
3. report once on the two confirmation sessions;

metric: norm RMSE of the BL point (``x1, y1, z1``) in mm over all postures, and on the "new"
postures (not repeated from training, inside the training range ± 0.05) separately.

Prior: TIAGo's nominal URDF from ``example-robot-data`` (``tiago_no_hand.urdf``, chain
``base_footprint -> arm_7_link``: torso prismatic + 7 revolute). The mocap frame and the
marker point are unknown: the tensor train's boundaries absorb them (left boundary = base
frame, as a free 3x4 affine map; right boundary = tool point(s)).

Models (all fitted on training only):

* **registration only** (9 parameters, the upstream baseline's definition): nominal FK, a rigid
  base transform and the marker point, by Gauss-Newton from an affine start;
* **affine registration**: nominal cores, both boundaries free (the TT fit with λ → ∞);
* **dense KB-Map**: the 8-DoF dense map (``3^7 · 2`` control points), ridge toward
  ``to_dense`` of the registered nominal model, λ chosen on validation;
* **TT calibration**: all cores free, ridge λ toward the nominal cores, boundaries free; the
  targets (BL only, or all four markers of the rigid body, ``layout="points"``) and λ chosen
  on validation;
* **geometric, TT form** (:func:`fit_geometric`): the rigid chain with a small twist on every
  joint origin (joint offsets included), prismatic scale, base frame and tool point(s), ridge
  on the twists; an exact TT (:meth:`TensorTrainKBMap.from_geometry`), so it extrapolates
  like a rigid chain;
* **geometric + compliance**: the same, evaluated at ``θ + c ⊙ τ(θ)`` with ``τ_k`` the gravity
  lever of a load at the hand about joint ``k`` (nominal FK, :class:`GravityTorqueFeatures`):
  one compliance per joint (SOURCE.md reports a non-geometric floor from wrist backlash);
* **+ TT residual**: free cores with a ridge toward that model's cores, on the corrected joints.

Every candidate's λ and targets are chosen on validation; the chosen model ("TT calibration")
is the lowest validation RMSE over all of them.

The upstream figures (registration only 4.87/4.58/4.22 mm, joint offsets 4.23/4.09/3.83, full
geometric calibration 3.07/2.83/2.44 on validation/confirmation/confirmation) are quoted from
``SOURCE.md`` (upstream's protocol document, section 4), not computed here.
"""

from __future__ import annotations

import dataclasses
import math
import time
import warnings
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
from torch import Tensor

from ..datasets.tiago_mocap import TiagoMocapSession, load_tiago_mocap, tiago_mocap_sessions
from ..fit import UnderdeterminedFitWarning
from ..layer import KBMapLayer
from ..tensor_train import ChainGeometry, TensorTrainKBMap, chain_geometry

__all__ = [
    "UPSTREAM_BASELINES",
    "GeometricCalibration",
    "GravityTorqueFeatures",
    "JointCorrected",
    "fit_geometric",
    "TiagoProtocolResult",
    "find_tiago_urdf",
    "load_tiago_robot",
    "register_rigid",
    "run_tiago_protocol",
    "format_tiago_table",
]

F64 = torch.float64
URDF_RELPATH = "example-robot-data/robots/tiago_description/robots/tiago_no_hand.urdf"
ROOT_LINK, END_LINK = "base_footprint", "arm_7_link"
DEFAULT_RIDGES = tuple(10.0 ** (k / 4.0) for k in range(-8, 5))  # 1e-2 .. 1e1
DEFAULT_DENSE_RIDGES = tuple(10.0 ** (k / 2.0) for k in range(-14, 3))  # 1e-7 .. 1e1
DEFAULT_TARGETS = ("bl", "points")
DEFAULT_GEOMETRIC_RIDGES = (1e-4, 1e-3, 1e-2, 3e-2, 1e-1)
DEFAULT_RESIDUAL_RIDGES = (0.03, 0.1, 0.3, 1.0, 3.0)

UPSTREAM_BASELINES: dict[str, dict[str, Any]] = {
    "registration only (9)": {
        "train": 3.37,
        "validation": 4.87,
        "confirmation": (4.58, 4.22),
        "new": (5.12, 4.85, 4.73),
    },
    "joint_offset (14)": {
        "train": 2.88,
        "validation": 4.23,
        "confirmation": (4.09, 3.83),
        "new": (4.47, 4.29, 4.13),
    },
    "full_params (31)": {
        "train": 1.64,
        "validation": 3.07,
        "confirmation": (2.83, 2.44),
        "new": (2.84, 2.75, 2.64),
    },
}
"""Upstream's published norm RMSE of BL (mm), fitted on training only (SOURCE.md; upstream
protocol doc section 4, macOS figures). Quoted, not computed here."""


# ------------------------------------------------------------------------------ robot
def find_tiago_urdf() -> Path:
    """Locate ``tiago_no_hand.urdf`` of the installed ``example-robot-data`` distribution.

    Looks through the distribution's recorded files (``importlib.metadata``), then under
    ``sys.prefix``. Raises ``FileNotFoundError`` naming the extra to install otherwise.
    """
    import importlib.metadata as md
    import sys

    try:
        dist = md.distribution("example-robot-data")
    except md.PackageNotFoundError:
        dist = None
    if dist is not None:
        for f in dist.files or ():
            if str(f).replace("\\", "/").endswith(URDF_RELPATH):
                path = Path(str(dist.locate_file(f)))
                if path.is_file():
                    return path
    for base in {Path(sys.prefix), Path(sys.base_prefix)}:
        for path in base.glob("lib/python*/site-packages/cmeel.prefix/share/" + URDF_RELPATH):
            if path.is_file():
                return path
        path = base / "share" / URDF_RELPATH
        if path.is_file():
            return path
    raise FileNotFoundError(
        "TIAGo URDF not found: install example-robot-data (pip install 'kbmap_torch[robots]')"
    )


def load_tiago_robot(dtype: torch.dtype = F64) -> Any:
    """The nominal TIAGo chain ``base_footprint -> arm_7_link`` as a :class:`~kbmap_torch.robots.Robot`."""
    from ..robots import load_urdf

    return load_urdf(find_tiago_urdf(), END_LINK, ROOT_LINK, dtype=dtype)


# ------------------------------------------------------------------------------ registration
def _so3_exp(w: Tensor) -> Tensor:
    angle = w.norm()
    k = torch.zeros(3, 3, dtype=w.dtype)
    k[0, 1], k[0, 2], k[1, 2] = -w[2], w[1], -w[0]
    k = k - k.T
    if float(angle) < 1e-12:
        return torch.eye(3, dtype=w.dtype) + k
    a = float(angle)
    return torch.eye(3, dtype=w.dtype) + math.sin(a) / a * k + (1 - math.cos(a)) / a**2 * (k @ k)


def _project_so3(m: Tensor) -> Tensor:
    u, _, vh = torch.linalg.svd(m)
    s = torch.ones(3, dtype=m.dtype)
    s[2] = torch.sign(torch.det(u @ vh))
    return u @ torch.diag(s) @ vh


def register_rigid(
    pose_model: TensorTrainKBMap, theta: Tensor, target: Tensor, *, iterations: int = 100
) -> TensorTrainKBMap:
    """Registration only: fit a rigid base transform ``(R, t)`` and a tool point ``p``.

    Minimises ``Σ_j ||R (R_fk(θ_j) p + p_fk(θ_j)) + t - y_j||²`` (9 parameters) by
    Gauss-Newton with a left-multiplicative rotation update, from the affine solution
    projected onto SO(3).

    Args:
        pose_model: the nominal chain as a ``layout="pose"`` model (:meth:`TensorTrainKBMap.from_robot`).
        theta: ``(m, d)``; target: ``(m, 3)``.

    Returns:
        A position model (nominal cores, left boundary ``[R | t]``, right boundary ``[p; 1]``):
        exactly the registered nominal FK.
    """
    if pose_model.layout != "pose":
        raise ValueError("register_rigid: pose_model must be a layout='pose' model")
    th = theta.to(F64)
    y = target.to(F64)
    with torch.no_grad():
        feats = pose_model(th).to(F64)
    p_fk, r_fk = feats[:, :3], feats[:, 3:].reshape(-1, 3, 3)
    # Affine start: nominal cores with both boundaries free (L = [A | l], right = [a; b]) gives
    # y ≈ A (R_fk a + p_fk b) + l b, so R ≈ proj(A b), p ≈ a / b, t ≈ l b.
    pos = _position_model_from_pose(
        pose_model, torch.eye(3, 4, dtype=F64), torch.tensor([0.0, 0, 0, 1])
    )
    aff = TensorTrainKBMap(
        pos.joint_types, 3, rank=pos.rank, prismatic_limits=pos.prismatic_limits, dtype=F64
    )
    aff.fit(th, y, prior=pos, ridge=1e12, max_iterations=50)
    left, right = aff.left.detach().to(F64), aff.right.detach().to(F64)[:, 0]
    b = float(right[3])
    rot = _project_so3(left[:, :3] * b)
    tool = right[:3] / b
    trans = left[:, 3] * b
    for _ in range(iterations):
        q = torch.einsum("bij,j->bi", r_fk, tool) + p_fk  # (m, 3) in the robot frame
        pred = q @ rot.T + trans
        e = (pred - y).reshape(-1)
        # d pred / d ω (left perturbation R <- exp(ω) R): -[R q]_x ; d/dt: I ; d/dp: R R_fk
        rq = q @ rot.T
        jw = torch.zeros(q.shape[0], 3, 3, dtype=F64)
        jw[:, 0, 1], jw[:, 0, 2], jw[:, 1, 2] = rq[:, 2], -rq[:, 1], rq[:, 0]
        jw[:, 1, 0], jw[:, 2, 0], jw[:, 2, 1] = -rq[:, 2], rq[:, 1], -rq[:, 0]
        jt = torch.eye(3, dtype=F64).expand(q.shape[0], 3, 3)
        jp = rot @ r_fk
        jac = torch.cat([jw, jt, jp], dim=2).reshape(-1, 9)
        step = torch.linalg.lstsq(jac, -e[:, None]).solution[:, 0]
        rot = _so3_exp(step[:3]) @ rot
        trans = trans + step[3:6]
        tool = tool + step[6:]
        if float(step.norm()) < 1e-13:
            break
    left_rt = torch.cat([rot, trans[:, None]], dim=1)
    return _position_model_from_pose(
        pose_model, left_rt, torch.cat([tool, torch.ones(1, dtype=F64)])
    )


def _position_model_from_pose(
    pose_model: TensorTrainKBMap, left: Tensor, point: Tensor
) -> TensorTrainKBMap:
    """Nominal cores of a pose model, with ``left (3, 4)`` and right ``T_end @ point (4,)``."""
    r = pose_model.rank
    m = TensorTrainKBMap(
        pose_model.joint_types,
        3,
        rank=r,
        prismatic_limits=pose_model.prismatic_limits or None,
        dtype=F64,
    )
    lft = torch.zeros(3, r, dtype=F64)
    lft[:, :4] = left
    rgt = pose_model.right.detach().to(F64) @ point.to(F64)  # (r,)
    with torch.no_grad():
        m.left.copy_(lft)
        for p, c in zip(m.cores, pose_model.cores, strict=True):
            p.copy_(c.detach().to(F64))
        m.right.copy_(rgt[:, None])
    return m


# ------------------------------------------------------------------------------ geometric calibration
def _exp_so3_series(w: Tensor) -> Tensor:
    """``exp([w]x)`` by its Taylor series (smooth at 0, autograd-friendly; |w| ≲ 1 rad)."""
    o = torch.zeros((), dtype=w.dtype)
    k = torch.stack(
        [
            torch.stack([o, -w[2], w[1]]),
            torch.stack([w[2], o, -w[0]]),
            torch.stack([-w[1], w[0], o]),
        ]
    )
    out = torch.eye(3, dtype=w.dtype)
    term = torch.eye(3, dtype=w.dtype)
    for n in range(1, 16):
        term = term @ k / n
        out = out + term
    return out


def _twist_matrix(xi: Tensor) -> Tensor:
    """``(6,) [ω, v] -> (4, 4)`` ``[[exp(ω), v], [0, 1]]`` (a small rigid perturbation)."""
    top = torch.cat([_exp_so3_series(xi[:3]), xi[3:, None]], dim=1)
    bottom = torch.tensor([[0.0, 0.0, 0.0, 1.0]], dtype=xi.dtype)
    return torch.cat([top, bottom], dim=0)


class JointCorrected(torch.nn.Module):
    """``f(θ + b ⊙ φ(θ))``: a model evaluated at corrected joint values (e.g. backlash).

    ``joint_features(θ (m, d)) -> (m, d)`` gives ``φ``; ``bias (d,)`` the fitted ``b``.
    """

    def __init__(self, model: TensorTrainKBMap, joint_features: Any, bias: Tensor) -> None:
        super().__init__()
        self.model = model
        self.joint_features = joint_features
        self.bias: Tensor
        self.register_buffer("bias", bias.detach().to(F64).clone())

    @property
    def n_joints(self) -> int:
        return int(self.bias.numel())

    def corrected(self, theta: Tensor) -> Tensor:
        """``theta (m, d) -> (m, d)``: ``θ + b ⊙ φ(θ)``."""
        th = theta.to(F64)
        return th + self.joint_features(th) * self.bias

    def with_model(self, model: TensorTrainKBMap) -> JointCorrected:
        """The same joint correction in front of another model."""
        return JointCorrected(model, self.joint_features, self.bias)

    def forward(self, theta: Tensor) -> Tensor:
        """``theta (m, d) -> (m, out)``."""
        return self.model(self.corrected(theta))


class GravityTorqueFeatures:
    """Per-joint gravity-load features of a nominal chain with a lumped load at a tool point.

    For joint ``k`` (world axis ``a_k`` through ``o_k``, nominal FK) and the load at ``p(θ)``,
    the gravity torque per unit weight is the lever ``τ_k = a_k · ((p - o_k) × g)`` (m, ``g``
    the unit gravity direction ``-z`` of the base frame). ``kind="sign"`` gives
    ``tanh(τ_k / lever_scale)`` (backlash: the joint settles on one side of its gear play, by
    the sign of the load); ``kind="linear"`` gives ``τ_k`` (joint compliance). Prismatic joints
    get 0 (their load never changes sign).

    Call: ``theta (m, d) -> (m, d)``.
    """

    def __init__(
        self,
        geometry: ChainGeometry,
        point: Tensor,
        *,
        kind: str = "sign",
        lever_scale: float = 0.02,
    ) -> None:
        if kind not in ("sign", "linear"):
            raise ValueError(f"kind must be 'sign' or 'linear', got {kind!r}")
        if not (math.isfinite(lever_scale) and lever_scale > 0):
            raise ValueError(f"lever_scale must be a finite float > 0, got {lever_scale!r}")
        self.geometry = geometry
        self.point = point.detach().to(F64).reshape(3)
        self.kind = kind
        self.lever_scale = float(lever_scale)
        self._cores = geometry.cores()

    def __call__(self, theta: Tensor) -> Tensor:
        g = self.geometry
        th = theta.detach().to(F64)
        m = th.shape[0]
        t = torch.eye(4, dtype=F64).expand(m, 4, 4)
        frames: list[Tensor] = []
        j_pri = 0
        for k, kind in enumerate(g.joint_types):
            frames.append(t @ g.origins[k])  # joint frame before its motion
            if kind == "prismatic":
                lo, hi = g.prismatic_limits[j_pri]
                j_pri += 1
                phi = torch.stack(
                    [torch.ones(m, dtype=F64), (th[:, k] - (lo + hi) / 2) / ((hi - lo) / 2)], 1
                )
            else:
                phi = torch.stack([torch.ones(m, dtype=F64), th[:, k].cos(), th[:, k].sin()], 1)
            t = t @ torch.einsum("bj,jac->bac", phi, self._cores[k])
        p = (t @ g.end)[:, :3, :3] @ self.point + (t @ g.end)[:, :3, 3]  # (m, 3)
        grav = torch.tensor([0.0, 0.0, -1.0], dtype=F64)
        out = torch.zeros(m, g.n_joints, dtype=F64)
        for k, kind in enumerate(g.joint_types):
            if kind == "prismatic":
                continue
            fr = frames[k]
            axis = fr[:, :3, :3] @ g.axes[k]
            lever = torch.linalg.cross(p - fr[:, :3, 3], grav.expand(m, 3))
            out[:, k] = (axis * lever).sum(-1)
        return torch.tanh(out / self.lever_scale) if self.kind == "sign" else out


@dataclass
class GeometricCalibration:
    """A rigid-chain calibration: per-joint origin perturbations, base frame and tool points.

    Attributes:
        model: the calibrated chain as an exact :class:`TensorTrainKBMap` (``layout="vector"``
            for one tool point, ``"points"`` for several).
        joint_twists: ``(d, 6)`` ``[ω, v]`` per joint: ``O_k ← O_k · [[exp(ω), v], [0, 1]]``
            (``ω`` along the joint axis is the joint offset).
        prismatic_scale: ``(d_p,)`` relative scale errors of the prismatic joints.
        left: ``(3, 4)`` base transform ``[R | t]`` (robot base -> measurement frame).
        points: ``(n, 3)`` tool points in the end frame.
        ridge: λ of the penalty ``λ (||twists||² + ||scale||²)`` (m², rad² / m² units mixed
            as SI).
        train_rmse_mm: Euclidean RMSE over all fitted points (mm).
        n_parameters: free numbers (``6 d + d_p + 6 + 3 n``; the ridge makes the redundant
            combinations determinate).
    """

    model: Any
    joint_bias: Tensor
    joint_twists: Tensor
    prismatic_scale: Tensor
    left: Tensor
    points: Tensor
    ridge: float
    train_rmse_mm: float
    n_parameters: int


def fit_geometric(
    geometry: ChainGeometry,
    theta: Tensor,
    target: Tensor,
    *,
    ridge: float,
    left0: Tensor,
    points0: Tensor,
    sample_weight: Tensor | None = None,
    joint_features: Any = None,
    max_nfev: int = 200,
) -> GeometricCalibration:
    """Geometric calibration as a constrained TT fit: perturb each joint origin by a small twist.

    Minimises ``Σ_j w_j Σ_i ||f_i(θ_j) - y_ji||² + λ (Σ_k ||ξ_k||² + ||s||²)`` over the joint
    twists ``ξ_k`` (6 per joint, penalised), the prismatic scale errors ``s`` (penalised), the
    base frame (a free twist on ``left0``) and the tool points (free), by Levenberg-Marquardt
    (scipy) with the autograd Jacobian. ``f_i(θ) = [R | t] O_1 Δ_1 J_1(θ_1) ⋯ T_end [p_i; 1]``,
    so the result is a rigid chain: it extrapolates like one, unlike free cores.

    Args:
        geometry: the nominal chain (:func:`~kbmap_torch.tensor_train.chain_geometry`).
        theta: ``(m, d)``; target: ``(m, n, 3)`` points (``n = 1``: BL only).
        ridge: λ ≥ 0.
        left0: ``(3, 4)`` initial base transform (e.g. from :func:`register_rigid`).
        points0: ``(n, 3)`` initial tool points.
        sample_weight: ``(m,)`` non-negative weights.
        max_nfev: function evaluations for the solver.
    """
    import numpy as np
    from scipy.optimize import least_squares

    if target.dim() != 3 or target.shape[-1] != 3 or target.shape[0] != theta.shape[0]:
        raise ValueError(
            f"target: expected (m, n, 3) with m = {theta.shape[0]}, got {tuple(target.shape)}"
        )
    if not (math.isfinite(ridge) and ridge >= 0):
        raise ValueError(f"ridge must be a finite float >= 0, got {ridge!r}")
    th, y = theta.to(F64), target.to(F64)
    m, n = y.shape[0], y.shape[1]
    d = geometry.n_joints
    pri = [k for k, t in enumerate(geometry.joint_types) if t == "prismatic"]

    def features(t: Tensor) -> list[Tensor]:
        """``[1, cos, sin]`` / ``[1, s]`` rows per joint (differentiable in ``t``)."""
        out: list[Tensor] = []
        j = 0
        one = torch.ones(t.shape[0], dtype=F64)
        for k, kind in enumerate(geometry.joint_types):
            if kind == "prismatic":
                lo, hi = geometry.prismatic_limits[j]
                j += 1
                out.append(torch.stack([one, (t[:, k] - (lo + hi) / 2) / ((hi - lo) / 2)], 1))
            else:
                out.append(torch.stack([one, t[:, k].cos(), t[:, k].sin()], 1))
        return out

    sw = None if sample_weight is None else sample_weight.to(F64).sqrt()
    n_tw, n_s = 6 * d, len(pri)
    feat = None if joint_features is None else joint_features(th).to(F64)  # (m, d)
    n_b = 0 if feat is None else d
    sizes = [n_tw, n_s, n_b, 6, 3 * n]
    offs = [0]
    for z in sizes:
        offs.append(offs[-1] + z)
    rot0, t0 = left0[:, :3].to(F64), left0[:, 3].to(F64)
    p0 = points0.to(F64).reshape(n, 3)
    sqrt_lam = math.sqrt(ridge)

    def unpack(x: Tensor) -> tuple[Tensor, Tensor, Tensor, Tensor, Tensor]:
        tw = x[offs[0] : offs[1]].reshape(d, 6)
        sc = x[offs[1] : offs[2]]
        base = x[offs[3] : offs[4]]
        pts = p0 + x[offs[4] : offs[5]].reshape(n, 3)
        origins = torch.stack([geometry.origins[k] @ _twist_matrix(tw[k]) for k in range(d)])
        left = torch.cat([_exp_so3_series(base[:3]) @ rot0, (t0 + base[3:])[:, None]], dim=1)
        return origins, sc, left, pts, tw

    def residual(x: Tensor) -> Tensor:
        origins, sc, left, pts, _ = unpack(x)
        cores = geometry.cores(origins, sc if n_s else None)
        phis = features(th if feat is None else th + feat * x[offs[2] : offs[3]])
        hom = torch.cat([pts.T, torch.ones(1, n, dtype=F64)], dim=0)
        w = (geometry.end @ hom).expand(m, 4, n)
        for k in range(d - 1, -1, -1):
            ck = torch.einsum("bj,jac->bac", phis[k], cores[k])
            w = ck @ w
        pred = torch.einsum("pa,ban->bnp", left, w)  # (m, n, 3)
        e = pred - y
        if sw is not None:
            e = e * sw[:, None, None]
        return torch.cat([e.reshape(-1), sqrt_lam * x[: offs[3]]])

    def fun(xn: Any) -> Any:
        return residual(torch.from_numpy(xn)).numpy()

    def jac(xn: Any) -> Any:
        return torch.func.jacfwd(residual)(torch.from_numpy(xn)).numpy()

    x0 = np.zeros(offs[-1])
    sol = least_squares(fun, x0, jac=jac, method="lm", max_nfev=max_nfev, xtol=1e-12, ftol=1e-12)
    x = torch.from_numpy(sol.x)
    with torch.no_grad():
        origins, sc, left, pts, tw = unpack(x)
        e = residual(x)[: m * n * 3].reshape(m, n, 3)
    model: Any = TensorTrainKBMap.from_geometry(
        geometry,
        left=left,
        points=pts[0] if n == 1 else pts,
        origins=origins,
        prismatic_scale=sc if n_s else None,
        dtype=F64,
    )
    bias = x[offs[2] : offs[3]].clone()
    if joint_features is not None:
        model = JointCorrected(model, joint_features, bias)
    return GeometricCalibration(
        joint_bias=bias,
        model=model,
        joint_twists=tw.detach().clone(),
        prismatic_scale=sc.detach().clone(),
        left=left.detach().clone(),
        points=pts.detach().clone(),
        ridge=float(ridge),
        train_rmse_mm=float(e.norm(dim=-1).pow(2).mean().sqrt()) * 1000.0,
        n_parameters=offs[-1],
    )


# ------------------------------------------------------------------------------ evaluation
def _errors_mm(model: Any, s: TiagoMocapSession) -> Tensor:
    with torch.no_grad():
        pred = model(s.theta.to(F64))[:, :3].to(F64)
    return (pred - s.bl).norm(dim=1) * 1000.0


def _rmse(e: Tensor, mask: Tensor | None = None) -> float:
    if mask is not None:
        e = e[mask]
    return float(e.pow(2).mean().sqrt()) if e.numel() else float("nan")


def _groups(model: Any, s: TiagoMocapSession) -> dict[str, float]:
    e = _errors_mm(model, s)
    return {
        "all": _rmse(e),
        "repeated": _rmse(e, s.repeated),
        "new": _rmse(e, s.new),
        "out_of_range": _rmse(e, s.out_of_range),
        "max": float(e.max()),
    }


@dataclass
class TiagoProtocolResult:
    """Everything :func:`run_tiago_protocol` measured (mm; see :meth:`to_json`).

    Attributes:
        rows: ``{model name: {"train", "validation", "confirmation": [2], "new": [3],
            "groups": {...}, "n_parameters", "hyper": {...}}}`` for the models computed here.
        chosen: the TT calibration's hyper-parameters chosen on validation.
        validation_scan: ``[{"model", "targets", "ridge", ..., "validation_rmse_mm",
            "train_rmse_mm"}]`` for every candidate (validation only: the confirmation sets are read once, for the chosen
            models).
        sessions: ``{role label: session id}``; counts: postures per group per session.
        time_s: wall-clock seconds.
    """

    rows: dict[str, dict[str, Any]]
    chosen: dict[str, Any]
    validation_scan: list[dict[str, Any]]
    sessions: dict[str, str]
    counts: dict[str, dict[str, int]]
    time_s: float
    notes: list[str] = field(default_factory=list)

    def to_json(self) -> dict[str, Any]:
        """JSON-ready dict; top-level keys ``validation_rmse_mm``, ``confirmation_rmse_mm``
        (two), ``new_postures_confirmation_rmse_mm`` (two) and ``chosen`` are the chosen TT
        calibration's."""
        tt = self.rows["TT calibration (ours)"]
        return {
            "validation_rmse_mm": tt["validation"],
            "confirmation_rmse_mm": list(tt["confirmation"]),
            "new_postures_confirmation_rmse_mm": list(tt["new"][1:]),
            "chosen": self.chosen,
            "models": self.rows,
            "upstream_baselines_quoted": {
                k: {**v, "confirmation": list(v["confirmation"]), "new": list(v["new"])}
                for k, v in UPSTREAM_BASELINES.items()
            },
            "upstream_source": "SOURCE.md (upstream docs/development/tiago-mocap-heldout-protocol.md, sec. 4)",
            "validation_scan": [dict(e) for e in self.validation_scan],
            "sessions": self.sessions,
            "posture_counts": self.counts,
            "time_s": self.time_s,
            "notes": self.notes,
        }


def _fit_tt(
    nominal: TensorTrainKBMap,
    train: TiagoMocapSession,
    targets: str,
    ridge: float,
    max_iterations: int,
) -> TensorTrainKBMap:
    if targets == "bl":
        model = TensorTrainKBMap(
            nominal.joint_types,
            3,
            rank=nominal.rank,
            prismatic_limits=nominal.prismatic_limits,
            dtype=F64,
        )
        y = train.bl
    elif targets == "points":
        model = TensorTrainKBMap(
            nominal.joint_types,
            12,
            rank=nominal.rank,
            prismatic_limits=nominal.prismatic_limits,
            layout="points",
            dtype=F64,
        )
        y = train.points.reshape(-1, 12)
    else:
        raise ValueError(f"targets must be 'bl' or 'points', got {targets!r}")
    model.fit(train.theta, y, prior=nominal, ridge=ridge, max_iterations=max_iterations)
    return model


def run_tiago_protocol(
    *,
    ridges: Sequence[float] = DEFAULT_RIDGES,
    targets: Sequence[str] = DEFAULT_TARGETS,
    dense: bool = True,
    dense_ridges: Sequence[float] = DEFAULT_DENSE_RIDGES,
    max_iterations: int = 200,
    train_subset: int | None = None,
    geometric: bool = True,
    geometric_ridges: Sequence[float] = DEFAULT_GEOMETRIC_RIDGES,
    residual_ridges: Sequence[float] = DEFAULT_RESIDUAL_RIDGES,
    evaluate_on: str = "confirmation",
) -> TiagoProtocolResult:
    """Run the frozen protocol: fit on training, choose on validation, report confirmation once.

    Args:
        ridges: λ grid for the TT calibration (ridge toward the nominal cores, target units m²).
        targets: candidate training targets, ``"bl"`` (the BL point) and/or ``"points"`` (the
            four markers of the rigid body; BL is still the metric).
        dense: also fit the dense 8-DoF KB-Map baseline.
        dense_ridges: its λ grid (ridge toward ``to_dense`` of the registered nominal model).
        max_iterations: Levenberg-Marquardt iterations per TT fit.
        train_subset: use only the first ``n`` training postures (for quick tests; the result
            then no longer follows the protocol and says so in ``notes``).
        geometric: also fit the geometric calibrations (rigid, and rigid + joint compliance)
            in TT form and a ridge TT residual on top of the better one.
        geometric_ridges: λ grid of :func:`fit_geometric` (penalty on the joint twists,
            compliances and prismatic scale; SI units, m² of residual per rad² or m²).
        residual_ridges: λ grid of the TT residual (ridge toward the geometric model's cores).
        evaluate_on: ``"confirmation"`` (the protocol's final step) or ``"validation"``
            (development: the confirmation sessions are not even loaded; their figures are NaN).

    Returns:
        A :class:`TiagoProtocolResult`.
    """
    t0 = time.perf_counter()
    if not ridges or not targets:
        raise ValueError("need at least one ridge and one target option")
    if geometric and (not geometric_ridges or not residual_ridges):
        raise ValueError("geometric=True needs at least one geometric and one residual ridge")
    if evaluate_on not in ("confirmation", "validation"):
        raise ValueError(f"evaluate_on must be 'confirmation' or 'validation', got {evaluate_on!r}")
    robot = load_tiago_robot()
    nominal = TensorTrainKBMap.from_robot(robot, "position", dtype=F64)
    nominal_pose = TensorTrainKBMap.from_robot(robot, "pose", dtype=F64)
    train = load_tiago_mocap("training")
    notes: list[str] = []
    if train_subset is not None:
        keep = slice(0, int(train_subset))
        train = dataclasses.replace(
            train,
            **{
                k: getattr(train, k)[keep]
                for k in ("theta", "bl", "points", "repeated", "new", "out_of_range")
                + ("marker_std_mm", "t_start", "t_end")
            },
        )
        notes.append(f"train_subset={train_subset}: not the protocol (quick test)")
    val = load_tiago_mocap("validation")
    conf = (
        [load_tiago_mocap(i) for i in tiago_mocap_sessions("confirmation")]
        if evaluate_on == "confirmation"
        else []
    )
    if not conf:
        notes.append("evaluate_on='validation': confirmation sessions not loaded (NaN)")
    sessions = {"training": train.session_id, "validation": val.session_id}
    sessions.update({f"confirmation {k + 1}": c.session_id for k, c in enumerate(conf)})
    counts = {
        s.session_id: {
            "n": len(s),
            "repeated": int(s.repeated.sum()),
            "new": int(s.new.sum()),
            "out_of_range": int(s.out_of_range.sum()),
        }
        for s in [train, val] + conf
    }

    def report(model: Any, n_params: int, hyper: dict[str, Any]) -> dict[str, Any]:
        g_tr, g_val = _groups(model, train), _groups(model, val)
        g_conf = [_groups(model, c) for c in conf]
        return {
            "train": g_tr["all"],
            "validation": g_val["all"],
            "confirmation": [g["all"] for g in g_conf] if g_conf else [math.nan, math.nan],
            "new": [g_val["new"]] + ([g["new"] for g in g_conf] if g_conf else [math.nan] * 2),
            "groups": {"validation": g_val, "confirmation": g_conf},
            "n_parameters": n_params,
            "hyper": hyper,
        }

    rows: dict[str, dict[str, Any]] = {}
    registered = register_rigid(nominal_pose, train.theta, train.bl)
    rows["registration only (ours)"] = report(registered, 9, {})
    affine = _fit_tt(nominal, train, "bl", 1e12, max_iterations)
    rows["affine registration (ours)"] = report(affine, 15, {"ridge": 1e12})

    if dense:
        prior = registered.to_dense()
        best_d: tuple[float, float] | None = None
        with warnings.catch_warnings():
            # 37 samples for 4374 control points: underdetermined by design, the prior fills in.
            warnings.simplefilter("ignore", UnderdeterminedFitWarning)
            for lam in dense_ridges:
                layer = KBMapLayer(**prior.get_config(), dtype=F64)
                layer.fit_exact(train.theta, train.bl, ridge=float(lam), prior=prior)
                v = _rmse(_errors_mm(layer, val))
                if best_d is None or v < best_d[1]:
                    best_d = (float(lam), v)
            assert best_d is not None
            layer = KBMapLayer(**prior.get_config(), dtype=F64)
            layer.fit_exact(train.theta, train.bl, ridge=best_d[0], prior=prior)
        rows["dense KB-Map + ridge (ours)"] = report(
            layer,
            layer.num_control_points * 3,
            {"ridge": best_d[0], "prior": "to_dense(registration)", "selected_on": "validation"},
        )

    # Every candidate below is scored on validation only; the best of each family and the
    # overall best (the "chosen" model, "TT calibration (ours)") are reported on confirmation.
    scan: list[dict[str, Any]] = []

    def score(family: str, model: Any, **hyper: Any) -> float:
        v = _rmse(_errors_mm(model, val))
        scan.append(
            {
                "model": family,
                **hyper,
                "validation_rmse_mm": v,
                "train_rmse_mm": _rmse(_errors_mm(model, train)),
            }
        )
        return v

    # (a) free cores, ridge toward the nominal cores
    best: dict[str, tuple[float, float, TensorTrainKBMap]] = {}
    for tgt in targets:
        for lam in ridges:
            model = _fit_tt(nominal, train, tgt, float(lam), max_iterations)
            v = score("TT, nominal prior", model, targets=tgt, ridge=float(lam))
            if tgt not in best or v < best[tgt][1]:
                best[tgt] = (float(lam), v, model)
    label = {"bl": "BL", "points": "4 markers"}
    candidates: list[tuple[float, str, Any, int, dict[str, Any]]] = []
    for tgt, (lam, v, model) in best.items():
        hyper = {"model": "TT, nominal prior", "targets": tgt, "ridge": lam, "rank": nominal.rank}
        name = f"TT, {label[tgt]} targets (ours)" if len(best) > 1 else "TT, nominal prior (ours)"
        candidates.append((v, name, model, model.num_parameters, hyper))

    # (b) geometric calibration in TT form (rigid chain; optionally + joint compliance) and
    # (c) a ridge TT residual on top of the best (b), toward its cores
    if geometric:
        geom = chain_geometry(robot)
        left0, points0 = _registration_start(registered, nominal_pose, geom, train)
        compliance = GravityTorqueFeatures(geom, points0[0], kind="linear")
        # best λ per (family, targets); the family's row is its better target option
        per_target: dict[str, dict[str, tuple[float, GeometricCalibration]]] = {}
        for fam, feats in (("geometric", None), ("geometric + compliance", compliance)):
            per_target[fam] = {}
            for tgt in targets:
                y = train.bl[:, None] if tgt == "bl" else train.points
                p0 = points0[:1] if tgt == "bl" else points0
                for lam in geometric_ridges:
                    cal = fit_geometric(
                        geom,
                        train.theta,
                        y,
                        ridge=float(lam),
                        left0=left0,
                        points0=p0,
                        joint_features=feats,
                    )
                    v = score(fam, cal.model, targets=tgt, ridge=float(lam))
                    if tgt not in per_target[fam] or v < per_target[fam][tgt][0]:
                        per_target[fam][tgt] = (v, cal)
            tgt = min(per_target[fam], key=lambda k: per_target[fam][k][0])
            v, cal = per_target[fam][tgt]
            hyper = {"model": fam, "targets": tgt, "ridge": cal.ridge, "rank": 4}
            candidates.append((v, f"{fam}, TT form (ours)", cal.model, cal.n_parameters, hyper))
        # (c) TT residual on the better geometric family, on top of its best model for each
        # target option (the stage-1 choice between BL and 4-marker targets is made jointly
        # with the residual's hyper-parameters, not greedily)
        fam = min(per_target, key=lambda f: min(v for v, _ in per_target[f].values()))
        best_r: tuple[float, Any, dict[str, Any], int] | None = None
        for g_tgt, (_, cal) in per_target[fam].items():
            corrector: JointCorrected | None = (
                cal.model if isinstance(cal.model, JointCorrected) else None
            )
            geo_prior: TensorTrainKBMap = corrector.model if corrector is not None else cal.model
            # the residual TT sees the compliance-corrected joint values, as its prior does
            th_c = train.theta if corrector is None else corrector.corrected(train.theta)
            train_c = dataclasses.replace(train, theta=th_c)
            for tgt in targets:
                for lam in residual_ridges:
                    tt = _fit_tt(geo_prior, train_c, tgt, float(lam), max_iterations)
                    cand: Any = tt if corrector is None else corrector.with_model(tt)
                    h = {
                        "targets": tgt,
                        "ridge": float(lam),
                        "geometric_targets": g_tgt,
                        "geometric_ridge": cal.ridge,
                    }
                    v = score(f"{fam} + TT residual", cand, **h)
                    if best_r is None or v < best_r[0]:
                        n_par = tt.num_parameters + (0 if corrector is None else corrector.n_joints)
                        best_r = (v, cand, h, n_par)
        assert best_r is not None
        v, cand, h, n_par = best_r
        hyper = {"model": f"{fam} + TT residual", **h, "rank": 4}
        candidates.append((v, f"{fam} + TT residual (ours)", cand, n_par, hyper))

    for _v, name, cand, n_par, hyper in candidates:
        rows[name] = report(cand, n_par, {**hyper, "selected_on": "validation"})
    _v, name, cand, n_par, hyper = min(candidates, key=lambda c: c[0])
    chosen = {**hyper, "selected_on": "validation", "row": name}
    rows["TT calibration (ours)"] = report(cand, n_par, chosen)
    return TiagoProtocolResult(
        rows=rows,
        chosen=chosen,
        validation_scan=scan,
        sessions=sessions,
        counts=counts,
        time_s=time.perf_counter() - t0,
        notes=notes,
    )


def _registration_start(
    registered: TensorTrainKBMap,
    nominal_pose: TensorTrainKBMap,
    geom: ChainGeometry,
    train: TiagoMocapSession,
) -> tuple[Tensor, Tensor]:
    """Base ``[R | t]`` of the registration and all four marker points in the end frame.

    BL comes from the registration; the other markers are a linear least-squares solve
    ``R_fk p = Rᵀ (y - t) - p_fk`` with the registered base held fixed.
    """
    left0 = registered.left.detach().to(F64)[:, :4]
    bl = torch.linalg.solve(geom.end, registered.right.detach().to(F64)[:4, 0])[:3]
    with torch.no_grad():
        f = nominal_pose(train.theta).to(F64)
    p_fk, r_fk = f[:, :3], f[:, 3:].reshape(-1, 3, 3)
    rot, t = left0[:, :3], left0[:, 3]
    pts = [bl]
    for i in range(1, train.points.shape[1]):
        rhs = (train.points[:, i] - t) @ rot - p_fk
        sol = torch.linalg.lstsq(r_fk.reshape(-1, 3), rhs.reshape(-1, 1)).solution[:, 0]
        pts.append(sol)  # in the end frame of the pose model, i.e. after T_end
    return left0, torch.stack(pts)


def format_tiago_table(result: TiagoProtocolResult) -> str:
    """The comparison table (mm): upstream's quoted baselines beside this project's models."""
    head = (
        f"{'model':46s} {'train':>6s} {'val':>6s} {'conf1':>6s} {'conf2':>6s}   "
        f"{'new val':>7s} {'new c1':>6s} {'new c2':>6s}"
    )
    lines = [
        "TIAGo mocap, BL point, norm RMSE in mm (fit on training; hyper-parameters chosen on validation)",
        f"sessions: {result.sessions}",
        head,
        "-" * len(head),
    ]
    for name, b in UPSTREAM_BASELINES.items():
        lines.append(
            f"{'upstream ' + name + ' [quoted]':46s} {b['train']:6.2f} {b['validation']:6.2f} "
            f"{b['confirmation'][0]:6.2f} {b['confirmation'][1]:6.2f}   "
            f"{b['new'][0]:7.2f} {b['new'][1]:6.2f} {b['new'][2]:6.2f}"
        )
    for name, r in result.rows.items():
        lines.append(
            f"{name:46s} {r['train']:6.2f} {r['validation']:6.2f} {r['confirmation'][0]:6.2f} "
            f"{r['confirmation'][1]:6.2f}   {r['new'][0]:7.2f} {r['new'][1]:6.2f} {r['new'][2]:6.2f}"
        )
    lines.append(
        "chosen on validation: "
        + ", ".join(
            f"{k}={v:.3g}" if isinstance(v, float) else f"{k}={v}"
            for k, v in result.chosen.items()
            if k != "selected_on"
        )
        + f" (lowest validation RMSE of {len(result.validation_scan)} candidates)"
    )
    lines.append(
        "upstream figures: quoted from SOURCE.md (upstream tiago-mocap-heldout-protocol.md sec. 4), "
        "not computed here"
    )
    lines.extend(result.notes)
    return "\n".join(lines)
