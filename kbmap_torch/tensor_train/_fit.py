r"""Fitting a tensor train: nonlinear least squares by Levenberg-Marquardt, and its report.

The model is multilinear in its parameters ``x = (L, G_1, ..., G_d, R)``, so the residual
``e(x) = f(θ_j; x) - y_j`` (weighted by ``sqrt(w_j)``) has an analytic Jacobian ``J (m p q,
n_params)`` built from the left and right states (:func:`~._kernels._states`,
:func:`~._kernels._core_design`). :class:`_LM` minimises ``||e||² + λ ||pen ⊙ (x - x_prior)||²``
with the step ``(JᵀJ + λ diag(pen) + μ I) δ = -(Jᵀe + λ pen ⊙ (x - x_prior))`` (Nielsen's
damping update; ``μ I`` because the TT gauge makes ``JᵀJ`` singular); :class:`_Problem` holds
the data (targets scaled to unit RMS), the linear sub-problems (boundaries, ALS core sweeps)
and the gauge balancing; :func:`_fit_starts` races several starts. Cost per LM iteration: one
Jacobian ``O(m p q · n_params)`` and one Cholesky ``O(n_params³)``; everything in float64 on
one thread (:func:`_single_thread`).
"""

from __future__ import annotations

import contextlib
import math
import time
import warnings
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from typing import Protocol

import torch
from torch import Tensor

from ..fit import UnderdeterminedFitWarning
from ._geometry import _joint_cores, _random_rotation
from ._kernels import _core_design, _evaluate, _states


class _Train(Protocol):
    """What the fit reads and writes of a :class:`~kbmap_torch.TensorTrainKBMap` (a protocol,
    so that this module does not import ``_model``, which imports it)."""

    rank: int
    out_features: int
    layout: str
    sizes: tuple[int, ...]
    prismatic_center: Tensor
    prismatic_half: Tensor
    _p: int
    _q: int

    @property
    def n_joints(self) -> int: ...

    @property
    def num_parameters(self) -> int: ...

    def _from_out(self, y: Tensor) -> Tensor: ...

    def _to_out(self, m: Tensor) -> Tensor: ...

    def _joint_features(self, theta: Tensor, center: Tensor, half: Tensor) -> list[Tensor]: ...

    def _params64(self) -> tuple[Tensor, list[Tensor], Tensor]: ...

    def _set_params(self, left: Tensor, cores: Sequence[Tensor], right: Tensor) -> None: ...


__all__ = ["TTFitReport"]

F64 = torch.float64


