r"""Plausibility checks on calibration data: units, angles, joint order, duplicates, limits.

The common mistakes with real measurement files all fit *something* and pass silently: positions
in millimetres, joint angles in degrees, two joint columns swapped, the same rows twice, a
nominal robot whose joint limits do not cover the data. :func:`~.pipeline.calibrate` runs these
checks once, after the registration of its first stage, and once more on the chosen geometric
fit. Every threshold is relative to the robot (its reach, its joint limits) or to the data's own
scale, never a figure of one data set:

* **joint values** (:func:`check_joint_values`): a revolute value beyond ``±2π`` (or beyond
  limits wider than that) by more than 5 %, or one outside the URDF limits by more than their
  range while the same values read as degrees would fit, is refused ("joint values look like
  degrees"); a prismatic value outside its
  limits by more than ten ranges that would fit read as millimetres is refused likewise. A value
  outside the limits by more than ``LIMIT_MARGIN`` of the range is a warning (e.g. the default
  ``±π`` of :func:`~kbmap_torch.robots.dh_urdf` for a joint that turns further).
* **positions** (:func:`check_positions`): a rigid point on the end link stays within the arm's
  reach plus the tool's length of the base; taking the tool at most as long as the arm, the
  measured points' spread (RMS distance from their centroid) is at most ``s_nom + r_max`` (the
  nominal flange's spread over the same configurations and its largest distance from the base).
  A spread above ``SPREAD_FACTOR`` times that bound, or a registration residual (the median
  per-row error of nominal kinematics + frames, robust to outliers) above the reach ``ℓ``
  itself, is refused ("positions look like millimetres"); a residual above ``RESIDUAL_WARN`` ·
  ``ℓ`` is a warning (the shipped real sets register to about 1 % of ``ℓ``).
* **duplicates** (:func:`duplicate_groups`): rows equal to another row to ``DUPLICATE_RTOL`` of
  each column's scale (joints and measurements both) are reported; cross-validation keeps a
  group in one fold (:func:`group_folds`), so a copy never scores its own original.
* **joint origins after the fit** (:func:`check_joint_origins`): the correction of one joint's
  origin alone moving the tool by more than ``ORIGIN_FACTOR`` · ``ℓ`` (RMS over the data) is far
  beyond manufacturing tolerances (a rotated joint frame, an axis shifted by centimetres): what
  a swapped or mis-signed joint column produces. A warning names the joints.

Refusals are ``ValueError``\ s naming the likely cause and the fix; ``checks=False`` (``kbmap
calibrate --no-checks``) turns them into warnings, for data that really are like that.
Warnings are :class:`PlausibilityWarning`\ s. Cost: O(m d) per check plus one chain evaluation
per joint for the origins (``m`` rows, ``d`` joints); the duplicate search sorts the rows.
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Sequence
from typing import Any

import numpy as np
import torch
from torch import Tensor

from ..tensor_train import ChainGeometry
from .chain import ChainFit, _chain, chain_predict
from .compliance import _features

__all__ = [
    "DUPLICATE_RTOL",
    "LIMIT_MARGIN",
    "ORIGIN_FACTOR",
    "OVERRIDE",
    "PlausibilityWarning",
    "RESIDUAL_WARN",
    "SPREAD_FACTOR",
    "check_joint_origins",
    "check_joint_values",
    "check_measurements",
    "check_positions",
    "duplicate_groups",
    "group_folds",
    "joint_origin_effects",
]

F64 = torch.float64
LIMIT_MARGIN = 0.1
"""Joint values outside the limits by more than this fraction of the range: a warning."""
SPREAD_FACTOR = 10.0
"""Measured spread above this many times the arm's possible spread: refused (millimetres)."""
RESIDUAL_WARN = 0.1
"""Registration residual (median per-row error) above this fraction of the reach ``ℓ``: a warning."""
ORIGIN_FACTOR = 0.1
"""A joint-origin correction moving the tool by more than this fraction of ``ℓ``: a warning."""
DUPLICATE_RTOL = 1e-6
"""Rows equal to this fraction of each column's scale (``max(1, max |column|)``) are copies."""
OVERRIDE = "checks=False (kbmap calibrate --no-checks)"
"""How to override a refusal, quoted in every message."""
_TWO_PI_SLACK = 1.05  # "beyond ±2π": by more than 5 %


