r"""A calibration out of this library: a URDF of its chain, and a plain parameter table.

:func:`export_urdf` writes the calibrated chain (:class:`~.calibrated_chain.CalibratedChain`) as a URDF
that any URDF reader takes (pytorch-kinematics, pinocchio, MoveIt, Robotics Toolbox):

    measurement_frame --(fixed: Y)--> <robot root link> --(joint 1: O'_1, axis)--> <link 1>
      ... --(joint d: O'_d)--> <link d> [--(fixed: T_end)--> <end link>]
      --(fixed: X)--> measured            (one point, or a measured frame)
      --(fixed: p_i)--> marker_0, marker_1, ...   (a marker set: one link per marker)

The joint-origin twists and offsets are folded into the joint origins; the joints keep the
robot's names, types, axes and limits. Numbers are written with 17 significant digits
(``repr``), rotations as URDF ``rpy`` (``R = Rz(yaw) Ry(pitch) Rx(roll)``), extracted so that
they rebuild the matrix to round-off also at ``pitch = ±π/2``
(:func:`kbmap_torch.robots.rpy_from_matrix`).

What a URDF cannot hold is left out and its cost stated (:class:`ExportReport`, and the
file's leading comment): the gravity compliance and the bearing tilt, a TT residual, and a
prismatic scale error (URDF readers normalise the joint axis, so a joint that moves
``(1 + s) u`` cannot be written). The report gives the URDF's deviation from the full model
over the whole joint range, and, given measurements, both models' errors on them.

pytorch-kinematics' own ``build_serial_chain_from_urdf`` rounds every origin to float32 (~1e-8
m, ~1e-7 rad); :func:`~kbmap_torch.robots.load_urdf` builds the same pytorch-kinematics chain
with the file's numbers in float64 (and :attr:`ExportReport.round_trip_m` is measured that way).
"""

from __future__ import annotations

import json
import math
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from torch import Tensor

from ..robots import URDFJoint, rpy_from_matrix, write_urdf
from .calibrated_chain import CalibratedChain

__all__ = ["ExportReport", "export_urdf", "parameter_table", "urdf_text"]

F64 = torch.float64
ROOT_LINK = "measurement_frame"
MEASURED_LINK = "measured"
_SAMPLES = 256  # configurations over the joint range for the deviation and the round trip
_TABLE_FORMAT = "kbmap_torch.calibration.parameters/1"


@dataclass(frozen=True)
class ExportReport:
    """What :func:`export_urdf` wrote and what exporting costs.

    Attributes:
        path: the file written (``None`` for :func:`urdf_text`-only use).
        end_links: the measured links (``("measured",)`` or ``("marker_0", ...)``).
        dropped: what the URDF does not hold (``"compliance"``, ``"bearing tilt"``,
            ``"prismatic scale"``, ``"model beyond the chain (TT residual)"``); empty when the
            URDF is the whole model.
        round_trip_m: largest position difference (m) between the file read back with
            :func:`~kbmap_torch.robots.load_urdf` (a float64 pytorch-kinematics chain) and the
            URDF's chain computed here, over ``_SAMPLES`` configurations in the joint limits.
        deviation_max_mm, deviation_rms_mm: the URDF's position deviation from the full
            model (:meth:`Calibration.predict`) over the same configurations (0 when exact).
        validation: ``None``, or the errors on measurements given to :func:`export_urdf`:
            ``{"n", "urdf_rmse_mm", "full_rmse_mm", "urdf_rotation_mean_deg",
            "full_rotation_mean_deg"}`` (rotations NaN unless poses).
        candidates: the calibration's own held-out figures for reference: ``{name:
            selection RMSE (mm)}`` of the chosen candidate and of ``"geometric"`` (the best
            a URDF holds whole), where fitted.
    """

    path: Path | None
    end_links: tuple[str, ...]
    dropped: tuple[str, ...]
    round_trip_m: float
    deviation_max_mm: float
    deviation_rms_mm: float
    validation: dict[str, float] | None
    candidates: dict[str, float]

    @property
    def exact(self) -> bool:
        """The URDF is the whole model (nothing dropped)."""
        return not self.dropped

    def summary(self) -> str:
        """A few lines for the file's comment and the CLI."""
        lines = [f"measured links: {', '.join(self.end_links)}"]
        if self.exact:
            lines.append("the URDF holds the whole calibrated model")
        else:
            lines.append("not held by the URDF: " + ", ".join(self.dropped))
            lines.append(
                f"URDF vs full model over the joint range: {self.deviation_rms_mm:.4f} mm RMS, "
                f"{self.deviation_max_mm:.4f} mm max"
            )
        if self.validation is not None:
            v = self.validation
            rot = ""
            if not math.isnan(v["urdf_rotation_mean_deg"]):
                rot = (
                    f"; rotation mean {v['urdf_rotation_mean_deg']:.4f} deg (URDF) vs "
                    f"{v['full_rotation_mean_deg']:.4f} deg (full)"
                )
            lines.append(
                f"on {int(v['n'])} given measurements: position RMSE {v['urdf_rmse_mm']:.4f} mm "
                f"(URDF alone) vs {v['full_rmse_mm']:.4f} mm (full model){rot}"
            )
        for name, rmse in self.candidates.items():
            lines.append(f"calibration held-out position RMSE, {name!r}: {rmse:.4f} mm")
        lines.append(f"read-back check (kbmap_torch.robots.load_urdf): {self.round_trip_m:.2e} m")
        return "\n".join(lines)

    def to_dict(self) -> dict[str, Any]:
        """Plain data (JSON)."""
        return {
            "path": None if self.path is None else str(self.path),
            "end_links": list(self.end_links),
            "dropped": list(self.dropped),
            "exact": self.exact,
            "round_trip_m": self.round_trip_m,
            "deviation_max_mm": self.deviation_max_mm,
            "deviation_rms_mm": self.deviation_rms_mm,
            "validation": None if self.validation is None else dict(self.validation),
            "candidates": dict(self.candidates),
        }


