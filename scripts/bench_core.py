#!/usr/bin/env python
"""Core benchmark: KB-Map forward/Jacobian throughput beside pytorch-kinematics, and fit times.

Usage: python scripts/bench_core.py [--quick] [--robot iiwa14] [--threads 1] [--json PATH]

Every candidate is timed interleaved in this process on the same chain (medians over
repeats); the ratio column is throughput / pytorch-kinematics throughput. Anchors: pytorch-
kinematics (always) and pinocchio (``pip install pin``, the ``bench`` extra; float64 C++, one
call per sample in a Python loop, as a user would call it): a missing anchor is skipped with a
note. "KB-Map (dense block)" is the chunked block path (``kbmap_torch._backends.contract_blocks``) that a
full-rank net takes for large-batch Jacobians; "KB-Map" is the dispatched call, which takes the
low-rank path when the net is low rank at the dtype's rounding level (printed first).
"KB-Map pose (literal)" is the literal factorised contraction
(``kbmap_torch._backends.contract_reference``, the evaluation before the few-kernel and block paths),
timed in the same run as the before/after comparison.
"""

from __future__ import annotations

import argparse
import copy
import json
import math
import os
import time
import warnings
from typing import Any

import torch
from bench.timing import compare, format_table

from kbmap_torch import KBMapLayer, UnderdeterminedFitWarning
from kbmap_torch.robots import Robot, load

# Jacobian batches above this size take the block backend when the net is full rank
# (kbmap_torch._backends.select.SMALL_BATCH; tests/test_dense_paths.py pins the choice).
SMALL_BATCH = 512


def uniform_in_limits(robot: Robot, n: int, generator: torch.Generator) -> torch.Tensor:
    lo, hi = robot.lower, robot.upper
    return lo + (hi - lo) * torch.rand(n, robot.n_joints, generator=generator, dtype=lo.dtype)


def learned_models(robot_name: str) -> dict[str, KBMapLayer]:
    """Exact float64 position and pose models of the robot (fitted from 1.5x control points)."""
    robot = load(robot_name)
    models = {}
    for outputs in ("position", "pose"):
        layer = KBMapLayer.from_robot(robot, outputs=outputs, dtype=torch.float64)
        m = int(1.5 * layer.num_control_points)
        theta = uniform_in_limits(robot, m, generator=torch.Generator().manual_seed(0))
        target = robot.position(theta) if outputs == "position" else robot.pose_features(theta)
        layer.fit_exact(theta, target)
        models[outputs] = layer
    return models


def pinocchio_anchor(robot_name: str) -> tuple[object, object, int] | None:
    """``(model, data, frame id)`` of the shipped URDF in pinocchio, or None (not installed)."""
    try:
        import pinocchio as pin  # type: ignore[import-not-found]
    except ImportError:
        return None
    from importlib import resources

    from kbmap_torch.robots import CATALOG

    xml = (resources.files("kbmap_torch.robots") / "data" / f"{robot_name}.urdf").read_text()
    model = pin.buildModelFromXML(xml)
    return model, model.createData(), model.getFrameId(CATALOG[robot_name].end_link)


def pinocchio_fns(anchor: tuple, theta: torch.Tensor) -> dict:
    """FK (end-frame placement) and the 6 x d frame Jacobian, one pinocchio call per sample."""
    import pinocchio as pin

    model, data, fid = anchor
    qs = list(theta.double().numpy())
    frame = pin.LOCAL_WORLD_ALIGNED

    def fk() -> None:
        for q in qs:
            pin.framesForwardKinematics(model, data, q)
            _ = data.oMf[fid].homogeneous  # the 4 x 4 pose, as a user would read it

    def jac() -> None:
        for q in qs:
            pin.framesForwardKinematics(model, data, q)
            pin.computeFrameJacobian(model, data, q, fid, frame)

    return {"pin_fk": fk, "pin_jac": jac}


