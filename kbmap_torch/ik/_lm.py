r"""The one Levenberg-Marquardt core of :class:`~kbmap_torch.ik.DampedLeastSquaresIK`.

Every route (the large batch on torch, its numpy tail, the small problem on numpy or torch,
the one-row tracking step) runs the same iteration, written once here over an
:class:`LMState`:

.. code-block:: text

    A = JᵀWJ,  g = JᵀWe,  H = A + λ diag(A) + μ        (μ = floor + 100 eps · max diag(A))
    Δq = H⁻¹ g                                           (a Solve strategy: LU or LDLᵀ)
    active set: joints on a bound with Δq pointing outward are held, Δq re-solved
    q' = Π(q + Δq); accept if cost(q') < cost(q):  λ ← max(λ λ_down, λ_min), else λ ← λ λ_up
    converged: err_pos ≤ pos_tol and err_rot ≤ rot_tol; gives up: iterations, λ > λ_max, stall

What differs between the routes is a parameter, not a copy:

* the array library (:data:`TORCH`, :data:`NUMPY`, or :data:`ONE`, one row whose scalars are
  Python floats): the few elementwise operators the rules need;
* the problem (an :class:`LMProblem`: the model's residual terms, the projection, the active
  set, and the linear-solve strategy for ``m`` rows);
* the linear solve (:class:`Solve`): batched LU (torch ``solve_ex``, numpy's LAPACK ``gesv``
  gufunc), the batch-last ``LDLᵀ`` of ``_ldl.py`` (torch, large batches), or the one-row LU;
* the restart scheduler (an :class:`LMScheduler`: :class:`Groups` for the small routes and the
  tail, ``_dls._Context`` for the large batch), called after every iteration.

A row is *fresh* before its first evaluation (``cost = inf``, no step): the first pass of
:func:`run` evaluates, and a fresh row whose model value is not finite gives up at once. A
failed solve (non-zero ``info``, a non-finite step) is a rejected step and is counted.
"""

from __future__ import annotations

import dataclasses
import math
import operator
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np
import torch
from torch import Tensor

from ._ldl import gauss_newton_terms, ldl_solve
from ._options import Damping, Stopping

__all__ = [
    "NUMPY",
    "ONE",
    "ROWS",
    "TORCH",
    "Groups",
    "LMProblem",
    "LMRules",
    "LMScheduler",
    "LMState",
    "Lib",
    "Solve",
    "Terms",
    "run",
]

Array = Any  # a torch tensor, a numpy array, or (ONE) a Python scalar


# ---------------------------------------------------------------------------------------------
# the array library
@dataclass(frozen=True)
class Lib:
    """The elementwise operators the LM rules use, for one array library."""

    name: str
    where: Callable[[Any, Any, Any], Any]
    maximum: Callable[[Any, float], Any]  # elementwise max with a float
    not_: Callable[[Any], Any]
    any: Callable[[Any], bool]  # host read: is any element true
    count: Callable[[Any], Any]  # number of true elements (a tensor stays on the device)
    select: Callable[[Any, tuple[Any, ...], tuple[Any, ...]], tuple[Any, ...]]


#: the per-row fields of an LMState (selected, concatenated together)
ROWS = ("q", "e", "je", "ep", "er", "cost", "lam", "stall", "live", "y", "rot", "tidx", "fi")


def _np_select(acc: np.ndarray, trial: tuple[Any, ...], cur: tuple[Any, ...]) -> tuple[Any, ...]:
    if acc.all():  # every row stepped: no masks needed
        return trial
    masks = (acc, acc[:, None], acc[:, None, None])
    return tuple(np.where(masks[t.ndim - 1], t, c) for t, c in zip(trial, cur, strict=True))


def _torch_select(acc: Tensor, trial: tuple[Any, ...], cur: tuple[Any, ...]) -> tuple[Any, ...]:
    return tuple(
        torch.where(acc.view(acc.shape + (1,) * (t.dim() - 1)), t, c)
        for t, c in zip(trial, cur, strict=True)
    )