class PlausibilityWarning(UserWarning):
    """Calibration data that fit but look wrong (limits, duplicates, joint origins)."""


def _names(d: int, joint_names: Sequence[str] | None) -> list[str]:
    if joint_names is not None and len(joint_names) == d:
        return [str(n) for n in joint_names]
    return [f"q{k + 1}" for k in range(d)]


def _refuse(message: str, strict: bool) -> None:
    text = f"{message}. If the data really are like that, pass {OVERRIDE}"
    if strict:
        raise ValueError(text)
    warnings.warn(text, PlausibilityWarning, stacklevel=3)


def _warn(message: str) -> str:
    warnings.warn(message, PlausibilityWarning, stacklevel=3)
    return message


# ============================================================================== joint values
def check_joint_values(
    theta: Tensor,
    joint_types: Sequence[str],
    lower: Tensor | None,
    upper: Tensor | None,
    *,
    joint_names: Sequence[str] | None = None,
    label: str = "theta",
    strict: bool = True,
) -> list[str]:
    """Refuse joint values in degrees (or prismatic ones in mm); warn about exceeded limits.

    Args:
        theta: ``(m, d)`` joint values as given (rad for revolute, m for prismatic joints).
        joint_types: ``d`` entries ``"revolute"`` / ``"prismatic"`` (a continuous joint is
            revolute with infinite limits).
        lower, upper: ``(d,)`` the robot's joint limits (``±inf`` where it has none), or
            ``None`` for none at all.
        joint_names: names used in the messages (default ``q1..qd``).
        label: what ``theta`` is, in the messages (e.g. ``"training theta"``).
        strict: refuse with a ``ValueError`` (else the refusal is a warning).

    Returns:
        The warnings issued (also sent as :class:`PlausibilityWarning`).

    Raises:
        ValueError: (``strict``) "joint values look like degrees" / "look like millimetres".
    """
    th = theta.detach().to(F64).cpu()
    d = th.shape[1]
    names = _names(d, joint_names)
    inf = torch.full((d,), math.inf, dtype=F64)
    ok = isinstance(lower, Tensor) and isinstance(upper, Tensor)
    lo = lower.detach().to(F64).cpu().reshape(d) if ok else -inf  # type: ignore[union-attr]
    hi = upper.detach().to(F64).cpu().reshape(d) if ok else inf  # type: ignore[union-attr]
    mn, mx = th.min(0).values, th.max(0).values
    big = th.abs().max(0).values
    degree_like: list[str] = []
    mm_like: list[str] = []
    outside: list[str] = []
    for k in range(d):
        finite = bool(torch.isfinite(lo[k]) and torch.isfinite(hi[k]))
        rng = float(hi[k] - lo[k]) if finite else math.inf
        excess = max(float(lo[k] - mn[k]), float(mx[k] - hi[k]), 0.0)
        span = f"{names[k]} in [{float(mn[k]):.4g}, {float(mx[k]):.4g}]"
        if joint_types[k] == "revolute":
            in_deg = (
                not finite
                or (float(mn[k]) * math.pi / 180 >= float(lo[k]) - LIMIT_MARGIN * rng)
                and (float(mx[k]) * math.pi / 180 <= float(hi[k]) + LIMIT_MARGIN * rng)
            )
            turn = max(2 * math.pi, float(-lo[k]), float(hi[k])) if finite else 2 * math.pi
            if float(big[k]) > _TWO_PI_SLACK * turn or (finite and excess > rng and in_deg):
                degree_like.append(span)
                continue
        elif finite and excess > 10 * rng:
            in_mm = float(mn[k]) / 1000 >= float(lo[k]) - LIMIT_MARGIN * rng and (
                float(mx[k]) / 1000 <= float(hi[k]) + LIMIT_MARGIN * rng
            )
            if in_mm:
                mm_like.append(span)
                continue
        if finite and excess > LIMIT_MARGIN * rng:
            outside.append(f"{span} (limits [{float(lo[k]):.4g}, {float(hi[k]):.4g}])")
    if degree_like:
        _refuse(
            f"{label}: joint values look like degrees: {'; '.join(degree_like)} (rad), beyond "
            "±2π or far outside the robot's limits, while the same numbers read as degrees fit. "
            "Fix: convert them to radians (read_measurements(..., angles='deg') / kbmap "
            "calibrate --angles deg)",
            strict,
        )
    if mm_like:
        _refuse(
            f"{label}: prismatic joint values look like millimetres: {'; '.join(mm_like)} (m), "
            "far outside the robot's limits, while the same numbers read as millimetres fit. "
            "Fix: convert them to metres",
            strict,
        )
    if outside:
        return [
            _warn(
                f"{label}: joint values outside the robot's limits by more than "
                f"{LIMIT_MARGIN:.0%} of the range: {'; '.join(outside)}. The nominal limits do "
                "not describe this arm (a DH table's default ±π, another arm's URDF?): give the "
                "real limits (e.g. dh_urdf(lower=..., upper=...)), or check the column order "
                "and units"
            )
        ]
    return []


