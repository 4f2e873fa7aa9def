"""Input validation, dtype casting and leading-batch-dims handling shared by every module.

One idiom everywhere: a function takes ``theta (..., n_joints)`` with any number of leading
batch dims, flattens them to ``(B, n_joints)`` with :func:`flatten`, works on 2-D tensors and
restores the batch shape with :func:`unflatten`.
"""

from __future__ import annotations

import math
import os
from collections.abc import Sequence

import torch
from torch import Tensor

MEMORY_LIMIT_ENV = "KBMAP_MAX_DENSE_BYTES"
"""Environment variable: the largest single dense allocation (bytes) the library makes
without refusing (default 2**30, 1 GiB); see :func:`check_memory`."""
_DEFAULT_LIMIT = 1 << 30

__all__ = [
    "KBMapDtypeError",
    "MEMORY_LIMIT_ENV",
    "as_float_tensor",
    "check_memory",
    "memory_limit",
    "check_finite",
    "check_last_dim",
    "flatten",
    "is_traced",
    "unflatten",
    "validate_finite",
]


class KBMapDtypeError(TypeError, ValueError):
    """A tensor of the wrong dtype (e.g. integer angles). Both a ``TypeError`` and a ``ValueError``."""


def is_traced(x: Tensor) -> bool:
    """True under ``torch.compile``/``torch.func`` transforms, where data-dependent checks break."""
    if torch.compiler.is_compiling():
        return True
    try:
        return bool(torch._C._functorch.is_functorch_wrapped_tensor(x))
    except AttributeError:  # pragma: no cover - very old torch
        return False


def as_float_tensor(
    x: object, name: str, dtype: torch.dtype | None = None, device: torch.device | None = None
) -> Tensor:
    """Turn ``x`` into a floating tensor of ``dtype`` (default: keep a floating tensor's dtype).

    Accepts tensors, numpy arrays and nested sequences of numbers. Integer, boolean and complex
    inputs are refused with :class:`KBMapDtypeError` naming ``name``: silently casting integer
    angles (degrees?) hides bugs.
    """
    if isinstance(x, Tensor):
        t = x
    elif hasattr(x, "__array__") and hasattr(x, "dtype"):  # numpy arrays keep their dtype
        try:
            t = torch.as_tensor(x)
        except (TypeError, ValueError, RuntimeError) as exc:
            raise KBMapDtypeError(
                f"{name}: cannot convert a {type(x).__name__} to a tensor"
            ) from exc
    else:
        # Python numbers and nested lists: float64, so [0.3, ...] is not rounded to float32.
        try:
            t = torch.as_tensor(x, dtype=torch.float64)
        except (TypeError, ValueError, RuntimeError) as exc:
            raise KBMapDtypeError(
                f"{name}: expected a tensor or array of floats, got {type(x).__name__}"
            ) from exc
    if not t.is_floating_point():
        raise KBMapDtypeError(f"{name}: expected a floating-point tensor, got dtype {t.dtype}")
    if dtype is not None or device is not None:
        t = t.to(dtype=dtype if dtype is not None else t.dtype, device=device)
    return t


def _format_bytes(n: float) -> str:
    for unit, size in (("TB", 1e12), ("GB", 1e9), ("MB", 1e6), ("kB", 1e3)):
        if n >= size:
            return f"{n / size:.3g} {unit}"
    return f"{int(n)} bytes"


def memory_limit() -> int:
    """The allocation limit in bytes: ``$KBMAP_MAX_DENSE_BYTES`` or 2**30 (1 GiB)."""
    raw = os.environ.get(MEMORY_LIMIT_ENV)
    if raw is None or not raw.strip():
        return _DEFAULT_LIMIT
    try:
        value = int(float(raw))
    except ValueError:
        raise ValueError(f"{MEMORY_LIMIT_ENV}={raw!r}: expected a number of bytes") from None
    if value <= 0:
        raise ValueError(f"{MEMORY_LIMIT_ENV}={raw!r}: expected a positive number of bytes")
    return value


