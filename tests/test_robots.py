"""Tests for kbmap_torch.robots: URDF clean-up and validation, Robot, dh_urdf, shipped arms.

The closed-form DH forward kinematics and the published parameter tables below are written
here independently of ``kbmap_torch.robots._dh``/``_catalog`` (elementary transforms, values
typed in from the sources in mm and degrees), so the URDF writer, the catalog and the loader
are all checked against them.
"""

from __future__ import annotations

import dataclasses
import math
import warnings
from collections.abc import Iterator
from pathlib import Path

import numerics
import pytest
import torch
from torch import Tensor

from kbmap_torch.robots import (
    JointLimitWarning,
    Robot,
    URDFWarning,
    available,
    dh_urdf,
    load,
    load_urdf,
)
from kbmap_torch.robots._catalog import _write_shipped

F64 = torch.float64
DEG = math.pi / 180.0
MM = 1e-3

# ---------------------------------------------------------------------------------------------
# independent reference: published DH tables and a closed-form DH forward kinematics
# rows: (type, a [mm], d [mm], alpha [deg], theta offset [deg]); limits in SI (rad or m).
PUBLISHED: dict[
    str, tuple[str, list[tuple[str, float, float, float, float]], list[tuple[float, float]]]
] = {
    "paper_2r": (
        "standard",
        [("R", 100, 0, 90, 0), ("R", 50, 0, 0, 0)],
        [(-math.pi, math.pi)] * 2,
    ),
    "paper_6r": ("standard", [("R", 200, 0, 90, 0)] * 6, [(-math.pi, math.pi)] * 6),
    "puma560": (
        "standard",
        [
            ("R", 0, 0, 90, 0),
            ("R", 431.8, 0, 0, 0),
            ("R", 20.3, 150.05, -90, 0),
            ("R", 0, 431.8, 90, 0),
            ("R", 0, 0, -90, 0),
            ("R", 0, 0, 0, 0),
        ],
        [
            (lo * DEG, hi * DEG)
            for lo, hi in [
                (-160, 160),
                (-45, 225),
                (-225, 45),
                (-110, 170),
                (-100, 100),
                (-266, 266),
            ]
        ],
    ),
    "ur5": (
        "standard",
        [
            ("R", 0, 89.159, 90, 0),
            ("R", -425, 0, 0, 0),
            ("R", -392.25, 0, 0, 0),
            ("R", 0, 109.15, 90, 0),
            ("R", 0, 94.65, -90, 0),
            ("R", 0, 82.3, 0, 0),
        ],
        [(-2 * math.pi, 2 * math.pi)] * 6,
    ),
    "iiwa14": (
        "standard",
        [
            ("R", 0, 360, -90, 0),
            ("R", 0, 0, 90, 0),
            ("R", 0, 420, 90, 0),
            ("R", 0, 0, -90, 0),
            ("R", 0, 400, -90, 0),
            ("R", 0, 0, 90, 0),
            ("R", 0, 126, 0, 0),
        ],
        [(-x * DEG, x * DEG) for x in (170, 120, 170, 120, 170, 120, 175)],
    ),
    "panda": (
        "modified",
        [
            ("R", 0, 333, 0, 0),
            ("R", 0, 0, -90, 0),
            ("R", 0, 316, 90, 0),
            ("R", 82.5, 0, 90, 0),
            ("R", -82.5, 384, -90, 0),
            ("R", 0, 0, 90, 0),
            ("R", 88, 0, 90, 0),
            ("F", 0, 107, 0, 0),
        ],
        [
            (-2.8973, 2.8973),
            (-1.7628, 1.7628),
            (-2.8973, 2.8973),
            (-3.0718, -0.0698),
            (-2.8973, 2.8973),
            (-0.0175, 3.7525),
            (-2.8973, 2.8973),
        ],
    ),
    "stanford": (
        "standard",
        [
            ("R", 0, 412, -90, 0),
            ("R", 0, 154, 90, 0),
            ("P", 20.3, 0, 0, -90),
            ("R", 0, 0, -90, 0),
            ("R", 0, 0, 90, 0),
            ("R", 0, 263, 0, 0),
        ],
        [
            (-170 * DEG, 170 * DEG),
            (-170 * DEG, 170 * DEG),
            (12 * 0.0254, 50 * 0.0254),
            (-170 * DEG, 170 * DEG),
            (-90 * DEG, 90 * DEG),
            (-170 * DEG, 170 * DEG),
        ],
    ),
    "cobra600": (
        "standard",
        [("R", 325, 387, 0, 0), ("R", 275, 0, 180, 0), ("P", 0, 0, 0, 0), ("R", 0, 0, 0, 0)],
        [(-50 * DEG, 50 * DEG), (-88 * DEG, 88 * DEG), (0.0, 0.21), (-math.pi, math.pi)],
    ),
}


def _eye(b: int) -> Tensor:
    return torch.eye(4, dtype=F64).repeat(b, 1, 1)


