"""What the online learners (:mod:`kbmap_torch.online`) need from a model linear in its net.

A learner works on any module that is linear in its control net and offers its feature rows:
``control_net (N, out)``, ``features(theta, dtype=...)`` and ``joint_bases(theta)`` (the
per-joint basis vectors whose Kronecker product is the feature row), ``joint_types`` and the
revolute ``basis_matrix`` (the compiled step builds the row itself from it). That is checked by
capability (:func:`check_model`), not by class; :class:`~kbmap_torch.KBMapLayer` offers it.
Here too: the validated ``(θ, p)`` pairs in float64, the float64 copy of the net and its
write-back, and the fast single-sample feature row.
"""

from __future__ import annotations

import copy
from typing import TYPE_CHECKING, Any

import numpy as np
import torch
from torch import Tensor

from ._batch import as_float_tensor, check_finite, flatten

if TYPE_CHECKING:  # pragma: no cover
    from .layer import KBMapLayer

__all__ = [
    "F64",
    "FeatureRow",
    "check_model",
    "check_no_grad",
    "features64",
    "net_t",
    "pairs",
    "write_back",
]

F64 = torch.float64
_CPU = torch.device("cpu")


# What a learner needs from a model (checked by capability, not by class): a module linear in
# its control net, with its feature rows, per-joint basis vectors and the revolute basis matrix
# (the compiled step's), as KBMapLayer offers them.
_CAPABILITIES = ("control_net", "features", "joint_bases", "joint_types", "basis_matrix")


def check_model(model: Any) -> None:
    missing = [a for a in _CAPABILITIES if not hasattr(model, a)]
    if missing or not isinstance(model, torch.nn.Module):
        raise TypeError(
            f"model: expected a KBMapLayer (a module linear in its control net, with "
            f"{', '.join(_CAPABILITIES)}), got {type(model).__name__}"
        )


def pairs(model: KBMapLayer, theta: Any, target: Any) -> tuple[Tensor, Tensor, torch.Size]:
    """Validate ``theta (..., d)``/``target (..., out)``; return float64 ``(B, d)``, ``(B, out)``."""
    t = as_float_tensor(theta, "theta")
    p = as_float_tensor(target, "target")
    d, o = model.n_joints, model.out_features
    if t.dim() == 0 or t.shape[-1] != d:
        raise ValueError(f"theta: expected shape (..., {d}) ({d} joints), got {tuple(t.shape)}")
    if p.dim() == 0 or p.shape[-1] != o:
        raise ValueError(f"target: expected shape (..., {o}) ({o} outputs), got {tuple(p.shape)}")
    if t.shape[:-1] != p.shape[:-1]:
        raise ValueError(
            f"theta {tuple(t.shape)} and target {tuple(p.shape)} must have the same batch shape"
        )
    check_finite(t, "theta")
    check_finite(p, "target")
    t2, batch = flatten(t.to(dtype=F64, device=model.device))
    p2, _ = flatten(p.to(dtype=F64, device=model.device))
    return t2, p2, batch


def features64(model: KBMapLayer, theta: Tensor) -> Tensor:
    """Exact float64 features ``(B, N)`` of float64 ``theta (B, d)`` (``model.features``)."""
    return model.features(theta, dtype=F64)


def net_t(model: KBMapLayer) -> Tensor:
    """A float64 copy of the control net, transposed and contiguous: ``(out, N)``."""
    return model.control_net.detach().T.to(F64).contiguous()


def check_no_grad(theta: Any, target: Any, where: str) -> None:
    """Online updates are not differentiable: refuse inputs that expect a gradient."""
    for name, x in (("theta", theta), ("target", target)):
        if isinstance(x, Tensor) and x.requires_grad:
            raise ValueError(
                f"{where}: {name} requires grad, but an online update is not differentiable "
                f"(the model is changed in place under no_grad); pass {name}.detach()"
            )


def write_back(model: KBMapLayer, g_t: Tensor, check: bool = False) -> None:
    """Copy the transposed float64 net ``g_t (out, N)`` into ``model.control_net`` (no_grad).

    ``check``: refuse (``ValueError``, model unchanged) a net holding NaN/inf.
    """
    if check and not bool(torch.isfinite(g_t).all()):
        raise ValueError(
            "the update overflowed: the new control net would hold NaN/inf (targets too "
            "large for float64?); the model was left unchanged"
        )
    with torch.no_grad():
        model.control_net.copy_(g_t.T)


class FeatureRow:
    """Fast exact float64 feature row ``w(θ) (N,)`` of one sample, constants built once.

    Equivalent to ``model.features(theta[None], dtype=torch.float64)[0]`` (tested) without the
    per-call validation, for the single-sample hot path.
    """

    def __init__(self, model: KBMapLayer) -> None:
        # A float64 CPU twin of the model carries exactly derived float64 constants; its inputs
        # are checked by the learner (`_check_row`).
        self._twin = copy.deepcopy(model).to(device=_CPU, dtype=F64)
        self._twin.validate = False
        self.all_revolute = all(t == "revolute" for t in model.joint_types)
        # φ = [1, cos, sin] @ Mᵀ; numpy copies of the constants: a single row is a few dozen
        # element-wise ops on vectors of 3 ... N entries, which numpy dispatches at a fraction
        # of torch's per-operator cost (and with no BLAS call, so no thread pool either; the
        # step: docs/benchmarks.md, Online learning).
        m = self._twin.basis_matrix.numpy()
        self._m0, self._m1, self._m2 = m[:, 0].copy(), m[:, 1].copy(), m[:, 2].copy()
        self.basis_np = np.ascontiguousarray(m, dtype=np.float64)  # (3, 3): the compiled step's

    def row(self, th: np.ndarray) -> np.ndarray:
        """``th (d,)`` float64 numpy -> ``(N,)`` numpy."""
        if self.all_revolute:
            return self.row_np(th)
        rows = tuple(r[0] for r in self._twin.joint_bases(torch.from_numpy(th)[None]))
        res = rows[0]
        for r in rows[1:]:
            res = torch.outer(res, r).view(-1)
        return res.numpy()

    def row_np(self, th: np.ndarray) -> np.ndarray:
        """``th (d,)`` float64 numpy -> ``(N,)`` numpy (all-revolute layers only)."""
        phi = self._m0 + np.cos(th)[:, None] * self._m1 + np.sin(th)[:, None] * self._m2
        out = phi[0]
        for r in phi[1:]:
            out = np.multiply.outer(out, r).reshape(-1)  # joint 1 most significant (C order)
        return out
