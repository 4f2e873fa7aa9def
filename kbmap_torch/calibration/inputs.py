"""Checks of measured data shared by fitting, evaluation, export and update: shapes, forms
(one point, a marker set, poses), NaN / inf rows named, poses checked rigid."""

from __future__ import annotations

from typing import Any

import torch
from torch import Tensor

from .._batch import as_float_tensor
from .frames import check_poses

F64 = torch.float64


def _as_model_input(theta: Any, d: int, name: str = "theta") -> Tensor:
    th = as_float_tensor(theta, name).detach()
    if th.dim() == 0 or th.shape[-1] != d:
        raise ValueError(f"{name}: expected shape (..., {d}) ({d} joints), got {tuple(th.shape)}")
    return th


def _form_of(measured: Tensor, name: str) -> str:
    if measured.dim() == 2 and measured.shape[1] == 3:
        return "point"
    if measured.dim() == 3 and tuple(measured.shape[1:]) == (4, 4):
        return "pose"
    if measured.dim() == 3 and measured.shape[2] == 3 and measured.shape[1] >= 1:
        return "points"
    raise ValueError(
        f"{name}: expected (m, 3) points, (m, n, 3) marker sets or (m, 4, 4) poses, "
        f"got shape {tuple(measured.shape)}"
    )


def _check_rows(t: Tensor, name: str) -> None:
    bad = (~torch.isfinite(t)).reshape(t.shape[0], -1).any(1)
    if bool(bad.any()):
        rows = bad.nonzero()[:, 0].tolist()
        more = f" (and {len(rows) - 5} more)" if len(rows) > 5 else ""
        raise ValueError(f"{name}: row(s) {rows[:5]}{more} contain NaN or inf; drop or repair them")


def _prepare(
    theta: Any, measured: Any, d: int, label: str, form: str | None = None
) -> tuple[Tensor, Tensor, str]:
    th = as_float_tensor(theta, f"{label} theta").detach().to(F64).cpu()
    if th.dim() != 2 or th.shape[1] != d:
        raise ValueError(
            f"{label} theta: expected shape (m, {d}) ({d} joints), got {tuple(th.shape)}"
        )
    y = as_float_tensor(measured, f"{label} measured").detach().to(F64).cpu()
    f = _form_of(y, f"{label} measured")
    if form is not None and f != form:
        raise ValueError(f"{label} measured: form {f!r} differs from the training data's {form!r}")
    if y.shape[0] != th.shape[0]:
        raise ValueError(f"{label}: theta has {th.shape[0]} rows but measured has {y.shape[0]}")
    _check_rows(th, f"{label} theta")
    _check_rows(y, f"{label} measured")
    if f == "pose":
        y = check_poses(y, f"{label} measured")
    elif f == "point":
        y = y[:, None, :]
    return th, y, f
