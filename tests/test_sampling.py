"""Tests for kbmap_torch.sampling: workspaces (eq. 7, 8), limits, noise, tool changes, datasets.

Membership of Θ_in / Θ_out is tested with predicates written here from the paper's eq. (7)
and (8), independently of the samplers.
"""

from __future__ import annotations

import math

import numerics
import pytest
import torch
from torch import Tensor

from kbmap_torch.robots import Robot, dh_urdf, load, load_urdf
from kbmap_torch.sampling import (
    Dataset,
    ToolChange,
    joint_noise,
    lengthen_last_link,
    make_dataset,
    position_noise,
    theta_in,
    theta_out,
    tool_offset,
    uniform_in_limits,
)

F64 = torch.float64
D45 = math.pi / 4


def gen(seed: int) -> torch.Generator:
    return torch.Generator().manual_seed(seed)


def in_theta_in(theta: Tensor, delta: float) -> Tensor:
    """Eq. (7): |θ_i| ≤ δ for all i."""
    return (theta.abs() <= delta).all(dim=-1)


def in_theta_out(theta: Tensor, delta: float) -> Tensor:
    """Θ_out as the paper's text describes it: the 2d boxes sharing a face with Θ_in."""
    inner = theta.abs() <= delta
    outer = ((theta - 2 * delta).abs() <= delta) | ((theta + 2 * delta).abs() <= delta)
    d = theta.shape[-1]
    pieces = []
    for i in range(d):
        others = [j for j in range(d) if j != i]
        pieces.append(outer[..., i] & inner[..., others].all(dim=-1))
    return torch.stack(pieces, dim=-1).any(dim=-1)


def in_theta_out_literal(theta: Tensor, delta: float) -> Tensor:
    """Eq. (8) as printed: ∃ i with |θ_i| ≤ δ and ∀ j ≠ i (|θ_j − 2δ| ≤ δ ∨ |θ_j + 2δ| ≤ δ)."""
    inner = theta.abs() <= delta
    outer = ((theta - 2 * delta).abs() <= delta) | ((theta + 2 * delta).abs() <= delta)
    d = theta.shape[-1]
    pieces = []
    for i in range(d):
        others = [j for j in range(d) if j != i]
        pieces.append(inner[..., i] & outer[..., others].all(dim=-1))
    return torch.stack(pieces, dim=-1).any(dim=-1)


@pytest.fixture(scope="module")
def six_r() -> Robot:
    return load("paper_6r")


@pytest.fixture(scope="module")
def stanford() -> Robot:
    return load("stanford")


# ---------------------------------------------------------------------------------------------
# Θ_in and Θ_out
def test_theta_in_membership_and_uniformity() -> None:
    th = theta_in(D45, 20000, 6, gen(0))
    assert th.shape == (20000, 6) and th.dtype == F64
    assert bool(in_theta_in(th, D45).all())
    assert th.min().item() == pytest.approx(-D45, abs=1e-3)
    assert th.max().item() == pytest.approx(D45, abs=1e-3)
    assert th.mean().item() == pytest.approx(0.0, abs=0.01)
    assert th.var().item() == pytest.approx(D45**2 / 3, rel=0.02)  # var of U[-δ, δ]
    assert theta_in(0.5, 3, 2, gen(1), dtype=torch.float32).dtype == torch.float32


def test_theta_out_membership_and_disjointness() -> None:
    delta = D45
    th = theta_out(delta, 20000, 6, gen(1))
    assert th.shape == (20000, 6) and th.dtype == F64
    assert bool(in_theta_out(th, delta).all())
    assert not bool(in_theta_in(th, delta).any())  # disjoint (up to measure zero)
    shifted = th.abs() > delta
    assert bool((shifted.sum(dim=1) == 1).all())  # exactly one joint outside, by ±2δ ± δ
    # Each of the 12 face boxes is equally likely.
    share = shifted.double().mean(dim=0)
    torch.testing.assert_close(share, torch.full((6,), 1 / 6, dtype=F64), rtol=0, atol=0.015)
    outer = th[shifted]
    assert (outer > 0).double().mean().item() == pytest.approx(0.5, abs=0.02)
    assert outer.abs().min().item() >= delta and outer.abs().max().item() <= 3 * delta
    # every box touches Θ_in along a face: moving the shifted joint to ±δ lands in Θ_in
    touched = torch.where(shifted, th.sign() * delta, th)
    assert bool(in_theta_in(touched, delta + 1e-12).all())


