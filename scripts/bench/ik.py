"""IK benchmark: :class:`DampedLeastSquaresIK` on a learned KB-Map vs pytorch-kinematics and the
Robotics Toolbox's C++ ``ik_LM``.

What ``scripts/bench_ik.py`` prints (and its test runs in ``quick`` mode). For each arm:

1. learn a 12-output KB-Map by :meth:`KBMapLayer.fit_exact` (float64) from ``1.5 · 3^d``
   samples uniform in the joint limits; the position model is its first three output columns
   (least squares is column-wise, so this is the 3-output fit from the same data);
2. draw random reachable targets: the TRUE chain's FK of uniform random ``q`` in the limits;
3. solve them, timed interleaved in the same process (medians over ``repeats`` rounds):

   * ours on the learned model (float32 and float64 copies, ``restarts`` restarts);
   * ``pk.PseudoInverseIK`` on the true chain (float32, its normal mode; the same restarts,
     tolerances and joint limits, ``early_stopping_any_converged=True``);
   * Robotics Toolbox ``ETS.ik_LM`` (C++ Levenberg-Marquardt, one call per target, 100 searches
     of 30 iterations, ``joint_limits=True``) on the SAME URDF file (their FK agrees with ours
     to the printed ``fk_agreement``), stopping at ``E = ½ eᵀe <= ½ (1 mm)²`` (so ``|e| <= 1 mm``
     in metres and radians together; position targets: the position mask ``[1, 1, 1, 0, 0, 0]``);
     skipped with a printed note when ``roboticstoolbox`` is not installed (``bench`` extra);

4. check every returned solution on the TRUE chain with the limits enforced: position/rotation
   error, success, limit violations.

An anchor (pk, ``ik_LM``) that raises (pytorch-kinematics' batched solve can meet a singular
matrix; a package may be missing) does not end the run: its targets count as failed, its row
carries the exception in ``error`` and the printed table says so beneath. Our own solver's
exceptions are not caught.

Two latency rows per arm and solver (pose targets, ``latency_targets`` of them, medians per
call over interleaved rounds): *cold* — one target per call, ``restarts`` restarts (float32);
*tracking* — a target path moving at most 1 cm and 2° per step, each call warm-started with the
previous solution (``q0`` for ours, ``q0`` for ``ik_LM``). Ours runs twice: the small-problem
loop it picks for such calls and the general loop (``Batching(small_rows=0)``), the reference
the small one is measured against in the same run; for both the aten operators per call
(median over the first calls, counted by ``torch.profiler``: a measure independent of the
machine's load) and the share of them inside the model's ``forward_and_jacobian``/``forward``.

Position-only targets: our solver gets ``(N, 3)`` targets; pk has no position-only mode, so
it runs with ``orientation_weight=0`` and ``rot_tolerance=1e9`` (so that its convergence test
and early stopping look at the position only).
"""

from __future__ import annotations

import contextlib
import copy
import functools
import math
import statistics
import time
import warnings
from collections.abc import Callable, Iterator, Sequence
from dataclasses import asdict, dataclass
from typing import Any

import torch
from torch import Tensor

from kbmap_torch import KBMapLayer
from kbmap_torch.ik import Batching, DampedLeastSquaresIK, geodesic_angle
from kbmap_torch.robots import load

__all__ = [
    "BenchRow",
    "LatencyRow",
    "format_latency_rows",
    "format_rows",
    "learn_models",
    "rows_as_dicts",
    "run_benchmark",
    "run_latency",
    "tracking_path",
]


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
    error: str | None = None  # an anchor that raised: the exception (its targets count as failed)


@contextlib.contextmanager
def _seeded_global_rng(seed: int) -> Iterator[None]:
    """Seed torch's and numpy's global RNGs (pk and ``ik_LM`` draw their starts from them) for
    the block, and restore both afterwards: an anchor's run is repeatable and leaves the
    caller's random state as it was."""
    import numpy as np

    np_state = np.random.get_state()
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        np.random.seed(seed)
        try:
            yield
        finally:
            np.random.set_state(np_state)


def _describe(exc: BaseException) -> str:
    return f"{type(exc).__name__}: {str(exc).splitlines()[0] if str(exc) else ''}".strip()


