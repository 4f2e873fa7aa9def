"""Timing helpers shared by the ``scripts/bench_*.py`` benchmarks (and their tests).

The machines this project runs on are noisy (2 shared cores), so every comparison here times
the candidate and its baseline *interleaved in the same process* and reports medians; ratios
are more trustworthy than absolute rates.
"""

from __future__ import annotations

import statistics
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import torch

__all__ = ["Timing", "time_call", "compare", "format_table"]


@dataclass(frozen=True)
class Timing:
    """Median wall time per call (seconds) and the spread over repeats."""

    median: float
    p10: float
    p90: float
    repeats: int

    def rate(self, items: int) -> float:
        """Items per second at the median."""
        return items / self.median


def _calls_for(fn: Callable[[], object], min_time: float) -> int:
    t0 = time.perf_counter()
    fn()
    dt = max(time.perf_counter() - t0, 1e-7)
    return max(1, int(min_time / dt))


def time_call(fn: Callable[[], object], *, repeats: int = 7, min_time: float = 0.05) -> Timing:
    """Time ``fn()``: ``repeats`` samples, each averaging enough calls to last ``min_time``."""
    with torch.no_grad():
        fn()  # warm-up (allocations, lazy init)
        n = _calls_for(fn, min_time)
        samples = []
        for _ in range(repeats):
            t0 = time.perf_counter()
            for _ in range(n):
                fn()
            samples.append((time.perf_counter() - t0) / n)
    return _summary(samples)


def _summary(samples: Sequence[float]) -> Timing:
    s = sorted(samples)
    k = len(s)
    return Timing(statistics.median(s), s[max(0, k // 10)], s[min(k - 1, (9 * k) // 10)], k)


def compare(
    fns: dict[str, Callable[[], object]], *, repeats: int = 7, min_time: float = 0.05
) -> dict[str, Timing]:
    """Time several callables interleaved (round-robin) so machine noise hits all alike.

    Each callable first runs for about ``min_time`` untimed (steady state: a fresh process's
    first few hundred calls of a small op were measured up to 1.5x slower than later ones,
    which made whatever was timed first look slow)."""
    with torch.no_grad():
        counts = {}
        for name, fn in fns.items():
            fn()
            counts[name] = _calls_for(fn, min_time)
            for _ in range(counts[name]):
                fn()
        samples: dict[str, list[float]] = {name: [] for name in fns}
        for _ in range(repeats):
            for name, fn in fns.items():
                n = counts[name]
                t0 = time.perf_counter()
                for _ in range(n):
                    fn()
                samples[name].append((time.perf_counter() - t0) / n)
    return {name: _summary(v) for name, v in samples.items()}


def format_table(headers: Sequence[str], rows: Sequence[Sequence[object]]) -> str:
    """A GitHub-markdown table (what the README quotes)."""

    def cell(x: object) -> str:
        if isinstance(x, float):
            return f"{x:.3g}" if abs(x) < 1e4 else f"{x:,.0f}"
        return str(x)

    lines = ["| " + " | ".join(headers) + " |", "|" + "---|" * len(headers)]
    lines += ["| " + " | ".join(cell(x) for x in r) + " |" for r in rows]
    return "\n".join(lines)
