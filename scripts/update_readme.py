#!/usr/bin/env python
"""Regenerate the measured tables of README.md and docs/benchmarks.md from the benchmarks' JSON.

Every measured table sits between two markers::

    <!-- generated: NAME (scripts/update_readme.py; do not edit) -->
    ...
    <!-- end generated: NAME -->

and is rebuilt here from the JSON a benchmark wrote into ``docs/benchmarks/`` (``--json``), with
the benchmark's own formatter where it has one. The README keeps one headline block (the
targets); every other block is on the benchmarks page. So neither file quotes a table no script
printed, and ``tests/test_readme.py`` (``--check``) fails when a table and its source disagree,
when a known block is in neither file, or when a file names a block this script does not know.

    python scripts/update_readme.py           # rewrite both files in place
    python scripts/update_readme.py --check   # exit 1 (and say which file and block) if out of date
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import re
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

import bench_exactness  # this folder: its table, as it prints it
from bench.ik import BenchRow, LatencyRow, format_latency_rows, format_rows
from bench.timing import format_table

ROOT = Path(__file__).resolve().parents[1]
BENCH = ROOT / "docs" / "benchmarks"
_BLOCK = re.compile(
    r"(<!-- generated: (?P<name>[\w-]+) \(scripts/update_readme.py; do not edit\) -->\n)"
    r"(?P<body>.*?)"
    r"(<!-- end generated: (?P=name) -->)",
    re.DOTALL,
)


def _load(name: str) -> Any:
    with open(BENCH / name, encoding="utf-8") as fh:
        return json.load(fh)


def _g(x: float) -> str:
    """3 significant digits, thousands separators from 10 000 on."""
    if x is None or (isinstance(x, float) and math.isnan(x)):
        return "-"
    return f"{x:,.0f}" if abs(x) >= 1e4 else f"{x:.3g}"


def _rows_of(cls: type, dicts: list[dict[str, Any]]) -> list[Any]:
    names = {f.name for f in dataclasses.fields(cls)}
    return [cls(**{k: v for k, v in d.items() if k in names}) for d in dicts]


# ------------------------------------------------------------------------------ the blocks
def exactness() -> str:
    return bench_exactness.format_rows(_load("bench_exactness.json"))


def core_throughput() -> str:
    rows = _load("bench_core.json")["throughput"]
    big = max(r["B"] for r in rows)
    sel = [r for r in rows if r["B"] == big and r["dtype"] == "float32"]
    return format_table(
        ["model", "op", "dtype", "B", "ours /s", "pytorch-kinematics /s", "ratio", "pinocchio /s"],
        [
            [
                r["model"],
                r["op"],
                r["dtype"],
                r["B"],
                _g(r["ours_per_s"]),
                _g(r["pk_per_s"]),
                f"{r['ratio']:.2f}",
                _g(r.get("pin_per_s")),
            ]  # fmt: skip
            for r in sel
        ],
    )


def core_latency() -> str:
    """µs per call of the pose models (float32) by batch size, the anchors beside them."""
    rows = [
        r
        for r in _load("bench_core.json")["throughput"]
        if r["dtype"] == "float32" and r["model"].endswith("pose")
    ]
    models = list(dict.fromkeys(r["model"] for r in rows))
    keys = list(dict.fromkeys((r["op"], r["B"]) for r in rows))
    by = {(r["model"], r["op"], r["B"]): r for r in rows}
    out = []
    for op, b in keys:
        any_row = next(by[(m, op, b)] for m in models if (m, op, b) in by)
        cells: list[object] = [op, b]
        cells += [_g(by[(m, op, b)]["us_per_call"]) if (m, op, b) in by else "-" for m in models]
        cells.append(_g(1e6 * b / any_row["pk_per_s"]))
        pin = any_row.get("pin_per_s")
        cells.append("-" if not pin else _g(1e6 * b / pin))
        out.append(cells)
    heads = ["op (12 outputs, float32)", "B"] + [f"{m.removesuffix(' pose')} µs" for m in models]
    heads += ["pytorch-kinematics µs", "pinocchio µs (float64)"]
    return format_table(heads, out)


def core_fit() -> str:
    rows = _load("bench_core.json")["fit"]
    return format_table(
        ["d", "outputs", "samples", "control points", "ridge", "seconds"],
        [
            [r["d"], r["outputs"], r["samples"], r["control_points"], r["ridge"], r["seconds"]]
            for r in rows
        ],
    )


def ik_batch() -> str:
    return format_rows(_rows_of(BenchRow, _load("bench_ik.json")["batch"]))


def ik_latency() -> str:
    return format_latency_rows(_rows_of(LatencyRow, _load("bench_ik.json")["latency"]))


def online() -> str:
    d = _load("bench_online.json")
    a = format_table(
        [
            "joints",
            "control points",
            "updates",
            "median ms",
            "mean ms",
            "(1, d) ms",
            "per sample in batches of 16, folds included ms",
            "numpy step ms",
            "speed-up",
            "literal Potter ms",
            "speed-up",
            "max abs. difference of the nets",
        ],  # fmt: skip
        [
            [
                r["n_joints"],
                r["num_control_points"],
                r["n_updates"],
                f"{r['median_ms']:.3f}",
                f"{r['mean_ms']:.3f}",
                f"{r['batch1_median_ms']:.3f}",
                f"{r['batch16_per_sample_median_ms']:.3f}",
                f"{r['numpy_median_ms']:.3f}",
                f"{r['numpy_median_ms'] / r['median_ms']:.2f}",
                f"{r['literal_median_ms']:.3f}",
                f"{r['literal_median_ms'] / r['median_ms']:.2f}",
                f"{r['max_net_difference']:.1e}",
            ]  # fmt: skip
            for r in d["rls_versus_literal"]
        ],
    )
    b = format_table(
        [
            "joints",
            "control points",
            "method",
            "threads",
            "updates",
            "median ms",
            "mean ms",
            "p90 ms",
            "max ms",
        ],  # fmt: skip
        [
            [
                r["n_joints"],
                r["num_control_points"],
                r["method"],
                r["threads"],
                r["n_updates"],
                f"{r['median_ms']:.3f}",
                f"{r['mean_ms']:.3f}",
                f"{r['p90_ms']:.3f}",
                f"{r['max_ms']:.3f}",
            ]  # fmt: skip
            for r in d["timings"]
        ],
    )
    return a + "\n\n" + b


def franka() -> str:
    f = _load("bench_calibration.json")["franka"]
    rows = []
    for c in f["candidates"]:
        mark = "**" if c["name"] == f["chosen"] else ""
        if c.get("note") and not math.isfinite(c["score"]):
            rows.append([c["name"], c["n_parameters"], "skipped", "", "", c["note"]])
            continue
        hyp = ", ".join(
            f"{k}={v:.3g}" if isinstance(v, float) else f"{k}={v}" for k, v in c["hyper"].items()
        )
        rows.append(
            [
                f"{mark}{c['name']}{mark}",
                c["n_parameters"],
                f"{c['position_rmse_mm']:.3f}",
                f"{c['position_max_mm']:.3f}",
                f"{c['rotation_mean_deg']:.4f}",
                hyp,
            ]  # fmt: skip
        )
    return format_table(
        [
            "candidate (chosen in bold)",
            "parameters",
            "CV position RMSE mm",
            "CV max mm",
            "CV rotation mean deg",
            "hyper-parameters",
        ],  # fmt: skip
        rows,
    )


def tiago() -> str:
    t = _load("bench_calibration.json").get("tiago")
    if t is None:
        return "(TIAGo not run: the `robots` extra was missing when the benchmark ran)"
    run = t["runs"][t["measure"]]
    rows = []
    for name, v in run["upstream_baselines_quoted"].items():
        rows.append([f"upstream {name} [quoted]", v["train"], v["validation"], *v["confirmation"]])
    for name, v in run["models"].items():
        rows.append([name, v["train"], v["validation"], *v["confirmation"]])
    return format_table(
        ["model", "train", "validation", "confirmation 1", "confirmation 2"],
        [[r[0], *(f"{x:.2f}" for x in r[1:])] for r in rows],
    )


def _first(rows: list[dict[str, Any]], **want: Any) -> dict[str, Any] | None:
    return next((r for r in rows if all(r.get(k) == v for k, v in want.items())), None)


def targets() -> str:
    """Each issue-12/14 target beside the figure the benchmark printed for it."""
    out: list[list[object]] = []

    def row(what: str, target: str, value: float | None, fmt: str, ok: bool | None) -> None:
        shown = "not measured" if value is None else fmt.format(value)
        out.append([what, target, shown, "-" if ok is None else ("met" if ok else "missed")])

    ik = _load("bench_ik.json")
    batch, lat = ik.get("batch", []), ik.get("latency", [])
    for kind in ("pose", "position"):
        ours = _first(batch, robot="panda", targets=kind, solver="kbmap DLS (learned)",
                      dtype="float32")  # fmt: skip
        rtb = _first(batch, robot="panda", targets=kind, solver="rtb ik_LM (true, C++)")
        if kind == "pose":
            v = None if ours is None else 100 * ours["success_true"]
            row("1000 pose targets (panda): success on the true chain", ">= 99.6 %", v,
                "{:.1f} %", None if v is None else v >= 99.6)  # fmt: skip
        v = None if ours is None or rtb is None else rtb["time_s"] / ours["time_s"]
        row(f"1000 {kind} targets (panda): ik_LM time / ours", ">= 1", v, "{:.2f}",
            None if v is None else v >= 1.0)  # fmt: skip
    for mode, lim in (("cold", 2.0), ("tracking", 0.3)):
        r = _first(lat, robot="panda", mode=mode, solver="kbmap DLS (learned)")
        v = None if r is None else r["median_ms"]
        row(f"one pose target per call, {mode} (ms, median)", f"<= {lim}", v, "{:.3g}",
            None if v is None else v <= lim)  # fmt: skip
    thr = _load("bench_core.json")["throughput"]
    for op, lim in (("forward", 30.0), ("forward+jacobian", 60.0)):
        r = _first(thr, model="KB-Map pose", op=op, dtype="float32", B=1)
        v = None if r is None else r["us_per_call"]
        row(f"B = 1 {op}, 12 outputs, 7 joints, float32 (µs)", f"<= {lim:.0f}", v, "{:.3g}",
            None if v is None else v <= lim)  # fmt: skip
    big = max(r["B"] for r in thr)
    r = _first(thr, model="KB-Map pose", op="forward+jacobian", dtype="float32", B=big)
    v = None if r is None else r["ratio"]
    row(f"dense full-pose Jacobian, B = {big:,}, float32: ours / pytorch-kinematics", ">= 2.5", v,
        "{:.2f}", None if v is None else v >= 2.5)  # fmt: skip
    tim = _load("bench_online.json")["timings"]
    for d, lim in ((6, 0.2), (7, 2.0)):
        r = _first(tim, n_joints=d, method="rls", threads=1)
        v = None if r is None else r["median_ms"]
        row(f"RLS single-sample update, {d} joints, float64, 1 thread (ms)", f"<= {lim}", v,
            "{:.3g}", None if v is None else v <= lim)  # fmt: skip
    cal = _load("bench_calibration.json")
    f = cal["franka"]
    ch = next(c for c in f["candidates"] if c["name"] == f["chosen"])
    row("Franka FR3 5-fold CV position RMSE (mm)", "<= 1.3", ch["position_rmse_mm"], "{:.3f}",
        ch["position_rmse_mm"] <= 1.3)  # fmt: skip
    row("Franka FR3 5-fold CV rotation mean (deg)", "<= 0.15", ch["rotation_mean_deg"], "{:.4f}",
        ch["rotation_mean_deg"] <= 0.15)  # fmt: skip
    t = cal.get("tiago")
    v = None if t is None else t["confirmation_mean_mm"]
    row("TIAGo confirmation RMSE, mean of the two sessions (mm)", "<= 2.2", v, "{:.2f}",
        None if v is None else v <= 2.2)  # fmt: skip
    sp = cal.get("speed")
    v = None if sp is None else sp["wall_s"]
    row("calibrate() on 3000 poses of a 6-DoF arm (wall s)", "<= 60", v, "{:.1f}",
        None if v is None else v <= 60.0)  # fmt: skip
    return format_table(["target", "wanted", "measured", ""], out)


BLOCKS: dict[str, Callable[[], str]] = {
    "targets": targets,
    "exactness": exactness,
    "core-throughput": core_throughput,
    "core-latency": core_latency,
    "core-fit": core_fit,
    "ik-batch": ik_batch,
    "ik-latency": ik_latency,
    "online": online,
    "franka": franka,
    "tiago": tiago,
}


# The files whose generated blocks this script owns, by the name it reports them under.
PAGES: dict[str, Path] = {
    "README.md": ROOT / "README.md",
    "docs/benchmarks.md": ROOT / "docs" / "benchmarks.md",
}
_START = re.compile(r"<!-- generated: ([\w-]+) ")


def render(text: str, where: str = "README.md") -> tuple[str, list[str], set[str]]:
    """``text`` with every generated block rebuilt: the new text, the names of the blocks that
    changed and the names of all blocks found. ``where`` names the file in error messages."""
    changed: list[str] = []
    seen: set[str] = set()

    def sub(m: re.Match[str]) -> str:
        name = m.group("name")
        if name not in BLOCKS:
            raise SystemExit(f"{where}: unknown generated block {name!r} (known: {sorted(BLOCKS)})")
        seen.add(name)
        body = BLOCKS[name]().rstrip("\n") + "\n"
        if body != m.group("body"):
            changed.append(name)
        return m.group(1) + body + m.group(4)

    out, n = _BLOCK.subn(sub, text)
    opened = _START.findall(text)
    if len(opened) != n:
        unmatched = sorted(set(opened) - seen) or opened
        raise SystemExit(f"{where}: generated block without its end marker: {unmatched}")
    return out, changed, seen


def render_all(paths: dict[str, Path]) -> dict[str, tuple[str, list[str]]]:
    """Every file rendered: ``{label: (new text, changed blocks)}``; each known block must be in
    one of the files at least."""
    out: dict[str, tuple[str, list[str]]] = {}
    seen: set[str] = set()
    for label, path in paths.items():
        new, changed, found = render(path.read_text(encoding="utf-8"), label)
        out[label] = (new, changed)
        seen |= found
    missing = sorted(set(BLOCKS) - seen)
    if missing:
        raise SystemExit(f"{' / '.join(paths)}: no generated block for {missing}")
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[1])
    ap.add_argument("--check", action="store_true", help="only check; exit 1 if out of date")
    # other copies of the two files (the tests check stale copies)
    ap.add_argument("--readme", default=str(PAGES["README.md"]), help=argparse.SUPPRESS)
    ap.add_argument(
        "--benchmarks", default=str(PAGES["docs/benchmarks.md"]), help=argparse.SUPPRESS
    )
    args = ap.parse_args(argv)
    paths = {"README.md": Path(args.readme), "docs/benchmarks.md": Path(args.benchmarks)}
    rendered = render_all(paths)
    stale = [f"{label}: {', '.join(ch)}" for label, (_, ch) in rendered.items() if ch]
    if args.check:
        if stale:
            print(
                "out of date with docs/benchmarks/*.json: "
                + "; ".join(stale)
                + " (run: python scripts/update_readme.py)",
                file=sys.stderr,
            )
            return 1
        print("README.md and docs/benchmarks.md tables match docs/benchmarks/*.json")
        return 0
    for label, (new, _) in rendered.items():
        paths[label].write_text(new, encoding="utf-8")
    print("rebuilt: " + ("; ".join(stale) if stale else "nothing (up to date)"))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