@dataclass(frozen=True)
class TTFitReport:
    """What :meth:`TensorTrainKBMap.fit` did, honestly.

    Attributes:
        converged: the kept start's Levenberg-Marquardt run stopped at a stationary point
            (gradient test, or a negligible step / cost change while the gradient was small) or
            at the residual floor, not because it ran out of iterations or damping. A
            converged run can still be a poor local minimum: compare :attr:`train_rmse` with
            the noise level, or read :attr:`reached_tol`.
        reached_tol: the kept start's train RMSE (weighted by ``sample_weight`` if given) is
            ≤ :attr:`tol` (for noise-free data of a chain the model can represent: exact
            recovery; multi-start stops early then).
        tol: the train RMSE target (target units) used for :attr:`reached_tol`.
        train_rmse: root mean square of all residual entries (target units; unweighted, as
            :class:`kbmap_torch.FitReport`).
        train_max_error: largest per-sample Euclidean norm of the first three residual entries
            (a distance for position, pose and points layouts).
        objective: ``Σ residual² + ridge · ||penalised parameters − prior||²`` at the result.
        ridge: the λ used.
        restarts_tried: starts actually run (fewer than asked when one reached ``tol``).
        best_restart: index of the kept start (0-based).
        restart_rmse: train RMSE of every start tried, in order.
        restart_objective: the objective of every start tried.
        iterations: Levenberg-Marquardt iterations of the kept start.
        total_iterations: Levenberg-Marquardt iterations over all starts.
        stop_reason: why the kept start's LM stopped (``"residual_floor"``, ``"gtol"``,
            ``"ftol"``, ``"xtol"``, ``"max_iterations"``, ``"damping"``).
        n_samples: samples used.
        n_parameters: free numbers in the model (cores and boundaries; the TT gauge makes
            ``n_parameters - (d + 1) · r²`` of them identifiable at most).
        time_s: wall-clock seconds of the whole fit.
        notes: remarks on the fit.
        underdetermined: fewer scalar equations (samples with positive weight times
            ``out_features``) than :attr:`n_identifiable`: the data cannot determine the model
            (an exact train fit then means nothing elsewhere); the fit also warns
            (:class:`kbmap_torch.UnderdeterminedFitWarning`).
        n_identifiable: the parameters the data must determine: ``n_parameters - (d + 1) · r²``
            (the identifiable ones at most), or with a prior and a ridge > 0 the unpenalised
            boundaries only.
    """

    converged: bool
    reached_tol: bool
    tol: float
    train_rmse: float
    train_max_error: float
    objective: float
    ridge: float
    restarts_tried: int
    best_restart: int
    restart_rmse: tuple[float, ...]
    restart_objective: tuple[float, ...]
    iterations: int
    total_iterations: int
    stop_reason: str
    n_samples: int
    n_parameters: int
    time_s: float
    notes: tuple[str, ...] = field(default=())
    underdetermined: bool = False
    n_identifiable: int = 0

    def __str__(self) -> str:
        return (
            f"TTFitReport(converged={self.converged}, reached_tol={self.reached_tol}, "
            f"train_rmse={self.train_rmse:.3g}, train_max={self.train_max_error:.3g}, "
            f"ridge={self.ridge:.3g}, restarts={self.restarts_tried} (best {self.best_restart}), "
            f"iterations={self.iterations}, stop={self.stop_reason}, m={self.n_samples}, "
            f"params={self.n_parameters}, time={self.time_s:.2f}s"
            + (", UNDERDETERMINED" if self.underdetermined else "")
            + ")"
        )


@contextlib.contextmanager
def _single_thread() -> Iterator[None]:
    """Run the fit's small dense algebra on one thread (restored afterwards).

    The fit is hundreds of ~(400 x 400) factorisations; with several intra-op threads on a busy
    machine each one waits on thread synchronisation and takes many times longer than on one
    thread (the fit times on one thread: docs/benchmarks.md, Exactness, ``fit s``).
    """
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(n)


def identifiability(
    model: _Train, n_samples: int, problem: _Problem | None = None
) -> tuple[int, bool]:
    """``(parameters the data must determine, underdetermined)`` for a fit from ``n_samples``.

    A tensor train has ``n_parameters - (d + 1) r²`` identifiable numbers at most (an
    invertible ``r x r`` gauge on each of the ``d + 1`` bonds leaves ``f`` unchanged). With a
    prior and a ridge > 0 the cores are held by the prior (calibration), so only the unpenalised
    boundaries are left to the data. Fewer scalar equations (``n_samples · out_features``) than
    that cannot determine the model.
    """
    d, r = model.n_joints, model.rank
    if problem is not None and problem.has_prior and problem.lam > 0:
        n_ident = int((problem.pen == 0).sum())
    else:
        n_ident = model.num_parameters - (d + 1) * r * r
    n_ident = max(1, n_ident)
    return n_ident, n_samples * model.out_features < n_ident