def check_memory(n_elements: int, element_size: int, what: str, hint: str = "") -> None:
    """``ValueError`` before allocating ``n_elements`` of ``element_size`` bytes for ``what``
    if that exceeds :func:`memory_limit` (a dense KB-Map grows as ``3^d``: a 20-joint control
    net is 42 GB; a failed or swapping allocation is no answer)."""
    nbytes = int(n_elements) * int(element_size)
    limit = memory_limit()
    if nbytes > limit:
        raise ValueError(
            f"{what} needs {_format_bytes(nbytes)}, more than the allocation limit of "
            f"{_format_bytes(limit)} (set {MEMORY_LIMIT_ENV} to raise it)"
            + (f"; {hint}" if hint else "")
        )


def check_last_dim(x: Tensor, size: int, name: str, what: str = "joints") -> None:
    """Raise ``ValueError`` unless ``x`` has at least one dim and ``x.shape[-1] == size``."""
    if x.dim() == 0 or x.shape[-1] != size:
        raise ValueError(
            f"{name}: expected shape (..., {size}) ({size} {what}), got {tuple(x.shape)}"
        )


def check_finite(x: Tensor, name: str) -> None:
    """Raise ``ValueError`` if ``x`` holds NaN or inf (skipped under compile/vmap tracing and
    on the ``meta`` device, which has no values)."""
    if x.device.type == "meta" or is_traced(x):
        return
    if not bool(torch.isfinite(x).all()):
        bad = int((~torch.isfinite(x)).sum())
        raise ValueError(f"{name}: contains {bad} NaN/inf value(s)")


def validate_finite(
    x: Tensor,
    name: str,
    *,
    columns: Sequence[int] | None = None,
    low: Tensor | None = None,
    high: Tensor | None = None,
    what: str = "out of range",
) -> None:
    """A module's input check: NaN/inf anywhere in ``x (..., k)``, and (if ``columns`` is given)
    ``x[..., columns]`` outside ``[low, high]`` (``(len(columns),)`` tensors), as one fused
    reduction with one host read-back.

    Unlike :func:`check_finite` it also runs under ``torch.compile`` (outside the graph, via
    ``torch.compiler.disable``), so eager and compiled code refuse the same inputs; it is
    skipped under ``torch.func`` transforms (``vmap``/``jacrev``: no data-dependent control
    flow there), under ``torch.export`` and on the ``meta`` device.
    """
    if x.device.type == "meta" or torch.compiler.is_exporting():
        return
    _validate_eager(x, name, columns, low, high, what)


@torch.compiler.disable  # type: ignore[misc]
def _validate_eager(
    x: Tensor,
    name: str,
    columns: Sequence[int] | None,
    low: Tensor | None,
    high: Tensor | None,
    what: str,
) -> None:
    try:
        if torch._C._functorch.is_functorch_wrapped_tensor(x):
            return
    except AttributeError:  # pragma: no cover - very old torch
        pass
    if columns is None or low is None or high is None:
        # One reduction: the sum is finite iff every entry is (or the sum overflowed, which
        # the detailed check below then clears).
        with torch.no_grad():
            total = float(x.sum())
        if not math.isfinite(total):
            check_finite(x, name)  # the detailed message
        return
    finite = torch.isfinite(x).all()
    sub = x[..., list(columns)]
    lo, hi = low.to(sub), high.to(sub)
    inside = ((sub >= lo) & (sub <= hi)).all()
    if bool(finite & inside):  # the one host read-back
        return
    check_finite(x, name)
    out = (sub < lo) | (sub > hi)
    j = int(torch.nonzero(out.reshape(-1, len(columns)).any(0))[0])
    v = float(sub.reshape(-1, len(columns))[:, j][out.reshape(-1, len(columns))[:, j]][0])
    raise ValueError(f"{name}[..., {columns[j]}] = {v:.6g} is {what}")


def flatten(x: Tensor, event_dims: int = 1) -> tuple[Tensor, torch.Size]:
    """Flatten the leading batch dims: ``(..., *event) -> (B, *event)``; returns the batch shape."""
    batch = x.shape[: x.dim() - event_dims]
    return x.reshape((-1,) + tuple(x.shape[x.dim() - event_dims :])), batch


def unflatten(x: Tensor, batch: Sequence[int]) -> Tensor:
    """Inverse of :func:`flatten`: ``(B, *event) -> (*batch, *event)``."""
    return x.reshape(tuple(batch) + tuple(x.shape[1:]))
