r"""Frames: tool / base algebra on KB-Maps, rigid registration and hand-eye ``A X = Y B``.

Part 1, control-net algebra (KB-Maps, no refit):

A KB-Map is linear in its control net: ``f(θ) = w(θ)ᵀ G`` with feature weights that sum to one
(partition of unity, for every basis). For a 12-output full-pose model (``[p, R.flatten()]``,
:mod:`kbmap_torch.pose`) write ``G = [G_p | G_R]`` with ``G_p (N, 3)`` and ``G_R (N, 3, 3)``
(row ``i`` of ``G_R`` is the 3x3 block of control point ``i``). Then

- a tool point ``t`` in the end frame, ``p(θ) + R(θ) t``, is the KB-Map with control net
  ``G_p + G_R t``: a tool change is 3 numbers, not ``3^d`` control points
  (:func:`fit_tool_offset`, :func:`with_tool_offset`);
- a tool transform ``(R_t, t)`` gives ``R(θ) R_t``, i.e. ``G_R[i] @ R_t``;
- a base transform ``x = R_b f(θ) + p_b`` (e.g. the robot seen by a camera) has control points
  ``R_b b_i + p_b`` and rotation blocks ``R_b G_R[i]``: exact because ``Σ_i w_i(θ) = 1``
  (:func:`fit_base_transform`, :func:`with_base_transform`).

All of this is control-net algebra done in float64: exact for the model (no refit), and exact
for the robot whenever the model is.

Part 2, frames from measurements (plain tensors, float64, CPU):

- :func:`register_points`: ``x_j ≈ R y_j + p`` (Kabsch / Umeyama without scale, weighted):
  ``H = Σ w_j (y_j - ȳ)(x_j - x̄)ᵀ = U Σ Vᵀ``, ``R = V diag(1, 1, det(V Uᵀ)) Uᵀ``. O(m).
- :func:`hand_eye`: the two unknown frames of ``B_j = Y A_j X`` (``A_j`` the nominal end pose in
  the robot's base frame, ``B_j`` the measured pose of a frame on the end link in the
  measurement frame: ``Y`` measurement <- base, ``X`` end <- tool). Closed form: relative
  motions ``B_j B_k⁻¹ = Y (A_j A_k⁻¹) Y⁻¹`` rotate about ``R_Y``-rotated axes, so
  ``log(R_Bj R_Bkᵀ) = R_Y log(R_Aj R_Akᵀ)``: ``R_Y`` is a Kabsch fit of those rotation vectors
  (pairs ``k = j + 1`` and ``j`` vs the sample farthest in rotation); then
  ``R_X = proj Σ_j R_Ajᵀ R_Yᵀ R_Bj`` and the translations are one linear least-squares
  solve, ``R_Y R_Aj p_X + p_Y = p_Bj - R_Y p_Aj``. Exact for noise-free poses with two
  non-parallel relative rotation axes; O(m).
- :func:`check_poses`: ``(m, 4, 4)`` measurements are rigid (row named otherwise).
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING, Any

import torch
from torch import Tensor

from .. import so3
from .._batch import as_float_tensor, check_finite, flatten
from ..pose import POSE_FEATURES

if TYPE_CHECKING:  # pragma: no cover
    from ..layer import KBMapLayer

__all__ = [
    "check_poses",
    "fit_base_transform",
    "fit_tool_offset",
    "hand_eye",
    "invert_rigid",
    "make_rigid",
    "register_points",
    "with_base_transform",
    "with_tool_offset",
]

F64 = torch.float64
_OUTPUTS = ("pose", "position")
# Tolerance for "is a rigid transform": |RᵀR - I| and |det R - 1| (float32-made inputs pass).
_RIGID_TOL = 1e-5


def _check_layer(model: Any, allowed: tuple[int, ...], what: str) -> None:
    from ..layer import KBMapLayer

    if not isinstance(model, KBMapLayer):
        raise TypeError(f"{what}: expected a KBMapLayer, got {type(model).__name__}")
    if model.out_features not in allowed:
        need = " or ".join(str(a) for a in allowed)
        raise ValueError(
            f"{what}: needs a model with {need} outputs "
            f"({POSE_FEATURES} = full pose [x, y, z, R00..R22]), this one has {model.out_features}"
        )


def _new_like(model: KBMapLayer, net: Tensor) -> KBMapLayer:
    """A layer with ``model``'s layout and dtype/device whose control net is ``net (N, out)``."""
    from ..layer import KBMapLayer

    cfg = model.get_config()
    cfg["out_features"] = int(net.shape[1])
    out = KBMapLayer(**cfg, dtype=model.dtype).to(model.device)
    with torch.no_grad():
        out.control_net.copy_(net.to(dtype=model.dtype, device=model.device))
    return out