def _rot(axis: str, angle: Tensor) -> Tensor:
    c, s = torch.cos(angle), torch.sin(angle)
    t = _eye(angle.shape[0])
    i, j = (0, 1) if axis == "z" else (1, 2)
    t[:, i, i], t[:, i, j], t[:, j, i], t[:, j, j] = c, -s, s, c
    return t


def _trans(axis: str, dist: Tensor) -> Tensor:
    t = _eye(dist.shape[0])
    t[:, "xyz".index(axis), 3] = dist
    return t


def dh_closed_form(
    convention: str, rows: list[tuple[str, float, float, float, float]], q: Tensor
) -> Tensor:
    """``q (B, n_movable) -> (B, 4, 4)`` from elementary transforms (SI rows: m, rad)."""
    b = q.shape[0]
    t = _eye(b)
    k = 0
    for jt, a, d, alpha, off in rows:
        theta = torch.full((b,), off, dtype=F64)
        dist = torch.full((b,), d, dtype=F64)
        if jt == "R":
            theta = theta + q[:, k]
        elif jt == "P":
            dist = dist + q[:, k]
        k += jt != "F"
        a_, al = torch.full((b,), a, dtype=F64), torch.full((b,), alpha, dtype=F64)
        if convention == "standard":  # Rz(θ) Tz(d) Tx(a) Rx(α)
            link = _rot("z", theta) @ _trans("z", dist) @ _trans("x", a_) @ _rot("x", al)
        else:  # Craig: Rx(α_{i-1}) Tx(a_{i-1}) Rz(θ_i) Tz(d_i)
            link = _rot("x", al) @ _trans("x", a_) @ _rot("z", theta) @ _trans("z", dist)
        t = t @ link
    return t


def si_rows(name: str) -> list[tuple[str, float, float, float, float]]:
    return [(jt, a * MM, d * MM, al * DEG, off * DEG) for jt, a, d, al, off in PUBLISHED[name][1]]


def chain_tol(n_links: int, scale: float) -> float:
    """Two evaluations of a product of ``n_links`` 4x4 transforms (another order, another
    factorisation): each product adds 4-term sums, ``4 n`` sequential roundings, on entries of
    size ``scale`` (rotation entries ≤ 1; positions ≤ the summed link lengths)."""
    return numerics.roundoff(max(scale, 1.0), ops=4 * n_links)


def link_sum(rows: list[tuple[str, float, float, float, float]]) -> float:
    """Σ |a| + |d| of SI DH rows: a bound on every position term of the chain's product."""
    return sum(abs(a) + abs(d) for _, a, d, _, _ in rows)


def in_limits(robot: Robot, n: int, gen: torch.Generator) -> Tensor:
    u = torch.rand(n, robot.n_joints, generator=gen, dtype=F64)
    return robot.lower + (robot.upper - robot.lower) * u


@pytest.fixture(scope="module")
def robots() -> dict[str, Robot]:
    return {name: load(name) for name in available()}


# ---------------------------------------------------------------------------------------------
# shipped arms
def test_available_lists_the_catalog() -> None:
    assert set(available()) == set(PUBLISHED)
    assert list(available()) == sorted(available())


@pytest.mark.parametrize("name", sorted(PUBLISHED))
def test_shipped_chain_equals_closed_form_dh(name: str, robots: dict[str, Robot]) -> None:
    robot = robots[name]
    convention, rows, limits = PUBLISHED[name]
    codes = "".join(jt for jt, *_ in rows if jt != "F")
    assert robot.joint_codes == codes
    assert robot.joint_types == tuple("prismatic" if c == "P" else "revolute" for c in codes)
    assert robot.joint_names == tuple(f"joint{k + 1}" for k, r in enumerate(rows) if r[0] != "F")
    # parsed from the URDF's decimal text (and unit-converted): a couple of roundings
    lim_tol = numerics.roundoff(max(abs(v) for lim in limits for v in lim), ops=2)
    torch.testing.assert_close(
        robot.lower, torch.tensor([lo for lo, _ in limits], dtype=F64), rtol=0, atol=lim_tol
    )
    torch.testing.assert_close(
        robot.upper, torch.tensor([hi for _, hi in limits], dtype=F64), rtol=0, atol=lim_tol
    )

    gen = torch.Generator().manual_seed(1)
    q = torch.cat([in_limits(robot, 500, gen), torch.zeros(1, robot.n_joints, dtype=F64)])
    got = robot.fk(q)
    want = dh_closed_form(convention, si_rows(name), q)
    pos_err = (got[:, :3, 3] - want[:, :3, 3]).abs().max().item()
    rot_err = (got[:, :3, :3] - want[:, :3, :3]).abs().max().item()
    # The brief asks for 1e-7; the float64 chain rebuild makes it exact to round-off.
    n_links = len(si_rows(name))
    assert pos_err <= chain_tol(n_links, link_sum(si_rows(name))), pos_err
    assert rot_err <= chain_tol(n_links, 1.0), rot_err


