"""Calibrated models as plain data (tensors, numbers, strings) and back: the model part of a
calibration file (``torch.load(weights_only=True)``) and of :func:`kbmap_torch.io.save_model`
for :class:`~.compliance.CompliantModel` / :class:`~.geometric.CompliantChain`."""

from __future__ import annotations

from typing import Any

import torch
from torch import Tensor, nn

from ..tensor_train import ChainGeometry, TensorTrainKBMap
from .chain import ChainFit, CompliantChain, Identification
from .compliance import CompliantModel, GravityLever

F64 = torch.float64

__all__ = ["identification_from_state", "identification_state", "model_from_state", "model_state"]


def identification_state(ident: Identification | None) -> dict[str, Any] | None:
    """An :class:`~.geometric.Identification` as plain data (``None`` stays ``None``)."""
    if ident is None:
        return None
    return {
        "n_directions": ident.n_directions,
        "n_determined": ident.n_determined,
        "noise_m": ident.noise_m,
        "threshold": ident.threshold,
        "singular_values": ident.singular_values.cpu(),
        "worst": list(ident.worst),
    }


def identification_from_state(st: dict[str, Any] | None) -> Identification | None:
    """The inverse of :func:`identification_state`."""
    if st is None:
        return None
    return Identification(
        int(st["n_directions"]),
        int(st["n_determined"]),
        float(st["noise_m"]),
        float(st["threshold"]),
        st["singular_values"],
        tuple(st["worst"]),
    )


def _lever_state(lv: Any) -> dict[str, Any]:
    """A :class:`GravityLever`'s layout and tensors as plain data (model files)."""
    return {
        "joint_types": list(lv.joint_types),
        "prismatic_limits": [list(p) for p in lv.prismatic_limits],
        "origins": lv.origins.cpu(),
        "axes": lv.axes.cpu(),
        "end": lv.end.cpu(),
        "point": lv.point.cpu(),
    }


def model_state(model: nn.Module) -> dict[str, Any]:
    """A calibrated model (:class:`~.geometric.CompliantChain`, a
    :class:`~kbmap_torch.tensor_train.TensorTrainKBMap` or a :class:`~.compliance.CompliantModel`
    around one) as plain data: its layout, tensors and dtype; ``TypeError`` for other models."""
    if isinstance(model, CompliantChain):
        lv = model.lever
        return {
            "kind": "compliant chain",
            "form": model.form,
            "lever": _lever_state(lv),
            "buffers": {k: v.detach().cpu() for k, v in model.named_buffers() if "." not in k},
            "dtype": str(model.dtype).replace("torch.", ""),
        }
    tt = model.model if isinstance(model, CompliantModel) else model
    if not isinstance(tt, TensorTrainKBMap):
        raise TypeError(f"cannot save a {type(tt).__name__} model")
    cfg = tt.get_config()
    out: dict[str, Any] = {
        "config": {
            **cfg,
            "prismatic_limits": [list(map(float, p)) for p in cfg["prismatic_limits"]],
        },
        # tensors only: the layout (``_extra_state``) is stored under "config" and checked on load
        "state": {k: v.detach().cpu() for k, v in tt.state_dict().items() if isinstance(v, Tensor)},
        "dtype": str(tt.dtype).replace("torch.", ""),
        "compliance": None,
    }
    if isinstance(model, CompliantModel):
        lv = model.lever
        out["compliance"] = {**_lever_state(lv), "c": model.compliance.cpu()}
    return out


def _lever_from_state(lv: dict[str, Any]) -> GravityLever:
    """The inverse of :func:`_lever_state`."""
    geom = ChainGeometry(
        tuple(lv["joint_types"]),
        lv["origins"],
        lv["axes"],
        lv["end"],
        tuple(tuple(p) for p in lv["prismatic_limits"]),
    )
    return GravityLever(geom, lv["point"])


def model_from_state(st: dict[str, Any]) -> nn.Module:
    """The inverse of :func:`model_state`."""
    if st.get("kind") == "compliant chain":
        b = st["buffers"]
        lever = _lever_from_state(st["lever"])
        geom = lever.geometry
        n = len(geom.joint_types)
        fit = ChainFit(
            form=st["form"],
            twists="full",
            origins=b["origins"],
            joint_twists=torch.zeros(n, 6, dtype=F64),
            prismatic_scale=b["prismatic_scale"],
            compliance=b["compliance"],
            lever=lever,
            base=b["base"],
            tool=b["tool"],
            ridge=0.0,
            n_parameters=0,
            objective=0.0,
            x=torch.zeros(0, dtype=F64),
            tilt=b["tilt"],
        )
        return CompliantChain(geom, fit).to(dtype=getattr(torch, st["dtype"]))
    cfg = dict(st["config"])
    dtype = getattr(torch, st["dtype"])
    tt = TensorTrainKBMap(
        cfg.pop("joint_types"),
        cfg.pop("out_features"),
        rank=cfg.pop("rank"),
        prismatic_limits=cfg.pop("prismatic_limits") or None,
        layout=cfg.pop("layout"),
        dtype=dtype,
    )
    tt.load_state_dict({**st["state"], "_extra_state": tt.get_extra_state()})
    c = st["compliance"]
    if c is None:
        return tt
    return CompliantModel(tt, _lever_from_state(c), c["c"])
