"""IK benchmark: :class:`DampedLeastSquaresIK` on a learned KB-Map vs pytorch-kinematics.

What ``scripts/bench_ik.py`` prints (and its test runs in ``quick`` mode). For each arm:

1. learn a 12-output KB-Map by :meth:`KBMapLayer.fit_exact` (float64) from ``1.5 · 3^d``
   samples uniform in the joint limits; the position model is its first three output columns
   (least squares is column-wise, so this is the 3-output fit from the same data);
2. draw random reachable targets: the TRUE chain's FK of uniform random ``q`` in the limits;
3. solve them with our solver on the learned model (float32 and float64 copies) and with
   ``pk.PseudoInverseIK`` on the true chain (float32, its normal mode; same number of
   restarts, tolerances and joint limits, ``early_stopping_any_converged=True``), timed
   interleaved in the same process (medians over ``repeats``);
4. check every returned solution on the TRUE chain: position/rotation error, success, limit
   violations.

Position-only targets: our solver gets ``(N, 3)`` targets; pk has no position-only mode, so
it runs with ``orientation_weight=0`` and ``rot_tolerance=1e9`` (so that its convergence test
and early stopping look at the position only).
"""

from __future__ import annotations

import copy
import functools
import math
import statistics
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass
from typing import Any

import torch
from torch import Tensor

from ..layer import KBMapLayer
from ._common import geodesic_angle
from ._dls import DampedLeastSquaresIK

__all__ = ["BenchRow", "format_rows", "learn_models", "rows_as_dicts", "run_benchmark"]


@dataclass(frozen=True)
class BenchRow:
    """One solver on one arm and target kind. Errors are on the TRUE chain, over the targets
    the solver reports as converged; ``success_true`` counts all targets."""

    robot: str
    targets: str  # "pose" | "position"
    solver: str
    dtype: str
    n_targets: int
    success_reported: float
    success_true: float
    median_pos_err_mm: float
    max_pos_err_mm: float
    median_rot_err_mrad: float
    max_rot_err_mrad: float
    limit_violations: int
    nan_solutions: int
    time_s: float
    iterations: int


def learn_models(
    robot: Any, *, samples: int | None = None, seed: int = 0
) -> tuple[KBMapLayer, KBMapLayer]:
    """``(pose model, position model)``, float64, fitted exactly from uniform samples."""
    gen = torch.Generator().manual_seed(seed)
    d = robot.n_joints
    m = int(samples if samples is not None else math.ceil(1.5 * 3**d))
    lo, hi = robot.lower.double(), robot.upper.double()
    theta = lo + (hi - lo) * torch.rand(m, d, generator=gen, dtype=torch.float64)
    pose_model = KBMapLayer.from_robot(robot, "pose", dtype=torch.float64)
    pose_model.fit_exact(theta, robot.pose_features(theta).double())
    pos_model = KBMapLayer.from_robot(robot, "position", dtype=torch.float64)
    with torch.no_grad():
        pos_model.control_net.copy_(pose_model.control_net[:, :3])
    return pose_model, pos_model


def _true_errors(robot: Any, q: Tensor, target: Tensor) -> tuple[Tensor, Tensor]:
    """Position (m) and rotation (rad) error of ``q (N, d)`` on the true chain."""
    t = robot.fk(q.to(robot.dtype))
    ep = torch.linalg.vector_norm(t[:, :3, 3] - target[:, :3, 3].to(t), dim=-1)
    er = geodesic_angle(t[:, :3, :3], target[:, :3, :3].to(t))
    return ep, er


def _row(
    robot: Any,
    name: str,
    kind: str,
    solver: str,
    dtype: torch.dtype,
    q: Tensor,
    reported: Tensor,
    target: Tensor,
    times: Sequence[float],
    iterations: int,
    pos_tol: float,
    rot_tol: float,
) -> BenchRow:
    nan = torch.isnan(q).any(-1)
    q_safe = torch.nan_to_num(q.double())
    ep, er = _true_errors(robot, q_safe, target)
    if kind == "position":
        er = torch.zeros_like(er)
    ok = (ep <= pos_tol) & (er <= rot_tol) & ~nan
    lo, hi = robot.lower.double(), robot.upper.double()
    viol = int((((q_safe < lo - 1e-6) | (q_safe > hi + 1e-6)) & ~nan[:, None]).any(-1).sum())
    sel = reported & ~nan

    def stat(x: Tensor, fn: Callable[[Tensor], Tensor]) -> float:
        return float(fn(x[sel])) if bool(sel.any()) else math.nan

    return BenchRow(
        robot=name,
        targets=kind,
        solver=solver,
        dtype=str(dtype).replace("torch.", ""),
        n_targets=int(q.shape[0]),
        success_reported=float(reported.double().mean()),
        success_true=float(ok.double().mean()),
        median_pos_err_mm=1e3 * stat(ep, torch.median),
        max_pos_err_mm=1e3 * stat(ep, torch.max),
        median_rot_err_mrad=1e3 * stat(er, torch.median),
        max_rot_err_mrad=1e3 * stat(er, torch.max),
        limit_violations=viol,
        nan_solutions=int(nan.sum()),
        time_s=statistics.median(times),
        iterations=int(iterations),
    )


def _pk_best(sol: Any, kind: str) -> tuple[Tensor, Tensor]:
    """pk's answer per target: the first converged retry, else the smallest error."""
    conv = sol.converged_pos if kind == "position" else sol.converged
    err = sol.err_pos if kind == "position" else sol.err_pos + sol.err_rot
    err = torch.nan_to_num(err, nan=math.inf)
    idx = torch.where(conv.any(1), conv.double().argmax(1), err.argmin(1))
    n = idx.shape[0]
    return sol.solutions[torch.arange(n), idx], conv.any(1)