def pinocchio_agreement(anchor: tuple, robot: Robot) -> float:
    """Max |pinocchio FK - robot FK| over random joint vectors (the anchors model the same arm)."""
    import pinocchio as pin

    model, data, fid = anchor
    theta = uniform_in_limits(robot, 20, torch.Generator().manual_seed(1))
    ref = robot.fk(theta)
    err = 0.0
    for q, t in zip(theta.numpy(), ref, strict=True):
        pin.framesForwardKinematics(model, data, q)
        err = max(err, float(abs(data.oMf[fid].homogeneous - t.numpy()).max()))
    return err


def throughput_rows(robot_name: str, batches: list[int], repeats: int, tt: bool) -> list[dict]:
    robot = load(robot_name)
    models = learned_models(robot_name)
    anchor = pinocchio_anchor(robot_name)
    if anchor is None:
        print("note: pinocchio not installed (pip install pin): its rows are skipped")
    else:
        print(f"pinocchio FK agrees with the chain to {pinocchio_agreement(anchor, robot):.1e}")
    ttm = None
    if tt:
        try:
            from kbmap_torch.tensor_train import TensorTrainKBMap

            ttm = {
                o: TensorTrainKBMap.from_robot(robot, outputs=o, dtype=torch.float64)
                for o in ("position", "pose")
            }
        except ImportError:  # pragma: no cover - the TT module is optional here
            ttm = None
    for dtype in (torch.float32, torch.float64):
        for outputs, layer in models.items():
            with torch.no_grad():
                factors = copy.deepcopy(layer).to(dtype)._lowrank_factors()
            rank = "none (dense paths)" if factors is None else f"rank {factors[0].shape[0]}"
            print(f"{outputs} model, {str(dtype).replace('torch.', '')}: low-rank split: {rank}")
    rows = []
    for dtype in (torch.float32, torch.float64):
        chain = robot.chain.to(dtype=dtype)
        for b in batches:
            theta = uniform_in_limits(robot, b, generator=torch.Generator().manual_seed(b)).to(
                dtype
            )
            fns: dict[str, Any] = {
                "pk_fk": lambda c=chain, x=theta: c.forward_kinematics(x).get_matrix(),
                "pk_jac": lambda c=chain, x=theta: c.jacobian(x),
            }
            if anchor is not None:
                fns.update(pinocchio_fns(anchor, theta))
            for outputs, layer in models.items():
                lay = layer.to(dtype)
                fns[f"kb_{outputs}_fk"] = lambda lay=lay, x=theta: lay(x)
                fns[f"kb_{outputs}_jac"] = lambda lay=lay, x=theta: lay.forward_and_jacobian(x)
                if outputs == "pose":
                    fns["lit_pose_fk"] = lambda lay=lay, x=theta: lay._contract(x, False, "literal")
                    fns["lit_pose_jac"] = lambda lay=lay, x=theta: lay._contract(x, True, "literal")
                    consts = lay._eval_constants(dtype, torch.device("cpu"))
                    if b > SMALL_BATCH and consts.blocks is not None:
                        # the dense path a full-rank net takes (this net may go low-rank)
                        fns["blk_pose_jac"] = lambda lay=lay, x=theta: lay._contract(
                            x, True, "block"
                        )
                if ttm is not None:
                    t = ttm[outputs].to(dtype)
                    fns[f"tt_{outputs}_fk"] = lambda t=t, x=theta: t(x)
                    fns[f"tt_{outputs}_jac"] = lambda t=t, x=theta: t.forward_and_jacobian(x)
            res = compare(fns, repeats=repeats, min_time=0.02 if b < 1000 else 0.05)
            for outputs in models:
                for kind in ("fk", "jac"):
                    base = res[f"pk_{kind}"].rate(b)
                    pin = res.get(f"pin_{kind}")
                    for prefix, label in (
                        ("kb", "KB-Map"),
                        ("blk", "KB-Map (dense block)"),
                        ("lit", "KB-Map (literal)"),
                        ("tt", "TT-KB-Map"),
                    ):
                        key = f"{prefix}_{outputs}_{kind}"
                        if key not in res:
                            continue
                        rate = res[key].rate(b)
                        rows.append(
                            {
                                "model": f"{label} {outputs}",
                                "op": "forward" if kind == "fk" else "forward+jacobian",
                                "dtype": str(dtype).replace("torch.", ""),
                                "B": b,
                                "us_per_call": res[key].median * 1e6,
                                "ours_per_s": rate,
                                "pk_per_s": base,
                                "ratio": rate / base,
                                "pin_per_s": pin.rate(b) if pin is not None else None,
                            }
                        )
        robot.chain.to(dtype=torch.float64)
    return rows