def _split_pose_net(model: KBMapLayer) -> tuple[Tensor, Tensor]:
    """``G_p (N, 3)`` and ``G_R (N, 3, 3)`` of a 12-output model, float64."""
    g = model.control_net.detach().to(F64)
    return g[:, :3], g[:, 3:].reshape(-1, 3, 3)


def _join_pose_net(g_p: Tensor, g_r: Tensor) -> Tensor:
    return torch.cat([g_p, g_r.reshape(-1, 9)], dim=1)


def _rigid(t: Tensor, name: str) -> tuple[Tensor, Tensor]:
    """Validate a ``(4, 4)`` rigid transform; return float64 ``R (3, 3)``, ``p (3,)``."""
    check_finite(t, name)
    t = t.to(F64)
    bottom = torch.tensor([0.0, 0.0, 0.0, 1.0], dtype=F64, device=t.device)
    if float((t[3] - bottom).abs().max()) > _RIGID_TOL:
        raise ValueError(f"{name}: last row must be [0, 0, 0, 1], got {t[3].tolist()}")
    r = t[:3, :3]
    eye = torch.eye(3, dtype=F64, device=t.device)
    ortho = float((r.T @ r - eye).abs().max())
    det = float(torch.linalg.det(r))
    if ortho > _RIGID_TOL or abs(det - 1.0) > _RIGID_TOL:
        raise ValueError(
            f"{name}: the rotation block is not a rotation (|RᵀR - I| = {ortho:.2g}, "
            f"det = {det:.6g}); expected a rigid transform"
        )
    return r, t[:3, 3]


def _theta_positions(
    model: KBMapLayer, theta: Any, positions: Any, min_samples: int
) -> tuple[Tensor, Tensor]:
    th = as_float_tensor(theta, "theta")
    x = as_float_tensor(positions, "positions")
    d = model.n_joints
    if th.dim() == 0 or th.shape[-1] != d:
        raise ValueError(f"theta: expected shape (..., {d}) ({d} joints), got {tuple(th.shape)}")
    if x.dim() == 0 or x.shape[-1] != 3:
        raise ValueError(f"positions: expected shape (..., 3), got {tuple(x.shape)}")
    if th.shape[:-1] != x.shape[:-1]:
        raise ValueError(
            f"theta {tuple(th.shape)} and positions {tuple(x.shape)} must have the same batch shape"
        )
    check_finite(th, "theta")
    check_finite(x, "positions")
    th2, _ = flatten(th.to(device=model.device))
    x2, _ = flatten(x.to(dtype=F64, device=model.device))
    if th2.shape[0] < min_samples:
        raise ValueError(f"need at least {min_samples} sample(s), got {th2.shape[0]}")
    return th2, x2


