r"""The small-problem (latency / tracking) path of :class:`~kbmap_torch.ik.DampedLeastSquaresIK`.

Same Levenberg-Marquardt iteration, same rules and the same answer as the general loop of
``_dls.py`` (tested against it), written for a problem of a few rows (one target with its
restarts, a warm-started tracking step), where every torch operator costs its fixed dispatch
overhead whatever the batch size. So the loop keeps the fewest operators per iteration: all
restarts of a target start together (one Python iteration count for every row, no reloads, no
restart table, no per-iteration scatter into the result), the host looks at the batch every
iteration (on the CPU a sync is cheaper than an iteration it may save), and the active-set
re-solve runs only when some joint is actually held.

Cost per iteration on ``m`` rows: one ``forward_and_jacobian`` on ``(m, d)``, the geometric
residual and its Jacobian (``pose_step_terms``), one batched ``d x d`` LU solve (two when a joint
is held at a bound), ``O(m k d²)`` elementwise work and the acceptance masks (no gather, scatter
or concatenation in the loop), plus one or two host syncs; a single warm-started row keeps its
damping, counters and acceptance test as Python scalars (no masks at all). Operator counts per
call beside the general loop's: ``scripts/bench_ik.py`` (latency rows).

On a CPU :class:`~kbmap_torch.KBMapLayer` (of at most ``SMALL_NUMPY_BATCH`` rows) the whole
solve runs in numpy (:func:`solve_small_lean`, called by ``solve`` before any restart table
is built: :func:`restart_table`, then :func:`_np_lean_one` / :func:`_np_lean`, then the
result as ``finish`` builds it): the restarts (the uniform draw of ``initial_configs`` cached
per limits, seed and shape, since a fresh generator makes it a constant; ``q0`` projected; the
seed bank's nearest configuration from numpy copies of the bank), the model through its numpy
evaluator (:mod:`kbmap_torch._small_eval`), the residual (rotation log by
:func:`kbmap_torch.so3.log_fast_np`, on Python floats for one row), the damped ``d x d`` solve
(numpy's LAPACK ``gesv`` gufunc called directly: ~1 µs against the ``np.linalg.solve``
wrapper's ~7; a singular system gives a NaN row, counted as a failed solve as torch's
``info``) and the projection in the model's dtype, as in the torch loop; a numpy call costs
~0.5-1 µs against a torch operator's 2-5 µs. Same rules, tested against the torch loop, the
general loop and ``initial_configs`` + ``seed_restarts`` (``tests/test_small_paths.py``);
any other model keeps the torch loop (timings: ``scripts/bench_ik.py``, latency rows).

A warm start ``q0`` runs alone first (one row per target); a target's other restarts are
launched only if its warm start gave up. A tracking step whose ``q0`` converges costs one row's
iterations, and the warm start is returned (as by the general loop: a converged restart 0
wins).

The tracking step (one target, ``q0`` given; numpy route) is written for the fewest numpy
calls, since each costs ~1 µs against ~5 µs of arithmetic per model evaluation:

* the one-row loop (:func:`_np_lean_one`): the model by ``SmallEvaluator.evaluate_one`` (1-D
  value, transposed Jacobian), the rotation part of the residual on Python floats
  (:func:`kbmap_torch.so3.polar_newton_schulz_one`, ``R* R̂ᵀ``, its log), the angular
  Jacobian as one product ``J_eᵀ = Jᵀ K(R̂)`` (:func:`_k_map`), errors, cost, damping and the
  acceptance test as Python scalars; ~12 numpy calls per iteration besides the model's ~15;
* the finish after a converged warm start evaluates nothing: the warm start's exact errors
  come from the loop's last evaluation (:func:`_exact_output_one`), those of the restarts
  that never ran (their initial values: the same uniform draw at every call) from the memo;
* the memo (:class:`_Memo`, per evaluator): the last result's value and Jacobian (the next
  step's ``q0`` is that result, so its first evaluation is skipped) and the never-ran rows'
  exact outputs, used only when the start (or the rows) and the control net are *bitwise*
  what they were; the net is compared in full with a copy at every call (~4 µs for a
  7-joint pose model), so every write to the model is seen, also through ``.data``. Same
  inputs, same computation: the results are bitwise those without the memo (tested).
  Timings: ``scripts/bench_ik.py`` (the tracking row).
"""

from __future__ import annotations

import math
import weakref
from typing import Any

import numpy as np
import torch
from torch import Tensor

from .. import so3
from .._small_eval import _NUMPY_GEMM_MACS, SMALL_NUMPY_BATCH
from ..layer import KBMapLayer
from ._common import IKResult, JointLimits, Task, initial_configs, pose_step_terms
from ._model import evaluate
from ._seeds import _bank

__all__ = ["restart_table", "run_small", "solve_small_lean"]

# numpy's LAPACK gufuncs behind np.linalg.solve / det, called directly: ~1 µs against the
# wrappers' ~5-7 µs of Python checks (a singular system gives NaN instead of an exception).
try:
    from numpy.linalg import _umath_linalg

    _SOLVE1: Any = _umath_linalg.solve1
    _det3: Any = _umath_linalg.det
except (ImportError, AttributeError):  # pragma: no cover - a numpy without them
    _SOLVE1, _det3 = None, np.linalg.det


def run_small(
    solver: Any, task: Task, lim: JointLimits, q_init: Tensor, q_all: Tensor, warm: bool
) -> tuple[int, int]:
    """Writes every restart's final ``q`` into ``q_all (n, R, d)``; ``(iterations, failures)``.

    ``warm``: restart 0 is a warm start, run alone first (the others only for the targets whose
    warm start gave up).
    """
    n, big_r, d = q_init.shape
    loops = failures = 0
    todo: Tensor | None = None  # targets still to solve (None: all)
    r0 = 0
    if warm:
        if n == 1:
            q, conv, it, fl = _lean_one(solver, task, lim, q_init[:, 0])
        else:
            q, conv, it, fl = _lean(solver, task, lim, q_init[:, 0], None, 1)
        q_all[:, 0] = q
        loops, failures, r0 = it, fl, 1
        if big_r == 1 or bool(conv.all()):
            return loops, failures
        todo = torch.nonzero(~conv).flatten()
    rows = q_init[:, r0:] if todo is None else q_init[todo, r0:]
    m_t = rows.shape[0]
    q, _, it, fl = _lean(solver, task, lim, rows.reshape(-1, d), todo, big_r - r0)
    q = q.reshape(m_t, big_r - r0, d)
    if todo is None:
        q_all[:, r0:] = q
    else:
        q_all[todo, r0:] = q
    return loops + it, failures + fl


