#!/usr/bin/env python
"""Mutation testing of the core modules with mutmut 3, one module group at a time.

Usage: python scripts/mutation.py [GROUP ...] [--sample N | --full] [--seed S] [--max-children N]
                                  [--out PATH] [--keep]
       python scripts/mutation.py --list | --summary-only | GROUP --show MUTANT ...

mutmut reads one ``[tool.mutmut]`` table, so one plain ``mutmut run`` would try every mutant
against every test that reaches the mutated function (a basis mutant against the whole IK
suite). Here each group of ``[tool.mutmut.groups]`` in pyproject.toml names its modules and
the fast tests that are meant to check them; each group runs in its own ``mutants/<group>``
copy with that test selection (mutmut's own per-function coverage then narrows it further).
The base ``[tool.mutmut]`` keys (source paths, pytest arguments, timeouts) apply to all groups.

Sampling (the default): the full scan is ~10 000 mutants, hours on a 2-core machine. By default
each module's mutants are generated in full, then a fixed-seed random sample of ``--sample``
of them per module (all of a smaller module) is run (mutmut 3 ``run`` takes mutant names); the
score is killed / checked over the sample, printed with its 95% Wilson interval (the sample is
drawn without replacement from a finite set, so the interval is conservative). ``--full`` runs
every mutant. The sample is a deterministic function of (seed, module path, the sorted mutant
names): the same code gives the same sample; it is written to ``mutants/<group>/sample.json``.

Prints, per module, killed / total and the surviving mutants (``GROUP --show NAME`` prints
one as a diff). Each group starts from a fresh copy unless ``--keep`` (then mutmut resumes and
keeps earlier results). Timeouts count as killed. Torch runs one thread per worker (the
workers are the parallelism). Cost: the wall time per group is printed (and measured in
docs/benchmarks/mutation.txt).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import random
import resource
import shutil
import subprocess
import sys
import time
from pathlib import Path

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib

ROOT = Path(__file__).resolve().parent.parent
# exit code -> status, as mutmut.stats.status_by_exit_code (restated: read without importing
# mutmut, whose import loads its configuration)
KILLED = {1, 3, 36, -24, 24, 152, 255, 37}  # killed, timeout (counted as killed), type check
SURVIVED = {0}
NO_TESTS = {5, 33}
# Mutants run per module by default: 14 modules x 40, ~25-30 min on the 2-core machine
# (docs/benchmarks/mutation.txt); a score's 95% interval is then about +-10 points at 80%.
DEFAULT_SAMPLE = 40


def load_groups() -> dict[str, dict[str, list[str]]]:
    data = tomllib.loads((ROOT / "pyproject.toml").read_text("utf-8"))
    groups = data["tool"]["mutmut"]["groups"]
    for name, g in groups.items():
        if not g.get("modules") or not g.get("tests"):
            raise SystemExit(f"[tool.mutmut.groups.{name}] needs 'modules' and 'tests'")
    return groups


def wilson(k: int, n: int, z: float = 1.96) -> tuple[float, float]:
    """95% Wilson score interval of a proportion k / n (n > 0)."""
    p = k / n
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (1 + z * z / n)
    return max(0.0, centre - half), min(1.0, centre + half)


def draw_sample(names_by_module: dict[str, list[str]], size: int, seed: int) -> list[str]:
    """``size`` mutants per module (all of a smaller one), fixed by (seed, module, names)."""
    chosen: list[str] = []
    for module, names in sorted(names_by_module.items()):
        names = sorted(names)
        rng = random.Random(f"{seed}:{module}")  # str seeds are hashed deterministically
        chosen += names if len(names) <= size else sorted(rng.sample(names, size))
    return chosen


def _generate(max_children: int) -> dict[str, list[str]]:
    """mutmut's own first step of ``run`` (copy, mutate; skipped later as up to date)."""
    import mutmut.__main__ as mm
    from mutmut.configuration import get_mutants_dir

    mm.set_mutant_under_test("mutant_generation")
    t0 = time.perf_counter()
    os.makedirs(get_mutants_dir(), exist_ok=True)
    mm.copy_src_dir()
    mm.copy_also_copy_files()
    mm.setup_source_paths()
    mm.store_lines_covered_by_tests()
    mm.create_mutants(max_children)
    names: dict[str, list[str]] = {}
    for meta in sorted(Path(get_mutants_dir()).rglob("*.py.meta")):
        rel = meta.relative_to(get_mutants_dir()).as_posix()[: -len(".meta")]
        names[rel] = list(json.loads(meta.read_text("utf-8"))["exit_code_by_key"])
    print(
        f"    mutants generated in {time.perf_counter() - t0:.0f} s: "
        + ", ".join(f"{k} {len(v)}" for k, v in names.items()),
        flush=True,
    )
    return names