TORCH = Lib(
    "torch", torch.where, lambda a, v: torch.clamp(a, min=v), operator.invert,
    lambda a: bool(a.any()), lambda a: a.sum(), _torch_select,
)  # fmt: skip
NUMPY = Lib(
    "numpy", np.where, np.maximum, operator.invert, lambda a: bool(a.any()),
    lambda a: int(a.sum()), _np_select,
)  # fmt: skip
ONE = Lib(
    "one", lambda c, a, b: a if c else b, max, operator.not_, bool, int,
    lambda c, t, u: t if c else u,
)  # fmt: skip


# ---------------------------------------------------------------------------------------------
# rules and state
@dataclass(frozen=True)
class LMRules:
    """The damping schedule, the stopping rule and the tolerances of one solve."""

    pos_tol: float
    rot_tol: float
    lam0: float
    lam_min: float
    lam_max: float
    decrease: float
    increase: float
    floor: float
    rel_floor: float
    max_iterations: int
    stall_patience: int
    stall_tol: float

    @classmethod
    def of(
        cls, damping: Damping, stopping: Stopping, eps: float, pos_tol: float, rot_tol: float
    ) -> LMRules:
        rel, lam_min = damping.floors(eps)
        return cls(
            pos_tol, rot_tol, damping.initial, lam_min, damping.maximum, damping.decrease,
            damping.increase, damping.floor, rel, stopping.max_iterations,
            stopping.stall_patience, stopping.stall_tol,
        )  # fmt: skip


@dataclass(slots=True)
class Terms:
    """The residual at ``q``: ``e (m, k)``, its Jacobian ``je`` (``(m, k, d)``; one row:
    ``(d, k)``, transposed), the errors ``ep, er (m,)`` and the cost ``eᵀWe (m,)``."""

    e: Array
    je: Array
    ep: Array
    er: Array
    cost: Array
    extra: Any = None  # what a route keeps beside the terms (the one-row f, Jᵀ)


@dataclass(slots=True)
class LMState:
    """The iterate of every row (one row = one target/restart pair).

    ``q (m, d)``, the residual terms at ``q``, ``lam`` / ``stall`` / ``it`` per row (``it``:
    an int when every row started together), ``live (m,)``, ``fresh``: ``True`` (every row
    unevaluated), ``None`` (none) or a mask; ``fails``: failed solves so far. ``y`` / ``rot``
    the rows' targets, ``tidx`` / ``fi`` their target and restart index (scheduler data, kept
    in step when rows are selected)."""

    q: Array
    e: Array
    je: Array
    ep: Array
    er: Array
    cost: Array
    lam: Array
    stall: Array
    it: Array
    live: Array
    fresh: Any = True
    fails: Any = 0
    y: Any = None
    rot: Any = None
    tidx: Any = None
    fi: Any = None
    extra: Any = None  # Terms.extra of the current iterate

    def map_rows(self, fn: Callable[[Any], Any], it: bool = True) -> LMState:
        """A state whose per-row fields are ``fn(field)`` (a selection, a concatenation)."""
        kw = {f: (fn(getattr(self, f)) if getattr(self, f) is not None else None) for f in ROWS}
        if it and not isinstance(self.it, int):
            kw["it"] = fn(self.it)
        if isinstance(self.fresh, (Tensor, np.ndarray)):
            kw["fresh"] = fn(self.fresh)
        return dataclasses.replace(self, **kw)

    @property
    def m(self) -> int:
        return int(self.q.shape[0]) if self.q.ndim == 2 else 1


# ---------------------------------------------------------------------------------------------
# the linear solve
class Solve(Protocol):
    """A damped normal-equation solve: build, damp, solve, restrict to the free joints."""

    def system(self, je: Array, e: Array, w: Array, lam: Array, rules: LMRules) -> tuple[Any, Any]:
        """``(H, g)``: ``JᵀWJ + λ diag + μ`` and ``JᵀWe`` in the strategy's layout."""
        ...

    def solve(self, h: Any, g: Any) -> tuple[Array, Array]:
        """``(Δq (m, d), ok (m,))``; ``ok`` False where the solve failed."""
        ...

    def restrict(self, h: Any, g: Any, rows: Any, free: Array) -> tuple[Any, Any]:
        """The system of rows ``rows`` (``None``: all) with the held joints (``free = 0``) fixed."""
        ...

    def put(self, dq: Array, ok: Array, rows: Any, dq_r: Array, ok_r: Array) -> tuple[Any, Any]:
        """``dq``, ``ok`` with rows ``rows`` (``None``: all) replaced."""
        ...

    def finite(self, dq: Array, ok: Array) -> Array:
        """``ok`` and a finite step."""
        ...