def _lean_one(
    solver: Any, task: Task, lim: JointLimits, q: Tensor
) -> tuple[Tensor, Tensor, int, int]:
    """:func:`_lean` for one row ``q (1, d)`` of target 0 (a tracking step's warm start): the
    damping, the counters and the acceptance test are Python scalars (one host sync per
    iteration reads ``err_pos, err_rot, cost`` at once), the state is replaced, not masked."""
    dmp, stop = solver.damping, solver.stopping
    pos_tol, rot_tol = solver.pos_tol, solver.rot_tol
    y, rot = task.y, task.rot
    w = task.weight_geometric
    wcol = w[:, None]
    rel_floor, lam_min = dmp.floors(torch.finfo(q.dtype).eps)
    bounded = lim.bounded
    if bounded:
        lo_b = lim.clamp_lo + lim.bound_tol
        hi_b = lim.clamp_hi - lim.bound_tol

    def terms(qq: Tensor) -> tuple[Tensor, Tensor, float, float, float]:
        f, jac = evaluate(solver.model, qq)
        e, je, ep, er = pose_step_terms(f, jac, y, rot)
        ep_f, er_f, cost_f = torch.cat([ep, er, (e * e * w).sum(-1)]).tolist()
        return e, je, ep_f, er_f, cost_f

    def on_bound(qq: Tensor) -> bool:  # is any clamped joint on a bound (to round-off)?
        return bounded and bool(((qq <= lo_b) | (qq >= hi_b)).any())

    e, je, ep, er, cost = terms(q)
    conv = False
    it = fails = 0
    if cost < math.inf:  # else: a non-finite start gives up at once (NaN compares False)
        lam, stall = dmp.initial, 0
        at_bound = on_bound(q)
        while True:
            if ep <= pos_tol and er <= rot_tol:
                conv = True
                break
            if it >= stop.max_iterations or lam > dmp.maximum or stall >= stop.stall_patience:
                break
            jw = je * wcol
            a_mat = je.mT @ jw  # JᵀWJ
            g = jw.mT @ e[:, :, None]  # JᵀWe
            diag = a_mat.diagonal(dim1=-2, dim2=-1)
            floor = dmp.floor + rel_floor * diag.amax(dim=-1, keepdim=True)
            h = a_mat + torch.diag_embed(lam * diag + floor)
            sol, info = torch.linalg.solve_ex(h, g)
            dq = sol[:, :, 0]
            if at_bound:
                held = ((q <= lo_b) & (dq < 0)) | ((q >= hi_b) & (dq > 0))
                if bool(held.any()):
                    free = (~held).to(dq.dtype)
                    h_r = h * (free[:, :, None] * free[:, None, :]) + torch.diag_embed(1.0 - free)
                    sol_r, info_r = torch.linalg.solve_ex(h_r, g * free[:, :, None])
                    info = info | info_r
                    dq = sol_r[:, :, 0] * free
            it += 1
            if not bool((info == 0) & torch.isfinite(dq).all()):
                fails += 1
                lam, stall = lam * dmp.increase, stall + 1  # a rejected step
                continue
            q_try = lim.project(q + dq)
            e_t, je_t, ep_t, er_t, cost_t = terms(q_try)
            if cost_t < cost:
                rel = (cost - cost_t) / cost
                q, e, je, ep, er, cost = q_try, e_t, je_t, ep_t, er_t, cost_t
                lam = max(lam * dmp.decrease, lam_min)
                stall = stall + 1 if rel < stop.stall_tol else 0
                at_bound = on_bound(q)
            else:
                lam, stall = lam * dmp.increase, stall + 1
    return q, torch.tensor([conv], device=q.device), it + 1, fails


def _lean(
    solver: Any, task: Task, lim: JointLimits, q: Tensor, todo: Tensor | None, per: int
) -> tuple[Tensor, Tensor, int, int]:
    """LM on rows ``q (t·per, d)``: ``per`` restarts of each target ``todo`` (``None``: all,
    in order), target-major. Returns ``(q, converged per target (t,), iterations, failures)``;
    a target stops when one of its rows converged, a row when it gives up."""
    dmp, stop = solver.damping, solver.stopping
    pos_tol, rot_tol = solver.pos_tol, solver.rot_tol
    m, d = q.shape
    t_n = m // per
    y = task.y if todo is None else task.y[todo]
    rot = task.rot if (task.rot is None or todo is None) else task.rot[todo]
    if per > 1:
        y = y.repeat_interleave(per, 0)
        rot = rot.repeat_interleave(per, 0) if rot is not None else None
    w = task.weight_geometric
    wcol = w[:, None]
    pose = task.rot is not None
    rel_floor, lam_min = dmp.floors(torch.finfo(q.dtype).eps)
    bounded = lim.bounded
    if bounded:
        lo_b = lim.clamp_lo + lim.bound_tol
        hi_b = lim.clamp_hi - lim.bound_tol

    def terms(qq: Tensor) -> tuple[Tensor, Tensor, Tensor, Tensor, Tensor]:
        f, jac = evaluate(solver.model, qq)
        e, je, ep, er = pose_step_terms(f, jac, y, rot)
        return e, je, ep, er, (e * e * w).sum(-1)

    e, je, ep, er, cost = terms(q)
    live = cost < math.inf  # a non-finite start gives up at once (NaN compares False)
    lam = torch.full((m,), dmp.initial, dtype=q.dtype, device=q.device)
    stall = torch.zeros(m, dtype=torch.long, device=q.device)
    fails = torch.zeros((), dtype=torch.long, device=q.device)
    conv_t = torch.zeros(t_n, dtype=torch.bool, device=q.device)
    it = 0
    while True:
        conv = (ep <= pos_tol) & live
        if pose:
            conv = conv & (er <= rot_tol)
        if it >= stop.max_iterations:
            go = torch.zeros_like(live)
        else:  # running on: live, not converged, not given up
            go = live & ~conv & (lam <= dmp.maximum) & (stall < stop.stall_patience)
        if per == 1:
            conv_t = conv_t | conv
            live = go
        else:
            conv_t = conv_t | conv.view(t_n, per).any(1)
            live = (go.view(t_n, per) & ~conv_t[:, None]).view(m)
        if not bool(live.any()):
            break
        # ---- the damped step (as _dls._damped_step)
        jw = je * wcol
        a_mat = je.mT @ jw  # JᵀWJ
        g = jw.mT @ e[:, :, None]  # (m, d, 1) JᵀWe
        diag = a_mat.diagonal(dim1=-2, dim2=-1)
        floor = dmp.floor + rel_floor * diag.amax(dim=-1, keepdim=True)
        h = a_mat + torch.diag_embed(lam[:, None] * diag + floor)
        sol, info = torch.linalg.solve_ex(h, g)
        dq = sol[:, :, 0]
        if bounded:
            held = ((q <= lo_b) & (dq < 0)) | ((q >= hi_b) & (dq > 0))
            if bool(held.any()):
                free = (~held).to(dq.dtype)
                h_r = h * (free[:, :, None] * free[:, None, :]) + torch.diag_embed(1.0 - free)
                sol_r, info_r = torch.linalg.solve_ex(h_r, g * free[:, :, None])
                info = info | info_r
                dq = sol_r[:, :, 0] * free
        accept = live
        if bool(info.any()) or not bool(torch.isfinite(dq).all()):
            # a failed solve: a rejected step (counted on live rows)
            ok = (info == 0) & torch.isfinite(dq).all(dim=-1)
            fails += (~ok & live).sum()
            dq = torch.where(ok[:, None], dq, 0.0)
            accept = accept & ok
        q_try = lim.project(q + dq)
        e_t, je_t, ep_t, er_t, cost_t = terms(q_try)
        accept = accept & (cost_t < cost)
        rel = (cost - cost_t) / cost
        a1 = accept[:, None]
        q = torch.where(a1, q_try, q)
        e = torch.where(a1, e_t, e)
        je = torch.where(a1[:, :, None], je_t, je)
        ep = torch.where(accept, ep_t, ep)
        er = torch.where(accept, er_t, er)
        cost = torch.where(accept, cost_t, cost)
        lam = torch.where(accept, torch.clamp(lam * dmp.decrease, min=lam_min), lam * dmp.increase)
        stall = torch.where(~accept | (rel < stop.stall_tol), stall + 1, 0)
        it += 1
    return q, conv_t, it + 1, int(fails)


