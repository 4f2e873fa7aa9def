"""Issue 13, the modules: devices, dtypes, the validation switch, the layout in the state dict,
sizes and parameter ranges refused before allocation, the TT fit's honesty, the CLI's errors.

Each test failed before the change it tests.
"""

from __future__ import annotations

import math
import warnings

import pytest
import torch

from kbmap_torch import KBMapLayer
from kbmap_torch.tensor_train import TensorTrainKBMap

F64 = torch.float64
META = torch.device("meta")


# --------------------------------------------------------------------------------- devices
@pytest.mark.parametrize("cls", [KBMapLayer, TensorTrainKBMap])
def test_modules_take_device_like_nn_linear(cls) -> None:
    m = cls("RRP", 3, dtype=torch.float32, device="meta")
    assert m.device == META and m.dtype == torch.float32
    assert all(p.device == META for p in m.parameters())
    assert all(b.device == META for b in m.buffers())
    out = m(torch.zeros(4, 3, device=META))
    assert out.device == META and out.shape == (4, 3) and out.dtype == torch.float32
    assert m.jacobian(torch.zeros(2, 3, device=META)).shape == (2, 3, 3)
    cpu = cls("RRP", 3, dtype=F64, device=torch.device("cpu"))
    assert cpu.device == torch.device("cpu") and cpu.dtype == F64


def test_meta_layer_allocates_nothing_and_pose_has_shape() -> None:
    layer = KBMapLayer("RRRRRR", 12, device="meta")
    assert layer.pose(torch.zeros(3, 6, device=META)).shape == (3, 4, 4)


# --------------------------------------------------------------------------------- validation switch
@pytest.mark.parametrize("cls", [KBMapLayer, TensorTrainKBMap])
def test_validate_switch_and_same_behaviour_eager_and_compiled(cls) -> None:
    bad = torch.tensor([[0.1, math.nan]], dtype=F64)
    checked = cls("RR", 3, dtype=F64)
    assert checked.validate is True
    with pytest.raises(ValueError, match="NaN"):
        checked(bad)
    compiled = torch.compile(checked, backend="eager")
    with pytest.raises(ValueError, match="NaN"):
        compiled(bad)  # compiled code refuses NaN too (it used to return NaN silently)
    fast = cls("RR", 3, dtype=F64, validate=False)
    assert bool(torch.isnan(fast(bad)).any())
    assert bool(torch.isnan(torch.compile(fast, backend="eager")(bad)).any())
    good = torch.rand(5, 2, generator=torch.Generator().manual_seed(54), dtype=F64)
    torch.testing.assert_close(compiled(good), checked(good))


def test_validate_false_forward_makes_no_host_sync(monkeypatch) -> None:
    layer = KBMapLayer("RRR", 3, dtype=F64, validate=False)
    theta = torch.rand(8, 3, generator=torch.Generator().manual_seed(60), dtype=F64)

    def no_sync(self, *a, **k):
        raise AssertionError("host sync in the forward pass")

    monkeypatch.setattr(torch.Tensor, "__bool__", no_sync)
    monkeypatch.setattr(torch.Tensor, "item", no_sync)
    layer(theta)
    layer.forward_and_jacobian(theta)


def test_validate_is_in_the_config_but_not_the_layout() -> None:
    layer = KBMapLayer("RR", 3, validate=False)
    assert "validate" not in layer.get_config()
    layer.validate = True
    with pytest.raises(ValueError, match="NaN"):
        layer(torch.tensor([[math.nan, 0.0]]))


# --------------------------------------------------------------------------------- state dict
def test_state_dict_carries_the_layout_and_refuses_a_mismatch() -> None:
    spline = KBMapLayer("RR", 3, dtype=F64)
    bezier = KBMapLayer("RR", 3, basis="bezier", dtype=F64)
    sd = spline.state_dict()
    assert sd["_extra_state"]["basis"] == "spline"
    with pytest.raises(ValueError, match=r"basis: file 'spline', this module 'bezier'"):
        bezier.load_state_dict(sd)
    other_alpha = KBMapLayer("RR", 3, basis="bezier", alpha=1.0, dtype=F64)
    with pytest.raises(ValueError, match="alpha"):
        other_alpha.load_state_dict(bezier.state_dict())
    p1 = KBMapLayer("RP", 3, prismatic_limits=[(0.0, 1.0)])
    p2 = KBMapLayer("RP", 3, prismatic_limits=[(0.0, 2.0)])
    with pytest.raises(ValueError, match="prismatic_limits"):
        p2.load_state_dict(p1.state_dict())
    twin = KBMapLayer("RR", 3, dtype=torch.float32)
    twin.load_state_dict(sd)  # same layout: loads (and casts)
    torch.testing.assert_close(twin.control_net, spline.control_net.float())


def test_tensor_train_state_dict_carries_the_layout() -> None:
    a = TensorTrainKBMap("RP", 3, rank=2, prismatic_limits=[(0.0, 1.0)], dtype=F64)
    b = TensorTrainKBMap("RP", 3, rank=2, prismatic_limits=[(-1.0, 1.0)], dtype=F64)
    with pytest.raises(ValueError, match="prismatic_limits"):
        b.load_state_dict(a.state_dict())