def _fit_starts(
    model: _Train,
    problem: _Problem,
    prior: _Train | None,
    init: str,
    restarts: int,
    als_sweeps: int,
    max_iterations: int,
    tol_eff: float,
    gen: torch.Generator | None,
    t0: float,
) -> TTFitReport:
    """Run the starts of :meth:`TensorTrainKBMap.fit`, write the best into ``model``, report."""
    # Race the starts: each gets a short probe budget; the best (lowest objective) then
    # continues to max_iterations. Good starts converge quadratically within the probe;
    # starts in a "swamp" crawl and are left behind.
    probe = min(max_iterations, 60)
    runs: list[_LM] = []
    results: list[_StartResult] = []
    for i in range(restarts):
        kind = init if i == 0 else "rigid"
        if kind == "prior":
            assert prior is not None
            x0 = problem.start_from(prior, boundaries=True)
        elif kind == "current":
            x0 = problem.start_from(model)
        else:
            x0 = problem.random_start(kind, gen)
        if als_sweeps > 0:
            x0 = problem.als(x0, als_sweeps)
        run = _LM(problem, x0, tol_eff)
        run.run(probe)
        runs.append(run)
        results.append(run.result())
        if results[-1].weighted_rmse <= tol_eff:
            break
    best_i = min(range(len(runs)), key=lambda i: results[i].objective)
    if results[best_i].weighted_rmse > tol_eff and not runs[best_i].done:
        runs[best_i].run(max_iterations - probe)
        results[best_i] = runs[best_i].result()
    best = results[best_i]
    left, cores, right = problem.unpack(best.x, unscale=True)
    model._set_params(left, cores, right)
    used = problem.m if problem.sqrt_w is None else int((problem.sqrt_w > 0).sum())
    n_ident, under = identifiability(model, used, problem)
    if under:
        warnings.warn(
            f"underdetermined fit: {problem.m} samples x {model.out_features} outputs give fewer "
            f"equations than the model's {n_ident} identifiable parameters; the train error "
            "says nothing about the error elsewhere (use more samples, a prior, or a ridge)",
            UnderdeterminedFitWarning,
            stacklevel=4,
        )
    return TTFitReport(
        converged=best.converged,
        reached_tol=best.weighted_rmse <= tol_eff,
        tol=tol_eff,
        train_rmse=best.rmse,
        train_max_error=best.max_error,
        objective=best.objective,
        ridge=problem.ridge,
        restarts_tried=len(results),
        best_restart=best_i,
        restart_rmse=tuple(r.rmse for r in results),
        restart_objective=tuple(r.objective for r in results),
        iterations=best.iterations,
        total_iterations=sum(r.iterations for r in runs),
        stop_reason=best.reason,
        n_samples=problem.m,
        n_parameters=model.num_parameters,
        time_s=time.perf_counter() - t0,
        underdetermined=under,
        n_identifiable=n_ident,
    )


@dataclass
class _StartResult:
    x: Tensor
    objective: float
    rmse: float
    weighted_rmse: float
    max_error: float
    iterations: int
    reason: str
    converged: bool


