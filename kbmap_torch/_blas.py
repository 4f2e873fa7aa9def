r"""Symmetric BLAS kernels torch lacks: ``symv`` and ``syrk`` on one triangle of a float64 matrix.

``torch.mv`` reads all ``N²`` entries of a symmetric ``P``; BLAS ``dsymv`` reads one triangle
(half the memory traffic), and ``dsyrk`` writes one triangle of ``P + α Uᵀ U``. The recursive
least-squares step (:class:`kbmap_torch.RecursiveLeastSquares`) is one read pass over ``P`` per
sample, so its cost floor halves (``N = 729``: 2.1 MB read instead of 4.3 MB).

Storage: ``p (n, n)`` is a C-contiguous float64 array of which only the **upper triangle**
(``i <= j``, diagonal included) is read or written; its transpose is the Fortran-ordered lower
triangle the BLAS sees, so no copy is made. :func:`mirror_upper` returns the full symmetric
matrix (exactly symmetric by construction).

The kernels are SciPy's BLAS (``scipy.linalg.blas``). Its thread pool is not torch's, so every
call here runs inside :class:`blas_threads`, which holds the BLAS libraries' thread count at
``torch.get_num_threads()`` for the call (``threadpoolctl``) and restores it: with
``torch.set_num_threads(1)`` these kernels use one thread too. (Left at its default of one
thread per core next to torch's pool on a loaded machine, the two pools oversubscribe the cores
and each call waits on thread synchronisation, many times its arithmetic.) Changing a BLAS library's thread
count is process-wide: another Python thread calling the same BLAS during the call runs with
that count.

If SciPy or threadpoolctl cannot be imported (both are declared dependencies),
:func:`available` is ``False`` and callers use their torch path.
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from typing import Any

import numpy as np
import torch

__all__ = [
    "available",
    "blas_threads",
    "capsules",
    "mirror_upper",
    "symv_upper",
    "symv_upper_fn",
    "syrk_upper",
]


@functools.lru_cache(maxsize=1)
def _backend() -> tuple[Any, list[tuple[Any, Any]]] | None:
    """``(scipy.linalg.blas, [(get, set) thread-count functions of each BLAS library])`` or
    ``None`` (built once)."""
    try:
        from scipy.linalg import blas
        from threadpoolctl import ThreadpoolController
    except ImportError:  # pragma: no cover - both are declared dependencies
        return None
    pairs = []
    for lib in ThreadpoolController().select(user_api="blas").lib_controllers:
        pair = None
        if lib.internal_api == "openblas":
            # The library's own ctypes entry points (threadpoolctl's wrappers cost several times
            # more a call, a visible share of a 6-joint RLS step, which scripts/bench_online.py
            # times: docs/benchmarks.md, Online learning). Resolved by threadpoolctl, which
            # knows the wheels' symbol prefixes/suffixes; its public methods otherwise.
            try:
                get = lib._get_symbol("openblas_get_num_threads")
                put = lib._get_symbol("openblas_set_num_threads")
                if get is not None and put is not None:
                    pair = (get, put)
            except AttributeError:  # pragma: no cover - a threadpoolctl without the helper
                pair = None
        pairs.append(pair or (lib.get_num_threads, lib.set_num_threads))
    return blas, pairs


def available() -> bool:
    """Whether the symmetric kernels can run (SciPy's BLAS and threadpoolctl import)."""
    return _backend() is not None


def capsules(*names: str) -> tuple[Any, ...] | None:
    """The C entry points of the same BLAS as PyCapsules (``scipy.linalg.cython_blas``), for
    compiled code that calls it directly (the RLS step, ``kbmap_torch/_ext/_rls_kernel.c``); ``None``
    if SciPy's BLAS is unavailable or lacks one of ``names``."""
    if _backend() is None:
        return None
    try:
        from scipy.linalg import cython_blas
    except ImportError:  # pragma: no cover - part of every SciPy that has scipy.linalg.blas
        return None
    table = getattr(cython_blas, "__pyx_capi__", {})
    if not all(n in table for n in names):  # pragma: no cover
        return None
    return tuple(table[n] for n in names)


class blas_threads:
    """Context: every BLAS library threadpoolctl sees runs ``torch.get_num_threads()`` threads.

    Only libraries at another count are changed, and restored on exit (one ctypes call each
    way; the RLS step it wraps: docs/benchmarks.md, Online learning).
    """

    __slots__ = ("_changed",)

    def __init__(self) -> None:
        self._changed: list[tuple[Any, int]] = []

    def __enter__(self) -> blas_threads:
        be = _backend()
        if be is not None:
            want = torch.get_num_threads()
            for get, put in be[1]:
                n = get()
                if n is not None and n != want:
                    put(want)
                    self._changed.append((put, n))
        return self

    def __exit__(self, *exc: object) -> None:
        for put, n in self._changed:
            put(n)
        self._changed.clear()


def _blas() -> Any:
    be = _backend()
    if be is None:  # pragma: no cover - callers check available() first
        raise RuntimeError("the symmetric BLAS kernels need scipy and threadpoolctl")
    return be[0]


def _check_square_c64(p: np.ndarray) -> int:
    if not (
        p.ndim == 2
        and p.shape[0] == p.shape[1]
        and p.dtype == np.float64
        and p.flags.c_contiguous
        and p.flags.writeable
    ):
        raise ValueError(
            f"expected a writeable C-contiguous float64 (n, n) array, got {p.dtype} {p.shape}"
        )
    return int(p.shape[0])


def symv_upper(p: np.ndarray, w: np.ndarray, out: np.ndarray) -> np.ndarray:
    """``out <- P w`` for symmetric ``P`` given by the upper triangle of ``p (n, n)``.

    ``w (n,)`` float64, ``out (n,)`` float64 contiguous (written in place, returned). Reads
    ``n (n + 1) / 2`` entries of ``p``: ``2 n²`` flops. Call inside :class:`blas_threads`.
    """
    n = _check_square_c64(p)
    if w.shape != (n,) or out.shape != (n,) or out.dtype != np.float64:
        raise ValueError(f"symv_upper: expected w ({n},) and out ({n},) float64")
    y = symv_upper_fn(p)(w, y=out)
    if not np.shares_memory(y, out):  # pragma: no cover - f2py copies only non-contiguous y
        out[...] = y
    return out


def symv_upper_fn(p: np.ndarray) -> Callable[..., np.ndarray]:
    """:func:`symv_upper` bound to ``p`` (checked once): ``f(w, y=out)`` for a hot loop that
    owns ``w (n,)`` and a contiguous float64 ``out (n,)`` (returns ``out``, written in place)."""
    _check_square_c64(p)
    return functools.partial(_blas().dsymv, 1.0, p.T, beta=0.0, lower=1, overwrite_y=1)


def syrk_upper(p: np.ndarray, u: np.ndarray, alpha: float, beta: float) -> None:
    """``P <- β P + α Uᵀ U`` on the upper triangle of ``p (n, n)``, in place.

    ``u (r, n)`` C-contiguous float64 (rank-``r`` update, ``r n²`` flops, one triangle written).
    Call inside :class:`blas_threads`.
    """
    n = _check_square_c64(p)
    if u.ndim != 2 or u.shape[1] != n or u.dtype != np.float64 or not u.flags.c_contiguous:
        raise ValueError(f"syrk_upper: expected a C-contiguous float64 (r, {n}) array u")
    c = _blas().dsyrk(alpha, u.T, beta=beta, c=p.T, trans=0, lower=1, overwrite_c=1)
    if not np.shares_memory(c, p):  # pragma: no cover - p.T is Fortran-contiguous: no copy
        p[...] = c.T


def mirror_upper(p: torch.Tensor) -> torch.Tensor:
    """The full symmetric matrix whose upper triangle is ``p``'s (a new tensor, exactly
    symmetric: each off-diagonal entry is the same stored value in both places)."""
    return torch.triu(p) + torch.triu(p, 1).T
