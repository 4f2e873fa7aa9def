"""Issue 13: bad or unusual input gets a clear refusal, devices and dtypes behave as documented.

One test (at least) per item of the issue; each failed before the change it tests.
"""

from __future__ import annotations

import copy
import math
import warnings

import pytest
import torch

from kbmap_torch.robots import dh_urdf, load, load_urdf

F64 = torch.float64

_ONE_JOINT = """<robot name="r"><link name="a"/><link name="b"/>
<joint name="elbow" type="revolute"><parent link="a"/><child link="b"/>
<origin xyz="{xyz}" rpy="{rpy}"/><axis xyz="{axis}"/>
<limit lower="-1" upper="1" effort="1" velocity="1"/></joint></robot>"""


# --------------------------------------------------------------------------------- robots
@pytest.mark.parametrize(
    ("xyz", "rpy", "axis", "what"),
    [
        ("0 0 0", "0 0 0", "0 0 0", "axis"),
        ("0 nan 0", "0 0 0", "0 0 1", "origin"),
        ("0 0 inf", "0 0 0", "0 0 1", "origin"),
        ("0 0 0", "0 -inf 0", "0 0 1", "origin"),
        ("0 0 0", "0 0 0", "0 nan 1", "axis"),
    ],
)
def test_urdf_zero_axis_or_nonfinite_origin_names_the_joint(
    xyz: str, rpy: str, axis: str, what: str
) -> None:
    urdf = _ONE_JOINT.format(xyz=xyz, rpy=rpy, axis=axis)
    with pytest.raises(ValueError, match=rf"joint 'elbow'.*{what}"):
        load_urdf(urdf, end_link="b")


def test_load_urdf_empty_string_is_refused_clearly() -> None:
    with pytest.raises(ValueError, match="empty"):
        load_urdf("", end_link="tool0")
    with pytest.raises(ValueError, match="empty"):
        load_urdf(b"", end_link="tool0")


def test_robot_to_returns_a_converted_copy() -> None:
    robot = load("paper_6r")
    r32 = robot.to(torch.float32)
    assert r32.dtype == torch.float32 and robot.dtype == F64
    assert r32.lower.dtype == torch.float32 and r32.chain is not robot.chain
    theta = torch.rand(5, 6, dtype=F64)
    assert r32.position(theta).dtype == torch.float32
    torch.testing.assert_close(r32.position(theta).double(), robot.position(theta), atol=1e-5, rtol=0)
    assert robot.position(theta).dtype == F64  # the original is untouched
    meta = robot.to(device="meta")
    assert meta.device == torch.device("meta")
    out = meta.fk(torch.zeros(3, 6))
    assert out.device.type == "meta" and out.shape == (3, 4, 4) and out.dtype == F64
    assert meta.jacobian(torch.zeros(2, 6)).shape == (2, 6, 6)
    assert meta.fk(torch.zeros(0, 6)).device.type == "meta"
    assert robot.device == torch.device("cpu")
    with pytest.raises(ValueError, match="floating"):
        robot.to(torch.int64)


def test_mutating_robot_chain_does_not_break_the_robot() -> None:
    robot = load("paper_6r")
    theta = torch.rand(4, 6, dtype=F64)
    before = robot.pose_features(theta)
    robot.chain.to(dtype=torch.float32)  # what scripts/bench_core.py used to do
    after = robot.pose_features(theta)
    assert after.dtype == F64
    torch.testing.assert_close(after, before, atol=0, rtol=0)
    assert robot.jacobian(theta).dtype == F64