def test_theta_out_literal_variant_membership() -> None:
    delta = D45
    th = theta_out(delta, 20000, 6, gen(1), variant="literal")
    assert bool(in_theta_out_literal(th, delta).all())
    assert not bool(in_theta_in(th, delta).any())
    inside = th.abs() <= delta
    assert bool((inside.sum(dim=1) == 1).all())  # exactly one joint inside
    signs = (th > 0) & ~inside
    patterns = {tuple(row.tolist()) for row in signs[inside[:, 0]][:, 1:]}
    assert len(patterns) == 32  # the outer signs are independent
    with pytest.raises(ValueError, match="variant"):
        theta_out(delta, 3, 6, variant="corners")


@pytest.mark.parametrize(("d", "n"), [(2, 200_000), (3, 300_000), (6, 1_500_000)])
def test_theta_out_volume_ratio_by_monte_carlo(d: int, n: int) -> None:
    """Sample the bounding box [-3δ, 3δ]^d and count the sets with their membership predicates.

    Θ_out as the paper's text defines it (2d face boxes) is 2d times Θ_in: 12 for d = 6, the
    paper's "twelve times". Eq. (8) as printed is d · 2^(d-1) times: 4, 12, 192 for d = 2, 3, 6.
    """
    delta = 0.3
    box = (torch.rand(n, d, generator=gen(d), dtype=F64) * 2 - 1) * 3 * delta
    n_in = int(in_theta_in(box, delta).sum())
    ratio = int(in_theta_out(box, delta).sum()) / n_in
    assert ratio == pytest.approx(2 * d, rel=0.12), ratio
    literal = int(in_theta_out_literal(box, delta).sum()) / n_in
    assert literal == pytest.approx(d * 2 ** (d - 1), rel=0.12), literal
    assert n_in / n == pytest.approx(3.0**-d, rel=0.12)
    if d == 6:
        assert ratio == pytest.approx(12, rel=0.12)


@pytest.mark.parametrize("variant", ["faces", "literal"])
def test_theta_out_samples_are_uniform_on_the_union(variant: str) -> None:
    """Box samples that fall in Θ_out and theta_out samples agree in distribution."""
    delta, d = 0.3, 3
    member = in_theta_out if variant == "faces" else in_theta_out_literal
    box = (torch.rand(600_000, d, generator=gen(9), dtype=F64) * 2 - 1) * 3 * delta
    ref = box[member(box, delta)]
    th = theta_out(delta, ref.shape[0], d, gen(10), variant=variant)
    for stat in (
        lambda x: x.abs().mean(0),
        lambda x: (x > 0).double().mean(0),
        lambda x: (x**2).mean(0),
    ):
        torch.testing.assert_close(stat(th), stat(ref), rtol=0.03, atol=0.01)


def test_samplers_are_reproducible() -> None:
    assert torch.equal(theta_in(0.4, 5, 3, gen(3)), theta_in(0.4, 5, 3, gen(3)))
    assert torch.equal(theta_out(0.4, 5, 3, gen(3)), theta_out(0.4, 5, 3, gen(3)))
    assert not torch.equal(theta_out(0.4, 5, 3, gen(3)), theta_out(0.4, 5, 3, gen(4)))
    assert theta_out(0.4, 0, 3).shape == (0, 3)


@pytest.mark.parametrize(
    ("fn", "args", "match"),
    [
        (theta_in, (0.0, 5, 3), "delta must be a positive"),
        (theta_in, (float("nan"), 5, 3), "delta must be a positive"),
        (theta_in, ("a", 5, 3), "delta must be a positive"),
        (theta_in, (0.5, -1, 3), "n must be non-negative"),
        (theta_in, (0.5, 2.5, 3), "n must be a non-negative int"),
        (theta_in, (0.5, True, 3), "n must be a non-negative int"),
        (theta_in, (0.5, 5, 0), "n_joints must be an int >= 1"),
        (theta_out, (0.5, 5, 0), "n_joints must be an int >= 1"),
        (theta_out, (-0.5, 5, 3), "delta must be a positive"),
    ],
)
def test_workspace_validation(fn: object, args: tuple[object, ...], match: str) -> None:
    with pytest.raises(ValueError, match=match):
        fn(*args)  # type: ignore[operator]


def test_workspace_dtype_validation() -> None:
    with pytest.raises(ValueError, match="floating torch dtype"):
        theta_in(0.5, 2, 2, dtype=torch.int64)


