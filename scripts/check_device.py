#!/usr/bin/env python
"""Device check: the library on every available device, compared with CPU float64.

Usage: python scripts/check_device.py [--device cpu cuda ...] [--quick]
       python scripts/check_device.py --device meta      (shapes and dtypes only)

For each device (default: ``cpu``, plus ``cuda`` when ``torch.cuda.is_available()``) and
dtype (float32, float64) it builds the same models there and runs, on the same inputs:

* ``KBMapLayer.fit_exact`` (a 12-output pose model of the shipped ``paper_6r`` arm, fitted on
  the device's module: the solve runs in CPU float64 and is copied back);
* forward, ``jacobian`` and ``pose`` of that layer, and ``TensorTrainKBMap.from_robot``'s
  forward;
* ``DampedLeastSquaresIK`` on the layer (positions of held-out configurations as targets),
  the solutions checked on the CPU float64 reference model;
* ``nlms_update`` and ``RecursiveLeastSquares.update`` on a copy of the fitted layer;

and prints, per check, the largest deviation from the same computation in CPU float64, the
tolerance for the dtype and PASS/FAIL (exit status 1 if any check fails). Outputs must also be
on the device and in the module's dtype. ``--device meta`` builds every module on PyTorch's
``meta`` device (no memory, no values) and checks only the shapes and dtypes of forward,
Jacobian, pose and the robot's FK; fitting, IK and online learning need values and are
reported as skipped.
"""

from __future__ import annotations

import argparse
import copy
import math
import sys
import warnings
from collections.abc import Callable
from dataclasses import dataclass

import torch
from torch import Tensor

from kbmap_torch import KBMapLayer
from kbmap_torch.ik import DampedLeastSquaresIK
from kbmap_torch.online import RecursiveLeastSquares, nlms_update
from kbmap_torch.robots import Robot, load
from kbmap_torch.sampling import seeded_generator, uniform_in_limits
from kbmap_torch.tensor_train import TensorTrainKBMap

F64 = torch.float64
CPU = torch.device("cpu")
# Largest deviation from CPU float64 accepted per dtype, relative to the quantity's scale
# (metres for a 0.2 m-link arm): float32 evaluation of a fitted net carries ~1e-6 round-off.
TOLERANCE = {torch.float64: 1e-9, torch.float32: 1e-4}


@dataclass(frozen=True)
class Row:
    device: str
    dtype: str
    check: str
    deviation: float
    tolerance: float
    note: str = ""

    @property
    def ok(self) -> bool:
        return self.deviation <= self.tolerance

    def __str__(self) -> str:
        dev = "-" if math.isnan(self.deviation) else f"{self.deviation:.3g}"
        status = "PASS" if self.ok or self.note == "skipped" else "FAIL"
        if self.note == "skipped":
            status = "SKIP"
        return (
            f"{self.device:>6} {self.dtype:>8} {self.check:<44} {dev:>10} "
            f"{self.tolerance:>9.1g} {status}" + (f"  {self.note}" if self.note else "")
        )


def _dev(a: Tensor, ref: Tensor) -> float:
    return float((a.detach().to(CPU, F64) - ref.detach().to(CPU, F64)).abs().max())


def _placed(x: Tensor, device: torch.device, dtype: torch.dtype, what: str) -> None:
    if x.device.type != device.type or x.dtype != dtype:
        raise AssertionError(f"{what}: on {x.device} in {x.dtype}, expected {device} / {dtype}")


def _data(robot: Robot, n: int, seed: int) -> tuple[Tensor, Tensor]:
    theta = uniform_in_limits(robot, n, 0.5, seeded_generator(seed))
    return theta, robot.pose_features(theta)


def _fitted(robot: Robot, theta: Tensor, target: Tensor, **kw: object) -> KBMapLayer:
    layer = KBMapLayer.from_robot(robot, outputs="pose", **kw)  # type: ignore[arg-type]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the report, not the warning, is what is compared
        layer.fit_exact(theta, target)
    return layer