def run_benchmark(
    robots: Sequence[str] = ("panda", "iiwa14"),
    *,
    n_targets: int = 1000,
    restarts: int = 8,
    repeats: int = 3,
    pos_tol: float = 1e-3,
    rot_tol: float = 1e-2,
    dtypes: Sequence[torch.dtype] = (torch.float32, torch.float64),
    samples: int | None = None,
    seed: int = 0,
    with_pk: bool = True,
    log: Callable[[str], None] | None = None,
) -> list[BenchRow]:
    """Run the benchmark described in the module docstring; returns one row per solver."""
    from ..robots import load

    rows: list[BenchRow] = []
    for name in robots:
        robot = load(name)
        t0 = time.perf_counter()
        pose64, pos64 = learn_models(robot, samples=samples, seed=seed)
        if log:
            log(f"{name}: learned 12-output KB-Map in {time.perf_counter() - t0:.1f} s")
        gen = torch.Generator().manual_seed(seed + 1)
        lo, hi = robot.lower, robot.upper
        q_true = lo + (hi - lo) * torch.rand(
            n_targets, robot.n_joints, generator=gen, dtype=lo.dtype
        )
        target = robot.fk(q_true)
        for kind in ("pose", "position"):
            tg = target if kind == "pose" else target[:, :3, 3]
            fns: dict[str, Callable[[], Any]] = {}
            for dt in dtypes:
                model = copy.deepcopy(pose64 if kind == "pose" else pos64).to(dt)
                solver = DampedLeastSquaresIK(
                    model,
                    joint_limits=robot,
                    num_restarts=restarts,
                    pos_tol=pos_tol,
                    rot_tol=rot_tol,
                )
                fns[f"ours-{dt}"] = functools.partial(solver.solve, tg.to(dt))
            if with_pk:
                fns["pk"] = _pk_solver(
                    name, kind, n_targets, restarts, pos_tol, rot_tol, target, seed
                )
            times: dict[str, list[float]] = {k: [] for k in fns}
            last: dict[str, Any] = {}
            with torch.no_grad():
                for fn in fns.values():  # warm-up
                    fn()
                for _ in range(repeats):  # interleaved: machine noise hits all alike
                    for k, fn in fns.items():
                        t1 = time.perf_counter()
                        last[k] = fn()
                        times[k].append(time.perf_counter() - t1)
            for dt in dtypes:
                res = last[f"ours-{dt}"]
                rows.append(
                    _row(robot, name, kind, "kbmap DLS (learned)", dt, res.q, res.converged,
                         target, times[f"ours-{dt}"], res.iterations, pos_tol, rot_tol)
                )  # fmt: skip
            if with_pk:
                q_pk, conv_pk = _pk_best(last["pk"], kind)
                rows.append(
                    _row(robot, name, kind, "pk PseudoInverseIK (true)", torch.float32, q_pk,
                         conv_pk, target, times["pk"], last["pk"].iterations, pos_tol, rot_tol)
                )  # fmt: skip
            if log:
                log(f"{name} {kind}: done")
    return rows


def _pk_solver(
    name: str,
    kind: str,
    n: int,
    restarts: int,
    pos_tol: float,
    rot_tol: float,
    target: Tensor,
    seed: int,
) -> Callable[[], Any]:
    import pytorch_kinematics as pk

    from ..robots import load

    robot32 = load(name, dtype=torch.float32)
    limits = torch.stack([robot32.lower, robot32.upper], dim=1)
    torch.manual_seed(seed)  # pk draws its retry configurations from the global RNG
    kw: dict[str, Any] = {}
    if kind == "position":
        kw = {"orientation_weight": 0.0}
    ik = pk.PseudoInverseIK(
        robot32.chain,
        pos_tolerance=pos_tol,
        rot_tolerance=1e9 if kind == "position" else rot_tol,
        num_retries=restarts,
        joint_limits=limits,
        early_stopping_any_converged=True,
        **kw,
    )
    goal = pk.Transform3d(matrix=target.to(torch.float32))
    return lambda: ik.solve(goal)


def format_rows(rows: Sequence[BenchRow]) -> str:
    """The table ``scripts/bench_ik.py`` prints (GitHub markdown)."""
    headers = [
        "robot", "targets", "solver", "dtype", "success (reported)", "success (true chain)",
        "pos err med/max [mm]", "rot err med/max [mrad]", "limit viol.", "NaN", "time [s]",
        "iters", "pk time / ours",
    ]  # fmt: skip
    pk_time = {(r.robot, r.targets): r.time_s for r in rows if r.solver.startswith("pk")}
    lines = ["| " + " | ".join(headers) + " |", "|" + "---|" * len(headers)]
    for r in rows:
        ratio = pk_time.get((r.robot, r.targets))
        cells = [
            r.robot,
            r.targets,
            r.solver,
            r.dtype,
            f"{100 * r.success_reported:.1f}%",
            f"{100 * r.success_true:.1f}%",
            f"{r.median_pos_err_mm:.3g} / {r.max_pos_err_mm:.3g}",
            "-"
            if r.targets == "position"
            else f"{r.median_rot_err_mrad:.3g} / {r.max_rot_err_mrad:.3g}",
            str(r.limit_violations),
            str(r.nan_solutions),
            f"{r.time_s:.3f}",
            str(r.iterations),
            "-" if ratio is None or r.solver.startswith("pk") else f"{ratio / r.time_s:.2f}x",
        ]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def rows_as_dicts(rows: Sequence[BenchRow]) -> list[dict[str, Any]]:
    """The rows as plain dicts (for JSON)."""
    return [asdict(r) for r in rows]