def test_published_zero_poses(robots: dict[str, Robot]) -> None:
    """Zero-configuration poses stated by the manufacturers / derivable by hand."""
    zero = {name: robots[name].fk(torch.zeros(robots[name].n_joints, dtype=F64)) for name in robots}
    # Franka: flange at (0.088, 0, 0.926) m, z axis pointing down.
    torch.testing.assert_close(zero["panda"][:3, 3], torch.tensor([0.088, 0.0, 0.926], dtype=F64))
    torch.testing.assert_close(
        zero["panda"][:3, :3], torch.diag(torch.tensor([1.0, -1.0, -1.0], dtype=F64))
    )
    # iiwa stretched upright: 0.36 + 0.42 + 0.40 + 0.126 m.
    torch.testing.assert_close(zero["iiwa14"][:3, 3], torch.tensor([0.0, 0.0, 1.306], dtype=F64))
    # UR5: x = a2 + a3, y = -(d4 + d6), z = d1 - d5.
    torch.testing.assert_close(
        zero["ur5"][:3, 3], torch.tensor([-0.81725, -0.19145, 0.089159 - 0.09465], dtype=F64)
    )
    # Paper 6R: a_i = 0.2 with 90° twists.
    torch.testing.assert_close(zero["paper_6r"][:3, 3], torch.tensor([1.2, 0.0, 0.0], dtype=F64))


def test_shipped_files_are_generated_from_the_catalog(tmp_path: Path) -> None:
    written = _write_shipped(tmp_path)
    assert sorted(p.stem for p in written) == sorted(available())
    data = Path(__file__).resolve().parents[1] / "kbmap_torch" / "robots" / "data"
    for p in written:
        shipped = (data / p.name).read_text(encoding="utf-8")
        assert shipped == p.read_text(encoding="utf-8"), f"{p.name} is stale: run _write_shipped()"
        assert shipped.startswith("<!--")
        head = shipped.split("-->", 1)[0]
        for word in ("Source:", "Convention:", "Limits"):
            assert word in head, (p.name, word)


def test_load_unknown_name_and_dtype() -> None:
    with pytest.raises(ValueError, match=r"unknown robot 'nope'.*paper_6r"):
        load("nope")
    r32 = load("paper_6r", dtype=torch.float32)
    assert r32.dtype == torch.float32 and r32.lower.dtype == torch.float32
    assert r32.fk(torch.zeros(6)).dtype == torch.float32


def test_load_records_but_does_not_warn_documented_wide_ranges() -> None:
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        puma = load("puma560")
        ur5 = load("ur5")
    assert any("joint6" in n and "full turn" in n for n in puma.notes)
    assert len([n for n in ur5.notes if "full turn" in n]) == 6


