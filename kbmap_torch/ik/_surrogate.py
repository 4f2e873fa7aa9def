r"""A tensor-train twin of a dense KB-Map for the iterations of a large IK batch.

A dense KB-Map's forward + Jacobian costs ``O(3^d · out)`` per row (``d = 7``: 2187 control
points, ~0.2 MFLOP per row with the Jacobian): in a batch of 1000 targets it is the largest share
of an IK iteration. The same function written as a tensor train,
``f(θ) = L · C_1(θ_1) ⋯ C_d(θ_d) · R`` with ``C_k = Σ_j φ_j(θ_k) G_k[j]`` ``(r x r)``, costs
``O(d · 3 · r² · out)`` per row; a rigid chain's KB-Map has TT rank ≤ 4 exactly (MATH.md), so
:meth:`~kbmap_torch.TensorTrainKBMap.from_dense` (TT-SVD of the control tensor)
reproduces it to round-off.

:func:`tt_twin` builds that twin and *measures* it: on probe configurations drawn in the joint
limits it compares the twin's outputs with the dense model's. The twin is used only when the
largest difference is at most ``1 %`` of the tolerance it matters for (``pos_tol`` on the
position outputs, ``rot_tol`` on the rotation entries of a pose model) -- a fit to noisy data
has a control tensor of high TT rank, its twin fails the probe, and the solver keeps the dense
model. The solver then iterates on the twin with each tolerance reduced by twice the measured
difference, and :func:`~kbmap_torch.ik._common.finish` checks every restart on the dense model
itself: what an :class:`~kbmap_torch.ik.IKResult` reports converged is converged on the
caller's model.

Twins are cached per model and invalidated when the control net changes (its version counter,
storage, dtype or device).
"""

from __future__ import annotations

import warnings
import weakref
from dataclasses import dataclass
from typing import Any

import torch

from ..layer import KBMapLayer
from ..tensor_train import TensorTrainKBMap
from ._common import JointLimits

__all__ = ["MIN_CONTROL_POINTS", "PROBES", "TwinCheck", "tt_twin"]

MIN_CONTROL_POINTS = 243
"""Below ``3^5`` control points the dense forward is cheap enough (measured: no gain at d = 4)."""
PROBES = 256
"""Probe configurations of the twin check (uniform in the solver's joint limits, seed 0)."""
_SHARE = 0.01  # the twin's largest probe difference, as a share of each tolerance


@dataclass(frozen=True)
class TwinCheck:
    """A twin (``None``: it could not be built) and its measured largest output differences on
    the probes (position outputs, rotation entries)."""

    twin: TensorTrainKBMap | None
    pos_diff: float
    rot_diff: float
    orth_dev: float = 0.0
    """Largest ``|R̂ᵀR̂ - I|`` entry of the twin's rotation block on the probes (0: position)."""

    def polar_steps(self, rot_tol: float) -> int:
        """Newton-Schulz steps the iterations need on the twin's rotation block: one step leaves
        an error of ~``0.375 dev²`` (``X = R(I + E)``, ``dev ≈ 2|E|``: ``X₁ = R(I - 1.5 E²)``),
        so one step when that is at most ``1e-3 · rot_tol``, else two (the general default)."""
        return 1 if 0.375 * self.orth_dev**2 <= 1e-3 * rot_tol else 2


_CACHE: weakref.WeakKeyDictionary[KBMapLayer, tuple[tuple[Any, ...], TwinCheck]] = (
    weakref.WeakKeyDictionary()
)


def _key(model: KBMapLayer, lim: JointLimits) -> tuple[Any, ...]:
    net = model.control_net
    return (net._version, net.data_ptr(), net.dtype, net.device, id(lim))


def _build(model: KBMapLayer, lim: JointLimits) -> TwinCheck:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)  # the probe below decides, not the warning
        twin = TensorTrainKBMap.from_dense(model, rank=4).to(
            dtype=model.control_net.dtype, device=model.control_net.device
        )
    twin.requires_grad_(False)
    gen = torch.Generator(device=lim.device)
    gen.manual_seed(0)
    q = lim.sample((PROBES,), gen)
    with torch.no_grad():
        f_twin = twin(q)
        diff = (f_twin - model(q)).abs()
    if not bool(torch.isfinite(diff).all()):
        return TwinCheck(None, float("inf"), float("inf"))
    pos = float(diff[:, :3].max())
    rot = float(diff[:, 3:].max()) if diff.shape[1] > 3 else 0.0
    orth = 0.0
    if diff.shape[1] == 12:
        r = f_twin[:, 3:12].reshape(-1, 3, 3)
        eye = torch.eye(3, dtype=r.dtype, device=r.device)
        orth = float((r.mT @ r - eye).abs().max())
    return TwinCheck(twin, pos, rot, orth)


def tt_twin(
    model: Any, lim: JointLimits, pos_tol: float, rot_tol: float, pose: bool
) -> TwinCheck | None:
    """The measured TT twin of ``model`` if it may replace it in the iterations, else ``None``.

    ``None`` when ``model`` is not a :class:`~kbmap_torch.KBMapLayer` (a ``ChainModel``, a
    user's module), is small (fewer than :data:`MIN_CONTROL_POINTS` control points), has
    ``prismatic="quadratic"`` joints, or when the twin's largest probe difference exceeds
    ``1 %`` of ``pos_tol`` (position outputs) or of ``rot_tol`` (rotation entries, ``pose``).
    """
    if not isinstance(model, KBMapLayer) or model.num_control_points < MIN_CONTROL_POINTS:
        return None
    if model.out_features not in (3, 12):
        return None
    if model.prismatic != "affine" and any(t == "prismatic" for t in model.joint_types):
        return None
    key = _key(model, lim)
    hit = _CACHE.get(model)
    if hit is None or hit[0] != key:
        hit = (key, _build(model, lim))
        _CACHE[model] = hit
    chk = hit[1]
    if chk.twin is None or chk.pos_diff > _SHARE * pos_tol:
        return None
    if pose and chk.rot_diff > _SHARE * rot_tol:
        return None
    return chk
