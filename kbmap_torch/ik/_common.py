"""Pieces shared by the IK solvers: joint limits, targets and residuals, errors, the result."""

from __future__ import annotations

import functools
import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from torch import Tensor

from .. import so3
from .._batch import as_float_tensor, check_finite
from ..pose import POSE_FEATURES

__all__ = [
    "Cached",
    "IKResult",
    "JointLimits",
    "Task",
    "check_model",
    "check_seed",
    "exact_rotation",
    "finish",
    "geodesic_angle",
    "initial_configs",
    "make_result",
    "model_dtype_device",
    "pose_step_terms",
]

_TWO_PI = 2.0 * math.pi
_FULL_TURN_SLACK = 1e-9  # limits of [-π, π] written in float32 span 2π minus rounding
_ROTATION_TOL = 1e-3  # how far from orthonormal a target rotation may be (float32 round-off)


def model_dtype_device(model: Any) -> tuple[torch.dtype, torch.device]:
    """The model's working dtype and device (defaults: the default dtype, CPU)."""
    dtype = getattr(model, "dtype", None)
    if not isinstance(dtype, torch.dtype) or not dtype.is_floating_point:
        dtype = torch.get_default_dtype()
    device = getattr(model, "device", None)
    device = torch.device(device) if device is not None else torch.device("cpu")
    return dtype, device


def check_model(model: Any) -> tuple[int, int]:
    """``(n_joints, out_features)``; ``TypeError``/``ValueError`` unless the model fits the
    IK protocol (3 or 12 outputs)."""
    for attr in ("n_joints", "out_features", "forward"):
        if not hasattr(model, attr):
            raise TypeError(f"IK model: missing {attr!r} (see kbmap_torch.ik.IKModel)")
    if not (hasattr(model, "forward_and_jacobian") or hasattr(model, "jacobian")):
        raise TypeError("IK model: needs forward_and_jacobian or jacobian (see IKModel)")
    d, out = int(model.n_joints), int(model.out_features)
    if d < 1:
        raise ValueError(f"IK model: n_joints must be positive, got {d}")
    if out not in (3, POSE_FEATURES):
        raise ValueError(
            f"IK model: out_features must be 3 (position) or 12 (pose [x, y, z, R00..R22]), "
            f"got {out}"
        )
    return d, out


