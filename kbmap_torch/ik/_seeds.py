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
medians of 11 interleaved rounds): against one seed, two seeded restarts cut the rows x
iterations by 13 % (panda) / 19 % (iiwa14), and the solve time fell with them, with the same
success; three to six seeds gave the same as two. The IK batch rows run with the default seeds
(docs/benchmarks.md, Inverse kinematics; no committed row without them).

Cost: ``K`` model evaluations when the bank is (re)built (cached on the solver, rebuilt when the
model's parameters, dtype, device, the limits or the seed change), then one ``(N, k + 1) @
(k + 1, K)`` product and a two-stage nearest search (group minima, then ``topk`` inside the
nearest groups: :func:`_nearest`) per solve, in chunks of targets (several times cheaper than
``addmm`` + ``topk`` over the whole bank at 1000 targets, ``K = 4096``, float32, one thread).
"""

from __future__ import annotations

from typing import Any

import torch
from torch import Tensor, nn

from ._common import Cached, JointLimits, Task, exact_rotation, initial_configs

__all__ = ["restart_outputs", "seed_restarts"]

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
) -> int:
    """Make each target's ``count`` nearest bank configurations (nearest first) its first
    restarts (in place, ``q_init (N, R, d)``): the uniform restarts move ``count`` places back
    and the last ones are dropped, so the uniform restarts keep their order after the seeds.
    Returns how many restarts were seeded."""
    if k <= 0 or task.n == 0 or count <= 0:
        return 0
    q_b, f_b = _bank(solver, lim, k)
    count = min(count, q_init.shape[1], q_b.shape[0])
    if count == 0:  # the model is not finite anywhere in the bank: keep uniform restarts
        return 0
    if q_init.shape[1] > count:
        q_init[:, count:] = q_init[:, :-count].clone()
    sw = task.weight.sqrt()
    b = f_b[:, : task.k] * sw  # (K, k)
    # ||a - b||² up to the per-target constant ||a||², as one product [a, 1] @ [-2 bᵀ; ||b||²]
    # (one GEMM: cheaper than addmm's broadcast bias on the CPU)
    b_aug = torch.cat([-2.0 * b.T, (b * b).sum(-1)[None]]).contiguous()  # (k + 1, K)
    ones = b_aug.new_ones(min(task.n, _CHUNK), 1)
    for lo in range(0, task.n, _CHUNK):
        a = task.y[lo : lo + _CHUNK] * sw  # (c, k)
        dist = torch.cat([a, ones[: a.shape[0]]], dim=1) @ b_aug
        q_init[lo : lo + _CHUNK, :count] = q_b[_nearest(dist, count)]
    return count


# restarts (targets x restarts) up to which the uniform table's outputs are cached per solver
_CACHED_ROWS = 1 << 18


def restart_outputs(
    solver: Any, lim: JointLimits, model: Any, n: int, big_r: int, seeded: int, warm: bool,
    approx: bool,
) -> Cached | None:  # fmt: skip
    """The outputs of ``model`` at the uniform restarts of ``q_init (n, R, d)``
    (:func:`~kbmap_torch.ik._common.initial_configs`: ``seeded`` restarts from
    :func:`seed_restarts` moved them back that many places, or a ``warm`` start took restart
    0), for :func:`~kbmap_torch.ik._common.finish`'s restarts that never ran.

    Why: a large batch runs only a few of each target's restarts; the others keep their
    initial values, whose errors ``finish`` reports. A fresh generator seeded with the
    solver's seed makes the uniform table a function of the limits, the seed and the shape,
    so its outputs (positions and projected rotations) are computed once and cached on the
    solver (rebuilt when the model, its parameters, the limits, the seed or the shape change;
    ``None`` beyond :data:`_CACHED_ROWS` rows). ``approx``: ``model`` is the TT twin."""
    first = seeded if seeded else int(warm)  # restarts before it are not uniform
    if n * big_r > _CACHED_ROWS or first >= big_r:
        return None
    key = (_model_key(model), lim.dtype, lim.device, id(lim), solver.seed, n, big_r)
    hit = getattr(solver, "_uniform_outputs", None)
    if hit is None or hit[0] != key:
        q = initial_configs(lim, n, big_r, solver.seed, None, (n,)).reshape(n * big_r, -1)
        with torch.no_grad():
            f = torch.cat([model.forward(c) for c in q.split(_CHUNK * 16)])
        r_f = exact_rotation(f[:, 3:12].reshape(-1, 3, 3)) if f.shape[1] == 12 else None
        hit = (
            key,
            f[:, :3].reshape(n, big_r, 3),
            r_f.reshape(n, big_r, 3, 3) if r_f is not None else None,
        )
        solver._uniform_outputs = hit
    pos_t, rot_t = hit[1], hit[2]
    shift = seeded  # seeded restarts moved the table back
    known = torch.zeros(n, big_r, dtype=torch.bool, device=lim.device)
    known[:, first:] = True
    pos = torch.empty(n, big_r, 3, dtype=pos_t.dtype, device=pos_t.device)
    pos[:, first:] = pos_t[:, first - shift : big_r - shift]
    rot: Tensor | None = None
    if rot_t is not None:
        rot = torch.empty(n, big_r, 3, 3, dtype=rot_t.dtype, device=rot_t.device)
        rot[:, first:] = rot_t[:, first - shift : big_r - shift]
    return Cached(
        known=known.reshape(-1), pos=pos.reshape(-1, 3),
        rot=rot.reshape(-1, 3, 3) if rot is not None else None, approx=approx,
    )  # fmt: skip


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