# ---------------------------------------------------------------------------------------------
# the numpy route
def _numpy_route(model: Any, rows: int) -> bool:
    """A CPU ``KBMapLayer`` whose evaluation is the library's (not a subclass override)."""
    return (
        isinstance(model, KBMapLayer)
        and type(model).forward_and_jacobian is KBMapLayer.forward_and_jacobian
        and model.control_net.device.type == "cpu"
        and rows <= SMALL_NUMPY_BATCH
        and not torch.compiler.is_compiling()
    )


class _NpLimits:
    """float64 numpy copies of a :class:`JointLimits`' projection and bound data."""

    def __init__(self, lim: JointLimits) -> None:
        f64 = np.float64
        self.clamp_lo = lim.clamp_lo.cpu().numpy().astype(f64)
        self.clamp_hi = lim.clamp_hi.cpu().numpy().astype(f64)
        tol = lim.bound_tol.cpu().numpy().astype(f64)
        self.lo_b, self.hi_b = self.clamp_lo + tol, self.clamp_hi - tol
        self.bounded = lim.bounded
        self.any_wrap = lim._any_wrap
        self.wrap = lim.wrap.cpu().numpy()
        self.wrap_lo = lim._wrap_lo.cpu().numpy().astype(f64)
        # in the limits' own dtype (the model's): a clamp there is exact, no rounding back
        self.clamp_lo_dt = lim.clamp_lo.cpu().numpy().copy()
        self.clamp_hi_dt = lim.clamp_hi.cpu().numpy().copy()
        self.bounds_list = list(zip(self.lo_b.tolist(), self.hi_b.tolist(), strict=True))


# JointLimits are immutable once built (the solver caches one per dtype/device): their numpy
# copies are cached beside them, dropped with them.
_NP_LIMITS: weakref.WeakKeyDictionary[JointLimits, _NpLimits] = weakref.WeakKeyDictionary()
_LEVI_NP: dict[int, np.ndarray] = {}
# numpy copies of Task.weight_geometric (one tensor per weights, dtype and device, cached by
# _common._weights): keyed by identity, the tensor kept beside its copy
_WEIGHTS_NP: dict[int, tuple[Tensor, np.ndarray]] = {}


def _half_levi_civita() -> np.ndarray:
    """``(3, 9)``: ``E[a, 3c + b] = ½ ε_abc``, so ``ω = E · vec(∂R R̂ᵀ)`` (the angular-velocity
    Jacobian of :func:`pose_step_terms`, ``ω_a = ½ ε_abc (∂R R̂ᵀ)_cb``) is one product."""
    e = np.zeros((3, 3, 3))
    for a, b, c in ((0, 1, 2), (1, 2, 0), (2, 0, 1)):
        e[a, c, b], e[a, b, c] = 0.5, -0.5
    return e.reshape(3, 9)


_EYE3 = np.eye(3)
_K_MAP_NP: dict[int, np.ndarray] = {}


def _k_map() -> np.ndarray:
    """``(72, 10)``: ``K = (_k_map() @ [vec R̂, 1]).reshape(12, 6)`` is the map of
    :meth:`_NpProblem.residual_one`, ``J_eᵀ = Jᵀ K`` with ``K = [[I₃, 0], [0, Mᵀ]]`` and
    ``M[a, 3c + l] = ½ Σ_b ε_abc R̂_bl`` (so ``ω = M vec(∂R)``, the angular-velocity
    Jacobian of :func:`pose_step_terms`)."""
    k = np.zeros((12, 6, 10))
    for i in range(3):
        k[i, i, 9] = 1.0  # the position rows: the identity (the constant column)
    for a, b, c in ((0, 1, 2), (1, 2, 0), (2, 0, 1), (0, 2, 1), (1, 0, 2), (2, 1, 0)):
        sign = 1.0 if (a, b, c) in ((0, 1, 2), (1, 2, 0), (2, 0, 1)) else -1.0
        for l in range(3):  # K[3 + 3c + l, 3 + a] = ½ ε_abc R̂[b, l]
            k[3 + 3 * c + l, 3 + a, 3 * b + l] = 0.5 * sign
    return k.reshape(72, 10)


# terms_one: (e, J_eᵀ, err_pos, err_rot, cost, f, Jᵀ)
_OneTerms = tuple[np.ndarray, np.ndarray, float, float, float, np.ndarray, np.ndarray]


