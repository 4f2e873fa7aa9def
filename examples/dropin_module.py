"""A KB-Map as a drop-in ``nn.Module``: trained by SGD inside a pipeline, gradients through IK.

``ReachPipeline`` maps goal positions to joint angles by solving IK on its own learnable
KB-Map (``DampedLeastSquaresIK.solve(..., differentiable=True)``: the solution is
differentiable with respect to the goals and to the KB-Map's control net, by the implicit
function theorem at the solution). It is trained in two stages, both with a torch optimiser:

A. the KB-Map alone, by SGD (Adam) on mini-batches of (joint angles, measured positions), like
   any other layer (a deliberately short run, so that it is still off by millimetres);
B. the whole pipeline, end to end: the robot executes the IK solutions, and the reach error
   ``||robot(q(goal)) - goal||²`` is back-propagated *through the IK solve* into the control
   net: the model is refined exactly where the task uses it.

    python examples/dropin_module.py [--quick]
"""

from __future__ import annotations

import argparse
import math

import torch
from torch import Tensor, nn

from kbmap_torch import KBMapLayer
from kbmap_torch.ik import DampedLeastSquaresIK, IKResult
from kbmap_torch.robots import Robot, dh_urdf, load_urdf
from kbmap_torch.sampling import uniform_in_limits


class ReachPipeline(nn.Module):
    """``goals (B, 3) -> IKResult`` (``q (B, d)``): IK on a learnable KB-Map, differentiable."""

    def __init__(self, robot: Robot) -> None:
        super().__init__()
        self.fk = KBMapLayer.from_robot(robot, outputs="position", dtype=torch.float64)
        self.register_buffer("lower", robot.lower.clone())
        self.register_buffer("upper", robot.upper.clone())

    def forward(self, goals: Tensor) -> IKResult:
        solver = DampedLeastSquaresIK(
            self.fk, joint_limits=(self.lower, self.upper), num_restarts=4, pos_tol=1e-6
        )
        return solver.solve(goals, differentiable=True)


def reach_arm() -> Robot:
    """The PUMA 560's first three joints, to its wrist centre (3 joints for 3-D goals).

    The PUMA's ``link3`` origin lies on joint 3's axis (joint 3 does not move it), so that chain
    has a rank-2 position Jacobian and a continuum of IK solutions. The wrist centre, ``d4 =
    0.4318`` m further along (DH row 4 as a fixed transform), moves with all three joints:
    its 3x3 position Jacobian is non-singular away from the arm's singular poses, so the IK
    solutions are isolated points and their derivatives are well defined. Standard DH rows of
    ``kbmap_torch.robots.load("puma560")``, with its first three joint limits.
    """
    deg = math.pi / 180
    urdf = dh_urdf(
        a=[0.0, 0.4318, 0.0203, 0.0],
        d=[0.0, 0.0, 0.15005, 0.4318],
        alpha=[math.pi / 2, 0.0, -math.pi / 2, math.pi / 2],
        joint_types="RRRF",
        name="puma560_wrist_centre",
        lower=[-160 * deg, -45 * deg, -225 * deg],
        upper=[160 * deg, 225 * deg, 45 * deg],
    )
    return load_urdf(urdf, end_link="tool0")


def reach_error_mm(robot: Robot, pipe: ReachPipeline, goals: Tensor) -> Tensor:
    with torch.no_grad():
        return (robot.position(pipe(goals).q) - goals).norm(dim=-1) * 1000


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="fewer optimisation steps")
    args = parser.parse_args(argv)
    torch.manual_seed(0)
    gen = torch.Generator().manual_seed(0)
    # The PUMA 560's first three joints to the wrist centre: 3 joints for 3-D goals, so IK
    # solutions are isolated points and their derivatives are well defined (see reach_arm).
    robot = reach_arm()
    pipe = ReachPipeline(robot)

    # ---- A. the KB-Map by SGD (Adam), mini-batches of robot measurements
    steps_a = 80 if args.quick else 150
    opt = torch.optim.Adam(pipe.fk.parameters(), lr=0.2)
    for _ in range(steps_a):
        theta = uniform_in_limits(robot, 64, 1.0, gen)
        loss = (pipe.fk(theta) - robot.position(theta)).pow(2).sum(-1).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
    theta_test = uniform_in_limits(robot, 500, 1.0, gen)
    with torch.no_grad():
        fk_mm = (pipe.fk(theta_test) - robot.position(theta_test)).norm(dim=-1) * 1000
    print(f"A. after {steps_a} Adam steps on the KB-Map: model error mean {fk_mm.mean():.2f} mm")

    # ---- B. end to end through the IK solve
    goals_test = robot.position(uniform_in_limits(robot, 100, 0.8, gen))
    before = reach_error_mm(robot, pipe, goals_test)
    steps_b = 10 if args.quick else 60
    opt = torch.optim.Adam(pipe.fk.parameters(), lr=1e-3)
    for _ in range(steps_b):
        goals = robot.position(uniform_in_limits(robot, 32, 0.8, gen))
        res = pipe(goals)  # differentiable IK on the KB-Map
        ok = res.converged  # a goal the model cannot reach has no IK solution to differentiate
        loss = (robot.position(res.q[ok]) - goals[ok]).pow(2).sum(-1).mean()  # the robot executes q
        opt.zero_grad()
        loss.backward()  # d loss / d control net, through the IK solution
        opt.step()
    after = reach_error_mm(robot, pipe, goals_test)
    print(
        f"B. reach error of IK on the model, executed on the robot: mean {before.mean():.2f} mm "
        f"-> {after.mean():.2f} mm after {steps_b} end-to-end steps"
    )
    assert pipe.fk.control_net.grad is not None and torch.isfinite(pipe.fk.control_net.grad).all()


if __name__ == "__main__":
    main()