def _floor(rules: LMRules, diag_max: Any) -> Any:
    return rules.floor + rules.rel_floor * diag_max


class TorchLU:
    """Batched LU (``torch.linalg.solve_ex``, ``info`` checked), row-major ``(m, d, d)``."""

    def system(
        self, je: Tensor, e: Tensor, w: Tensor, lam: Tensor, rules: LMRules
    ) -> tuple[Tensor, Tensor]:
        jw = je * w[:, None]
        a_mat = je.mT @ jw  # (m, d, d) JᵀWJ
        g = (jw.mT @ e[:, :, None])[:, :, 0]  # (m, d) JᵀWe = -½ ∇cost
        diag = a_mat.diagonal(dim1=-2, dim2=-1)
        floor = _floor(rules, diag.amax(dim=-1, keepdim=True))
        return a_mat + torch.diag_embed(lam[:, None] * diag + floor), g

    def solve(self, h: Tensor, g: Tensor) -> tuple[Tensor, Tensor]:
        sol, info = torch.linalg.solve_ex(h, g[:, :, None])
        return sol[:, :, 0], info == 0

    def restrict(
        self, h: Tensor, g: Tensor, rows: Tensor | None, free: Tensor
    ) -> tuple[Tensor, Tensor]:
        if rows is not None:
            h, g = h[rows], g[rows]
        return h * (free[:, :, None] * free[:, None, :]) + torch.diag_embed(1.0 - free), g * free

    def put(
        self, dq: Tensor, ok: Tensor, rows: Tensor | None, dq_r: Tensor, ok_r: Tensor
    ) -> tuple[Tensor, Tensor]:
        if rows is None:
            return dq_r, ok & ok_r
        return dq.index_copy(0, rows, dq_r), ok.index_copy(0, rows, ok[rows] & ok_r)

    def finite(self, dq: Tensor, ok: Tensor) -> Tensor:
        return ok & torch.isfinite(dq).all(dim=-1)


class TorchLDL(TorchLU):
    """The batch-last ``LDLᵀ`` of ``_ldl.py`` (large batches on the CPU: vectorised over the
    rows instead of one LU per matrix); ``H`` is ``(d, d, m)``, ``g`` ``(d, m)``."""

    def system(
        self, je: Tensor, e: Tensor, w: Tensor, lam: Tensor, rules: LMRules
    ) -> tuple[Tensor, Tensor]:
        h, g = gauss_newton_terms(je, w, e)  # (d, d, m), (d, m)
        diag = h.diagonal(dim1=0, dim2=1)  # (m, d), a view of h
        diag.add_(lam[:, None] * diag + _floor(rules, diag.amax(dim=-1, keepdim=True)))
        return h, g

    def solve(self, h: Tensor, g: Tensor) -> tuple[Tensor, Tensor]:
        x, ok = ldl_solve(h, g)
        return x.T, ok

    def restrict(
        self, h: Tensor, g: Tensor, rows: Tensor | None, free: Tensor
    ) -> tuple[Tensor, Tensor]:
        if rows is not None:
            h, g = h[:, :, rows], g[:, rows]
        free_t = free.T
        h_r = h * (free_t[:, None, :] * free_t[None, :, :])
        h_r.diagonal(dim1=0, dim2=1).add_(1.0 - free)
        return h_r, g * free_t


