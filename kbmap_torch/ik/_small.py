r"""The small-problem (latency / tracking) route of :class:`~kbmap_torch.ik.DampedLeastSquaresIK`.

A problem of a few rows (one target with its restarts, a warm-started tracking step), where
every operator costs its fixed dispatch overhead whatever the batch size. The iteration is
:mod:`._lm`'s; what this route changes is the schedule: all restarts of a target start
together (:class:`~._lm.Groups`: one iteration count for every row, no reloads, no restart
table, no per-iteration scatter into the result) and the host looks at the batch every
iteration (on the CPU a sync is cheaper than an iteration it may save).

On a model offering :class:`~kbmap_torch.ik.NumpyKinematics` (a CPU ``KBMapLayer``; at most
``SMALL_NUMPY_BATCH`` rows) the whole solve runs in numpy (:func:`solve_numpy`, called by
``solve`` before any restart table is built): the restarts (:func:`~._numpy.restart_table`),
the iterations on :class:`~._numpy.NpProblem` (:class:`~._numpy.OneProblem` for a tracking
step's warm start), the exact errors and :func:`~._common.make_result`. Any other model runs
the same iterations on torch (:func:`run_torch`). Tested against the general loop
(``tests/test_small_paths.py``, ``tests/test_ik.py``); timings: ``scripts/bench_ik.py``
(latency rows).

A warm start ``q0`` runs alone first (one row per target); a target's other restarts are
launched only if its warm start gave up. A tracking step whose ``q0`` converges costs one row's
iterations, and the warm start is returned (a converged restart 0 wins).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import TYPE_CHECKING, Any

import numpy as np
import torch
from torch import Tensor

from .._small_eval import SMALL_NUMPY_BATCH
from ._common import IKResult, JointLimits, Task, make_result, pose_step_terms
from ._ldl import BATCH_LAST_ROWS
from ._lm import (
    NUMPY,
    ONE,
    TORCH,
    Groups,
    Lib,
    LMProblem,
    LMRules,
    LMState,
    Terms,
    TorchLDL,
    TorchLU,
    run,
)
from ._model import NumpyKinematics, evaluate, numpy_kinematics
from ._numpy import (
    NpProblem,
    OneProblem,
    _finish_warm,
    _memo,
    exact_outputs,
    np_errors,
    restart_table,
)

if TYPE_CHECKING:
    from ._options import SolverSettings

__all__ = [
    "TorchProblem",
    "kinematics_for",
    "new_state",
    "rules_of",
    "run_rows",
    "run_torch",
    "solve_numpy",
]


def kinematics_for(model: Any, rows: int) -> NumpyKinematics | None:
    """The model's numpy kinematics when the numpy route applies to ``rows`` rows."""
    if rows > SMALL_NUMPY_BATCH or torch.compiler.is_compiling():
        return None
    return numpy_kinematics(model)


def rules_of(solver: SolverSettings, eps: float) -> LMRules:
    """The solver's :class:`~._lm.LMRules` in a working precision of epsilon ``eps`` (kept
    on the solver while its options are the same objects: a latency call builds none)."""
    key = (solver.damping, solver.stopping, eps, solver.pos_tol, solver.rot_tol)
    hit = solver.__dict__.get("_lm_rules")
    if hit is None or any(a is not b and a != b for a, b in zip(hit[0], key, strict=True)):
        hit = solver.__dict__["_lm_rules"] = (key, LMRules.of(*key))
    return hit[1]  # type: ignore[no-any-return]


def new_state(lib: Lib, q: Any, y: Any, rot: Any, lam0: float) -> LMState:
    """Fresh rows ``q (m, d)`` (one row: ``(d,)``) of targets ``y``/``rot``: unevaluated."""
    if lib is ONE:
        return LMState(q, None, None, None, None, math.inf, lam0, 0, 0, True)
    m = q.shape[0]
    lam: Any
    stall: Any
    live: Any
    if lib is TORCH:
        lam = torch.full((m,), lam0, dtype=q.dtype, device=q.device)
        stall = torch.zeros(m, dtype=torch.long, device=q.device)
        live = torch.ones(m, dtype=torch.bool, device=q.device)
    else:
        lam, stall, live = np.full(m, lam0, dtype=q.dtype), np.zeros(m, np.int64), np.ones(m, bool)
    return LMState(q, None, None, None, None, math.inf, lam, stall, 0, live, y=y, rot=rot)


