"""URDF export and the parameter table of a calibration (issue 27, item 2).

Ground truth: the exported file read back by pytorch-kinematics (``load_urdf`` builds its
``SerialChain`` with the file's numbers in float64; ``pk.build_serial_chain_from_urdf`` rounds
them to float32) against ``Calibration.predict``, over the whole joint range.
"""

from __future__ import annotations

import functools
import json
import math
import warnings

import pytest
import torch
from numerics import gamma, unit_roundoff

from kbmap_torch import so3
from kbmap_torch.calibration import Calibration, calibrate, make_rigid
from kbmap_torch.calibration.export import (
    export_urdf,
    matrix_from_rpy,
    parameter_table,
    urdf_text,
)
from kbmap_torch.robots import load, load_urdf, rpy_from_matrix
from kbmap_torch.tensor_train import chain_geometry

F64 = torch.float64
GEO = ("registration", "geometric")
TILT = ("geometric + compliance + tilt",)


class Truth:
    """A perturbed arm seen from a random frame, measured as a point, 3 markers or a pose."""

    def __init__(self, name: str = "ur5", seed: int = 0) -> None:
        self.robot = load(name)
        self.gen = torch.Generator().manual_seed(seed)
        g = self.gen
        self.geom = chain_geometry(self.robot)
        d = self.geom.n_joints
        tw = 2e-3 * torch.randn(d, 6, generator=g, dtype=F64)
        self.origins = self.geom.origins @ make_rigid(so3.exp(tw[:, :3]), tw[:, 3:])
        self.y = make_rigid(
            so3.exp(torch.randn(3, generator=g, dtype=F64)), torch.randn(3, generator=g, dtype=F64)
        )
        self.x = make_rigid(
            so3.exp(torch.randn(3, generator=g, dtype=F64)),
            0.1 * torch.randn(3, generator=g, dtype=F64),
        )
        self.points = 0.1 * torch.randn(3, 3, generator=g, dtype=F64)

    def fk(self, theta: torch.Tensor) -> torch.Tensor:
        t = torch.eye(4, dtype=F64).expand(theta.shape[0], 4, 4)
        for k in range(self.geom.n_joints):
            a = self.geom.axes[k]
            if self.geom.joint_types[k] == "prismatic":
                j = make_rigid(
                    torch.eye(3, dtype=F64).expand(theta.shape[0], 3, 3), theta[:, k : k + 1] * a
                )
            else:
                j = make_rigid(
                    so3.exp(a * theta[:, k : k + 1]), torch.zeros(theta.shape[0], 3, dtype=F64)
                )
            t = t @ self.origins[k] @ j
        return self.y @ t @ self.geom.end

    def theta(self, n: int) -> torch.Tensor:
        lo, hi = self.robot.limits
        return lo + (hi - lo) * torch.rand(n, lo.numel(), generator=self.gen, dtype=F64)

    def measure(
        self, theta: torch.Tensor, form: str, noise: float, x: torch.Tensor | None = None
    ) -> torch.Tensor:
        t = self.fk(theta)
        if form == "pose":
            out = t @ (self.x if x is None else x)
            out[:, :3, 3] += noise * torch.randn(theta.shape[0], 3, generator=self.gen, dtype=F64)
            return out
        pts = self.points if x is None else x
        pts = pts[:1] if form == "point" else pts
        out = torch.einsum("mij,nj->mni", t[:, :3, :3], pts) + t[:, None, :3, 3]
        out = out + noise * torch.randn(out.shape, generator=self.gen, dtype=F64)
        return out[:, 0] if form == "point" else out


@functools.cache
def _calibration(form: str, methods: tuple[str, ...], name: str = "ur5") -> Calibration:
    tr = Truth(name, 1)
    th = tr.theta(60)
    return calibrate(tr.robot, th, tr.measure(th, form, 1e-4), methods=methods)


def _whole_range(cal: Calibration, n: int = 300) -> torch.Tensor:
    assert cal.chain is not None
    lo = torch.tensor(cal.chain.lower, dtype=F64)
    hi = torch.tensor(cal.chain.upper, dtype=F64)
    return lo + (hi - lo) * torch.rand(
        n, lo.numel(), generator=torch.Generator().manual_seed(5), dtype=F64
    )


def _read(text: str, link: str):  # noqa: ANN202 - a Robot
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # wide joint ranges of the shipped UR5 are warned about
        return load_urdf(text, link, "measurement_frame", dtype=F64)


