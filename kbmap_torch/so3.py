"""Rotations: the one owner of the SO(3) helpers (projection, exp, log, skew / vee, geodesic angle).

Every module that needs a rotation helper imports it from here; nothing else writes its own.
The heavy lifting is done by `roma <https://github.com/naver/roma>`_, a kept library made for
rotations in PyTorch:

- :func:`project` is ``roma.special_procrustes``: the nearest rotation in the Frobenius norm
  (``U diag(1, 1, det(U Vᵀ)) Vᵀ``, so a matrix whose nearest orthogonal matrix is a reflection
  still gives a proper rotation), with a backward that stays finite at repeated singular
  values, which is exactly the case of a rotation (``torch.linalg.svd``'s backward is NaN there).
- :func:`exp` / :func:`log` are ``roma.rotvec_to_rotmat`` / ``roma.rotmat_to_rotvec``
  (through the unit quaternion: accurate near 0 and near π, smooth gradients at 0).
- :func:`from_quaternion` / :func:`from_euler` (instrument outputs: quaternions in either
  component order, Euler angles of any intrinsic or extrinsic convention) are
  ``roma.unitquat_to_rotmat`` / ``roma.euler_to_rotmat``.

:func:`polar_newton_schulz` is the cheap projection for matrices already close to a rotation
(a learned model's rotation block), used in the IK's inner loop where an SVD per iteration
would dominate the cost; :func:`log_fast` is :func:`log` for a flat batch without validation,
in fewer (fused) operations, for the same loop (tested against :func:`log`).
:func:`polar_newton_schulz_np` / :func:`log_fast_np` are their numpy twins (float32/float64 arrays, the
same formulas and the same constant map) for the IK's small-problem loop, where a numpy call
costs a fraction of a torch operator's dispatch (tested against the torch versions);
:func:`polar_newton_schulz_one` is the one-matrix twin on Python floats (the tracking loop).

Shapes follow the library's idiom: any leading batch dims ``...``.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np
import roma
import torch
from torch import Tensor

__all__ = [
    "project",
    "exp",
    "log",
    "log_fast",
    "skew",
    "vee",
    "angle_between",
    "from_euler",
    "from_quaternion",
    "EULER_AXES",
    "polar_newton_schulz",
    "polar_newton_schulz_np",
    "log_fast_np",
    "polar_newton_schulz_one",
    "skew_array",
    "exp_array",
]


def _check_matrix(m: Tensor, name: str) -> None:
    if not isinstance(m, Tensor):
        raise TypeError(f"{name}: expected a torch.Tensor, got {type(m).__name__}")
    if m.dim() < 2 or m.shape[-2:] != (3, 3):
        raise ValueError(f"{name}: expected shape (..., 3, 3), got {tuple(m.shape)}")


def _check_vector(w: Tensor, name: str) -> None:
    if not isinstance(w, Tensor):
        raise TypeError(f"{name}: expected a torch.Tensor, got {type(w).__name__}")
    if w.dim() < 1 or w.shape[-1] != 3:
        raise ValueError(f"{name}: expected shape (..., 3), got {tuple(w.shape)}")


def project(m: Tensor) -> Tensor:
    """Nearest rotation (Frobenius norm) to each ``m (..., 3, 3)`` -> ``(..., 3, 3)``.

    ``U diag(1, 1, det(U Vᵀ)) Vᵀ`` (special Procrustes): always a proper rotation, also when the
    nearest orthogonal matrix is a reflection. Differentiable with a finite gradient everywhere,
    including at a rotation (repeated singular values), where the SVD's backward is undefined.
    Float16 / bfloat16 inputs are projected in float32 and cast back.
    """
    _check_matrix(m, "m")
    if m.dtype in (torch.float16, torch.bfloat16):
        return roma.special_procrustes(m.float()).to(m.dtype)
    return roma.special_procrustes(m)


def exp(w: Tensor) -> Tensor:
    """Rotation vector ``w (..., 3)`` (axis · angle) -> rotation matrix ``(..., 3, 3)``."""
    _check_vector(w, "w")
    return roma.rotvec_to_rotmat(w)


def log(r: Tensor) -> Tensor:
    """Rotation matrix ``r (..., 3, 3)`` -> rotation vector ``(..., 3)``, angle in ``[0, π]``."""
    _check_matrix(r, "r")
    return roma.rotmat_to_rotvec(r)


def skew(w: Tensor) -> Tensor:
    """``w (..., 3) -> [w]× (..., 3, 3)``, the matrix with ``[w]× v = w × v``."""
    _check_vector(w, "w")
    zero = torch.zeros_like(w[..., 0])
    wx, wy, wz = w.unbind(-1)
    return torch.stack(
        [
            torch.stack([zero, -wz, wy], dim=-1),
            torch.stack([wz, zero, -wx], dim=-1),
            torch.stack([-wy, wx, zero], dim=-1),
        ],
        dim=-2,
    )


def vee(m: Tensor) -> Tensor:
    """Inverse of :func:`skew` on the skew part: ``m (..., 3, 3) -> (..., 3)``, ``vee((m - mᵀ) / 2)``."""
    _check_matrix(m, "m")
    return 0.5 * torch.stack(
        [m[..., 2, 1] - m[..., 1, 2], m[..., 0, 2] - m[..., 2, 0], m[..., 1, 0] - m[..., 0, 1]],
        dim=-1,
    )


def angle_between(r1: Tensor, r2: Tensor) -> Tensor:
    """Geodesic angle (rad, ``[0, π]``) between rotations ``r1, r2 (..., 3, 3)`` -> ``(...)``."""
    _check_matrix(r1, "r1")
    _check_matrix(r2, "r2")
    return torch.linalg.vector_norm(log(r1 @ r2.mT), dim=-1)


EULER_AXES = "XYZxyz"
"""Euler convention letters: upper case intrinsic (axes of the rotating frame), lower case
extrinsic (fixed axes)."""


def from_quaternion(q: Tensor, order: str = "wxyz") -> Tensor:
    """Quaternions ``q (..., 4)`` -> rotation matrices ``(..., 3, 3)`` (``roma``).

    Args:
        q: quaternions, normalised here (an instrument's rounding leaves ``|q| ≠ 1``).
        order: ``"wxyz"`` (scalar first, e.g. ROS' ``tf`` printouts differ: check) or
            ``"xyzw"`` (scalar last, ``roma`` / SciPy's order).

    Raises:
        ValueError: an unknown ``order``, a shape not ``(..., 4)``, or a (near) zero quaternion.
    """
    if order not in ("wxyz", "xyzw"):
        raise ValueError(f"quaternion order must be 'wxyz' or 'xyzw', got {order!r}")
    if not isinstance(q, Tensor) or q.dim() < 1 or q.shape[-1] != 4:
        raise ValueError(
            f"quaternion: expected shape (..., 4), got {tuple(getattr(q, 'shape', ()))}"
        )
    n = torch.linalg.vector_norm(q, dim=-1)
    if bool((n < 1e-6).any()):
        raise ValueError("quaternion: a (near) zero quaternion is no rotation")
    xyzw = roma.quat_wxyz_to_xyzw(q) if order == "wxyz" else q
    return roma.unitquat_to_rotmat(xyzw / n[..., None])


def from_euler(angles: Tensor, convention: str, *, degrees: bool) -> Tensor:
    """Euler angles ``(..., 3)`` -> rotation matrices ``(..., 3, 3)`` (``roma``).

    Args:
        angles: the three angles, in the order of ``convention``'s axes.
        convention: three axis letters, all upper case (intrinsic: ``"XYZ"`` is
            ``R_x(a) R_y(b) R_z(c)``, each rotation about the already rotated frame's axis) or all
            lower case (extrinsic: ``"xyz"`` is ``R_z(c) R_y(b) R_x(a)``, about the fixed axes).
        degrees: the angles are in degrees (else radians); no default, say which.

    Raises:
        ValueError: a convention that is not three letters of one case from ``X, Y, Z`` with no
            axis twice in a row, or a shape not ``(..., 3)``.
    """
    if (
        not isinstance(convention, str)
        or len(convention) != 3
        or not (convention.isupper() or convention.islower())
        or any(c not in EULER_AXES for c in convention)
        or convention[0] == convention[1]
        or convention[1] == convention[2]
    ):
        raise ValueError(
            f"Euler convention {convention!r}: expected three axes, all upper case (intrinsic, "
            "e.g. 'XYZ', 'ZYX', 'ZXZ') or all lower case (extrinsic, e.g. 'xyz'), no axis twice "
            "in a row"
        )
    if not isinstance(angles, Tensor) or angles.dim() < 1 or angles.shape[-1] != 3:
        raise ValueError(
            f"Euler angles: expected shape (..., 3), got {tuple(getattr(angles, 'shape', ()))}"
        )
    return roma.euler_to_rotmat(
        convention, angles, degrees=bool(degrees), dtype=angles.dtype, device=angles.device
    )


def polar_newton_schulz(m: Tensor, iterations: int = 3) -> Tensor:
    """Orthonormal polar factor of a near-orthonormal ``m (..., 3, 3)``: ``X ← X (3I - XᵀX) / 2``.

    Converges quadratically when the singular values lie in ``(0, √3)``; a learned model's
    rotation block inside its training region is orthonormal to ~1e-6, so two steps are exact
    to round-off. Far from orthonormal the result is meaningless: use :func:`project` there.
    """
    x = m
    for _ in range(iterations):
        x = 1.5 * x - 0.5 * (x @ (x.mT @ x))
    return x


_SHEPPERD: dict[tuple[torch.dtype, torch.device], Tensor] = {}


def _shepperd_map(dtype: torch.dtype, device: torch.device) -> Tensor:
    """``(10, 16)``: ``[1, vec(m)] @ S`` is Shepperd's ``4 x 4`` candidate matrix ``K`` whose
    row ``i`` is ``4 q_i q`` (quaternion ``q = [w, x, y, z]``) and diagonal ``4 q_i²``."""
    key = (dtype, device)
    out = _SHEPPERD.get(key)
    if out is None:
        s = torch.zeros(10, 4, 4, dtype=torch.float64)
        e = {(i, j): 1 + 3 * i + j for i in range(3) for j in range(3)}  # column of m_ij
        for i, signs in enumerate(((1, 1, 1), (1, -1, -1), (-1, 1, -1), (-1, -1, 1))):
            s[0, i, i] = 1.0  # diag4_i = 1 ± m00 ± m11 ± m22
            for j in range(3):
                s[e[j, j], i, i] = signs[j]
        # off-diagonal: w-x: m21 - m12, w-y: m02 - m20, w-z: m10 - m01,
        # x-y: m10 + m01, x-z: m02 + m20, y-z: m12 + m21
        pairs = {
            (0, 1): ((2, 1), (1, 2), -1), (0, 2): ((0, 2), (2, 0), -1),
            (0, 3): ((1, 0), (0, 1), -1), (1, 2): ((1, 0), (0, 1), 1),
            (1, 3): ((0, 2), (2, 0), 1), (2, 3): ((1, 2), (2, 1), 1),
        }  # fmt: skip
        for (i, j), (pa, pb, sign) in pairs.items():
            for a, b in ((i, j), (j, i)):
                s[e[pa], a, b] += 1.0
                s[e[pb], a, b] += sign
        out = _SHEPPERD[key] = s.reshape(10, 16).to(dtype=dtype, device=device)
    return out


def log_fast(m: Tensor) -> Tensor:
    """:func:`log` for a flat batch ``m (B, 3, 3)`` -> ``(B, 3)``, no validation (hot loops).

    Through the quaternion, taking for each row the best-conditioned of Shepperd's four
    candidates (accurate near 0 and near π, where ``vee(m - mᵀ) / 2 = sin φ · axis`` loses
    the axis); angle in ``[0, π]``. The candidates are one product with a constant matrix, so
    this costs a handful of batched operations (about a quarter of :func:`log`'s at small
    batches); equal to :func:`log` to round-off (``tests/test_so3.py``).
    """
    b = m.shape[0]
    mv = torch.nn.functional.pad(m.reshape(b, 9), (1, 0), value=1.0)  # [1, vec(m)]
    cand = (mv @ _shepperd_map(m.dtype, m.device)).reshape(b, 4, 4)  # row i: 4 q_i q
    diag4 = cand.diagonal(dim1=-2, dim2=-1)  # 4 q_i²
    best = diag4.argmax(dim=-1, keepdim=True)  # the largest |q_i|: best conditioned
    row = torch.take_along_dim(cand, best[:, :, None], dim=1)[:, 0]  # (B, 4)
    quat = row * torch.rsqrt(torch.clamp(4.0 * torch.take_along_dim(diag4, best, 1), min=0.01))
    quat = torch.where(quat[:, :1] < 0, -quat, quat)  # w >= 0: angle in [0, π]
    qv, qw = quat[:, 1:], quat[:, :1]
    vn = torch.linalg.vector_norm(qv, dim=-1, keepdim=True)
    # angle / |v| = 2 atan2(|v|, w) / |v| -> 2 / w as |v| -> 0 (w -> 1)
    scale = torch.where(
        vn > 1e-12, 2.0 * torch.atan2(vn, qw) / vn.clamp(min=1e-30), 2.0 / qw.clamp(min=1e-30)
    )
    return qv * scale


def polar_newton_schulz_np(m: np.ndarray, iterations: int = 3) -> np.ndarray:
    """numpy twin of :func:`polar_newton_schulz`: ``m (..., 3, 3) -> (..., 3, 3)``."""
    if m.ndim == 3 and m.shape[0] == 1:  # one matrix: 2-D products cost half a batched one
        return polar_newton_schulz_np(m[0], iterations)[None]
    x = m
    for _ in range(iterations):
        x = 1.5 * x - 0.5 * (x @ (x.swapaxes(-1, -2) @ x))
    return x


def polar_newton_schulz_one(m: Sequence[float], iterations: int = 3) -> list[float]:
    """:func:`polar_newton_schulz` of one row-major ``3 x 3`` matrix given as 9 Python floats
    (float64 arithmetic, for the IK's tracking loop, where numpy's per-call dispatch would
    dominate). ``X ← 1.5 X - 0.5 X (XᵀX)`` written out with ``S = XᵀX`` symmetric."""
    a, b, c, d, e, f, g, h, i = m
    for _ in range(iterations):
        s00, s11, s22 = a * a + d * d + g * g, b * b + e * e + h * h, c * c + f * f + i * i
        s01, s02, s12 = a * b + d * e + g * h, a * c + d * f + g * i, b * c + e * f + h * i
        # 1.5 X - 0.5 X S = X T with T = 1.5 I - 0.5 S
        t00, t11, t22 = 1.5 - 0.5 * s00, 1.5 - 0.5 * s11, 1.5 - 0.5 * s22
        t01, t02, t12 = -0.5 * s01, -0.5 * s02, -0.5 * s12
        a, b, c = (
            a * t00 + b * t01 + c * t02, a * t01 + b * t11 + c * t12, a * t02 + b * t12 + c * t22,
        )  # fmt: skip
        d, e, f = (
            d * t00 + e * t01 + f * t02, d * t01 + e * t11 + f * t12, d * t02 + e * t12 + f * t22,
        )  # fmt: skip
        g, h, i = (
            g * t00 + h * t01 + i * t02, g * t01 + h * t11 + i * t12, g * t02 + h * t12 + i * t22,
        )  # fmt: skip
    return [a, b, c, d, e, f, g, h, i]


_SHEPPERD_NP: dict[int, np.ndarray] = {}


def log_fast_np(m: np.ndarray) -> np.ndarray:
    """numpy twin of :func:`log_fast`: a flat float32/float64 batch ``m (B, 3, 3)`` -> ``(B, 3)``
    (computed in ``m``'s dtype)."""
    if m.shape[0] == 1:  # one matrix (the IK's tracking loop): the same formula on floats
        return np.array([_log_one(m.reshape(9).tolist())], dtype=m.dtype)
    key = m.dtype.itemsize  # (dtype.name is a slow Python property)
    shep = _SHEPPERD_NP.get(key)
    if shep is None:
        tdt = torch.float32 if key == 4 else torch.float64
        shep = _SHEPPERD_NP[key] = _shepperd_map(tdt, torch.device("cpu")).numpy()
    b = m.shape[0]
    cand = (m.reshape(b, 9) @ shep[1:] + shep[0]).reshape(b, 4, 4)  # row i: 4 q_i q
    diag4 = cand.reshape(b, 16)[:, ::5]  # 4 q_i²
    best = diag4.argmax(axis=-1)  # the largest |q_i|: best conditioned
    # (the largest diagonal entry is the max: a reduction instead of a second gather)
    quat = cand[np.arange(b), best] / np.sqrt(np.maximum(4.0 * diag4.max(axis=-1), 0.01))[:, None]
    quat = np.where(quat[:, :1] < 0, -quat, quat)  # w >= 0: angle in [0, π]
    qv, qw = quat[:, 1:], quat[:, :1]
    vn = np.sqrt((qv * qv).sum(axis=-1, keepdims=True))
    # angle / |v| = 2 atan2(|v|, w) / |v|, one branch: below |v| = 1e-12, where log_fast takes
    # its limit 2 / w, atan2(|v|, w) = |v| / w to round-off, and |v| = 0 gives 0 either way
    return qv * (2.0 * np.arctan2(vn, qw) / np.maximum(vn, 1e-30))


def _log_one(m: list[float]) -> list[float]:
    """:func:`log_fast_np` of one row-major ``3 x 3`` matrix on Python floats (no numpy
    dispatch per call): Shepperd's candidate rows of :func:`_shepperd_map` written out, the
    best-conditioned one (first largest diagonal, as ``argmax``), ``w >= 0``, the same scale."""
    if not all(map(math.isfinite, m)):  # the batched product spreads NaN to every entry
        return [math.nan] * 3
    m00, m01, m02, m10, m11, m12, m20, m21, m22 = m
    diag = (
        1.0 + m00 + m11 + m22, 1.0 + m00 - m11 - m22,
        1.0 - m00 + m11 - m22, 1.0 - m00 - m11 + m22,
    )  # fmt: skip
    best = max(range(4), key=diag.__getitem__)
    a, b, c = m21 - m12, m02 - m20, m10 - m01  # K[0, 1:] (w-x, w-y, w-z)
    e, f, g = m10 + m01, m02 + m20, m12 + m21  # K[1, 2], K[1, 3], K[2, 3]
    row = (
        (diag[0], a, b, c), (a, diag[1], e, f), (b, e, diag[2], g), (c, f, g, diag[3]),
    )[best]  # fmt: skip
    s = 1.0 / math.sqrt(max(4.0 * diag[best], 0.01))
    qw, qx, qy, qz = row[0] * s, row[1] * s, row[2] * s, row[3] * s
    if qw < 0:  # w >= 0: angle in [0, π]
        qw, qx, qy, qz = -qw, -qx, -qy, -qz
    vn = math.sqrt(qx * qx + qy * qy + qz * qz)
    if vn > 1e-12:
        scale = 2.0 * math.atan2(vn, qw) / max(vn, 1e-30)
    else:
        scale = 2.0 / max(qw, 1e-30)
    return [qx * scale, qy * scale, qz * scale]


# ---------------------------------------------------------------- numpy or torch, any batch
# [w]× flattened row-major = w · _SKEW9 (ε_pmr at [m, 3 p + r])
_SKEW9 = np.zeros((3, 9))
for _p, _m, _r in ((0, 1, 2), (1, 2, 0), (2, 0, 1)):
    _SKEW9[_m, 3 * _p + _r], _SKEW9[_r, 3 * _p + _m] = 1.0, -1.0
# Taylor coefficients in t² of sin t / t, (1 - cos t) / t² and (t - sin t) / t³: below
# t = 0.1 five terms are exact to rounding (the first omitted one is < t^10 / 10! < 3e-17).
_SERIES = np.array(
    [
        [1.0, 1 / 2, 1 / 6],
        [-1 / 6, -1 / 24, -1 / 120],
        [1 / 120, 1 / 720, 1 / 5040],
        [-1 / 5040, -1 / 40320, -1 / 362880],
        [1 / 362880, 1 / 3628800, 1 / 39916800],
    ]
)
_SMALL2 = 0.01  # t² below which the series is used


def _const(a: np.ndarray, like: Any) -> Any:
    if isinstance(like, (np.ndarray, np.generic)):
        return a.astype(like.dtype, copy=False)
    return torch.as_tensor(a, dtype=like.dtype, device=like.device)


def skew_array(w: Any) -> Any:
    """``w (..., 3) -> [w]× (..., 3, 3)`` for a numpy array or a torch tensor (one product with
    a constant: few calls whatever the batch; differentiable in torch)."""
    flat = w.reshape(-1, 3) @ _const(_SKEW9, w)
    return flat.reshape(*w.shape[:-1], 3, 3)


def _coefficients(w2: Any, xp: Any) -> Any:
    """``t² (...)`` -> ``(..., 3)``: ``sin t / t``, ``(1 - cos t) / t²``, ``(t - sin t) / t³``
    without cancellation (the series below ``t = 0.1``, the closed forms above; numpy looks
    at the data first, torch evaluates both so that ``torch.func`` transforms can trace it)."""
    t4 = w2 * w2
    ones = w2 * 0.0 + 1.0
    powers = xp.stack([ones, w2, t4, t4 * w2, t4 * t4], -1)
    abc = (powers.reshape(-1, 5) @ _const(_SERIES, w2)).reshape(*w2.shape, 3)
    if xp is np and not bool((w2 >= _SMALL2).any()):
        return abc
    big = w2 >= _SMALL2
    safe = xp.where(big, w2, ones)  # (keeps autograd away from t = 0)
    t = xp.sqrt(safe)
    s, h = xp.sin(t), xp.sin(0.5 * t)
    direct = xp.stack([s / t, 2.0 * h * h / safe, (t - s) / (safe * t)], -1)
    return xp.where(big[..., None], direct, abc)


def exp_array(w: Any, left_jacobian: bool = False) -> tuple[Any, Any]:
    """Rotation vectors ``w (..., 3)`` (numpy or torch) -> ``exp([w]×) = I + a K + b K²``
    ``(..., 3, 3)`` and, with ``left_jacobian``, ``J_l(w) = I + b K + c K²`` (else ``None``;
    ``K = [w]×``, ``d exp([w]×) = [J_l(w) dw]× exp([w]×)``).

    The coefficients ``a = sin t / t``, ``b = (1 - cos t) / t²``, ``c = (t - sin t) / t³`` have
    no cancellation near ``t = 0`` (their series below 0.1 rad), so small rotations (bearing
    tilts of ~1e-3 rad) are exact to rounding; :func:`exp` (``roma``) is off by ~1e-13 there and
    its derivative by up to ``|w|`` below 1e-6 rad. Differentiable in torch (finite at 0)."""
    eye = _const(np.eye(3), w)
    kx = skew_array(w)
    kx2 = kx @ kx
    xp: Any = np if isinstance(w, np.ndarray) else torch
    w2 = (w * w).sum(-1)
    abc = _coefficients(np.asarray(w2) if xp is np else w2, xp)[..., None, None, :]
    rot = eye + abc[..., 0] * kx + abc[..., 1] * kx2
    if not left_jacobian:
        return rot, None
    return rot, eye + abc[..., 1] * kx + abc[..., 2] * kx2