def _failed_row(
    name: str, kind: str, solver: str, dtype: torch.dtype, n: int, error: str
) -> BenchRow:
    """The row of an anchor that raised: every target failed, no timing."""
    nan = math.nan
    return BenchRow(
        robot=name, targets=kind, solver=solver, dtype=str(dtype).replace("torch.", ""),
        n_targets=n, success_reported=0.0, success_true=0.0, median_pos_err_mm=nan,
        max_pos_err_mm=nan, median_rot_err_mrad=nan, max_rot_err_mrad=nan, limit_violations=0,
        nan_solutions=n, time_s=nan, iterations=0, error=error,
    )  # fmt: skip


def _timed_rounds(
    fns: dict[Any, Callable[[], Any]],
    anchors: set[Any],
    repeats: int,
    log: Callable[[str], None] | None,
) -> tuple[dict[Any, list[float]], dict[Any, list[Any]], dict[Any, str]]:
    """Warm up, then ``repeats`` interleaved timed rounds (machine noise hits all alike).

    Returns ``(seconds per round, results per round, errors)``: an anchor (a key in
    ``anchors``) that raises is dropped from the rounds with its exception in ``errors``; ours
    re-raise."""
    times: dict[Any, list[float]] = {k: [] for k in fns}
    outs: dict[Any, list[Any]] = {k: [] for k in fns}
    errors: dict[Any, str] = {}

    def call(k: Any, fn: Callable[[], Any]) -> Any:
        try:
            return fn()
        except Exception as exc:
            if k not in anchors:
                raise
            errors[k] = _describe(exc)
            if log:
                log(f"anchor {k} raised {errors[k]}: its targets count as failed")
            return None

    with torch.no_grad():
        for k, fn in fns.items():  # warm-up
            call(k, fn)
        for _ in range(repeats):
            for k, fn in fns.items():
                if k in errors:
                    continue
                t1 = time.perf_counter()
                out = call(k, fn)
                if k not in errors:
                    times[k].append(time.perf_counter() - t1)
                    outs[k].append(out)
    return times, outs, errors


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
    with_rtb: bool = True,
    log: Callable[[str], None] | None = None,
) -> list[BenchRow]:
    """Run the benchmark described in the module docstring; returns one row per solver.

    ``with_rtb``: add ``ik_LM`` rows when ``roboticstoolbox`` is installed (else a note goes to
    ``log``)."""
    rtb_ok = with_rtb and _rtb_available(log)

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
        ets = rtb_chain(name, robot, log) if rtb_ok else None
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
            if ets is not None:
                fns["rtb"] = functools.partial(
                    _rtb_solve_all, ets, target, kind, pos_tol=pos_tol, seed=seed
                )
            times, outs, errors = _timed_rounds(fns, {"pk", "rtb"}, repeats, log)
            last = {k: v[-1] for k, v in outs.items() if v}
            for dt in dtypes:
                res = last[f"ours-{dt}"]
                rows.append(
                    _row(robot, name, kind, "kbmap DLS (learned)", dt, res.q, res.converged,
                         target, times[f"ours-{dt}"], res.iterations, pos_tol, rot_tol)
                )  # fmt: skip
            if with_pk:
                pk_name = "pk PseudoInverseIK (true)"
                if "pk" in errors:
                    rows.append(_failed_row(name, kind, pk_name, torch.float32, n_targets,
                                            errors["pk"]))  # fmt: skip
                else:
                    q_pk, conv_pk = _pk_best(last["pk"], kind)
                    rows.append(
                        _row(robot, name, kind, pk_name, torch.float32, q_pk, conv_pk, target,
                             times["pk"], last["pk"].iterations, pos_tol, rot_tol)
                    )  # fmt: skip
            if ets is not None:
                rtb_name = "rtb ik_LM (true, C++)"
                if "rtb" in errors:
                    rows.append(_failed_row(name, kind, rtb_name, torch.float64, n_targets,
                                            errors["rtb"]))  # fmt: skip
                else:
                    q_rtb, conv_rtb, it_rtb = last["rtb"]
                    rows.append(
                        _row(robot, name, kind, rtb_name, torch.float64, q_rtb, conv_rtb,
                             target, times["rtb"], it_rtb, pos_tol, rot_tol)
                    )  # fmt: skip
            if log:
                log(f"{name} {kind}: done")
    return rows