# ----------------------------------------------------------------------------- rpy
@pytest.mark.parametrize(
    "pitch", [0.3, math.pi / 2, -math.pi / 2, math.pi / 2 - 1e-9, -math.pi / 2 + 1e-7, 3.0]
)
def test_rpy_rebuilds_the_rotation_to_roundoff_also_at_gimbal_lock(pitch: float) -> None:
    g = torch.Generator().manual_seed(0)
    for _ in range(20):
        roll, yaw = (float(v) for v in (torch.rand(2, generator=g, dtype=F64) * 2 - 1) * math.pi)
        r = so3.exp(torch.tensor([0, 0, yaw], dtype=F64)) @ so3.exp(
            torch.tensor([0, pitch, 0], dtype=F64)
        )
        r = r @ so3.exp(torch.tensor([roll, 0, 0], dtype=F64))
        back = matrix_from_rpy(*rpy_from_matrix(r))
        # a few dozen roundings of entries of size 1 (the angles' atan2, their sin / cos, the
        # 3x3 products)
        assert float((back - r).abs().max()) <= 10 * gamma(40)


# ----------------------------------------------------------------------------- round trip
@pytest.mark.parametrize("form", ["point", "points", "pose"])
def test_a_geometric_calibration_read_back_by_pytorch_kinematics_reproduces_predict(
    form: str, tmp_path
) -> None:
    cal = _calibration(form, GEO)
    assert cal.method == "geometric"
    path = tmp_path / "cal.urdf"
    rep = cal.to_urdf(path)
    assert rep.exact and not rep.dropped and rep.path == path
    text = path.read_text()
    th = _whole_range(cal)
    pred = cal.predict(th)
    ends = ("measured",) if form != "points" else ("marker_0", "marker_1", "marker_2")
    assert rep.end_links == ends
    for i, link in enumerate(ends):
        robot = _read(text, link)
        fk = robot.fk(th)
        want = pred if form == "point" else (pred[:, :3, 3] if form == "pose" else pred[:, i])
        assert float((fk[:, :3, 3] - want).norm(dim=-1).max()) < 1e-9
        if form == "pose":
            assert float(so3.angle_between(fk[:, :3, :3], pred[:, :3, :3]).max()) < 1e-9
        # names, types, limits and axes are the robot's
        nominal = cal_robot = Truth().robot
        assert robot.joint_names == cal_robot.joint_names
        assert robot.joint_types == nominal.joint_types
        assert torch.equal(robot.lower, nominal.lower) and torch.equal(robot.upper, nominal.upper)
        assert torch.equal(chain_geometry(robot).axes, chain_geometry(nominal).axes)
    assert rep.round_trip_m < 1e-9


def test_pytorch_kinematics_own_builder_agrees_to_its_float32_rounding(tmp_path) -> None:
    import pytorch_kinematics as pk

    cal = _calibration("pose", GEO)
    text = urdf_text(cal.chain)
    chain = pk.build_serial_chain_from_urdf(text.encode(), "measured", "measurement_frame").to(
        dtype=F64
    )
    th = _whole_range(cal)
    fk = chain.forward_kinematics(th).get_matrix()
    # every origin rounded once to float32 (about 10 transforms, lengths up to ~2 m from the
    # measurement frame): the position moves by at most n u32 (|t| + reach)
    bound = (
        10 * gamma(10, torch.float32) * (float(cal.predict(th)[:, :3, 3].norm(dim=-1).max()) + 2.0)
    )
    assert float((fk[:, :3, 3] - cal.predict(th)[:, :3, 3]).norm(dim=-1).max()) < bound


def test_what_the_urdf_cannot_hold_is_named_and_its_cost_measured(tmp_path) -> None:
    cal = _calibration("points", TILT)
    tr = Truth("ur5", 7)
    th_v = tr.theta(40)
    y_v = Truth("ur5", 1).measure(th_v, "points", 1e-4)  # the calibrated arm, new configurations
    rep = export_urdf(cal, tmp_path / "c.urdf", validation=(th_v, y_v))
    assert set(rep.dropped) == {"compliance", "bearing tilt"} and not rep.exact
    text = (tmp_path / "c.urdf").read_text()
    # the deviation over the joint range, computed independently from the file
    th = _whole_range(cal, 256)
    fk = torch.stack([_read(text, f"marker_{i}").fk(th)[:, :3, 3] for i in range(3)], 1)
    dev = (fk - cal.predict(th)).norm(dim=-1)
    assert rep.deviation_max_mm > 0
    # the report's configurations are its own draw: both are maxima of the same smooth field
    assert 0.5 < float(dev.max()) * 1e3 / rep.deviation_max_mm < 2.0
    # the errors on the given measurements, against the file read back
    fk_v = torch.stack([_read(text, f"marker_{i}").fk(th_v)[:, :3, 3] for i in range(3)], 1)
    urdf_rmse = float((fk_v - y_v).pow(2).sum(-1).mean().sqrt()) * 1e3
    full_rmse = float((cal.predict(th_v) - y_v).pow(2).sum(-1).mean().sqrt()) * 1e3
    assert rep.validation is not None and rep.validation["n"] == 40
    assert math.isclose(rep.validation["urdf_rmse_mm"], urdf_rmse, rel_tol=1e-9)
    assert math.isclose(rep.validation["full_rmse_mm"], full_rmse, rel_tol=1e-9)
    # ... and the file says so
    assert "not held by the URDF: compliance, bearing tilt" in text
    assert f"{rep.validation['urdf_rmse_mm']:.4f} mm (URDF alone)" in text
    assert "geometric + compliance + tilt" in rep.candidates