# --------------------------------------------------------------------------- tool
def with_tool_offset(model: KBMapLayer, t: Tensor, *, outputs: str = "pose") -> KBMapLayer:
    r"""A new KB-Map of a tool on the end frame, by exact control-net algebra (no refit).

    Args:
        model: a 12-output full-pose :class:`~kbmap_torch.KBMapLayer` (``[p, R.flatten()]``).
        t: ``(3,)``: a tool point in the end frame; the new frame is the end frame translated
            by ``t`` (same rotation): ``p' = p + R t``, control net ``G_p + G_R t``.
            ``(4, 4)``: a rigid tool transform ``T_t = [R_t, t; 0, 1]``; the new frame is
            ``T(θ) T_t``: ``p' = p + R t``, ``R' = R R_t`` (control blocks ``G_R[i] @ R_t``).
        outputs: ``"pose"`` (12-output model of the tool frame) or ``"position"`` (3-output
            model of the tool point).

    Returns:
        A new layer with ``model``'s layout, dtype and device; ``model`` is not changed.

    Raises:
        ValueError: the model is not 12-output, ``t`` has another shape or is not rigid, or
            ``outputs`` is unknown.
    """
    _check_layer(model, (POSE_FEATURES,), "with_tool_offset")
    if outputs not in _OUTPUTS:
        raise ValueError(f"outputs must be one of {_OUTPUTS}, got {outputs!r}")
    tt = as_float_tensor(t, "t").detach().to(device=model.device)
    g_p, g_r = _split_pose_net(model)
    if tuple(tt.shape) == (3,):
        check_finite(tt, "t")
        r_t, p_t = None, tt.to(F64)
    elif tuple(tt.shape) == (4, 4):
        r_t, p_t = _rigid(tt, "t")
    else:
        raise ValueError(
            f"t: expected a tool point (3,) or a tool transform (4, 4), got {tuple(tt.shape)}"
        )
    new_p = g_p + g_r @ p_t  # p + R t, per control point: b_i + B_i t
    if outputs == "position":
        return _new_like(model, new_p)
    new_r = g_r if r_t is None else g_r @ r_t
    return _new_like(model, _join_pose_net(new_p, new_r))


def fit_tool_offset(pose_model: KBMapLayer, theta: Tensor, positions: Tensor) -> Tensor:
    r"""Least-squares tool point ``t (3,)`` in the end frame from observed tool positions.

    Solves ``min_t Σ_j ||p(θ_j) + R(θ_j) t - x_j||²`` with ``p``, ``R`` the model's position and
    (unprojected) rotation outputs, so that ``with_tool_offset(pose_model, t)`` reproduces the
    fit exactly. For an exact model one noise-free sample already determines ``t``
    (``R`` is invertible); more samples, with different orientations, average noise.

    Args:
        pose_model: a 12-output full-pose model of the end frame (without the tool).
        theta: ``(..., n_joints)`` joint values.
        positions: ``(..., 3)`` observed tool-point positions in the model's base frame.

    Returns:
        ``t (3,)`` in the model's dtype.
    """
    _check_layer(pose_model, (POSE_FEATURES,), "fit_tool_offset")
    th, x = _theta_positions(pose_model, theta, positions, min_samples=1)
    with torch.no_grad():
        f = pose_model.forward(th.to(pose_model.dtype)).to(F64)
    r = f[:, 3:].reshape(-1, 3, 3)
    a = r.reshape(-1, 3)  # stacked rotations (3m, 3)
    b = (x - f[:, :3]).reshape(-1)  # (3m,)
    sol = torch.linalg.lstsq(a, b[:, None], driver="gelsd")
    sv = sol.singular_values
    if sv.numel() < 3 or float(sv[-1]) <= 1e-10 * float(sv[0]):
        raise ValueError(
            "fit_tool_offset: the model's rotations at these joint values do not determine t "
            "(is the rotation part of the model zero or degenerate?)"
        )
    return sol.solution[:, 0].to(pose_model.dtype)


