r"""Calibration on real measurements: TIAGo torso + arm, Qualisys motion capture (Nov 2021).

Data: :mod:`kbmap_torch.datasets.tiago_mocap` (Thanh Nguyen / CNRS / Toward, figaroh-examples,
Apache-2.0). Protocol (the data's own, v1, frozen; upstream
``docs/development/tiago-mocap-heldout-protocol.md``):

1. fit on the training session only (37 postures);
2. choose every hyper-parameter (ridge, targets, ...) on the validation session only;
3. report once on the two confirmation sessions;

metric: norm RMSE of the BL point (``x1, y1, z1``) in mm over all postures, and on the "new"
postures (not repeated from training, inside the training range ± 0.05) separately.

Prior: TIAGo's nominal URDF from ``example-robot-data`` (``tiago_no_hand.urdf``, chain
``base_footprint -> arm_7_link``: torso prismatic + 7 revolute). The mocap frame and the
marker point are unknown.

Everything is the generic :func:`kbmap_torch.calibration.calibrate` (this module holds only the
protocol: which session plays which role, and the BL metric by posture group):
``calibrate(robot, training, validation=validation session)`` fits every candidate
(registration, joint offsets, full geometric, geometric + gravity compliance, the same +
bearing tilt, TT with a ridge toward the nominal cores, TT residual on the better geometric
model) on training, chooses
each λ and the model on validation, and the confirmation sessions are read once at the end.

The upstream figures (registration only 4.87/4.58/4.22 mm, joint offsets 4.23/4.09/3.83, full
geometric calibration 3.07/2.83/2.44 on validation/confirmation/confirmation) are quoted from
``SOURCE.md`` (upstream's protocol document, section 4), not computed here.
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import torch
from torch import Tensor

from kbmap_torch.calibration import Calibration, calibrate
from kbmap_torch.datasets.tiago_mocap import (
    TiagoMocapSession,
    load_tiago_mocap,
    load_tiago_robot,
    tiago_mocap_sessions,
)

__all__ = [
    "UPSTREAM_BASELINES",
    "TiagoProtocolResult",
    "format_tiago_table",
    "run_tiago_protocol",
]

F64 = torch.float64

UPSTREAM_BASELINES: dict[str, dict[str, Any]] = {
    "registration only (9)": {
        "train": 3.37,
        "validation": 4.87,
        "confirmation": (4.58, 4.22),
        "new": (5.12, 4.85, 4.73),
    },
    "joint_offset (14)": {
        "train": 2.88,
        "validation": 4.23,
        "confirmation": (4.09, 3.83),
        "new": (4.47, 4.29, 4.13),
    },
    "full_params (31)": {
        "train": 1.64,
        "validation": 3.07,
        "confirmation": (2.83, 2.44),
        "new": (2.84, 2.75, 2.64),
    },
}
"""Upstream's published norm RMSE of BL (mm), fitted on training only (SOURCE.md; upstream
protocol doc section 4, macOS figures). Quoted, not computed here."""


# ------------------------------------------------------------------------------ evaluation
def _errors_mm(cal: Calibration, model: Any, s: TiagoMocapSession) -> Tensor:
    """Per-posture BL error (mm) of one of the calibration's models on a session."""
    with torch.no_grad():
        out = model(s.theta.to(F64)).to(F64)
    pred = out[:, :3]  # BL is the first point of a marker-set model
    return (pred - s.bl).norm(dim=1) * 1000.0


def _rmse(e: Tensor, mask: Tensor | None = None) -> float:
    if mask is not None:
        e = e[mask]
    return float(e.pow(2).mean().sqrt()) if e.numel() else float("nan")


def _groups(cal: Calibration, model: Any, s: TiagoMocapSession) -> dict[str, float]:
    e = _errors_mm(cal, model, s)
    return {
        "all": _rmse(e),
        "repeated": _rmse(e, s.repeated),
        "new": _rmse(e, s.new),
        "out_of_range": _rmse(e, s.out_of_range),
        "max": float(e.max()),
    }