def fit_rows(dofs: list[int]) -> list[dict]:
    rows = []
    gen = torch.Generator().manual_seed(0)
    for d in dofs:
        for out in (3, 12):
            layer = KBMapLayer("R" * d, out, dtype=torch.float64)
            m = int(1.5 * layer.num_control_points)
            theta = (torch.rand(m, d, generator=gen, dtype=torch.float64) * 2 - 1) * math.pi
            target = torch.randn(m, out, generator=gen, dtype=torch.float64)
            for ridge in (0.0, "auto"):
                with warnings.catch_warnings():
                    warnings.simplefilter("ignore", UnderdeterminedFitWarning)
                    t0 = time.perf_counter()
                    layer.fit_exact(theta, target, ridge=ridge)
                    dt = time.perf_counter() - t0
                rows.append(
                    {
                        "d": d,
                        "outputs": out,
                        "samples": m,
                        "control_points": layer.num_control_points,
                        "ridge": str(ridge),
                        "seconds": dt,
                    }
                )
    return rows


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--quick", action="store_true", help="small sizes, a few seconds")
    ap.add_argument("--robot", default="iiwa14", help="a shipped 7-DoF arm (default iiwa14)")
    ap.add_argument("--no-tt", action="store_true", help="skip tensor-train rows")
    ap.add_argument("--json", help="also write the results as JSON here")
    ap.add_argument(
        "--threads",
        type=int,
        default=1,
        help="torch threads (default 1: small batches are "
        "dispatch-bound, and extra OpenMP threads on shared cores only add noise)",
    )
    args = ap.parse_args(argv)
    old_threads = torch.get_num_threads()
    torch.set_num_threads(args.threads)
    try:
        # anything that draws from the global RNG is repeatable, and the caller's state is kept
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(0)
            return _run(args)
    finally:
        torch.set_num_threads(old_threads)


def _run(args: argparse.Namespace) -> dict:
    batches = [1, 100] if args.quick else [1, 10, 100, 10_000]
    repeats = 3 if args.quick else 9
    print(f"torch {torch.__version__}, threads {torch.get_num_threads()}, robot {args.robot}")
    if hasattr(os, "getloadavg"):  # shared machines: the load explains slow absolute figures
        print("load average (1/5/15 min): " + ", ".join(f"{x:.1f}" for x in os.getloadavg()))
    thr = throughput_rows(args.robot, batches, repeats, tt=not args.no_tt)
    print(
        "\nThroughput (samples/s, medians; ratio = ours / pytorch-kinematics on the same chain; "
        "pinocchio: float64, one call per sample):"
    )
    print(
        format_table(
            [
                "model",
                "op",
                "dtype",
                "B",
                "µs / call",
                "ours /s",
                "pytorch-kinematics /s",
                "ratio",
                "pinocchio /s",
            ],
            [
                [
                    r["model"],
                    r["op"],
                    r["dtype"],
                    r["B"],
                    r["us_per_call"],
                    r["ours_per_s"],
                    r["pk_per_s"],
                    r["ratio"],
                    "-" if r["pin_per_s"] is None else r["pin_per_s"],
                ]
                for r in thr
            ],
        )
    )
    fits = fit_rows([4] if args.quick else [6, 7])
    print("\nfit_exact (float64, m = 1.5 x control points, one run each):")
    print(
        format_table(
            ["d", "outputs", "samples", "control points", "ridge", "seconds"],
            [
                [r["d"], r["outputs"], r["samples"], r["control_points"], r["ridge"], r["seconds"]]
                for r in fits
            ],
        )
    )
    result = {"throughput": thr, "fit": fits, "torch": torch.__version__}
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(result, fh, indent=2)
    return result


if __name__ == "__main__":
    main()
