"""The model-file format core: write a model's parameters and layout, read them back safely.

The format (one ``dict`` of plain Python types and tensors, read with ``torch.load(...,
weights_only=True)``) is described in :mod:`kbmap_torch.io`, the public API built on this
module. Here it is generic over the model classes: every function takes ``kinds`` (kind name
-> class) from its caller, so that :meth:`kbmap_torch.KBMapLayer.save` / ``.load`` use it from
below without importing :mod:`kbmap_torch.io` or :mod:`kbmap_torch.tensor_train`. Cost: one
``torch.save`` / ``torch.load`` of the parameters, plus checks linear in their size.
"""

from __future__ import annotations

import math
import os
import stat
import tempfile
import warnings
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from torch import Tensor, nn

from ._joints import parse_joint_types
from ._version import __version__
from .pose import POSE_FEATURES

__all__ = [
    "FORMAT",
    "FORMAT_VERSION",
    "KINDS",
    "Builder",
    "LoadedFile",
    "read_model_file",
    "write_model_file",
    "write_state_file",
]

FORMAT = "kbmap_torch.model"
"""The ``format`` field of every model file."""
FORMAT_VERSION = 1
"""The model-file format version this library writes (and the newest it reads)."""
_REQUIRED = ("format", "format_version", "kind", "config", "dtype", "parameters")
_DTYPES = {"float16": torch.float16, "bfloat16": torch.bfloat16, "float32": torch.float32}
_DTYPES["float64"] = torch.float64
_MAX_DEPTH = 16
# The model classes a file may hold (the caller passes the classes it can build).
KINDS = ("KBMapLayer", "TensorTrainKBMap")
#: Rebuilds a model of a *state kind* (a class of a higher layer, e.g. a calibrated model,
#: registered with :func:`kbmap_torch.io.register_model_class`) from the file's ``"state"``
#: (plain data and tensors) in a dtype (``None``: the stored one).
Builder = Callable[[Any, "torch.dtype | None"], nn.Module]


# --------------------------------------------------------------------------------- helpers
def _dtype_name(dtype: torch.dtype) -> str:
    for name, dt in _DTYPES.items():
        if dt == dtype:
            return name
    raise ValueError(f"unsupported model dtype {dtype}")  # pragma: no cover - floating only


def _outputs_of(model: nn.Module) -> str:
    """``"position"`` (3 outputs), ``"pose"`` (12, ``[x, y, z, R00..R22]``) or ``"custom"``."""
    out = int(getattr(model, "out_features", 0))
    layout = getattr(model, "layout", None)
    if layout == "points":
        return "custom"
    return {3: "position", POSE_FEATURES: "pose"}.get(out, "custom")


def _plain(value: Any, where: str, depth: int = 0) -> Any:
    """A copy of ``value`` made of plain types only, or ``ValueError`` naming the offender.

    Tuples become lists (what ``weights_only`` loading gives back anyway).
    """
    if depth > _MAX_DEPTH:
        raise ValueError(f"{where}: nested more than {_MAX_DEPTH} levels deep")
    if value is None or isinstance(value, (bool, int, str)):
        return value
    if isinstance(value, float):
        return value
    if isinstance(value, (list, tuple)):
        return [_plain(v, f"{where}[{i}]", depth + 1) for i, v in enumerate(value)]
    if isinstance(value, Mapping):
        out = {}
        for k, v in value.items():
            if not isinstance(k, str):
                raise ValueError(f"{where}: keys must be strings, got {k!r}")
            out[k] = _plain(v, f"{where}[{k!r}]", depth + 1)
        return out
    raise ValueError(
        f"{where}: unsupported type {type(value).__name__}; metadata may hold only None, bool, "
        "int, float, str and lists/str-keyed dicts of these (convert tensors with .tolist())"
    )


def _short(exc: BaseException, limit: int = 300) -> str:
    text = str(exc).strip().splitlines()
    first = text[0] if text else type(exc).__name__
    return first if len(first) <= limit else first[:limit] + "..."