# ============================================================================== positions
def _positions(y: Tensor, form: str) -> Tensor:
    """``(m * n, 3)`` measured positions of ``(m, n, 3)`` points or ``(m, 4, 4)`` poses."""
    return y[:, :3, 3] if form == "pose" else y.reshape(-1, 3)


def check_positions(
    geometry: ChainGeometry,
    theta: Tensor,
    measured: Tensor,
    form: str,
    *,
    reach: float,
    registration: ChainFit | None = None,
    label: str = "measured",
    strict: bool = True,
) -> list[str]:
    """Refuse positions out of all proportion to the arm (millimetres); warn about a large
    registration residual.

    Args:
        geometry: the nominal chain.
        theta: ``(m, d)`` joint values (rad, m).
        measured: ``(m, n, 3)`` points or ``(m, 4, 4)`` poses, as given.
        form: ``"points"`` or ``"pose"``.
        reach: ``ℓ`` (m), the arm's reach (RMS distance of the nominal tool from the base).
        registration: the registration (nominal kinematics + frames) fitted to these rows, or
            ``None`` (spread check only).
        label: what ``measured`` is, in the messages.
        strict: refuse with a ``ValueError`` (else the refusal is a warning).

    Returns:
        The warnings issued.

    Raises:
        ValueError: (``strict``) "positions look like millimetres".
    """
    th = theta.detach().to(F64).cpu()
    y = measured.detach().to(F64).cpu()
    eye = torch.eye(4, dtype=F64)
    flange = _chain(
        geometry, geometry.origins, None, eye, torch.zeros(1, 3, dtype=F64), "points",
        _features(geometry, th),
    )[:, 0]  # fmt: skip
    s_nom = float((flange - flange.mean(0)).pow(2).sum(-1).mean().sqrt())
    r_max = float(flange.norm(dim=-1).max())
    bound = s_nom + r_max
    p = _positions(y, form)
    spread = float((p - p.mean(0)).pow(2).sum(-1).mean().sqrt())
    fix = (
        "Fix: convert them to metres (read_measurements(..., units='mm') / kbmap calibrate "
        "--units mm)"
    )
    if spread > SPREAD_FACTOR * bound:
        _refuse(
            f"{label}: positions look like millimetres: they spread over {spread:.4g} (RMS "
            f"distance from their centroid, read as metres), {spread / bound:.0f} times what "
            f"a point on this arm's end link can ({bound:.3g} m: the nominal flange's spread "
            f"{s_nom:.3g} m plus its largest distance {r_max:.3g} m from the base). {fix}",
            strict,
        )
        return []
    if registration is None:
        return []
    pred = chain_predict(geometry, registration, th)
    if form == "pose":
        err = (pred[:, :3, 3] - y[:, :3, 3]).pow(2).sum(-1)
    else:
        err = (pred - y).pow(2).sum(-1).mean(-1)
    res = float(err.median().sqrt())  # robust to the outliers screened later
    if res > reach:
        _refuse(
            f"{label}: positions look like millimetres (or another unit): the registration "
            f"(nominal kinematics + frames) leaves a median error of {res:.4g} m, more than "
            f"the arm's reach ℓ = {reach:.3g} m. {fix}; if they are metres, check the joint "
            "columns (order, units) and the robot",
            strict,
        )
        return []
    if res > RESIDUAL_WARN * reach:
        return [
            _warn(
                f"{label}: the registration (nominal kinematics + frames) leaves a median error "
                f"of {res * 1000:.1f} mm, {res / reach:.0%} of the arm's reach ℓ = {reach:.3g} m "
                f"(a correct data set: a few mm): check the joint column order and signs "
                "(--joint-columns), the units (--units, --angles) and the robot / end link"
            )
        ]
    return []


