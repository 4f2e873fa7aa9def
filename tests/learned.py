"""Shared builders of the IK tests: configurations drawn in a robot's limits, an exactly fitted
KB-Map of it, and a solver paired with its general-loop reference."""

from __future__ import annotations

import math
from typing import Any

import torch

from kbmap_torch import KBMapLayer
from kbmap_torch.ik import Batching, DampedLeastSquaresIK
from kbmap_torch.robots import dh_urdf, load_urdf

F64 = torch.float64


def arm5_mixed() -> Any:
    """A 5-joint DH arm: revolute with limits, one prismatic, one continuous joint."""
    urdf = dh_urdf(
        a=[0.0, 0.3, 0.0, 0.25, 0.0],
        d=[0.2, 0.0, 0.1, 0.0, 0.08],
        alpha=[math.pi / 2, 0.0, math.pi / 2, -math.pi / 2, 0.0],
        joint_types="RRPCR",
        lower=[-2.5, -1.8, 0.0, None, -2.0],
        upper=[2.5, 1.8, 0.3, None, 2.0],
    )
    return load_urdf(urdf, "tool0")


def uniform(robot: Any, n: int, seed: int) -> torch.Tensor:
    """``(n, d)`` float64 configurations uniform in ``robot``'s limits (generator ``seed``)."""
    g = torch.Generator().manual_seed(seed)
    lo, hi = robot.lower, robot.upper
    return lo + (hi - lo) * torch.rand(n, robot.n_joints, generator=g, dtype=F64)


def learn_exact(robot: Any, outputs: str, seed: int = 0) -> KBMapLayer:
    """A float64 ``KBMapLayer`` of ``robot`` (``"pose"`` or ``"position"``) fitted exactly to
    ``1.5 x`` its control points of noise-free uniform samples."""
    theta = uniform(robot, int(1.5 * 3**robot.n_joints), seed)
    model = KBMapLayer.from_robot(robot, outputs, dtype=F64)
    target = robot.pose_features(theta) if outputs == "pose" else robot.position(theta)
    model.fit_exact(theta, target)
    return model


def fast_and_general(model: Any, arm: Any, **kw: Any) -> tuple[Any, Any]:
    """The same solver twice: as configured (the lean small-problem loop where it applies) and
    the general loop on the model itself (the reference: no small path, no twin)."""
    fast = DampedLeastSquaresIK(model, joint_limits=arm, **kw)
    general = DampedLeastSquaresIK(
        model, joint_limits=arm, batching=Batching(small_rows=0), surrogate="none", **kw
    )
    return fast, general
