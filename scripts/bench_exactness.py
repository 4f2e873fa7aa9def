#!/usr/bin/env python
"""Exactness table: every shipped arm learned from samples, checked over the whole joint range.

Usage: python scripts/bench_exactness.py [--quick] [--json PATH]

For each shipped arm: a full-pose (12-output) dense KB-Map fitted by ``fit_exact`` (float64)
from 1.5x its control points drawn in the joint limits, and a ``TensorTrainKBMap`` fitted from
a few samples; both compared with the arm's pytorch-kinematics chain on samples over the whole
joint range (revolute joints over [-pi, pi], prismatic joints over their limits).
"""

from __future__ import annotations

import argparse
import json
import math
import time

import torch
from bench.timing import format_table

from kbmap_torch import KBMapLayer, TensorTrainKBMap
from kbmap_torch.robots import Robot, available, load


def whole_range(robot: Robot, n: int, gen: torch.Generator) -> torch.Tensor:
    """Revolute joints uniform on [-pi, pi], prismatic joints uniform in their limits."""
    lo = torch.tensor(
        [
            -math.pi if t != "prismatic" else float(robot.lower[k])
            for k, t in enumerate(robot.joint_types)
        ],
        dtype=torch.float64,
    )
    hi = torch.tensor(
        [
            math.pi if t != "prismatic" else float(robot.upper[k])
            for k, t in enumerate(robot.joint_types)
        ],
        dtype=torch.float64,
    )
    return lo + (hi - lo) * torch.rand(n, robot.n_joints, generator=gen, dtype=torch.float64)


def in_limits(robot: Robot, n: int, gen: torch.Generator) -> torch.Tensor:
    lo, hi = robot.lower, robot.upper
    return lo + (hi - lo) * torch.rand(n, robot.n_joints, generator=gen, dtype=torch.float64)


def errors(pred: torch.Tensor, truth: torch.Tensor) -> tuple[float, float]:
    """Max position error (m) and max rotation-entry error of 12-feature predictions."""
    return float((pred[:, :3] - truth[:, :3]).norm(dim=-1).max()), float(
        (pred[:, 3:] - truth[:, 3:]).abs().max()
    )


def dense_row(name: str, n_test: int) -> dict:
    robot = load(name)
    gen = torch.Generator().manual_seed(0)
    layer = KBMapLayer.from_robot(robot, outputs="pose", dtype=torch.float64)
    m = math.ceil(1.5 * layer.num_control_points)
    theta = in_limits(robot, m, gen)
    t0 = time.perf_counter()
    rep = layer.fit_exact(theta, robot.pose_features(theta))
    dt = time.perf_counter() - t0
    test = whole_range(robot, n_test, gen)
    with torch.no_grad():
        pos, rot = errors(layer(test), robot.pose_features(test))
    return {
        "arm": name,
        "joints": robot.joint_codes,
        "model": "dense KB-Map",
        "params": layer.num_control_points * 12,
        "samples": m,
        "fit_s": dt,
        "rank": rep.rank,
        "max_pos_m": pos,
        "max_rot": rot,
    }


def tt_row(name: str, n_samples: int, n_test: int) -> dict:
    robot = load(name)
    gen = torch.Generator().manual_seed(1)
    model = TensorTrainKBMap(
        robot.joint_types,
        3,
        prismatic_limits=[
            (float(robot.lower[k]), float(robot.upper[k]))
            for k, t in enumerate(robot.joint_types)
            if t == "prismatic"
        ]
        or None,
        dtype=torch.float64,
    )
    theta = in_limits(robot, n_samples, gen)
    t0 = time.perf_counter()
    rep = model.fit(theta, robot.position(theta), generator=torch.Generator().manual_seed(2))
    dt = time.perf_counter() - t0
    test = whole_range(robot, n_test, gen)
    with torch.no_grad():
        pos = float((model(test) - robot.position(test)).norm(dim=-1).max())
    return {
        "arm": name,
        "joints": robot.joint_codes,
        "model": "tensor train (position)",
        "params": model.num_parameters,
        "samples": n_samples,
        "fit_s": dt,
        "rank": f"restarts {rep.restarts_tried}",
        "max_pos_m": pos,
        "max_rot": float("nan"),
    }


def format_rows(rows: list[dict]) -> str:
    """The table this script prints (and the README quotes, via scripts/update_readme.py)."""
    return format_table(
        [
            "arm",
            "joints",
            "model",
            "parameters",
            "samples",
            "fit s",
            "rank / starts",
            "max position error (m)",
            "max rotation-entry error",
        ],  # fmt: skip
        [
            [
                r["arm"],
                r["joints"],
                r["model"],
                r["params"],
                r["samples"],
                r["fit_s"],
                r["rank"],
                f"{r['max_pos_m']:.2g}",
                "-" if r["max_rot"] is None or math.isnan(r["max_rot"]) else f"{r['max_rot']:.2g}",
            ]  # fmt: skip
            for r in rows
        ],
    )


def main(argv: list[str] | None = None) -> list[dict]:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument(
        "--quick", action="store_true", help="arms with <= 6 joints, fewer test samples"
    )
    ap.add_argument("--json", help="also write the rows as JSON here")
    args = ap.parse_args(argv)
    n_test = 1000 if args.quick else 5000
    names = [n for n in available() if not args.quick or load(n).n_joints <= 6]
    rows = [dense_row(n, n_test) for n in names]
    tt_arms = ["paper_6r"] if args.quick else ["paper_6r", "ur5", "stanford", "iiwa14", "panda"]
    rows += [tt_row(n, 120, n_test) for n in tt_arms]
    print(
        f"Learned from samples in the joint limits, checked on {n_test} samples over the whole joint range (float64):"
    )
    print(format_rows(rows))
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(rows, fh, indent=2)
    return rows


if __name__ == "__main__":
    main()
