"""Model files: save a KB-Map with its layout and metadata, load it back safely.

A model file is ``torch.save`` of one ``dict`` holding only plain Python types (``str``,
``int``, ``float``, ``bool``, ``None``, lists and ``str``-keyed dicts of these) and tensors::

    {
        "format": "kbmap_torch.model",
        "format_version": 1,
        "kind": "KBMapLayer",                 # or "TensorTrainKBMap"
        "config": layer.get_config(),         # joint types, basis, alpha, prismatic form/limits,
                                              # out_features: enough to rebuild the layout
        "dtype": "float64",
        "parameters": {"control_net": G},     # the module's parameters, by name
        "outputs": "position" | "pose" | "custom",
        "library_version": kbmap_torch.__version__,
        "metadata": {...},                    # robot name, joint names and limits, ... (plain)
    }

:func:`load_model` reads it with ``torch.load(..., weights_only=True)``: a file holding
anything but the types above (for instance a pickle whose ``__reduce__`` would run code) is
refused with a ``ValueError`` *before* any of its objects is built. The layout is rebuilt from
``config`` and every parameter's name, shape and dtype is checked, so a round trip is bit-exact
and a file that does not describe a consistent model never loads.
"""

from __future__ import annotations

import math
import os
import tempfile
import warnings
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import torch
from torch import Tensor, nn

from .layer import KBMapLayer, parse_joint_types
from .pose import POSE_FEATURES

if TYPE_CHECKING:  # pragma: no cover
    from .tensor_train import TensorTrainKBMap

__all__ = [
    "FORMAT",
    "FORMAT_VERSION",
    "ModelFile",
    "joint_limits_from_metadata",
    "load_model",
    "load_model_file",
    "save_model",
]

FORMAT = "kbmap_torch.model"
"""The ``format`` field of every model file."""
FORMAT_VERSION = 1
"""The model-file format version this library writes (and the newest it reads)."""
_REQUIRED = ("format", "format_version", "kind", "config", "dtype", "parameters")
_DTYPES = {"float16": torch.float16, "bfloat16": torch.bfloat16, "float32": torch.float32}
_DTYPES["float64"] = torch.float64
_MAX_DEPTH = 16


# --------------------------------------------------------------------------------- helpers
def _kinds() -> dict[str, type[nn.Module]]:
    """Model classes a file may hold (TensorTrainKBMap only if that module is importable)."""
    kinds: dict[str, type[nn.Module]] = {"KBMapLayer": KBMapLayer}
    try:
        from .tensor_train import TensorTrainKBMap
    except ImportError:  # pragma: no cover - optional module
        pass
    else:
        kinds["TensorTrainKBMap"] = TensorTrainKBMap
    return kinds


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
def save_model(
    model: nn.Module,
    path: str | os.PathLike[str],
    *,
    metadata: Mapping[str, Any] | None = None,
) -> None:
    """Write ``model`` (a :class:`~kbmap_torch.KBMapLayer` or ``TensorTrainKBMap``) to ``path``.

    The file holds the parameters (the control net) in the model's dtype, the layout
    (``model.get_config()``), the output layout (``"position"``/``"pose"``/``"custom"``), the
    library version and ``metadata``; see the module docstring. The file is written to a
    temporary name in the same directory and renamed, so an interrupted save never leaves a
    truncated model behind.

    Args:
        model: the module to save (moved to the CPU in the file; the module is not changed).
        path: destination, conventionally ``*.pt``.
        metadata: optional plain-typed information (e.g. ``robot``, ``joint_names``,
            ``joint_lower``/``joint_upper`` lists, training region); tuples are stored as
            lists. Tensors are refused: convert them with ``.tolist()``.

    Raises:
        ValueError: ``model`` is not a supported kind, has non-finite parameters, or
            ``metadata`` holds anything but plain types.
    """
    kinds = _kinds()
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
    from . import __version__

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
    dest = Path(os.fspath(path))
    if dest.is_dir():
        raise ValueError(f"save_model: {str(dest)!r} is a directory; give a file name")
    if not dest.parent.exists():
        raise FileNotFoundError(f"save_model: directory {str(dest.parent)!r} does not exist")
    fd, tmp = tempfile.mkstemp(prefix=f".{dest.name}.", suffix=".tmp", dir=dest.parent)
    try:
        with os.fdopen(fd, "wb") as fh:
            torch.save(payload, fh)
        os.replace(tmp, dest)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


# --------------------------------------------------------------------------------- loading
@dataclass(frozen=True)
class ModelFile:
    """A loaded model file.

    Attributes:
        model: the rebuilt module (``KBMapLayer`` or ``TensorTrainKBMap``), on the CPU.
        outputs: ``"position"``, ``"pose"`` or ``"custom"``.
        metadata: the plain-typed metadata saved with it (empty dict if none).
        library_version: the ``kbmap_torch`` version that wrote the file.
        format_version: the file format version.
        path: where it was read from.
    """

    model: KBMapLayer | TensorTrainKBMap
    outputs: str
    metadata: dict[str, Any] = field(default_factory=dict)
    library_version: str = ""
    format_version: int = FORMAT_VERSION
    path: str = ""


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