# ---------------------------------------------------------------------------------------------
# joint limits
class JointLimits:
    """Joint limits with the projection and restart sampling the solvers use.

    A revolute joint whose limits span at least a full turn (or whose type is
    ``"continuous"``) is *continuous*: it is wrapped into ``[c - π, c + π)`` with ``c`` the
    centre of its limits (``0`` if they are infinite), which lies inside the limits and never
    produces NaN. Every other joint is clamped into ``[lower, upper]``.

    Restarts are drawn uniformly in the limits (continuous joints: in ``[c - π, c + π)``; an
    infinite bound of a prismatic joint is replaced by the other bound ∓ 1, or ±1 if both are
    infinite).

    Args:
        joint_limits: ``(lower, upper)`` (each ``(d,)``), a ``(d, 2)`` tensor (pk style), or
            anything with ``.lower`` and ``.upper`` (a Robot, a :class:`ChainModel`).
        n_joints: ``d``.
        joint_types: per joint ``"revolute"``/``"continuous"``/``"prismatic"``; ``None`` reads
            ``joint_limits.joint_types`` if present, else treats every joint as revolute. A
            joint ``joint_limits.joint_types`` calls continuous is continuous in any case.
    """

    def __init__(
        self,
        joint_limits: Any,
        n_joints: int,
        joint_types: Sequence[str] | None = None,
        *,
        dtype: torch.dtype = torch.float64,
        device: torch.device | None = None,
    ) -> None:
        if joint_limits is None:
            raise ValueError("joint_limits is required: a (lower, upper) pair or a Robot")
        if hasattr(joint_limits, "lower") and hasattr(joint_limits, "upper"):
            lo_raw, hi_raw = joint_limits.lower, joint_limits.upper
        elif isinstance(joint_limits, Tensor) and joint_limits.dim() == 2:
            if joint_limits.shape[1] != 2:
                raise ValueError(f"joint_limits: expected (d, 2), got {tuple(joint_limits.shape)}")
            lo_raw, hi_raw = joint_limits[:, 0], joint_limits[:, 1]
        elif isinstance(joint_limits, (tuple, list)) and len(joint_limits) == 2:
            lo_raw, hi_raw = joint_limits
        else:
            raise ValueError(
                "joint_limits: expected a (lower, upper) pair of (d,) tensors, a (d, 2) tensor or "
                f"an object with .lower/.upper, got {type(joint_limits).__name__}"
            )
        lo = as_float_tensor(lo_raw, "joint_limits lower").to(torch.float64).reshape(-1)
        hi = as_float_tensor(hi_raw, "joint_limits upper").to(torch.float64).reshape(-1)
        if lo.shape != (n_joints,) or hi.shape != (n_joints,):
            raise ValueError(
                f"joint_limits: expected lower and upper of shape ({n_joints},), got "
                f"{tuple(lo.shape)} and {tuple(hi.shape)}"
            )
        if bool(torch.isnan(lo).any() or torch.isnan(hi).any()):
            raise ValueError("joint_limits: contains NaN")
        if not bool((hi > lo).all()):
            bad = torch.nonzero(~(hi > lo)).flatten().tolist()
            raise ValueError(f"joint_limits: need lower < upper, violated for joints {bad}")
        from_limits = getattr(joint_limits, "joint_types", None)
        if joint_types is None:
            joint_types = from_limits
        if joint_types is None:
            types: tuple[str, ...] = ("revolute",) * n_joints
        else:
            types = tuple(str(t).lower() for t in joint_types)
            if len(types) != n_joints:
                raise ValueError(f"joint_types: expected {n_joints} entries, got {len(types)}")
        if from_limits is not None and len(from_limits) == n_joints:
            # a Robot knows continuous joints that a KBMapLayer reports as plain revolute
            types = tuple(
                "continuous" if str(b).lower() == "continuous" else a
                for a, b in zip(types, from_limits, strict=True)
            )
        bad_types = set(types) - {"revolute", "continuous", "prismatic"}
        if bad_types:
            raise ValueError(f"joint_types: unknown types {sorted(bad_types)}")
        revolute = torch.tensor([t != "prismatic" for t in types])
        typed_continuous = torch.tensor([t == "continuous" for t in types])
        span = hi - lo
        self.wrap: Tensor = revolute & (typed_continuous | (span >= _TWO_PI - _FULL_TURN_SLACK))
        lo_f, hi_f = torch.isfinite(lo), torch.isfinite(hi)
        centre = torch.where(
            lo_f & hi_f,
            (lo + hi) / 2,
            torch.where(lo_f, lo + math.pi, torch.where(hi_f, hi - math.pi, torch.zeros_like(lo))),
        )
        sample_lo = torch.where(lo_f, lo, torch.where(hi_f, hi - 1.0, -torch.ones_like(lo)))
        sample_hi = torch.where(hi_f, hi, torch.where(lo_f, lo + 1.0, torch.ones_like(hi)))
        sample_lo = torch.where(self.wrap, centre - math.pi, sample_lo)
        sample_hi = torch.where(self.wrap, centre + math.pi, sample_hi)
        self.joint_types = types
        self.n_joints = n_joints
        self.dtype = dtype
        self.device = device if device is not None else torch.device("cpu")
        kw: dict[str, Any] = {"dtype": dtype, "device": self.device}
        self.lower = lo.to(**kw)
        self.upper = hi.to(**kw)
        self.centre = centre.to(**kw)
        self.wrap = self.wrap.to(self.device)
        self._wrap_lo = (centre - math.pi).to(**kw)
        self._sample_lo = sample_lo.to(**kw)
        self._sample_span = (sample_hi - sample_lo).to(**kw)
        self.clamp_lo = torch.where(self.wrap.cpu(), -math.inf, lo).to(**kw)
        self.clamp_hi = torch.where(self.wrap.cpu(), math.inf, hi).to(**kw)
        finite_span = torch.where(torch.isfinite(span), span, torch.ones_like(span))
        # "on a bound": within round-off of it (clamping puts a joint exactly there)
        self.bound_tol = (1e3 * torch.finfo(dtype).eps * finite_span.clamp(min=1.0)).to(**kw)
        self.bounded = bool((torch.isfinite(self.clamp_lo) | torch.isfinite(self.clamp_hi)).any())
        self._any_wrap = bool(self.wrap.any())

    def project(self, q: Tensor) -> Tensor:
        """``q (..., d) -> (..., d)``: wrap continuous joints, clamp the others."""
        out = torch.clamp(q, self.clamp_lo, self.clamp_hi)
        if self._any_wrap:
            wrapped = torch.remainder(q - self._wrap_lo, _TWO_PI) + self._wrap_lo
            out = torch.where(self.wrap, wrapped, out)
        return out

    def sample(self, shape: Sequence[int], generator: torch.Generator) -> Tensor:
        """Uniform restarts ``(*shape, d)`` in the limits (see the class docstring)."""
        u = torch.rand(
            tuple(shape) + (self.n_joints,),
            generator=generator,
            dtype=self.dtype,
            device=self.device,
        )
        return self._sample_lo + u * self._sample_span

    def violations(self, q: Tensor, tol: float = 0.0) -> Tensor:
        """``q (..., d) -> (...,)``: how many non-continuous joints lie outside their limits."""
        lo, hi = self.lower.to(q), self.upper.to(q)
        out = ((q < lo - tol) | (q > hi + tol)) & ~self.wrap
        return out.sum(-1)

    def free(self, q: Tensor, dq: Tensor) -> Tensor:
        """``(..., d)`` in ``q``'s dtype: 0 for a joint on a bound whose step ``dq`` points
        outward (held there by the damped step's active set), 1 for the others. The limits'
        tensors are used as they are (the solver's loops keep them in ``q``'s dtype)."""
        held = ((q <= self.clamp_lo + self.bound_tol) & (dq < 0)) | (
            (q >= self.clamp_hi - self.bound_tol) & (dq > 0)
        )
        return (~held).to(dq.dtype)

    def at_bound(self, q: Tensor) -> Tensor:
        """``q (..., d) -> (..., d)`` bool: clamped joints sitting on a bound (to round-off)."""
        lo, hi, tol = self.clamp_lo.to(q), self.clamp_hi.to(q), self.bound_tol.to(q)
        return (q <= lo + tol) | (q >= hi - tol)


