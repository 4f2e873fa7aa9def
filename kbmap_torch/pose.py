"""The 12-output full-pose layout and conversions to and from homogeneous transforms.

A 12-output KB-Map models ``[x, y, z, R00, R01, R02, R10, R11, R12, R20, R21, R22]``: the
position followed by the rotation matrix in row-major order. Every entry of a serial chain's
transform is multilinear in ``(1, cos θ_k, sin θ_k)`` (MATH.md §3), so this model is exact.
"""

from __future__ import annotations

import torch
from torch import Tensor

from . import so3 as _so3
from ._batch import as_float_tensor

__all__ = ["POSE_FEATURES", "pose_to_features", "features_to_pose", "project_to_so3"]

POSE_FEATURES = 12
"""Number of pose features: ``[x, y, z, R00, R01, ..., R22]`` (position, then the rotation row by row)."""


def pose_to_features(pose: Tensor) -> Tensor:
    """``pose (..., 4, 4)`` (or ``(..., 3, 4)``) ``-> (..., 12)``: ``[p, R.flatten()]``.

    Accepts pytorch-kinematics ``Transform3d.get_matrix()`` output directly.
    """
    pose = as_float_tensor(pose, "pose")
    if pose.dim() < 2 or pose.shape[-1] != 4 or pose.shape[-2] not in (3, 4):
        raise ValueError(f"pose: expected shape (..., 4, 4), got {tuple(pose.shape)}")
    p = pose[..., :3, 3]
    r = pose[..., :3, :3].reshape(pose.shape[:-2] + (9,))
    return torch.cat([p, r], dim=-1)


def project_to_so3(m: Tensor) -> Tensor:
    """Nearest rotation (Frobenius norm) to each ``m (..., 3, 3)``: ``U diag(1, 1, det) Vᵀ``.

    The same function as :func:`kbmap_torch.so3.project` (kept here, where the README shows it):
    a proper rotation also for a reflection's neighbourhood, with a finite backward at rotations.
    """
    return _so3.project(m)


def features_to_pose(features: Tensor, project: bool = True) -> Tensor:
    """``features (..., 12) -> (..., 4, 4)``; with ``project`` the rotation is projected onto SO(3).

    A learned model's rotation block is only approximately orthonormal (paper II-D notes the
    redundant representation "can generate non-valid orientations"); projection fixes that.
    """
    features = as_float_tensor(features, "features")
    if features.shape[-1:] != (POSE_FEATURES,):
        raise ValueError(f"features: expected shape (..., 12), got {tuple(features.shape)}")
    batch = features.shape[:-1]
    r = features[..., 3:].reshape(batch + (3, 3))
    if project:
        r = project_to_so3(r)
    out = torch.zeros(batch + (4, 4), dtype=features.dtype, device=features.device)
    out[..., :3, :3] = r
    out[..., :3, 3] = features[..., :3]
    out[..., 3, 3] = 1.0
    return out
