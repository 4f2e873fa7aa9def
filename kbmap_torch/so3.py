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

:func:`polar_newton_schulz` is the cheap projection for matrices already close to a rotation
(a learned model's rotation block), used in the IK's inner loop where an SVD per iteration
would dominate the cost.

Shapes follow the library's idiom: any leading batch dims ``...``.
"""

from __future__ import annotations

import roma
import torch
from torch import Tensor

__all__ = ["project", "exp", "log", "skew", "vee", "angle_between", "polar_newton_schulz"]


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