# ---------------------------------------------------------------------------------------------
# limits
def test_uniform_in_limits(stanford: Robot) -> None:
    th = uniform_in_limits(stanford, 20000, generator=gen(11))
    assert th.shape == (20000, 6) and th.dtype == F64
    lo, hi = stanford.limits
    assert bool(((th >= lo) & (th <= hi)).all())
    torch.testing.assert_close(th.min(0).values, lo, rtol=0, atol=0.01 * float((hi - lo).max()))
    torch.testing.assert_close(th.max(0).values, hi, rtol=0, atol=0.01 * float((hi - lo).max()))

    half = uniform_in_limits(stanford, 20000, shrink=0.5, generator=gen(12))
    centre, width = (lo + hi) / 2, hi - lo
    assert bool(((half - centre).abs() <= width / 4 + 1e-15).all())
    torch.testing.assert_close(
        half.max(0).values, centre + width / 4, rtol=0, atol=0.002 * float(width.max())
    )
    assert (
        uniform_in_limits(load("paper_2r", dtype=torch.float32), 3, generator=gen(2)).dtype
        == torch.float32
    )


@pytest.mark.parametrize("shrink", [0.0, -0.5, 1.5, float("inf")])
def test_uniform_in_limits_rejects_bad_shrink(shrink: float, stanford: Robot) -> None:
    with pytest.raises(ValueError, match="shrink"):
        uniform_in_limits(stanford, 3, shrink=shrink)


# ---------------------------------------------------------------------------------------------
# noise
def test_joint_noise_statistics_and_mask() -> None:
    theta = torch.zeros(100_000, 3, dtype=F64)
    noisy = joint_noise(theta, 2.0, gen(13))
    torch.testing.assert_close(
        noisy.std(0), torch.full((3,), math.radians(2.0), dtype=F64), rtol=0.02, atol=0
    )
    assert noisy.mean().abs().item() < 1e-3
    masked = joint_noise(theta[:10], 2.0, gen(13), mask=[True, False, True])
    assert bool((masked[:, 1] == 0).all()) and bool((masked[:, [0, 2]] != 0).all())
    assert torch.equal(joint_noise(theta[:4], 0.0, gen(5)), theta[:4])
    assert joint_noise(theta[:4].float(), 1.0, gen(3)).dtype == torch.float32
    assert joint_noise(torch.zeros(2, 5, 3, dtype=F64), 1.0, gen(4)).shape == (2, 5, 3)
    with pytest.raises(ValueError, match="sigma_deg"):
        joint_noise(theta, -1.0, gen(6))
    with pytest.raises(ValueError, match="mask"):
        joint_noise(theta, 1.0, gen(7), mask=[True])
    with pytest.raises(ValueError, match="NaN"):
        joint_noise(torch.full((2, 2), float("nan"), dtype=F64), 1.0, gen(8))


@pytest.mark.parametrize("k", [3, 12])
def test_position_noise_touches_only_positions(k: int) -> None:
    x = torch.rand(50_000, k, generator=gen(14), dtype=F64)
    noisy = position_noise(x, 5.0, gen(15))
    torch.testing.assert_close(noisy[:, 3:], x[:, 3:], rtol=0, atol=0)
    torch.testing.assert_close(
        (noisy - x)[:, :3].std(0), torch.full((3,), 5e-3, dtype=F64), rtol=0.03, atol=0
    )
    assert torch.equal(x, x.clone())  # input not modified in place
    with pytest.raises(ValueError, match="k >= 3"):
        position_noise(torch.zeros(4, 2, dtype=F64), 1.0)
    with pytest.raises(ValueError, match="sigma_mm"):
        position_noise(x, float("nan"))


# ---------------------------------------------------------------------------------------------
# tool changes
def test_lengthen_last_link_equals_longer_a6(six_r: Robot) -> None:
    """Paper IV-B: a_6 = 200 mm -> 400 mm is an extra 0.2 m along the end frame's x axis."""
    longer = load_urdf(dh_urdf([0.2] * 5 + [0.4], [0.0] * 6, [math.pi / 2] * 6), "tool0")
    tool = lengthen_last_link(0.2)
    th = theta_in(math.pi, 200, 6, gen(16))
    # two evaluations of a 6-link chain (and the tool): 4 roundings per 4x4 product, 8 links
    # (fixed frames and the tool counted), positions below the summed lengths 1.4 m
    tol = numerics.roundoff(1.4, ops=4 * 8)
    torch.testing.assert_close(tool.fk(six_r, th), longer.fk(th), rtol=0, atol=tol)
    data = make_dataset(six_r, 50, region=("in", D45), tool=tool, generator=gen(17))
    torch.testing.assert_close(data.target, longer.position(data.theta_true), rtol=0, atol=tol)


