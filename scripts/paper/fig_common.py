"""Helpers shared by the paper experiments: result records, error statistics, progress, threads.

Light on purpose: no matplotlib, no tqdm at import time.
"""

from __future__ import annotations

import contextlib
import math
import warnings
from collections.abc import Iterable, Iterator, Sequence
from dataclasses import dataclass, field
from typing import Any, TypeVar

import torch
from torch import Tensor

from kbmap_torch.fit import UnderdeterminedFitWarning

__all__ = [
    "ExperimentResult",
    "Row",
    "error_stats",
    "errors_mm",
    "fmt_mm",
    "limit_threads",
    "progress",
    "quiet_fits",
]

T = TypeVar("T")
F64 = torch.float64


@dataclass(frozen=True)
class Row:
    """One line of the results table: a quantity the paper reports next to our measurement.

    Attributes:
        figure: the paper's figure, e.g. ``"Fig. 11"``.
        quantity: what is compared (conditions included).
        paper: what the paper's *text* states (quoted or paraphrased; ``"-"`` if nothing).
        ours: what this run measured (already formatted).
        note: why they differ, or how to read the comparison.
    """

    figure: str
    quantity: str
    paper: str
    ours: str
    note: str = ""


@dataclass
class ExperimentResult:
    """What an experiment function returns.

    Attributes:
        name: short id (used for file names), e.g. ``"fig11_samples"``.
        rows: the summary rows for ``results.md``.
        tables: named CSV tables, each a list of flat dicts (one per line).
        data: anything the plotting functions need (models, arrays); not written to disk.
        params: the sizes and settings the experiment ran with (for the record).
    """

    name: str
    rows: list[Row] = field(default_factory=list)
    tables: dict[str, list[dict[str, Any]]] = field(default_factory=dict)
    data: dict[str, Any] = field(default_factory=dict)
    params: dict[str, Any] = field(default_factory=dict)


def errors_mm(pred: Tensor, target: Tensor) -> Tensor:
    """Euclidean position errors in millimetres: ``(..., 3), (..., 3) -> (...,)`` float64."""
    return (pred.detach().to(F64) - target.to(F64)).norm(dim=-1) * 1000.0


def error_stats(err: Tensor) -> dict[str, float]:
    """``mean, median, q25, q75, std, max`` of a flat error tensor (NaN-free input expected)."""
    e = err.detach().to(F64).reshape(-1)
    if e.numel() == 0:
        raise ValueError("error_stats: no errors given")
    q = torch.quantile(e, torch.tensor([0.25, 0.5, 0.75], dtype=F64))
    return {
        "mean": float(e.mean()),
        "median": float(q[1]),
        "q25": float(q[0]),
        "q75": float(q[2]),
        "std": float(e.std()) if e.numel() > 1 else 0.0,
        "max": float(e.max()),
    }


def fmt_mm(x: float) -> str:
    """A millimetre value for the table: 3 significant digits, scientific when tiny or huge."""
    if not math.isfinite(x):
        return str(x)
    if x == 0.0:
        return "0 mm"
    a = abs(x)
    if a < 1e-2 or a >= 1e5:
        return f"{x:.1e} mm"
    if a < 10:
        return f"{x:.3g} mm"
    return f"{x:.0f} mm" if a >= 100 else f"{x:.1f} mm"


@contextlib.contextmanager
def limit_threads(n: int | None) -> Iterator[None]:
    """Temporarily set ``torch.set_num_threads(n)`` (``None``: leave it alone).

    On a loaded 2-core machine, intra-op threads on the small per-sample operations of NLMS
    and on medium SVDs were measured 10-50x slower with 2 threads than with 1 (spinning
    workers competing with other processes), so the experiment runner defaults to 1.
    """
    if n is None:
        yield
        return
    if not isinstance(n, int) or isinstance(n, bool) or n < 1:
        raise ValueError(f"threads must be a positive int or None, got {n!r}")
    old = torch.get_num_threads()
    torch.set_num_threads(n)
    try:
        yield
    finally:
        torch.set_num_threads(old)


@contextlib.contextmanager
def quiet_fits() -> Iterator[None]:
    """Silence :class:`~kbmap_torch.UnderdeterminedFitWarning` (expected for ``m < 3^d``)."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UnderdeterminedFitWarning)
        yield


def progress(
    items: Iterable[T], desc: str, enabled: bool = True, total: int | None = None
) -> Iterator[T]:
    """Iterate with a tqdm bar if tqdm is installed and ``enabled``, else with plain prints."""
    seq: Sequence[T] | None = items if isinstance(items, Sequence) else None
    n = total if total is not None else (len(seq) if seq is not None else None)
    if not enabled:
        yield from items
        return
    try:
        from tqdm.auto import tqdm
    except ImportError:  # tqdm is an optional extra
        tqdm = None
    if tqdm is not None:
        yield from tqdm(items, desc=desc, total=n, leave=False, dynamic_ncols=True)
        return
    for i, item in enumerate(items):
        print(f"[{desc}] {i + 1}" + (f"/{n}" if n is not None else ""), flush=True)
        yield item
