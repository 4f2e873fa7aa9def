r"""The numpy side of the IK's small-problem route: the model through a
:class:`~kbmap_torch.ik.NumpyKinematics` snapshot, the residual, the limits, the restarts and
the exact errors, in numpy (a numpy call's fixed cost is a fraction of a torch operator's:
docs/benchmarks.md, Inverse kinematics, the latency rows against the "general loop").

The problems here (:class:`NpProblem` for rows ``(m, d)``, :class:`OneProblem` for the one
row of a tracking step) are what :mod:`._lm`'s iteration asks of a route; the same rules as
the torch problem, in the model's dtype (so float32 answers agree). :class:`OneProblem` keeps
the fewest numpy calls: the rotation part of the residual on Python floats
(:func:`kbmap_torch.so3.polar_newton_schulz_one`, ``R* R̂ᵀ``, its log), the angular Jacobian
as one product ``J_eᵀ = Jᵀ K(R̂)`` (:func:`_k_map`).

The memo (:class:`_Memo`, per model): the last tracking step's value and Jacobian at its
result (the next step's ``q0``), and the never-ran restarts' exact outputs, used only while
the kinematics' ``snapshot_key`` (a KB-Map's control net) is *bitwise* what it was: compared
in full with a copy at every call, so every write to the model is seen, also through
``.data``. Same inputs, same computation: the results are bitwise those without the memo
(``tests/test_tracking_step.py``).
"""

from __future__ import annotations

import math
import weakref
from typing import TYPE_CHECKING, Any

import numpy as np
import torch
from torch import Tensor

from .. import so3
from .._small_eval import NUMPY_GEMM_MACS
from ._common import JointLimits, Task, initial_configs
from ._lm import NUMPY, ONE, LMState, NumpyLU, OneLU, Terms
from ._model import NumpyKinematics
from ._seeds import _bank

_det3: Any = getattr(getattr(np.linalg, "_umath_linalg", None), "det", np.linalg.det)

if TYPE_CHECKING:
    from ._options import SolverSettings

__all__ = ["NpProblem", "OneProblem", "exact_outputs", "np_errors", "restart_table"]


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
    :meth:`NpProblem.residual_one`, ``J_eᵀ = Jᵀ K`` with ``K = [[I₃, 0], [0, Mᵀ]]`` and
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