class _NpProblem:
    """numpy copies of the task (in the model's dtype) and the limits, and the model."""

    def __init__(self, model: KBMapLayer, task: Task, lim: JointLimits) -> None:
        self.model = model
        self.ev = model._numpy_evaluator()
        self.net = model.control_net
        self.dtype = self.ev.dtype  # the model's: q lives in it, as in the torch loop
        wt = self.dtype  # the working dtype too, as the torch loops' (so float32 answers agree)
        one = task.one
        if one is not None:  # one CPU target: its floats (task.y and task.rot stay unbuilt)
            self.y = np.array([one[0]], dtype=wt)
            self.rot = np.array(one[1], dtype=wt).reshape(1, 3, 3) if one[1] is not None else None
        else:
            self.y = task.y.detach().cpu().numpy().astype(wt)
            rot = task.rot
            self.rot = rot.detach().cpu().numpy().astype(wt) if rot is not None else None
        wg = task.weight_geometric  # (one tensor per weights, dtype and device: cached)
        hit = _WEIGHTS_NP.get(id(wg))
        if hit is None or hit[0] is not wg or hit[1].dtype != wt:
            if len(_WEIGHTS_NP) >= 64:  # (as many as _weights keeps)
                _WEIGHTS_NP.clear()
            hit = _WEIGHTS_NP[id(wg)] = (wg, wg.cpu().numpy().astype(wt))
        self.w = hit[1]
        levi = _LEVI_NP.get(wt.itemsize)
        if levi is None:
            levi = _LEVI_NP[wt.itemsize] = _half_levi_civita().astype(wt)
        self.levi = levi
        self.eye3 = _EYE3.astype(wt)
        k_map = _K_MAP_NP.get(wt.itemsize)
        if k_map is None:
            k_map = _K_MAP_NP[wt.itemsize] = _k_map().astype(wt)
        self.k_map = k_map
        npl = _NP_LIMITS.get(lim)
        if npl is None:
            npl = _NP_LIMITS[lim] = _NpLimits(lim)
        self.clamp_lo, self.clamp_hi = npl.clamp_lo, npl.clamp_hi
        self.lo_b, self.hi_b = npl.lo_b, npl.hi_b
        self.bounded, self.any_wrap = npl.bounded, npl.any_wrap
        self.wrap, self.wrap_lo = npl.wrap, npl.wrap_lo
        self.npl = npl
        self.eps = float(np.finfo(wt).eps)
        # one target (a latency or tracking call): Python floats for the one-row loop
        # (:meth:`terms_one`); G read once per solve (nothing runs in between)
        self.g = self.ev.g_array(self.net)
        self.w_list = self.w.tolist()
        if task.n == 1:  # (through the arrays: rounded to the working dtype)
            self.y_list = self.y[0].tolist()
            self.rot_list = self.rot.reshape(9).tolist() if self.rot is not None else None

    def project(self, q: np.ndarray) -> np.ndarray:
        """:meth:`JointLimits.project` in float64, rounded to the model's dtype."""
        out = np.minimum(np.maximum(q, self.clamp_lo), self.clamp_hi)  # (np.clip: 2 µs more)
        if self.any_wrap:
            wrapped = np.remainder(q - self.wrap_lo, 2.0 * math.pi) + self.wrap_lo
            out = np.where(self.wrap, wrapped, out)
        return out.astype(self.dtype)

    def project_one(self, q: np.ndarray) -> np.ndarray:
        """:meth:`project` of one row ``q (d,)`` (without continuous joints: the clamp in the
        limits' dtype, which is exact, so no rounding back)."""
        if self.any_wrap:
            return self.project(q)
        npl = self.npl
        return np.minimum(np.maximum(q, npl.clamp_lo_dt), npl.clamp_hi_dt)

    def on_bound(self, q: np.ndarray) -> bool:
        """Whether a clamped joint of ``q (d,)`` sits on a bound (to round-off)."""
        if not self.bounded:
            return False
        bounds = self.npl.bounds_list
        return any(a <= lo or a >= hi for a, (lo, hi) in zip(q.tolist(), bounds, strict=True))

    def terms_one(self, q: np.ndarray) -> _OneTerms:
        """:meth:`terms` of one row ``q (d,)`` of target 0: ``(e (k,), J_eᵀ (d, k), err_pos,
        err_rot, cost, f (out,), Jᵀ (d, out))``, the errors and the cost as Python floats (``f``
        and ``Jᵀ``: the model's value and transposed Jacobian at ``q``). The rotation
        part (two Newton-Schulz steps, ``R* R̂ᵀ``, its log) runs on Python floats; the angular
        Jacobian is one product ``J_eᵀ = Jᵀ K`` with ``K = [[I₃, 0], [0, Mᵀ]] (12, 6)``,
        ``ω = M vec(∂R)``, ``M[a, 3c + l] = ½ Σ_b ε_abc R̂_bl`` (the column cross products
        of :func:`pose_step_terms`)."""
        f, jt = self.ev.evaluate_one(q, self.g)
        return self.residual_one(f, jt)

    def residual_one(self, f: np.ndarray, jt: np.ndarray) -> _OneTerms:
        """:meth:`terms_one` from the model's value ``f (out,)`` and transposed Jacobian
        ``jt (d, out)`` at the row."""
        fl = f.tolist()
        y, w = self.y_list, self.w_list
        ex, ey, ez = y[0] - fl[0], y[1] - fl[1], y[2] - fl[2]
        ep = math.sqrt(ex * ex + ey * ey + ez * ez)
        cost = w[0] * ex * ex + w[1] * ey * ey + w[2] * ez * ez
        t = self.rot_list
        if t is None:
            return np.array((ex, ey, ez), dtype=self.dtype), jt[:, :3], ep, 0.0, cost, f, jt
        r0, r1, r2, r3, r4, r5, r6, r7, r8 = so3.polar_newton_schulz_one(fl[3:12], 2)
        t0, t1, t2, t3, t4, t5, t6, t7, t8 = t
        rr = [
            t0 * r0 + t1 * r1 + t2 * r2,
            t0 * r3 + t1 * r4 + t2 * r5,
            t0 * r6 + t1 * r7 + t2 * r8,
            t3 * r0 + t4 * r1 + t5 * r2,
            t3 * r3 + t4 * r4 + t5 * r5,
            t3 * r6 + t4 * r7 + t5 * r8,
            t6 * r0 + t7 * r1 + t8 * r2,
            t6 * r3 + t7 * r4 + t8 * r5,
            t6 * r6 + t7 * r7 + t8 * r8,
        ]  # fmt: skip  (R* R̂ᵀ)
        wx, wy, wz = so3._log_one(rr)
        cost += w[3] * wx * wx + w[4] * wy * wy + w[5] * wz * wz
        er = math.sqrt(wx * wx + wy * wy + wz * wz)
        # K (12, 6) = _K_MAP · [vec R̂, 1]: one product (72 floats through np.array cost 4x more)
        r1v = np.array((r0, r1, r2, r3, r4, r5, r6, r7, r8, 1.0), dtype=self.dtype)
        k = self.k_map.dot(r1v).reshape(12, 6)
        e = np.array((ex, ey, ez, wx, wy, wz), dtype=self.dtype)
        return e, jt.dot(k), ep, er, cost, f, jt

    def terms(
        self, q: np.ndarray, y: np.ndarray, rot: np.ndarray | None
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """``(e, J_e, err_pos, err_rot, cost)`` at ``q (m, d)``: :func:`pose_step_terms` in
        numpy, in the model's dtype."""
        f, jac = self.ev.evaluate(q, self.net, True)
        assert jac is not None
        m, d = q.shape
        e_p = y[:, :3] - f[:, :3]
        err_pos = np.sqrt((e_p * e_p).sum(axis=-1))
        if rot is None:
            e, j_e, err_rot = e_p, jac[:, :3], np.zeros_like(err_pos)
        else:
            r_hat = so3.polar_newton_schulz_np(f[:, 3:12].reshape(m, 3, 3), iterations=2)
            e_r = so3.log_fast_np(rot @ r_hat.swapaxes(-1, -2))
            m_cb = r_hat[:, None] @ jac[:, 3:12].reshape(m, 3, 3, d)  # Σ_l R̂_bl ∂R_cl/∂q_k
            omega = self.levi @ m_cb.reshape(m, 9, d)  # (m, 3, d)
            e = np.concatenate([e_p, e_r], axis=-1)
            j_e = np.concatenate([jac[:, :3], omega], axis=1)
            err_rot = np.sqrt((e_r * e_r).sum(axis=-1))
        return e, j_e, err_pos, err_rot, (e * e * self.w).sum(axis=-1)


def _solve_nan(h: np.ndarray, g: np.ndarray) -> np.ndarray:
    """``x (..., d)`` with ``h (..., d, d) x = g (..., d)`` (LU); a singular system gives a
    NaN row (``torch.linalg.solve_ex``'s non-zero ``info``: a failed solve), the others are
    unaffected. Call under ``np.errstate(invalid="ignore")``."""
    if _SOLVE1 is not None:
        return _SOLVE1(h, g)  # type: ignore[no-any-return]
    if h.ndim == 2:  # pragma: no cover - the fallback
        try:
            return np.linalg.solve(h, g)
        except np.linalg.LinAlgError:
            return np.full_like(g, math.nan)
    out = np.full_like(g, math.nan)  # pragma: no cover - the fallback
    for i in range(h.shape[0]):  # pragma: no cover
        try:
            out[i] = np.linalg.solve(h[i], g[i])
        except np.linalg.LinAlgError:
            pass
    return out


def _solve_batched(h: np.ndarray, g: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(solution (m, d), failed (m,))`` of ``h (m, d, d) x = g (m, d)`` (LU); a singular row
    fails alone (``torch.linalg.solve_ex``'s ``info``)."""
    sol = _solve_nan(h, g)
    return sol, ~np.isfinite(sol).all(axis=-1)


def _np_damped_step(
    prob: _NpProblem, q: np.ndarray, e: np.ndarray, je: np.ndarray, lam: np.ndarray,
    floor: float, rel_floor: float,
) -> tuple[np.ndarray, np.ndarray]:  # fmt: skip
    """The damped step of ``_dls._damped_step`` in numpy: ``(dq (m, d), ok (m,))`` for rows
    ``q (m, d)`` with residuals ``e (m, k)``, Jacobians ``je (m, k, d)`` and damping ``lam
    (m,)`` (``JᵀWJ + λ diag + floor`` solved, then re-solved with the held joints fixed where a
    joint sits on a bound and the step pushes out); ``ok`` False where a solve failed (``dq``
    there is not usable). Shared by the small-problem loop and the large loop's numpy tail."""
    d = q.shape[1]
    diag_i = np.arange(d)
    jw = je * prob.w[:, None]
    h = je.swapaxes(-1, -2) @ jw  # JᵀWJ
    g = (jw.swapaxes(-1, -2) @ e[:, :, None])[:, :, 0]  # JᵀWe
    diag = h[:, diag_i, diag_i]
    h[:, diag_i, diag_i] += lam[:, None] * diag + (
        floor + rel_floor * diag.max(axis=-1, keepdims=True)
    )
    dq, bad = _solve_batched(h, g)
    if prob.bounded:
        held = ((q <= prob.lo_b) & (dq < 0)) | ((q >= prob.hi_b) & (dq > 0))
        if held.any():  # (with nothing held the re-solve is the same system)
            free = (~held).astype(q.dtype)
            h_r = h * (free[:, :, None] * free[:, None, :])
            h_r[:, diag_i, diag_i] += 1.0 - free
            sol_r, bad_r = _solve_batched(h_r, g * free)
            bad |= bad_r
            dq = sol_r * free
    return dq, ~bad & np.isfinite(dq).all(axis=-1)


_NpState = tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]


def _np_accept(accept: np.ndarray, cur: _NpState, trial: _NpState) -> _NpState:
    """``(q, e, J_e, err_pos, err_rot, cost)`` of the trial rows where ``accept (m,)``, of the
    current rows elsewhere (the acceptance update of both numpy loops)."""
    if accept.all():  # every row stepped (all restarts running): no masks needed
        return trial
    q, e, je, ep, er, cost = cur
    q_t, e_t, je_t, ep_t, er_t, cost_t = trial
    a1 = accept[:, None]
    return (
        np.where(a1, q_t, q), np.where(a1, e_t, e), np.where(a1[:, :, None], je_t, je),
        np.where(accept, ep_t, ep), np.where(accept, er_t, er), np.where(accept, cost_t, cost),
    )  # fmt: skip


def solve_small_lean(solver: Any, task: Task, lim: JointLimits, q0: Any) -> IKResult | None:
    """The whole small solve on the numpy route, from the warm start ``q0`` (or ``None``):
    the restart table (:func:`restart_table`: the values of
    :func:`~kbmap_torch.ik._common.initial_configs` and, without ``q0``,
    :func:`~kbmap_torch.ik._seeds.seed_restarts`), :func:`run_small`'s structure, then
    :func:`~kbmap_torch.ik._common.finish`'s choice of the best restart (exact errors in the
    model's dtype). ``None`` when the route does not apply (the caller takes the torch loop)."""
    n, big_r = task.n, solver.num_restarts
    if n == 0 or not _numpy_route(solver.model, n * big_r):
        return None
    prob = _NpProblem(solver.model, task, lim)
    qi = restart_table(solver, task, lim, prob.project, q0)
    return _solve_np(solver, prob, task, qi, q0 is not None)


def restart_table(solver: Any, task: Task, lim: JointLimits, project: Any, q0: Any) -> np.ndarray:
    """``(N, R, d)`` in the limits' dtype: ``initial_configs`` then, without ``q0``,
    ``seed_restarts``, in numpy (``project``: the limits' projection on arrays). The
    uniform draw (a fresh generator seeded with the solver's seed: a constant) is cached per
    limits, seed and shape; the bank's scaled outputs beside the bank. A ``q0`` that is not a
    finite CPU tensor of the right shape goes through ``initial_configs`` (whose checks raise
    the errors)."""
    n, big_r, d = task.n, solver.num_restarts, lim.n_joints
    dt = _lim_np_dtype(lim)
    qi = _uniform_restarts(lim, n, big_r, solver.seed).astype(dt)  # a fresh copy
    if q0 is not None:
        want = tuple(task.batch) + (d,)
        q0n = None
        if (
            type(q0) is Tensor
            and q0.is_cpu
            and tuple(q0.shape) == want
            and q0.is_floating_point()
            and not q0.is_neg()
        ):
            q0n = (q0.detach() if q0.requires_grad else q0).numpy().reshape(n, d)
            if not all(map(math.isfinite, q0n.reshape(-1).tolist())):
                q0n = None
        if q0n is None:  # the general conversion and its errors
            qi = initial_configs(lim, n, big_r, solver.seed, q0, task.batch).numpy().astype(dt)
        else:
            qi[:, 0] = project(q0n if q0n.dtype == dt else q0n.astype(dt))
    elif solver.batching.seeds > 0:
        _seed_np(solver, task, lim, qi)
    return qi


def _lim_np_dtype(lim: JointLimits) -> Any:
    """The numpy dtype of the limits' (the model's) dtype."""
    return np.float32 if lim.dtype == torch.float32 else np.float64


# The uniform restarts of initial_configs: a function of the limits, the seed and the shape
# only (a fresh generator per call), so they are drawn once; JointLimits are immutable.
_UNIFORM: weakref.WeakKeyDictionary[JointLimits, dict[tuple[int, int, int], np.ndarray]] = (
    weakref.WeakKeyDictionary()
)


def _uniform_restarts(lim: JointLimits, n: int, big_r: int, seed: int) -> np.ndarray:
    """``(n, R, d)`` read-only: ``lim.sample((n, R), Generator().manual_seed(seed))``."""
    per = _UNIFORM.setdefault(lim, {})
    key = (seed, n, big_r)
    hit = per.get(key)
    if hit is None:
        if len(per) >= 16:  # many shapes: keep the cache small
            per.clear()
        gen = torch.Generator(device=lim.device)
        gen.manual_seed(int(seed))
        hit = per[key] = lim.sample((n, big_r), gen).cpu().numpy()
        hit.setflags(write=False)
    return hit


def _seed_np(solver: Any, task: Task, lim: JointLimits, qi: np.ndarray) -> None:
    """:func:`~kbmap_torch.ik._seeds.seed_restarts` on ``qi (N, R, d)`` in numpy (same bank,
    same count, same feature cost ``||a - b||² - ||a||²`` in the model's dtype, nearest first)."""
    q_b, f_b = _bank(solver, lim, solver.batching.seeds)
    count = min(solver.batching.seeded_restarts, qi.shape[1], q_b.shape[0])
    if count <= 0:  # no seeds asked, or the model is not finite anywhere in the bank
        return
    w = task.weight
    wkey = (task.k, tuple(w.tolist()))
    # numpy copies of the bank (scaled outputs, their squared norms, configurations), cached on
    # the solver beside the bank: valid while the bank is the same tensor (a rebuilt bank is a
    # new one) and the task's weights are the same
    hit = getattr(solver, "_seed_bank_np", None)
    if hit is None or hit[0] is not q_b or hit[1] != wkey:
        sw = w.sqrt()
        b = f_b[:, : task.k] * sw
        hit = (q_b, wkey, b.numpy(), (b * b).sum(-1).numpy(), q_b.numpy())
        solver._seed_bank_np = hit
    _, _, b_np, bb_np, qb_np = hit
    one = task.one  # one CPU target: its floats (task.y stays unbuilt)
    y = np.array([one[0]], dtype=_lim_np_dtype(lim)) if one is not None else task.y.numpy()
    a = y * np.sqrt(w.numpy())  # (N, k)
    if a.size * b_np.shape[0] < _NUMPY_GEMM_MACS:
        ab = a @ b_np.T
    else:  # above OpenBLAS's single-thread limit: torch's GEMM (follows set_num_threads)
        ab = (torch.from_numpy(a) @ torch.from_numpy(b_np).T).numpy()
    dist = bb_np[None] - 2.0 * ab.astype(bb_np.dtype)
    if qi.shape[1] > count:
        qi[:, count:] = qi[:, :-count].copy()
    if count == 1:
        qi[:, 0] = qb_np[dist.argmin(axis=-1)]
    else:  # the count nearest, nearest first (topk's order; a stable sort breaks ties by index)
        near = np.argpartition(dist, count - 1, axis=-1)[:, :count]
        order = np.take_along_axis(dist, near, axis=-1).argsort(axis=-1, kind="stable")
        qi[:, :count] = qb_np[np.take_along_axis(near, order, axis=-1)]


def _solve_np(solver: Any, prob: _NpProblem, task: Task, qi: np.ndarray, warm: bool) -> IKResult:
    """:func:`solve_small_lean` on the restart table ``qi (n, R, d)`` (the model's dtype)."""
    n, big_r, d = qi.shape
    out = np.array(qi)
    loops = failures = 0
    todo = None
    r0 = 0
    if warm:
        if n == 1:
            memo = _memo(prob)
            q, conv, it, fl, f0 = _np_lean_one(solver, prob, qi[:, 0], memo)
            out[:, 0] = q
            if conv[0]:  # the other restarts never ran: no evaluation left (_finish_warm)
                exact = _finish_warm(prob, f0, out[0, 1:], memo)
                return _finish_one(solver, prob, task, out, it, fl, True, exact)
        else:
            q, conv, it, fl = _np_lean(solver, prob, qi[:, 0], prob.y, prob.rot, 1)
        out[:, 0] = q
        loops, failures, r0 = it, fl, 1
        if big_r == 1 or bool(conv.all()):
            return _finish_np(solver, prob, task, out, loops, failures, warm)
        todo = np.flatnonzero(~conv)
    per = big_r - r0
    rows = qi[:, r0:] if todo is None else qi[todo, r0:]
    y = prob.y if todo is None else prob.y[todo]
    rot = prob.rot if (prob.rot is None or todo is None) else prob.rot[todo]
    if per > 1:
        y = np.repeat(y, per, axis=0)
        rot = np.repeat(rot, per, axis=0) if rot is not None else None
    q, _, it, fl = _np_lean(solver, prob, rows.reshape(-1, d), y, rot, per)
    q = q.reshape(rows.shape[0], per, d)
    if todo is None:
        out[:, r0:] = q
    else:
        out[todo, r0:] = q
    return _finish_np(solver, prob, task, out, loops + it, failures + fl, warm)


def _finish_np(
    solver: Any,
    prob: _NpProblem,
    task: Task,
    q_all: np.ndarray,
    iterations: int,
    failures: int,
    prefer_first: bool,
) -> IKResult:
    """:func:`~kbmap_torch.ik._common.finish` (no objective) on ``q_all (n, R, d)`` in numpy,
    in the model's dtype as there: exact errors of every restart (three Newton-Schulz steps;
    SVD where they did not converge), the best restart (a converged warm start wins with
    ``prefer_first``); one target: :func:`_finish_one`."""
    n, big_r, d = q_all.shape
    if n == 1:
        return _finish_one(solver, prob, task, q_all, iterations, failures, prefer_first)
    dt = prob.dtype
    pos_tol, rot_tol = solver.pos_tol, solver.rot_tol
    f, _ = prob.ev.evaluate(q_all.reshape(-1, d), prob.net, False)
    f3 = f.reshape(n, big_r, -1)  # rows are target-major: the targets broadcast over restarts
    e_p = f3[:, :, :3] - prob.y[:, None, :3]
    ep = np.sqrt((e_p * e_p).sum(axis=-1))  # (n, R)
    if prob.rot is None:
        er = np.zeros_like(ep)
    else:
        r = _exact_outputs(prob, f)[:, 3:12]  # polar factors (SVD where they did not converge)
        diff = r.reshape(n, big_r, 9) - prob.rot.reshape(n, 1, 9)
        dist = np.sqrt((diff * diff).sum(axis=-1))
        er = (2.0 * np.arcsin(np.minimum(dist / math.sqrt(8.0), 1.0))).astype(dt)
    b = tuple(task.batch)
    conv = (ep <= pos_tol) & (er <= rot_tol)
    # (NaN / tol and the maximum of NaN raise no floating-point warning: no errstate needed)
    score = np.maximum(ep / pos_tol, er / rot_tol) if task.pose else ep / pos_tol
    score = np.where(np.isnan(score), math.inf, score)
    best = score.argmin(axis=1)
    if prefer_first:
        best = np.where(conv[:, 0], 0, best)
    rows = np.arange(n)

    def t(a: np.ndarray, shape: tuple[int, ...]) -> Tensor:
        return torch.from_numpy(np.ascontiguousarray(a).reshape(shape))

    return IKResult(
        q=t(q_all[rows, best], b + (d,)),
        converged=t(conv[rows, best], b),
        err_pos=t(ep[rows, best], b),
        err_rot=t(er[rows, best], b),
        iterations=int(iterations),
        q_all=t(q_all, b + (big_r, d)),
        err_pos_all=t(ep, b + (big_r,)),
        err_rot_all=t(er, b + (big_r,)),
        converged_all=t(conv, b + (big_r,)),
        linear_solve_failures=int(failures),
    )


_INV_SQRT8 = 1.0 / math.sqrt(8.0)


def _exact_outputs(prob: _NpProblem, f: np.ndarray) -> np.ndarray:
    """What :func:`~kbmap_torch.ik._common.finish` measures errors on, from model values
    ``f (m, out)``: ``(m, out)`` with the rotation blocks of a pose model replaced by their
    polar factors (three Newton-Schulz steps; the SVD projection where they did not converge:
    off orthonormal beyond ``1e3 eps`` or ``det <= 0``)."""
    m_rows = f.shape[0]
    if f.shape[1] < 12:
        return f
    m = f[:, 3:12].reshape(m_rows, 3, 3)
    r = so3.polar_newton_schulz_np(m, iterations=3)
    off = np.abs(r.swapaxes(-1, -2) @ r - prob.eye3).reshape(m_rows, 9).max(axis=1)
    tol = 1e3 * prob.eps
    bad = [
        i
        for i, (o, det) in enumerate(zip(off.tolist(), _det3(r).tolist(), strict=True))
        if not (o <= tol and det > 0)
    ]
    if bad:  # far from orthonormal: the SVD projection (torch, as in finish)
        r = r.copy()
        r[bad] = so3.project(torch.from_numpy(np.ascontiguousarray(m[bad]))).numpy()
    out = f.copy()
    out[:, 3:12] = r.reshape(m_rows, 9)
    return out


def _exact_output_one(prob: _NpProblem, f: np.ndarray) -> list[float]:
    """:func:`_exact_outputs` of one row ``f (out,)`` on Python floats (float64 arithmetic):
    the same three Newton-Schulz steps and the same test (the SVD projection otherwise)."""
    fl = f.tolist()
    if len(fl) < 12:
        return fl
    r = so3.polar_newton_schulz_one(fl[3:12], 3)
    a, b, c, d, e, g, h, i, j = r
    off = max(
        abs(a * a + d * d + h * h - 1.0),
        abs(b * b + e * e + i * i - 1.0),
        abs(c * c + g * g + j * j - 1.0),
        abs(a * b + d * e + h * i),
        abs(a * c + d * g + h * j),
        abs(b * c + e * g + i * j),
    )  # fmt: skip  (max |RᵀR - I|; NaN fails the test below)
    det = a * (e * j - g * i) - b * (d * j - g * h) + c * (d * i - e * h)
    if not (off <= 1e3 * prob.eps and det > 0):
        m = np.ascontiguousarray(f[3:12].reshape(1, 3, 3))
        r = so3.project(torch.from_numpy(m)).reshape(9).tolist()
    return fl[:3] + r + fl[12:]


class _Memo:
    """What the last warm-started one-target solve on one evaluator computed, for the next
    (a tracking step): ``last = (q bytes, f, Jᵀ)``, the model's value and transposed
    Jacobian at its result, and ``rest = (rows bytes, outputs)``, the exact outputs of the
    restarts that never ran. Valid while the control net is *bitwise* what it was: ``g``,
    a full copy, is compared with it at every call (:func:`_memo`), so every write to the
    model is seen, also through ``.data``; the same values either way (the same
    computation on the same inputs)."""

    __slots__ = ("ev", "g", "last", "rest")

    def __init__(self, ev: Any, g: np.ndarray) -> None:
        self.ev = weakref.ref(ev)
        self.g = g.copy()
        self.last: tuple[bytes, np.ndarray, np.ndarray] | None = None
        self.rest: tuple[bytes, np.ndarray] | None = None


_MEMO: dict[int, _Memo] = {}
_MEMO_MAX_NET = 1 << 19  # larger control nets: no memo (the copy and the comparison grow)


def _same_bits(a: np.ndarray, b: np.ndarray) -> bool:
    """Whether two arrays of one dtype are bitwise equal (compared as 8-byte words: half
    the elements of a float32 comparison; NaN payloads and the sign of zero count)."""
    if a.shape != b.shape or a.dtype != b.dtype:
        return False
    a, b = a.reshape(-1), b.reshape(-1)  # (a view when contiguous)
    if a.nbytes % 8 == 0 and a.flags.c_contiguous and b.flags.c_contiguous:
        return bool(np.array_equal(a.view(np.uint64), b.view(np.uint64)))
    word = {1: np.uint8, 2: np.uint16, 4: np.uint32}.get(a.itemsize, np.uint64)
    return bool(np.array_equal(a.view(word), b.view(word)))


def _memo(prob: _NpProblem) -> _Memo | None:
    """The evaluator's :class:`_Memo`, emptied if the control net changed since (one full
    comparison: ~4 µs for a 7-joint pose model, against ~25 µs for one evaluation)."""
    g = prob.g
    if g.size > _MEMO_MAX_NET:
        return None
    key = id(prob.ev)
    m = _MEMO.get(key)
    if m is None or m.ev() is not prob.ev or not _same_bits(m.g, g):
        if m is None and len(_MEMO) >= 4:
            _MEMO.clear()
        m = _MEMO[key] = _Memo(prob.ev, g)
    return m


def _finish_warm(
    prob: _NpProblem, f0: np.ndarray, rest: np.ndarray, memo: _Memo | None
) -> np.ndarray:
    """:func:`_exact_outputs` ``(R, out)`` of one target's restarts after its warm start
    converged: row 0 from the loop's last evaluation ``f0 (out,)`` (the model's value at the
    returned ``q``, :func:`_exact_output_one`), rows ``rest (R - 1, d)`` — restarts that never
    ran, so their initial values, the same uniform draw at every call — evaluated as
    :func:`_finish_one` would, or taken from the ``memo`` when ``rest`` is bitwise the same."""
    row0 = _exact_output_one(prob, f0)
    rb = rest.tobytes()
    hit = memo.rest if memo is not None else None
    if hit is not None and hit[0] == rb:
        x_rest = hit[1]
    elif rest.shape[0] == 0:  # one restart: the warm start alone
        x_rest = np.empty((0, len(row0)), dtype=prob.dtype)
    else:
        f, _ = prob.ev.evaluate(rest, prob.net, False)
        x_rest = _exact_outputs(prob, f)
        if memo is not None:
            memo.rest = (rb, x_rest)
    out = np.empty((rest.shape[0] + 1, len(row0)), dtype=prob.dtype)
    out[0] = row0
    out[1:] = x_rest
    return out


def _finish_one(
    solver: Any,
    prob: _NpProblem,
    task: Task,
    q_all: np.ndarray,
    iterations: int,
    failures: int,
    prefer_first: bool,
    exact: np.ndarray | None = None,
) -> IKResult:
    """:func:`_finish_np` for one target, ``q_all (1, R, d)``: the same exact errors of every
    restart (one value-only evaluation of the ``R`` rows and :func:`_exact_outputs`, unless
    ``exact`` gives them), the tests, the geodesic angle and the choice of the best restart
    on Python floats (a NaN error never converges and scores as inf; ties go to the first)."""
    _, big_r, d = q_all.shape
    dt = prob.dtype
    pos_tol, rot_tol = solver.pos_tol, solver.rot_tol
    if exact is None:
        f, _ = prob.ev.evaluate(q_all[0], prob.net, False)  # (R, out)
        exact = _exact_outputs(prob, f)
    if prob.rot is None:
        diff = exact[:, :3] - prob.y[:, :3]
        ep = np.sqrt((diff * diff).sum(axis=1))  # (R,) in the model's dtype
        er = np.zeros_like(ep)
        epl, erl = ep.tolist(), [0.0] * big_r
    else:  # [p - p*, R̂ - R*] at once
        diff = exact - prob.y
        diff *= diff
        ep = np.sqrt(diff[:, :3].sum(axis=1))  # (R,) in the model's dtype
        dist = np.sqrt(diff[:, 3:].sum(axis=1)).tolist()
        # 2 asin(||R̂ - R*||_F / √8) (geodesic_angle), rounded to the model's dtype as there
        er = np.array([2.0 * math.asin(min(v * _INV_SQRT8, 1.0)) for v in dist], dtype=dt)
        epl, erl = ep.tolist(), er.tolist()
    convl = [a <= pos_tol and c <= rot_tol for a, c in zip(epl, erl, strict=True)]
    if prefer_first and convl[0]:
        k = 0
    else:  # the smallest score, a NaN error scoring inf, the first of ties (finish's argmin)
        sc = [
            max(a / pos_tol, c / rot_tol) if (a == a and c == c) else math.inf
            for a, c in zip(epl, erl, strict=True)
        ]
        k = sc.index(min(sc))
    conv = np.array(convl)
    b = tuple(task.batch)
    # copies (as finish's gathers: q shares no memory with q_all); slices k : k + 1 stay
    # arrays (from_numpy takes no numpy scalar)
    return IKResult(
        q=torch.from_numpy(q_all[0, k].reshape(b + (d,)).copy()),
        converged=torch.from_numpy(conv[k : k + 1].reshape(b).copy()),
        err_pos=torch.from_numpy(ep[k : k + 1].reshape(b).copy()),
        err_rot=torch.from_numpy(er[k : k + 1].reshape(b).copy()),
        iterations=int(iterations),
        q_all=torch.from_numpy(q_all.reshape(b + (big_r, d))),
        err_pos_all=torch.from_numpy(ep.reshape(b + (big_r,))),
        err_rot_all=torch.from_numpy(er.reshape(b + (big_r,))),
        converged_all=torch.from_numpy(conv.reshape(b + (big_r,))),
        linear_solve_failures=int(failures),
    )


def _np_lean_one(
    solver: Any, prob: _NpProblem, q: np.ndarray, memo: _Memo | None = None
) -> tuple[np.ndarray, np.ndarray, int, int, np.ndarray]:
    """:func:`_lean_one` in numpy: one row ``q (1, d)`` of target 0 (a tracking step's warm
    start); damping, counters, errors, cost and the acceptance test are Python scalars, the
    state is replaced, not masked (:meth:`_NpProblem.terms_one`). Returns ``(q (1, d),
    converged (1,), iterations, failures, f (out,))`` with ``f`` the model's value at ``q``.
    With a ``memo``, a start bitwise equal to the last call's result (a tracking step's
    ``q0``) takes its value and Jacobian from there, and the result's are left there."""
    dmp, stop = solver.damping, solver.stopping
    pos_tol, rot_tol = solver.pos_tol, solver.rot_tol
    max_it, patience, stall_tol = stop.max_iterations, stop.stall_patience, stop.stall_tol
    lam_max, dec, inc, floor0 = dmp.maximum, dmp.decrease, dmp.increase, dmp.floor
    rel_floor, lam_min = dmp.floors(prob.eps)
    w = prob.w
    q = q[0]
    d1 = q.shape[0] + 1
    conv = False
    it = fails = 0
    with np.errstate(all="ignore"):
        last = memo.last if memo is not None else None
        if last is not None and last[0] == q.tobytes():
            e, je, ep, er, cost, f, jt = prob.residual_one(last[1], last[2])
        else:
            e, je, ep, er, cost, f, jt = prob.terms_one(q)
        if cost < math.inf:  # else: a non-finite start gives up at once (NaN compares False)
            lam, stall = dmp.initial, 0
            at_bound = prob.on_bound(q)
            while True:
                if ep <= pos_tol and er <= rot_tol:
                    conv = True
                    break
                if it >= max_it or lam > lam_max or stall >= patience:
                    break
                jw = je * w
                a_mat = jw.dot(je.T)  # JᵀWJ (d, d)
                g = jw.dot(e)  # JᵀWe (d,)
                dv = a_mat.reshape(-1)[::d1]  # a writable view of the diagonal
                dv += dv * lam + (floor0 + rel_floor * max(dv.tolist()))
                dq = _solve_nan(a_mat, g)  # NaN: a failed solve
                ok = all(map(math.isfinite, dq.tolist()))
                if ok and at_bound:
                    held = ((q <= prob.lo_b) & (dq < 0)) | ((q >= prob.hi_b) & (dq > 0))
                    if held.any():
                        free = (~held).astype(q.dtype)
                        h_r = a_mat * (free[:, None] * free[None, :])
                        h_r.reshape(-1)[::d1] += 1.0 - free
                        dq = _solve_nan(h_r, g * free) * free
                        ok = bool(np.isfinite(dq).all())
                it += 1
                if not ok:
                    fails += 1
                    lam, stall = lam * inc, stall + 1  # a rejected step
                    continue
                q_try = prob.project_one(q + dq)
                e_t, je_t, ep_t, er_t, cost_t, f_t, jt_t = prob.terms_one(q_try)
                if cost_t < cost:
                    rel = (cost - cost_t) / cost
                    q, e, je, ep, er, cost, f, jt = q_try, e_t, je_t, ep_t, er_t, cost_t, f_t, jt_t
                    lam = max(lam * dec, lam_min)
                    stall = stall + 1 if rel < stall_tol else 0
                    at_bound = prob.on_bound(q)
                else:
                    lam, stall = lam * inc, stall + 1
    if memo is not None:  # (f and jt are never written to: kept as they are)
        memo.last = (q.tobytes(), f, jt)
    return q[None], np.array([conv]), it + 1, fails, f


def _np_lean(
    solver: Any,
    prob: _NpProblem,
    q: np.ndarray,
    y: np.ndarray,
    rot: np.ndarray | None,
    per: int,
) -> tuple[np.ndarray, np.ndarray, int, int]:
    """:func:`_lean` in numpy: rows ``q (t·per, d)`` (the model's dtype), target-major, with
    their targets' ``y``/``rot``. Returns ``(q, converged per target (t,), iterations,
    failures)``."""
    dmp, stop = solver.damping, solver.stopping
    pos_tol, rot_tol = solver.pos_tol, solver.rot_tol
    m, d = q.shape
    t_n = m // per
    pose = rot is not None
    rel_floor, lam_min = dmp.floors(np.finfo(prob.dtype).eps)
    with np.errstate(all="ignore"):  # NaN / inf are handled by the masks, as in torch
        e, je, ep, er, cost = prob.terms(q, y, rot)
        live = cost < math.inf  # a non-finite start gives up at once (NaN compares False)
        lam = np.full(m, dmp.initial, dtype=q.dtype)
        stall = np.zeros(m, dtype=np.int64)
        fails = 0
        conv_t = np.zeros(t_n, dtype=bool)
        it = 0
        while True:
            conv = (ep <= pos_tol) & live
            if pose:
                conv &= er <= rot_tol
            if it >= stop.max_iterations:
                go = np.zeros_like(live)
            else:
                go = live & ~conv & (lam <= dmp.maximum) & (stall < stop.stall_patience)
            if per == 1:
                conv_t |= conv
                live = go
            elif t_n == 1:  # one target (a cold call): it is done when any row converged
                if conv.any():
                    conv_t[0] = True
                    break
                live = go
            else:
                conv_t |= conv.reshape(t_n, per).any(axis=1)
                live = (go.reshape(t_n, per) & ~conv_t[:, None]).reshape(m)
            if not live.any():
                break
            # ---- the damped step (as _dls._damped_step)
            dq, ok = _np_damped_step(prob, q, e, je, lam, dmp.floor, rel_floor)
            accept = live
            if not ok.all():  # a failed solve: a rejected step (counted on live rows)
                fails += int((~ok & live).sum())
                dq = np.where(ok[:, None], dq, 0.0)
                accept = accept & ok
            q_try = prob.project(q + dq)
            e_t, je_t, ep_t, er_t, cost_t = prob.terms(q_try, y, rot)
            accept = accept & (cost_t < cost)
            rel = (cost - cost_t) / cost
            q, e, je, ep, er, cost = _np_accept(
                accept, (q, e, je, ep, er, cost), (q_try, e_t, je_t, ep_t, er_t, cost_t)
            )
            lam = np.where(accept, np.maximum(lam * dmp.decrease, lam_min), lam * dmp.increase)
            stall = np.where(~accept | (rel < stop.stall_tol), stall + 1, 0)
            it += 1
    return q, conv_t, it + 1, fails
