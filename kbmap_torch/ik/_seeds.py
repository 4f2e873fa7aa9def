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
model's parameters, dtype, device, the limits or the seed change), then one ``(N, k + 1) @
(k + 1, K)`` product and a two-stage nearest search (group minima, then ``topk`` inside the
nearest groups: :func:`_nearest`) per solve, in chunks of targets (1000 targets, ``K = 4096``,
float32, one thread: ~2.5 ms against ~11 ms for ``addmm`` + ``topk``).
"""

from __future__ import annotations

from typing import Any

import torch
from torch import Tensor, nn

from ._common import JointLimits, Task

__all__ = ["seed_restarts"]

_CHUNK = 4096  # targets per distance block ((chunk, K) floats)
_GROUP = 64  # bank entries per group of the two-stage nearest search (_nearest)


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
    # ||a - b||² up to the per-target constant ||a||², as one product [a, 1] @ [-2 bᵀ; ||b||²]
    # (one GEMM: ~4x cheaper than addmm's broadcast bias on the CPU)
    b_aug = torch.cat([-2.0 * b.T, (b * b).sum(-1)[None]]).contiguous()  # (k + 1, K)
    ones = b_aug.new_ones(min(task.n, _CHUNK), 1)
    for lo in range(0, task.n, _CHUNK):
        a = task.y[lo : lo + _CHUNK] * sw  # (c, k)
        dist = torch.cat([a, ones[: a.shape[0]]], dim=1) @ b_aug
        q_init[lo : lo + _CHUNK, :count] = q_b[_nearest(dist, count)]


def _nearest(dist: Tensor, count: int) -> Tensor:
    """``(c, count)``: the indices of the ``count`` smallest entries of each row of
    ``dist (c, K)``, smallest first (as ``topk(count, largest=False, sorted=True)``).

    ``topk`` partially sorts every row (~2 ns an entry); instead the row is cut into groups of
    :data:`_GROUP`, each group's minimum taken (a vectorised reduction) and ``topk`` run on
    the ``count`` groups with the smallest minima: they hold the ``count`` smallest entries
    (an entry among them outside those groups would make its own group's minimum smaller than
    one of theirs). Tested against ``topk`` (``tests/test_ik_steps.py``).
    """
    c, k = dist.shape
    g = _GROUP
    if k < 4 * g or k % g or count > k // g:
        return dist.topk(count, dim=-1, largest=False, sorted=True).indices
    groups = dist.view(c, k // g, g)
    best = groups.amin(-1).topk(count, dim=-1, largest=False, sorted=False).indices  # (c, count)
    cand = torch.gather(groups, 1, best[:, :, None].expand(c, count, g)).reshape(c, count * g)
    pick = cand.topk(count, dim=-1, largest=False, sorted=True).indices
    cols = (best[:, :, None] * g + torch.arange(g, device=dist.device)).reshape(c, count * g)
    return cols.gather(1, pick)