# ============================================================================== duplicates
def duplicate_groups(theta: Any, measured: Any, *, rtol: float = DUPLICATE_RTOL) -> Tensor:
    """Group ids of exact or near-duplicate rows (same joint values *and* measurement).

    Two rows are copies when every column (each joint, each measured number) agrees to
    ``rtol · max(1, max |column|)``; groups are the connected copies.

    Args:
        theta: ``(m, d)`` joint values.
        measured: ``(m, ...)`` the measurements (points, marker sets, poses: flattened).
        rtol: the relative tolerance.

    Returns:
        ``(m,)`` int64 group ids, ``0 .. G - 1`` numbered by first appearance: row ``i`` has
        id ``i`` when there are no copies (``G = m``), copies share their first row's group.

    Raises:
        ValueError: mismatched row counts.
    """
    th = torch.as_tensor(theta).detach().to(F64).cpu().reshape(len(theta), -1)
    y = torch.as_tensor(measured).detach().to(F64).cpu().reshape(len(measured), -1)
    if th.shape[0] != y.shape[0]:
        raise ValueError(f"theta has {th.shape[0]} rows but measured has {y.shape[0]}")
    m = th.shape[0]
    if m == 0:
        return torch.zeros(0, dtype=torch.long)
    z = torch.cat([th, y], 1).numpy()
    scale = rtol * np.maximum(1.0, np.abs(z).max(0))
    z = z / scale  # copies: every coordinate within 1
    key = int(np.argmax(z.max(0) - z.min(0)))  # sweep along the widest coordinate
    order = np.argsort(z[:, key], kind="stable")
    parent = np.arange(m)

    def root(i: int) -> int:
        while parent[i] != i:
            parent[i] = parent[parent[i]]
            i = int(parent[i])
        return i

    zs = z[order]
    for a in range(m):
        b = a + 1
        while b < m and zs[b, key] - zs[a, key] <= 1.0:
            if np.abs(zs[b] - zs[a]).max() <= 1.0:
                ra, rb = root(int(order[a])), root(int(order[b]))
                if ra != rb:
                    parent[max(ra, rb)] = min(ra, rb)
            b += 1
    roots = np.array([root(i) for i in range(m)])
    _, first = np.unique(roots, return_index=True)  # first row of each group
    ids = np.empty(m, dtype=np.int64)
    rank = {int(roots[f]): r for r, f in enumerate(np.sort(first))}
    for i in range(m):
        ids[i] = rank[int(roots[i])]
    return torch.from_numpy(ids)