# --------------------------------------------------------------------------- base
def fit_base_transform(model: KBMapLayer, theta: Tensor, positions: Tensor) -> Tensor:
    r"""The rigid transform ``T`` with ``x_j ≈ R f(θ_j) + p`` (Kabsch / Umeyama without scale).

    ``f(θ_j)`` are the model's predicted positions (the first three outputs; a 3- or 12-output
    model), ``x_j`` the same points observed in an unknown frame (e.g. a camera). With centred
    point sets ``y_j - ȳ`` (model) and ``x_j - x̄`` (observed), ``H = Σ (y_j - ȳ)(x_j - x̄)ᵀ``,
    ``H = U Σ Vᵀ``: ``R = V diag(1, 1, det(V Uᵀ)) Uᵀ`` (a proper rotation), ``p = x̄ - R ȳ``.
    This is the least-squares optimum of ``Σ ||R y_j + p - x_j||²``.

    Args:
        model: a 3- or 12-output model of the observed point in the robot's base frame.
        theta: ``(..., n_joints)`` joint values.
        positions: ``(..., 3)`` observed positions in the unknown frame.

    Returns:
        ``T (4, 4)`` (model dtype) mapping model (base-frame) coordinates to the observed frame;
        :func:`with_base_transform` applies it to a model.

    Raises:
        ValueError: fewer than 3 samples, or predicted points (nearly) collinear, so the
            rotation is not determined.
    """
    _check_layer(model, (3, POSE_FEATURES), "fit_base_transform")
    th, x = _theta_positions(model, theta, positions, min_samples=3)
    with torch.no_grad():
        y = model.forward(th.to(model.dtype)).to(F64)[:, :3]
    y_c, x_c = y.mean(0), x.mean(0)
    h = (y - y_c).T @ (x - x_c)
    s = torch.linalg.svdvals(h)
    # Two non-zero singular values are enough (the third axis follows from det = +1).
    if float(s[1]) <= 1e-10 * max(float(s[0]), 1e-300):
        raise ValueError(
            "fit_base_transform: the predicted points are (nearly) collinear or identical; "
            "the rotation is not determined (use at least 3 non-collinear configurations)"
        )
    r = so3.project(h.T)  # Kabsch: V diag(1, 1, det(V Uᵀ)) Uᵀ, the nearest rotation to Hᵀ
    out = torch.eye(4, dtype=F64, device=h.device)
    out[:3, :3] = r
    out[:3, 3] = x_c - r @ y_c
    return out.to(model.dtype)


def with_base_transform(model: KBMapLayer, transform: Tensor) -> KBMapLayer:
    r"""A new KB-Map expressed in another frame: ``x = R_b f(θ) + p_b`` exactly (no refit).

    Control points become ``R_b b_i + p_b`` (exact because the feature weights sum to one) and,
    for a 12-output model, rotation blocks ``R_b G_R[i]`` (``R' = R_b R(θ)``).

    Args:
        model: a 3-output position or 12-output full-pose model.
        transform: ``(4, 4)`` rigid transform ``[R_b, p_b; 0, 1]`` (e.g. from
            :func:`fit_base_transform`).

    Returns:
        A new layer (same layout, dtype, device); ``model`` is unchanged.
    """
    _check_layer(model, (3, POSE_FEATURES), "with_base_transform")
    tt = as_float_tensor(transform, "transform").detach().to(device=model.device)
    if tuple(tt.shape) != (4, 4):
        raise ValueError(f"transform: expected shape (4, 4), got {tuple(tt.shape)}")
    r_b, p_b = _rigid(tt, "transform")
    g = model.control_net.detach().to(F64)
    new_p = g[:, :3] @ r_b.T + p_b  # rows: R_b b_i + p_b
    if model.out_features == 3:
        return _new_like(model, new_p)
    new_r = r_b @ g[:, 3:].reshape(-1, 3, 3)
    return _new_like(model, _join_pose_net(new_p, new_r))


# --------------------------------------------------------------------------- frames from data
# Rotation blocks of measured poses may carry float32 / PnP round-off: accept |RᵀR - I| up to
# this, then project onto SO(3).
_POSE_TOL = 1e-3