def _check_dense_size(config: dict[str, Any], params: Any, where: str) -> None:
    """Compare the stored control net with the layout *before* allocating a layer for it, so a
    corrupt file naming 22 joints fails fast instead of asking for a 3^22-point net."""
    if "alpha" in config and isinstance(config["alpha"], bool):
        raise ValueError(f"{where}: the stored layout is invalid: alpha must be a float")
    try:
        types = parse_joint_types(config["joint_types"])
    except (KeyError, TypeError, ValueError) as exc:
        raise ValueError(f"{where}: the stored layout is invalid: {_short(exc)}") from exc
    per_p = 2 if config.get("prismatic", "affine") == "affine" else 3
    n_ctrl = 1
    for t in types:
        n_ctrl *= 3 if t == "revolute" else per_p
    net = params.get("control_net") if isinstance(params, dict) else None
    if isinstance(net, Tensor) and (net.dim() != 2 or int(net.shape[0]) != n_ctrl):
        raise ValueError(
            f"{where}: parameter 'control_net' has shape {tuple(net.shape)}, but the stored "
            f"layout ({config.get('joint_types')!r}, out_features={config.get('out_features')}) "
            f"needs ({n_ctrl}, {config.get('out_features')})"
        )


def _rebuild(payload: dict[str, Any], where: str, dtype: torch.dtype | None) -> nn.Module:
    kinds = _kinds()
    kind = payload["kind"]
    if kind not in kinds:
        raise ValueError(f"{where}: unknown model kind {kind!r}; expected one of {sorted(kinds)}")
    config = payload["config"]
    if not isinstance(config, dict):
        raise ValueError(f"{where}: 'config' must be a dict, got {type(config).__name__}")
    stored = payload["dtype"]
    if stored not in _DTYPES:
        raise ValueError(f"{where}: unsupported dtype {stored!r}; expected one of {list(_DTYPES)}")
    if dtype is not None and (not isinstance(dtype, torch.dtype) or not dtype.is_floating_point):
        raise ValueError(f"dtype must be a floating torch dtype, got {dtype!r}")
    build_dtype = dtype if dtype is not None else _DTYPES[stored]
    if kind == "KBMapLayer":
        _check_dense_size(config, payload.get("parameters"), where)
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


def load_model_file(
    path: str | os.PathLike[str],
    *,
    dtype: torch.dtype | None = None,
    joint_types: str | Sequence[str] | None = None,
) -> ModelFile:
    """Read a file written by :func:`save_model`, with its metadata.

    Args:
        path: the model file.
        dtype: rebuild the model in this floating dtype (default: the stored one, which makes
            the round trip bit-exact).
        joint_types: if given (``"RRPRRR"`` or a sequence), refuse a model of another joint
            layout with a ``ValueError`` (e.g. a model of another robot).

    Returns:
        A :class:`ModelFile`.

    Raises:
        FileNotFoundError: no such file.
        ValueError: not a model file, unsafe content (anything ``weights_only=True`` refuses),
            missing keys, a newer format, an invalid layout, parameters of the wrong name,
            shape or dtype, NaN/inf, or a layout other than ``joint_types``.
    """
    payload, where = _read_payload(path)
    model = _rebuild(payload, where, dtype)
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
    return ModelFile(
        model=model,  # type: ignore[arg-type]
        outputs=str(outputs),
        metadata=meta,
        library_version=str(version),
        format_version=int(payload["format_version"]),
        path=where,
    )


def load_model(
    path: str | os.PathLike[str],
    *,
    dtype: torch.dtype | None = None,
    joint_types: str | Sequence[str] | None = None,
) -> KBMapLayer:
    """Read a :class:`~kbmap_torch.KBMapLayer` written by :func:`save_model`.

    ``torch.load(..., weights_only=True)``; see :func:`load_model_file` for the checks and for
    the metadata. A file holding a ``TensorTrainKBMap`` is refused here (use
    :func:`load_model_file`).

    Args:
        path: the model file.
        dtype: rebuild in this dtype (default: the stored one; the round trip is bit-exact).
        joint_types: optional expected joint layout, e.g. ``"RRRRRR"``.

    Returns:
        The layer, on the CPU.

    Raises:
        FileNotFoundError, ValueError: as :func:`load_model_file`.
    """
    mf = load_model_file(path, dtype=dtype, joint_types=joint_types)
    if not isinstance(mf.model, KBMapLayer):
        raise ValueError(
            f"{mf.path}: holds a {type(mf.model).__name__}, not a KBMapLayer; use "
            "kbmap_torch.io.load_model_file"
        )
    return mf.model


def joint_limits_from_metadata(
    metadata: Mapping[str, Any], n_joints: int
) -> tuple[list[float], list[float]] | None:
    """``(lower, upper)`` stored by the CLI (``joint_lower``/``joint_upper``), or ``None``.

    Raises ``ValueError`` if they are present but malformed.
    """
    lo, hi = metadata.get("joint_lower"), metadata.get("joint_upper")
    if lo is None and hi is None:
        return None
    if not (isinstance(lo, list) and isinstance(hi, list) and len(lo) == len(hi) == n_joints):
        raise ValueError(
            f"model metadata: joint_lower/joint_upper must be two lists of {n_joints} numbers"
        )
    try:
        lower = [float(v) for v in lo]
        upper = [float(v) for v in hi]
    except (TypeError, ValueError) as exc:
        raise ValueError(f"model metadata: joint limits are not numbers: {_short(exc)}") from exc
    if not all(
        math.isfinite(a) and math.isfinite(b) and b > a for a, b in zip(lower, upper, strict=True)
    ):
        raise ValueError("model metadata: joint limits must be finite with lower < upper")
    return lower, upper
