"""A synthetic calibration ground truth shared by the calibration tests: a perturbed copy of a
shipped URDF chain (joint-origin twists incl. joint offsets), evaluated by an independent
product of 4x4 matrices (tests/test_calibration.py checks pytorch-kinematics' FK of the nominal
chain against the same product), seen from a random measurement frame with a random tool."""

from __future__ import annotations

import torch

from kbmap_torch import so3
from kbmap_torch.calibration import make_rigid
from kbmap_torch.robots import load
from kbmap_torch.tensor_train import chain_geometry

F64 = torch.float64


def gen(seed: int = 0) -> torch.Generator:
    return torch.Generator().manual_seed(seed)


def random_rigid(g: torch.Generator, scale: float = 0.5) -> torch.Tensor:
    w = torch.randn(3, generator=g, dtype=F64)
    return make_rigid(so3.exp(w), scale * torch.randn(3, generator=g, dtype=F64))


class Truth:
    """A perturbed UR5 seen from a random frame: ``Y · Π O_k Δ_k Rot(a_k, θ_k) · T_end · X``."""

    def __init__(self, seed: int = 0, twist: float = 2e-3) -> None:
        self.robot = load("ur5")
        g = gen(seed)
        self.geom = chain_geometry(self.robot)
        d = self.geom.n_joints
        tw = twist * torch.randn(d, 6, generator=g, dtype=F64)
        tw[:, :3] += 5e-3 * self.geom.axes * torch.randn(d, 1, generator=g, dtype=F64)  # offsets
        self.origins = self.geom.origins @ make_rigid(so3.exp(tw[:, :3]), tw[:, 3:])
        self.y = random_rigid(g, 1.0)
        self.x = random_rigid(g, 0.1)
        self.points = 0.1 * torch.randn(3, 3, generator=g, dtype=F64)
        self.gen = g

    def fk(self, theta: torch.Tensor, origins: torch.Tensor | None = None) -> torch.Tensor:
        o = self.origins if origins is None else origins
        t = torch.eye(4, dtype=F64).expand(theta.shape[0], 4, 4)
        for k in range(self.geom.n_joints):
            a = self.geom.axes[k]
            rot = so3.exp(a * theta[:, k : k + 1])
            t = t @ o[k] @ make_rigid(rot, torch.zeros(theta.shape[0], 3, dtype=F64))
        return t @ self.geom.end

    def theta(self, n: int) -> torch.Tensor:
        lo, hi = self.robot.limits
        return lo + (hi - lo) * torch.rand(n, lo.numel(), generator=self.gen, dtype=F64)

    def measure(self, theta: torch.Tensor, form: str, noise: float) -> torch.Tensor:
        t = self.y @ self.fk(theta)
        if form == "pose":
            out = t @ self.x
            out[:, :3, 3] += noise * torch.randn(theta.shape[0], 3, generator=self.gen, dtype=F64)
            rot = so3.exp(noise * torch.randn(theta.shape[0], 3, generator=self.gen, dtype=F64))
            out[:, :3, :3] = out[:, :3, :3] @ rot
            return out
        pts = self.points[:1] if form == "point" else self.points
        out = torch.einsum("mij,nj->mni", t[:, :3, :3], pts) + t[:, None, :3, 3]
        out = out + noise * torch.randn(out.shape, generator=self.gen, dtype=F64)
        return out[:, 0] if form == "point" else out