def make_rigid(r: Tensor, p: Tensor) -> Tensor:
    """``R (..., 3, 3)``, ``p (..., 3)`` -> ``[[R, p], [0, 1]] (..., 4, 4)``."""
    out = torch.zeros(*r.shape[:-2], 4, 4, dtype=r.dtype, device=r.device)
    out[..., :3, :3] = r
    out[..., :3, 3] = p
    out[..., 3, 3] = 1.0
    return out


def invert_rigid(t: Tensor) -> Tensor:
    """Inverse of rigid transforms ``t (..., 4, 4)``: ``[[Rᵀ, -Rᵀ p], [0, 1]]``."""
    r = t[..., :3, :3].mT
    return make_rigid(r, -(r @ t[..., :3, 3:4])[..., 0])


def check_poses(poses: Any, name: str = "measured", tol: float = _POSE_TOL) -> Tensor:
    """Validate measured poses ``(m, 4, 4)``; return them in float64 with projected rotations.

    Raises:
        ValueError: wrong shape, a non-finite entry, a last row other than ``[0, 0, 0, 1]``, or a
            rotation block that is not a rotation (``|RᵀR - I| > tol`` or ``det R < 0``); the
            message names the first bad row.
    """
    t = as_float_tensor(poses, name).detach().to(F64).cpu()
    if t.dim() != 3 or tuple(t.shape[1:]) != (4, 4):
        raise ValueError(f"{name}: expected poses of shape (m, 4, 4), got {tuple(t.shape)}")
    bad = (~torch.isfinite(t)).flatten(1).any(1)
    if bool(bad.any()):
        raise ValueError(f"{name}: row {int(bad.nonzero()[0, 0])} has NaN or inf entries")
    bottom = torch.tensor([0.0, 0.0, 0.0, 1.0], dtype=F64)
    dev = (t[:, 3] - bottom).abs().amax(1)
    if bool((dev > tol).any()):
        j = int((dev > tol).nonzero()[0, 0])
        raise ValueError(
            f"{name}: row {j} is not a rigid transform (last row {t[j, 3].tolist()}, "
            "expected [0, 0, 0, 1])"
        )
    r = t[:, :3, :3]
    ortho = (r.mT @ r - torch.eye(3, dtype=F64)).abs().flatten(1).amax(1)
    det = torch.linalg.det(r)
    bad = (ortho > tol) | (det <= 0)
    if bool(bad.any()):
        j = int(bad.nonzero()[0, 0])
        raise ValueError(
            f"{name}: row {j} is not a rigid transform: its rotation block has "
            f"|RᵀR - I| = {float(ortho[j]):.3g}, det = {float(det[j]):.6g} (tolerance {tol:g})"
        )
    return make_rigid(so3.project(r), t[:, :3, 3])


def register_points(source: Tensor, target: Tensor, weights: Tensor | None = None) -> Tensor:
    r"""The rigid ``T (4, 4)`` with ``target_j ≈ R source_j + p`` (weighted Kabsch, float64).

    Args:
        source, target: ``(m, 3)`` corresponding points (``m ≥ 3``, not collinear).
        weights: ``(m,)`` non-negative weights (default all ones).

    Raises:
        ValueError: shapes differ, fewer than 3 points or (nearly) collinear points.
    """
    y = as_float_tensor(source, "source").detach().to(F64).cpu()
    x = as_float_tensor(target, "target").detach().to(F64).cpu()
    if y.dim() != 2 or y.shape[1] != 3 or x.shape != y.shape:
        raise ValueError(
            f"register_points: expected source and target of shape (m, 3), got "
            f"{tuple(y.shape)} and {tuple(x.shape)}"
        )
    if y.shape[0] < 3:
        raise ValueError(f"register_points: need at least 3 points, got {y.shape[0]}")
    w = torch.ones(y.shape[0], dtype=F64) if weights is None else weights.to(F64).cpu()
    w = w / w.sum()
    y_c, x_c = (w[:, None] * y).sum(0), (w[:, None] * x).sum(0)
    h = ((y - y_c) * w[:, None]).T @ (x - x_c)
    s = torch.linalg.svdvals(h)
    if float(s[1]) <= 1e-12 * max(float(s[0]), 1e-300):
        raise ValueError(
            "register_points: the points are (nearly) collinear or identical; the rotation is "
            "not determined"
        )
    r = so3.project(h.T)
    return make_rigid(r, x_c - r @ y_c)