def run_rows(
    prob: LMProblem, rules: LMRules, q: Any, y: Any, rot: Any, per: int
) -> tuple[Any, Any, int, Any]:
    """LM on rows ``q (t·per, d)``: ``per`` restarts of each of ``t`` targets, target-major,
    with their targets' ``y``/``rot`` (one row of :data:`~._lm.ONE`: ``q (d,)``). Returns
    ``(q, converged per target (t,), passes, failures)``; a target stops when one of its rows
    converged, a row when it gives up."""
    lib = prob.lib
    st = new_state(lib, q, y, rot, rules.lam0)
    t_n = 1 if lib is ONE else q.shape[0] // per
    t_loc: Any = None
    if t_n > 1:
        t_loc = np.arange(t_n) if lib is NUMPY else torch.arange(t_n, device=q.device)
        t_loc = _repeat(t_loc, per)
    groups = Groups(lib, t_loc, t_n, q)
    st, loops = run(st, prob, rules, groups, rules.max_iterations + 1)
    if lib is ONE:
        return st, groups.hits, loops, st.fails
    return st.q, groups.hits, loops, st.fails


def _repeat(t: Tensor | np.ndarray, per: int) -> Tensor | np.ndarray:
    return np.repeat(t, per) if isinstance(t, np.ndarray) else t.repeat_interleave(per)


def _warm_then_rest(
    n: int, big_r: int, warm: bool, rows: Callable[[Any, int, int], tuple[Any, Any, int, Any]],
    put: Callable[[Any, int, Any], None], nonzero: Callable[[Any], Any],
) -> tuple[int, Any]:  # fmt: skip
    """The small route's schedule: the warm start alone first (``rows(None, 0, 1)``: restart 0
    of every target), then the other restarts of the targets whose warm start did not converge
    (``rows(todo, r0, R - r0)``); ``put(todo, r0, q)`` stores the results. Returns ``(passes,
    failures)``."""
    loops, failures, r0, todo = 0, 0, 0, None
    if warm:
        q, conv, loops, failures = rows(None, 0, 1)
        put(None, 0, q)
        r0 = 1
        if big_r == 1 or bool(conv.all()):
            return loops, failures
        todo = nonzero(~conv)
    q, _, it, fl = rows(todo, r0, big_r - r0)
    put(todo, r0, q)
    return loops + it, failures + fl