# ---------------------------------------------------------------------------------------------
# Robotics Toolbox anchor
def _rtb_available(log: Callable[[str], None] | None) -> bool:
    try:
        import roboticstoolbox  # noqa: F401
    except ImportError:
        if log:
            log(
                "roboticstoolbox not installed (pip install kbmap_torch[bench]): ik_LM rows skipped"
            )
        return False
    return True


def rtb_chain(name: str, robot: Any, log: Callable[[str], None] | None = None) -> Any:
    """The Robotics Toolbox ``ETS`` of the shipped URDF ``name`` (the same file our robot comes
    from), root to ``robot.end_link``; logs the FK agreement with ``robot.fk``."""
    from importlib import resources

    import numpy as np
    import roboticstoolbox as rtb

    path = resources.files("kbmap_torch.robots") / "data" / f"{name}.urdf"
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        with resources.as_file(path) as p:
            ets = rtb.Robot.URDF(str(p)).ets(end=robot.end_link)
    q = robot.lower + (robot.upper - robot.lower) * torch.rand(
        20, robot.n_joints, generator=torch.Generator().manual_seed(7), dtype=torch.float64
    )
    ours = robot.fk(q.to(robot.dtype)).double().numpy()
    agree = max(
        float(np.abs(ets.fkine(qi.numpy()).A - t).max()) for qi, t in zip(q, ours, strict=True)
    )
    if log:
        log(f"{name}: Robotics Toolbox FK agrees with ours to {agree:.1e} (max |ΔT| over 20 q)")
    if not agree < 1e-9:
        raise RuntimeError(f"{name}: Robotics Toolbox FK disagrees with ours by {agree:.3g}")
    return ets


def _rtb_solve(ets: Any, t: Any, kind: str, pos_tol: float, q0: Any = None) -> Any:
    mask = [1.0, 1.0, 1.0, 0.0, 0.0, 0.0] if kind == "position" else None
    # E = ½ eᵀ e <= ½ tol²: |e| <= tol (metres and radians together)
    return ets.ik_LM(
        t, q0=q0, ilimit=30, slimit=100, tol=0.5 * pos_tol**2, mask=mask, joint_limits=True
    )


def _rtb_solve_all(
    ets: Any, target: Tensor, kind: str, *, pos_tol: float, seed: int
) -> tuple[Tensor, Tensor, int]:
    """``ik_LM`` per target: ``(q (N, d), success (N,), max iterations)``."""
    import numpy as np

    tn = target.double().numpy()
    qs, ok, its = [], [], 0
    with _seeded_global_rng(seed):  # ik_LM draws its searches' starts from numpy's global RNG
        for t in tn:
            sol = _rtb_solve(ets, t, kind, pos_tol)
            qs.append(np.asarray(sol.q, dtype=np.float64))
            ok.append(bool(sol.success))
            its = max(its, int(sol.iterations))
    q = torch.from_numpy(np.stack(qs)) if qs else torch.zeros(0, target.shape[-1])
    return q, torch.tensor(ok, dtype=torch.bool), its


# ---------------------------------------------------------------------------------------------
# latency: one target per call, and warm-started tracking
@dataclass(frozen=True)
class LatencyRow:
    """Per-call latency of one solver on one arm. ``mode``: ``"cold"`` (one random pose target
    per call, all restarts) or ``"tracking"`` (a path moving ≤ 1 cm / 2° per step, warm-started
    with the previous solution). Success is re-checked on the TRUE chain."""

    robot: str
    mode: str
    solver: str
    dtype: str
    calls: int
    success_true: float
    limit_violations: int
    median_ms: float
    p90_ms: float
    ops_per_call: float | None = None
    model_op_share: float | None = None
    error: str | None = None  # an anchor that raised: the exception (its calls count as failed)


