"""``scripts/bench_calibrated_ik.py --quick``: the IK table of issue 27 runs and reports what it
measured (the three calibrated model classes and the dense layer, timings and success)."""

from __future__ import annotations

import importlib.util
import json
import math
from pathlib import Path

import pytest

SCRIPT = Path(__file__).resolve().parent.parent / "scripts" / "bench_calibrated_ik.py"


def test_bench_calibrated_ik_quick(capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    spec = importlib.util.spec_from_file_location("bench_calibrated_ik", SCRIPT)
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    js = tmp_path / "ik.json"
    res = module.main(["--quick", "--json", str(js), "--txt", str(tmp_path / "ik.txt")])
    out = capsys.readouterr().out
    assert "DampedLeastSquaresIK" in out and "the small-batch rule" in out
    classes = {r["class"] for r in res["ik"]}
    assert classes == {"TensorTrainKBMap", "CompliantChain", "CompliantModel", "KBMapLayer"}
    for r in res["ik"]:
        assert r["one_target_ms"] > 0 and r["batch_s"] > 0
        assert 0.0 <= r["one_target_success"] <= 1.0 and 0.0 <= r["batch_success"] <= 1.0
    for r in res["kinematics"]:
        assert all(math.isfinite(r[k]) and r[k] > 0 for k in ("forward_us", "forward_jacobian_us"))
    assert [r["routed"] for r in res["route"]] == [True, True, True, False]
    assert json.loads(js.read_text())["quick"] is True