# --------------------------------------------------------------------------------- saving
def _file_mode(dest: Path) -> int:
    """Permission bits for ``dest``: the existing file's, else ``0666 & ~umask``."""
    try:
        return stat.S_IMODE(dest.stat().st_mode)
    except FileNotFoundError:
        umask = os.umask(0)
        os.umask(umask)
        return 0o666 & ~umask


def write_model_file(
    model: nn.Module,
    path: str | os.PathLike[str],
    *,
    kinds: Mapping[str, type[nn.Module]],
    metadata: Mapping[str, Any] | None = None,
) -> None:
    """Write ``model`` (an instance of exactly one of ``kinds``) to ``path``, atomically.

    The body of :func:`kbmap_torch.io.save_model` (see there); ``kinds`` maps the ``kind``
    names the caller can save to their classes.
    """
    kind = type(model).__name__
    if kinds.get(kind) is not type(model):
        raise ValueError(
            f"save_model: unsupported model type {type(model).__name__}; expected one of "
            f"{sorted(kinds)}"
        )
    config = _plain(model.get_config(), "config")  # type: ignore[operator]
    params: dict[str, Tensor] = {}
    for name, p in model.named_parameters():
        t = p.detach().to("cpu").contiguous().clone()
        if not bool(torch.isfinite(t).all()):
            raise ValueError(f"save_model: parameter {name!r} holds NaN/inf values")
        params[name] = t
    payload: dict[str, Any] = {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        "kind": kind,
        "config": config,
        "dtype": _dtype_name(next(iter(params.values())).dtype),
        "parameters": params,
        "outputs": _outputs_of(model),
        "library_version": __version__,
        "metadata": _plain(dict(metadata or {}), "metadata"),
    }
    _write_payload(payload, path)


def write_state_file(
    model: nn.Module,
    path: str | os.PathLike[str],
    *,
    state: dict[str, Any],
    metadata: Mapping[str, Any] | None = None,
) -> None:
    """Write a model of a *state kind* (its class name is the ``kind``): ``state`` (plain data
    and tensors, from the class's registered writer) under ``"state"``, no config, no
    parameters; atomically, like :func:`write_model_file`."""
    for name, t in model.state_dict().items():
        if isinstance(t, Tensor) and t.is_floating_point() and not bool(torch.isfinite(t).all()):
            raise ValueError(f"save_model: {name!r} holds NaN/inf values")
    dtype = getattr(model, "dtype", torch.float64)
    payload: dict[str, Any] = {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        "kind": type(model).__name__,
        "config": {},
        "dtype": _dtype_name(dtype),
        "parameters": {},
        "state": state,
        "outputs": _outputs_of(model),
        "library_version": __version__,
        "metadata": _plain(dict(metadata or {}), "metadata"),
    }
    _write_payload(payload, path)


def _write_payload(payload: dict[str, Any], path: str | os.PathLike[str]) -> None:
    """``torch.save`` to a temporary name in the directory, then rename (see save_model)."""
    dest = Path(os.fspath(path))
    if dest.is_dir():
        raise ValueError(f"save_model: {str(dest)!r} is a directory; give a file name")
    if dest.is_symlink():
        # Write through the link (replacing the link itself would detach it from its target).
        dest = Path(os.path.realpath(dest))
        if dest.is_dir():
            raise ValueError(f"save_model: {str(path)!r} links to a directory")
    if not dest.parent.exists():
        raise FileNotFoundError(f"save_model: directory {str(dest.parent)!r} does not exist")
    mode = _file_mode(dest)
    fd, tmp = tempfile.mkstemp(prefix=f".{dest.name}.", suffix=".tmp", dir=dest.parent)
    try:
        os.fchmod(fd, mode)  # mkstemp makes 0600; keep the old file's mode (new: 0666 & ~umask)
        with os.fdopen(fd, "wb") as fh:
            torch.save(payload, fh)
        os.replace(tmp, dest)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