def tracking_path(
    robot: Any, steps: int, *, seed: int = 0, max_move: float = 0.01, max_turn_deg: float = 2.0
) -> tuple[Tensor, Tensor]:
    """``(q (steps, d), poses (steps, 4, 4))``: a smooth joint-space path (a random walk of
    waypoints, linearly interpolated, inside the limits with a 5 % margin) whose end effector
    moves at most ``max_move`` metres and ``max_turn_deg`` degrees between consecutive steps
    (checked on the true chain)."""
    gen = torch.Generator().manual_seed(seed)
    lo, hi = robot.lower.double(), robot.upper.double()
    span = hi - lo
    lo_m, hi_m = lo + 0.05 * span, hi - 0.05 * span
    way = lo_m + (hi_m - lo_m) * torch.rand(max(2, steps // 50 + 2), robot.n_joints,
                                            generator=gen, dtype=torch.float64)  # fmt: skip
    dense = []
    for a, b in zip(way[:-1], way[1:], strict=True):
        t = torch.linspace(0.0, 1.0, 400, dtype=torch.float64)[:-1, None]
        dense.append(a + t * (b - a))
    q_dense = torch.cat(dense)
    poses = robot.fk(q_dense.to(robot.dtype)).double()
    # walk the dense path, taking the farthest next sample within the step bounds
    keep = [0]
    cur = 0
    while len(keep) < steps and cur < len(q_dense) - 1:
        nxt = cur + 1
        while nxt + 1 < len(q_dense):
            dp = float((poses[nxt + 1, :3, 3] - poses[cur, :3, 3]).norm())
            dr = math.degrees(float(geodesic_angle(poses[nxt + 1, :3, :3], poses[cur, :3, :3])))
            if dp > max_move or dr > max_turn_deg:
                break
            nxt += 1
        keep.append(nxt)
        cur = nxt
    idx = torch.tensor(keep)
    return q_dense[idx], poses[idx]


def run_latency(
    robots: Sequence[str] = ("panda",),
    *,
    latency_targets: int = 100,
    tracking_steps: int = 200,
    restarts: int = 8,
    repeats: int = 3,
    pos_tol: float = 1e-3,
    rot_tol: float = 1e-2,
    samples: int | None = None,
    seed: int = 0,
    with_rtb: bool = True,
    log: Callable[[str], None] | None = None,
) -> list[LatencyRow]:
    """The cold and tracking latency rows of the module docstring (float32 model)."""
    import numpy as np

    rtb_ok = with_rtb and _rtb_available(log)
    rows: list[LatencyRow] = []
    for name in robots:
        robot = load(name)
        pose64, _ = learn_models(robot, samples=samples, seed=seed)
        model = copy.deepcopy(pose64).float()
        solver = DampedLeastSquaresIK(
            model, joint_limits=robot, num_restarts=restarts, pos_tol=pos_tol, rot_tol=rot_tol
        )
        general = DampedLeastSquaresIK(
            model, joint_limits=robot, num_restarts=restarts, pos_tol=pos_tol, rot_tol=rot_tol,
            batching=Batching(small_rows=0),
        )  # fmt: skip
        ets = rtb_chain(name, robot, log) if rtb_ok else None
        gen = torch.Generator().manual_seed(seed + 2)
        lo, hi = robot.lower.double(), robot.upper.double()
        q_rand = lo + (hi - lo) * torch.rand(latency_targets, robot.n_joints, generator=gen,
                                             dtype=torch.float64)  # fmt: skip
        cold_t = robot.fk(q_rand.to(robot.dtype)).double()
        q_path, path_t = tracking_path(robot, tracking_steps, seed=seed + 3)

        def ours(t: Tensor, q0: Tensor | None, solver: Any = solver) -> Tensor:
            return solver.solve(t.float(), q0).q  # type: ignore[no-any-return]

        def ours_general(t: Tensor, q0: Tensor | None, solver: Any = general) -> Tensor:
            return solver.solve(t.float(), q0).q  # type: ignore[no-any-return]

        def rtb(t: Tensor, q0: Tensor | None, ets: Any = ets) -> Tensor:
            q0n = q0.double().numpy() if q0 is not None else None
            sol = _rtb_solve(ets, t.double().numpy(), "pose", pos_tol, q0=q0n)
            return torch.from_numpy(np.asarray(sol.q, dtype=np.float64).copy())

        fns: dict[tuple[str, str], Callable[[], tuple[Tensor, list[float]]]] = {}
        ops: dict[tuple[str, str], tuple[float, float]] = {}
        counted: dict[str, Callable[[Tensor, Tensor | None], Tensor]] = {}
        for sname, one in (
            ("kbmap DLS (learned)", ours),
            ("kbmap DLS (learned, general loop)", ours_general),
            ("rtb ik_LM (true, C++)", rtb),
        ):
            if sname.startswith("rtb") and ets is None:
                continue
            fns[("cold", sname)] = functools.partial(_per_call, one, cold_t, None, seed)
            fns[("tracking", sname)] = functools.partial(_per_call, one, path_t, q_path[0], seed)
            if sname.startswith("kbmap"):
                counted[sname] = one
        anchors = {k for k in fns if k[1].startswith("rtb")}
        _, outs, errors = _timed_rounds(fns, anchors, repeats, log)
        with torch.no_grad():
            # Operator counts after the timed rounds: a torch.profiler session leaves the process
            # measurably slower for a while (a tracking step ~15 % slower right after one).
            for sname, solve_one in counted.items():
                ops[("cold", sname)] = _ops_per_call(solve_one, cold_t[:5], None)
                ops[("tracking", sname)] = _ops_per_call(solve_one, path_t[:6], q_path[0])
        for mode, sname in fns:
            if (mode, sname) in errors:
                rows.append(
                    LatencyRow(robot=name, mode=mode, solver=sname, dtype="float64",
                               calls=0, success_true=0.0, limit_violations=0, median_ms=math.nan,
                               p90_ms=math.nan, error=errors[(mode, sname)])
                )  # fmt: skip
                continue
            tg = cold_t if mode == "cold" else path_t
            rounds = outs[(mode, sname)]
            q = rounds[-1][0].double()
            ep, er = _true_errors(robot, torch.nan_to_num(q), tg)
            viol = int(((q < lo - 1e-6) | (q > hi + 1e-6)).any(-1).sum())
            ok = (ep <= pos_tol) & (er <= rot_tol) & ~torch.isnan(q).any(-1)
            ok &= ~((q < lo - 1e-6) | (q > hi + 1e-6)).any(-1)
            allt = sorted(t for _, ts in rounds for t in ts)
            rows.append(
                LatencyRow(
                    robot=name,
                    mode=mode,
                    solver=sname,
                    dtype="float32" if sname.startswith("kbmap") else "float64",
                    calls=int(q.shape[0]),
                    success_true=float(ok.double().mean()),
                    limit_violations=viol,
                    median_ms=1e3 * statistics.median(statistics.median(ts) for _, ts in rounds),
                    p90_ms=1e3 * allt[int(0.9 * (len(allt) - 1))],
                    ops_per_call=ops[(mode, sname)][0] if (mode, sname) in ops else None,
                    model_op_share=ops[(mode, sname)][1] if (mode, sname) in ops else None,
                )
            )
        if log:
            log(f"{name} latency: done")
    return rows


def _per_call(
    solve_one: Callable[[Tensor, Tensor | None], Tensor],
    targets: Tensor,
    q_start: Tensor | None,
    seed: int,
) -> tuple[Tensor, list[float]]:
    """One call per target, timed: cold (``q_start`` None) or warm-started with the previous
    solution (tracking). Returns ``(solutions (N, d), seconds per call)``."""
    q = q_start
    qs, ts = [], []
    with _seeded_global_rng(seed):  # ik_LM's search starts
        for t in targets:
            t0 = time.perf_counter()
            sol = solve_one(t, q)
            ts.append(time.perf_counter() - t0)
            qs.append(sol.double())
            if q_start is not None:
                q = sol
    return torch.stack(qs), ts


def _ops_per_call(
    solve_one: Callable[[Tensor, Tensor | None], Tensor],
    targets: Tensor,
    q_start: Tensor | None,
) -> tuple[float, float]:
    """``(median aten operators per call, median share of them inside the model)`` over the calls
    ``targets[1:]`` (the first call warms caches up), counted by ``torch.profiler``: top-level
    aten operators, and those below a ``forward_and_jacobian``/``forward`` of the model."""
    from torch.profiler import profile, record_function

    counts, shares = [], []
    q = q_start
    orig_fj, orig_fwd = KBMapLayer.forward_and_jacobian, KBMapLayer.forward

    def fj(self: Any, theta: Tensor) -> Any:
        with record_function("model"):
            return orig_fj(self, theta)

    def fwd(self: Any, theta: Tensor) -> Any:
        with record_function("model"):
            return orig_fwd(self, theta)

    try:
        KBMapLayer.forward_and_jacobian = fj  # type: ignore[method-assign]
        KBMapLayer.forward = fwd  # type: ignore[method-assign]
        for i, t in enumerate(targets):
            with profile() as prof:
                sol = solve_one(t, q)
            if q_start is not None:
                q = sol
            if i == 0:
                continue
            top = model = 0
            for e in prof.events():
                if not e.name.startswith("aten::"):
                    continue
                p = e.cpu_parent
                if p is None or not p.name.startswith("aten::"):
                    top += 1
                    model += int(p is not None and p.name == "model")
            counts.append(top)
            shares.append(model / max(top, 1))
    finally:
        KBMapLayer.forward_and_jacobian = orig_fj  # type: ignore[method-assign]
        KBMapLayer.forward = orig_fwd  # type: ignore[method-assign]
    return float(statistics.median(counts)), float(statistics.median(shares))


def _error_notes(rows: Sequence[BenchRow | LatencyRow]) -> list[str]:
    """One line per anchor row that raised (under the table)."""
    return [
        f"\n{r.solver} on {r.robot} ({getattr(r, 'targets', None) or getattr(r, 'mode', '')}) "
        f"raised {r.error}: its targets count as failed (no timing)."
        for r in rows
        if r.error
    ]


def format_latency_rows(rows: Sequence[LatencyRow]) -> str:
    """The latency table (GitHub markdown)."""
    headers = [
        "robot", "mode", "solver", "dtype", "calls", "success (true chain)", "limit viol.",
        "median per call [ms]", "p90 [ms]", "aten ops / call", "in the model",
    ]  # fmt: skip
    lines = ["| " + " | ".join(headers) + " |", "|" + "---|" * len(headers)]
    for r in rows:
        cells = [
            r.robot, r.mode, r.solver, r.dtype, str(r.calls), f"{100 * r.success_true:.1f}%",
            str(r.limit_violations), f"{r.median_ms:.3f}", f"{r.p90_ms:.3f}",
            "-" if r.ops_per_call is None else f"{r.ops_per_call:.0f}",
            "-" if r.model_op_share is None else f"{100 * r.model_op_share:.0f}%",
        ]  # fmt: skip
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines + _error_notes(rows))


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

    robot32 = load(name, dtype=torch.float32)
    limits = torch.stack([robot32.lower, robot32.upper], dim=1)
    kw: dict[str, Any] = {}
    if kind == "position":
        kw = {"orientation_weight": 0.0}
    with _seeded_global_rng(seed):  # pk draws its retry configurations (here) from it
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
        "iters", "pk time / ours", "ik_LM time / ours",
    ]  # fmt: skip
    pk_time = {(r.robot, r.targets): r.time_s for r in rows if r.solver.startswith("pk")}
    rtb_time = {(r.robot, r.targets): r.time_s for r in rows if r.solver.startswith("rtb")}
    lines = ["| " + " | ".join(headers) + " |", "|" + "---|" * len(headers)]
    for r in rows:
        ours = r.solver.startswith("kbmap")

        def ratio(table: dict[tuple[str, str], float], r: BenchRow = r, ours: bool = ours) -> str:
            t = table.get((r.robot, r.targets))
            return "-" if t is None or not math.isfinite(t) or not ours else f"{t / r.time_s:.2f}x"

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
            ratio(pk_time),
            ratio(rtb_time),
        ]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines + _error_notes(rows))


def rows_as_dicts(rows: Sequence[Any]) -> list[dict[str, Any]]:
    """The rows as plain dicts (for JSON)."""
    return [asdict(r) for r in rows]