# ---------------------------------------------------------------------------------------------
# targets
def _as_matrix(targets: Any) -> Any:
    # pytorch-kinematics Transform3d (or anything like it) -> (N, 4, 4)
    get = getattr(targets, "get_matrix", None)
    return get() if callable(get) else targets


class Task:
    """Targets turned into the least-squares residuals the solvers minimise.

    Feature residual (:class:`GradientIK`, :func:`differentiable_ik`): ``k = 3``
    (position-only) or ``12`` (pose) rows, ``r = y - f(q)[:k]``, cost ``rᵀ W r`` with
    ``W = diag(w_p·1₃, (w_o/2)·1₉)``: since ``½||R* - R||²_F = 4 sin²(φ/2) ≈ φ²`` for a
    rotation error of angle φ, ``w_o`` weighs radians against metres. The DLS solver uses the
    geometric residual ``[Δp; log(R* R̂ᵀ)]`` with weights ``(w_p·1₃, w_o·1₃)``
    (:attr:`weight_geometric`); both vanish at the same solutions.

    Attributes:
        y: ``(N, k)`` target features (position, then row-major rotation).
        rot: ``(N, 3, 3)`` target rotations (pose targets) or ``None``.
        weight: ``(k,)`` the diagonal of ``W``.
        batch: the targets' leading batch shape (``N`` is its product).
        one: for one CPU target without a graph (a latency or tracking call), its features
            ``y[0]`` and row-major rotation ``rot[0]`` as Python floats (``None`` for a
            position), else ``None``. Then ``y`` and ``rot`` are built on first use only:
            the numpy small-problem route reads ``one`` and never needs them (torch operators
            saved on every latency call: docs/benchmarks.md, Inverse kinematics).
    """

    one: tuple[list[float], list[float] | None] | None = None
    _y: Tensor
    _rot: Tensor | None
    _t: Tensor | None

    def __init__(
        self,
        targets: Any,
        out_features: int,
        *,
        position_weight: float,
        orientation_weight: float,
        dtype: torch.dtype,
        device: torch.device,
        keep_graph: bool = False,
    ) -> None:
        t = as_float_tensor(_as_matrix(targets), "targets")
        if not keep_graph:
            t = t.detach()
        t = t.to(dtype=dtype, device=device)
        if t.dim() >= 2 and t.shape[-2:] == (4, 4):
            if out_features != POSE_FEATURES:
                raise ValueError(
                    "targets: pose targets (..., 4, 4) need a full-pose model (12 outputs); this "
                    f"model has {out_features} outputs: pass positions (..., 3)"
                )
            self.batch = t.shape[:-2]
            self._pose = True
            m = t.tolist() if t.dim() == 2 and t.is_cpu and not t.requires_grad else None
            if m is not None and _one_pose_fine(m):  # one CPU pose: checked on floats
                (r0, r1, r2, px), (r3, r4, r5, py), (r6, r7, r8, pz), _ = m
                rl = [r0, r1, r2, r3, r4, r5, r6, r7, r8]
                self.one = ([px, py, pz, *rl], rl)
                self._t = t  # y and rot: built from it on first use
            else:
                flat = t.reshape(-1, 4, 4)
                if flat.shape[0]:
                    _check_poses(flat.detach())
                self._build(flat)
        elif t.dim() >= 1 and t.shape[-1] == 3:
            self.batch = t.shape[:-1]
            self._pose = False
            self._y, self._rot, self._t = t.reshape(-1, 3), None, None
            pl = t.tolist() if t.dim() == 1 and t.is_cpu and not t.requires_grad else None
            if pl is not None and all(map(math.isfinite, pl)):
                self.one = (pl, None)
            else:
                check_finite(self._y, "targets")
        else:
            want = "(..., 3) positions or (..., 4, 4) poses" if out_features == 12 else "(..., 3)"
            raise ValueError(f"targets: expected {want}, got shape {tuple(t.shape)}")
        if not (math.isfinite(position_weight) and position_weight > 0):
            raise ValueError(f"position_weight must be a positive float, got {position_weight}")
        if not (math.isfinite(orientation_weight) and orientation_weight >= 0):
            raise ValueError(f"orientation_weight must be >= 0, got {orientation_weight}")
        if self._pose and orientation_weight == 0:
            raise ValueError(
                "orientation_weight=0 with pose targets can never meet rot_tol; pass positions "
                "(..., 3) for position-only IK"
            )
        self.k = POSE_FEATURES if self._pose else 3
        self.weight, self.weight_geometric = _weights(
            float(position_weight), float(orientation_weight), self.k, dtype, device
        )
        self.n = math.prod(self.batch)

    def _build(self, flat: Tensor) -> None:
        """``y`` and ``rot`` from checked pose targets ``flat (N, 4, 4)``."""
        rot = flat[:, :3, :3]
        self._y = torch.cat([flat[:, :3, 3], rot.reshape(-1, 9)], dim=-1)
        self._rot = rot
        self._t = None

    @property
    def y(self) -> Tensor:
        """``(N, k)`` target features (position, then row-major rotation)."""
        if self._t is not None:
            self._build(self._t.reshape(-1, 4, 4))
        return self._y

    @property
    def rot(self) -> Tensor | None:
        """``(N, 3, 3)`` target rotations (pose targets) or ``None``."""
        if self._t is not None:
            self._build(self._t.reshape(-1, 4, 4))
        return self._rot

    @property
    def pose(self) -> bool:
        return self._pose

    def errors(self, f: Tensor, index: Tensor | None, exact: bool) -> tuple[Tensor, Tensor]:
        """Position (m) and rotation (rad) error of model outputs ``f (M, out)``.

        ``index (M,)`` maps rows to targets (``None``: row ``i`` is target ``i``). The rotation
        error is the geodesic angle between the target rotation and the model's rotation block
        projected onto SO(3) (``exact``: the polar factor, by Newton-Schulz where it converged
        and SVD elsewhere; else two Newton-Schulz steps, exact for the near-orthonormal blocks
        of a fitted model). Zeros for position-only targets.
        """
        y = self.y if index is None else self.y[index]
        err_pos = torch.linalg.vector_norm(f[:, :3] - y[:, :3], dim=-1)
        if self.rot is None:
            return err_pos, torch.zeros_like(err_pos)
        rot_t = self.rot if index is None else self.rot[index]
        m = f[:, 3:12].reshape(-1, 3, 3)
        r = exact_rotation(m) if exact else so3.polar_newton_schulz(m, iterations=2)
        return err_pos, geodesic_angle(r, rot_t)

    def errors_projected(self, p: Tensor, r: Tensor | None, index: Tensor) -> tuple[Tensor, Tensor]:
        """:meth:`errors` from positions ``p (M, 3)`` and rotation blocks already projected onto
        SO(3) ``r (M, 3, 3)`` (``None``: position targets), rows mapped to targets by ``index``."""
        err_pos = torch.linalg.vector_norm(p - self.y[index, :3], dim=-1)
        if self.rot is None or r is None:
            return err_pos, torch.zeros_like(err_pos)
        return err_pos, geodesic_angle(r, self.rot[index])