# --------------------------------------------------------------------------------- loading
def _load_error(where: str, exc: BaseException) -> str:
    """A one-line reason for a refused ``torch.load`` (torch's own text advises
    ``weights_only=False``, which is exactly what must not be done with an untrusted file)."""
    lines = [ln.strip() for ln in str(exc).splitlines() if ln.strip()]
    refused = [ln for ln in lines if "GLOBAL" in ln]
    if refused:
        return (
            f"{where}: refused to load: the file holds Python objects other than tensors and "
            f"plain types ({refused[0]}); kbmap_torch model files never need them, and nothing "
            "from the file was run (torch.load weights_only=True)"
        )
    detail = next((ln for ln in lines if ln.startswith("Unsupported")), None)
    detail = detail or (lines[0] if lines and "weights_only" not in lines[0] else "")
    return (
        f"{where}: not a kbmap_torch model file (torch.load with weights_only=True failed: "
        f"{type(exc).__name__}{': ' + detail[:200] if detail else ''})"
    )


def _read_payload(path: str | os.PathLike[str]) -> tuple[dict[str, Any], str]:
    src = Path(os.fspath(path))
    where = str(src)
    if not src.exists():
        raise FileNotFoundError(f"model file not found: {where!r}")
    if not src.is_file():
        raise ValueError(f"model path is not a file: {where!r}")
    try:
        # weights_only: the restricted unpickler builds only tensors and plain containers, and
        # refuses any other global *before* calling it (no code from the file runs).
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # e.g. "Detected pickle protocol 4 ..."
            payload = torch.load(src, map_location="cpu", weights_only=True)
    except Exception as exc:  # UnpicklingError, RuntimeError (not a zip/pickle), EOFError ...
        raise ValueError(_load_error(where, exc)) from exc
    if not isinstance(payload, dict):
        raise ValueError(
            f"{where}: not a kbmap_torch model file (holds a {type(payload).__name__}, expected "
            "the dict written by save_model)"
        )
    if payload.get("format") != FORMAT:
        raise ValueError(
            f"{where}: not a kbmap_torch model file (format {payload.get('format')!r}, expected "
            f"{FORMAT!r})"
        )
    missing = [k for k in _REQUIRED if k not in payload]
    if missing:
        raise ValueError(f"{where}: model file is missing the key(s) {missing}")
    version = payload["format_version"]
    if not isinstance(version, int) or isinstance(version, bool) or version < 1:
        raise ValueError(f"{where}: bad format_version {version!r}")
    if version > FORMAT_VERSION:
        raise ValueError(
            f"{where}: format version {version} was written by a newer kbmap_torch "
            f"({payload.get('library_version', '?')}); this one reads up to {FORMAT_VERSION}"
        )
    return payload, where


def _int_field(config: dict[str, Any], key: str, default: int, where: str) -> int:
    value = config.get(key, default)
    if not isinstance(value, int) or isinstance(value, bool) or value < 1:
        raise ValueError(f"{where}: the stored layout is invalid: {key} must be a positive int")
    return value


