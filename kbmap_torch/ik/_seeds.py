r"""Nearest-neighbour seeding of the first restarts (:attr:`~kbmap_torch.ik.Batching.seeds`).

A restart drawn uniformly in the joint limits starts, on average, far from its target: most of
an IK solve is spent walking there, and a restart that ends in a local minimum or against a
joint limit costs a full run before the next one starts. A *seed bank* of ``K`` configurations
drawn uniformly in the limits (a fixed generator seeded with the solver's seed) is evaluated
once on the model; the first ``s`` restarts (:attr:`~kbmap_torch.ik.Batching.seeded_restarts`)
of every target without a warm start then start from the ``s`` bank configurations whose model
outputs are nearest to the target in the solver's own feature cost ``rᵀ W r``
(:class:`~kbmap_torch.ik._common.Task`: ``w_p ||Δp||² + (w_o/2) ||ΔR||²_F``), nearest first.
Near neighbours in the task space are often on different IK branches (the same pose from
another elbow / wrist configuration), so the second seed is a real alternative when the first
ends in a local minimum. The uniform restarts follow in their usual order (each moved ``s``
places back, the last ``s`` dropped), so the restart set keeps its coverage and a target the
seeds do not solve sees the restarts it would have seen without them.

Measured (1000 random reachable pose targets, learned float32 model, 16 restarts, one thread,
medians of 11 interleaved rounds, loaded machine): against one seed, two seeded restarts cut
the rows x iterations by 13 % (panda) / 19 % (iiwa14) and the solve time by 16 % / 13 %, with
the same success; three to six seeds gave the same as two.

Cost: ``K`` model evaluations when the bank is (re)built (cached on the solver, rebuilt when the
model's parameters, dtype, device, the limits or the seed change), then one ``(N, k) @ (k, K)``
product and a ``topk`` per solve, in chunks of targets.
"""

from __future__ import annotations

from typing import Any

import torch
from torch import Tensor, nn

from ._common import JointLimits, Task

__all__ = ["seed_restarts"]

_CHUNK = 4096  # targets per distance block ((chunk, K) floats)


def _model_key(model: Any) -> tuple[Any, ...]:
    if isinstance(model, nn.Module):
        tensors = [*model.parameters(), *model.buffers()]
        return tuple((id(t), t._version, t.data_ptr(), t.dtype, t.device) for t in tensors)
    return (id(model),)


def _bank(solver: Any, lim: JointLimits, k: int) -> tuple[Tensor, Tensor]:
    key = (_model_key(solver.model), lim.dtype, lim.device, id(lim), k, solver.seed)
    hit = getattr(solver, "_seed_bank", None)
    if hit is not None and hit[0] == key:
        return hit[1], hit[2]
    gen = torch.Generator(device=lim.device)
    gen.manual_seed(int(solver.seed))
    q = lim.sample((k,), gen)
    with torch.no_grad():
        f = solver.model.forward(q)
    ok = torch.isfinite(f).all(dim=-1)
    q, f = q[ok], f[ok]
    solver._seed_bank = (key, q, f)
    return q, f


def seed_restarts(
    solver: Any, task: Task, lim: JointLimits, q_init: Tensor, k: int, count: int = 1
) -> None:
    """Make each target's ``count`` nearest bank configurations (nearest first) its first
    restarts (in place, ``q_init (N, R, d)``): the uniform restarts move ``count`` places back
    and the last ones are dropped, so the uniform restarts keep their order after the seeds."""
    if k <= 0 or task.n == 0 or count <= 0:
        return
    q_b, f_b = _bank(solver, lim, k)
    count = min(count, q_init.shape[1], q_b.shape[0])
    if count == 0:  # the model is not finite anywhere in the bank: keep uniform restarts
        return
    if q_init.shape[1] > count:
        q_init[:, count:] = q_init[:, :-count].clone()
    sw = task.weight.sqrt()
    b = f_b[:, : task.k] * sw  # (K, k)
    bb = (b * b).sum(-1)
    for lo in range(0, task.n, _CHUNK):
        a = task.y[lo : lo + _CHUNK] * sw  # (c, k)
        # ||a - b||² up to the per-target constant ||a||²
        dist = torch.addmm(bb[None], a, b.T, alpha=-2.0)
        near = dist.topk(count, dim=-1, largest=False, sorted=True).indices  # (c, count)
        q_init[lo : lo + _CHUNK, :count] = q_b[near]
