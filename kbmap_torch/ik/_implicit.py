r"""Differentiable IK by the implicit function theorem at the solution.

At a least-squares solution ``q*`` of ``min_q (y - f(q; G))ᵀ W (y - f(q; G))`` the optimality
condition is ``F(q, y, G) = Jᵀ W (y - f(q; G)) = 0``. Differentiating it (Gauss-Newton: the
``Σ r_i ∇²f_i`` term vanishes with a zero residual) gives

.. code-block:: text

    dq*/dy = (JᵀWJ + εI)⁻¹ JᵀW,       dq*/dG = -(JᵀWJ + εI)⁻¹ JᵀW ∂f/∂G,

``ε`` a tiny ridge (a redundant arm's ``JᵀWJ`` is singular; with it the derivative is the
minimum-norm joint change). Joints held on a bound by the solver get a zero derivative.

Targets the solver did not converge on (unreachable, stuck on a joint bound, out of
iterations) are not a solution of anything, so the formula above would give a meaningless
number there: their ``q`` gets a zero derivative and a ``RuntimeWarning`` names how many.

Implementation: with ``H = JᵀWJ + εI`` and ``J`` taken at ``q*`` as constants,
``δ = H⁻¹ Jᵀ W (y - f(q*; G))`` has value ~0 at the solution and exactly the derivatives
above w.r.t. ``y`` and ``G``; ``q = q* + δ - δ.detach()`` keeps the value ``q*`` and carries
them. This needs no custom ``autograd.Function`` and gives gradients for *any* parameter the
model's ``forward`` depends on (a KB-Map's ``control_net``), also second derivatives of ``δ``
if anyone wants them.
"""

from __future__ import annotations

import dataclasses
import warnings
from typing import Any

import torch

from ._common import IKResult
from ._model import evaluate

__all__ = ["differentiable_ik"]


def differentiable_ik(
    solver: Any, targets: Any, q0: Any = None, *, ridge: float = 1e-9
) -> IKResult:
    """Solve with ``solver`` and return ``q`` differentiable w.r.t. ``targets`` and the model.

    Args:
        solver: a :class:`DampedLeastSquaresIK` or :class:`GradientIK` (without extra cost).
        targets: ``(..., 3)`` or ``(..., 4, 4)`` targets, possibly ``requires_grad``.
        q0: optional warm start.
        ridge: ``ε`` relative to the largest diagonal entry of ``JᵀWJ`` per target.

    Returns:
        The solver's :class:`IKResult` with ``q`` replaced by a tensor of the same value whose
        gradient w.r.t. ``targets`` and the model's parameters is the implicit derivative (see
        the module docstring; exact at a zero-residual solution, the Gauss-Newton
        approximation otherwise). The pose derivative is that of the 12-feature residual; for a
        target perturbation that stays on SE(3) and a reachable target this is the same as for
        any other rotation residual. Targets that did not converge (``res.converged`` False)
        get a zero derivative and a ``RuntimeWarning``.
    """
    if getattr(solver, "extra_cost", None) is not None:
        raise ValueError(
            "differentiable_ik: the solver has an extra_cost; its implicit derivative would need "
            "the extra cost's Hessian (not supported)"
        )
    if not (ridge > 0):
        raise ValueError(f"ridge must be positive, got {ridge!r}")
    with torch.no_grad():
        res = solver.solve(_detached(targets), q0)
    task = solver.task(targets, keep_graph=True)
    model, lim = solver.model, solver.limits
    d = solver.n_joints
    q_star = res.q.reshape(-1, d).detach()
    if q_star.shape[0] == 0:
        return res
    with torch.no_grad():
        _, jac = evaluate(model, q_star)
        jac = jac[:, : task.k].detach()
        jw = jac * task.weight[:, None]
        a_mat = jac.mT @ jw
        free = (~lim.at_bound(q_star)).to(a_mat.dtype)
        eps = ridge * a_mat.diagonal(dim1=-2, dim2=-1).amax(-1).clamp(min=1e-30)
        h = a_mat * free[:, :, None] * free[:, None, :] + torch.diag_embed(1.0 - free)
        h = h + eps[:, None, None] * torch.eye(d, dtype=h.dtype, device=h.device)
        h_inv = torch.linalg.inv(h)  # (N, d, d): d is small, and it is reused in backward
        op = (h_inv * free[:, None, :]) @ (jw.mT * free[:, :, None])  # (N, d, k) = H⁻¹JᵀW
        conv = res.converged.reshape(-1)
        n_bad = int((~conv).sum())
        if n_bad:
            warnings.warn(
                f"differentiable_ik: {n_bad} of {conv.numel()} targets did not converge; their "
                "solutions get a zero derivative (there is no solution to differentiate)",
                RuntimeWarning,
                stacklevel=3,
            )
            op = op * conv[:, None, None].to(op.dtype)
    with torch.enable_grad():
        r = task.y - model.forward(q_star)[:, : task.k]
        delta = (op @ r[:, :, None])[:, :, 0]
        q = q_star + (delta - delta.detach())
    return dataclasses.replace(res, q=q.reshape(res.q.shape))


def _detached(targets: Any) -> Any:
    if isinstance(targets, torch.Tensor):
        return targets.detach()
    get = getattr(targets, "get_matrix", None)
    return get().detach() if callable(get) else targets