class NpProblem:
    """numpy copies of the task (in the model's dtype) and the limits, and the model's
    kinematics: the :class:`~kbmap_torch.ik._lm.LMProblem` of rows ``(m, d)``."""

    lib = NUMPY
    _SOLVE = NumpyLU()

    def __init__(self, model: Any, kin: NumpyKinematics, task: Task, lim: JointLimits) -> None:
        self.model = model
        self.kin = kin
        self.dtype = kin.dtype  # the model's: q lives in it, as in the torch loop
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
        self.g: np.ndarray | None = getattr(kin, "snapshot_key", None)
        self.w_list = self.w.tolist()
        if task.n == 1:  # (through the arrays: rounded to the working dtype)
            self.y_list = self.y[0].tolist()
            self.rot_list = self.rot.reshape(9).tolist() if self.rot is not None else None

    def project(self, q: np.ndarray) -> np.ndarray:
        """:meth:`JointLimits.project` in float64, rounded to the model's dtype."""
        out = np.minimum(np.maximum(q, self.clamp_lo), self.clamp_hi)  # (cheaper than np.clip)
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
        f, jt = self.kin.evaluate_one(q)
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
        # K (12, 6) = _K_MAP · [vec R̂, 1]: one product (72 floats through np.array cost more)
        r1v = np.array((r0, r1, r2, r3, r4, r5, r6, r7, r8, 1.0), dtype=self.dtype)
        k = self.k_map.dot(r1v).reshape(12, 6)
        e = np.array((ex, ey, ez, wx, wy, wz), dtype=self.dtype)
        return e, jt.dot(k), ep, er, cost, f, jt

    def terms(self, q: np.ndarray, st: LMState) -> Terms:
        """The residual terms at rows ``q (m, d)`` of targets ``st.y``, ``st.rot``."""
        return Terms(*self.terms_rows(q, st.y, st.rot))

    def active(self, q: np.ndarray, dq: np.ndarray) -> tuple[None, np.ndarray] | None:
        """The free masks of every row if a joint is held (:class:`~._lm.LMProblem`): a few
        rows re-solve whole (with nothing held a row's system and answer are the same; a
        row selection costs more numpy calls than it saves)."""
        if not self.bounded:
            return None
        held = ((q <= self.lo_b) & (dq < 0)) | ((q >= self.hi_b) & (dq > 0))
        return (None, (~held).astype(q.dtype)) if held.any() else None

    def solver(self, m: int) -> NumpyLU:
        return self._SOLVE

    def terms_rows(
        self, q: np.ndarray, y: np.ndarray, rot: np.ndarray | None
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """``(e, J_e, err_pos, err_rot, cost)`` at ``q (m, d)``: :func:`pose_step_terms` in
        numpy, in the model's dtype."""
        f, jac = self.kin.evaluate(q, True)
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


class OneProblem:
    """The :class:`~._lm.LMProblem` of one row of target 0 (a tracking step's warm start):
    ``J_eᵀ (d, k)``, errors and cost as Python floats (:meth:`NpProblem.terms_one`); the first
    evaluation taken from the ``memo`` when the start is bitwise its last result."""

    lib = ONE
    _SOLVE = OneLU()

    def __init__(self, prob: NpProblem, memo: _Memo | None) -> None:
        self.p, self.w, self.memo = prob, prob.w, memo
        self.evaluate_one = prob.kin.evaluate_one
        self.project = prob.project_one  # (bound once: the loop's call)
        self._bq: np.ndarray | None = None  # the last q asked about bounds, and the answer
        self._on_bound = False

    def terms(self, q: np.ndarray, st: LMState) -> Terms:
        last = self.memo.last if (self.memo is not None and st.fresh is True) else None
        if last is not None and last[0] == q.tobytes():
            e, je, ep, er, cost, f, jt = self.p.residual_one(last[1], last[2])
        else:
            e, je, ep, er, cost, f, jt = self.p.residual_one(*self.evaluate_one(q))
        return Terms(e, je, ep, er, cost, (f, jt))

    def active(self, q: np.ndarray, dq: np.ndarray) -> tuple[None, np.ndarray] | None:
        if q is not self._bq:  # (a Python test of the bounds: once per accepted q)
            self._bq, self._on_bound = q, self.p.on_bound(q)
        if not self._on_bound:
            return None
        p = self.p
        held = ((q <= p.lo_b) & (dq < 0)) | ((q >= p.hi_b) & (dq > 0))
        return (None, (~held).astype(q.dtype)) if held.any() else None

    def solver(self, m: int) -> OneLU:
        return self._SOLVE


def np_errors(prob: NpProblem, exact: np.ndarray, n: int, big_r: int) -> tuple[Any, Any]:
    """``(err_pos, err_rot)`` ``(n, R)`` in the model's dtype from the exact outputs
    ``(n R, out)`` (:func:`exact_outputs`) of rows ordered target-major; the rotation error
    ``2 asin(||R̂ - R*||_F / √8)`` (:func:`~._common.geodesic_angle`)."""
    k = prob.y.shape[1]  # [p, R*] at once against the target features
    diff = exact[:, :k].reshape(n, big_r, k) - prob.y[:, None]
    diff *= diff
    ep = np.sqrt(diff[:, :, :3].sum(axis=-1))
    if prob.rot is None:
        return ep, np.zeros_like(ep)
    dist = np.sqrt(diff[:, :, 3:].sum(axis=-1))
    return ep, (2.0 * np.arcsin(np.minimum(dist / _SQRT8, 1.0))).astype(prob.dtype)


_SQRT8 = math.sqrt(8.0)


def restart_table(
    solver: SolverSettings, task: Task, lim: JointLimits, project: Any, q0: Any
) -> np.ndarray:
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


def _lim_np_dtype(lim: JointLimits) -> type[np.floating[Any]]:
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


def _seed_np(solver: SolverSettings, task: Task, lim: JointLimits, qi: np.ndarray) -> None:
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
        solver._seed_bank_np = hit  # type: ignore[attr-defined]
    _, _, b_np, bb_np, qb_np = hit
    one = task.one  # one CPU target: its floats (task.y stays unbuilt)
    y = np.array([one[0]], dtype=_lim_np_dtype(lim)) if one is not None else task.y.numpy()
    a = y * np.sqrt(w.numpy())  # (N, k)
    if a.size * b_np.shape[0] < NUMPY_GEMM_MACS:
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


def exact_outputs(prob: NpProblem, f: np.ndarray) -> np.ndarray:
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


def _exact_output_one(prob: NpProblem, f: np.ndarray) -> list[float]:
    """:func:`exact_outputs` of one row ``f (out,)`` on Python floats (float64 arithmetic):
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

    def __init__(self, model: Any, g: np.ndarray) -> None:
        self.ev = weakref.ref(model)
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


def _memo(prob: NpProblem) -> _Memo | None:
    """The evaluator's :class:`_Memo`, emptied if the control net changed since (one full
    comparison, a fraction of one evaluation; the tracking row of docs/benchmarks.md, Inverse
    kinematics, runs with the memo)."""
    g = prob.g
    if g is None or g.size > _MEMO_MAX_NET:
        return None
    key = id(prob.model)
    m = _MEMO.get(key)
    if m is None or m.ev() is not prob.model or not _same_bits(m.g, g):
        if m is None and len(_MEMO) >= 4:
            _MEMO.clear()
        m = _MEMO[key] = _Memo(prob.model, g)
    return m


def _finish_warm(
    prob: NpProblem, f0: np.ndarray, rest: np.ndarray, memo: _Memo | None
) -> np.ndarray:
    """:func:`exact_outputs` ``(R, out)`` of one target's restarts after its warm start
    converged: row 0 from the loop's last evaluation ``f0 (out,)`` (the model's value at the
    returned ``q``, :func:`_exact_output_one`), rows ``rest (R - 1, d)`` — restarts that never
    ran, so their initial values, the same uniform draw at every call — evaluated as
    :func:`~._small.solve_numpy`'s finish would, or taken from the ``memo`` when ``rest`` is bitwise the same."""
    row0 = _exact_output_one(prob, f0)
    rb = rest.tobytes()
    hit = memo.rest if memo is not None else None
    if hit is not None and hit[0] == rb:
        x_rest = hit[1]
    elif rest.shape[0] == 0:  # one restart: the warm start alone
        x_rest = np.empty((0, len(row0)), dtype=prob.dtype)
    else:
        f, _ = prob.kin.evaluate(rest, False)
        x_rest = exact_outputs(prob, f)
        if memo is not None:
            memo.rest = (rb, x_rest)
    out = np.empty((rest.shape[0] + 1, len(row0)), dtype=prob.dtype)
    out[0] = row0
    out[1:] = x_rest
    return out
