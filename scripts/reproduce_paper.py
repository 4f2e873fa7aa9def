#!/usr/bin/env python
"""Reproduce the paper's Section IV: figures, CSVs and results.md beside the paper's numbers.

Usage: python scripts/reproduce_paper.py [--quick] [--out DIR] [--only NAME,...] [--no-plots]
                                         [--threads N] [--no-progress]

The full run (default) regenerates docs/results; --quick runs every experiment at small sizes
(well under 2 minutes) for a smoke test. All logic lives in paper.paper.
"""

from __future__ import annotations

import argparse
import shlex
import sys
from collections.abc import Sequence

from paper.paper import EXPERIMENTS, PaperConfig, run_all


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--quick", action="store_true", help="small sizes (smoke test)")
    ap.add_argument(
        "--out",
        default=None,
        help="output directory (default: docs/results, or paper_results_quick with --quick)",
    )
    ap.add_argument(
        "--only", default=None, help=f"comma-separated subset of {','.join(EXPERIMENTS)}"
    )
    ap.add_argument("--no-plots", action="store_true", help="skip the PNG figures")
    ap.add_argument(
        "--threads",
        type=int,
        default=1,
        help="torch threads during the run (default 1: fastest on a loaded machine)",
    )
    ap.add_argument("--no-progress", action="store_true", help="no progress bars")
    args = ap.parse_args(argv)
    if args.threads < 1:
        ap.error("--threads must be >= 1")
    config = PaperConfig.quick() if args.quick else PaperConfig.full()
    out = args.out or ("paper_results_quick" if args.quick else "docs/results")
    only = [s.strip() for s in args.only.split(",") if s.strip()] if args.only else None
    if only:
        bad = [s for s in only if s not in EXPERIMENTS]
        if bad:
            ap.error(f"unknown experiment(s) {bad}; choose from {list(EXPERIMENTS)}")
    cmd_args = ["--quick"] if args.quick else []
    cmd_args += ["--out", out]
    if only:
        cmd_args += ["--only", ",".join(only)]
    if args.no_plots:
        cmd_args.append("--no-plots")
    command = "python scripts/reproduce_paper.py " + " ".join(shlex.quote(a) for a in cmd_args)
    summary = run_all(
        out,
        config,
        experiments=only,
        plots=not args.no_plots,
        show_progress=not args.no_progress,
        threads=args.threads,
        command=command,
    )
    print(f"wrote {len(summary.files)} files to {out} in {summary.total_seconds:.1f} s")
    for r in summary.rows:
        print(f"{r.figure:8} {r.quantity[:70]:70} | ours: {r.ours}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
