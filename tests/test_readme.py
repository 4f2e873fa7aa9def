"""The measured tables of README.md and docs/benchmarks.md are the benchmarks' own outputs.

``scripts/update_readme.py --check`` rebuilds every generated block of both files from the JSON
in ``docs/benchmarks/`` and fails on any difference; the negative tests below run it on stale
copies of the two files, so the check cannot pass vacuously.
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SCRIPT = ROOT / "scripts" / "update_readme.py"
README = ROOT / "README.md"
BENCHMARKS = ROOT / "docs" / "benchmarks.md"


def _check(
    readme: Path = README, benchmarks: Path = BENCHMARKS
) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [
            sys.executable,
            str(SCRIPT),
            "--check",
            "--readme",
            str(readme),
            "--benchmarks",
            str(benchmarks),
        ],
        capture_output=True,
        text=True,
        cwd=ROOT,
    )


def _copies(tmp_path: Path) -> tuple[Path, Path]:
    readme, bench = tmp_path / "README.md", tmp_path / "benchmarks.md"
    readme.write_text(README.read_text(encoding="utf-8"), encoding="utf-8")
    bench.write_text(BENCHMARKS.read_text(encoding="utf-8"), encoding="utf-8")
    return readme, bench


def _end(name: str) -> str:
    return f"<!-- end generated: {name} -->"


def test_both_files_match_the_benchmark_outputs() -> None:
    r = _check()
    assert r.returncode == 0, r.stderr + r.stdout


def test_the_readme_is_the_front_door() -> None:
    """At most 250 lines; its one generated block is the targets table, the rest is on the
    benchmarks page."""
    readme = README.read_text(encoding="utf-8")
    assert len(readme.splitlines()) <= 250
    assert readme.count("<!-- generated: ") == 1 and _end("targets") in readme
    bench = BENCHMARKS.read_text(encoding="utf-8")
    for name in ("exactness", "core-latency", "ik-batch", "ik-latency", "online", "franka"):
        assert _end(name) in bench, name


@pytest.mark.parametrize(
    ("which", "block"), [("benchmarks", "core-fit"), ("benchmarks", "tiago"), ("readme", "targets")]
)
def test_a_stale_table_is_reported_with_its_file(tmp_path: Path, which: str, block: str) -> None:
    readme, bench = _copies(tmp_path)
    path = readme if which == "readme" else bench
    text = path.read_text(encoding="utf-8")
    assert _end(block) in text
    path.write_text(text.replace(_end(block), "| 9 | 9 | 9 | 9 | 9 | 9 |\n" + _end(block)), "utf-8")
    r = _check(readme, bench)
    label = "README.md" if which == "readme" else "docs/benchmarks.md"
    assert r.returncode == 1 and f"{label}: {block}" in r.stderr, r.stderr


def test_a_block_in_neither_file_is_reported(tmp_path: Path) -> None:
    readme, bench = _copies(tmp_path)
    text = bench.read_text(encoding="utf-8")
    start = text.index("<!-- generated: core-fit ")
    end = text.index(_end("core-fit")) + len(_end("core-fit"))
    bench.write_text(text[:start] + text[end:], encoding="utf-8")
    r = _check(readme, bench)
    assert r.returncode != 0 and "no generated block for ['core-fit']" in r.stderr, r.stderr


def test_an_unknown_or_unterminated_block_is_reported(tmp_path: Path) -> None:
    readme, bench = _copies(tmp_path)
    text = readme.read_text(encoding="utf-8")
    unknown = "<!-- generated: no-such (scripts/update_readme.py; do not edit) -->\n"
    readme.write_text(text + "\n" + unknown + _end("no-such") + "\n", encoding="utf-8")
    r = _check(readme, bench)
    assert r.returncode != 0 and "unknown generated block 'no-such'" in r.stderr, r.stderr
    readme.write_text(text.replace(_end("targets"), ""), encoding="utf-8")
    r = _check(readme, bench)
    assert r.returncode != 0 and "without its end marker" in r.stderr, r.stderr
