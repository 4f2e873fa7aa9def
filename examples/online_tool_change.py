"""Tool change: re-learn a KB-Map online after the robot picks up a longer tool.

The paper's experiment (Sec. IV-B): the 6R arm's last link grows from 200 to 400 mm. Three ways
to follow the change, from the cheapest to the most general:

1. structured: a full-pose model knows the end frame's rotation, so a tool point is 3 numbers
   (``fit_tool_offset``) and the new model is exact control-net algebra (``with_tool_offset``);
2. recursive least squares (``RecursiveLeastSquares``): exact online regression, prior = the
   old model, one sample at a time;
3. normalised LMS (``nlms_update``, paper III-B): the paper's gradient rule.

    python examples/online_tool_change.py [--quick]
"""

from __future__ import annotations

import argparse
import math
from importlib import resources

import torch

from kbmap_torch import KBMapLayer
from kbmap_torch.calibration import fit_tool_offset, with_tool_offset
from kbmap_torch.online import RecursiveLeastSquares, nlms_update
from kbmap_torch.robots import load, load_urdf
from kbmap_torch.sampling import lengthen_last_link, theta_in


def errors_mm(
    model: KBMapLayer, theta: torch.Tensor, positions: torch.Tensor
) -> tuple[float, float]:
    """(mean, max) position error in mm."""
    with torch.no_grad():
        e = (model(theta)[:, :3] - positions).norm(dim=-1) * 1000
    return float(e.mean()), float(e.max())


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="the first 4 joints, fewer samples")
    args = parser.parse_args(argv)
    gen = torch.Generator().manual_seed(0)
    robot = load("paper_6r")  # a_i = 200 mm, alpha_i = 90 deg (paper Sec. IV-B)
    if args.quick:  # the same arm cut after its 4th joint (81 instead of 729 control points)
        urdf = resources.files("kbmap_torch.robots") / "data" / "paper_6r.urdf"
        robot = load_urdf(urdf.read_bytes(), end_link="link4")
    delta = math.radians(90)
    d = robot.n_joints

    # The original arm: full-pose model (12 outputs) and position model, learned exactly.
    pose_model = KBMapLayer.from_robot(robot, "pose", dtype=torch.float64)
    theta = theta_in(delta, math.ceil(1.5 * pose_model.num_control_points), d, gen)
    pose_model.fit_exact(theta, robot.pose_features(theta))
    pos_model = KBMapLayer.from_robot(robot, "position", dtype=torch.float64)
    pos_model.fit_exact(theta, robot.position(theta))

    # The tool change: positions are now fk(theta) * T_tool (last link 200 -> 400 mm).
    tool = lengthen_last_link(0.2)

    def new_positions(th: torch.Tensor) -> torch.Tensor:
        return tool.fk(robot, th)[..., :3, 3]

    theta_test = theta_in(delta, 2000, d, gen)
    x_test = new_positions(theta_test)
    mean, worst = errors_mm(pos_model, theta_test, x_test)
    print(
        f"after the tool change the old model is off by {mean:.1f} mm (mean), {worst:.1f} mm (max)"
    )

    # 1. Structured: three observed tool positions determine the tool point t (3 numbers).
    th_obs = theta_in(delta, 3, d, gen)
    t = fit_tool_offset(pose_model, th_obs, new_positions(th_obs))
    tool_model = with_tool_offset(pose_model, t)
    print(
        f"1. fit_tool_offset from 3 samples: t = {[round(v, 6) for v in t.tolist()]} m, "
        f"max error {errors_mm(tool_model, theta_test, x_test)[1]:.2e} mm"
    )

    # 2./3. Online learning from a stream of samples of the new arm.
    n_stream = 150 if args.quick else 1000
    stream = theta_in(delta, n_stream, d, gen)
    x_stream = new_positions(stream)
    rls_model = KBMapLayer.from_robot(robot, "position", dtype=torch.float64)
    rls_model.load_state_dict(pos_model.state_dict())
    rls = RecursiveLeastSquares(rls_model, forgetting=1.0, prior_strength=1e-9)
    nlms_model = KBMapLayer.from_robot(robot, "position", dtype=torch.float64)
    nlms_model.load_state_dict(pos_model.state_dict())
    checkpoints = [c for c in (10, 50, 100, 150, 300, 729, 1000) if c <= n_stream]
    print(
        f"   samples   2. RLS mean / max mm   3. NLMS mean / max mm   ({pos_model.num_control_points} control points)"
    )
    done = 0
    for c in checkpoints:
        rls.update(stream[done:c], x_stream[done:c])
        nlms_update(nlms_model, stream[done:c], x_stream[done:c], mu0=1.0)
        done = c
        r, n = errors_mm(rls_model, theta_test, x_test), errors_mm(nlms_model, theta_test, x_test)
        print(f"   {c:>7d}   {r[0]:>9.3g} / {r[1]:<9.3g}   {n[0]:>9.3g} / {n[1]:<9.3g}")


if __name__ == "__main__":
    main()