# ---------------------------------------------------------------------------------------------
# KB-Map hook: each shipped arm is learned exactly (full pose) from 1.5x its control points
@pytest.fixture
def one_thread() -> Iterator[None]:
    """The 7-DoF fits (3281 x 2187, gelsd) take ~3-6 s on one thread; with two OpenMP threads
    on a shared 2-core machine they were measured 4-7x slower (12-43 s) than on one."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(before)


@pytest.mark.parametrize("name", sorted(PUBLISHED))
@pytest.mark.usefixtures("one_thread")
def test_kbmap_learns_shipped_arm_exactly(name: str, robots: dict[str, Robot]) -> None:
    from kbmap_torch import KBMapLayer

    robot = robots[name]
    layer = KBMapLayer.from_robot(robot, outputs="pose", dtype=F64)
    n_rev = sum(t != "prismatic" for t in robot.joint_types)
    assert layer.num_control_points == 3**n_rev * 2 ** (robot.n_joints - n_rev)
    gen = torch.Generator().manual_seed(2)
    m = math.ceil(1.5 * layer.num_control_points)
    train = in_limits(robot, m, gen)
    report = layer.fit_exact(train, robot.pose_features(train))
    assert report.rank == layer.num_control_points

    # The whole joint range: revolute joints over the full circle, prismatic in their limits.
    prismatic = torch.tensor([t == "prismatic" for t in robot.joint_types])
    lo = torch.where(prismatic, robot.lower, torch.full_like(robot.lower, -math.pi))
    hi = torch.where(prismatic, robot.upper, torch.full_like(robot.upper, math.pi))
    test = lo + (hi - lo) * torch.rand(2000, robot.n_joints, generator=gen, dtype=F64)
    test = torch.cat([test, in_limits(robot, 500, gen)])
    with torch.no_grad():
        err = (layer(test) - robot.pose_features(test)).abs()
    # a zero-residual fit's forward error, κ·u·‖c‖, carried to each test point by ‖w(q)‖
    # (the whole circle is far outside the limits for some arms: w grows there)
    bound = numerics.fit_error(report.condition_number, layer.features(test), layer.control_net)
    assert err[:, :3].max().item() <= bound, (err[:, :3].max().item(), bound)
    assert err[:, 3:].max().item() <= bound, (err[:, 3:].max().item(), bound)


def test_from_robot_reads_prismatic_limits(robots: dict[str, Robot]) -> None:
    from kbmap_torch import KBMapLayer

    layer = KBMapLayer.from_robot(robots["stanford"], outputs="position")
    assert layer.joint_codes == "RRPRRR"
    assert layer.prismatic_limits == ((pytest.approx(0.3048), pytest.approx(1.27)),)
    assert layer.out_features == 3


# ---------------------------------------------------------------------------------------------
# dh_urdf against the closed form, on random tables (both conventions, all row types)
def _random_table(gen: torch.Generator) -> list[tuple[str, float, float, float, float]]:
    special = [0.0, math.pi / 2, -math.pi / 2, math.pi, -math.pi]
    n = int(torch.randint(1, 6, (1,), generator=gen))
    rows: list[tuple[str, float, float, float, float]] = []
    for k in range(n):
        jt = "RRRPF"[int(torch.randint(0, 5, (1,), generator=gen))]
        if k == n - 1 and all(r[0] == "F" for r in rows) and jt == "F":
            jt = "R"
        a, d = (torch.rand(2, generator=gen, dtype=F64) - 0.5).tolist()
        angles = []
        for _ in range(2):
            if torch.rand(1, generator=gen).item() < 0.5:
                angles.append(special[int(torch.randint(0, 5, (1,), generator=gen))])
            else:
                angles.append((torch.rand(1, generator=gen, dtype=F64).item() * 2 - 1) * math.pi)
        rows.append((jt, a, d, angles[0], angles[1]))
    return rows


@pytest.mark.parametrize("convention", ["standard", "modified"])
def test_dh_urdf_matches_closed_form_on_random_tables(convention: str) -> None:
    gen = torch.Generator().manual_seed(3 if convention == "standard" else 4)
    for _ in range(15):
        rows = _random_table(gen)
        types = "".join(r[0] for r in rows)
        n_mov = sum(c != "F" for c in types)
        lower = [-2.0 if c == "R" else -0.3 for c in types if c != "F"]
        upper = [2.0 if c == "R" else 0.4 for c in types if c != "F"]
        text = dh_urdf(
            [r[1] for r in rows],
            [r[2] for r in rows],
            [r[3] for r in rows],
            [r[4] for r in rows],
            types,
            convention=convention,
            lower=lower,
            upper=upper,
        )
        robot = load_urdf(text, "tool0")
        assert robot.n_joints == n_mov
        q = in_limits(robot, 50, gen)
        err = (robot.fk(q) - dh_closed_form(convention, rows, q)).abs().max().item()
        assert err <= chain_tol(len(rows), link_sum(rows)), (rows, err)


def test_dh_urdf_layout_and_precision() -> None:
    text = dh_urdf([0.1, 0.05], [0.0, 0.0], [math.pi / 2, 0.0], name="two")
    for tag in (
        'link name="base_link"',
        'link name="link1"',
        'link name="link2"',
        'link name="tool0"',
    ):
        assert tag in text
    assert (
        'joint name="joint1" type="revolute"' in text
        and 'joint name="tool0_joint" type="fixed"' in text
    )
    assert repr(math.pi / 2) in text  # origins written with round-trip precision
    assert "<?xml" not in text
    robot = load_urdf(text, "tool0")
    assert robot.name == "two" and robot.root_link == "base_link"
    torch.testing.assert_close(robot.upper, torch.full((2,), math.pi, dtype=F64))  # default ±pi


def test_dh_urdf_continuous_and_per_movable_limits() -> None:
    text = dh_urdf(
        [0.1, 0.0, 0.0],
        [0.0, 0.2, 0.1],
        [0.0, 0.0, 0.0],
        joint_types="CPF",
        lower=[None, 0.0],
        upper=[None, 0.5],
    )
    robot = load_urdf(text, "tool0")
    assert robot.joint_types == ("continuous", "prismatic")
    torch.testing.assert_close(robot.lower, torch.tensor([-math.pi, 0.0], dtype=F64))
    torch.testing.assert_close(robot.upper, torch.tensor([math.pi, 0.5], dtype=F64))


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"convention": "craig"}, "convention"),
        ({"joint_types": "RX"}, "unknown joint type 'X'"),
        ({"joint_types": "RRR"}, "expected 2 entries"),
        ({"joint_types": "FF"}, "no movable joint"),
        ({"joint_types": "RP"}, "joint2 is prismatic and needs finite lower and upper"),
        ({"lower": [1.0, 0.0], "upper": [0.0, 1.0]}, "joint1: need lower < upper"),
        ({"lower": [0.0]}, "expected 2 values"),
        ({"theta_offset": [0.0, float("nan")]}, "non-finite"),
        ({"name": 'a"b'}, "name must not contain"),
        ({"comment": "a -- b"}, "must not contain '--'"),
    ],
)
def test_dh_urdf_rejects_bad_tables(kwargs: dict[str, object], match: str) -> None:
    with pytest.raises(ValueError, match=match):
        dh_urdf([0.1, 0.2], [0.0, 0.0], [0.0, 0.0], **kwargs)  # type: ignore[arg-type]


def test_dh_urdf_rejects_empty_and_mismatched() -> None:
    with pytest.raises(ValueError, match="empty"):
        dh_urdf([], [], [])
    with pytest.raises(ValueError, match="d: expected 2 values"):
        dh_urdf([0.1, 0.2], [0.0], [0.0, 0.0])


# ---------------------------------------------------------------------------------------------
# load_urdf: clean-up cases
TINY = """<robot name="tiny">
  <link name="base"/>
  <link name="l1"/>
  <link name="l2"/>
  <link name="tip"/>
  <joint name="j1" type="revolute">
    <parent link="base"/><child link="l1"/>
    <origin xyz="0 0 0.1" rpy="0 0 0"/><axis xyz="0 0 1"/>
    <limit lower="-1.5" upper="1.5" effort="1" velocity="1"/>
  </joint>
  <joint name="j2" type="continuous">
    <parent link="l1"/><child link="l2"/>
    <origin xyz="0.3 0 0" rpy="1.5707963267948966 0 0.25"/><axis xyz="0 0 1"/>
  </joint>
  <joint name="j3" type="prismatic">
    <parent link="l2"/><child link="tip"/>
    <origin xyz="0.2 0 0"/><axis xyz="1 0 0"/>
    <limit lower="0" upper="0.25" effort="1" velocity="1"/>
  </joint>
  <!--EXTRA-->