def run_child(
    group: str, max_children: int, show: list[str], sample: int | None = None, seed: int = 0
) -> int:
    """Inside the child process: configure mutmut for one group and run it (or show mutants)."""
    import mutmut.configuration as mc

    g = load_groups()[group]
    base = mc._load_config()
    mutants_dir = Path("mutants") / group
    cfg = dataclasses.replace(
        base,
        only_mutate=list(g["modules"]),
        # a listed test file that does not exist (yet) is skipped, not an error
        pytest_add_cli_args_test_selection=[
            t for t in g["tests"] if (ROOT / t.split("::")[0]).exists()
        ]
        + list(g.get("pytest_args", [])),
        mutants_dir=mutants_dir,
        resolved_mutated_source_paths=[
            (Path.cwd().resolve() / mutants_dir / p).resolve() for p in base.source_paths
        ],
        log_file_path=str(mutants_dir / "mutmut-debug.log"),
    )
    mc._config = cfg
    from mutmut.__main__ import cli

    if show:
        for name in show:
            cli(["show", name], standalone_mode=False)
        return 0
    chosen: list[str] = []
    sample_file = mutants_dir / "sample.json"
    if sample is not None:
        names = _generate(max_children)
        chosen = draw_sample(names, sample, seed)
        sample_file.write_text(json.dumps({"size": sample, "seed": seed, "mutants": chosen}))
        print(f"    running a sample of {len(chosen)} (seed {seed}, {sample} per module)")
        if not chosen:
            return 0
    else:
        sample_file.unlink(missing_ok=True)
    cli(["run", "--max-children", str(max_children), *chosen], standalone_mode=False)
    return 0


def summarise(group: str, modules: list[str]) -> list[dict[str, object]]:
    rows = []
    sample_file = ROOT / "mutants" / group / "sample.json"
    sampled = set(json.loads(sample_file.read_text())["mutants"]) if sample_file.exists() else None
    for meta in sorted((ROOT / "mutants" / group).rglob("*.py.meta")):
        rel = meta.relative_to(ROOT / "mutants" / group).as_posix()[: -len(".meta")]
        codes = json.loads(meta.read_text("utf-8"))["exit_code_by_key"]
        population = len(codes)
        if sampled is not None:
            codes = {k: c for k, c in codes.items() if k in sampled}
        killed = sorted(k for k, c in codes.items() if c in KILLED)
        survived = sorted(k for k, c in codes.items() if c in SURVIVED)
        no_tests = sorted(k for k, c in codes.items() if c in NO_TESTS)
        unchecked = sorted(k for k, c in codes.items() if c is None)
        other = sorted(
            f"{k} ({c})"
            for k, c in codes.items()
            if c is not None and c not in KILLED | SURVIVED | NO_TESTS
        )
        rows.append(
            {
                "group": group,
                "module": rel,
                "total": len(codes),
                "population": population,
                "killed": len(killed),
                "survived": survived,
                "no_tests": no_tests,
                "unchecked": unchecked,
                "other": other,
            }
        )
    return rows