@dataclass
class TiagoProtocolResult:
    """Everything :func:`run_tiago_protocol` measured (mm; see :meth:`to_json`).

    Attributes:
        rows: ``{candidate name: {"train", "validation", "confirmation": [2], "new": [3],
            "groups": {...}, "n_parameters", "hyper": {...}}}``, one per fitted candidate of
            :func:`~kbmap_torch.calibration.calibrate`, and ``"chosen (ours)"``.
        chosen: the chosen candidate (by validation score inside ``calibrate``).
        calibration: the :class:`~kbmap_torch.calibration.Calibration` itself.
        sessions: ``{role label: session id}``; counts: postures per group per session.
        time_s: wall-clock seconds.
    """

    rows: dict[str, dict[str, Any]]
    chosen: dict[str, Any]
    calibration: Calibration
    sessions: dict[str, str]
    counts: dict[str, dict[str, int]]
    time_s: float
    notes: list[str] = field(default_factory=list)

    def to_json(self) -> dict[str, Any]:
        """JSON-ready dict; top-level keys ``validation_rmse_mm``, ``confirmation_rmse_mm``
        (two), ``new_postures_confirmation_rmse_mm`` (two) and ``chosen`` are the chosen
        model's."""
        ch = self.rows["chosen (ours)"]
        return {
            "validation_rmse_mm": ch["validation"],
            "confirmation_rmse_mm": list(ch["confirmation"]),
            "new_postures_confirmation_rmse_mm": list(ch["new"][1:]),
            "chosen": self.chosen,
            "models": {
                k: {kk: vv for kk, vv in v.items() if kk != "groups"} | {"groups": v["groups"]}
                for k, v in self.rows.items()
            },
            "candidates": [c.to_dict() for c in self.calibration.candidates],
            "upstream_baselines_quoted": {
                k: {**v, "confirmation": list(v["confirmation"]), "new": list(v["new"])}
                for k, v in UPSTREAM_BASELINES.items()
            },
            "upstream_source": "SOURCE.md (upstream docs/development/tiago-mocap-heldout-protocol.md, sec. 4)",
            "sessions": self.sessions,
            "posture_counts": self.counts,
            "time_s": self.time_s,
            "notes": self.notes,
        }