def _expected_shapes(kind: str, config: dict[str, Any], where: str) -> dict[str, tuple[int, ...]]:
    """Parameter shapes the stored layout implies, computed without building the model
    (``KBMapLayer``: ``control_net (3^d_r n_p^d_p, out)``; ``TensorTrainKBMap``: ``left (p, r)``,
    ``cores.k (n_k, r, r)``, ``right (r, q)`` with ``(p, q)`` from its output layout)."""
    if "alpha" in config and isinstance(config["alpha"], bool):
        raise ValueError(f"{where}: the stored layout is invalid: alpha must be a float")
    try:
        types = parse_joint_types(config["joint_types"])
    except (KeyError, TypeError, ValueError) as exc:
        raise ValueError(f"{where}: the stored layout is invalid: {_short(exc)}") from exc
    out = _int_field(config, "out_features", 3, where)
    if kind == "KBMapLayer":
        per_p = 2 if config.get("prismatic", "affine") == "affine" else 3
        n_ctrl = math.prod(3 if t == "revolute" else per_p for t in types)
        return {"control_net": (n_ctrl, out)}
    rank = _int_field(config, "rank", 4, where)
    layout = config.get("layout", "auto")
    if layout == "auto":
        layout = "pose" if out == POSE_FEATURES else "vector"
    p, q = (out, 1) if layout == "vector" else (3, 4) if layout == "pose" else (3, out // 3)
    shapes: dict[str, tuple[int, ...]] = {"left": (p, rank)}
    for k, t in enumerate(types):
        shapes[f"cores.{k}"] = (3 if t == "revolute" else 2, rank, rank)
    shapes["right"] = (rank, q)
    return shapes


def _check_stored_shapes(kind: str, config: dict[str, Any], params: Any, where: str) -> None:
    """Compare the stored tensors with the layout *before* allocating a model for it, so a
    crafted file (22 joints, ``out_features`` 4e7, a rank of 1e5, parameters removed) fails
    fast instead of asking for gigabytes."""
    if not isinstance(params, dict):
        raise ValueError(f"{where}: 'parameters' must be a dict, got {type(params).__name__}")
    shapes = _expected_shapes(kind, config, where)
    missing = sorted(set(shapes) - set(params))
    extra = sorted(set(params) - set(shapes))
    if missing or extra:
        raise ValueError(
            f"{where}: parameters do not match a {kind} of layout {config.get('joint_types')!r}"
            + (f"; missing {missing}" if missing else "")
            + (f"; unexpected {extra}" if extra else "")
        )
    for name, shape in shapes.items():
        t = params[name]
        if not isinstance(t, Tensor):
            raise ValueError(f"{where}: parameter {name!r} is not a tensor")
        if tuple(t.shape) != shape:
            raise ValueError(
                f"{where}: parameter {name!r} has shape {tuple(t.shape)}, but the stored "
                f"layout ({config.get('joint_types')!r}, out_features="
                f"{config.get('out_features')}) needs {shape}"
            )


def _rebuild(
    payload: dict[str, Any],
    where: str,
    dtype: torch.dtype | None,
    kinds: Mapping[str, type[nn.Module]],
    builders: Mapping[str, Builder] | None = None,
) -> nn.Module:
    kind = payload["kind"]
    if builders and kind in builders:
        if dtype is not None and (
            not isinstance(dtype, torch.dtype) or not dtype.is_floating_point
        ):
            raise ValueError(f"dtype must be a floating torch dtype, got {dtype!r}")
        try:
            return builders[kind](payload["state"], dtype)
        except (KeyError, TypeError, ValueError, AttributeError, RuntimeError) as exc:
            raise ValueError(f"{where}: the stored {kind} is invalid: {_short(exc)}") from exc
    if kind not in KINDS:
        raise ValueError(f"{where}: unknown model kind {kind!r}; expected one of {sorted(KINDS)}")
    if kind not in kinds:
        # A valid file of a kind this caller cannot build (KBMapLayer.load of a tensor train).
        wanted = " or ".join(sorted(kinds))
        raise ValueError(
            f"{where}: holds a {kind}, not a {wanted}; use kbmap_torch.io.load_model_file"
        )
    config = payload["config"]
    if not isinstance(config, dict):
        raise ValueError(f"{where}: 'config' must be a dict, got {type(config).__name__}")
    stored = payload["dtype"]
    if stored not in _DTYPES:
        raise ValueError(f"{where}: unsupported dtype {stored!r}; expected one of {list(_DTYPES)}")
    if dtype is not None and (not isinstance(dtype, torch.dtype) or not dtype.is_floating_point):
        raise ValueError(f"dtype must be a floating torch dtype, got {dtype!r}")
    build_dtype = dtype if dtype is not None else _DTYPES[stored]
    _check_stored_shapes(kind, config, payload.get("parameters"), where)
    try:
        model = kinds[kind](**config, dtype=build_dtype)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{where}: the stored layout is invalid: {_short(exc)}") from exc
    params = payload["parameters"]
    if not isinstance(params, dict):
        raise ValueError(f"{where}: 'parameters' must be a dict, got {type(params).__name__}")
    expected = dict(model.named_parameters())
    missing = sorted(set(expected) - set(params))
    extra = sorted(set(params) - set(expected))
    if missing or extra:
        raise ValueError(
            f"{where}: parameters do not match a {kind} of layout {config.get('joint_types')!r}"
            + (f"; missing {missing}" if missing else "")
            + (f"; unexpected {extra}" if extra else "")
        )
    with torch.no_grad():
        for name, p in expected.items():
            t = params[name]
            if not isinstance(t, Tensor) or not t.is_floating_point():
                raise ValueError(f"{where}: parameter {name!r} is not a floating-point tensor")
            if tuple(t.shape) != tuple(p.shape):
                raise ValueError(
                    f"{where}: parameter {name!r} has shape {tuple(t.shape)}, but the stored "
                    f"layout ({config.get('joint_types')!r}, out_features="
                    f"{config.get('out_features')}) needs {tuple(p.shape)}"
                )
            if t.dtype != _DTYPES[stored]:
                raise ValueError(
                    f"{where}: parameter {name!r} is {t.dtype}, the file says {stored}"
                )
            if not bool(torch.isfinite(t).all()):
                raise ValueError(f"{where}: parameter {name!r} holds NaN/inf values")
            p.copy_(t)
    return model


@dataclass(frozen=True)
class LoadedFile:
    """What :func:`read_model_file` returns (:class:`kbmap_torch.io.ModelFile` has the docs)."""

    model: nn.Module
    outputs: str
    metadata: dict[str, Any]
    library_version: str
    format_version: int
    path: str


def read_model_file(
    path: str | os.PathLike[str],
    *,
    kinds: Mapping[str, type[nn.Module]],
    dtype: torch.dtype | None = None,
    joint_types: str | Sequence[str] | None = None,
    builders: Mapping[str, Builder] | None = None,
) -> LoadedFile:
    """Read and check a model file; the body of :func:`kbmap_torch.io.load_model_file`.

    ``kinds`` maps the ``kind`` names the caller can build to their classes; a valid file of
    another known kind is refused with a ``ValueError`` naming it. ``builders`` rebuild the
    state kinds (:data:`Builder`).
    """
    payload, where = _read_payload(path)
    model = _rebuild(payload, where, dtype, kinds, builders)
    if joint_types is not None:
        want = "".join("P" if t == "prismatic" else "R" for t in parse_joint_types(joint_types))
        have = str(model.joint_codes)
        if want != have:
            raise ValueError(
                f"{where}: the model is for joint layout {have!r} ({len(have)} joints), "
                f"expected {want!r} ({len(want)} joints)"
            )
    outputs = payload.get("outputs", _outputs_of(model))
    if outputs not in ("position", "pose", "custom"):
        raise ValueError(f"{where}: unknown output layout {outputs!r}")
    n_out = int(getattr(model, "out_features", 0))
    expected = {"position": 3, "pose": 12}.get(str(outputs))
    if expected is not None and n_out != expected:
        raise ValueError(
            f"{where}: the file says its outputs are {outputs!r} ({expected} values), but the "
            f"model has {n_out} outputs"
        )
    meta = payload.get("metadata", {})
    if not isinstance(meta, dict):
        raise ValueError(f"{where}: 'metadata' must be a dict, got {type(meta).__name__}")
    version = payload.get("library_version", "")
    return LoadedFile(
        model=model,
        outputs=str(outputs),
        metadata=meta,
        library_version=str(version),
        format_version=int(payload["format_version"]),
        path=where,
    )
