"""scripts/mutation.py's sampling and interval (the mutation run itself is `make mutation`)."""

from __future__ import annotations

import importlib.util
import math
import subprocess
import sys
from pathlib import Path

import pytest

SCRIPT = Path(__file__).resolve().parent.parent / "scripts" / "mutation.py"


def _script():
    spec = importlib.util.spec_from_file_location("mutation_script", SCRIPT)
    assert spec is not None and spec.loader is not None
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_wilson_interval_matches_the_closed_form() -> None:
    wilson = _script().wilson
    # k = 0: [0, z^2 / (n + z^2)]
    lo, hi = wilson(0, 10)
    assert lo == 0.0 and hi == pytest.approx(1.96**2 / (10 + 1.96**2))
    # k = n: [n / (n + z^2), 1]
    lo, hi = wilson(40, 40)
    assert hi == 1.0 and lo == pytest.approx(40 / (40 + 1.96**2))
    # a textbook value: 8 / 10 -> (0.490, 0.943)
    lo, hi = wilson(8, 10)
    assert (round(lo, 3), round(hi, 3)) == (0.49, 0.943)
    # symmetric: k <-> n - k
    lo2, hi2 = wilson(2, 10)
    assert lo2 == pytest.approx(1 - hi) and hi2 == pytest.approx(1 - lo)
    # it contains the estimate and narrows like 1 / sqrt(n)
    w = [wilson(int(0.8 * n), n) for n in (50, 200, 800)]
    assert all(a < 0.8 < b for a, b in w)
    widths = [b - a for a, b in w]
    assert widths[0] / widths[1] == pytest.approx(2.0, rel=0.05)
    assert math.isclose(widths[1] / widths[2], 2.0, rel_tol=0.05)


def test_sample_is_fixed_per_module_and_seed() -> None:
    draw = _script().draw_sample
    names = {
        "a.py": [f"a.x_f__mutmut_{i}" for i in range(1, 101)],
        "b.py": [f"b.x_g__mutmut_{i}" for i in range(1, 6)],
        "c.py": [],
    }
    s = draw(names, 10, 0)
    a = [n for n in s if n.startswith("a.")]
    b = [n for n in s if n.startswith("b.")]
    assert len(a) == 10 and len(set(a)) == 10 and set(a) <= set(names["a.py"])
    assert b == sorted(names["b.py"])  # a module smaller than the sample: all of it
    assert len(s) == 15
    # the same for the same seed, whatever the input order; another seed, another sample
    shuffled = {k: v[::-1] for k, v in reversed(list(names.items()))}
    assert draw(shuffled, 10, 0) == s
    assert draw(names, 10, 1) != s
    # a module's sample does not depend on the other modules
    assert [n for n in draw({"a.py": names["a.py"]}, 10, 0)] == a


def test_list_names_every_group() -> None:
    out = subprocess.run(
        [sys.executable, str(SCRIPT), "--list"], capture_output=True, text=True, check=True
    ).stdout
    groups = [line.split(":")[0] for line in out.splitlines()]
    assert groups == ["pose", "basis", "fit", "layer", "online", "ik", "calibration"]
    bad = subprocess.run(
        [sys.executable, str(SCRIPT), "--sample", "0"], capture_output=True, text=True
    )
    assert bad.returncode != 0 and "--sample must be >= 1, got 0" in bad.stderr