class _Problem:
    """One least-squares problem in float64, on targets scaled to unit RMS.

    Scaling the targets by ``1/s`` only scales the left boundary (``f = L C ⋯ R``), so the cores
    and the ridge penalty on them are unchanged; λ is converted to ``λ / s²``.
    """

    def __init__(
        self,
        model: _Train,
        theta: Tensor,
        target: Tensor,
        sample_weight: Tensor | None,
        prior_cores: list[Tensor] | None,
        ridge: float,
    ) -> None:
        self.model = model
        self.m = theta.shape[0]
        rms = float(target.pow(2).mean().sqrt())
        # All-zero (or denormal-small) targets: no scaling (1/scale² would divide by zero); the
        # fit then finds the zero function with the target units' tolerance.
        self.scale = rms if rms > 1e-100 else 1.0
        self.y = model._from_out(target / self.scale)  # (m, p, q)
        self.sqrt_w = None if sample_weight is None else sample_weight.sqrt()
        center = model.prismatic_center.to(F64).cpu()
        half = model.prismatic_half.to(F64).cpu()
        self.phis = model._joint_features(theta, center, half)
        self.p, self.q, self.r = model._p, model._q, model.rank
        self.sizes = model.sizes
        shapes = [(self.p, self.r)] + [(n, self.r, self.r) for n in self.sizes] + [(self.r, self.q)]
        self.shapes = shapes
        self.numels = [math.prod(s) for s in shapes]
        self.offsets = [0]
        for n in self.numels:
            self.offsets.append(self.offsets[-1] + n)
        self.n_params = self.offsets[-1]
        self.ridge = ridge
        self.lam = ridge / self.scale**2
        # Penalised entries and their prior values.
        self.pen = torch.zeros(self.n_params, dtype=F64)
        self.x_prior = torch.zeros(self.n_params, dtype=F64)
        if prior_cores is not None:
            self.pen[self.offsets[1] : self.offsets[-2]] = 1.0
            self.x_prior[self.offsets[1] : self.offsets[-2]] = torch.cat(
                [c.reshape(-1) for c in prior_cores]
            )
        else:
            self.pen[:] = 1.0
        self.has_prior = prior_cores is not None

    # --------------------------------------------------------------- packing
    def pack(self, left: Tensor, cores: Sequence[Tensor], right: Tensor) -> Tensor:
        return torch.cat([left.reshape(-1)] + [c.reshape(-1) for c in cores] + [right.reshape(-1)])

    def unpack(self, x: Tensor, unscale: bool = False) -> tuple[Tensor, list[Tensor], Tensor]:
        parts = [
            x[a:b].view(s)
            for a, b, s in zip(self.offsets[:-1], self.offsets[1:], self.shapes, strict=True)
        ]
        left = parts[0] * (self.scale if unscale else 1.0)
        return left, parts[1:-1], parts[-1]

    def start_from(self, model: _Train, boundaries: bool = False) -> Tensor:
        """Start at ``model``'s parameters; with ``boundaries`` (or another output layout) keep
        only its cores and solve the boundaries linearly (a prior's output frame and tool point
        are not this data's)."""
        left, cores, right = model._params64()
        if (
            boundaries
            or model.layout != self.model.layout
            or model.out_features != self.model.out_features
        ):
            left = torch.zeros(self.p, self.r, dtype=F64)
            right = torch.zeros(self.r, self.q, dtype=F64)
            right[-1 if self.r < 4 else 3] = 1.0
            x = self.pack(left, cores, right)
            return self._fit_boundaries(x, fresh=True)
        return self.pack(left / self.scale, cores, right)

    def random_start(self, kind: str, gen: torch.Generator | None) -> Tensor:
        r, d = self.r, len(self.sizes)
        cores = []
        if r < 4:  # a rigid transform needs rank 4
            kind = "random"
        if kind == "random":
            for n in self.sizes:
                cores.append(torch.randn(n, r, r, generator=gen, dtype=F64) / math.sqrt(n * r))
        else:
            # A random rigid chain: random joint frames, link lengths such that the end point
            # moves over ~unit RMS (the targets are scaled to unit RMS).
            link = 1.0 / math.sqrt(d)
            for n in self.sizes:
                o = torch.eye(4, dtype=F64)
                o[:3, :3] = _random_rotation(gen)
                o[:3, 3] = torch.randn(3, generator=gen, dtype=F64) * link
                kind_k = "revolute" if n == 3 else "prismatic"
                jc = _joint_cores(torch.tensor([0.0, 0.0, 1.0], dtype=F64), kind_k, 0.0, link)
                g = torch.zeros(n, r, r, dtype=F64)
                g[:, :4, :4] = torch.einsum("ab,jbc->jac", o, jc)
                if r > 4:
                    # Extra bond dimensions: small random couplings (exactly zero ones would be
                    # a saddle: no gradient ever reaches them).
                    extra = 0.1 * torch.randn(n, r, r, generator=gen, dtype=F64)
                    extra[:, :4, :4] = 0.0
                    g = g + extra
                cores.append(g)
        left = torch.zeros(self.p, r, dtype=F64)
        right = torch.randn(r, self.q, generator=gen, dtype=F64) * 0.3
        right[4:] *= 0.3
        right[min(3, r - 1)] = 1.0  # the homogeneous coordinate of the tool point(s)
        x = self.pack(left, cores, right)
        return self._fit_boundaries(x, fresh=True)

    # --------------------------------------------------------------- residuals
    def _weighted(self, rows: Tensor) -> Tensor:
        """Apply sqrt sample weights to ``(m, ...)`` rows."""
        if self.sqrt_w is None:
            return rows
        return rows * self.sqrt_w.view((-1,) + (1,) * (rows.dim() - 1))

    def residual(self, x: Tensor) -> Tensor:
        left, cores, right = self.unpack(x)
        val = _evaluate(left, cores, right, self.phis)
        return self._weighted(val - self.y).reshape(-1)

    def residual_and_jacobian(self, x: Tensor) -> tuple[Tensor, Tensor]:
        left, cores, right = self.unpack(x)
        ls, ws = _states(left, cores, right, self.phis)
        m, p, q = self.m, self.p, self.q
        val = torch.einsum("bpa,bqa->bpq", ls[0], ws[0])
        e = self._weighted(val - self.y).reshape(-1)
        blocks = []
        # dM[b,p,q]/dL[p',a] = δ_pp' W_0[b,q,a]
        eye_p = torch.eye(p, dtype=F64)
        blocks.append(torch.einsum("xy,bqa->bxqya", eye_p, ws[0]).reshape(m * p * q, -1))
        for k in range(len(cores)):
            blocks.append(_core_design(ls[k], self.phis[k], ws[k + 1]))
        # dM[b,p,q]/dR[c,q'] = δ_qq' l_d[b,p,c]
        eye_q = torch.eye(q, dtype=F64)
        blocks.append(torch.einsum("bpc,xy->bpxcy", ls[-1], eye_q).reshape(m * p * q, -1))
        jac = torch.cat(blocks, dim=1)
        if self.sqrt_w is not None:
            jac = jac * self.sqrt_w.repeat_interleave(p * q)[:, None]
        return e, jac

    def objective(self, x: Tensor, e: Tensor | None = None) -> float:
        if e is None:
            e = self.residual(x)
        pen = (
            self.lam * float((self.pen * (x - self.x_prior)).pow(2).sum()) if self.lam > 0 else 0.0
        )
        return float(e.pow(2).sum()) + pen

    def errors(self, x: Tensor) -> tuple[float, float, float]:
        """Train RMSE, max error (both unweighted) and weighted RMSE, in target units.

        The weighted RMSE is ``sqrt(Σ w_j ||e_j||² / (out · Σ w_j))`` (the fitted objective's
        data term, normalised); it equals the RMSE without sample weights.
        """
        left, cores, right = self.unpack(x)
        val = _evaluate(left, cores, right, self.phis)
        res = self.model._to_out(val - self.y) * self.scale  # (m, out)
        rmse = float(res.pow(2).mean().sqrt())
        maxe = float(res[:, :3].norm(dim=1).max()) if res.shape[1] >= 3 else float(res.abs().max())
        if self.sqrt_w is None:
            return rmse, maxe, rmse
        w = self.sqrt_w.pow(2)
        wsum = float(w.sum())
        wrmse = (
            math.sqrt(float((w[:, None] * res.pow(2)).sum()) / (res.shape[1] * wsum))
            if wsum > 0
            else 0.0
        )
        return rmse, maxe, wrmse

    # --------------------------------------------------------------- linear sub-problems
    def _solve_block(
        self, a: Tensor, b: Tensor, x_old: Tensor, pen: Tensor, x_pri: Tensor
    ) -> Tensor:
        """``min ||a z - b||² + λ ||pen (z - x_pri)||² + ε ||z - x_old||²`` (ε keeps it solvable)."""
        h = a.T @ a
        g = a.T @ b
        lam = self.lam
        reg = lam * pen
        eps = 1e-12 * float(h.diagonal().abs().max().clamp_min(1e-300))
        h = h + torch.diag(reg + eps)
        g = g + reg * x_pri + eps * x_old
        sol, info = torch.linalg.cholesky_ex(h)
        if int(info) != 0:
            return torch.linalg.lstsq(h, g[:, None]).solution[:, 0]
        return torch.cholesky_solve(g[:, None], sol)[:, 0]

    def _fit_boundaries(self, x: Tensor, fresh: bool = False) -> Tensor:
        """Solve the left then the right boundary exactly with the cores fixed (alternating twice)."""
        for _ in range(2 if fresh else 1):
            x = self._solve_left(x)
            x = self._solve_right(x)
        return x

    def _solve_left(self, x: Tensor) -> Tensor:
        left, cores, right = self.unpack(x)
        _, ws = _states(left, cores, right, self.phis)
        m, p, q = self.m, self.p, self.q
        a = torch.einsum("xy,bqa->bxqya", torch.eye(p, dtype=F64), ws[0]).reshape(m * p * q, -1)
        a = self._weighted_rows(a)
        b = self._weighted(self.y).reshape(-1)
        sl = slice(self.offsets[0], self.offsets[1])
        x = x.clone()
        x[sl] = self._solve_block(a, b, x[sl], self.pen[sl], self.x_prior[sl])
        return x

    def _solve_right(self, x: Tensor) -> Tensor:
        left, cores, right = self.unpack(x)
        ls, _ = _states(left, cores, right, self.phis)
        m, p, q = self.m, self.p, self.q
        a = torch.einsum("bpc,xy->bpxcy", ls[-1], torch.eye(q, dtype=F64)).reshape(m * p * q, -1)
        a = self._weighted_rows(a)
        b = self._weighted(self.y).reshape(-1)
        sl = slice(self.offsets[-2], self.offsets[-1])
        x = x.clone()
        x[sl] = self._solve_block(a, b, x[sl], self.pen[sl], self.x_prior[sl])
        return x

    def _weighted_rows(self, a: Tensor) -> Tensor:
        if self.sqrt_w is None:
            return a
        return a * self.sqrt_w.repeat_interleave(self.p * self.q)[:, None]

    def als(self, x: Tensor, sweeps: int) -> Tensor:
        """Alternating least squares: each core solved exactly with the others fixed."""
        d = len(self.sizes)
        b = self._weighted(self.y).reshape(-1)
        for _ in range(sweeps):
            for order in (range(d), range(d - 1, -1, -1)):
                for k in order:
                    left, cores, right = self.unpack(x)
                    ls, ws = _states(left, cores, right, self.phis)
                    a = self._weighted_rows(_core_design(ls[k], self.phis[k], ws[k + 1]))
                    sl = slice(self.offsets[k + 1], self.offsets[k + 2])
                    x = x.clone()
                    x[sl] = self._solve_block(a, b, x[sl], self.pen[sl], self.x_prior[sl])
                    if not self.has_prior:
                        x = self._balance(x)
                x = self._fit_boundaries(x)
        return x

    def _balance(self, x: Tensor) -> Tensor:
        """Rescale cores and boundaries to equal norms (a gauge move: f is unchanged)."""
        left, cores, right = self.unpack(x)
        norms = [left.norm()] + [c.norm() for c in cores] + [right.norm()]
        if any(float(n) == 0.0 or not math.isfinite(float(n)) for n in norms):
            return x
        logs = torch.stack([n.log() for n in norms])
        target = logs.mean()
        factors = (target - logs).exp()
        parts = (
            [left * factors[0]]
            + [c * f for c, f in zip(cores, factors[1:-1], strict=True)]
            + [right * factors[-1]]
        )
        return self.pack(parts[0], parts[1:-1], parts[-1])

    # --------------------------------------------------------------- Levenberg-Marquardt
    def gradient(self, x: Tensor, e: Tensor, jac: Tensor) -> Tensor:
        return jac.T @ e + self.lam * self.pen * (x - self.x_prior)