</robot>
"""


def tiny(extra: str = "") -> str:
    """TINY with ``extra`` inserted before ``</robot>``."""
    return TINY.replace("<!--EXTRA-->", extra)


def tiny_fk_reference(q: Tensor) -> Tensor:
    """Closed form of TINY: Tz(.1) Rz(q1) Tx(.3) Rz(.25) Rx(pi/2) Rz(q2) Tx(.2) Tx(q3)."""
    b = q.shape[0]
    full = lambda v: torch.full((b,), v, dtype=F64)  # noqa: E731
    return (
        _trans("z", full(0.1))
        @ _rot("z", q[:, 0])
        @ _trans("x", full(0.3))
        @ _rot("z", full(0.25))
        @ _rot("x", full(math.pi / 2))
        @ _rot("z", q[:, 1])
        @ _trans("x", full(0.2) + q[:, 2])
    )


TRANSMISSION = """<transmission name="t1"><type>transmission_interface/SimpleTransmission</type>
  <joint name="j1"><hardwareInterface>hardware_interface/EffortJointInterface</hardwareInterface></joint>
  <actuator name="m1"><mechanicalReduction>1</mechanicalReduction></actuator></transmission>
  <transmission name="t2" type="pr2_mechanism_model/SimpleTransmission"><joint name="j2"/><actuator name="m2"/></transmission>"""
GAZEBO = """<gazebo reference="l1"><material>Gazebo/Red</material><mu1>0.2</mu1></gazebo>
  <gazebo><plugin name="ros_control" filename="libgazebo_ros_control.so"><robotNamespace>/r</robotNamespace></plugin></gazebo>"""
EMPTY_MATERIAL = '<material name="bare"/><material name="tex"><texture/></material>'
VISUAL_TEXTURE = """<link name="l1"><visual><geometry><box size="0.1 0.1 0.1"/></geometry>
  <material name="x"><texture/></material></visual><inertial><mass value="1"/></inertial></link>"""
XACRO = """<xacro:property name="len" value="0.3"/>
  <xacro:macro name="m" params="p"><link name="${p}"/></xacro:macro>"""


@pytest.mark.parametrize(
    "text",
    [
        pytest.param(tiny(), id="plain"),
        pytest.param(tiny(TRANSMISSION), id="transmission"),
        pytest.param(tiny(GAZEBO), id="gazebo"),
        pytest.param(tiny(EMPTY_MATERIAL), id="empty-material"),
        pytest.param(tiny().replace('<link name="l1"/>', VISUAL_TEXTURE), id="texture"),
        pytest.param('<?xml version="0.0"?>\n' + tiny(), id="xml-version-0.0"),
        pytest.param(
            tiny().replace('<robot name="tiny">', '<robot name="tiny" xmlns="http://x/urdf">'),
            id="default-namespace",
        ),
        pytest.param(
            '<?xml version="1.0" encoding="utf-8"?>\n' + tiny(), id="encoding-declaration"
        ),
        pytest.param(
            tiny(XACRO).replace('<link name="l2"/>', '<link name="l2" xacro:foo="1"/>'),
            id="xacro-prefix",
        ),
        pytest.param(tiny().replace('effort="1" velocity="1"/>', "/>"), id="limit-without-effort"),
        pytest.param(
            tiny(
                '<link name="obj"/><joint name="free" type="floating"><parent link="base"/><child link="obj"/></joint>'
            ),
            id="floating-joint-off-chain",
        ),
    ],
)
def test_cleanup_cases_parse(text: str) -> None:
    robot = load_urdf(text, "tip")
    assert robot.joint_names == ("j1", "j2", "j3")
    assert robot.joint_types == ("revolute", "continuous", "prismatic")
    q = torch.tensor([[0.3, -1.2, 0.1], [-1.0, 2.5, 0.2]], dtype=F64)
    # TINY: 8 elementary transforms, lengths 0.1 + 0.3 + 0.2 + q3 <= 1
    torch.testing.assert_close(robot.fk(q), tiny_fk_reference(q), rtol=0, atol=chain_tol(8, 1.0))


def test_input_forms(tmp_path: Path) -> None:
    path = tmp_path / "tiny.urdf"
    path.write_text(tiny(), encoding="utf-8")
    q = torch.tensor([0.1, 0.2, 0.05], dtype=F64)
    want = tiny_fk_reference(q[None])[0]
    for src in (
        str(path),
        path,
        path.read_bytes(),
        tiny(),
        "\ufeff\n  " + tiny(),
        bytearray(path.read_bytes()),
    ):
        tol = chain_tol(8, 1.0)  # TINY: 8 elementary transforms, lengths sum <= 1
        torch.testing.assert_close(load_urdf(src, "tip").fk(q), want, rtol=0, atol=tol)
    latin = (
        '<?xml version="1.0" encoding="latin-1"?>\n' + tiny().replace("tiny", "t\xefny")
    ).encode("latin-1")
    assert load_urdf(latin, "tip").name == "t\xefny"


def test_parser_warnings_are_silenced(capfd: pytest.CaptureFixture[str]) -> None:
    from pytorch_kinematics.urdf_parser_py import xml_reflection
    from pytorch_kinematics.urdf_parser_py.xml_reflection import core

    before = (xml_reflection.on_error, core.on_error)
    noisy = (
        tiny()
        .replace('<link name="l1"/>', '<link name="l1"><foo/></link>')
        .replace('<axis xyz="1 0 0"/>', '<axis xyz="1 0 0" bar="2"/>')
    )
    capfd.readouterr()
    load_urdf(noisy, "tip")
    assert capfd.readouterr().err == ""
    assert (xml_reflection.on_error, core.on_error) == before


def test_root_link_inside_the_chain(robots: dict[str, Robot]) -> None:
    text = (Path(__file__).resolve().parents[1] / "kbmap_torch/robots/data/iiwa14.urdf").read_text()
    sub = load_urdf(text, "tool0", root_link="link3")
    assert sub.joint_names == ("joint4", "joint5", "joint6", "joint7")
    assert sub.root_link == "link3"
    upper_arm = load_urdf(text, "link3")
    assert upper_arm.joint_names == ("joint1", "joint2", "joint3")
    gen = torch.Generator().manual_seed(5)
    q = in_limits(robots["iiwa14"], 20, gen)
    want = torch.linalg.inv(upper_arm.fk(q[:, :3])) @ robots["iiwa14"].fk(q)
    # two chain products (8 transforms each at most) and an inverse of a rigid transform (an LU
    # solve, condition about (1 + reach)² < 10, counted as 10x); positions below 1.306 m
    tol = 10 * chain_tol(2 * 8 + 1, 1.306)
    torch.testing.assert_close(sub.fk(q[:, 3:]), want, rtol=0, atol=tol)


# ---------------------------------------------------------------------------------------------
# joint types and limit fallbacks
def test_types_and_limits_read_from_the_raw_urdf() -> None:
    robot = load_urdf(tiny(), "tip")
    assert robot.joint_types == ("revolute", "continuous", "prismatic")
    assert robot.chain.get_joint_limits()[0][1] == -math.inf  # pk itself only knows "revolute"
    torch.testing.assert_close(robot.lower, torch.tensor([-1.5, -math.pi, 0.0], dtype=F64))
    torch.testing.assert_close(robot.upper, torch.tensor([1.5, math.pi, 0.25], dtype=F64))
    assert robot.limits[0] is robot.lower and robot.limits[1] is robot.upper
    assert any("'j2' is continuous" in n for n in robot.notes)


@pytest.mark.parametrize(
    ("old", "new", "index", "expected", "match"),
    [
        (
            '<limit lower="-1.5" upper="1.5" effort="1" velocity="1"/>',
            "",
            0,
            (-math.pi, math.pi),
            "'j1'.*no <limit>",
        ),
        (
            '<limit lower="-1.5" upper="1.5" effort="1" velocity="1"/>',
            '<limit effort="1" velocity="1"/>',
            0,
            (-math.pi, math.pi),
            r"'j1'.*\(0.0, 0.0\)",
        ),
        (
            '<limit lower="0" upper="0.25" effort="1" velocity="1"/>',
            "",
            2,
            (-1.0, 1.0),
            "'j3' \\(prismatic\\)",
        ),
        (
            'lower="-1.5" upper="1.5"',
            'lower="-4" upper="4"',
            0,
            (-4.0, 4.0),
            "'j1'.*wider than a full turn",
        ),
    ],
)
def test_limit_fallbacks(
    old: str, new: str, index: int, expected: tuple[float, float], match: str
) -> None:
    text = tiny().replace(old, new)
    assert text != tiny()
    with pytest.warns(JointLimitWarning, match=match):
        robot = load_urdf(text, "tip")
    assert (robot.lower[index].item(), robot.upper[index].item()) == pytest.approx(expected)
    assert any(re_search(match, n) for n in robot.notes)


def re_search(pattern: str, text: str) -> bool:
    import re

    return re.search(pattern, text) is not None


def test_mimic_joint_is_noted() -> None:
    text = tiny().replace(
        '<axis xyz="1 0 0"/>', '<axis xyz="1 0 0"/><mimic joint="j1" multiplier="0.1"/>'
    )
    with pytest.warns(URDFWarning, match="'j3' mimics 'j1'"):
        robot = load_urdf(text, "tip")
    assert robot.n_joints == 3


# ---------------------------------------------------------------------------------------------
# bad input gets a clear ValueError
@pytest.mark.parametrize(
    ("text", "kwargs", "match"),
    [
        ("<robot name='x'><link name='a'></robot>", {}, "malformed URDF XML"),
        ("<sdf version='1.6'><model name='m'/></sdf>", {}, "root element is <sdf>"),
        (
            tiny(),
            {"end_link": "nope"},
            r"unknown end link 'nope'; the URDF has links: 'base', 'l1', 'l2', 'tip'",
        ),
        (tiny(), {"root_link": "nope"}, "unknown root link 'nope'"),
        (
            tiny(),
            {"end_link": "l1", "root_link": "tip"},
            "root link 'tip' is not an ancestor of end link 'l1'",
        ),
        (
            tiny(),
            {"end_link": "base"},
            "no movable joints between root link 'base' and end link 'base'",
        ),
        ("<robot name='x'><link name='a'/></robot>", {"end_link": "a"}, "has no joints"),
        (
            tiny()
            .replace('type="continuous"', 'type="fixed"')
            .replace('type="revolute"', 'type="fixed"')
            .replace('type="prismatic"', 'type="fixed"'),
            {},
            "no movable joints",
        ),
        (
            tiny().replace('type="continuous"', 'type="floating"'),
            {},
            "joint 'j2' between 'base' and 'tip' is floating",
        ),
        (
            tiny().replace('type="prismatic"', 'type="planar"'),
            {},
            "joint 'j3' between 'base' and 'tip' is planar",
        ),
        (
            tiny().replace('type="continuous"', 'type="weird"'),
            {},
            "joint 'j2' has unknown type 'weird'",
        ),
        (
            tiny().replace('lower="0" upper="0.25"', 'lower="0.3" upper="0.25"'),
            {},
            "'j3': lower limit 0.3 is above upper limit 0.25",
        ),
        (
            tiny().replace('<child link="l2"/>', '<child link="l9"/>'),
            {},
            "joint 'j2': child link 'l9' is not defined",
        ),
        (
            tiny().replace('<link name="l2"/>', '<link name="l2"/><link name="l2"/>'),
            {},
            "defines link 'l2' twice",
        ),
        (tiny(), {"end_link": "tip", "dtype": torch.int64}, "dtype must be a floating"),
    ],
)
def test_bad_urdf_raises_value_error(text: str, kwargs: dict[str, object], match: str) -> None:
    kwargs = {"end_link": "tip", **kwargs}
    with pytest.raises(ValueError, match=match):
        load_urdf(text, **kwargs)  # type: ignore[arg-type]


def test_bad_paths_and_types(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="URDF file not found: .*missing.urdf"):
        load_urdf(str(tmp_path / "missing.urdf"), "tip")
    with pytest.raises(ValueError, match="URDF file not found"):
        load_urdf(tmp_path / "missing.urdf", "tip")
    with pytest.raises(ValueError, match="not a file"):
        load_urdf(tmp_path, "tip")
    with pytest.raises(ValueError, match="neither UTF-8"):
        load_urdf(b"\xff\xfe<robot/>\xff", "tip")
    with pytest.raises(TypeError, match="expected a path, bytes or an XML string"):
        load_urdf(42, "tip")  # type: ignore[arg-type]


# ---------------------------------------------------------------------------------------------
# Robot methods
@pytest.mark.parametrize("batch", [(), (1,), (3, 1, 2), (0,)])
def test_robot_methods_accept_batch_dims(batch: tuple[int, ...], robots: dict[str, Robot]) -> None:
    robot = robots["stanford"]
    gen = torch.Generator().manual_seed(6)
    q = in_limits(robot, math.prod(batch), gen).reshape(batch + (6,))
    assert robot.fk(q).shape == batch + (4, 4)
    assert robot.position(q).shape == batch + (3,)
    assert robot.pose_features(q).shape == batch + (12,)
    assert robot.jacobian(q).shape == batch + (6, 6)
    if math.prod(batch):
        flat = robot.fk(q.reshape(-1, 6)).reshape(batch + (4, 4))
        torch.testing.assert_close(robot.fk(q), flat, rtol=0, atol=0)


def test_pose_features_layout_matches_fk(robots: dict[str, Robot]) -> None:
    robot = robots["panda"]
    q = in_limits(robot, 7, torch.Generator().manual_seed(7))
    t, f = robot.fk(q), robot.pose_features(q)
    assert torch.equal(f[:, 0:3], t[:, :3, 3])
    assert torch.equal(robot.position(q), t[:, :3, 3])
    for i in range(3):
        for j in range(3):
            assert torch.equal(f[:, 3 + 3 * i + j], t[:, i, j]), (i, j)


def _skew_to_vec(m: Tensor) -> Tensor:
    return torch.stack([m[..., 2, 1], m[..., 0, 2], m[..., 1, 0]], dim=-1)


@pytest.mark.parametrize("name", ["stanford", "panda"])
def test_jacobian_matches_finite_differences(name: str, robots: dict[str, Robot]) -> None:
    robot = robots[name]
    q = in_limits(robot, 4, torch.Generator().manual_seed(8))
    jac = robot.jacobian(q)
    assert jac.shape == (4, 6, robot.n_joints) and jac.dtype == F64
    h = 1e-6
    # central difference: truncation h²/6 · |d³f/dq³| plus rounding u·|f|/h; for a rigid chain
    # |d³p/dq³| ≤ the lever arm ≤ the reach and |d³R/dq³| ≤ 1, so with S = max(reach, 1):
    scale = max(float(robot.fk(q)[:, :3, 3].norm(dim=-1).max()), 1.0)
    fd_tol = numerics.MARGIN * (h**2 / 6 + numerics.unit_roundoff() / h) * scale
    for k in range(robot.n_joints):
        dq = torch.zeros_like(q)
        dq[:, k] = h
        tp, tm = robot.fk(q + dq), robot.fk(q - dq)
        v = (tp[:, :3, 3] - tm[:, :3, 3]) / (2 * h)
        omega = _skew_to_vec(
            (tp[:, :3, :3] - tm[:, :3, :3]) / (2 * h) @ robot.fk(q)[:, :3, :3].transpose(1, 2)
        )
        torch.testing.assert_close(jac[:, :3, k], v, rtol=0, atol=fd_tol)
        torch.testing.assert_close(jac[:, 3:, k], omega, rtol=0, atol=fd_tol)


def test_robot_input_validation_and_casting(robots: dict[str, Robot]) -> None:
    robot = robots["paper_6r"]
    with pytest.raises(ValueError, match=r"expected shape \(\.\.\., 6\)"):
        robot.fk(torch.zeros(5, dtype=F64))
    with pytest.raises(ValueError, match=r"expected shape \(\.\.\., 6\)"):
        robot.jacobian(torch.tensor(0.0, dtype=F64))
    with pytest.raises(ValueError, match="NaN"):
        robot.position(torch.full((2, 6), float("nan"), dtype=F64))
    with pytest.raises(ValueError, match="floating"):
        robot.fk(torch.zeros(6, dtype=torch.int64))
    q32 = torch.full((6,), 0.3, dtype=torch.float32)
    out = robot.fk(q32)
    assert out.dtype == F64
    torch.testing.assert_close(out, robot.fk(q32.to(F64)), rtol=0, atol=0)
    torch.testing.assert_close(
        robot.fk([0.3] * 6), robot.fk(torch.full((6,), 0.3, dtype=F64)), rtol=0, atol=0
    )


def test_robot_record(robots: dict[str, Robot]) -> None:
    robot = robots["stanford"]
    assert robot.n_joints == 6 and robot.dtype == F64
    assert "stanford" in repr(robot) and "RRPRRR" in repr(robot)
    with pytest.raises(dataclasses.FrozenInstanceError):
        robot.name = "x"  # type: ignore[misc]
    with pytest.raises(ValueError, match="upper > lower"):
        dataclasses.replace(robot, upper=robot.lower.clone())


def test_fk_is_differentiable(robots: dict[str, Robot]) -> None:
    robot = robots["paper_6r"]
    q = torch.full((2, 6), 0.4, dtype=F64, requires_grad=True)
    robot.position(q).sum().backward()
    assert q.grad is not None
    # autograd through fk against the analytic Jacobian: two evaluations of the chain's
    # derivative (7 links, lengths 6 x 0.2 m), summed over the 3 position rows
    tol = 3 * chain_tol(7, 1.2)
    torch.testing.assert_close(q.grad, robot.jacobian(q.detach())[:, :3].sum(1), rtol=0, atol=tol)
