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
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import torch
from torch import nn

from ._model_file import FORMAT as FORMAT
from ._model_file import FORMAT_VERSION as FORMAT_VERSION
from ._model_file import Builder, _short, read_model_file, write_model_file, write_state_file
from .layer import KBMapLayer
from .tensor_train import TensorTrainKBMap

__all__ = [
    "FORMAT",
    "FORMAT_VERSION",
    "ModelFile",
    "joint_limits_from_metadata",
    "load_model",
    "load_model_file",
    "register_model_class",
    "save_model",
]

# The model classes a file may hold.
_KINDS: dict[str, type[nn.Module]] = {
    "KBMapLayer": KBMapLayer,
    "TensorTrainKBMap": TensorTrainKBMap,
}
# Model classes of higher layers (the calibrated models), registered by their package:
# class name -> (class, writer of its plain state, builder from that state).
_STATE_KINDS: dict[str, tuple[type[nn.Module], Callable[[nn.Module], dict[str, Any]], Builder]] = {}


def register_model_class(
    cls: type[nn.Module],
    to_state: Callable[[nn.Module], dict[str, Any]],
    from_state: Builder,
) -> None:
    """Let :func:`save_model` / :func:`load_model_file` write and read ``cls``.

    For model classes that are not a control net or a tensor train (the calibrated models of
    :mod:`kbmap_torch.calibration`, registered when it is imported, which ``import
    kbmap_torch`` does): the file holds ``to_state(model)`` (plain data and tensors, read back
    with ``weights_only=True``) and ``from_state(state, dtype)`` rebuilds the model.

    Args:
        cls: the class (its ``__name__`` is the file's ``kind``).
        to_state: ``model -> dict`` of plain types and tensors.
        from_state: ``(state, dtype or None) -> model``.
    """
    _STATE_KINDS[cls.__name__] = (cls, to_state, from_state)


# --------------------------------------------------------------------------------- saving
def save_model(
    model: nn.Module,
    path: str | os.PathLike[str],
    *,
    metadata: Mapping[str, Any] | None = None,
) -> None:
    """Write ``model`` (a :class:`~kbmap_torch.KBMapLayer`, ``TensorTrainKBMap`` or a
    calibrated model, e.g. ``Calibration.model``) to ``path``.

    The file holds the parameters (the control net) in the model's dtype, the layout
    (``model.get_config()``), the output layout (``"position"``/``"pose"``/``"custom"``), the
    library version and ``metadata``; see the module docstring. The file is written to a
    temporary name in the same directory and renamed, so an interrupted save never leaves a
    truncated model behind; an existing file keeps its permission bits (a new one gets
    ``0666 & ~umask``, i.e. 0644 usually) and a symbolic link is written through (its target
    is replaced, the link stays).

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
    entry = _STATE_KINDS.get(type(model).__name__)
    if entry is not None and type(model) is entry[0]:
        write_state_file(model, path, state=entry[1](model), metadata=metadata)
        return
    write_model_file(model, path, kinds=_KINDS, metadata=metadata)


# --------------------------------------------------------------------------------- loading
@dataclass(frozen=True)
class ModelFile:
    """A loaded model file.

    Attributes:
        model: the rebuilt module (``KBMapLayer``, ``TensorTrainKBMap`` or a registered
            calibrated model), on the CPU.
        outputs: ``"position"``, ``"pose"`` or ``"custom"``.
        metadata: the plain-typed metadata saved with it (empty dict if none).
        library_version: the ``kbmap_torch`` version that wrote the file.
        format_version: the file format version.
        path: where it was read from.
    """

    model: Any  # KBMapLayer | TensorTrainKBMap | a registered calibrated model
    outputs: str
    metadata: dict[str, Any] = field(default_factory=dict)
    library_version: str = ""
    format_version: int = FORMAT_VERSION
    path: str = ""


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
    builders = {k: v[2] for k, v in _STATE_KINDS.items()}
    loaded = read_model_file(
        path, kinds=_KINDS, dtype=dtype, joint_types=joint_types, builders=builders
    )
    return ModelFile(
        model=loaded.model,
        outputs=loaded.outputs,
        metadata=loaded.metadata,
        library_version=loaded.library_version,
        format_version=loaded.format_version,
        path=loaded.path,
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
