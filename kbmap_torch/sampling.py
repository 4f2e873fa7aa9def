"""Training and test configurations, noise models and tool changes (paper Section IV).

* :func:`theta_in` / :func:`theta_out`: the interpolation and extrapolation workspaces of
  eq. (7) and (8);
* :func:`uniform_in_limits`: uniform in a robot's joint limits (or a centred sub-range);
* :func:`joint_noise`, :func:`position_noise`: Gaussian noise on encoder angles (degrees) and
  on measured positions (millimetres);
* :class:`ToolChange`: a rigid end-frame offset ``T_tool`` (pose ``fk(θ) · T_tool``), including
  the paper's "lengthen the last link" experiment (Sec. IV-B, ``a_6`` 200 -> 400 mm);
* :func:`make_dataset`: all of the above in one call, returning a :class:`Dataset`.

Every sampler takes an optional ``torch.Generator`` so that experiments are reproducible;
:func:`seeded_generator` makes one from an integer seed (checked: ``0 <= seed < 2**64``).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, NamedTuple, TypeAlias

import torch
from torch import Tensor

from ._batch import as_float_tensor, check_finite, check_last_dim
from .pose import pose_to_features

if TYPE_CHECKING:  # pragma: no cover
    from .robots import Robot

__all__ = [
    "Dataset",
    "Region",
    "ToolChange",
    "joint_noise",
    "lengthen_last_link",
    "make_dataset",
    "position_noise",
    "seeded_generator",
    "theta_in",
    "theta_out",
    "tool_offset",
    "uniform_in_limits",
]

Region: TypeAlias = (
    str | tuple[str, float] | float | Callable[[int, torch.Generator | None], Tensor]
)
"""``"limits"``, ``("in", δ)``, ``("out", δ)``, a shrink factor, or ``(n, generator) -> theta``."""


# ---------------------------------------------------------------------------------------------
# validation helpers
def _check_n(n: object, name: str = "n") -> int:
    if isinstance(n, bool) or not isinstance(n, int):
        raise ValueError(f"{name} must be a non-negative int, got {n!r}")
    if n < 0:
        raise ValueError(f"{name} must be non-negative, got {n}")
    return n


def _check_joints(n_joints: object, minimum: int = 1) -> int:
    if isinstance(n_joints, bool) or not isinstance(n_joints, int) or n_joints < minimum:
        raise ValueError(f"n_joints must be an int >= {minimum}, got {n_joints!r}")
    return n_joints


def _check_positive(x: object, name: str) -> float:
    if isinstance(x, bool):
        raise ValueError(f"{name} must be a positive finite number, got {x!r}")
    try:
        v = float(x)  # type: ignore[arg-type]
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{name} must be a positive finite number, got {x!r}") from exc
    if not (math.isfinite(v) and v > 0.0):
        raise ValueError(f"{name} must be a positive finite number, got {x!r}")
    return v


def _check_sigma(x: object, name: str) -> float:
    if isinstance(x, bool):
        raise ValueError(f"{name} must be a non-negative finite number, got {x!r}")
    try:
        v = float(x)  # type: ignore[arg-type]
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{name} must be a non-negative finite number, got {x!r}") from exc
    if not (math.isfinite(v) and v >= 0.0):
        raise ValueError(f"{name} must be a non-negative finite number, got {x!r}")
    return v


def _check_dtype(dtype: object) -> torch.dtype:
    if not isinstance(dtype, torch.dtype) or not dtype.is_floating_point:
        raise ValueError(f"dtype must be a floating torch dtype, got {dtype!r}")
    return dtype


_SEED_LIMIT = 1 << 64


def seeded_generator(seed: object, device: torch.device | str = "cpu") -> torch.Generator:
    """A ``torch.Generator`` on ``device`` seeded with ``seed``.

    Args:
        seed: an int in ``[0, 2**64)`` (numpy integers too); torch's own ``manual_seed``
            fails on larger ones with "Overflow when unpacking long long".
        device: the generator's device.

    Raises:
        ValueError: ``seed`` is not an int (a bool or a float is refused) or out of range.
    """
    import operator

    if isinstance(seed, bool):
        raise ValueError(f"seed must be an int in [0, 2**64), got {seed!r}")
    try:
        value = operator.index(seed)  # type: ignore[arg-type]
    except TypeError:
        raise ValueError(
            f"seed must be an int in [0, 2**64), got {type(seed).__name__} {seed!r}"
        ) from None
    if not 0 <= value < _SEED_LIMIT:
        raise ValueError(f"seed must be an int in [0, 2**64), got {value}")
    return torch.Generator(device=device).manual_seed(value)


def _device(generator: torch.Generator | None) -> torch.device:
    return generator.device if generator is not None else torch.device("cpu")


# ---------------------------------------------------------------------------------------------
# workspaces (eq. 7 and 8)
def theta_in(
    delta: float,
    n: int,
    n_joints: int,
    generator: torch.Generator | None = None,
    dtype: torch.dtype = torch.float64,
) -> Tensor:
    """Uniform samples of the interpolation workspace, eq. (7).

    ``Θ_in(δ) = {θ : |θ_i| ≤ δ for all i}``.

    Args:
        delta: the half-width δ > 0 in radians (the paper uses 45°, 90° and 180°).
        n: number of samples (≥ 0).
        n_joints: ``d ≥ 1``.
        generator: optional ``torch.Generator``.
        dtype: floating dtype of the result.

    Returns:
        ``(n, n_joints)`` angles in radians.
    """
    delta = _check_positive(delta, "delta")
    n = _check_n(n)
    d = _check_joints(n_joints)
    dtype = _check_dtype(dtype)
    u = torch.rand(n, d, generator=generator, dtype=dtype, device=_device(generator))
    return (2.0 * u - 1.0) * delta


def theta_out(
    delta: float,
    n: int,
    n_joints: int,
    generator: torch.Generator | None = None,
    dtype: torch.dtype = torch.float64,
    *,
    variant: str = "faces",
) -> Tensor:
    """Uniform samples of the extrapolation workspace Θ_out(δ) of paper eq. (8).

    The paper describes Θ_out three ways that agree with each other and not with eq. (8) as
    printed: its regions "have the same volume as the training region, are connected to it in
    n − 1 dimensions and are completely disjoint with it", and Θ_out "is twelve times larger than
    Θ_in" for d = 6. Those are the ``2d`` boxes that share a face with Θ_in (``variant="faces"``,
    the default): one joint shifted by ±2δ, the others inside,

    ``Θ_out(δ) = ∪_i ∪_± {θ : |θ_i ∓ 2δ| ≤ δ and |θ_j| ≤ δ for all j ≠ i}``,

    12 boxes of Θ_in's volume for d = 6. Eq. (8) as printed swaps the roles of ``i`` and ``j``
    (one joint inside, *all others* shifted; ``variant="literal"``): its pieces touch Θ_in only
    in a ``(d − 1)``-dimensional set for d = 2, not for d > 2, and its volume is
    ``d · 2^(d−1)`` times Θ_in's (192 for d = 6). For d = 2 (the paper's Fig. 8) both coincide.

    Args:
        delta: δ > 0 in radians.
        n: number of samples (≥ 0).
        n_joints: ``d ≥ 2`` (for one joint ``"faces"`` gives the two neighbouring arcs).
        generator: optional ``torch.Generator``.
        dtype: floating dtype of the result.
        variant: ``"faces"`` (default, the paper's text) or ``"literal"`` (eq. 8 as printed).

    Returns:
        ``(n, n_joints)`` angles in radians.
    """
    delta = _check_positive(delta, "delta")
    n = _check_n(n)
    if variant not in ("faces", "literal"):
        raise ValueError(f"variant must be 'faces' or 'literal', got {variant!r}")
    d = _check_joints(n_joints, minimum=2 if variant == "literal" else 1)
    dtype = _check_dtype(dtype)
    dev = _device(generator)
    chosen = torch.randint(0, d, (n,), generator=generator, device=dev)
    mag = delta * (1.0 + 2.0 * torch.rand(n, d, generator=generator, dtype=dtype, device=dev))
    sign = torch.randint(0, 2, (n, d), generator=generator, device=dev).to(dtype) * 2.0 - 1.0
    centre = (2.0 * torch.rand(n, d, generator=generator, dtype=dtype, device=dev) - 1.0) * delta
    is_chosen = torch.arange(d, device=dev)[None, :] == chosen[:, None]
    if variant == "faces":  # the chosen joint is shifted, the others stay inside
        return torch.where(is_chosen, sign * mag, centre)
    return torch.where(is_chosen, centre, sign * mag)  # literal: the chosen joint stays inside


def uniform_in_limits(
    robot: Robot,
    n: int,
    shrink: float = 1.0,
    generator: torch.Generator | None = None,
) -> Tensor:
    """Uniform samples in the robot's joint limits.

    With ``shrink < 1`` the samples come from the centred sub-range
    ``centre ± shrink · (upper − lower) / 2`` of every joint.

    Args:
        robot: a :class:`kbmap_torch.robots.Robot` (anything with ``lower``/``upper`` ``(d,)``).
        n: number of samples (≥ 0).
        shrink: fraction of each joint's range, ``0 < shrink ≤ 1``.
        generator: optional ``torch.Generator``.

    Returns:
        ``(n, d)`` in the robot's dtype.
    """
    n = _check_n(n)
    shrink = _check_positive(shrink, "shrink")
    if shrink > 1.0:
        raise ValueError(f"shrink must lie in (0, 1], got {shrink}")
    lo, hi = robot.lower, robot.upper
    centre, half = (lo + hi) / 2.0, shrink * (hi - lo) / 2.0
    u = torch.rand(n, lo.shape[0], generator=generator, dtype=lo.dtype, device=_device(generator))
    return centre.to(u.device) + (2.0 * u - 1.0) * half.to(u.device)


# ---------------------------------------------------------------------------------------------
# noise
def joint_noise(
    theta: Tensor,
    sigma_deg: float,
    generator: torch.Generator | None = None,
    *,
    mask: Sequence[bool] | Tensor | None = None,
) -> Tensor:
    """``theta + ε``, ``ε ~ N(0, σ²)`` per entry, σ given in degrees (paper: σ = 2°).

    Args:
        theta: ``(..., d)`` joint angles in radians.
        sigma_deg: standard deviation σ ≥ 0 in degrees.
        generator: optional ``torch.Generator``.
        mask: optional ``(d,)`` booleans, the joints that receive noise (default: all);
            :func:`make_dataset` uses it to leave prismatic joints alone.

    Returns:
        A new tensor shaped and typed like ``theta``.
    """
    t = as_float_tensor(theta, "theta")
    check_finite(t, "theta")
    sigma = math.radians(_check_sigma(sigma_deg, "sigma_deg"))
    if t.dim() == 0:
        raise ValueError("theta: expected shape (..., d), got a scalar")
    m = None
    if mask is not None:  # checked before drawing: bad input leaves the generator as it was
        m = torch.as_tensor(mask, dtype=torch.bool, device=t.device)
        if m.shape != (t.shape[-1],):
            raise ValueError(f"mask: expected shape ({t.shape[-1]},), got {tuple(m.shape)}")
    eps = torch.randn(t.shape, generator=generator, dtype=t.dtype, device=_device(generator))
    eps = eps.to(t.device) * sigma
    if m is not None:
        eps = eps * m.to(t.dtype)
    return t + eps


def position_noise(
    x: Tensor,
    sigma_mm: float,
    generator: torch.Generator | None = None,
) -> Tensor:
    """Gaussian noise on measured positions: ``x[..., :3] + ε``, ``ε ~ N(0, (σ/1000)²)``.

    Args:
        x: ``(..., k)`` with ``k ≥ 3``, positions in metres in the first three columns (e.g.
            3 position targets or 12 pose features); other columns are returned unchanged.
        sigma_mm: standard deviation σ ≥ 0 in millimetres.
        generator: optional ``torch.Generator``.

    Returns:
        A new tensor shaped and typed like ``x``.
    """
    t = as_float_tensor(x, "x")
    check_finite(t, "x")
    sigma = _check_sigma(sigma_mm, "sigma_mm") / 1000.0
    if t.dim() == 0 or t.shape[-1] < 3:
        raise ValueError(f"x: expected shape (..., k) with k >= 3, got {tuple(t.shape)}")
    eps = torch.randn(
        t.shape[:-1] + (3,), generator=generator, dtype=t.dtype, device=_device(generator)
    )
    out = t.clone()
    out[..., :3] = out[..., :3] + eps.to(t.device) * sigma
    return out


# ---------------------------------------------------------------------------------------------
# tool changes
@dataclass(frozen=True, eq=False)
class ToolChange:
    """A rigid offset of the end frame: the new end pose is ``fk(θ) · T_tool``.

    Attributes:
        transform: ``(4, 4)`` homogeneous transform ``T_tool`` in the end frame (float64).

    Build one with :func:`tool_offset` / :meth:`from_xyz_rpy` or :func:`lengthen_last_link`.
    """

    transform: Tensor

    def __post_init__(self) -> None:
        t = as_float_tensor(self.transform, "transform").detach().to(torch.float64)
        if t.shape != (4, 4):
            raise ValueError(f"transform: expected shape (4, 4), got {tuple(t.shape)}")
        check_finite(t, "transform")
        bottom = torch.tensor([0.0, 0.0, 0.0, 1.0], dtype=torch.float64)
        if not torch.allclose(t[3], bottom.to(t.device), atol=1e-12):
            raise ValueError(f"transform: last row must be [0, 0, 0, 1], got {t[3].tolist()}")
        r = t[:3, :3]
        eye = torch.eye(3, dtype=torch.float64, device=t.device)
        if not (torch.allclose(r.T @ r, eye, atol=1e-6) and float(torch.det(r)) > 0):
            raise ValueError("transform: the rotation block is not a rotation matrix")
        object.__setattr__(self, "transform", t)

    @classmethod
    def from_xyz_rpy(
        cls, xyz: Sequence[float], rpy: Sequence[float] = (0.0, 0.0, 0.0)
    ) -> ToolChange:
        """Translation ``xyz`` (m) and URDF roll-pitch-yaw ``rpy`` (rad, ``Rz Ry Rx``)."""
        return tool_offset(xyz, rpy)

    def apply(self, pose: Tensor) -> Tensor:
        """``pose (..., 4, 4) -> pose · T_tool (..., 4, 4)``."""
        p = as_float_tensor(pose, "pose")
        if p.dim() < 2 or p.shape[-2:] != (4, 4):
            raise ValueError(f"pose: expected shape (..., 4, 4), got {tuple(p.shape)}")
        return p @ self.transform.to(dtype=p.dtype, device=p.device)

    def fk(self, robot: Robot, theta: Any) -> Tensor:
        """The tool pose: ``theta (..., d) -> robot.fk(theta) · T_tool (..., 4, 4)``."""
        return self.apply(robot.fk(theta))


def tool_offset(
    xyz: Sequence[float] | Tensor, rpy: Sequence[float] | Tensor = (0.0, 0.0, 0.0)
) -> ToolChange:
    """A :class:`ToolChange` from a translation ``xyz (3,)`` in metres and URDF ``rpy (3,)``.

    The rotation is ``Rz(yaw) Ry(pitch) Rx(roll)``, both expressed in the end frame.
    """
    p = torch.as_tensor(xyz, dtype=torch.float64).reshape(-1)
    a = torch.as_tensor(rpy, dtype=torch.float64).reshape(-1)
    if p.shape != (3,) or a.shape != (3,):
        raise ValueError(f"xyz and rpy must have 3 entries each, got {p.numel()} and {a.numel()}")
    check_finite(p, "xyz")
    check_finite(a, "rpy")
    cr, sr = math.cos(float(a[0])), math.sin(float(a[0]))
    cp, sp = math.cos(float(a[1])), math.sin(float(a[1]))
    cy, sy = math.cos(float(a[2])), math.sin(float(a[2]))
    t = torch.eye(4, dtype=torch.float64)
    t[:3, :3] = torch.tensor(
        [
            [cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
            [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
            [-sp, cp * sr, cp * cr],
        ],
        dtype=torch.float64,
    )
    t[:3, 3] = p
    return ToolChange(t)


def lengthen_last_link(extra: float) -> ToolChange:
    """The paper's tool change (Sec. IV-B): the last link grows by ``extra`` metres.

    For a standard-DH chain the end frame's x axis runs along the last link's ``a_N``, and
    ``Tx(a + e) Rx(α) = Tx(a) Rx(α) Tx(e)``, so this is a translation of ``extra`` along the
    end frame's x axis. The paper's ``a_6`` = 200 mm -> 400 mm is ``lengthen_last_link(0.2)``.
    """
    e = float(extra)
    if not math.isfinite(e):
        raise ValueError(f"extra must be finite, got {extra!r}")
    return tool_offset((e, 0.0, 0.0))


# ---------------------------------------------------------------------------------------------
# datasets
class Dataset(NamedTuple):
    """A sampled data set.

    Attributes:
        theta_observed: ``(n, d)`` the joint values the learner sees (true angles plus joint
            noise).
        target: ``(n, 3)`` positions or ``(n, 12)`` pose features (``[x, y, z, R00, ..., R22]``)
            of the true configuration, with position noise on the first three columns.
        theta_true: ``(n, d)`` the configurations the targets were computed from.
    """

    theta_observed: Tensor
    target: Tensor
    theta_true: Tensor


def _sample_region(
    robot: Robot, n: int, region: object, generator: torch.Generator | None
) -> Tensor:
    d = robot.n_joints
    if isinstance(region, str):
        if region != "limits":
            raise ValueError(
                f"region: unknown string {region!r}; expected 'limits', ('in', delta), "
                "('out', delta), a shrink factor or a callable"
            )
        return uniform_in_limits(robot, n, 1.0, generator)
    if isinstance(region, tuple):
        if len(region) != 2 or region[0] not in ("in", "out"):
            raise ValueError(f"region: expected ('in', delta) or ('out', delta), got {region!r}")
        prismatic = [
            robot.joint_names[k] for k, t in enumerate(robot.joint_types) if t == "prismatic"
        ]
        if prismatic:
            raise ValueError(
                f"region {region[0]!r} (eq. 7/8) is defined for revolute joints only; "
                f"{robot.name!r} has prismatic joint(s) {prismatic}: use 'limits', a shrink "
                "factor or a callable"
            )
        fn = theta_in if region[0] == "in" else theta_out
        return fn(region[1], n, d, generator, robot.dtype)  # type: ignore[arg-type]
    if isinstance(region, (int, float)) and not isinstance(region, bool):
        return uniform_in_limits(robot, n, float(region), generator)
    if callable(region):
        theta = as_float_tensor(region(n, generator), "region(n, generator)")
        if theta.shape != (n, d):
            raise ValueError(
                f"region(n, generator) must return shape ({n}, {d}), got {tuple(theta.shape)}"
            )
        check_finite(theta, "region(n, generator)")
        return theta.to(robot.dtype)
    raise ValueError(
        f"region: expected 'limits', ('in', delta), ('out', delta), a shrink factor or a "
        f"callable, got {region!r}"
    )


def make_dataset(
    robot: Robot,
    n: int,
    *,
    region: Region,
    joint_noise_deg: float = 0.0,
    position_noise_mm: float = 0.0,
    tool: ToolChange | Tensor | None = None,
    outputs: str = "position",
    generator: torch.Generator | None = None,
) -> Dataset:
    """Sample ``n`` configurations, their (tool) poses and noisy observations (paper IV).

    As in the paper, joint noise corrupts only the *observed* angles: the targets are the FK
    of the true angles (plus optional position noise), i.e. the learner is told the wrong
    angles for correct positions.

    Args:
        robot: the :class:`kbmap_torch.robots.Robot`.
        n: number of samples (≥ 0).
        region: where the true configurations come from: ``"limits"`` (uniform in the limits),
            ``("in", δ)`` / ``("out", δ)`` (eq. 7 / 8, δ in radians, revolute robots only), a
            float shrink factor (see :func:`uniform_in_limits`), or a callable
            ``(n, generator) -> (n, d)`` tensor.
        joint_noise_deg: σ of the joint noise in degrees, added to revolute/continuous joints
            only (prismatic joints are left exact).
        position_noise_mm: σ of the noise on the target positions in millimetres (first three
            columns).
        tool: an optional :class:`ToolChange` (or a ``(4, 4)`` transform): targets become
            ``fk(θ) · T_tool``.
        outputs: ``"position"`` (targets ``(n, 3)``) or ``"pose"`` (``(n, 12)``).
        generator: optional ``torch.Generator``; the region, the joint noise and the position
            noise are drawn from it in this order.

    Returns:
        A :class:`Dataset` in the robot's dtype.
    """
    n = _check_n(n)
    if outputs not in ("position", "pose"):
        raise ValueError(f"outputs must be 'position' or 'pose', got {outputs!r}")
    sigma_j = _check_sigma(joint_noise_deg, "joint_noise_deg")
    sigma_p = _check_sigma(position_noise_mm, "position_noise_mm")
    if tool is not None and not isinstance(tool, ToolChange):
        tool = ToolChange(as_float_tensor(tool, "tool"))
    theta_true = _sample_region(robot, n, region, generator)
    check_last_dim(theta_true, robot.n_joints, "theta")
    pose = robot.fk(theta_true)
    if tool is not None:
        pose = tool.apply(pose)
    target = pose[..., :3, 3] if outputs == "position" else pose_to_features(pose)
    revolute = [t != "prismatic" for t in robot.joint_types]
    theta_obs = theta_true.clone()
    if sigma_j > 0.0:
        theta_obs = joint_noise(theta_true, sigma_j, generator, mask=revolute)
    if sigma_p > 0.0:
        target = position_noise(target, sigma_p, generator)
    return Dataset(theta_observed=theta_obs, target=target.contiguous(), theta_true=theta_true)