@functools.lru_cache(maxsize=64)
def _weights(
    position_weight: float, orientation_weight: float, k: int, dtype: torch.dtype,
    device: torch.device,
) -> tuple[Tensor, Tensor]:  # fmt: skip
    """``(weight (k,), weight_geometric (3 or 6,))`` of :class:`Task`: built once per
    weights, residual size, dtype and device (two ``torch.tensor`` calls are a third of a
    one-target Task's cost); read-only for every user."""
    w = [position_weight] * 3 + [orientation_weight / 2.0] * (k - 3)
    # weights of the geometric residual [Δp; log(R* R̂ᵀ)] used by the DLS step
    wg = [position_weight] * 3 + ([orientation_weight] * 3 if k > 3 else [])
    return (
        torch.tensor(w, dtype=dtype, device=device),
        torch.tensor(wg, dtype=dtype, device=device),
    )


def _check_poses(flat: Tensor) -> None:
    """``ValueError`` unless every ``flat (N, 4, 4)`` is finite, has the bottom row
    ``[0, 0, 0, 1]`` and a proper rotation block (one host sync when all is well)."""
    if flat.shape[0] == 1 and flat.device.type == "cpu" and _one_pose_fine(flat[0].tolist()):
        return  # one CPU pose (a latency call): the same test on Python floats
    rot = flat[:, :3, :3]
    eye = torch.eye(3, dtype=flat.dtype, device=flat.device)
    ortho = (rot.mT @ rot - eye).abs().amax(dim=(-2, -1))
    off_row = (flat[:, 3, :] - eye.new_tensor([0.0, 0.0, 0.0, 1.0])).abs().amax(dim=-1)
    det = torch.linalg.det(rot)
    fine = (ortho <= _ROTATION_TOL) & (off_row <= _ROTATION_TOL) & (det > 0)
    fine &= torch.isfinite(flat[:, :3, 3]).all(dim=-1)  # the translation (no other test sees it)
    if bool(fine.all()):  # NaN fails every comparison: caught here too
        return
    check_finite(flat, "targets")
    if float(off_row.max()) > _ROTATION_TOL:
        k = int(off_row.argmax())
        raise ValueError(
            f"targets: pose target {k} has bottom row {flat[k, 3].tolist()}, not [0, 0, 0, 1]: "
            "not a homogeneous transform (a transposed matrix?)"
        )
    if float(ortho.max()) > _ROTATION_TOL:
        k = int(ortho.argmax())
        raise ValueError(
            f"targets: the rotation of target {k} is not orthonormal "
            f"(max |RᵀR - I| = {float(ortho.max()):.3g})"
        )
    raise ValueError("targets: a target rotation has det <= 0 (a reflection)")


