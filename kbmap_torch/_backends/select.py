"""Which backend evaluates a call: one pure function of what is known about the call.

=============  ==========================================================  =====================
backend        when                                                        module
=============  ==========================================================  =====================
``numpy``      ``1 ≤ B ≤ 32``, the input a ``(B, d)`` tensor of the net's   ``_small_eval``
               dtype, on the CPU, no autograd graph, not traced
``low-rank``   no graph, not traced, the net low rank at its dtype's        :mod:`.lowrank`
               rounding level; Jacobian at ``B > 512``, value at ``B > 2048``
``block``      Jacobian at ``B > 512``, ``d ≥ 6``                            :mod:`.blocks`
``literal``    value at ``B > 2048``                                        :mod:`.reference`
``few-kernel`` everything else                                              :mod:`.few_kernel`
=============  ==========================================================  =====================

The thresholds come from timing the backends against each other (iiwa14 pose model, float32,
1 thread): for the Jacobian the block backend loses to the few-kernel one at ``B = 256`` and
wins at 1024; for value-only batches the literal contraction beats the few-kernel gather at
``B = 4096`` and 10 000. ``scripts/bench_core.py`` times the dispatched call beside the literal
and block backends (docs/benchmarks.md, Throughput and latency); the crossovers themselves are
not a committed row.
``tests/test_dense_paths.py`` tests :func:`select_backend` case by case.
"""

from __future__ import annotations

from enum import Enum

from ._common import BLOCK_MIN_JOINTS

__all__ = ["NUMPY_MAX_BATCH", "SMALL_BATCH", "SMALL_FORWARD", "Backend", "select_backend"]

# Batches up to this size may take the numpy backend (`kbmap_torch._small_eval`).
NUMPY_MAX_BATCH = 32
# Jacobian batches up to this size take the few-kernel backend; larger ones the block backend.
SMALL_BATCH = 512
# Value-only batches above this size take the literal contraction (measured faster there).
SMALL_FORWARD = 2048


class Backend(str, Enum):
    """The evaluation backends of a dense KB-Map (module doc)."""

    NUMPY = "numpy"
    FEW_KERNEL = "few-kernel"
    BLOCK = "block"
    LOW_RANK = "low-rank"
    LITERAL = "literal"


# the members as module constants (an Enum attribute lookup costs about as much as the rest
# of a small call's choice; this runs on every evaluation)
_NUMPY, _FEW_KERNEL, _BLOCK = Backend.NUMPY, Backend.FEW_KERNEL, Backend.BLOCK
_LOW_RANK, _LITERAL = Backend.LOW_RANK, Backend.LITERAL


def select_backend(
    batch: int,
    with_jacobian: bool,
    n_joints: int,
    *,
    native: bool,
    cpu: bool,
    graph: bool,
    traced: bool,
    low_rank: bool,
) -> Backend:
    """The backend of one evaluation (table in the module doc).

    Args:
        batch: samples ``B``.
        with_jacobian: the Jacobian is asked for.
        n_joints: ``d``.
        native: the input is a ``(B, d)`` tensor of the net's dtype and device, needing no
            conversion (only then the numpy backend).
        cpu: input and net are on the CPU.
        graph: an autograd graph must be recorded (grad mode on, and the input or the net
            requires grad).
        traced: under ``torch.compile``, ``torch.jit`` tracing or a ``torch.func`` transform, or
            the input a tensor subclass (no numpy, no cached SVD).
        low_rank: the net has a low-rank split at its dtype's rounding level. Pass ``True`` when
            it is not yet known: a ``LOW_RANK`` answer is then confirmed by computing the split
            (cached), and if there is none the function is asked again with ``False``.
    """
    if native and cpu and not graph and not traced and 0 < batch <= NUMPY_MAX_BATCH:
        return _NUMPY
    factored = low_rank and not graph and not traced and n_joints >= 2
    if with_jacobian and batch > SMALL_BATCH and n_joints >= 2:
        if factored:
            return _LOW_RANK
        if n_joints >= BLOCK_MIN_JOINTS:
            return _BLOCK
    if not with_jacobian and batch > SMALL_FORWARD:
        return _LOW_RANK if factored else _LITERAL
    return _FEW_KERNEL