def group_folds(groups: Tensor, folds: int, generator: torch.Generator) -> list[Tensor]:
    """Held-out rows of ``k = min(folds, G)`` cross-validation folds, a group never split.

    The groups (``(m,)`` ids ``0 .. G - 1``, :func:`duplicate_groups`) are dealt to the folds in
    the order of one ``randperm(G, generator)``: without copies (``groups = arange(m)``) these
    are the row folds ``randperm(m)[fold::k]``.

    Returns:
        ``k`` sorted int64 tensors of row indices.
    """
    n_grp = int(groups.max()) + 1 if groups.numel() else 0
    k = min(folds, n_grp)
    perm = torch.randperm(n_grp, generator=generator)
    fold_of = torch.empty(n_grp, dtype=torch.long)
    fold_of[perm] = torch.arange(n_grp) % k
    row_fold = fold_of[groups]
    return [(row_fold == f).nonzero()[:, 0] for f in range(k)]


def _report_duplicates(theta: Tensor, y: Tensor, label: str) -> list[str]:
    groups = duplicate_groups(theta, y)
    m = groups.numel()
    n_grp = int(groups.max()) + 1 if m else 0
    if n_grp == m:
        return []
    first = torch.full((n_grp,), -1, dtype=torch.long)
    copies = []
    for i, g in enumerate(groups.tolist()):
        if first[g] < 0:
            first[g] = i
        else:
            copies.append(f"{i} (= {int(first[g])})")
    shown = ", ".join(copies[:8]) + (f", ... ({len(copies)} in all)" if len(copies) > 8 else "")
    return [
        _warn(
            f"{label}: {m - n_grp} of {m} rows repeat an earlier row (data rows, from 0: "
            f"{shown}): exported twice or appended? Copies add no information; "
            "cross-validation keeps each group in one fold"
        )
    ]


# ============================================================================== everything
def check_measurements(
    geometry: ChainGeometry,
    theta: Tensor,
    measured: Tensor,
    form: str,
    *,
    reach: float,
    registration: ChainFit | None = None,
    lower: Tensor | None = None,
    upper: Tensor | None = None,
    joint_names: Sequence[str] | None = None,
    validation: tuple[Tensor, Tensor] | None = None,
    label: str = "training",
    strict: bool = True,
) -> list[str]:
    """The checks before fitting, in order: joint values, positions, duplicates.

    Args:
        geometry: the nominal chain; theta: ``(m, d)`` (rad, m); measured: ``(m, n, 3)``
            points or ``(m, 4, 4)`` poses (m); form: ``"points"`` or ``"pose"``.
        reach: ``ℓ`` (m); registration: the registration fitted to these rows (or ``None``).
        lower, upper: ``(d,)`` joint limits (or ``None``); joint_names: for the messages.
        validation: ``(theta_v, measured_v)`` checked the same way (no registration), and for
            rows that copy training rows.
        label: the data's name in the messages; strict: refuse (else warn).

    Returns:
        The warnings issued (:class:`PlausibilityWarning`).

    Raises:
        ValueError: (``strict``) joint values in degrees, positions in millimetres.
    """
    out = check_joint_values(
        theta,
        geometry.joint_types,
        lower,
        upper,
        joint_names=joint_names,
        label=f"{label} theta",
        strict=strict,
    )
    out += check_positions(
        geometry,
        theta,
        measured,
        form,
        reach=reach,
        registration=registration,
        label=f"{label} measured",
        strict=strict,
    )
    out += _report_duplicates(theta, measured, label)
    if validation is None:
        return out
    vt, vy = validation
    out += check_joint_values(
        vt,
        geometry.joint_types,
        lower,
        upper,
        joint_names=joint_names,
        label="validation theta",
        strict=strict,
    )
    out += check_positions(
        geometry, vt, vy, form, reach=reach, label="validation measured", strict=strict
    )
    out += _report_duplicates(vt, vy, "validation")
    both = duplicate_groups(torch.cat([theta, vt]), torch.cat([measured, vy]))
    m = theta.shape[0]
    shared = sorted(set(both[m:].tolist()) & set(both[:m].tolist()))
    if shared:
        rows = [i for i, g in enumerate(both[m:].tolist()) if g in set(shared)]
        out.append(
            _warn(
                f"validation: {len(rows)} rows copy training rows (validation data rows, from "
                f"0: {', '.join(map(str, rows[:8]))}{', ...' if len(rows) > 8 else ''}): the "
                "choice made on them is optimistic; validate on other measurements"
            )
        )
    return out