class NumpyLU:
    """Batched LU in numpy: LAPACK's ``gesv`` gufunc called directly (a singular row gives
    NaN, a failed solve alone: ``solve_ex``'s ``info``)."""

    def system(
        self, je: np.ndarray, e: np.ndarray, w: np.ndarray, lam: np.ndarray, rules: LMRules
    ) -> tuple[np.ndarray, np.ndarray]:
        d = je.shape[-1]
        di = np.arange(d)
        jw = je * w[:, None]
        h = je.swapaxes(-1, -2) @ jw  # JᵀWJ
        g = (jw.swapaxes(-1, -2) @ e[:, :, None])[:, :, 0]  # JᵀWe
        diag = h[:, di, di]
        h[:, di, di] += lam[:, None] * diag + _floor(rules, diag.max(axis=-1, keepdims=True))
        return h, g

    def solve(self, h: np.ndarray, g: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        sol = solve_nan(h, g)
        return sol, np.isfinite(sol).all(axis=-1)

    def restrict(
        self, h: np.ndarray, g: np.ndarray, rows: np.ndarray | None, free: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        if rows is not None:
            h, g = h[rows], g[rows]
        di = np.arange(h.shape[-1])
        h_r = h * (free[:, :, None] * free[:, None, :])
        h_r[:, di, di] += 1.0 - free
        return h_r, g * free

    def put(
        self, dq: np.ndarray, ok: np.ndarray, rows: np.ndarray | None, dq_r: np.ndarray,
        ok_r: np.ndarray,
    ) -> tuple[np.ndarray, np.ndarray]:  # fmt: skip
        if rows is None:
            return dq_r, ok & ok_r
        dq = dq.copy()
        dq[rows] = dq_r
        ok = ok.copy()
        ok[rows] &= ok_r
        return dq, ok

    def finite(self, dq: np.ndarray, ok: np.ndarray) -> np.ndarray:
        return ok  # (ok is a finite solution already: the gufunc's failures are NaN)


class OneLU:
    """One row (the tracking step): ``J_eᵀ (d, k)``, 2-D products, the LU gufunc, ``ok`` a
    Python bool (fewest numpy calls)."""

    def system(
        self, je_t: np.ndarray, e: np.ndarray, w: np.ndarray, lam: float, rules: LMRules
    ) -> tuple[np.ndarray, np.ndarray]:
        jw = je_t * w
        h = jw.dot(je_t.T)  # JᵀWJ (d, d)
        dv = h.reshape(-1)[:: h.shape[0] + 1]  # a writable view of the diagonal
        dv += dv * lam + (rules.floor + rules.rel_floor * max(dv.tolist()))
        return h, jw.dot(e)

    def solve(self, h: np.ndarray, g: np.ndarray) -> tuple[np.ndarray, bool]:
        dq = solve_nan(h, g)  # NaN: a failed solve
        return dq, all(map(math.isfinite, dq.tolist()))

    def restrict(
        self, h: np.ndarray, g: np.ndarray, rows: None, free: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        h_r = h * (free[:, None] * free[None, :])
        h_r.reshape(-1)[:: h.shape[0] + 1] += 1.0 - free
        return h_r, g * free

    def put(
        self, dq: np.ndarray, ok: bool, rows: None, dq_r: np.ndarray, ok_r: bool
    ) -> tuple[np.ndarray, bool]:
        return dq_r, ok and ok_r

    def finite(self, dq: np.ndarray, ok: bool) -> bool:
        return ok


# numpy's LAPACK gufunc behind np.linalg.solve, called directly: the wrapper's Python checks
# cost several times the solve of a small system (a singular system gives NaN instead of an
# exception; the route's latency: docs/benchmarks.md, Inverse kinematics).
try:
    from numpy.linalg import _umath_linalg

    _SOLVE1: Any = _umath_linalg.solve1
except (ImportError, AttributeError):  # pragma: no cover - a numpy without it
    _SOLVE1 = None


def solve_nan(h: np.ndarray, g: np.ndarray) -> np.ndarray:
    """``x (..., d)`` with ``h (..., d, d) x = g (..., d)`` (LU); a singular system gives a
    NaN row (``torch.linalg.solve_ex``'s non-zero ``info``: a failed solve), the others are
    unaffected. Call under ``np.errstate(invalid="ignore")``."""
    if _SOLVE1 is not None:
        return _SOLVE1(h, g)  # type: ignore[no-any-return]
    out = np.full_like(g, math.nan)  # pragma: no cover - the fallback
    for i in np.ndindex(h.shape[:-2]):  # pragma: no cover
        try:
            out[i] = np.linalg.solve(h[i], g[i])
        except np.linalg.LinAlgError:
            pass
    return out


# ---------------------------------------------------------------------------------------------
# the problem and the scheduler
class LMProblem(Protocol):
    """What the iteration asks of a route: its library, weights, model terms and limits."""

    lib: Lib
    w: Array

    def terms(self, q: Array, st: LMState) -> Terms:
        """The residual terms at ``q`` for the rows of ``st`` (their targets ``st.y``/``st.rot``)."""
        ...

    def project(self, q: Array) -> Array:
        """Wrap continuous joints, clamp the others (in the model's dtype)."""
        ...

    def active(self, q: Array, dq: Array) -> tuple[Any, Array] | None:
        """``(rows, free)`` for the rows with a joint on a bound whose step points outward
        (``free`` 0 there, 1 elsewhere, for those rows; ``rows`` ``None``: every row), or
        ``None`` when nothing is held."""
        ...

    def solver(self, m: int) -> Solve:
        """The linear-solve strategy for ``m`` rows."""
        ...


class LMScheduler(Protocol):
    """Called after every iteration with who converged and who gave up (a scheduler updates
    ``st.live``, may drop, add or hand over rows); returns the state to go on with, or
    ``None`` to stop."""

    def update(self, st: LMState, conv: Array, failed: Array, loops: int) -> LMState | None: ...


# ---------------------------------------------------------------------------------------------
# the iteration
def damped_step(st: LMState, prob: LMProblem, rules: LMRules) -> tuple[Array, Array]:
    """``(Δq, ok)``: the damped step with the active set (``Δq`` is not usable where not ok)."""
    solve = prob.solver(st.m)
    h, g = solve.system(st.je, st.e, prob.w, st.lam, rules)
    dq, ok = solve.solve(h, g)
    held = prob.active(st.q, dq)
    if held is not None:
        # a joint on a bound whose step points outward is held there and the step re-solved
        # for the others (clamping the full step stalls along the boundary)
        rows, free = held
        dq_r, ok_r = solve.solve(*solve.restrict(h, g, rows, free))
        dq, ok = solve.put(dq, ok, rows, dq_r * free, ok_r)
    return dq, solve.finite(dq, ok)


def accept(st: LMState, trial: Terms, q_try: Array, ok: Array, rules: LMRules, lib: Lib) -> Array:
    """Take the trial rows that lower the cost; adapt ``λ`` and the stall count. Returns the
    fresh rows whose start was not finite (they give up), or ``None``."""
    fresh = st.fresh
    acc = ok & (trial.cost < st.cost) & st.live  # a NaN cost compares False: never taken
    new = (q_try, trial.e, trial.je, trial.ep, trial.er, trial.cost, trial.extra)
    if fresh is True:  # the first evaluation of every row: λ, stall and it as launched
        st.q, st.e, st.je, st.ep, st.er, st.cost, st.extra = new
        st.fresh = None
        return lib.not_(acc)  # a start whose value is not finite gives up
    cur = (st.q, st.e, st.je, st.ep, st.er, st.cost, st.extra)
    if trial.extra is None:
        st.q, st.e, st.je, st.ep, st.er, st.cost = lib.select(acc, new[:6], cur[:6])
    else:
        st.q, st.e, st.je, st.ep, st.er, st.cost, st.extra = lib.select(acc, new, cur)
    if lib is ONE:
        slow = not acc or (cur[5] - trial.cost) / cur[5] < rules.stall_tol
    else:
        slow = lib.not_(acc) | ((cur[5] - trial.cost) / cur[5] < rules.stall_tol)
    lam = lib.where(
        acc, lib.maximum(st.lam * rules.decrease, rules.lam_min), st.lam * rules.increase
    )
    if fresh is None:
        st.lam, st.stall, st.it = lam, lib.where(slow, st.stall + 1, 0), st.it + 1
        return None
    st.lam = lib.where(fresh, rules.lam0, lam)
    st.stall = lib.where(slow & ~fresh, st.stall + 1, 0)
    st.it = st.it + (~fresh).long()
    st.fresh = None
    return fresh & ~acc


def ended(st: LMState, rules: LMRules, bad_start: Array, lib: Lib) -> tuple[Array, Array]:
    """``(converged, gave up)`` per row (live rows only converge)."""
    if lib is ONE:
        conv = st.ep <= rules.pos_tol and st.er <= rules.rot_tol
        failed = not conv and (
            bool(bad_start) or st.it >= rules.max_iterations or st.lam > rules.lam_max
            or st.stall >= rules.stall_patience
        )  # fmt: skip
        return conv, failed
    conv = (st.ep <= rules.pos_tol) & (st.er <= rules.rot_tol) & st.live
    give_up = (st.lam > rules.lam_max) | (st.stall >= rules.stall_patience)
    if not isinstance(st.it, int):  # per row
        give_up = give_up | (st.it >= rules.max_iterations)
    elif st.it >= rules.max_iterations:  # every row started together: all out of iterations
        give_up = lib.not_(conv)
    if bad_start is not None:
        give_up = give_up | bad_start
    return conv, lib.not_(conv) & give_up


def iterate(st: LMState, prob: LMProblem, rules: LMRules) -> Array:
    """One damped Gauss-Newton iteration on every row of ``st`` (fresh rows: evaluated only);
    no host sync on torch. Returns :func:`accept`'s fresh rows that gave up."""
    lib = prob.lib
    if st.fresh is True:  # every row fresh: evaluate the configurations only
        ok = True if lib is ONE else st.live
        q_try = st.q
    else:
        dq, ok = damped_step(st, prob, rules)
        fresh = st.fresh
        if fresh is not None:  # fresh rows take no step (and fail no solve)
            ok = ok & ~fresh
            st.fails = st.fails + lib.count(~ok & st.live & ~fresh)
            dq = torch.where(ok[:, None], dq, 0.0)
            ok = ok | fresh
        elif lib is ONE:
            if not ok:  # a failed solve: a rejected step
                st.fails += 1
                dq = 0.0
        elif lib is TORCH or not ok.all():  # (torch: no host sync)
            st.fails = st.fails + lib.count(lib.not_(ok) & st.live)
            dq = lib.where(ok[:, None], dq, 0.0)
        q_try = prob.project(st.q + dq)
    trial = prob.terms(q_try, st)
    return accept(st, trial, q_try, ok, rules, lib)


def run(
    st: LMState, prob: LMProblem, rules: LMRules, sched: LMScheduler, max_loops: int,
    loops: int = 0,
) -> tuple[LMState, int]:  # fmt: skip
    """The LM loop: iterate, ask the scheduler, until it stops or ``max_loops`` passes ran.
    Returns the last state and the passes run (evaluations of the model: iterations + 1)."""
    lib = prob.lib
    while loops < max_loops:
        bad_start = iterate(st, prob, rules)
        loops += 1
        conv, failed = ended(st, rules, bad_start, lib)
        nxt = sched.update(st, conv, failed, loops)
        if nxt is None:
            break
        st = nxt
    return st, loops


class Groups:
    """The scheduler of the small routes and the numpy tail: rows grouped by target
    (``t_loc (m,)`` their target among ``n_t``; ``None``: one target); a target ends as soon as one of its rows
    converged, a row when it gives up. ``drop``: rows that ended leave the arrays (their
    final ``q`` kept in :attr:`q_out` at :attr:`rows`). ``hits (n_t,)``: converged targets."""

    def __init__(
        self, lib: Lib, t_loc: Tensor | np.ndarray | None, n_t: int, q: Array, drop: bool = False
    ) -> None:
        self.lib, self.t_loc, self.drop = lib, t_loc, drop
        if lib is ONE:
            self.hits: Any = False
        elif lib is TORCH:
            self.hits = torch.zeros(n_t, dtype=torch.bool, device=q.device)
        else:
            self.hits = np.zeros(n_t, dtype=bool)
        self.q_out = q.copy() if drop else None
        self.rows = np.arange(q.shape[0]) if drop else None

    def update(self, st: LMState, conv: Array, failed: Array, loops: int) -> LMState | None:
        if self.lib is ONE:
            self.hits = conv
            return None if conv or failed else st
        if self.t_loc is None:  # one target: done when any row converged
            if conv.any():
                self.hits[0] = True
                return None
            live = st.live & ~failed
        else:
            self.hits[self.t_loc[conv]] = True
            live = st.live & ~self.hits[self.t_loc] & ~failed
        st.live = live
        if not self.drop:
            return st if bool(live.any()) else None
        if live.all():
            return st
        assert self.q_out is not None and self.rows is not None
        self.q_out[self.rows] = st.q
        if not live.any():
            return None
        self.rows = self.rows[live]
        self.t_loc = self.t_loc[live] if self.t_loc is not None else None
        return st.map_rows(lambda x: x[live])
