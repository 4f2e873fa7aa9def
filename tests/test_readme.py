"""The README's measured tables are the benchmarks' own outputs (``scripts/update_readme.py``)."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_readme_tables_match_the_benchmark_outputs() -> None:
    r = subprocess.run(
        [sys.executable, str(ROOT / "scripts" / "update_readme.py"), "--check"],
        capture_output=True,
        text=True,
        cwd=ROOT,
    )
    assert r.returncode == 0, r.stderr + r.stdout


def test_a_stale_table_is_reported(tmp_path: Path) -> None:
    readme = (ROOT / "README.md").read_text(encoding="utf-8")
    marker = "<!-- end generated: core-fit -->"
    assert marker in readme
    stale = tmp_path / "README.md"
    stale.write_text(readme.replace(marker, "| 9 | 9 | 9 | 9 | 9 | 9 |\n" + marker), "utf-8")
    r = subprocess.run(
        [sys.executable, str(ROOT / "scripts" / "update_readme.py"), "--check", "--readme", stale],
        capture_output=True,
        text=True,
    )
    assert r.returncode == 1 and "core-fit" in r.stderr