def check_values(device: torch.device, dtype: torch.dtype, quick: bool) -> list[Row]:
    """Every check on ``device`` in ``dtype`` against the same computation in CPU float64."""
    robot = load("paper_6r")
    n_fit, n_eval = (900, 64) if quick else (3000, 512)
    theta, target = _data(robot, n_fit, 0)
    ref = _fitted(robot, theta, target, dtype=F64)
    layer = _fitted(robot, theta.to(device), target.to(device), dtype=dtype, device=device)
    tol = TOLERANCE[dtype]
    rows: list[Row] = []
    name, dt = device.type, str(dtype).replace("torch.", "")

    def row(check: str, fn: Callable[[], float], scale: float = 1.0) -> None:
        try:
            rows.append(Row(name, dt, check, fn(), tol * scale))
        except Exception as exc:  # a device check reports every failure, then goes on
            msg = f"{type(exc).__name__}: {str(exc).splitlines()[0][:120]}"
            rows.append(Row(name, dt, check, math.inf, tol * scale, msg))

    _placed(layer.control_net, device, dtype, "fit_exact's control net")
    # The control net of a 6R pose model has entries up to ~1 m and a condition number of
    # ~1e6 on this region: compare it with that scale in mind.
    row("fit_exact: control net", lambda: _dev(layer.control_net, ref.control_net), 1e3)
    th, _ = _data(robot, n_eval, 1)
    th_d = th.to(device=device, dtype=dtype)

    def forward() -> float:
        out = layer(th_d)
        _placed(out, device, dtype, "forward")
        return _dev(out, ref(th))

    def jacobian() -> float:
        jac = layer.jacobian(th_d)
        _placed(jac, device, dtype, "jacobian")
        return _dev(jac, ref.jacobian(th))

    def pose() -> float:
        p = layer.pose(th_d)
        _placed(p, device, dtype, "pose")
        return _dev(p, ref.pose(th))

    def tensor_train() -> float:
        tt_ref = TensorTrainKBMap.from_robot(robot, "pose", dtype=F64)
        tt = TensorTrainKBMap.from_robot(robot, "pose", dtype=dtype, device=device)
        out = tt(th_d)
        _placed(out, device, dtype, "TensorTrainKBMap forward")
        return _dev(out, tt_ref(th))

    def robot_fk() -> float:
        r = robot.to(dtype=dtype, device=device)
        out = r.pose_features(th_d)
        _placed(out, device, dtype, "Robot.pose_features")
        return _dev(out, robot.pose_features(th))

    def ik() -> float:
        lower, upper = (x.to(device=device, dtype=dtype) for x in robot.limits)
        pos_tol = 1e-3 if quick else 1e-4
        solver = DampedLeastSquaresIK(
            layer, joint_limits=(lower, upper), num_restarts=8, pos_tol=pos_tol
        )
        goals = robot.position(th[:16])
        res = solver.solve(goals.to(device=device, dtype=dtype))
        _placed(res.q, device, dtype, "IK solution")
        if not bool(res.converged.all()):
            raise AssertionError(f"{int((~res.converged).sum())} of 16 targets did not converge")
        # The solutions reach the goals on the float64 reference model (to the tolerance plus
        # the dtype's round-off), whatever path the device's solver took.
        with torch.no_grad():
            miss = (ref(res.q.to(CPU, F64))[:, :3] - goals).norm(dim=-1).max()
        return max(0.0, float(miss) - pos_tol)

    def online_nlms() -> float:
        a, b = copy.deepcopy(layer), copy.deepcopy(ref)
        with torch.no_grad():
            a.control_net.copy_(b.control_net)  # same start, exactly representable in dtype
            b.control_net.copy_(a.control_net.to(F64))
        t2, p2 = _data(robot, 32, 2)
        nlms_update(a, t2.to(device), p2.to(device), mu0=0.5)
        nlms_update(b, t2, p2, mu0=0.5)
        _placed(a.control_net, device, dtype, "nlms_update's control net")
        return _dev(a.control_net, b.control_net)

    def online_rls() -> float:
        a, b = copy.deepcopy(layer), copy.deepcopy(ref)
        with torch.no_grad():
            b.control_net.copy_(a.control_net.to(F64))
        ra, rb = RecursiveLeastSquares(a), RecursiveLeastSquares(b)
        t2, p2 = _data(robot, 16 if quick else 64, 3)
        ra.update(t2.to(device), p2.to(device))
        ra.update(t2[0].to(device), p2[0].to(device))  # the single-sample path too
        rb.update(t2, p2)
        rb.update(t2[0], p2[0])
        _placed(a.control_net, device, dtype, "RLS's control net")
        return _dev(ra.control_net, rb.control_net)

    row("forward", forward)
    row("jacobian", jacobian, 10.0)
    row("pose (projected onto SO(3))", pose)
    row("TensorTrainKBMap.from_robot forward", tensor_train)
    row("Robot.to(device) pose features", robot_fk)
    row("DampedLeastSquaresIK: miss beyond pos_tol", ik)
    row("nlms_update: control net", online_nlms, 1e3)
    row("RecursiveLeastSquares: control net", online_rls, 1e6)
    return rows


