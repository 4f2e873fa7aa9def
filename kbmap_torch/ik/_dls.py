r"""Damped-least-squares (Levenberg-Marquardt) IK on a learned or true forward model.

The paper's third way to use a KB-Map (Introduction; Appendix IV gives the Jacobian): invert
the learned model numerically. Every running target/restart pair is one row (*slot*) of a
single batch; the small ``d x d`` systems are solved batched.

The iteration is the one LM core (:mod:`._lm`: state, damped step, acceptance, stopping,
the linear solve as a strategy, the array library as a parameter); this module holds the
large-batch route: the torch problem on ``(m, d)`` slots, the restart scheduler
(:class:`_Context`) and the hand-over of the last rows to numpy (:func:`_np_tail`).

Cost per iteration on ``m`` slots: one ``forward_and_jacobian`` of the model on ``(m, d)``,
one batched ``d x d`` solve (LU, or ``LDLᵀ`` batch-last for large batches: ``_ldl.py``), a
second one for the slots with a joint held on a bound, and ``O(m k d²)`` elementwise work
(``k = 3`` or ``6`` residual rows); within an iteration no host synchronisation and no
data-dependent shape (finished slots are masked).

The restart schedule (:meth:`_Context.reschedule`, :meth:`_Context.top_up`) runs on the host
between iterations: every iteration on the CPU, where an operator returns when its work is done
and a look at the batch costs less than one row of an iteration, else every
:attr:`Batching.compact_every` iterations. It drops the dead slots once a few dozen have
gathered, and gives every target still running ``max(parallel_restarts, fill_batch //
running)`` slots, launching its next restarts in order: two per target while most targets
run, then, as targets converge, the remaining hard ones side by side so that the batch keeps
about ``fill_batch`` rows. Once every restart is launched and at most ``SMALL_NUMPY_BATCH``
rows are live, a model offering :class:`~kbmap_torch.ik.NumpyKinematics` finishes in numpy
(:func:`_np_tail`: the same iterations, cheaper per iteration).

Measured (``scripts/bench_ik.py`` protocol, panda, 1000 pose targets, learned float32 model,
16 restarts, one thread; A/B in one process against the schedule it replaced -- two slots
per target reloading in place, checks every 4 iterations, all remaining restarts at once below
256 live rows, the whole table evaluated in ``finish``): less time over three restart seeds
with the same success per seed, likewise on iiwa14 and for position targets. The times of the
current schedule: docs/benchmarks.md, Inverse kinematics.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import numpy as np
import torch
from torch import Tensor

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
)
from ._lm import NUMPY, ROWS, Groups, LMRules, LMState, run
from ._model import NumpyKinematics
from ._numpy import NpProblem
from ._options import Batching, Damping, Stopping
from ._seeds import restart_outputs, seed_restarts
from ._small import TorchProblem, kinematics_for, rules_of, run_torch, solve_numpy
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
            res = solve_numpy(self, task, lim, q0)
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
            loops, fl = run_torch(self, task, lim, q_init, q_all, warm=q0 is not None)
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
        self, task: Task, lim: JointLimits, q_init: Tensor, q_all: Tensor, failures: Tensor,
        model: Any, pos_margin: float, rot_margin: float, polar_steps: int = 2,
    ) -> tuple[int, Tensor]:  # fmt: skip
        """The iterations on ``model`` (the solver's model or its TT twin, whose tolerances
        are reduced by the margins; ``polar_steps``: Newton-Schulz steps of its rotation
        block); writes every restart's final ``q`` into ``q_all``.
        Returns the iterations and which restarts were started ``(n R,)`` bool."""
        n, big_r, d = q_init.shape
        bt, stop = self.batching, self.stopping
        rules = rules_of(self, torch.finfo(q_init.dtype).eps)
        rules = dataclasses.replace(
            rules, pos_tol=self.pos_tol - pos_margin, rot_tol=self.rot_tol - rot_margin
        )
        prob = TorchProblem(model, task, lim, polar_steps)
        # On the CPU an operator returns when its work is done: looking at the batch costs
        # less than one row of an iteration, so the batch is rescheduled every
        # iteration; elsewhere a look waits for the device and only every compact_every.
        small = n * big_r <= bt.fill_batch
        check_every = 1 if small or q_init.device.type == "cpu" else bt.compact_every
        ctx = _Context(self, task, lim, q_init, q_all, prob, check_every, small)
        st = ctx.top_up(ctx.launch(*ctx.no_slots()))
        max_loops = (stop.max_iterations + 1) * big_r
        st, loops = run(st, prob, rules, ctx, max_loops) if st.m else (st, 0)
        if ctx.tail is not None:
            # The last few rows of a large problem: the same iterations in numpy, where an
            # iteration costs a fraction of its torch operators (the tail of a batch is a few
            # hard targets running for tens of iterations).
            st, loops = _np_tail(self, st, ctx.tail, task, lim, rules, loops, max_loops)
        failures += st.fails
        ctx.q_all_flat.index_copy_(0, st.fi, st.q)
        return loops, ctx.ran


# rows x control points below which an iteration evaluates the dense model (a KBMapLayer: only
# a KBMapLayer has a twin) rather than its TT twin (timed on the panda pose model, float32, one
# thread: the twin's forward + Jacobian costs nearly the same from 1 to 150 rows, the dense
# model's grows with the rows and reaches it near 150; the two models' latencies at B = 1, 10,
# 100: docs/benchmarks.md, Throughput and latency, the KB-Map and TT-KB-Map rows)
_DENSE_WORK = 128 * 3**7


def _tail_kinematics(st: LMState, model: Any) -> NumpyKinematics | None:
    """The kinematics for :func:`_np_tail` when the slots ``st`` (every restart launched)
    go there: at most ``SMALL_NUMPY_BATCH`` live rows, none fresh, a model offering
    :class:`~kbmap_torch.ik.NumpyKinematics`."""
    m_live = int(st.live.sum())
    if m_live == 0 or st.fresh is not None:
        return None
    return kinematics_for(model, m_live)


def _np_tail(
    solver: DampedLeastSquaresIK, st: LMState, kin: NumpyKinematics, task: Task,
    lim: JointLimits, rules: LMRules, loops: int, max_loops: int,
) -> tuple[LMState, int]:  # fmt: skip
    """The live slots of ``st`` in numpy to the end (every restart launched, none fresh):
    the same iterations (:func:`~._lm.run` on :class:`~._numpy.NpProblem`), the rows that
    end leaving the arrays (:class:`~._lm.Groups` with ``drop``). Writes the slots' state
    back into ``st`` (``q``, ``live``, ``fails``); returns it and the iteration count. Tested
    against the torch loop (``tests/test_ik_schedule.py``)."""
    keep = st.live.nonzero()[:, 0]
    prob = NpProblem(solver.model, kin, task, lim)
    dt = prob.dtype
    tidx = st.tidx[keep].numpy()
    uniq, t_loc = np.unique(tidx, return_inverse=True)

    def arr(x: Tensor) -> np.ndarray:
        return x[keep].numpy().astype(dt) if x.is_floating_point() else x[keep].numpy().copy()

    q, e, je, ep, er, cost, lam, stall, it = (
        arr(x) for x in (st.q, st.e, st.je, st.ep, st.er, st.cost, st.lam, st.stall, st.it)
    )
    rot = prob.rot[tidx] if prob.rot is not None else None
    live = np.ones(q.shape[0], dtype=bool)
    ns = LMState(q, e, je, ep, er, cost, lam, stall, it, live, None, 0, prob.y[tidx], rot)
    groups = Groups(NUMPY, t_loc, uniq.shape[0], q, drop=True)
    with np.errstate(all="ignore"):  # NaN / inf are handled by the masks, as in torch
        ns, loops = run(ns, prob, rules, groups, max_loops, loops)
    q_out, rows = groups.q_out, groups.rows
    assert q_out is not None and rows is not None
    q_out[rows] = ns.q  # the rows still held (all dead unless the pass limit stopped them)
    alive = np.zeros(q.shape[0], dtype=bool)
    alive[rows[ns.live]] = True
    st.q = st.q.index_copy(0, keep, torch.from_numpy(q_out))
    st.live = st.live.index_copy(0, keep, torch.from_numpy(alive))
    st.fails = st.fails + ns.fails
    return st, loops


# Dead slots are dropped once this many have gathered: carrying one dead row through an
# iteration costs little, dropping them all ~15 index_select calls of fixed cost each (timed on
# the panda pose model, float32, one thread), so a few dozen dead rows pay for a compaction.
_COMPACT_DEAD = 48


class _Context:
    """The restart scheduler of the large batch (an :class:`~._lm.LMScheduler`): the task,
    the limits, the restart table, the results, and the schedule (:meth:`top_up`,
    :meth:`reschedule`); slots are rows of an :class:`~._lm.LMState` with their target
    ``tidx`` and flat restart index ``fi`` (target · R + restart)."""

    def __init__(
        self, solver: DampedLeastSquaresIK, task: Task, lim: JointLimits, q_init: Tensor,
        q_all: Tensor, prob: TorchProblem | None = None, check_every: int = 1,
        small: bool = False,
    ) -> None:  # fmt: skip
        n, big_r, d = q_init.shape
        self.task, self.lim, self.n, self.big_r = task, lim, n, big_r
        self.q_init_flat = q_init.reshape(n * big_r, d)
        self.q_all_flat = q_all.view(n * big_r, d)
        self.ke = 6 if task.pose else 3
        dt, dev = q_init.dtype, q_init.device
        self.lam0 = solver.damping.initial
        self.hits = torch.zeros(n, dtype=dt, device=dev)  # converged restarts
        self.ran = torch.zeros(n * big_r, dtype=torch.bool, device=dev)  # started
        self.next = torch.zeros(n, dtype=torch.long, device=dev)  # restarts launched
        self.targets = torch.arange(n, device=dev)
        self.parallel = min(solver.batching.parallel_restarts, big_r)
        self.rows = solver.batching.fill_batch
        self.seen_live = -1  # live slots at the last top-up (-1: never)
        self.exhausted = False  # no restart left to launch
        self.solver = solver
        self.prob = prob if prob is not None else TorchProblem(solver.model, task, lim)
        self.check_every, self.small = check_every, small
        self.tail: NumpyKinematics | None = None  # set when the rest goes to _np_tail

    def no_slots(self) -> tuple[Tensor, Tensor]:
        e = self.targets[:0]
        return e, e

    def launch(self, t: Tensor, r: Tensor) -> LMState:
        """Fresh slots for targets ``t`` and restarts ``r`` (``(k,)`` each)."""
        k, dev, dt = t.numel(), t.device, self.q_init_flat.dtype
        d = self.q_init_flat.shape[1]
        fi = t * self.big_r + r
        self.ran[fi] = True
        inf = torch.full((k,), math.inf, dtype=dt, device=dev)
        return LMState(
            q=self.q_init_flat[fi],
            e=torch.zeros(k, self.ke, dtype=dt, device=dev),
            je=torch.zeros(k, self.ke, d, dtype=dt, device=dev),
            ep=inf, er=inf.clone(), cost=inf.clone(),
            lam=torch.full((k,), self.lam0, dtype=dt, device=dev),
            stall=torch.zeros(k, dtype=torch.long, device=dev),
            it=torch.zeros(k, dtype=torch.long, device=dev),
            live=torch.ones(k, dtype=torch.bool, device=dev),
            fresh=True,
            fails=torch.zeros((), dtype=torch.long, device=dev),
            y=self.task.y[t],
            rot=self.task.rot[t] if self.task.rot is not None else None,
            tidx=t, fi=fi,
        )  # fmt: skip

    @staticmethod
    def cat(a: LMState, b: LMState) -> LMState:
        """The slots of ``a``, then ``b`` (``b`` fresh)."""

        def mask(s: LMState) -> Tensor:
            if s.fresh is None or s.fresh is True:
                return torch.full((s.m,), s.fresh is True, device=s.live.device)
            return s.fresh  # type: ignore[no-any-return]

        out = dataclasses.replace(a, fresh=torch.cat([mask(a), mask(b)]))
        for f in (*ROWS, "it"):
            x, y = getattr(a, f), getattr(b, f)
            setattr(out, f, torch.cat([x, y]) if x is not None else None)
        return out

    def update(self, st: LMState, conv: Tensor, failed: Tensor, loops: int) -> LMState | None:
        """Converged targets stop, failed slots end; every ``check_every`` iterations
        :meth:`reschedule`, the switch from the twin to the dense model, the numpy tail."""
        self.hits.index_add_(0, st.tidx, conv.to(self.hits.dtype))
        st.live = st.live & ~(self.hits[st.tidx] > 0) & ~failed
        if loops % self.check_every:
            return st
        st = self.reschedule(st)
        if st.m == 0:
            return None
        model = self.solver.model
        if self.prob.model is not model and st.m * model.num_control_points <= _DENSE_WORK:
            # Few rows left: the dense model costs less than the twin (whose evaluation has
            # a fixed cost: _DENSE_WORK); the reduced tolerances are kept (conservative).
            self.prob.model = model
        if not self.small and self.exhausted and self.prob.model is model:
            self.tail = _tail_kinematics(st, model)
            if self.tail is not None:
                return None
        return st

    def reschedule(self, s: LMState) -> LMState:
        """On the host: drop the dead slots once enough have gathered, then :meth:`top_up`."""
        m_live = int(s.live.sum())
        if m_live == self.seen_live:  # no slot ended since the last top-up: nothing to do
            return s
        dead = s.m - m_live
        if dead >= _COMPACT_DEAD or 2 * dead >= s.m:
            self.q_all_flat.index_copy_(0, s.fi, s.q)  # every dropped slot's restart as it ended
            keep = s.live.nonzero()[:, 0]
            s = s.map_rows(lambda x: x.index_select(0, keep))
        if self.exhausted:
            self.seen_live = m_live
            return s
        return self.top_up(s)

    def top_up(self, s: LMState) -> LMState:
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