def _one_pose_fine(m: list[list[float]]) -> bool:
    """:func:`_check_poses`' test for one ``4 x 4`` pose as nested lists (float arithmetic
    in place of torch operators, for one-target calls): a finite translation, ``max |RᵀR - I|`` and
    ``max |bottom row - [0, 0, 0, 1]|`` within ``_ROTATION_TOL``, ``det R > 0``; NaN fails
    every comparison."""
    (a, b, c, x), (d, e, f, y), (g, h, i, z), row = m
    if not (math.isfinite(x) and math.isfinite(y) and math.isfinite(z)):
        return False
    tol = _ROTATION_TOL
    ortho = (
        abs(a * a + d * d + g * g - 1.0), abs(b * b + e * e + h * h - 1.0),
        abs(c * c + f * f + i * i - 1.0), abs(a * b + d * e + g * h),
        abs(a * c + d * f + g * i), abs(b * c + e * f + h * i),
    )  # fmt: skip
    if not all(x <= tol for x in ortho):
        return False
    if not (abs(row[0]) <= tol and abs(row[1]) <= tol and abs(row[2]) <= tol):
        return False
    if not abs(row[3] - 1.0) <= tol:
        return False
    return a * (e * i - f * h) - b * (d * i - f * g) + c * (d * h - e * g) > 0


def exact_rotation(m: Tensor) -> Tensor:
    """The polar factor of model rotation blocks ``m (M, 3, 3)``: by Newton-Schulz where it
    converged (orthonormal to round-off, det > 0: then it equals the SVD polar factor), by the
    SVD (:func:`kbmap_torch.so3.project`) for the rest (blocks far from orthonormal)."""
    r = so3.polar_newton_schulz(m, iterations=3)
    eye = torch.eye(3, dtype=r.dtype, device=r.device)
    off = (r.mT @ r - eye).abs().amax(dim=(-2, -1))
    bad = ~(off <= 1e3 * torch.finfo(r.dtype).eps) | ~(torch.linalg.det(r) > 0)
    if bool(bad.any()):
        r = r.clone()
        r[bad] = so3.project(m[bad])
    return r


def geodesic_angle(r1: Tensor, r2: Tensor) -> Tensor:
    """Angle (rad) of ``r1ᵀ r2`` for rotations ``(..., 3, 3)``: ``2 asin(||r1 - r2||_F / √8)``.

    ``||r1 - r2||²_F = 8 sin²(φ/2)`` for rotations; unlike ``acos((tr - 1)/2)`` this is
    accurate for small angles.
    """
    dist = torch.linalg.matrix_norm(r1 - r2)
    return 2.0 * torch.asin(torch.clamp(dist / math.sqrt(8.0), max=1.0))