def _meta_rows(robot: Robot, dtype: torch.dtype) -> list[Row]:
    meta = torch.device("meta")
    dt = str(dtype).replace("torch.", "")
    theta = torch.zeros(5, 6, dtype=dtype, device=meta)
    layer = KBMapLayer.from_robot(robot, outputs="pose", dtype=dtype, device=meta)
    tt = TensorTrainKBMap.from_robot(robot, "pose", dtype=dtype, device=meta)
    robot_meta = robot.to(dtype, meta)
    checks: list[tuple[str, Callable[[], Tensor], tuple[int, ...]]] = [
        ("forward", lambda: layer(theta), (5, 12)),
        ("jacobian", lambda: layer.jacobian(theta), (5, 12, 6)),
        ("pose", lambda: layer.pose(theta), (5, 4, 4)),
        ("TensorTrainKBMap forward", lambda: tt(theta), (5, 12)),
        ("Robot.to('meta').fk", lambda: robot_meta.fk(theta), (5, 4, 4)),
    ]
    rows = []
    for check, fn, shape in checks:
        try:
            out = fn()
            _placed(out, meta, dtype, check)
            if tuple(out.shape) != shape:
                raise AssertionError(f"shape {tuple(out.shape)}, expected {shape}")
            rows.append(Row("meta", dt, check + " (shape/dtype)", 0.0, 0.0))
        except Exception as exc:
            msg = f"{type(exc).__name__}: {str(exc).splitlines()[0][:120]}"
            rows.append(Row("meta", dt, check + " (shape/dtype)", math.inf, 0.0, msg))
    for check in ("fit_exact", "DampedLeastSquaresIK", "online updates"):
        rows.append(Row("meta", dt, check + " (needs values)", math.nan, 0.0, "skipped"))
    return rows


def check_meta() -> list[Row]:
    """Shapes and dtypes only, on the ``meta`` device (no memory, no values)."""
    robot = load("paper_6r")
    return [r for dtype in (torch.float32, F64) for r in _meta_rows(robot, dtype)]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--device", nargs="+", default=None, help="devices (default: cpu [cuda])")
    ap.add_argument("--quick", action="store_true", help="fewer samples (seconds)")
    args = ap.parse_args(argv)
    devices = args.device or (["cpu"] + (["cuda"] if torch.cuda.is_available() else []))
    print(f"torch {torch.__version__}; devices: {', '.join(devices)}")
    print(f"{'device':>6} {'dtype':>8} {'check':<44} {'deviation':>10} {'tolerance':>9} status")
    rows: list[Row] = []
    for name in devices:
        device = torch.device(name)
        if device.type == "meta":
            new = check_meta()
        else:
            new = [r for dt in (torch.float32, F64) for r in check_values(device, dt, args.quick)]
        for r in new:
            print(r)
        rows += new
    failed = [r for r in rows if not r.ok and r.note != "skipped"]
    print(
        f"{len(rows) - len(failed)} of {len(rows)} checks passed or skipped, {len(failed)} failed"
    )
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