# ============================================================================== rotations
def matrix_from_rpy(roll: float, pitch: float, yaw: float) -> Tensor:
    """``Rz(yaw) Ry(pitch) Rx(roll)`` (``(3, 3)`` float64), the URDF convention."""
    return _rot_z(yaw) @ _rot_y(pitch) @ _rot_x(roll)


def _rot_x(a: float) -> Tensor:
    c, s = math.cos(a), math.sin(a)
    return torch.tensor([[1.0, 0, 0], [0, c, -s], [0, s, c]], dtype=F64)


def _rot_y(a: float) -> Tensor:
    c, s = math.cos(a), math.sin(a)
    return torch.tensor([[c, 0, s], [0, 1.0, 0], [-s, 0, c]], dtype=F64)


def _rot_z(a: float) -> Tensor:
    c, s = math.cos(a), math.sin(a)
    return torch.tensor([[c, -s, 0], [s, c, 0], [0, 0, 1.0]], dtype=F64)


def _origin(t: Tensor) -> dict[str, list[float]]:
    return {"xyz": [float(v) for v in t[:3, 3]], "rpy": list(rpy_from_matrix(t[:3, :3]))}


# ============================================================================== the URDF
def _end_links(chain: CalibratedChain, form: str) -> tuple[str, ...]:
    if form == "points" and chain.n_points > 1:
        return tuple(f"marker_{i}" for i in range(chain.n_points))
    return (MEASURED_LINK,)


def _form(chain: CalibratedChain, n_points: int) -> str:
    """``"point"``, ``"points"`` or ``"pose"`` (a one-point chain is a point)."""
    if chain.form == "pose":
        return "pose"
    return "points" if max(n_points, chain.n_points) > 1 else "point"


def urdf_text(chain: CalibratedChain, comment: str = "", *, name: str | None = None) -> str:
    """The URDF (XML text, :func:`kbmap_torch.robots.write_urdf`) of ``chain``'s rigid part
    without prismatic scales (see the module docstring); ``comment`` goes into the leading XML
    comment.

    Raises:
        ValueError: a robot link is called ``measurement_frame``, ``measured`` or
            ``marker_<i>``.
    """
    ends = _end_links(chain, _form(chain, chain.n_points))
    reserved = {ROOT_LINK, *ends}
    clash = sorted(reserved & {chain.root_link, *chain.link_names, chain.end_link})
    if clash:
        raise ValueError(f"the robot has links named {clash}, which the export reserves")
    g = chain.geometry
    joints = [_fixed(f"{ROOT_LINK}_joint", ROOT_LINK, chain.root_link, chain.base)]
    parent = chain.root_link
    for k in range(chain.n_joints):
        joints.append(_movable(chain, k, parent, chain.link_names[k]))
        parent = chain.link_names[k]
    end_is_last = chain.end_link == parent
    if not end_is_last:
        joints.append(_fixed(f"{chain.end_link}_joint", parent, chain.end_link, g.end))
        parent = chain.end_link
    end_t = torch.eye(4, dtype=F64) if not end_is_last else g.end
    if chain.form == "pose":
        joints.append(_fixed(f"{MEASURED_LINK}_joint", parent, MEASURED_LINK, end_t @ chain.tool))
    else:
        for i, link in enumerate(ends):
            t = torch.eye(4, dtype=F64)
            t[:3, 3] = chain.tool[i]
            joints.append(_fixed(f"{link}_joint", parent, link, end_t @ t))
    head = "kbmap_torch calibration export: the calibrated chain, measurement frame and tool"
    text = "\n".join([head] + [ln for ln in comment.splitlines() if ln.strip()])
    return write_urdf(name or chain.robot_name, joints, comment=text.replace("--", "- -"))