# ---------------------------------------------------------------------------------------------
# result
@dataclass(frozen=True)
class IKResult:
    """What an IK solve returns. ``...`` is the targets' batch shape (usually ``(N,)``).

    Errors are measured on the model the solver ran on; ``err_rot`` is the geodesic angle
    between target rotation and model rotation projected onto SO(3), and zeros for
    position-only targets (there is no orientation to compare with).

    Attributes:
        q: ``(..., d)`` the best restart's solution per target (converged ones first, then the
            smallest ``max(err_pos / pos_tol, err_rot / rot_tol)``); inside the joint limits.
        converged: ``(...,)`` bool, ``err_pos <= pos_tol`` and ``err_rot <= rot_tol``.
        err_pos: ``(...,)`` position error of ``q`` in metres (model units).
        err_rot: ``(...,)`` rotation error of ``q`` in radians.
        iterations: solver iterations run (the longest any problem ran, restarts included).
        q_all: ``(..., R, d)`` every restart's final value (a restart that was never started
            because another one of its target had converged keeps its initial value).
        err_pos_all, err_rot_all: ``(..., R)`` their errors (of a restart that never ran:
            those of its initial value, on the model, or on its TT twin when the iterations ran
            on the twin -- then asked of the model too wherever the twin puts them within twice
            the tolerances).
        converged_all: ``(..., R)`` their convergence (on the model).
        linear_solve_failures: damped normal-equation solves that failed (non-zero ``info`` or
            a non-finite step; each counted as a rejected step with more damping; 0 for
            GradientIK).
    """

    q: Tensor
    converged: Tensor
    err_pos: Tensor
    err_rot: Tensor
    iterations: int
    q_all: Tensor
    err_pos_all: Tensor
    err_rot_all: Tensor
    converged_all: Tensor
    linear_solve_failures: int = 0

    @property
    def success_rate(self) -> float:
        """Fraction of converged targets (``nan`` for an empty batch)."""
        n = self.converged.numel()
        return float(self.converged.sum()) / n if n else math.nan


class TaskMixin:
    """What both solvers share: the residual definition (:meth:`task`, used by
    ``differentiable_ik``) and the working dtype, device and joint limits, read from the model
    at every call (so ``model.double()`` or ``model.to(device)`` after construction works)."""

    model: Any
    n_joints: int
    out_features: int
    position_weight: float
    orientation_weight: float

    def _init_limits(self, joint_limits: Any, joint_types: Any) -> None:
        types = joint_types if joint_types is not None else getattr(self.model, "joint_types", None)
        if types is None:
            types = getattr(joint_limits, "joint_types", None)
        self._limits_args = (joint_limits, types)
        dtype, device = model_dtype_device(self.model)
        self._limits_cache: dict[tuple[torch.dtype, torch.device], JointLimits] = {}
        self._limits_cache[(dtype, device)] = JointLimits(
            joint_limits, self.n_joints, types, dtype=dtype, device=device
        )

    @property
    def dtype(self) -> torch.dtype:
        """The model's working dtype, now."""
        return model_dtype_device(self.model)[0]

    @property
    def device(self) -> torch.device:
        """The model's device, now."""
        return model_dtype_device(self.model)[1]

    @property
    def limits(self) -> JointLimits:
        """The joint limits in the model's current dtype and device."""
        key = model_dtype_device(self.model)
        lim = self._limits_cache.get(key)
        if lim is None:
            joint_limits, types = self._limits_args
            lim = JointLimits(joint_limits, self.n_joints, types, dtype=key[0], device=key[1])
            self._limits_cache[key] = lim
        return lim

    def task(self, targets: Any, keep_graph: bool = False) -> Task:
        """The residual definition for ``targets`` (used by :func:`differentiable_ik`)."""
        dtype, device = model_dtype_device(self.model)
        return Task(
            targets,
            self.out_features,
            position_weight=self.position_weight,
            orientation_weight=self.orientation_weight,
            dtype=dtype,
            device=device,
            keep_graph=keep_graph,
        )


@dataclass(frozen=True)
class Cached:
    """Outputs of restarts' initial configurations known before a solve (``_seeds.py``:
    the uniform restart table's, cached per solver), for :func:`finish`.

    Attributes:
        known: ``(N R,)`` bool, the restarts whose initial outputs are given.
        pos: ``(N R, 3)`` their positions (rows not ``known``: anything).
        rot: ``(N R, 3, 3)`` their rotation blocks projected onto SO(3) (:func:`exact_rotation`),
            ``None`` for a position model.
        approx: the outputs are the TT twin's (near convergence is then asked of the model).
    """

    known: Tensor
    pos: Tensor
    rot: Tensor | None
    approx: bool