class _LM:
    """A resumable Levenberg-Marquardt run on ``||e(x)||² + λ ||pen ⊙ (x - x_prior)||²``.

    Step (Nielsen's damping update, μ I damping because the TT gauge makes ``JᵀJ`` singular):
    ``(JᵀJ + λ diag(pen) + μ I) δ = -(Jᵀe + λ pen ⊙ (x - x_prior))``; accept when the gain
    ratio ``ρ = actual / predicted decrease > 0``.
    """

    def __init__(self, problem: _Problem, x: Tensor, tol: float) -> None:
        self.pb = problem
        self.x = x
        self.floor = (tol / problem.scale) ** 2 * problem.m * problem.model.out_features * 1e-2
        self.e, self.jac = problem.residual_and_jacobian(x)
        self.cost = problem.objective(x, self.e)
        self.mu = -1.0
        self.nu = 2.0
        self.iterations = 0
        self.reason = "max_iterations"
        self.done = False
        self._n_small = 0

    def run(self, n: int) -> None:
        pb = self.pb
        pen_l = pb.lam * pb.pen
        eye = torch.eye(pb.n_params, dtype=F64)
        for _ in range(n):
            if self.done:
                return
            g = pb.gradient(self.x, self.e, self.jac)
            if self.cost <= self.floor:
                self.reason, self.done = "residual_floor", True
                return
            if float(g.abs().max()) <= 1e-13 * max(1.0, self.cost):
                self.reason, self.done = "gtol", True
                return
            h = self.jac.T @ self.jac + torch.diag(pen_l)
            if self.mu < 0:
                self.mu = 1e-3 * float(h.diagonal().max())
            self.iterations += 1
            while True:
                chol, info = torch.linalg.cholesky_ex(h + self.mu * eye)
                if int(info) == 0:
                    delta = -torch.cholesky_solve(g[:, None], chol)[:, 0]
                    x_new = self.x + delta
                    e_new = pb.residual(x_new)
                    cost_new = pb.objective(x_new, e_new)
                    # predicted decrease of the objective (no 1/2 factor): -2 δᵀg - δᵀHδ
                    pred = float(-2.0 * (delta @ g) - delta @ (h @ delta))
                    actual = self.cost - cost_new
                    rho = actual / pred if pred > 0 else -1.0
                    if rho > 0 and math.isfinite(cost_new):
                        break
                self.mu *= self.nu
                self.nu *= 2.0
                if self.mu > 1e30:
                    self.reason, self.done = "damping", True
                    return
            self.mu *= max(1.0 / 3.0, 1.0 - (2.0 * rho - 1.0) ** 3)
            self.nu = 2.0
            small_step = float(delta.norm()) <= 1e-12 * (float(self.x.norm()) + 1e-12)
            small_change = actual <= 1e-12 * self.cost
            if not pb.has_prior:
                # Gauge move (f unchanged, weight decay not increased): equal norms along the
                # train keep JᵀJ well scaled; measured 14/16 vs 12/16 exact recoveries (7R).
                x_new = pb._balance(x_new)
                cost_new = pb.objective(x_new)
            self.x, self.cost = x_new, cost_new
            self.e, self.jac = pb.residual_and_jacobian(self.x)
            self._n_small = self._n_small + 1 if (small_step or small_change) else 0
            if self._n_small >= 3:
                self.reason, self.done = "ftol", True
                return

    def result(self) -> _StartResult:
        pb = self.pb
        rmse, maxe, wrmse = pb.errors(self.x)
        # Converged: stopped at a stationary point or at the residual floor. For "ftol" (three
        # negligible steps in a row) and "damping" also require a small gradient, so that a
        # crawl does not count.
        converged = self.reason in ("residual_floor", "gtol")
        if self.reason in ("ftol", "damping"):
            g = pb.gradient(self.x, self.e, self.jac)
            converged = float(g.abs().max()) <= 1e-6 * max(1.0, math.sqrt(self.cost))
        return _StartResult(
            x=self.x,
            objective=self.cost * pb.scale**2,
            rmse=rmse,
            weighted_rmse=wrmse,
            max_error=maxe,
            iterations=self.iterations,
            reason=self.reason,
            converged=converged,
        )