# --------------------------------------------------------------------------------- dtypes
@pytest.mark.parametrize("dtype", [torch.float16, torch.bfloat16])
@pytest.mark.parametrize("cls", [KBMapLayer, TensorTrainKBMap])
def test_half_precision_is_refused_clearly(cls, dtype) -> None:
    with pytest.raises(ValueError, match=r"float16|bfloat16.*float32"):
        cls("RR", 12, dtype=dtype)
    m = cls("RR", 12, dtype=torch.float32)
    with pytest.raises(ValueError, match="float32"):
        m.to(dtype)
    assert m.dtype == torch.float32  # refused before anything was converted
    with pytest.raises(ValueError, match="float32"):
        m.half()


# --------------------------------------------------------------------------------- sizes
def test_dense_layer_too_large_is_refused_before_allocating() -> None:
    with pytest.raises(ValueError, match=r"41\.8 GB.*TensorTrainKBMap"):
        KBMapLayer("R" * 20, 3)
    with pytest.raises(ValueError, match=r"1\.55 GB.*TensorTrainKBMap"):
        KBMapLayer("R" * 17, 3)
    KBMapLayer("R" * 10, 3)  # 59049 x 3: fine


def test_fit_exact_refuses_a_feature_matrix_too_large(monkeypatch) -> None:
    monkeypatch.setenv("KBMAP_MAX_DENSE_BYTES", str(10_000_000))
    layer = KBMapLayer("R" * 8, 3)  # N = 6561
    theta = torch.zeros(400, 8)  # 400 x 6561 float64 = 21 MB > 10 MB
    with pytest.raises(ValueError, match=r"feature matrix.*21 MB"):
        layer.fit_exact(theta, torch.zeros(400, 3))


# --------------------------------------------------------------------------------- parameter ranges
@pytest.mark.parametrize("alpha", [1e-8, 1e-4, math.pi - 1e-6])
def test_unusable_bezier_alpha_is_refused(alpha: float) -> None:
    with pytest.raises(ValueError, match=r"alpha.*condition number"):
        KBMapLayer("RR", 3, basis="bezier", alpha=alpha)
    KBMapLayer("RR", 3, basis="spline", alpha=alpha)  # ignored by the spline


def test_unusable_prismatic_range_is_refused() -> None:
    with pytest.raises(ValueError, match="prismatic_limits"):
        KBMapLayer("P", 3, prismatic="quadratic", prismatic_limits=[(-1e308, 1e308)])
    with pytest.raises(ValueError, match="prismatic_limits"):
        KBMapLayer("P", 3, prismatic_limits=[(1e9, 1e9 + 1e-3)])


def test_prismatic_value_far_outside_the_limits_is_refused_in_forward() -> None:
    layer = KBMapLayer("RP", 3, prismatic="quadratic", dtype=F64)
    with pytest.raises(ValueError, match=r"theta\[\.\.\., 1\].*prismatic limits"):
        layer(torch.tensor([[0.0, 1e200]], dtype=F64))
    layer(torch.tensor([[0.0, 50.0]], dtype=F64))  # extrapolation is allowed


# --------------------------------------------------------------------------------- tensor train fit
@pytest.mark.parametrize("n", [1, 10])
def test_tt_fit_from_too_few_samples_warns_and_reports_underdetermined(n: int) -> None:
    from kbmap_torch.fit import UnderdeterminedFitWarning
    from kbmap_torch.robots import load

    robot = load("paper_6r")
    theta = torch.rand(n, 6, generator=torch.Generator().manual_seed(166), dtype=F64)
    tt = TensorTrainKBMap("RRRRRR", 3, rank=3, dtype=F64)
    with pytest.warns(UnderdeterminedFitWarning, match=f"{n} samples"):
        report = tt.fit(theta, robot.position(theta))
    assert report.underdetermined
    assert "UNDERDETERMINED" in str(report)


def test_tt_fit_with_all_zero_targets() -> None:
    tt = TensorTrainKBMap("RR", 3, rank=2, dtype=F64)
    theta = torch.rand(200, 2, generator=torch.Generator().manual_seed(176), dtype=F64)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        report = tt.fit(theta, torch.zeros(200, 3, dtype=F64))
    assert float(tt(theta).abs().max()) == 0.0
    assert report.train_rmse == 0.0


def test_tt_from_robot_with_a_wrong_tool_shape() -> None:
    from kbmap_torch.robots import load

    robot = load("paper_6r")
    with pytest.raises(ValueError, match=r"tool.*\(3,\).*\(2,\)"):
        TensorTrainKBMap.from_robot(robot, "position", tool=torch.zeros(2))
    with pytest.raises(ValueError, match=r"tool"):
        TensorTrainKBMap.from_robot(robot, "points", tool=torch.zeros(4, 2))