def finish(
    model: Any,
    task: Task,
    q_all: Tensor,
    *,
    pos_tol: float,
    rot_tol: float,
    iterations: int,
    linear_solve_failures: int = 0,
    objective: Tensor | None = None,
    prefer_first: bool = False,
    twin: Any = None,
    ran: Tensor | None = None,
    cached: Cached | None = None,
) -> IKResult:
    """Exact errors of every restart ``q_all (N, R, d)``, best restart per target, the result.

    With ``ran (N R,)`` (the restarts that were started) a restart that never ran (its target
    had converged first) keeps its initial value, and its errors come from ``cached`` (the
    outputs of its initial configuration, known beforehand: :class:`Cached`) if there, else
    from evaluating it on the ``twin`` (the TT twin the iterations ran on) or, without one, on
    ``model``. Errors taken from the twin (directly or cached) that put a restart within twice
    the tolerances are asked of ``model`` again, so every convergence flag comes from ``model``.
    Every restart that ran is evaluated on ``model``.

    The best restart and the result: :func:`make_result`.
    """
    n, r, d = q_all.shape
    if n * r:
        flat = q_all.reshape(-1, d)
        index = torch.arange(n, device=q_all.device).repeat_interleave(r)
        if ran is None or (twin is None and cached is None):
            ep, er = task.errors(model.forward(flat), index, exact=True)
        else:
            ep, er = flat.new_empty(n * r), flat.new_empty(n * r)
            on_model = ran.clone()
            rest = ~ran

            def put(rows: Tensor, e: tuple[Tensor, Tensor], approx: bool) -> None:
                ep.index_copy_(0, rows, e[0])
                er.index_copy_(0, rows, e[1])
                if approx:  # near convergence on an approximation: ask the model itself
                    near = (e[0] <= 2.0 * pos_tol) & (e[1] <= 2.0 * rot_tol)
                    on_model.index_fill_(0, rows[near], True)

            if cached is not None:
                rows = (rest & cached.known).nonzero()[:, 0]
                rot = cached.rot[rows] if cached.rot is not None else None
                put(rows, task.errors_projected(cached.pos[rows], rot, index[rows]), cached.approx)
                rest = rest & ~cached.known
            rows = rest.nonzero()[:, 0]
            if rows.numel():
                ev = twin if twin is not None else model
                put(rows, task.errors(ev.forward(flat[rows]), index[rows], exact=True), ev is twin)
            rows = on_model.nonzero()[:, 0]
            put(rows, task.errors(model.forward(flat[rows]), index[rows], exact=True), False)
    else:
        ep = er = q_all.new_zeros(0)
    return make_result(
        q_all, ep.reshape(n, r), er.reshape(n, r), task, pos_tol=pos_tol, rot_tol=rot_tol,
        iterations=iterations, failures=linear_solve_failures, prefer_first=prefer_first,
        objective=objective,
    )  # fmt: skip


def make_result(
    q_all: Tensor | np.ndarray, ep: Tensor | np.ndarray, er: Tensor | np.ndarray, task: Task,
    *, pos_tol: float, rot_tol: float,
    iterations: int, failures: int, prefer_first: bool, objective: Tensor | None = None,
) -> IKResult:  # fmt: skip
    """The one :class:`IKResult` builder: the best restart of every target and the result,
    from ``q_all (N, R, d)`` and its exact errors ``ep, er (N, R)`` (torch tensors or numpy
    arrays, which become tensors without a copy where they can).

    The best restart is the converged one with the lowest ``objective (N, R)`` if given, else
    the one with the smallest ``max(err_pos / pos_tol, err_rot / rot_tol)`` (a NaN error
    scoring inf, the first of ties). With ``prefer_first`` (a warm start ``q0`` was given) a
    converged restart 0 wins outright: a tracking caller must not be handed a distant IK
    branch because a random restart landed a hair closer to the target.
    """
    xp: Any = np if isinstance(q_all, np.ndarray) else torch
    n, r, d = q_all.shape
    conv: Any = (ep <= pos_tol) & (er <= rot_tol)
    best: Any
    if xp is np and prefer_first and r and np.logical_and.reduce(conv[:, 0]):
        best = np.zeros(n, dtype=np.int64)  # (no score needed; numpy only: no device wait)
    else:
        score = xp.maximum(ep / pos_tol, er / rot_tol) if task.pose else ep / pos_tol
        score = xp.where(score == score, score, math.inf)  # NaN: inf (faster than nan_to_num)
        best = score.argmin(1) if r else xp.zeros(n, dtype=xp.int64)
        if objective is not None and r:
            key = torch.where(conv, torch.nan_to_num(objective, nan=math.inf), math.inf)
            best = torch.where(conv.any(dim=1), key.argmin(dim=1), best)
        if prefer_first and r:
            best = xp.where(conv[:, 0], 0, best)
    rows = xp.arange(n) if xp is np else torch.arange(n, device=q_all.device)
    b = tuple(task.batch)
    br = b + (r,)
    # (fancy indexing copies: the best rows share no memory with the tables; numpy arrays are
    # reshaped before from_numpy, a numpy reshape costing a fifth of a torch one)
    fields = (
        (q_all[rows, best], b + (d,)), (conv[rows, best], b), (ep[rows, best], b),
        (er[rows, best], b), (q_all, br + (d,)), (ep, br), (er, br), (conv, br),
    )  # fmt: skip
    out: list[Tensor]
    if xp is np:
        out = [torch.from_numpy(a.reshape(shape)) for a, shape in fields]
    else:
        out = [a.reshape(shape) for a, shape in fields]  # type: ignore[misc]
    q, converged, err_pos, err_rot, q_r, ep_r, er_r, conv_r = out
    return IKResult(
        q=q, converged=converged, err_pos=err_pos, err_rot=err_rot, iterations=int(iterations),
        q_all=q_r, err_pos_all=ep_r, err_rot_all=er_r, converged_all=conv_r,
        linear_solve_failures=int(failures),
    )  # fmt: skip


