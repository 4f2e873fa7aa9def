"""Smoke tests: the benchmark scripts run in --quick mode and print what they measured."""

from __future__ import annotations

import importlib.util
import math
from pathlib import Path
from types import ModuleType

import pytest

SCRIPTS = Path(__file__).resolve().parent.parent / "scripts"


def load_script(name: str) -> ModuleType:
    spec = importlib.util.spec_from_file_location(name, SCRIPTS / f"{name}.py")
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_bench_core_quick(capsys: pytest.CaptureFixture[str]) -> None:
    result = load_script("bench_core").main(["--quick"])
    out = capsys.readouterr().out
    assert "pytorch-kinematics" in out and "fit_exact" in out
    rows = result["throughput"]
    assert {r["model"] for r in rows} >= {"KB-Map position", "KB-Map pose", "TT-KB-Map pose"}
    assert all(
        r["ours_per_s"] > 0 and r["pk_per_s"] > 0 and math.isfinite(r["ratio"]) for r in rows
    )


def test_bench_exactness_quick(capsys: pytest.CaptureFixture[str]) -> None:
    rows = load_script("bench_exactness").main(["--quick"])
    assert "whole joint range" in capsys.readouterr().out
    assert {r["arm"] for r in rows if r["model"] == "dense KB-Map"} >= {
        "paper_6r",
        "ur5",
        "stanford",
    }
    for r in rows:  # the claim the README makes: exact over the whole joint range
        assert r["max_pos_m"] < 1e-8, r


def test_bench_calibration_quick(capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    # the TIAGo protocol (reported on its confirmation sessions) is covered by test_tiago.py
    argv = ["--quick", "--no-tiago-protocol", "--json", str(tmp_path / "c.json")]
    res = load_script("bench_calibration").main(argv)
    out = capsys.readouterr().out
    assert "Franka FR3" in out and "registration" in out
    names = [c["name"] for c in res["franka"]["candidates"]]
    assert names == ["registration", "joint offsets"]
    reg, off = res["franka"]["candidates"]
    assert off["position_rmse_mm"] < reg["position_rmse_mm"]
    assert (tmp_path / "c.json").exists()
    # what the benchmark measured is printed: region splits, bound, deviation, planning
    for text in ("region split", "error bound (0.95): coverage", "uniform", "=== planning"):
        assert text in out, text
    split = res["region_splits"][0]
    assert 0.0 <= split["bound"]["coverage"] <= 1.0 and split["chosen"] in split["held_out"]
    row = res["planning"]["rows"][0]
    assert row["k"] == 12 and math.isfinite(row["i_optimal_mm"])
