"""Option groups of the IK solvers: the damping schedule, the stopping rule, the batch schedule.

Small frozen, keyword-only dataclasses (as jaxls' ``TrustRegionConfig`` / ``TerminationConfig``)
so that a solver's signature keeps only the arguments every caller sets (``joint_limits``,
``num_restarts``, the tolerances, ``seed``); each field is validated at construction.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Protocol

__all__ = ["Batching", "Damping", "GradientStopping", "Stopping"]


def _nonneg(name: str, v: float) -> None:
    if not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0):
        raise ValueError(f"{name} must be a non-negative finite float, got {v!r}")


def _posint(name: str, v: object) -> None:
    if isinstance(v, bool) or not isinstance(v, int) or v < 1:
        raise ValueError(f"{name} must be a positive int, got {v!r}")


@dataclass(frozen=True, kw_only=True)
class Damping:
    """Levenberg-Marquardt damping of :class:`~kbmap_torch.ik.DampedLeastSquaresIK`.

    The damped system is ``(A + λ diag(A) + μ I) Δq = g`` with ``A = JᵀWJ`` (Marquardt's
    scaling makes ``λ`` unit-free) and ``μ = floor + 100 eps · max diag(A)``. ``λ`` adapts per
    target and restart: it shrinks after an accepted step and grows after a rejected one.
    """

    initial: float = 0.1
    """``λ`` of a fresh restart."""
    decrease: float = 0.3
    """``λ ← max(λ · decrease, minimum)`` after an accepted step (``0 < decrease < 1``)."""
    increase: float = 3.0
    """``λ ← λ · increase`` after a rejected step (``> 1``)."""
    minimum: float = 1e-9
    """Smallest ``λ`` (raised to ``100 eps`` of the working dtype so float32 stays definite)."""
    maximum: float = 1e6
    """A restart whose ``λ`` exceeds this gives up (steps no longer reduce the cost)."""
    floor: float = 1e-9
    """The absolute part of ``μ`` (``> 0``, in the units of ``A``): keeps the system definite
    when a joint has no effect on the output."""

    def floors(self, eps: float) -> tuple[float, float]:
        """``(relative floor, smallest λ)`` in a working precision of machine epsilon ``eps``:
        ``μ = floor + rel · max diag(A)`` with ``rel = 100 eps``, and ``λ ≥ max(minimum, rel)``
        (what keeps the damped system definite in float32)."""
        rel = 100.0 * float(eps)
        return rel, max(self.minimum, rel)

    def __post_init__(self) -> None:
        for name in ("initial", "minimum", "maximum"):
            _nonneg(f"Damping.{name}", getattr(self, name))
        if not (math.isfinite(self.floor) and self.floor > 0):
            raise ValueError(f"Damping.floor must be a positive finite float, got {self.floor!r}")
        if not (0 < self.decrease < 1 < self.increase and math.isfinite(self.increase)):
            raise ValueError("Damping: need 0 < decrease < 1 < increase")
        if not (self.minimum <= self.initial < self.maximum):
            raise ValueError("Damping: need minimum <= initial < maximum")


@dataclass(frozen=True, kw_only=True)
class Stopping:
    """When a restart of :class:`~kbmap_torch.ik.DampedLeastSquaresIK` gives up.

    A target stops as soon as one of its restarts meets the tolerances; a restart gives up
    after ``max_iterations``, when ``λ`` exceeds :attr:`Damping.maximum`, or when the cost fell
    by less than ``stall_tol`` (relative) for ``stall_patience`` iterations in a row (a local
    minimum). The target's next restart then takes its place.
    """

    max_iterations: int = 50
    """Iterations per restart."""
    stall_tol: float = 1e-2
    """Relative cost decrease below which an iteration counts as slow."""
    stall_patience: int = 5
    """Consecutive slow (or rejected) iterations after which a restart gives up."""

    def __post_init__(self) -> None:
        _posint("Stopping.max_iterations", self.max_iterations)
        _posint("Stopping.stall_patience", self.stall_patience)
        _nonneg("Stopping.stall_tol", self.stall_tol)


@dataclass(frozen=True, kw_only=True)
class Batching:
    """How :class:`~kbmap_torch.ik.DampedLeastSquaresIK` schedules its restarts in one batch.

    Every running restart is one row (a *slot*) of the batch; within an iteration a finished
    slot is masked, so an iteration has no data-dependent shapes and no host synchronisation.
    Between iterations (every iteration on the CPU, where a look at the batch is cheap;
    every ``compact_every`` iterations on other devices) the solver drops the dead slots once
    a few dozen have gathered and launches the next restarts of the targets still running
    (``ik/_dls.py``).
    """

    parallel_restarts: int = 2
    """Restarts per target running at the same time while many targets run (most targets
    converge from their first restarts, so launching the others only when needed saves most
    of the work)."""
    fill_batch: int = 768
    """The rows the targets still running share: each gets ``max(parallel_restarts,
    fill_batch // running)`` slots (as far as its restarts last), so a problem of at most this
    many rows runs every restart at once, and once few targets remain their restarts run side
    by side (an iteration on a few rows costs its fixed overhead whatever its size). Chosen by
    timing 256 ... 1536 (1000 pose targets, float32, one thread): on panda 768 was faster than
    1024 on two target draws and than 256 (512 and 1536 within the noise); on iiwa14 512 to
    1024 were level. The IK batch rows at the default: docs/benchmarks.md, Inverse
    kinematics."""
    compact_every: int = 4
    """Iterations between two host-side reschedules on a device other than the CPU (there a
    look at the batch waits for the device; on the CPU, and for a batch of at most
    ``fill_batch`` rows, every iteration)."""

    seeds: int = 4096
    """The first restarts of each target without a warm start begin at the nearest of this many
    configurations drawn in the limits (nearest in the solver's cost, the model evaluated on
    them once and cached; ``ik/_seeds.py``); the other restarts are uniform. ``0``: every
    restart uniform."""

    seeded_restarts: int = 2
    """How many of the first restarts start from bank configurations (the nearest, then the
    next nearest, ...; measured in ``ik/_seeds.py``). Ignored when ``seeds == 0``."""

    small_rows: int = 16
    """A problem of at most this many rows (targets x restarts) runs the lean small-problem
    loop (``ik/_small.py``: same iteration and answer, the fewest operators per iteration, a
    warm start run alone first); ``0`` always uses the general loop."""

    def __post_init__(self) -> None:
        if (
            isinstance(self.small_rows, bool)
            or not isinstance(self.small_rows, int)
            or (self.small_rows < 0)
        ):
            raise ValueError(f"Batching.small_rows must be an int >= 0, got {self.small_rows!r}")
        if isinstance(self.seeds, bool) or not isinstance(self.seeds, int) or self.seeds < 0:
            raise ValueError(f"Batching.seeds must be an int >= 0, got {self.seeds!r}")
        if (
            isinstance(self.seeded_restarts, bool)
            or not isinstance(self.seeded_restarts, int)
            or self.seeded_restarts < 0
        ):
            raise ValueError(
                f"Batching.seeded_restarts must be an int >= 0, got {self.seeded_restarts!r}"
            )
        _posint("Batching.parallel_restarts", self.parallel_restarts)
        _posint("Batching.fill_batch", self.fill_batch)
        _posint("Batching.compact_every", self.compact_every)


@dataclass(frozen=True, kw_only=True)
class GradientStopping:
    """Stopping rule of :class:`~kbmap_torch.ik.GradientIK` (``None``: the optimiser's default).

    Without an extra cost a target stops as soon as one of its restarts meets the tolerances.
    With one, a restart stops when it is within tolerance and its best objective has not
    improved by ``ftol`` (relative) for ``patience`` iterations; any restart stops when its best
    objective (or error) has not improved for ``patience`` iterations.
    """

    max_iterations: int | None = None
    """Iterations (default 1000 for Adam, 100 for L-BFGS)."""
    patience: int | None = None
    """Iterations without improvement before a restart stops (default 100 Adam, 20 L-BFGS)."""
    ftol: float = 1e-4
    """Relative improvement that counts as one."""

    def __post_init__(self) -> None:
        if self.max_iterations is not None:
            _posint("GradientStopping.max_iterations", self.max_iterations)
        if self.patience is not None:
            _posint("GradientStopping.patience", self.patience)
        _nonneg("GradientStopping.ftol", self.ftol)


class SolverSettings(Protocol):
    """What the small routes and the numpy problem read of a
    :class:`~kbmap_torch.ik.DampedLeastSquaresIK` (a structural type: the routes live below the
    solver's module and do not import it)."""

    model: Any
    num_restarts: int
    pos_tol: float
    rot_tol: float
    seed: int
    damping: Damping
    stopping: Stopping
    batching: Batching
