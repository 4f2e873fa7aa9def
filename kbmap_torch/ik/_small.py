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

A warm start ``q0`` runs alone first (one row per target); a target's other restarts are
launched only if its warm start gave up. A tracking step whose ``q0`` converges costs one row's
iterations, and the warm start is returned (as by the general loop: a converged restart 0
wins).
"""

from __future__ import annotations

import math
from typing import Any

import torch
from torch import Tensor

from ._common import JointLimits, Task, pose_step_terms
from ._model import evaluate

__all__ = ["run_small"]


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
    rel_floor = 100.0 * torch.finfo(q.dtype).eps
    lam_min = max(dmp.minimum, rel_floor)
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
    rel_floor = 100.0 * torch.finfo(q.dtype).eps
    lam_min = max(dmp.minimum, rel_floor)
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