def _fixed(name: str, parent: str, child: str, t: Tensor) -> URDFJoint:
    return URDFJoint(name, "fixed", parent, child, t[:3, :3].tolist(), t[:3, 3].tolist())


def _movable(chain: CalibratedChain, k: int, parent: str, child: str) -> URDFJoint:
    kind = chain.joint_kinds[k]
    o = chain.origins[k]
    return URDFJoint(
        chain.joint_names[k], kind, parent, child, o[:3, :3].tolist(), o[:3, 3].tolist(),
        axis=chain.geometry.axes[k].tolist(),
        lower=None if kind == "continuous" else chain.lower[k],
        upper=None if kind == "continuous" else chain.upper[k],
        effort=chain.effort[k], velocity=chain.velocity[k],
    )  # fmt: skip


# ============================================================================== checks
def _joint_samples(chain: CalibratedChain, n: int = _SAMPLES) -> Tensor:
    lo = torch.tensor(chain.lower, dtype=F64)
    hi = torch.tensor(chain.upper, dtype=F64)
    u = torch.rand(n, chain.n_joints, generator=torch.Generator().manual_seed(0), dtype=F64)
    return lo + (hi - lo) * u


def _urdf_points(chain: CalibratedChain, theta: Tensor) -> Tensor:
    """What the URDF holds, ``(m, n, 3)`` points or ``(m, 4, 4)`` poses."""
    return chain.without_compliance().predict(theta, scale=False)


def _read_back(text: str, chain: CalibratedChain, theta: Tensor) -> float:
    """Largest position difference (m) between the file read by ``load_urdf`` and here."""
    from ..robots import load_urdf

    ours = _urdf_points(chain, theta)
    worst = 0.0
    for i, link in enumerate(_end_links(chain, _form(chain, chain.n_points))):
        with warnings.catch_warnings():  # the robot's own limits, warned about when it loaded
            warnings.simplefilter("ignore")
            robot = load_urdf(text, link, ROOT_LINK, dtype=F64)
        got = robot.fk(theta)[:, :3, 3]
        want = ours[:, :3, 3] if chain.form == "pose" else ours[:, i]
        worst = max(worst, float((got - want).norm(dim=-1).max()))
    return worst


def _positions(pred: Tensor, form: str) -> Tensor:
    """``(m, n, 3)`` positions of a prediction (a pose's origin as one point)."""
    if form == "pose":
        return pred[..., :3, 3][:, None]
    return pred if pred.dim() == 3 else pred[:, None]


def _dropped(cal: Any, chain: CalibratedChain, theta: Tensor) -> tuple[list[str], Tensor]:
    """What the URDF leaves out, and its position deviation from the full model ``(m, n)``."""
    form = cal.form
    full = _positions(cal.predict(theta).to(F64).cpu(), form)
    urdf = _positions(_urdf_points(chain, theta), form)
    whole = _positions(chain.predict(theta), form)
    dev = (urdf - full).norm(dim=-1)
    out: list[str] = []
    if chain.compliance is not None:
        out.append("compliance")
    if chain.tilt is not None:
        out.append("bearing tilt")
    if bool((chain.prismatic_scale != 0).any()):
        out.append("prismatic scale")
    scale = float(full.abs().max()) + 1.0
    if float((whole - full).abs().max()) > 1e-9 * scale:
        out.append("model beyond the chain (TT residual)")
    return out, dev


def _validation(cal: Any, chain: CalibratedChain, data: tuple[Any, Any]) -> dict[str, float]:
    from .inputs import _prepare

    th, y, _ = _prepare(data[0], data[1], cal.n_joints, "validation", cal.form)
    pose = cal.form == "pose"
    full = cal.predict(th).to(F64).cpu()
    urdf = _urdf_points(chain, th)
    out: dict[str, float] = {"n": float(th.shape[0])}
    for key, pred in (("urdf", urdf), ("full", full)):
        p = _positions(pred, cal.form)
        t = _positions(y, "pose") if pose else y
        out[f"{key}_rmse_mm"] = float((p - t).pow(2).sum(-1).mean().sqrt()) * 1e3
        rot = math.nan
        if pose:
            from .. import so3

            rot = float(
                torch.rad2deg(so3.angle_between(so3.project(pred[:, :3, :3]), y[:, :3, :3])).mean()
            )
        out[f"{key}_rotation_mean_deg"] = rot
    return out


def _chain_of(cal: Any) -> CalibratedChain:
    chain = getattr(cal, "chain", None)
    if not isinstance(chain, CalibratedChain):
        raise ValueError(
            "this calibration has no chain record (a file written before the export existed): "
            "calibrate again to export it"
        )
    return chain