def test_a_prismatic_scale_is_reported_as_not_held() -> None:
    cal = _calibration("point", GEO, "stanford")
    assert cal.chain is not None and bool((cal.chain.prismatic_scale != 0).any())
    th = _whole_range(cal, 64)
    # the URDF's joint moves u along its unit axis: the error is s u along the axis
    scale = cal.chain.prismatic_scale.abs().max()
    text = urdf_text(cal.chain)
    fk = _read(text, "measured").fk(th)[:, :3, 3]
    err = (fk - cal.predict(th)).norm(dim=-1)
    k = cal.chain.geometry.joint_types.index("prismatic")
    assert float(err.max()) <= float(scale * th[:, k].abs().max()) * (1 + 1e-6) + 1e-12
    from kbmap_torch.calibration.export import _dropped

    dropped, _ = _dropped(cal, cal.chain, th)
    assert dropped == ["prismatic scale"]


def test_save_load_keeps_the_chain_and_the_export(tmp_path) -> None:
    cal = _calibration("pose", GEO)
    cal.save(tmp_path / "c.pt")
    back = Calibration.load(tmp_path / "c.pt")
    assert urdf_text(back.chain) == urdf_text(cal.chain)


# ----------------------------------------------------------------------------- table
def test_parameter_table_is_plain_data_and_rebuilds_the_origins() -> None:
    cal = _calibration("pose", TILT)
    table = cal.parameter_table()
    assert parameter_table(cal) == table
    json.loads(json.dumps(table))
    chain = cal.chain
    assert chain is not None
    assert [j["name"] for j in table["joints"]] == list(Truth().robot.joint_names)
    tol = 10 * gamma(40) * 2.0  # rpy round trip (above) on entries of size 1 and lengths ≤ 2 m
    for k, j in enumerate(table["joints"]):
        rebuilt = make_rigid(
            matrix_from_rpy(*j["origin"]["rpy"]), torch.tensor(j["origin"]["xyz"], dtype=F64)
        )
        assert float((rebuilt - chain.origins[k]).abs().max()) < tol
        nominal = make_rigid(
            matrix_from_rpy(*j["nominal_origin"]["rpy"]),
            torch.tensor(j["nominal_origin"]["xyz"], dtype=F64),
        )
        change = make_rigid(
            matrix_from_rpy(*j["change"]["rpy"]), torch.tensor(j["change"]["xyz"], dtype=F64)
        )
        assert float((nominal @ change - chain.origins[k]).abs().max()) < 2 * tol
        assert j["compliance"] == float(chain.compliance[k]) and j["tilt"] == float(chain.tilt[k])
    assert table["units"]["xyz"] == "m" and table["measurement_frame"]["estimated"] is True
    assert unit_roundoff() > 0


# ----------------------------------------------------------------------------- errors
def test_export_refuses_clear_cases(tmp_path) -> None:
    cal = _calibration("point", GEO)
    old = cal.chain
    try:
        cal.chain = None
        with pytest.raises(ValueError, match="no chain record"):
            cal.to_urdf(tmp_path / "x.urdf")
        with pytest.raises(ValueError, match="no chain record"):
            cal.parameter_table()
    finally:
        cal.chain = old
    import dataclasses

    clash = dataclasses.replace(old, link_names=("measured",) + old.link_names[1:])
    with pytest.raises(ValueError, match="reserves"):
        urdf_text(clash)
    with pytest.raises(ValueError, match="validation theta"):
        export_urdf(cal, tmp_path / "x.urdf", validation=(torch.zeros(3, 2), torch.zeros(3, 3)))