def check_tolerances(pos_tol: float, rot_tol: float) -> None:
    for name, v in (("pos_tol", pos_tol), ("rot_tol", rot_tol)):
        if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
            raise ValueError(f"{name} must be a positive finite float, got {v!r}")


def check_seed(seed: object) -> int:
    """``seed`` as an int in ``[0, 2⁶⁴)`` (what ``torch.Generator.manual_seed`` takes)."""
    if isinstance(seed, bool) or not isinstance(seed, int):
        raise TypeError(f"seed must be an int, got {type(seed).__name__}")
    if not 0 <= seed < 2**64:
        raise ValueError(f"seed must be in [0, 2**64), got {seed}")
    return seed


def check_positive_int(v: object, name: str) -> int:
    if isinstance(v, bool) or not isinstance(v, int) or v < 1:
        raise ValueError(f"{name} must be a positive int, got {v!r}")
    return v


def initial_configs(
    limits: JointLimits, n: int, restarts: int, seed: int, q0: Any, batch: Sequence[int]
) -> Tensor:
    """Restart configurations ``(n, R, d)``: uniform in the limits from a fresh generator seeded
    with ``seed`` (no state carried between calls); ``q0 (..., d)`` replaces restart 0."""
    gen = torch.Generator(device=limits.device)
    gen.manual_seed(int(seed))
    q_init = limits.sample((n, restarts), gen)
    if q0 is not None:
        q0_t = as_float_tensor(q0, "q0").detach().to(dtype=limits.dtype, device=limits.device)
        want = tuple(batch) + (limits.n_joints,)
        if tuple(q0_t.shape) != want:
            raise ValueError(f"q0: expected shape {want} (one per target), got {tuple(q0_t.shape)}")
        check_finite(q0_t, "q0")
        q_init[:, 0] = limits.project(q0_t.reshape(n, limits.n_joints))
    return q_init


# ---------------------------------------------------------------------------------------------
# rotation residuals
def pose_step_terms(
    f: Tensor, jac: Tensor, y: Tensor, rot_t: Tensor | None, polar_steps: int = 2
) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """Geometric residual ``e``, its Jacobian, and the errors, from model outputs.

    Position: ``e = y - p (M, 3)``, ``J_e = ∂p/∂q``. Pose: ``e = [y_p - p; log(R* R̂ᵀ)] (M, 6)``
    with ``R̂`` the model rotation block projected onto SO(3) and ``J_e = [∂p/∂q; ω]`` where
    ``[ω_k]× = skew((∂R/∂q_k) R̂ᵀ)`` (the model's angular-velocity Jacobian; exact for a rigid
    chain, where ``∂R/∂q_k = [ω_k]× R``). ``polar_steps``: Newton-Schulz steps of the projection
    (two are exact to round-off for a fitted model's block; one where the block is known to be
    orthonormal to ~1e-6, see ``TwinCheck.polar_steps``). Returns ``(e, J_e, err_pos, err_rot)``.
    """
    e_p = y[:, :3] - f[:, :3]
    err_pos = torch.linalg.vector_norm(e_p, dim=-1)
    if rot_t is None:
        return e_p, jac[:, :3], err_pos, torch.zeros_like(err_pos)
    mrows, d = f.shape[0], jac.shape[-1]
    r_hat = so3.polar_newton_schulz(f[:, 3:12].reshape(-1, 3, 3), iterations=polar_steps)
    e_r = so3.log_fast(rot_t @ r_hat.mT)
    # ω_a = ½ ε_abc (∂R R̂ᵀ)_cb = ½ Σ_l (R̂_{:,l} × ∂R_{:,l})_a: the columns' cross products
    # (one elementwise kernel; the batched 3x3 products it replaces cost more in float32)
    d_rot = jac[:, 3:12].reshape(mrows, 3, 3, d)  # (M, c, l, k) = ∂R_cl/∂q_k
    omega = 0.5 * torch.linalg.cross(r_hat[..., None].expand_as(d_rot), d_rot, dim=1).sum(2)
    e = torch.cat([e_p, e_r], dim=-1)
    j_e = torch.cat([jac[:, :3], omega], dim=1)
    return e, j_e, err_pos, torch.linalg.vector_norm(e_r, dim=-1)