def hand_eye(a: Tensor, b: Tensor, weights: Tensor | None = None) -> tuple[Tensor, Tensor]:
    r"""Closed-form ``Y, X (4, 4)`` with ``b_j ≈ Y a_j X`` (the ``A X = Y B`` problem).

    ``a (m, 4, 4)``: poses of the end link in the robot's base frame (nominal kinematics);
    ``b (m, 4, 4)``: measured poses of a frame rigidly attached to the end link, in the
    measurement frame. Returns ``Y`` (measurement <- base) and ``X`` (end link <- measured
    frame). Exact for noise-free data whose relative rotations have two non-parallel axes; with
    noise a good start for a least-squares refinement (see the module docstring).

    Raises:
        ValueError: shapes, fewer than 3 poses, or relative rotations about one axis only
            (``Y``'s rotation is then not determined).
    """
    a64 = check_poses(a, "a")
    b64 = check_poses(b, "b")
    if a64.shape != b64.shape:
        raise ValueError(f"hand_eye: a {tuple(a64.shape)} and b {tuple(b64.shape)} differ")
    m = a64.shape[0]
    if m < 3:
        raise ValueError(f"hand_eye: need at least 3 poses, got {m}")
    w = torch.ones(m, dtype=F64) if weights is None else weights.to(F64).cpu()
    ra, rb = a64[:, :3, :3], b64[:, :3, :3]
    # Pairs: consecutive samples, and every sample against the one farthest (in rotation) from
    # sample 0, so that a slowly varying sequence still has large relative rotations.
    far = int(so3.angle_between(ra, ra[:1].expand_as(ra)).argmax())
    j = torch.cat([torch.arange(m - 1), torch.arange(m)])
    k = torch.cat([torch.arange(1, m), torch.full((m,), far)])
    keep = j != k
    j, k = j[keep], k[keep]
    va = so3.log(ra[j] @ ra[k].mT)
    vb = so3.log(rb[j] @ rb[k].mT)
    ang = va.norm(dim=1)
    # Rotation vectors are ill-conditioned near π (axis sign) and meaningless near 0.
    ok = (ang > 1e-6) & (ang < math.pi - 0.2)
    if int(ok.sum()) < 2:
        raise ValueError("hand_eye: the poses do not rotate enough relative to each other")
    pw = (w[j] * w[k])[ok]
    h = (va[ok] * pw[:, None]).T @ vb[ok]
    s = torch.linalg.svdvals(h)
    if float(s[1]) <= 1e-9 * max(float(s[0]), 1e-300):
        raise ValueError(
            "hand_eye: all relative rotations are about one axis; the measurement frame's "
            "rotation is not determined (move more joints)"
        )
    r_y = so3.project(h.T)
    r_x = so3.project((w[:, None, None] * (ra.mT @ r_y.T @ rb)).sum(0))
    # R_Y R_Aj p_X + p_Y = p_Bj - R_Y p_Aj
    lhs = torch.cat([r_y @ ra, torch.eye(3, dtype=F64).expand(m, 3, 3)], dim=2)  # (m, 3, 6)
    rhs = b64[:, :3, 3] - a64[:, :3, 3] @ r_y.T
    sw = w.sqrt()[:, None]
    sol = torch.linalg.lstsq(
        (lhs * sw[:, :, None]).reshape(-1, 6), (rhs * sw).reshape(-1, 1)
    ).solution[:, 0]
    return make_rigid(r_y, sol[3:]), make_rigid(r_x, sol[:3])