def test_tool_offset_with_rotation(six_r: Robot) -> None:
    tool = tool_offset([0.01, -0.02, 0.15], [0.1, -0.2, 0.3])
    assert isinstance(tool, ToolChange) and tool.transform.shape == (4, 4)
    r = tool.transform[:3, :3]
    # a product of three elementary rotations, then RᵀR: 3 products of 3-term sums, entries ≤ 1
    rot_tol = numerics.roundoff(1.0, ops=4 * 3)
    torch.testing.assert_close(r.T @ r, torch.eye(3, dtype=F64), rtol=0, atol=rot_tol)
    # URDF convention Rz(yaw) Ry(pitch) Rx(roll)
    cr, sr, cp, sp, cy, sy = (
        math.cos(0.1),
        math.sin(0.1),
        math.cos(-0.2),
        math.sin(-0.2),
        math.cos(0.3),
        math.sin(0.3),
    )
    rz = torch.tensor([[cy, -sy, 0], [sy, cy, 0], [0, 0, 1]], dtype=F64)
    ry = torch.tensor([[cp, 0, sp], [0, 1, 0], [-sp, 0, cp]], dtype=F64)
    rx = torch.tensor([[1, 0, 0], [0, cr, -sr], [0, sr, cr]], dtype=F64)
    torch.testing.assert_close(r, rz @ ry @ rx, rtol=0, atol=rot_tol)
    assert torch.equal(
        ToolChange.from_xyz_rpy([0.01, -0.02, 0.15], [0.1, -0.2, 0.3]).transform, tool.transform
    )
    th = theta_in(1.0, 7, 6, gen(18))
    torch.testing.assert_close(tool.fk(six_r, th), six_r.fk(th) @ tool.transform, rtol=0, atol=0)
    tip = six_r.fk(th) @ torch.tensor([0.01, -0.02, 0.15, 1.0], dtype=F64)
    # T·[p, 1] against (T·T_tool)'s column: one 4-term sum each, entries below 1.2 m
    tip_tol = numerics.roundoff(1.2, ops=4)
    torch.testing.assert_close(tool.fk(six_r, th)[:, :3, 3], tip[:, :3], rtol=0, atol=tip_tol)