# ============================================================================== joint origins
def joint_origin_effects(geometry: ChainGeometry, fit: ChainFit, theta: Tensor) -> Tensor:
    """How far each joint's origin correction alone moves the tool (m; RMS over the rows).

    For joint ``k`` the nominal chain with only ``O_k`` replaced by the fitted ``O_k Δ_k``
    (no compliance, no prismatic scale), the fit's tool, against the nominal chain: the RMS
    over rows of the tool-point displacement (points: over the points too; poses: the
    position of the tool frame).

    Args:
        geometry: the nominal chain; fit: a fitted :class:`~.geometric.ChainFit`;
        theta: ``(m, d)`` joint values (rad, m).

    Returns:
        ``(d,)`` float64 metres.
    """
    th = theta.detach().to(F64).cpu()
    feats = _features(geometry, th)
    eye = torch.eye(4, dtype=F64)
    nominal = geometry.origins.to(F64)
    ref = _chain(geometry, nominal, None, eye, fit.tool, fit.form, feats)
    out = torch.zeros(geometry.n_joints, dtype=F64)
    for k in range(geometry.n_joints):
        o = nominal.clone()
        o[k] = fit.origins[k]
        p = _chain(geometry, o, None, eye, fit.tool, fit.form, feats)
        diff = (p - ref)[:, :, 3] if fit.form == "pose" else (p - ref)
        out[k] = diff.pow(2).sum(-1).mean().sqrt()
    return out


def check_joint_origins(
    geometry: ChainGeometry,
    fit: ChainFit | None,
    theta: Tensor,
    *,
    reach: float,
    joint_names: Sequence[str] | None = None,
) -> list[str]:
    """Warn when fitted joint-origin corrections are far beyond manufacturing tolerances.

    Args:
        geometry: the nominal chain; fit: a fitted geometric model (``twists="full"``; other
            fits and ``None`` are not checked); theta: ``(m, d)`` its rows (rad, m).
        reach: ``ℓ`` (m): a correction moving the tool by more than ``ORIGIN_FACTOR · ℓ`` is
            flagged.
        joint_names: for the message.

    Returns:
        The warning issued (one string), or ``[]``.
    """
    if fit is None or fit.twists != "full":
        return []
    eff = joint_origin_effects(geometry, fit, theta)
    tol = ORIGIN_FACTOR * reach
    bad = (eff > tol).nonzero()[:, 0].tolist()
    if not bad:
        return []
    names = _names(geometry.n_joints, joint_names)
    rot = torch.linalg.matrix_norm(fit.origins[:, :3, :3] - geometry.origins[:, :3, :3].to(F64))
    ang = 2 * torch.asin((rot / 8**0.5).clamp(max=1.0))  # ||R - I||_F = 2√2 sin(φ/2)
    shift = (fit.origins[:, :3, 3] - geometry.origins[:, :3, 3].to(F64)).norm(dim=-1)
    what = "; ".join(
        f"{names[k]}: moves the tool by {float(eff[k]) * 1000:.0f} mm (frame rotated "
        f"{math.degrees(float(ang[k])):.1f}°, origin shifted {float(shift[k]) * 1000:.0f} mm)"
        for k in bad
    )
    return [
        _warn(
            f"the fitted joint origins are far from the nominal robot's (more than "
            f"{ORIGIN_FACTOR:.0%} of the reach ℓ = {reach:.3g} m, i.e. {tol * 1000:.0f} mm, "
            f"beyond manufacturing tolerances): {what}. This is what a swapped or mis-signed "
            f"joint column produces (the joints named are the likely ones): check that the joint columns are in chain order "
            f"{', '.join(names)} with the robot's signs (--joint-columns / joint_columns=), and "
            "that the robot and end link are right"
        )
    ]