def run_tiago_protocol(
    *,
    measure: str = "bl",
    methods: str | Sequence[str] = "auto",
    train_subset: int | None = None,
    evaluate_on: str = "confirmation",
) -> TiagoProtocolResult:
    """Run the frozen protocol through the generic :func:`~kbmap_torch.calibration.calibrate`.

    ``calibrate(robot, training theta, training measurements, validation=(validation
    session))``: every candidate is fitted on training, every hyper-parameter and the model
    are chosen on validation inside ``calibrate`` (nothing TIAGo-specific); the confirmation
    sessions are then read once, for every candidate's model.

    Args:
        measure: ``"bl"`` (the BL point, ``(m, 3)``) or ``"points"`` (the four markers of the
            rigid body, ``(m, 4, 3)``; BL, the first, is still the metric).
        methods: passed to ``calibrate``.
        train_subset: use only the first ``n`` training postures (quick tests; then not the
            protocol, and ``notes`` says so).
        evaluate_on: ``"confirmation"`` (the protocol's final step) or ``"validation"``
            (development: the confirmation sessions are not even loaded; their figures are NaN).
    """
    t0 = time.perf_counter()
    if measure not in ("bl", "points"):
        raise ValueError(f"measure must be 'bl' or 'points', got {measure!r}")
    if evaluate_on not in ("confirmation", "validation"):
        raise ValueError(f"evaluate_on must be 'confirmation' or 'validation', got {evaluate_on!r}")
    robot = load_tiago_robot()
    train = load_tiago_mocap("training")
    notes: list[str] = []
    if train_subset is not None:
        keep = slice(0, int(train_subset))
        train = dataclasses.replace(
            train,
            **{
                k: getattr(train, k)[keep]
                for k in ("theta", "bl", "points", "repeated", "new", "out_of_range")
                + ("marker_std_mm", "t_start", "t_end")
            },
        )
        notes.append(f"train_subset={train_subset}: not the protocol (quick test)")
    val = load_tiago_mocap("validation")
    conf = (
        [load_tiago_mocap(i) for i in tiago_mocap_sessions("confirmation")]
        if evaluate_on == "confirmation"
        else []
    )
    if not conf:
        notes.append("evaluate_on='validation': confirmation sessions not loaded (NaN)")
    sessions = {"training": train.session_id, "validation": val.session_id}
    sessions.update({f"confirmation {k + 1}": c.session_id for k, c in enumerate(conf)})
    counts = {
        s.session_id: {
            "n": len(s),
            "repeated": int(s.repeated.sum()),
            "new": int(s.new.sum()),
            "out_of_range": int(s.out_of_range.sum()),
        }
        for s in [train, val] + conf
    }

    def data(s: TiagoMocapSession) -> Tensor:
        return s.bl if measure == "bl" else s.points

    cal = calibrate(
        robot, train.theta, data(train), validation=(val.theta, data(val)), methods=methods
    )

    def report(model: Any, n_params: int, hyper: dict[str, Any]) -> dict[str, Any]:
        g_tr, g_val = _groups(cal, model, train), _groups(cal, model, val)
        g_conf = [_groups(cal, model, c) for c in conf]
        return {
            "train": g_tr["all"],
            "validation": g_val["all"],
            "confirmation": [g["all"] for g in g_conf] if g_conf else [math.nan, math.nan],
            "new": [g_val["new"]] + ([g["new"] for g in g_conf] if g_conf else [math.nan] * 2),
            "groups": {"validation": g_val, "confirmation": g_conf},
            "n_parameters": n_params,
            "hyper": hyper,
        }

    rows: dict[str, dict[str, Any]] = {}
    for c in cal.candidates:
        if c.name in cal.models:
            rows[c.name] = report(cal.models[c.name], c.n_parameters, dict(c.hyper))
    ch = next(c for c in cal.candidates if c.name == cal.method)
    chosen = {"model": cal.method, **ch.hyper, "measure": measure, "selected_on": "validation"}
    rows["chosen (ours)"] = report(cal.model, ch.n_parameters, chosen)
    if cal.rejected:
        notes.append(f"rejected training rows (outliers): {list(cal.rejected)}")
    return TiagoProtocolResult(
        rows=rows,
        chosen=chosen,
        calibration=cal,
        sessions=sessions,
        counts=counts,
        time_s=time.perf_counter() - t0,
        notes=notes,
    )


def format_tiago_table(result: TiagoProtocolResult) -> str:
    """The comparison table (mm): upstream's quoted baselines beside this project's models."""
    head = (
        f"{'model':46s} {'train':>6s} {'val':>6s} {'conf1':>6s} {'conf2':>6s}   "
        f"{'new val':>7s} {'new c1':>6s} {'new c2':>6s}"
    )
    lines = [
        "TIAGo mocap, BL point, norm RMSE in mm (fit on training; hyper-parameters chosen on validation)",
        f"sessions: {result.sessions}",
        head,
        "-" * len(head),
    ]
    for name, b in UPSTREAM_BASELINES.items():
        lines.append(
            f"{'upstream ' + name + ' [quoted]':46s} {b['train']:6.2f} {b['validation']:6.2f} "
            f"{b['confirmation'][0]:6.2f} {b['confirmation'][1]:6.2f}   "
            f"{b['new'][0]:7.2f} {b['new'][1]:6.2f} {b['new'][2]:6.2f}"
        )
    for name, r in result.rows.items():
        lines.append(
            f"{name:46s} {r['train']:6.2f} {r['validation']:6.2f} {r['confirmation'][0]:6.2f} "
            f"{r['confirmation'][1]:6.2f}   {r['new'][0]:7.2f} {r['new'][1]:6.2f} {r['new'][2]:6.2f}"
        )
    lines.append(
        "chosen on validation (inside calibrate()): "
        + ", ".join(
            f"{k}={v:.3g}" if isinstance(v, float) else f"{k}={v}"
            for k, v in result.chosen.items()
            if k != "selected_on"
        )
    )
    lines.append(
        "upstream figures: quoted from SOURCE.md (upstream tiago-mocap-heldout-protocol.md sec. 4), "
        "not computed here"
    )
    lines.extend(result.notes)
    return "\n".join(lines)