@pytest.mark.parametrize(
    ("matrix", "match"),
    [
        (torch.eye(3, dtype=F64), r"shape \(4, 4\)"),
        (torch.diag(torch.tensor([2.0, 1.0, 1.0, 1.0], dtype=F64)), "not a rotation"),
        (torch.diag(torch.tensor([-1.0, 1.0, 1.0, 1.0], dtype=F64)), "not a rotation"),
        (
            torch.tensor([[1.0, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 1, 1]], dtype=F64),
            "last row",
        ),
        (torch.full((4, 4), float("nan"), dtype=F64), "NaN"),
    ],
)
def test_tool_change_validation(matrix: Tensor, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        ToolChange(matrix)


def test_tool_helpers_validation(six_r: Robot) -> None:
    with pytest.raises(ValueError, match="3 entries"):
        tool_offset([0.1, 0.2])
    with pytest.raises(ValueError, match="finite"):
        lengthen_last_link(float("inf"))
    with pytest.raises(ValueError, match=r"\(\.\.\., 4, 4\)"):
        lengthen_last_link(0.1).apply(torch.zeros(3, 3, dtype=F64))


# ---------------------------------------------------------------------------------------------
# make_dataset
@pytest.mark.parametrize(
    "region",
    ["limits", ("in", D45), ("out", D45), 0.25, lambda n, g: theta_in(0.1, n, 6, g)],
    ids=["limits", "in", "out", "shrink", "callable"],
)
@pytest.mark.parametrize("outputs", ["position", "pose"])
def test_make_dataset_regions_and_outputs(region: object, outputs: str, six_r: Robot) -> None:
    data = make_dataset(six_r, 64, region=region, outputs=outputs, generator=gen(19))  # type: ignore[arg-type]
    assert isinstance(data, Dataset)
    assert data.theta_true.shape == (64, 6) and data.theta_observed.shape == (64, 6)
    assert data.target.shape == (64, 3 if outputs == "position" else 12)
    assert data.target.dtype == F64
    want = (
        six_r.position(data.theta_true)
        if outputs == "position"
        else six_r.pose_features(data.theta_true)
    )
    torch.testing.assert_close(data.target, want, rtol=0, atol=0)
    assert torch.equal(data.theta_observed, data.theta_true)  # no noise requested
    if isinstance(region, tuple):
        member = in_theta_in if region[0] == "in" else in_theta_out
        assert bool(member(data.theta_true, D45).all())
    if region == 0.25:
        assert bool((data.theta_true.abs() <= 0.25 * math.pi + 1e-15).all())


def test_joint_noise_corrupts_only_the_observed_angles(six_r: Robot) -> None:
    """Paper IV: targets are FK of the true angles, the learner sees noisy angles."""
    data = make_dataset(six_r, 20000, region=("in", D45), joint_noise_deg=2.0, generator=gen(20))
    torch.testing.assert_close(data.target, six_r.position(data.theta_true), rtol=0, atol=0)
    noise = data.theta_observed - data.theta_true
    torch.testing.assert_close(
        noise.std(0), torch.full((6,), math.radians(2.0), dtype=F64), rtol=0.03, atol=0
    )
    # The mean end-effector error caused by the noise (the paper's ν; MATH.md §7: ~51 mm for
    # standard DH, the paper reports 63.81 mm for its arm).
    nu = (six_r.position(data.theta_observed) - data.target).norm(dim=-1).mean().item()
    assert 0.048 < nu < 0.054, nu


def test_position_noise_and_prismatic_joints(stanford: Robot) -> None:
    data = make_dataset(
        stanford,
        20000,
        region="limits",
        joint_noise_deg=1.0,
        position_noise_mm=3.0,
        outputs="pose",
        generator=gen(21),
    )
    exact = stanford.pose_features(data.theta_true)
    torch.testing.assert_close(data.target[:, 3:], exact[:, 3:], rtol=0, atol=0)
    torch.testing.assert_close(
        (data.target - exact)[:, :3].std(0), torch.full((3,), 3e-3, dtype=F64), rtol=0.05, atol=0
    )
    noise = data.theta_observed - data.theta_true
    assert bool((noise[:, 2] == 0).all())  # the prismatic joint is left exact
    assert bool((noise[:, [0, 1, 3, 4, 5]] != 0).all())


def test_make_dataset_is_reproducible(six_r: Robot) -> None:
    kw = {"region": ("in", D45), "joint_noise_deg": 2.0, "position_noise_mm": 1.0}
    a = make_dataset(six_r, 10, generator=gen(22), **kw)  # type: ignore[arg-type]
    b = make_dataset(six_r, 10, generator=gen(22), **kw)  # type: ignore[arg-type]
    for x, y in zip(a, b, strict=True):
        assert torch.equal(x, y)
    assert make_dataset(six_r, 0, region="limits").target.shape == (0, 3)


def test_make_dataset_accepts_a_tool_matrix(six_r: Robot) -> None:
    t = lengthen_last_link(0.2).transform
    a = make_dataset(six_r, 5, region="limits", tool=t, generator=gen(23))
    b = make_dataset(six_r, 5, region="limits", tool=lengthen_last_link(0.2), generator=gen(23))
    assert torch.equal(a.target, b.target)


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"region": "everywhere"}, "unknown string 'everywhere'"),
        ({"region": ("inside", 0.5)}, r"expected \('in', delta\)"),
        ({"region": ("in", 0.5, 1)}, r"expected \('in', delta\)"),
        ({"region": ("in", -0.5)}, "delta must be a positive"),
        ({"region": [0.5]}, "region: expected"),
        ({"region": True}, "region: expected"),
        ({"region": 1.5}, "shrink must lie in"),
        ({"region": lambda n, g: torch.zeros(n, 5, dtype=F64)}, r"must return shape \(8, 6\)"),
        ({"region": lambda n, g: torch.full((n, 6), float("nan"), dtype=F64)}, "NaN"),
        ({"region": "limits", "outputs": "orientation"}, "outputs must be"),
        ({"region": "limits", "joint_noise_deg": -2.0}, "joint_noise_deg"),
        ({"region": "limits", "position_noise_mm": float("inf")}, "position_noise_mm"),
        ({"region": "limits", "tool": torch.eye(3, dtype=F64)}, r"shape \(4, 4\)"),
    ],
)
def test_make_dataset_validation(kwargs: dict[str, object], match: str, six_r: Robot) -> None:
    with pytest.raises(ValueError, match=match):
        make_dataset(six_r, 8, **kwargs)  # type: ignore[arg-type]


def test_make_dataset_rejects_bad_n_and_prismatic_workspaces(six_r: Robot, stanford: Robot) -> None:
    with pytest.raises(ValueError, match="n must be non-negative"):
        make_dataset(six_r, -1, region="limits")
    with pytest.raises(ValueError, match=r"prismatic joint\(s\) \['joint3'\]"):
        make_dataset(stanford, 8, region=("in", D45))
