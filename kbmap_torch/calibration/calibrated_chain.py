r"""The chain part of a calibration as plain data: what a URDF can hold, and what moves online.

A :class:`CalibratedChain` is the calibrated rigid chain seen from the measurement frame

    M(θ) = Y · O'_1 M_1(θ) ⋯ O'_d M_d(θ) · T_end · X,

with ``O'_k = O_k Δ_k`` the calibrated joint origins (twists and offsets folded in), ``M_k`` the
joint motion (a rotation about the stored axis, or ``(1 + s_k) u`` along it) times, when the
calibration has them, the gravity compliance (``θ' = θ + c ⊙ τ(θ)``) and the bearing tilt
(:mod:`~kbmap_torch.calibration.compliance`), ``Y`` the measurement frame and ``X`` the tool
(points ``(n, 3)`` in the end frame, or a ``(4, 4)`` frame). It also keeps the robot's names
and limits, so :mod:`~kbmap_torch.calibration.export` can write a URDF whose joints are the
robot's, and :mod:`~kbmap_torch.calibration.update` can move the parameters online.

Local parameters ``δ`` (:meth:`CalibratedChain.moved`, :meth:`CalibratedChain.row_jacobian`),
in this order: per joint ``[ω, v]`` (``O'_k <- O'_k [[exp ω, v], [0, 1]]``), the prismatic
scales (``s <- s + δs``), the measurement frame when it was estimated (``Y <- [[exp β_ω,
β_v], [0, 1]] Y``), the tool (points ``p_i <- p_i + δp_i``; a frame ``X <- X [[exp τ_ω,
τ_v], [0, 1]]``). Compliances and tilts are kept as calibrated.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from typing import Any

import torch
from torch import Tensor

from .. import so3
from ..tensor_train import ChainGeometry
from .chain import ChainFit, _tilt_matrices
from .compliance import GravityLever
from .frames import make_rigid

__all__ = ["CalibratedChain"]

F64 = torch.float64
_COMP = ("rot x", "rot y", "rot z", "x", "y", "z")


@dataclass(frozen=True)
class CalibratedChain:
    """The calibrated chain (float64, CPU) with the robot's names and limits.

    Attributes:
        geometry: the nominal :class:`~kbmap_torch.tensor_train.ChainGeometry` (types, axes,
            end transform ``T_end``, prismatic limits; its ``origins`` are the nominal ones).
        origins: ``(d, 4, 4)`` calibrated joint origins ``O'_k``.
        prismatic_scale: ``(d_p,)`` relative scale errors ``s`` of the prismatic joints.
        base: ``(4, 4)`` ``Y``, measurement frame <- robot base.
        tool: ``(n, 3)`` points or ``(4, 4)`` tool frame in the end-link frame.
        form: ``"points"`` or ``"pose"``.
        fit_base: whether ``Y`` was estimated (else the measurements are in the base frame).
        compliance, tilt: ``(d,)`` or ``None`` (see :mod:`~kbmap_torch.calibration.compliance`).
        lever_point: ``(3,)`` the gravity load point in the end frame, or ``None``.
        robot_name: the robot's name.
        joint_names: the movable joints' names.
        joint_kinds: their URDF types (``"revolute"``, ``"continuous"``, ``"prismatic"``).
        link_names: the child link of each movable joint.
        root_link, end_link: the chain's first and last links.
        lower, upper, velocity, effort: the robot's limits, per movable joint.
    """

    geometry: ChainGeometry
    origins: Tensor
    prismatic_scale: Tensor
    base: Tensor
    tool: Tensor
    form: str
    fit_base: bool
    compliance: Tensor | None
    tilt: Tensor | None
    lever_point: Tensor | None
    robot_name: str
    joint_names: tuple[str, ...]
    joint_kinds: tuple[str, ...]
    link_names: tuple[str, ...]
    root_link: str
    end_link: str
    lower: tuple[float, ...]
    upper: tuple[float, ...]
    velocity: tuple[float, ...]
    effort: tuple[float, ...]
    #: The lever of :attr:`lever`, built once and handed to :meth:`moved` chains (it depends on
    #: the nominal geometry and the load point only, which a move leaves alone).
    _lever: GravityLever | None = field(default=None, compare=False, repr=False)

    # ------------------------------------------------------------------ construction
    @classmethod
    def from_fit(
        cls, geometry: ChainGeometry, fit: ChainFit, robot: Any, *, fit_base: bool = True
    ) -> CalibratedChain:
        """The chain of a :class:`~kbmap_torch.calibration.ChainFit` of ``robot`` (a
        :class:`~kbmap_torch.robots.Robot` or a pytorch-kinematics ``SerialChain``)."""
        names = _robot_names(robot, geometry.n_joints)
        return cls(
            geometry=geometry,
            origins=fit.origins.detach().to(F64).cpu().clone(),
            prismatic_scale=fit.prismatic_scale.detach().to(F64).cpu().clone(),
            base=fit.base.detach().to(F64).cpu().clone(),
            tool=fit.tool.detach().to(F64).cpu().clone(),
            form=fit.form,
            fit_base=bool(fit_base),
            compliance=None if fit.compliance is None else fit.compliance.detach().to(F64).cpu(),
            tilt=None if fit.tilt is None else fit.tilt.detach().to(F64).cpu(),
            lever_point=None if fit.lever is None else fit.lever.point.detach().to(F64).cpu(),
            **names,
        )

    @property
    def n_joints(self) -> int:
        """``d``, the movable joints."""
        return self.geometry.n_joints

    @property
    def n_points(self) -> int:
        """Measured points (0 for a pose)."""
        return 0 if self.form == "pose" else int(self.tool.shape[0])

    @property
    def rigid(self) -> bool:
        """No compliance and no tilt (a URDF holds the whole chain, up to prismatic scales)."""
        return self.compliance is None and self.tilt is None

    def lever(self) -> GravityLever | None:
        """The :class:`~kbmap_torch.calibration.GravityLever` of the compliance and tilt, or
        ``None``."""
        if self.lever_point is None:
            return None
        if self._lever is None:
            object.__setattr__(self, "_lever", GravityLever(self.geometry, self.lever_point))
        return self._lever

    def to_fit(self) -> ChainFit:
        """A :class:`~kbmap_torch.calibration.ChainFit` of this chain (for
        :func:`~kbmap_torch.calibration.chain_model`)."""
        d = self.n_joints
        return ChainFit(
            form=self.form,
            twists="full",
            origins=self.origins,
            joint_twists=torch.zeros(d, 6, dtype=F64),
            prismatic_scale=self.prismatic_scale,
            compliance=self.compliance,
            lever=self.lever() if (self.compliance is not None or self.tilt is not None) else None,
            base=self.base,
            tool=self.tool,
            ridge=0.0,
            n_parameters=0,
            objective=math.nan,
            x=torch.zeros(0, dtype=F64),
            tilt=self.tilt,
        )

    def without_compliance(self) -> CalibratedChain:
        """The rigid part (compliance and tilt dropped)."""
        return replace(self, compliance=None, tilt=None, lever_point=None)

    # ------------------------------------------------------------------ evaluation
    def motions(self, theta: Tensor, *, scale: bool = True) -> Tensor:
        """``theta (m, d) -> (m, d, 4, 4)``: ``M_k(θ)``, the joint motion (compliance
        deflection included) times the bearing tilt. ``scale=False`` drops the prismatic
        scales (what a URDF can hold)."""
        g = self.geometry
        th = theta.to(F64)
        lever = self.lever()
        if self.compliance is not None and lever is not None:
            th = th + lever(th) * self.compliance
        m, d = th.shape
        out = torch.zeros(m, d, 4, 4, dtype=F64)
        out[:, :, 3, 3] = 1.0
        j = 0
        for k, kind in enumerate(g.joint_types):
            a = g.axes[k].to(F64)
            if kind == "prismatic":
                s = 1.0 + self.prismatic_scale[j] if scale else torch.ones((), dtype=F64)
                j += 1
                out[:, k, :3, :3] = torch.eye(3, dtype=F64)
                out[:, k, :3, 3] = (s * th[:, k])[:, None] * a
            else:
                aat = torch.outer(a, a)
                c, sn = th[:, k].cos()[:, None, None], th[:, k].sin()[:, None, None]
                out[:, k, :3, :3] = aat + c * (torch.eye(3, dtype=F64) - aat) + sn * so3.skew(a)
        if self.tilt is not None and lever is not None:
            tl = _tilt_matrices(lever.tilt_moments(theta.to(F64)) * self.tilt[:, None])
            assert tl is not None
            out = out @ tl  # the tilt as CompliantChain applies it (one exp, accurate near 0)
        return out

    def right(self) -> Tensor:
        """``T_end · X``: ``(4, n)`` homogeneous points or the ``(4, 4)`` tool frame."""
        if self.form == "points":
            hom = torch.cat([self.tool.T, torch.ones(1, self.tool.shape[0], dtype=F64)], 0)
            return self.geometry.end @ hom
        return self.geometry.end @ self.tool

    def predict(self, theta: Tensor, *, scale: bool = True) -> Tensor:
        """``theta (m, d)`` -> ``(m, n, 3)`` points or ``(m, 4, 4)`` poses (measurement frame)."""
        mot = self.motions(theta, scale=scale)
        w = self.right().expand(mot.shape[0], 4, -1)
        for k in range(self.n_joints - 1, -1, -1):
            w = self.origins[k] @ (mot[:, k] @ w)
        out = self.base @ w
        return out[:, :3].transpose(1, 2) if self.form == "points" else out

    # ------------------------------------------------------------------ local parameters
    @property
    def n_local(self) -> int:
        """Length of the local parameter vector ``δ`` (see the module docstring)."""
        n_t = 6 if self.form == "pose" else 3 * self.n_points
        return 6 * self.n_joints + int(self.prismatic_scale.numel()) + 6 * self.fit_base + n_t

    def local_names(self) -> list[str]:
        """A name per entry of ``δ`` (joints by their robot names)."""
        names = [f"{j} origin {c}" for j in self.joint_names for c in _COMP]
        kinds = self.geometry.joint_types
        pri = [n for n, k in zip(self.joint_names, kinds, strict=True) if k == "prismatic"]
        names += [f"{j} prismatic scale" for j in pri]
        names += [f"measurement frame {c}" for c in _COMP] if self.fit_base else []
        if self.form == "pose":
            names += [f"tool {c}" for c in _COMP]
        else:
            names += [f"marker {i} {c}" for i in range(self.n_points) for c in "xyz"]
        return names

    def local_units(self) -> list[str]:
        """``"rad"``, ``"m"`` or ``"1"`` per entry of ``δ``."""
        u6 = ["rad"] * 3 + ["m"] * 3
        units = u6 * self.n_joints + ["1"] * int(self.prismatic_scale.numel())
        units += u6 if self.fit_base else []
        units += u6 if self.form == "pose" else ["m"] * (3 * self.n_points)
        return units

    def moved(self, delta: Tensor) -> CalibratedChain:
        """This chain with the local parameters ``δ (n_local,)`` applied."""
        dl = delta.to(F64)
        if dl.shape != (self.n_local,):
            raise ValueError(f"delta: expected shape ({self.n_local},), got {tuple(dl.shape)}")
        d, dp = self.n_joints, int(self.prismatic_scale.numel())
        o = 6 * d + dp
        b, t = dl[o : o + 6 * self.fit_base], dl[o + 6 * self.fit_base :]
        blocks = [dl[: 6 * d].reshape(d, 6), b.reshape(-1, 6)]
        if self.form == "pose":
            blocks.append(t.reshape(1, 6))
        tw = torch.cat(blocks)
        moves = make_rigid(so3.exp_array(tw[:, :3])[0], tw[:, 3:])  # one batched exp, every twist
        origins = self.origins @ moves[:d]
        scale = self.prismatic_scale + dl[6 * d : o]
        base = moves[d] @ self.base if self.fit_base else self.base
        if self.form == "pose":
            tool = self.tool @ moves[-1]
        else:
            tool = self.tool + t.reshape(-1, 3)
        return replace(
            self, origins=origins, prismatic_scale=scale, base=base, tool=tool, _lever=self.lever()
        )

    def row_jacobian(self, motions: Tensor, theta: Tensor) -> tuple[Tensor, Tensor]:
        """One configuration's prediction and its Jacobian in ``δ`` at ``δ = 0``.

        Args:
            motions: ``(d, 4, 4)`` this row's :meth:`motions`.
            theta: ``(d,)`` its joint values (for the prismatic scales).

        Returns:
            ``pred``: ``(n, 3)`` points or ``(4, 4)`` the pose; ``J``: ``(3 n, n_local)`` (the
            points' coordinates) or ``(6, n_local)`` (position, then the spatial rotation
            vector of the pose's orientation).
        """
        d = self.n_joints
        pose = self.form == "pose"
        om = self.origins @ motions  # (d, 4, 4): O'_k M_k
        suffix = [self.right()]
        for k in range(d - 1, -1, -1):
            suffix.append(om[k] @ suffix[-1])
        suffix.reverse()  # suffix[k] = O'_k M_k ... right; suffix[d] = right
        pres = [self.base]
        for k in range(d):
            pres.append(pres[-1] @ om[k])
        pk = torch.stack(pres[:d]) @ self.origins  # the frames the joint twists act in
        after = motions @ torch.stack(suffix[1:])  # (d, 4, q): what each twist moves
        full = self.base @ suffix[0]
        # the twists' columns: joints, then the measurement frame (acting on the left)
        rks, pts = pk[:, :3, :3], after[:, :3, 3:] if pose else after[:, :3, :]
        if self.fit_base:
            rks = torch.cat([rks, torch.eye(3, dtype=F64)[None]])
            pts = torch.cat([pts, (full[:3, 3:] if pose else full[:3, :])[None]])
        q = pts.shape[2]
        rot_cols = -(rks[:, None] @ so3.skew(pts.transpose(1, 2)))  # (t, q, 3, 3)
        tw = torch.cat([rot_cols, rks[:, None].expand(-1, q, 3, 3)], -1)  # (t, q, 3, 6)
        tw = tw.permute(1, 2, 0, 3).reshape(3 * q, -1)  # rows (point, xyz), cols (twist, 6)
        n_rows = 6 if pose else 3 * q
        jac = torch.zeros(n_rows, self.n_local, dtype=F64)
        dp = int(self.prismatic_scale.numel())
        o_pri = 6 * d
        cols = list(range(6 * d)) + list(range(o_pri + dp, o_pri + dp + 6 * self.fit_base))
        jac[: 3 * q, cols] = tw
        if pose:
            jac[3:, cols] = _rotation_columns(rks)
        j_pri = 0
        for k in range(d):
            if self.geometry.joint_types[k] == "prismatic":
                # ∂/∂s of Trans((1 + s) u a): the translation u a, carried by the prefix
                mv = pk[k, :3, :3] @ (self.geometry.axes[k].to(F64) * theta[k])
                jac[: 3 * q, o_pri + j_pri] = mv.repeat(q)
                j_pri += 1
        o = o_pri + dp + 6 * self.fit_base
        if pose:
            r = full[:3, :3]
            jac[:3, o + 3 : o + 6] = r
            jac[3:, o : o + 3] = r
            return full, jac
        end = pres[d] @ self.geometry.end  # the end-link frame in the measurement frame
        jac[:, o:] = torch.block_diag(*([end[:3, :3]] * q))
        return full[:3].T, jac

    # ------------------------------------------------------------------ persistence
    def state(self) -> dict[str, Any]:
        """Plain data (tensors, numbers, strings; ``torch.load(weights_only=True)``)."""
        g = self.geometry
        opt = {k: getattr(self, k) for k in ("compliance", "tilt", "lever_point")}
        return {
            "joint_types": list(g.joint_types),
            "nominal_origins": g.origins.cpu(),
            "axes": g.axes.cpu(),
            "end": g.end.cpu(),
            "prismatic_limits": [list(map(float, p)) for p in g.prismatic_limits],
            "origins": self.origins.cpu(),
            "prismatic_scale": self.prismatic_scale.cpu(),
            "base": self.base.cpu(),
            "tool": self.tool.cpu(),
            "form": self.form,
            "fit_base": self.fit_base,
            **{k: None if v is None else v.cpu() for k, v in opt.items()},
            "robot_name": self.robot_name,
            "joint_names": list(self.joint_names),
            "joint_kinds": list(self.joint_kinds),
            "link_names": list(self.link_names),
            "root_link": self.root_link,
            "end_link": self.end_link,
            **{k: list(getattr(self, k)) for k in ("lower", "upper", "velocity", "effort")},
        }

    @classmethod
    def from_state(cls, st: dict[str, Any]) -> CalibratedChain:
        """The inverse of :meth:`state`."""
        geom = ChainGeometry(
            tuple(st["joint_types"]),
            st["nominal_origins"],
            st["axes"],
            st["end"],
            tuple((float(a), float(b)) for a, b in st["prismatic_limits"]),
        )
        return cls(
            geometry=geom,
            origins=st["origins"],
            prismatic_scale=st["prismatic_scale"],
            base=st["base"],
            tool=st["tool"],
            form=str(st["form"]),
            fit_base=bool(st["fit_base"]),
            compliance=st["compliance"],
            tilt=st["tilt"],
            lever_point=st["lever_point"],
            robot_name=str(st["robot_name"]),
            joint_names=tuple(st["joint_names"]),
            joint_kinds=tuple(st["joint_kinds"]),
            link_names=tuple(st["link_names"]),
            root_link=str(st["root_link"]),
            end_link=str(st["end_link"]),
            lower=_floats(st["lower"]),
            upper=_floats(st["upper"]),
            velocity=_floats(st["velocity"]),
            effort=_floats(st["effort"]),
        )


def _rotation_columns(rks: Tensor) -> Tensor:
    """``(3, 6 t)``: the spatial rotation of a pose under twists ``[ω, v]`` acting in frames
    with rotations ``rks (t, 3, 3)`` (``R_k ω``; ``v`` does not rotate)."""
    t = rks.shape[0]
    out = torch.zeros(3, t, 6, dtype=F64)
    out[:, :, :3] = rks.permute(1, 0, 2)
    return out.reshape(3, 6 * t)


def _robot_names(robot: Any, d: int) -> dict[str, Any]:
    """Names and limits of ``robot``'s movable joints (a Robot or a pk SerialChain)."""
    chain = getattr(robot, "chain", robot)
    frames = [f for f in getattr(chain, "_serial_frames", []) if f.joint.joint_type != "fixed"]
    if len(frames) != d:
        raise ValueError(f"robot: {len(frames)} movable joints in its chain, expected {d}")
    all_frames = list(chain._serial_frames)
    kinds = tuple(getattr(robot, "joint_types", None) or (f.joint.joint_type for f in frames))
    lower = getattr(robot, "lower", None)
    upper = getattr(robot, "upper", None)
    lo, hi = [], []
    vel, eff = [], []
    for k, f in enumerate(frames):
        lim = f.joint.limits
        if lim is not None and all(v is not None and math.isfinite(float(v)) for v in lim):
            lo.append(float(lim[0]))
            hi.append(float(lim[1]))
        else:
            lo.append(float(lower[k]) if lower is not None else -math.pi)
            hi.append(float(upper[k]) if upper is not None else math.pi)
        vl, el = f.joint.velocity_limits, f.joint.effort_limits
        vel.append(abs(float(vl[1])) if vl is not None and vl[1] is not None else 0.0)
        eff.append(abs(float(el[1])) if el is not None and el[1] is not None else 0.0)
    root = getattr(robot, "root_link", "") or all_frames[0].name
    end = getattr(robot, "end_link", "") or all_frames[-1].name
    return {
        "robot_name": str(getattr(robot, "name", "robot") or "robot"),
        "joint_names": tuple(str(f.joint.name) for f in frames),
        "joint_kinds": tuple(str(k) for k in kinds),
        "link_names": tuple(str(f.name) for f in frames),
        "root_link": str(root),
        "end_link": str(end),
        "lower": tuple(lo),
        "upper": tuple(hi),
        "velocity": tuple(vel),
        "effort": tuple(eff),
    }


def _floats(values: Any) -> tuple[float, ...]:
    return tuple(float(v) for v in values)
