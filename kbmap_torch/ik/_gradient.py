"""Gradient-based IK through autograd (Adam or L-BFGS), with an optional extra cost."""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

import torch
from torch import Tensor

from ._common import (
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
from ._options import GradientStopping

__all__ = ["GradientIK"]

ExtraCost = Callable[[Tensor], Tensor]


class GradientIK(TaskMixin):
    r"""IK by minimising the task cost plus an optional extra cost with a gradient optimiser.

    Per target and restart the objective is

    .. code-block:: text

        c(q) = w_p ||p* - p(q)||² + (w_o / 2) ||R* - R(q)||²_F  +  extra_cost(q)

    on the model's 12 (or 3) output features (``(w_o/2)||R* - R||²_F ≈ w_o φ²`` for a small
    rotation error φ), differentiated by autograd through ``model.forward``. ``extra_cost(q
    (M, d)) -> (M,)`` is any differentiable per-row cost (a rest posture
    ``k ||q - q_rest||²``, a joint-limit barrier, ...; the paper's "extra optimisation
    term"); it can change from one :meth:`solve` call to the next without relearning.

    Optimisers (all ``N · R`` problems in one batch, each row optimised independently, joints
    projected into the limits after every step):

    * ``"lbfgs"`` (default): L-BFGS per row (history 8, two-loop recursion) with a per-row
      backtracking Armijo line search; converges like a quasi-Newton method;
    * ``"adam"``: Adam with per-row bias correction and a per-row step size that shrinks (x0.7)
      when the row's objective went up and grows (x1.1, up to ``lr``) when it went down, so
      rows settle instead of oscillating at ``lr``. Simple but slow to reach 1 mm / 0.01 rad on
      pose targets (hundreds of iterations); prefer L-BFGS or DLS there.

    Stopping (:class:`~kbmap_torch.ik.GradientStopping`): without an extra cost a target stops
    as soon as one of its restarts meets the tolerances. With one, convergence alone is not
    enough (the extra term keeps improving the posture): a restart stops when it is within
    tolerance and its best objective has not improved by ``ftol`` (relative) for ``patience``
    iterations; any restart stops when its best objective (or error) has not improved for
    ``patience`` iterations. Each restart returns its best iterate (within tolerance first, then
    lowest objective), and among a target's converged restarts the one with the lowest
    objective is chosen. An extra cost that is not finite where the task cost is raises a
    ``ValueError`` (it would otherwise silently stop the restart).

    Args:
        model: an :class:`~kbmap_torch.ik.IKModel` whose ``forward`` is differentiable.
        joint_limits: as for :class:`~kbmap_torch.ik.DampedLeastSquaresIK`.
        optimizer: ``"lbfgs"`` or ``"adam"``.
        num_restarts: restarts per target (uniform in the limits, seeded per call).
        lr: step size (Adam, default 0.3 rad) or initial step scale without curvature history
            (L-BFGS, default 1.0).
        pos_tol, rot_tol: tolerances (metres, radians).
        seed: restart seed, an int in ``[0, 2⁶⁴)``.
        extra_cost: default extra cost (overridden by ``solve(..., extra_cost=...)``).
        position_weight, orientation_weight: ``w_p``, ``w_o``.
        joint_types: per-joint types overriding ``model.joint_types``.
        stopping: iterations and the stopping rule above
            (:class:`~kbmap_torch.ik.GradientStopping`).
    """

    def __init__(
        self,
        model: Any,
        *,
        joint_limits: Any,
        optimizer: str = "lbfgs",
        num_restarts: int = 8,
        lr: float | None = None,
        pos_tol: float = 1e-3,
        rot_tol: float = 1e-2,
        seed: int = 0,
        extra_cost: ExtraCost | None = None,
        position_weight: float = 1.0,
        orientation_weight: float = 1.0,
        joint_types: Any = None,
        stopping: GradientStopping | None = None,
    ) -> None:
        if optimizer not in ("adam", "lbfgs"):
            raise ValueError(f"optimizer must be 'adam' or 'lbfgs', got {optimizer!r}")
        self.n_joints, self.out_features = check_model(model)
        self.model = model
        self.optimizer = optimizer
        self._init_limits(joint_limits, joint_types)
        self.num_restarts = check_positive_int(num_restarts, "num_restarts")
        if stopping is None:
            stopping = GradientStopping()
        if not isinstance(stopping, GradientStopping):
            raise TypeError(
                f"stopping: expected a kbmap_torch.ik.GradientStopping, got {stopping!r}"
            )
        self.stopping = stopping
        adam = optimizer == "adam"
        self.max_iterations = stopping.max_iterations or (1000 if adam else 100)
        self.patience = stopping.patience or (100 if adam else 20)
        self.ftol = float(stopping.ftol)
        self.lr = float(lr if lr is not None else (0.3 if adam else 1.0))
        if not (math.isfinite(self.lr) and self.lr > 0):
            raise ValueError(f"lr must be a positive float, got {lr!r}")
        check_tolerances(pos_tol, rot_tol)
        self.pos_tol, self.rot_tol = float(pos_tol), float(rot_tol)
        self.seed = check_seed(seed)
        self.extra_cost = _check_callable(extra_cost)
        self.position_weight = float(position_weight)
        self.orientation_weight = float(orientation_weight)

    def __repr__(self) -> str:
        return (
            f"GradientIK(optimizer={self.optimizer!r}, n_joints={self.n_joints}, "
            f"out_features={self.out_features}, num_restarts={self.num_restarts}, lr={self.lr}, "
            f"max_iterations={self.max_iterations}, dtype={self.dtype})"
        )

    def solve(
        self,
        targets: Any,
        q0: Any = None,
        extra_cost: ExtraCost | None = None,
        *,
        differentiable: bool = False,
    ) -> IKResult:
        """Solve IK; arguments as :meth:`DampedLeastSquaresIK.solve`.

        Args:
            targets: ``(..., 3)`` positions or ``(..., 4, 4)`` poses (12-output model).
            q0: optional ``(..., d)`` warm start (first restart).
            extra_cost: ``q (M, d) -> (M,)`` for this call (default: the constructor's).
            differentiable: see :func:`~kbmap_torch.ik.differentiable_ik` (not with an extra
                cost).

        Returns:
            An :class:`~kbmap_torch.ik.IKResult` (``linear_solve_failures`` is 0).
        """
        extra = _check_callable(extra_cost) if extra_cost is not None else self.extra_cost
        if differentiable:
            if extra is not None:
                raise ValueError(
                    "differentiable=True with an extra_cost is not supported: the implicit "
                    "derivative would need the extra cost's Hessian"
                )
            from ._implicit import differentiable_ik

            return differentiable_ik(self, targets, q0)
        task = self.task(targets)
        with torch.no_grad():
            q_init = initial_configs(
                self.limits, task.n, self.num_restarts, self.seed, q0, task.batch
            )
        return self._solve(task, q_init, extra, prefer_first=q0 is not None and extra is None)

    # ------------------------------------------------------------------ internals
    def _objective(
        self, task: Task, q: Tensor, tidx: Tensor, extra: ExtraCost | None
    ) -> tuple[Tensor, Tensor, Tensor]:
        """``(total (M,), task cost (M,), f (M, out))`` at ``q`` (with autograd)."""
        f = self.model.forward(q)
        r = task.y[tidx] - f[:, : task.k]
        cost = (r * r * task.weight).sum(-1)
        total = cost
        if extra is not None:
            ec = extra(q)
            if not isinstance(ec, Tensor) or tuple(ec.shape) != (q.shape[0],):
                raise ValueError(
                    f"extra_cost must return a tensor of shape ({q.shape[0]},) (one cost per "
                    f"row of q), got {tuple(ec.shape) if isinstance(ec, Tensor) else type(ec)}"
                )
            ec = ec.to(cost)
            bad = ~torch.isfinite(ec) & torch.isfinite(cost)
            if bool(bad.any()):
                k = int(torch.nonzero(bad)[0, 0])
                raise ValueError(
                    f"extra_cost returned {float(ec[k])} for row {k} (q = {q[k].tolist()}): it "
                    "must be finite wherever the model is"
                )
            total = cost + ec
        return total, cost, f

    def _solve(
        self, task: Task, q_init: Tensor, extra: ExtraCost | None, prefer_first: bool = False
    ) -> IKResult:
        n, big_r, d = task.n, self.num_restarts, self.n_joints
        lim, dev = self.limits, task.y.device
        m = n * big_r
        tidx = torch.arange(n, device=dev).repeat_interleave(big_r)
        q = q_init.reshape(m, d).clone()
        # best iterate per row: within tolerance with the lowest objective, else lowest error
        best_q = q.clone()
        best_obj = q.new_full((m,), math.inf)
        best_err = q.new_full((m,), math.inf)
        has_feasible = torch.zeros(m, dtype=torch.bool, device=dev)
        since = torch.zeros(m, dtype=torch.long, device=dev)
        active = torch.ones(m, dtype=torch.bool, device=dev)
        done = torch.zeros(n, dtype=torch.bool, device=dev)
        stepper: _BatchAdam | _BatchLBFGS
        stepper = _BatchAdam(q, self.lr) if self.optimizer == "adam" else _BatchLBFGS(q, self.lr)

        def row_objective(qr: Tensor, tr: Tensor) -> Tensor:
            return self._objective(task, qr, tidx[tr], extra)[0]

        loops = 0
        for _ in range(self.max_iterations):
            if not bool(active.any()):
                break
            loops += 1
            rows = torch.nonzero(active).flatten()
            q_var = q[rows].detach().requires_grad_(True)
            with torch.enable_grad():
                total, _, f = self._objective(task, q_var, tidx[rows], extra)
                grad = torch.autograd.grad(total.sum(), q_var)[0]
            with torch.no_grad():
                total = total.detach()
                ep, er = task.errors(f.detach(), tidx[rows], exact=False)
                feas = (ep <= self.pos_tol) & (er <= self.rot_tol) & torch.isfinite(total)
                err = torch.maximum(ep / self.pos_tol, er / self.rot_tol)
                err = torch.nan_to_num(err, nan=math.inf)
                # ---- best-iterate bookkeeping
                hf = has_feasible[rows]
                b_obj, b_err = best_obj[rows], best_err[rows]
                better_f = feas & (~hf | (total < b_obj))
                better_i = ~feas & ~hf & (err < b_err)
                better = better_f | better_i
                margin = self.ftol * torch.clamp(b_obj.abs(), min=1e-12)
                improved = torch.where(
                    feas,
                    ~hf | (total < b_obj - margin),
                    ~hf & (err < b_err * (1.0 - self.ftol)),
                )
                best_q[rows] = torch.where(better[:, None], q[rows], best_q[rows])
                best_obj[rows] = torch.where(better_f, total, b_obj)
                best_err[rows] = torch.where(better_i, err, torch.where(feas, 0.0, b_err))
                has_feasible[rows] = hf | feas
                since[rows] = torch.where(improved, 0, since[rows] + 1)
                # ---- stopping
                if extra is None:
                    if bool(feas.any()):
                        done[tidx[rows[feas]]] = True
                else:
                    settled = has_feasible[rows] & (since[rows] >= self.patience)
                    if bool(settled.any()):
                        done[tidx[rows[settled]]] = True
                active = active & ~done[tidx] & (since < self.patience)
                if not bool(active.any()):
                    break
                # ---- step
                if isinstance(stepper, _BatchAdam):
                    stepper.step(q, rows, grad, total, active[rows], lim)
                else:
                    stepper.step(q, rows, grad, total, active[rows], lim, row_objective)
        objective = None
        if extra is not None:
            with torch.no_grad():
                objective = self._objective(task, best_q, tidx, extra)[0].reshape(n, big_r)
        with torch.no_grad():
            return finish(
                self.model,
                task,
                best_q.reshape(n, big_r, d),
                pos_tol=self.pos_tol,
                rot_tol=self.rot_tol,
                iterations=loops,
                objective=objective,
                prefer_first=prefer_first,
            )


class _BatchAdam:
    """Adam on the rows of ``q (M, d)`` with per-row step counts and step sizes."""

    down = 0.7
    grow = 1.1

    def __init__(self, q: Tensor, lr: float, betas: tuple[float, float] = (0.9, 0.999)) -> None:
        m = q.shape[0]
        self.m1 = torch.zeros_like(q)
        self.m2 = torch.zeros_like(q)
        self.t = torch.zeros(m, dtype=q.dtype, device=q.device)
        self.lr_max = lr
        self.lr = q.new_full((m,), lr)
        self.prev = q.new_full((m,), math.inf)
        self.b1, self.b2 = betas
        self.eps = 1e3 * torch.finfo(q.dtype).eps

    def step(
        self, q: Tensor, rows: Tensor, grad: Tensor, total: Tensor, keep: Tensor, lim: JointLimits
    ) -> None:
        rows, grad, total = rows[keep], grad[keep], total[keep]
        # bold driver: halve the step of rows whose objective went up, grow it otherwise
        up = total > self.prev[rows]
        self.lr[rows] = torch.where(
            up, self.lr[rows] * self.down, torch.clamp(self.lr[rows] * self.grow, max=self.lr_max)
        )
        self.prev[rows] = total
        t = self.t[rows] + 1
        self.t[rows] = t
        grad = torch.nan_to_num(grad, nan=0.0, posinf=0.0, neginf=0.0)
        m1 = self.b1 * self.m1[rows] + (1 - self.b1) * grad
        m2 = self.b2 * self.m2[rows] + (1 - self.b2) * grad * grad
        self.m1[rows], self.m2[rows] = m1, m2
        mhat = m1 / (1 - self.b1 ** t[:, None])
        vhat = m2 / (1 - self.b2 ** t[:, None])
        q[rows] = lim.project(q[rows] - self.lr[rows, None] * mhat / (vhat.sqrt() + self.eps))


class _BatchLBFGS:
    """L-BFGS on every row of ``q (M, d)`` independently: per-row history (two-loop
    recursion) and a per-row backtracking (Armijo) line search, all rows batched."""

    def __init__(self, q: Tensor, lr: float, history: int = 8) -> None:
        m, d = q.shape
        self.s = q.new_zeros(m, history, d)
        self.y = q.new_zeros(m, history, d)
        self.rho = q.new_zeros(m, history)  # 0 marks an empty or rejected pair
        self.g_prev = torch.zeros_like(q)
        self.s_prev = torch.zeros_like(q)
        self.pending = torch.zeros(m, dtype=torch.bool, device=q.device)
        self.lr = lr
        self.eps = torch.finfo(q.dtype).eps

    def _push(self, rows: Tensor, s: Tensor, y: Tensor) -> None:
        sy = (s * y).sum(-1)
        valid = sy > self.eps * (y * y).sum(-1).clamp(min=1e-300) ** 0.5 * (s * s).sum(-1) ** 0.5
        rho = torch.where(valid, 1.0 / torch.where(valid, sy, 1.0), 0.0)
        self.s[rows] = torch.cat([s[:, None], self.s[rows, :-1]], dim=1)
        self.y[rows] = torch.cat([y[:, None], self.y[rows, :-1]], dim=1)
        self.rho[rows] = torch.cat([rho[:, None], self.rho[rows, :-1]], dim=1)

    def _direction(self, rows: Tensor, grad: Tensor) -> Tensor:
        s, y, rho = self.s[rows], self.y[rows], self.rho[rows]
        qv = grad.clone()
        alphas = []
        for i in range(s.shape[1]):  # newest to oldest
            a = rho[:, i] * (s[:, i] * qv).sum(-1)
            qv = qv - a[:, None] * y[:, i]
            alphas.append(a)
        yy = (y[:, 0] * y[:, 0]).sum(-1)
        gamma = torch.where(rho[:, 0] > 0, 1.0 / (rho[:, 0] * yy.clamp(min=1e-300)), self.lr)
        r = gamma[:, None] * qv
        for i in reversed(range(s.shape[1])):
            b = rho[:, i] * (y[:, i] * r).sum(-1)
            r = r + s[:, i] * (alphas[i] - b)[:, None]
        return -r

    def step(
        self,
        q: Tensor,
        rows: Tensor,
        grad: Tensor,
        total: Tensor,
        keep: Tensor,
        lim: JointLimits,
        objective: Callable[[Tensor, Tensor], Tensor],
    ) -> None:
        rows, grad, total = rows[keep], grad[keep], total[keep]
        grad = torch.nan_to_num(grad, nan=0.0, posinf=0.0, neginf=0.0)
        pend = self.pending[rows]
        if bool(pend.any()):
            pr = rows[pend]
            self._push(pr, self.s_prev[pr], grad[pend] - self.g_prev[pr])
        direction = self._direction(rows, grad)
        slope = (direction * grad).sum(-1)
        bad = ~(slope < 0) | ~torch.isfinite(slope)  # not a descent direction: reset
        if bool(bad.any()):
            self.rho[rows[bad]] = 0.0
            direction = torch.where(bad[:, None], -self.lr * grad, direction)
            slope = torch.where(bad, -self.lr * (grad * grad).sum(-1), slope)
        q0 = q[rows]
        t = torch.ones_like(total)
        q_new = q0
        todo = torch.ones_like(bad)
        for _ in range(12):  # backtracking: t = 1, 1/2, 1/4, ...
            idx = torch.nonzero(todo).flatten()
            trial = lim.project(q0[idx] + t[idx, None] * direction[idx])
            f_t = objective(trial, rows[idx])
            ok = torch.isfinite(f_t) & (f_t <= total[idx] + 1e-4 * t[idx] * slope[idx])
            q_new = q_new.clone()
            q_new[idx[ok]] = trial[ok]
            todo[idx[ok]] = False
            t[idx[~ok]] = t[idx[~ok]] * 0.5
            if not bool(todo.any()):
                break
        self.s_prev[rows] = q_new - q0
        self.g_prev[rows] = grad
        self.pending[rows] = ~todo  # a row whose line search failed starts afresh
        self.rho[rows[todo]] = 0.0
        q[rows] = q_new


def _check_callable(fn: Any) -> ExtraCost | None:
    if fn is not None and not callable(fn):
        raise ValueError(f"extra_cost must be callable q (M, d) -> (M,), got {type(fn).__name__}")
    return fn  # type: ignore[no-any-return]