# ---------------------------------------------------------------------------------------------
# the torch route
class TorchProblem:
    """The :class:`~._lm.LMProblem` of a torch model: ``forward_and_jacobian``, the geometric
    residual (:func:`~._common.pose_step_terms`), the limits, and the solve for ``m`` rows
    (LU; the batch-last ``LDLᵀ`` from :data:`~._ldl.BATCH_LAST_ROWS` rows in float32, twice
    that in float64)."""

    lib = TORCH

    _LU, _LDL = TorchLU(), TorchLDL()

    def __init__(self, model: Any, task: Task, lim: JointLimits, polar_steps: int = 2) -> None:
        self.model, self.lim, self.w = model, lim, task.weight_geometric
        self.polar_steps = polar_steps
        self.cpu = lim.device.type == "cpu"
        self.batch_last = BATCH_LAST_ROWS * max(1, torch.finfo(lim.dtype).bits // 32)

    def terms(self, q: Tensor, st: LMState) -> Terms:
        f, jac = evaluate(self.model, q)
        e, je, ep, er = pose_step_terms(f, jac, st.y, st.rot, self.polar_steps)
        return Terms(e, je, ep, er, (e * e * self.w).sum(-1))

    def project(self, q: Tensor) -> Tensor:
        return self.lim.project(q)

    def active(self, q: Tensor, dq: Tensor) -> tuple[Tensor | None, Tensor] | None:
        if not self.lim.bounded:
            return None
        free = self.lim.free(q, dq)
        if not self.cpu:  # every row (fixed shapes, no host sync)
            return None, free
        # only the rows with a held joint (with nothing held the system and the answer are
        # the same); on the CPU the row selection costs no device wait
        rows = (free < 1).any(-1).nonzero()[:, 0]
        return (rows, free[rows]) if rows.numel() else None

    def solver(self, m: int) -> TorchLU:
        return self._LDL if m >= self.batch_last else self._LU


def run_torch(
    solver: SolverSettings,
    task: Task,
    lim: JointLimits,
    q_init: Tensor,
    q_all: Tensor,
    warm: bool,
) -> tuple[int, Any]:
    """The torch small route: writes every restart's final ``q`` into ``q_all (n, R, d)``;
    returns ``(passes, failures)``."""
    n, big_r, d = q_init.shape
    prob = TorchProblem(solver.model, task, lim)
    rules = rules_of(solver, torch.finfo(q_init.dtype).eps)

    def rows(todo: Tensor | None, r0: int, per: int) -> Any:
        q = q_init[:, r0 : r0 + per] if todo is None else q_init[todo, r0:]
        y = task.y if todo is None else task.y[todo]
        rot = task.rot if (task.rot is None or todo is None) else task.rot[todo]
        if per > 1:
            y = y.repeat_interleave(per, 0)
            rot = rot.repeat_interleave(per, 0) if rot is not None else None
        return run_rows(prob, rules, q.reshape(-1, d), y, rot, per)

    def put(todo: Tensor | None, r0: int, q: Tensor) -> None:
        q = q.reshape(n if todo is None else todo.shape[0], -1, d)
        if todo is None:
            q_all[:, r0 : r0 + q.shape[1]] = q
        else:
            q_all[todo, r0:] = q

    loops, fails = _warm_then_rest(n, big_r, warm, rows, put, lambda c: torch.nonzero(c)[:, 0])
    return loops, int(fails)


# ---------------------------------------------------------------------------------------------
# the numpy route
def solve_numpy(solver: SolverSettings, task: Task, lim: JointLimits, q0: Any) -> IKResult | None:
    """The whole small solve on the numpy route, from the warm start ``q0`` (or ``None``):
    the restart table (:func:`~._numpy.restart_table`: the values of ``initial_configs`` and,
    without ``q0``, ``seed_restarts``), the schedule of :func:`run_torch`, the exact errors
    in the model's dtype and :func:`~._common.make_result`. ``None`` when the route does not
    apply (the caller takes the torch route)."""
    n, big_r = task.n, solver.num_restarts
    kin = kinematics_for(solver.model, n * big_r) if n else None
    if kin is None:
        return None
    prob = NpProblem(solver.model, kin, task, lim)
    qi = restart_table(solver, task, lim, prob.project, q0)
    rules = rules_of(solver, prob.eps)
    d = qi.shape[2]
    out = qi  # (a fresh table: every row is read before its result is written over it)
    exact: list[np.ndarray | None] = [None]  # a converged one-row warm start's outputs

    def rows(todo: np.ndarray | None, r0: int, per: int) -> Any:
        if per == 1 and r0 == 0 and n == 1:  # a tracking step's warm start: one row
            memo = _memo(prob)
            st, hit, loops, fails = run_rows(OneProblem(prob, memo), rules, qi[0, 0], None, None, 1)
            if memo is not None:  # (f and Jᵀ are never written to: kept as they are)
                memo.last = (st.q.tobytes(), *st.extra)
            if hit:  # the other restarts never ran: no evaluation left (_finish_warm)
                exact[0] = _finish_warm(prob, st.extra[0], out[0, 1:], memo)
            return st.q[None], np.array([hit]), loops, fails
        q = qi[:, r0 : r0 + per] if todo is None else qi[todo, r0:]
        y = prob.y if todo is None else prob.y[todo]
        rot = prob.rot if (prob.rot is None or todo is None) else prob.rot[todo]
        if per > 1:
            y = np.repeat(y, per, axis=0)
            rot = np.repeat(rot, per, axis=0) if rot is not None else None
        return run_rows(prob, rules, q.reshape(-1, d), y, rot, per)

    def put(todo: np.ndarray | None, r0: int, q: np.ndarray) -> None:
        q = q.reshape(n if todo is None else todo.shape[0], -1, d)
        if todo is None:
            out[:, r0 : r0 + q.shape[1]] = q
        else:
            out[todo, r0:] = q

    with np.errstate(all="ignore"):  # NaN / inf are handled by the masks, as in torch
        loops, fails = _warm_then_rest(n, big_r, q0 is not None, rows, put, np.flatnonzero)
    x = exact[0]
    if x is None:
        f, _ = prob.kin.evaluate(out.reshape(-1, d), False)
        x = exact_outputs(prob, f)
    ep, er = np_errors(prob, x, n, big_r)
    return make_result(
        out, ep, er, task, pos_tol=solver.pos_tol, rot_tol=solver.rot_tol, iterations=loops,
        failures=fails, prefer_first=q0 is not None,
    )  # fmt: skip