def export_urdf(
    cal: Any, path: str | Path, *, validation: tuple[Any, Any] | None = None
) -> ExportReport:
    """Write ``cal``'s calibrated chain as a URDF to ``path`` (see the module docstring).

    Args:
        cal: a :class:`~kbmap_torch.calibration.Calibration`.
        path: the file to write.
        validation: ``(theta (m, d), measured)`` in the calibration's form, to state the
            URDF's and the full model's errors on them.

    Returns:
        The :class:`ExportReport` (also in the file's leading comment).

    Raises:
        ValueError: no chain record, reserved link names, or bad validation data.
    """
    chain = _chain_of(cal)
    theta = _joint_samples(chain)
    dropped, dev = _dropped(cal, chain, theta)
    val = None if validation is None else _validation(cal, chain, validation)
    held: dict[str, float] = {}
    for c in getattr(cal, "candidates", ()):
        if c.name in (cal.method, "geometric") and not c.skipped:
            held[c.name] = float(
                c.region_rmse_mm if not math.isnan(c.region_rmse_mm) else c.position_rmse_mm
            )
    draft = ExportReport(
        Path(path),
        _end_links(chain, _form(chain, cal.n_points)),
        tuple(dropped),
        math.nan,
        float(dev.max()) * 1e3,
        float(dev.pow(2).mean().sqrt()) * 1e3,
        val,
        held,
    )
    text = urdf_text(chain, f"method: {cal.method}\n{draft.summary()}")
    rt = _read_back(text, chain, theta)
    report = ExportReport(**{**draft.__dict__, "round_trip_m": rt})
    text = urdf_text(chain, f"method: {cal.method}\n{report.summary()}")
    Path(path).write_text(text, encoding="utf-8")
    return report


# ============================================================================== the table
def parameter_table(cal: Any) -> dict[str, Any]:
    """The calibrated parameters as plain, JSON-serialisable data with names and units.

    Returns:
        ``{"format", "robot", "method", "form", "units", "measurement_frame", "joints" (one
        entry per movable joint: name, type, links, axis, calibrated and nominal origin, the
        change ``nominal⁻¹ · calibrated`` as xyz / rpy, limits, prismatic scale, compliance,
        tilt), "end_link", "tool"}``. Origins are ``{"xyz": [m], "rpy": [rad]}`` (URDF).
    """
    chain = _chain_of(cal)
    g = chain.geometry
    joints = []
    j_pri = 0
    for k in range(chain.n_joints):
        nominal, calibrated = g.origins[k].to(F64), chain.origins[k]
        change = torch.linalg.inv(nominal) @ calibrated
        entry: dict[str, Any] = {
            "name": chain.joint_names[k],
            "type": chain.joint_kinds[k],
            "child_link": chain.link_names[k],
            "axis": [float(v) for v in g.axes[k]],
            "origin": _origin(calibrated),
            "nominal_origin": _origin(nominal),
            "change": _origin(change),
            "limits": [chain.lower[k], chain.upper[k]],
            "prismatic_scale": None,
            "compliance": None if chain.compliance is None else float(chain.compliance[k]),
            "tilt": None if chain.tilt is None else float(chain.tilt[k]),
        }
        if g.joint_types[k] == "prismatic":
            entry["prismatic_scale"] = float(chain.prismatic_scale[j_pri])
            j_pri += 1
        joints.append(entry)
    tool: dict[str, Any]
    if chain.form == "pose":
        tool = {"frame": _origin(chain.tool)}
    else:
        tool = {"points": [[float(v) for v in p] for p in chain.tool]}
    table = {
        "format": _TABLE_FORMAT,
        "robot": chain.robot_name,
        "method": cal.method,
        "form": cal.form,
        "units": {
            "xyz": "m",
            "rpy": "rad (URDF: R = Rz(yaw) Ry(pitch) Rx(roll))",
            "limits": "rad (revolute, continuous) or m (prismatic)",
            "prismatic_scale": "1 (the joint moves (1 + s) u)",
            "compliance": "rad per m of gravity lever (theta' = theta + c tau(theta))",
            "tilt": "rad per m of gravity moment (the bearing tilts by exp(e M(theta)))",
            "tool": "m, in the end link's frame",
        },
        "measurement_frame": {**_origin(chain.base), "estimated": chain.fit_base},
        "root_link": chain.root_link,
        "joints": joints,
        "end_link": {"name": chain.end_link, "origin": _origin(g.end.to(F64))},
        "tool": tool,
        "lever_point": None if chain.lever_point is None else [float(v) for v in chain.lever_point],
    }
    json.dumps(table)  # plain data only (raises otherwise)
    return table
