r"""Damped-least-squares (Levenberg-Marquardt) IK on a learned or true forward model.

The paper's third way to use a KB-Map (Introduction; Appendix IV gives the Jacobian): invert
the learned model numerically. Every running target/restart pair is one row (*slot*) of a
single batch; the small ``d x d`` systems are solved batched.

Cost per iteration on ``m`` slots: one ``forward_and_jacobian`` of the model on ``(m, d)``,
one batched ``d x d`` solve (LU, or ``LDLᵀ`` batch-last for large batches: ``_ldl.py``), a
second one for the slots with a joint held on a bound, and ``O(m k d²)`` elementwise work
(``k = 3`` or ``6`` residual rows); within an iteration no host synchronisation and no
data-dependent shape (finished slots are masked).

The restart schedule (:meth:`_Context.reschedule`, :meth:`_Context.top_up`) runs on the host
between iterations: every iteration on the CPU, where an operator returns when its work is done
and a look at the batch costs a few µs (less than one row of an iteration), else every
:attr:`Batching.compact_every` iterations. It drops the dead slots once a few dozen have
gathered, and gives every target still running ``max(parallel_restarts, fill_batch //
running)`` slots, launching its next restarts in order: two per target while most targets
run, then, as targets converge, the remaining hard ones side by side so that the batch keeps
about ``fill_batch`` rows (an iteration costs a fixed ~1 ms plus ~5 µs a row: panda pose,
float32, one thread). Once every restart is launched and at most 32 rows are live, a CPU
``KBMapLayer`` finishes in numpy (:func:`_np_tail`: the same iterations at ~0.1-0.4 ms each).

Measured (``scripts/bench_ik.py`` protocol, panda, 1000 pose targets, learned float32 model,
16 restarts, one thread; A/B in one process against the schedule it replaced -- two slots
per target reloading in place, checks every 4 iterations, all remaining restarts at once below
256 live rows, the whole table evaluated in ``finish``): 0.69-0.78x the time over three
restart seeds, the same success per seed; iiwa14 0.72x, position targets 0.72-0.75x.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import torch
from torch import Tensor

from .._small_eval import SMALL_NUMPY_BATCH
from ._common import (
    Cached,
    IKResult,
    JointLimits,
    Task,
    TaskMixin,
    check_model,
    check_positive_int,
    check_seed,
    check_tolerances,
    finish,
    initial_configs,
    pose_step_terms,
)
from ._ldl import BATCH_LAST_ROWS, gauss_newton_terms, ldl_solve
from ._model import evaluate
from ._options import Batching, Damping, Stopping
from ._seeds import restart_outputs, seed_restarts
from ._small import (
    _np_accept,
    _np_damped_step,
    _NpProblem,
    _numpy_route,
    run_small,
    solve_small_lean,
)
from ._surrogate import tt_twin

__all__ = ["DampedLeastSquaresIK"]


class DampedLeastSquaresIK(TaskMixin):
    r"""Batched Levenberg-Marquardt IK with adaptive damping, restarts and joint limits.

    Residual and Jacobian per target and restart. Position targets: ``r = p* - p(q)`` (3
    rows) and ``J = ∂p/∂q``. Pose targets on a 12-output model ``f = [p, vec(R)]``: the
    geometric residual ``r = [p* - p; log(R* R̂ᵀ)]`` (6 rows; ``R̂`` the model rotation block
    projected onto SO(3), ``log`` the rotation vector) with ``J = [∂p/∂q; ω]``, where the
    model's angular-velocity Jacobian comes from its 12-feature Jacobian by
    ``[ω_k]× = skew((∂R/∂q_k) R̂ᵀ)`` (exact for a rigid chain, ``∂R/∂q_k = [ω_k]× R``). So
    ``rᵀWr = w_p ||Δp||² + w_o φ²`` with φ the geodesic rotation error, the quantity reported
    and tested; unlike the chordal ``||R* - R||_F`` its gradient does not vanish at φ = π.
    With ``W = diag(w_p·1₃, w_o·1₃)`` one iteration is

    .. code-block:: text

        A   = Jᵀ W J,   g = Jᵀ W r
        Δq  = (A + λ diag(A) + μ I)⁻¹ g        (batched torch.linalg.solve_ex, info checked)
        active set: joints on a bound with Δq pointing outward are held, Δq re-solved
        q'  = Π(q + Δq)                        (wrap continuous joints, clamp the others)
        accept if  r(q')ᵀ W r(q') < r(q)ᵀ W r(q):  q ← q',  λ ← max(λ · λ_down, λ_min)
        else:                                               λ ← λ · λ_up

    so the damping ``λ`` adapts per target and restart (see :class:`~kbmap_torch.ik.Damping`;
    Marquardt's scaling ``diag(A)`` makes it unit-free, ``μ`` keeps the system definite when a
    joint has no effect, also in float32). A failed solve (non-zero ``info`` or a non-finite
    step) counts as a rejected step and in :attr:`IKResult.linear_solve_failures`; non-finite
    model outputs are rejected too, so no NaN ever reaches ``q``. One
    ``forward_and_jacobian`` call per iteration serves both the acceptance test at ``q'`` and
    the next step.

    Convergence: ``err_pos <= pos_tol`` (metres) and ``err_rot <= rot_tol`` (radians, the
    geodesic angle between the target rotation and the model rotation projected onto SO(3)).
    A target stops as soon as any of its restarts converged; a restart gives up by the rules
    of :class:`~kbmap_torch.ik.Stopping` and the target's next restart takes its slot.
    :attr:`Batching.parallel_restarts` restarts per target run at the same time (slot ``j``
    of a target runs its restarts ``j, j + c, j + 2c, ...``); a problem of at most
    :attr:`Batching.fill_batch` rows (one target with 8 restarts, say) runs all its restarts
    at once, and so does a large one once fewer rows than that remain.

    Args:
        model: an :class:`~kbmap_torch.ik.IKModel` (3 or 12 outputs), e.g. a ``KBMapLayer``
            or a :class:`~kbmap_torch.ik.ChainModel`. The solver works in the model's dtype
            and on its device, read at every :meth:`solve` (``model.double()`` or
            ``model.to(device)`` after construction is fine).
        joint_limits: ``(lower, upper)`` ``(d,)`` tensors, a ``(d, 2)`` tensor, or anything
            with ``.lower``/``.upper`` (a Robot). See :class:`~kbmap_torch.ik.JointLimits` for
            continuous joints.
        num_restarts: restarts ``R`` per target, drawn uniformly in the limits from a
            ``torch.Generator`` seeded with ``seed`` at every :meth:`solve` call; without a
            warm start the first ones begin at the nearest configurations of a seed bank
            (:attr:`Batching.seeds <kbmap_torch.ik.Batching.seeds>`,
            :attr:`Batching.seeded_restarts <kbmap_torch.ik.Batching.seeded_restarts>`).
        pos_tol: position tolerance (metres, model units).
        rot_tol: rotation tolerance (radians).
        seed: restart seed, an int in ``[0, 2⁶⁴)``.
        position_weight: ``w_p``.
        orientation_weight: ``w_o`` (pose targets only; must be > 0 for them).
        joint_types: per-joint types overriding ``model.joint_types`` (for wrapping).
        damping: the damping schedule (:class:`~kbmap_torch.ik.Damping`).
        stopping: when a restart gives up (:class:`~kbmap_torch.ik.Stopping`).
        batching: how restarts share the batch (:class:`~kbmap_torch.ik.Batching`).
        surrogate: ``"auto"`` (default): a problem too large for the small-problem path, on a
            dense :class:`~kbmap_torch.KBMapLayer` of at least ``3^5`` control points,
            iterates on the model's tensor-train twin when the twin reproduces the model to
            within 1 % of the tolerances on probe configurations (exact for a rigid chain's
            KB-Map; a fit to noisy data keeps the dense model); every restart that ran is then
            checked on the model itself (one that never ran, because its target had converged,
            on the twin, or on the model if the twin puts it near convergence), so what is
            reported converged is converged on ``model``. See
            ``kbmap_torch/ik/_surrogate.py``. ``"none"``: always iterate on ``model``.
    """

    def __init__(
        self,
        model: Any,
        *,
        joint_limits: Any,
        num_restarts: int = 8,
        pos_tol: float = 1e-3,
        rot_tol: float = 1e-2,
        seed: int = 0,
        position_weight: float = 1.0,
        orientation_weight: float = 1.0,
        joint_types: Any = None,
        damping: Damping | None = None,
        stopping: Stopping | None = None,
        batching: Batching | None = None,
        surrogate: str = "auto",
    ) -> None:
        self.n_joints, self.out_features = check_model(model)
        if surrogate not in ("auto", "none"):
            raise ValueError(f"surrogate must be 'auto' or 'none', got {surrogate!r}")
        self.surrogate = surrogate
        self.model = model
        self._init_limits(joint_limits, joint_types)
        self.num_restarts = check_positive_int(num_restarts, "num_restarts")
        check_tolerances(pos_tol, rot_tol)
        self.pos_tol, self.rot_tol = float(pos_tol), float(rot_tol)
        self.seed = check_seed(seed)
        self.position_weight = float(position_weight)
        self.orientation_weight = float(orientation_weight)
        self.damping = _option(damping, Damping, "damping")
        self.stopping = _option(stopping, Stopping, "stopping")
        self.batching = _option(batching, Batching, "batching")

    def __repr__(self) -> str:
        return (
            f"DampedLeastSquaresIK(n_joints={self.n_joints}, out_features={self.out_features}, "
            f"num_restarts={self.num_restarts}, pos_tol={self.pos_tol}, rot_tol={self.rot_tol}, "
            f"dtype={self.dtype}, {self.damping}, {self.stopping}, {self.batching}, "
            f"surrogate={self.surrogate!r})"
        )

    def solve(self, targets: Any, q0: Any = None, *, differentiable: bool = False) -> IKResult:
        """Solve IK for a batch of targets.

        Args:
            targets: ``(..., 3)`` positions, or ``(..., 4, 4)`` poses for a 12-output model (a
                pytorch-kinematics ``Transform3d`` works too; the bottom row must be
                ``[0, 0, 0, 1]``). A 12-output model given positions solves position-only.
            q0: optional ``(..., d)`` warm start, used as the first restart of each target
                (projected into the limits); returned when it converges.
            differentiable: return ``q`` differentiable w.r.t. ``targets`` (and the model's
                parameters) by the implicit function theorem; see
                :func:`~kbmap_torch.ik.differentiable_ik` (targets that did not converge get
                a zero derivative, with a warning).

        Returns:
            An :class:`~kbmap_torch.ik.IKResult`. Runs under ``torch.no_grad()`` (unless
            ``differentiable``). Two identical calls give identical results.
        """
        if differentiable:
            from ._implicit import differentiable_ik

            return differentiable_ik(self, targets, q0)
        with torch.no_grad():
            task = self.task(targets)
            return self._solve(task, q0)

    # ------------------------------------------------------------------ the solver
    def _solve(self, task: Task, q0: Any) -> IKResult:
        n, big_r = task.n, self.num_restarts
        lim = self.limits
        small = n > 0 and n * big_r <= self.batching.small_rows
        if small:  # the numpy route (a CPU KBMapLayer): restarts, seed, loop and finish
            res = solve_small_lean(self, task, lim, q0)
            if res is not None:
                return res
        q_init = initial_configs(lim, n, big_r, self.seed, q0, task.batch)
        seeded = 0
        if q0 is None:
            seeded = seed_restarts(
                self, task, lim, q_init, self.batching.seeds, self.batching.seeded_restarts
            )
        q_all = q_init.clone()
        loops = 0
        failures = torch.zeros((), dtype=torch.long, device=q_init.device)
        twin: Any = None
        ran: Tensor | None = None
        cached: Cached | None = None
        if small:
            loops, fl = run_small(self, task, lim, q_init, q_all, warm=q0 is not None)
            failures += fl
        elif n:
            chk = (
                tt_twin(self.model, lim, self.pos_tol, self.rot_tol, task.pose)
                if self.surrogate == "auto"
                else None
            )
            if chk is None:
                loops, ran = self._run(task, lim, q_init, q_all, failures, self.model, 0.0, 0.0)
            else:
                twin = chk.twin
                margin = (2.0 * chk.pos_diff, 2.0 * chk.rot_diff)
                loops, ran = self._run(
                    task, lim, q_init, q_all, failures, twin, *margin,
                    polar_steps=chk.polar_steps(self.rot_tol),
                )  # fmt: skip
            if not bool(ran.all()):  # restarts that never ran: their outputs, known beforehand
                ev = twin if twin is not None else self.model
                cached = restart_outputs(
                    self, lim, ev, n, big_r, seeded, q0 is not None, approx=twin is not None
                )
        return finish(
            self.model,
            task,
            q_all,
            pos_tol=self.pos_tol,
            rot_tol=self.rot_tol,
            iterations=loops,
            linear_solve_failures=int(failures),
            prefer_first=q0 is not None,
            twin=twin,
            ran=ran,
            cached=cached,
        )

    def _run(
        self,
        task: Task,
        lim: JointLimits,
        q_init: Tensor,
        q_all: Tensor,
        failures: Tensor,
        model: Any,
        pos_margin: float,
        rot_margin: float,
        polar_steps: int = 2,
    ) -> tuple[int, Tensor]:
        """The iterations on ``model`` (the solver's model or its TT twin, whose tolerances
        are reduced by the margins; ``polar_steps``: Newton-Schulz steps of its rotation
        block); writes every restart's final ``q`` into ``q_all``.
        Returns the iterations and which restarts were started ``(n R,)`` bool."""
        n, big_r, d = q_init.shape
        bt, stop = self.batching, self.stopping
        # On the CPU an operator returns when its work is done: looking at the batch costs a
        # few µs, less than one row of an iteration, so the batch is rescheduled every
        # iteration; elsewhere a look waits for the device and only every compact_every.
        small = n * big_r <= bt.fill_batch
        check_every = 1 if small or q_init.device.type == "cpu" else bt.compact_every
        ctx = _Context(self, task, lim, q_init, q_all)
        ctx.model = model
        ctx.pos_tol = self.pos_tol - pos_margin
        ctx.rot_tol = self.rot_tol - rot_margin
        ctx.polar_steps = polar_steps
        s = ctx.top_up(ctx.launch(*ctx.no_slots()))
        loops = 0
        max_loops = (stop.max_iterations + 1) * big_r
        while loops < max_loops and s.m:
            self._iterate(s, ctx, failures, first=loops == 0)
            loops += 1
            if loops % check_every:
                continue
            s = ctx.reschedule(s)
            if ctx.model is not self.model and s.m * self.model.num_control_points <= _DENSE_WORK:
                # Few rows left: the dense model costs less than the twin (whose evaluation has
                # a fixed cost of ~0.5 ms); the reduced tolerances are kept (conservative).
                ctx.model = self.model
            if not small and ctx.exhausted and _tail_on_numpy(s, ctx, self.model):
                # The last few rows of a large problem: the same iterations in numpy, where an
                # iteration costs ~0.1 ms against ~1 ms of torch operators (the tail of a batch
                # is a few hard targets running for tens of iterations).
                loops = _np_tail(self, s, ctx, failures, loops, max_loops)
                break
        ctx.q_all_flat.index_copy_(0, s.fi, s.q)
        return loops, ctx.ran

    def _iterate(self, s: _Slots, ctx: _Context, failures: Tensor, first: bool) -> None:
        """One damped Gauss-Newton iteration on every slot (fixed shapes, no host sync)."""
        lim, dmp = ctx.lim, self.damping
        if first:  # every slot is fresh: evaluate the initial configurations only
            ok = torch.ones_like(s.live)
            q_try = s.q
        else:
            dq, ok = _damped_step(s, ctx)
            failures += (~ok & ~s.fresh & s.live).sum()
            q_try = lim.project(s.q + dq)
        f_try, j_try = evaluate(ctx.model, q_try)
        e_try, je_try, ep_try, er_try = pose_step_terms(f_try, j_try, s.y, s.rot, ctx.polar_steps)
        cost_try = (e_try * e_try * ctx.w).sum(-1)
        # a NaN cost compares False: never accepted, so no NaN reaches q
        accept = ok & (cost_try < s.cost) & s.live
        rel = (s.cost - cost_try) / s.cost  # NaN for fresh slots (masked below)
        a1 = accept[:, None]
        s.q = torch.where(a1, q_try, s.q)
        s.e = torch.where(a1, e_try, s.e)
        s.je = torch.where(a1[:, :, None], je_try, s.je)
        s.ep = torch.where(accept, ep_try, s.ep)
        s.er = torch.where(accept, er_try, s.er)
        s.cost = torch.where(accept, cost_try, s.cost)
        lam = torch.where(
            accept, torch.clamp(s.lam * dmp.decrease, min=ctx.lam_min), s.lam * dmp.increase
        )
        s.lam = torch.where(s.fresh, dmp.initial, lam)
        slow = ~accept | (rel < self.stopping.stall_tol)
        s.stall = torch.where(slow & ~s.fresh, s.stall + 1, 0)
        s.it = s.it + (~s.fresh).long()
        # ---- convergence and giving up (a slot that ends stays dead until the next reschedule)
        conv = (s.ep <= ctx.pos_tol) & (s.er <= ctx.rot_tol) & s.live
        ctx.hits.index_add_(0, s.tidx, conv.to(ctx.hits.dtype))
        target_done = ctx.hits[s.tidx] > 0
        failed = ~conv & (
            (s.it >= self.stopping.max_iterations)
            | (s.lam > dmp.maximum)
            | (s.stall >= self.stopping.stall_patience)
            | (s.fresh & ~accept)  # the model is not finite at the restart's start
        )
        s.live = s.live & ~target_done & ~failed
        s.fresh = torch.zeros_like(s.fresh)


# rows x control points below which an iteration evaluates the dense model (a KBMapLayer: only
# a KBMapLayer has a twin) rather than its TT twin (measured, panda pose model, float32, one thread: forward + Jacobian of the twin ~0.5 ms
# nearly flat up to 150 rows, the dense model's 36 µs at 1 row, 195 µs at 38, 553 µs at 150)
_DENSE_WORK = 128 * 3**7


# the numpy tail (_np_tail) is used; a switch for the tests that compare it with the torch loop
_NUMPY_TAIL = True


def _tail_on_numpy(s: _Slots, ctx: _Context, model: Any) -> bool:
    """Whether the slots ``s`` (every restart launched) go to :func:`_np_tail`: at most
    ``SMALL_NUMPY_BATCH`` live rows, none fresh, on a CPU ``KBMapLayer`` (its numpy evaluator)."""
    if not _NUMPY_TAIL or ctx.model is not model:
        return False
    m_live = int(s.live.sum())
    return (
        0 < m_live <= SMALL_NUMPY_BATCH
        and _numpy_route(model, m_live)
        and not bool((s.fresh & s.live).any())
    )


def _np_tail(
    solver: DampedLeastSquaresIK, s: _Slots, ctx: _Context, failures: Tensor, loops: int,
    max_loops: int,
) -> int:  # fmt: skip
    """The iterations of :meth:`DampedLeastSquaresIK._iterate` on the live slots of ``s``, in
    numpy, to the end (every restart launched, none fresh): the same step, active set,
    acceptance test, damping, stall and stopping rules and the same tolerances; the model by
    its numpy evaluator (``_small.py``'s :class:`_NpProblem`, as the small-problem route).
    Writes the slots' state back into ``s`` (``q``, ``live``) and ``failures``; returns the
    iteration count. Tested against the torch loop (``tests/test_ik_schedule.py``)."""
    dmp, stop = solver.damping, solver.stopping
    keep = s.live.nonzero()[:, 0]
    prob = _NpProblem(solver.model, ctx.task, ctx.lim)
    dt = prob.dtype
    tidx = s.tidx[keep].numpy()
    uniq, t_loc = np.unique(tidx, return_inverse=True)
    y = prob.y[tidx]
    rot = prob.rot[tidx] if prob.rot is not None else None

    def arr(x: Tensor) -> np.ndarray:
        return x[keep].numpy().astype(dt) if x.is_floating_point() else x[keep].numpy().copy()

    q, e, je, ep, er, cost = (arr(x) for x in (s.q, s.e, s.je, s.ep, s.er, s.cost))
    lam, it, stall = arr(s.lam), arr(s.it), arr(s.stall)
    m, d = q.shape
    live = np.ones(m, dtype=bool)
    rows = np.arange(m)  # the rows still in the arrays, as rows of q_out
    q_out = q.copy()
    hits = np.zeros(uniq.shape[0], dtype=bool)
    fails = 0
    with np.errstate(all="ignore"):  # NaN / inf are handled by the masks, as in torch
        while loops < max_loops:
            dq, ok = _np_damped_step(prob, q, e, je, lam, ctx.floor, ctx.rel_floor)
            fails += int((~ok & live).sum())
            dq = np.where(ok[:, None], dq, 0.0).astype(dt)
            q_try = prob.project(q + dq)
            e_t, je_t, ep_t, er_t, cost_t = prob.terms(q_try, y, rot)
            accept = ok & (cost_t < cost) & live
            rel = (cost - cost_t) / cost
            q, e, je, ep, er, cost = _np_accept(
                accept, (q, e, je, ep, er, cost), (q_try, e_t, je_t, ep_t, er_t, cost_t)
            )
            lam = np.where(
                accept, np.maximum(lam * dmp.decrease, ctx.lam_min), lam * dmp.increase
            ).astype(dt)
            stall = np.where(~accept | (rel < stop.stall_tol), stall + 1, 0)
            it = it + 1
            loops += 1
            conv = (ep <= ctx.pos_tol) & (er <= ctx.rot_tol) & live
            hits[t_loc[conv]] = True
            failed = ~conv & (
                (it >= stop.max_iterations) | (lam > dmp.maximum) | (stall >= stop.stall_patience)
            )
            live = live & ~hits[t_loc] & ~failed
            if not live.all():  # drop the rows that ended (numpy indexing costs ~1 µs)
                q_out[rows] = q
                if not live.any():
                    break
                rows, q, e, je, ep, er, cost, lam, it, stall, t_loc, y = (
                    x[live] for x in (rows, q, e, je, ep, er, cost, lam, it, stall, t_loc, y)
                )
                rot = rot[live] if rot is not None else None
                live = live[live]
    q_out[rows] = q
    failures += fails
    s.q = s.q.index_copy(0, keep, torch.from_numpy(q_out))
    alive = np.zeros(m, dtype=bool)
    alive[rows[live]] = True
    s.live = s.live.index_copy(0, keep, torch.from_numpy(alive))
    return loops


def _damped_step(s: _Slots, ctx: _Context) -> tuple[Tensor, Tensor]:
    """``(Δq (m, d), ok (m,))``: the damped step with the active set (zero where not ok)."""
    if ctx.dual3:
        return _damped_step_dual3(s, ctx)
    if s.q.shape[0] >= BATCH_LAST_ROWS * max(1, s.q.element_size() // 4):
        return _damped_step_batch_last(s, ctx)
    lim = ctx.lim
    jw = s.je * ctx.w[:, None]
    a_mat = s.je.mT @ jw  # (m, d, d) JᵀWJ
    g = (jw.mT @ s.e[:, :, None])[:, :, 0]  # (m, d) JᵀWe = -½ ∇cost
    diag = a_mat.diagonal(dim1=-2, dim2=-1)
    floor = ctx.floor + ctx.rel_floor * diag.amax(dim=-1, keepdim=True)
    h = a_mat + torch.diag_embed(s.lam[:, None] * diag + floor)
    sol, info = torch.linalg.solve_ex(h, g[:, :, None])
    dq = sol[:, :, 0]
    ok = info == 0
    if lim.bounded:
        # Active set: a joint on a bound whose step points outward is held there and the step
        # re-solved for the other joints (clamping the full step stalls along the boundary).
        free = lim.free(s.q, dq)
        if s.q.device.type == "cpu":
            # Only the slots with a held joint: with nothing held the system
            # and the answer are the same. On the CPU the row selection costs no device wait.
            rows = (free < 1).any(-1).nonzero()[:, 0]
            if rows.numel():
                fr = free[rows]
                h_r = h[rows] * (fr[:, :, None] * fr[:, None, :]) + torch.diag_embed(1.0 - fr)
                sol_r, info_r = torch.linalg.solve_ex(h_r, (g[rows] * fr)[:, :, None])
                dq = dq.index_copy(0, rows, sol_r[:, :, 0] * fr)
                ok = ok.index_copy(0, rows, ok[rows] & (info_r == 0))
        else:  # every slot (fixed shapes, no host sync)
            h_r = h * (free[:, :, None] * free[:, None, :]) + torch.diag_embed(1.0 - free)
            sol_r, info_r = torch.linalg.solve_ex(h_r, (g * free)[:, :, None])
            ok = ok & (info_r == 0)
            dq = sol_r[:, :, 0] * free
    ok = ok & torch.isfinite(dq).all(dim=-1) & ~s.fresh
    return torch.where(ok[:, None], dq, 0.0), ok | s.fresh


def _damped_step_batch_last(s: _Slots, ctx: _Context) -> tuple[Tensor, Tensor]:
    """:func:`_damped_step` for a large batch: the same system and active set, built and
    solved batch-last (``_ldl.py``: vectorised ``LDLᵀ`` instead of one LU per slot)."""
    lim = ctx.lim
    h, g = gauss_newton_terms(s.je, ctx.w, s.e)  # (d, d, m), (d, m)
    diag = h.diagonal(dim1=0, dim2=1)  # (m, d), a view of h
    floor = ctx.floor + ctx.rel_floor * diag.amax(dim=-1, keepdim=True)
    diag.add_(s.lam[:, None] * diag + floor)
    x, ok = ldl_solve(h, g)
    dq = x.T
    if lim.bounded:
        free = lim.free(s.q, dq)
        free_t = free.T
        h_r = h * (free_t[:, None, :] * free_t[None, :, :])
        h_r.diagonal(dim1=0, dim2=1).add_(1.0 - free)
        x_r, ok_r = ldl_solve(h_r, g * free_t)
        ok = ok & ok_r
        dq = x_r.T * free
    ok = ok & torch.isfinite(dq).all(dim=-1) & ~s.fresh
    return torch.where(ok[:, None], dq, 0.0), ok | s.fresh


def _solve_dual3(je: Tensor, dinv: Tensor, winv: Tensor, e: Tensor) -> tuple[Tensor, Tensor]:
    """``Δq = D⁻¹ Jᵀ S⁻¹ e`` with ``S = W⁻¹ + J D⁻¹ Jᵀ`` (3 x 3, SPD), ``S⁻¹`` in closed form.

    ``je (m, 3, d)``, ``dinv (m, d)``, ``winv (3,)``, ``e (m, 3)``; returns ``(Δq, ok)``.
    """
    jd = je * dinv[:, None, :]  # J D⁻¹
    s_mat = (jd[:, :, None, :] * je[:, None, :, :]).sum(-1) + torch.diag_embed(winv)
    # adj(S) (symmetric): its rows are the cross products of S's rows (1, 2), (2, 0), (0, 1)
    adj = torch.linalg.cross(s_mat[:, [1, 2, 0]], s_mat[:, [2, 0, 1]], dim=-1)
    det = (s_mat[:, 0] * adj[:, 0]).sum(-1)
    u = (adj * e[:, None, :]).sum(-1) / det[:, None]  # S⁻¹ e
    return (jd * u[:, :, None]).sum(1), det > 0


def _damped_step_dual3(s: _Slots, ctx: _Context) -> tuple[Tensor, Tensor]:
    """:func:`_damped_step` for 3 residual rows (position targets) and ``d > 3`` joints.

    The same step, written in the residual space (push-through identity):
    ``(JᵀWJ + D)⁻¹ JᵀW e = D⁻¹ Jᵀ (W⁻¹ + J D⁻¹ Jᵀ)⁻¹ e`` with the diagonal
    ``D = λ diag(JᵀWJ) + μ``: a 3 x 3 system per slot, inverted in closed form (elementwise
    operators only, no batched LU). Holding a joint on its bound is zeroing its column of
    ``J``: the same formula then solves the reduced system of the free joints.
    """
    lim = ctx.lim
    w = ctx.w
    diag = (s.je * s.je * w[:, None]).sum(1)  # diag(JᵀWJ) (m, d)
    floor = ctx.floor + ctx.rel_floor * diag.amax(dim=-1, keepdim=True)
    dinv = 1.0 / (s.lam[:, None] * diag + floor)
    winv = 1.0 / w
    dq, ok = _solve_dual3(s.je, dinv, winv, s.e)
    if lim.bounded:
        free = lim.free(s.q, dq)
        dq, ok_r = _solve_dual3(s.je * free[:, None, :], dinv, winv, s.e)
        ok = ok & ok_r
    ok = ok & torch.isfinite(dq).all(dim=-1) & ~s.fresh
    return torch.where(ok[:, None], dq, 0.0), ok | s.fresh


class _Slots:
    """The solver's per-slot state (one slot = one running target/restart pair)."""

    tidx: Tensor  # (m,) target
    fi: Tensor  # (m,) flat restart index target · R + restart
    y: Tensor  # (m, k) the target's features
    rot: Tensor | None  # (m, 3, 3) the target's rotation (pose targets)
    q: Tensor  # (m, d)
    e: Tensor  # (m, ke) geometric residual at q
    je: Tensor  # (m, ke, d) its Jacobian
    ep: Tensor  # (m,) position error at q
    er: Tensor  # (m,) rotation error at q
    cost: Tensor  # (m,) eᵀWe; inf for a fresh (unevaluated) slot
    lam: Tensor  # (m,) λ
    it: Tensor  # (m,) iterations of this restart
    stall: Tensor  # (m,) consecutive slow iterations
    fresh: Tensor  # (m,) bool: loaded, not yet evaluated
    live: Tensor  # (m,) bool: running

    FIELDS = (
        "tidx", "fi", "y", "rot", "q", "e", "je", "ep", "er", "cost", "lam", "it", "stall",
        "fresh", "live",
    )  # fmt: skip

    @property
    def m(self) -> int:
        return int(self.tidx.shape[0])


# Dead slots are dropped once this many have gathered: carrying one dead row through an
# iteration costs ~3 µs (panda pose, float32, one thread), dropping them all ~15 index_select
# calls (~0.1-0.2 ms), so a few dozen dead rows pay for a compaction.
_COMPACT_DEAD = 48


class _Context:
    """What the iterations share: the task, the limits, the restart table, the results, and
    the restart schedule (:meth:`top_up`, :meth:`reschedule`)."""

    def __init__(
        self, solver: DampedLeastSquaresIK, task: Task, lim: JointLimits, q_init: Tensor,
        q_all: Tensor,
    ) -> None:  # fmt: skip
        n, big_r, d = q_init.shape
        self.task, self.lim, self.n, self.big_r = task, lim, n, big_r
        self.q_init_flat = q_init.reshape(n * big_r, d)
        self.q_all_flat = q_all.view(n * big_r, d)
        self.w = task.weight_geometric
        self.ke = 6 if task.pose else 3
        dt, dev = q_init.dtype, q_init.device
        self.rel_floor, self.lam_min = solver.damping.floors(torch.finfo(dt).eps)
        self.floor = solver.damping.floor
        self.lam0 = solver.damping.initial
        self.hits = torch.zeros(n, dtype=dt, device=dev)  # converged restarts
        self.ran = torch.zeros(n * big_r, dtype=torch.bool, device=dev)  # started
        self.next = torch.zeros(n, dtype=torch.long, device=dev)  # restarts launched
        self.targets = torch.arange(n, device=dev)
        self.parallel = min(solver.batching.parallel_restarts, big_r)
        self.rows = solver.batching.fill_batch
        self.seen_live = -1  # live slots at the last top-up (-1: never)
        self.exhausted = False  # no restart left to launch
        # position targets on an arm with more than 3 joints: the step in residual space
        self.dual3 = self.ke == 3 and d > 3 and bool((self.w > 0).all())
        self.model: Any = solver.model  # what the iterations evaluate (or its TT twin)
        self.pos_tol, self.rot_tol = solver.pos_tol, solver.rot_tol
        self.polar_steps = 2  # Newton-Schulz steps of the model's rotation block

    def no_slots(self) -> tuple[Tensor, Tensor]:
        e = self.targets[:0]
        return e, e

    def launch(self, t: Tensor, r: Tensor) -> _Slots:
        """Fresh slots for targets ``t`` and restarts ``r`` (``(k,)`` each)."""
        s = _Slots()
        k, dev, dt = t.numel(), t.device, self.q_init_flat.dtype
        d = self.q_init_flat.shape[1]
        s.tidx = t
        s.fi = t * self.big_r + r
        s.y = self.task.y[t]
        s.rot = self.task.rot[t] if self.task.rot is not None else None
        s.q = self.q_init_flat[s.fi]
        self.ran[s.fi] = True
        s.e = torch.zeros(k, self.ke, dtype=dt, device=dev)
        s.je = torch.zeros(k, self.ke, d, dtype=dt, device=dev)
        s.ep = torch.full((k,), math.inf, dtype=dt, device=dev)
        s.er = torch.full((k,), math.inf, dtype=dt, device=dev)
        s.cost = torch.full((k,), math.inf, dtype=dt, device=dev)
        s.lam = torch.full((k,), self.lam0, dtype=dt, device=dev)
        s.it = torch.zeros(k, dtype=torch.long, device=dev)
        s.stall = torch.zeros(k, dtype=torch.long, device=dev)
        s.fresh = torch.ones(k, dtype=torch.bool, device=dev)
        s.live = torch.ones(k, dtype=torch.bool, device=dev)
        return s

    @staticmethod
    def select(s: _Slots, keep: Tensor) -> _Slots:
        """The slots at the indices ``keep (k,)``."""
        out = _Slots()
        for f in _Slots.FIELDS:
            v = getattr(s, f)
            setattr(out, f, v.index_select(0, keep) if v is not None else None)
        return out

    @staticmethod
    def cat(a: _Slots, b: _Slots) -> _Slots:
        out = _Slots()
        for f in _Slots.FIELDS:
            x, y = getattr(a, f), getattr(b, f)
            setattr(out, f, torch.cat([x, y]) if x is not None else None)
        return out

    def reschedule(self, s: _Slots) -> _Slots:
        """On the host: drop the dead slots once enough have gathered, then :meth:`top_up`."""
        m_live = int(s.live.sum())
        if m_live == self.seen_live:  # no slot ended since the last top-up: nothing to do
            return s
        dead = s.m - m_live
        if dead >= _COMPACT_DEAD or 2 * dead >= s.m:
            self.q_all_flat.index_copy_(0, s.fi, s.q)  # every dropped slot's restart as it ended
            s = self.select(s, s.live.nonzero()[:, 0])
        if self.exhausted:
            self.seen_live = m_live
            return s
        return self.top_up(s)

    def top_up(self, s: _Slots) -> _Slots:
        r"""Launch the next restarts of the targets still running, in restart order.

        Every running target (not converged, a restart running or left) gets
        ``w = max(parallel_restarts, fill_batch // running)`` slots, as far as its restarts
        last: while most targets run, ``parallel_restarts`` each (most targets converge from
        their first restarts, so the others are launched only when needed); once few targets
        remain, their restarts run side by side, so the batch keeps about ``fill_batch`` rows
        and a hard target does not walk through its restarts one after the other (an
        iteration's fixed cost is that of a few hundred rows). A problem of at most
        ``fill_batch`` rows runs every restart at once.
        """
        cnt = torch.zeros(self.n, dtype=torch.long, device=self.targets.device)
        cnt.index_add_(0, s.tidx, s.live.long())  # live slots per target
        open_ = (self.hits == 0) & ((cnt > 0) | (self.next < self.big_r))
        running = int(open_.sum())
        width = max(self.parallel, self.rows // max(running, 1))
        left = (self.big_r - self.next) * open_  # restarts not launched yet
        want = torch.minimum((width - cnt).clamp(min=0), left)
        total = int(want.sum())
        self.seen_live = int(cnt.sum()) + total
        # every open target's restarts launched: later reschedules only drop dead slots
        self.exhausted = total == int(left.sum())
        if total == 0:
            return s
        t_new = torch.repeat_interleave(self.targets, want, output_size=total)
        first = torch.cumsum(want, 0) - want  # each target's first new slot
        r_new = self.next[t_new] + torch.arange(total, device=t_new.device) - first[t_new]
        self.next += want
        new = self.launch(t_new, r_new)
        return new if s.m == 0 else self.cat(s, new)


def _option(value: Any, cls: type, name: str) -> Any:
    if value is None:
        return cls()
    if not isinstance(value, cls):
        raise TypeError(f"{name}: expected a kbmap_torch.ik.{cls.__name__}, got {value!r}")
    return value