# --------------------------------------------------------------------------------- CLI
def _one_error(capsys, argv, pattern: str) -> None:
    import re

    from kbmap_torch.cli import main

    rc = main([str(a) for a in argv])
    err = capsys.readouterr().err
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert rc == 1, err
    assert len(lines) == 1 and lines[0].startswith("kbmap: error: "), err
    assert re.search(pattern, lines[0]), lines[0]


def test_cli_fit_refuses_an_output_that_is_an_input(tmp_path, capsys) -> None:
    from kbmap_torch.data_files import write_data

    data = tmp_path / "d.csv"
    theta = torch.rand(40, 2, generator=torch.Generator().manual_seed(212), dtype=F64)
    write_data(
        data, theta, torch.rand(40, 3, generator=torch.Generator().manual_seed(213), dtype=F64)
    )
    before = data.read_bytes()
    _one_error(
        capsys,
        ["fit", "--data", data, "--joint-types", "RR", "-o", data],
        r"--output .*d\.csv' is also an input \(--data '",
    )
    link = tmp_path / "link.csv"
    link.symlink_to(data)
    _one_error(
        capsys,
        ["fit", "--data", data, "--joint-types", "RR", "-o", link],
        r"is also an input \(--data '",
    )
    assert data.read_bytes() == before
    urdf = tmp_path / "arm.urdf"
    from kbmap_torch.robots import dh_urdf

    urdf.write_text(dh_urdf([0.1, 0.1], [0.0, 0.0], [0.0, 0.0]))
    _one_error(capsys, ["fit", "--urdf", urdf, "--end-link", "tool0", "-o", urdf], r"\(--urdf '")


def test_cli_fit_on_a_14_joint_urdf_refuses_early(tmp_path, capsys, monkeypatch) -> None:
    from kbmap_torch.cli import fit as cli_fit
    from kbmap_torch.robots import dh_urdf

    urdf = tmp_path / "long.urdf"
    urdf.write_text(dh_urdf([0.1] * 14, [0.0] * 14, [math.pi / 2] * 14))

    def never(*args, **kwargs):  # refused before drawing millions of samples (not a timing)
        raise AssertionError("sample_targets was called")

    monkeypatch.setattr(cli_fit, "sample_targets", never)
    _one_error(
        capsys,
        ["fit", "--urdf", urdf, "--end-link", "tool0", "-o", tmp_path / "m.pt"],
        r"feature matrix.*TB.*TensorTrainKBMap",
    )
    assert not (tmp_path / "m.pt").exists()


def test_cli_turns_any_error_into_one_line(monkeypatch, capsys) -> None:
    from kbmap_torch import cli

    def boom(args):
        raise RuntimeError("deep failure\nwith a second line")

    parser = cli.build_parser
    monkeypatch.setattr(
        cli,
        "build_parser",
        lambda: _with_func(parser(), "robots", boom),
    )
    _one_error(capsys, ["robots"], r"RuntimeError: deep failure with a second line")
    for exc in (MemoryError(), KeyError("x"), FloatingPointError("overflow"), AssertionError()):

        def raise_it(args, exc=exc):
            raise exc

        monkeypatch.setattr(
            cli, "build_parser", lambda f=raise_it: _with_func(parser(), "robots", f)
        )
        _one_error(capsys, ["robots"], type(exc).__name__)


def _with_func(parser, command: str, func):
    import argparse

    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            action.choices[command].set_defaults(func=func)
    return parser


# --------------------------------------------------------------------------------- check_device
@pytest.mark.parametrize("device", ["cpu", "meta"])
def test_check_device_script(device: str) -> None:
    import subprocess
    import sys
    from pathlib import Path

    script = Path(__file__).resolve().parents[1] / "scripts" / "check_device.py"
    proc = subprocess.run(
        [sys.executable, str(script), "--device", device, "--quick"],
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert proc.returncode == 0, proc.stdout + proc.stderr
    rows = [ln for ln in proc.stdout.splitlines() if ln.strip().startswith(device)]
    assert len(rows) >= 16 and all(
        ln.split()[-1] in ("PASS", "SKIP") or "SKIP" in ln for ln in rows
    )
    assert "0 failed" in proc.stdout
    if device == "cpu":
        assert sum("PASS" in ln for ln in rows) == 18  # every check ran, for float32 and float64


@pytest.mark.parametrize("cls", [KBMapLayer, TensorTrainKBMap])
def test_export_still_works_with_validation_on(cls) -> None:
    model = cls("RRP", 3, dtype=F64)
    theta = torch.rand(4, 3, generator=torch.Generator().manual_seed(313), dtype=F64)
    program = torch.export.export(model, (theta,))
    assert torch.equal(program.module()(theta), model(theta))


def test_cli_refuses_a_seed_outside_the_generator_range(tmp_path, capsys) -> None:
    _one_error(
        capsys,
        ["fit", "--robot", "paper_2r", "--seed", 2**70, "-o", tmp_path / "m.pt"],
        r"seed must be an int in \[0, 2\*\*64\), got 1180591620717411303424",
    )