def _by_function(what: str, names: list[str]) -> list[str]:
    """``mod.x_f__mutmut_7`` ... -> one line per function: ``what f: 2 7 27`` (show with
    ``GROUP --show mod.x_f__mutmut_7``)."""
    nums: dict[str, list[int]] = {}
    for k in names:
        func, _, num = k.rpartition("__mutmut_")
        nums.setdefault(func, []).append(int(num))
    return [f"  {what} {f} ({len(v)}): {' '.join(map(str, sorted(v)))}" for f, v in nums.items()]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("groups", nargs="*", help="groups to run (default: all)")
    ap.add_argument("--max-children", type=int, default=2)
    ap.add_argument(
        "--sample",
        type=int,
        default=DEFAULT_SAMPLE,
        help="mutants per module (default %(default)s)",
    )
    ap.add_argument("--full", action="store_true", help="run every mutant (hours)")
    ap.add_argument("--seed", type=int, default=0, help="seed of the sample")
    ap.add_argument("--out", type=Path, help="also write the summary here")
    ap.add_argument("--list", action="store_true", help="list the groups and exit")
    ap.add_argument("--summary-only", action="store_true", help="summarise earlier runs")
    ap.add_argument("--keep", action="store_true", help="resume in the existing mutants/ copy")
    ap.add_argument("--show", nargs="+", metavar="MUTANT", help="diff of mutants (one group)")
    ap.add_argument("--child", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.sample < 1:
        raise SystemExit(f"--sample must be >= 1, got {args.sample}")
    sample = None if args.full else args.sample
    os.chdir(ROOT)
    if args.child:
        return run_child(args.child, args.max_children, args.show or [], sample, args.seed)
    groups = load_groups()
    if args.list:
        for name, g in groups.items():
            print(f"{name}: {' '.join(g['modules'])}  <-  {' '.join(g['tests'])}")
        return 0
    chosen = args.groups or list(groups)
    unknown = [g for g in chosen if g not in groups]
    if unknown:
        raise SystemExit(f"unknown group(s) {unknown}; known: {list(groups)}")
    env = dict(os.environ, OMP_NUM_THREADS="1", MKL_NUM_THREADS="1")
    if args.show:
        if len(chosen) != 1:
            raise SystemExit("--show needs exactly one group")
        cmd = [sys.executable, __file__, "--child", chosen[0], "--show", *args.show]
        return subprocess.call(cmd, env=env)
    seconds: dict[str, float] = {}
    cpu: dict[str, float] = {}
    load: dict[str, tuple[float, float]] = {}
    failed: list[str] = []
    for name in chosen:
        if args.summary_only:
            continue
        if not args.keep:
            shutil.rmtree(ROOT / "mutants" / name, ignore_errors=True)
        t0 = time.perf_counter()
        ru0 = resource.getrusage(resource.RUSAGE_CHILDREN)
        load0 = os.getloadavg()[0]
        cmd = [sys.executable, __file__, "--child", name, "--max-children", str(args.max_children)]
        cmd += ["--full"] if args.full else ["--sample", str(args.sample), "--seed", str(args.seed)]
        print(f"== {name}: {' '.join(groups[name]['modules'])}", flush=True)
        rc = subprocess.call(cmd, env=env)
        seconds[name] = time.perf_counter() - t0
        # CPU time of mutmut and every test process it forked (waited for, so counted here):
        # less dependent on the machine's load than the wall time.
        ru1 = resource.getrusage(resource.RUSAGE_CHILDREN)
        cpu[name] = (ru1.ru_utime - ru0.ru_utime) + (ru1.ru_stime - ru0.ru_stime)
        load[name] = (load0, os.getloadavg()[0])
        print(
            f"== {name}: {seconds[name] / 60:.1f} min wall, {cpu[name] / 60:.1f} min CPU",
            flush=True,
        )
        if rc != 0:  # reported, and the other groups still run
            print(f"mutmut failed for group {name} (exit {rc})", file=sys.stderr, flush=True)
            failed.append(name)
    lines = [
        "module                                killed / checked  score  (95% interval)  of all  survived"
        "  no tests  unchecked"
    ]
    details = []
    for name in chosen:
        for r in summarise(name, groups[name]["modules"]):
            total, killed = int(r["total"]), int(r["killed"])  # type: ignore[call-overload]
            surv, nt, un = r["survived"], r["no_tests"], r["unchecked"]
            assert isinstance(surv, list) and isinstance(nt, list) and isinstance(un, list)
            checked = total - len(un)  # a run stopped early leaves mutants unchecked
            score = 100.0 * killed / checked if checked else float("nan")  # no tests = not killed
            lo, hi = wilson(killed, checked) if checked else (float("nan"),) * 2
            lines.append(
                f"{r['module']:<38}{killed:>6} / {checked:<7}{score:>6.1f}%  ({100 * lo:4.0f}-"
                f"{100 * hi:3.0f}%){r['population']:>10}{len(surv):>10}{len(nt):>10}{len(un):>11}"
            )
            if surv or nt or r["other"]:
                details.append(f"\n{r['module']} (group {name}):")
                details += _by_function("survived", surv)
                details += _by_function("no tests", nt)
                details += [f"  other:    {k}" for k in r["other"]]  # type: ignore[attr-defined]
    if seconds:
        lines.append("")
        lines.append("group         wall min   CPU min   load avg (1 min) at start / end")
        for k, v in seconds.items():
            lines.append(
                f"{k:<12}{v / 60:>9.1f}{cpu[k] / 60:>10.1f}   {load[k][0]:.1f} / {load[k][1]:.1f}"
            )
        lines.append(
            f"{'total':<12}{sum(seconds.values()) / 60:>9.1f}{sum(cpu.values()) / 60:>10.1f}"
            f"   (--max-children {args.max_children}, {os.cpu_count()} CPUs)"
        )
    if failed:
        lines.append(f"FAILED groups (mutmut exited non-zero; results partial): {failed}")
    text = "\n".join(lines + details) + "\n"
    print(text)
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(text, "utf-8")
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
