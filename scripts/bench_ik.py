#!/usr/bin/env python
"""IK benchmark: DampedLeastSquaresIK on a learned KB-Map vs pytorch-kinematics PseudoInverseIK
and the Robotics Toolbox's C++ ik_LM, batch and per-call latency (cold and tracking).

Prints markdown tables; see `scripts/bench/ik.py` for the protocol. ik_LM needs the
``bench`` extra (``pip install -e .[bench]``); without it its rows are skipped with a note.

    .venv/bin/python scripts/bench_ik.py            # panda + iiwa14, 1000 targets, 1 thread
    .venv/bin/python scripts/bench_ik.py --quick    # paper_6r, 50 targets, 1 round (seconds)
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile

import torch
from bench.ik import (
    LatencyRow,
    format_latency_rows,
    format_rows,
    rows_as_dicts,
    run_benchmark,
    run_latency,
)


def _main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--quick", action="store_true", help="paper_6r, 50 targets, 1 round")
    p.add_argument("--robots", default=None, help="comma-separated shipped arms")
    p.add_argument("--targets", type=int, default=None, help="targets per arm (default 1000)")
    p.add_argument("--restarts", type=int, default=16, help="restarts of the batch rows")
    p.add_argument("--latency-restarts", type=int, default=8, help="restarts, one-target calls")
    p.add_argument("--latency-targets", type=int, default=None, help="calls per latency row")
    p.add_argument("--repeats", type=int, default=None, help="interleaved rounds (default 5)")
    p.add_argument("--threads", type=int, default=1, help="torch threads (default 1)")
    p.add_argument("--no-rtb", action="store_true", help="skip the Robotics Toolbox rows")
    p.add_argument("--latency-only", action="store_true", help="only the latency rows")
    p.add_argument(
        "--same-process",
        action="store_true",
        help="time the latency rows in this process, after the batch rows (default: a fresh "
        "process)",
    )
    p.add_argument("--json", default=None, help="also write the rows as JSON to this path")
    args = p.parse_args(argv)
    torch.set_num_threads(args.threads)
    robots = (
        args.robots.split(",")
        if args.robots
        else (["paper_6r"] if args.quick else ["panda", "iiwa14"])
    )
    n = args.targets if args.targets is not None else (50 if args.quick else 1000)
    n_lat = args.latency_targets if args.latency_targets is not None else (5 if args.quick else 100)
    repeats = args.repeats if args.repeats is not None else (1 if args.quick else 5)
    print(
        f"# IK benchmark: {n} random reachable targets per arm, {args.restarts} restarts (ours, "
        f"pk; ik_LM: 100 searches), tol 1 mm / 0.01 rad, medians of {repeats} interleaved "
        f"rounds, torch {torch.__version__}, {torch.get_num_threads()} thread(s)",
        flush=True,
    )

    def log(s: str) -> None:
        print("#", s, flush=True)

    rows = []
    if not args.latency_only:
        rows = run_benchmark(
            robots, n_targets=n, restarts=args.restarts, repeats=repeats,
            with_rtb=not args.no_rtb, log=log,
        )  # fmt: skip
        print(format_rows(rows))
    print(
        f"\n# latency (timed in a fresh process unless --same-process): pose targets, one per call; cold = {args.latency_restarts} restarts, "
        f"{n_lat} random targets; tracking = a path moving <= 1 cm / 2 deg per step, q0 = the "
        "previous solution",
        flush=True,
    )
    if args.latency_only or args.same_process:
        lat = run_latency(
            robots[:1], latency_targets=n_lat, tracking_steps=4 * n_lat if not args.quick else n_lat,
            restarts=args.latency_restarts, repeats=repeats, with_rtb=not args.no_rtb, log=log,
        )  # fmt: skip
    else:
        # A fresh process, as a control loop doing one-target calls would be: right after the
        # batch rows (1000-target solves, pytorch-kinematics, ik_LM) the same process ran the
        # tracking row 1.3-1.6x slower (0.34-0.42 ms against 0.26-0.28 ms measured alone).
        lat = _latency_in_fresh_process(args, argv)
    print(format_latency_rows(lat))
    if hasattr(os, "getloadavg"):  # shared machines: the load explains slow absolute figures
        print("# load average (1/5/15 min): " + ", ".join(f"{x:.1f}" for x in os.getloadavg()))
    if args.json:
        with open(args.json, "w") as fh:
            json.dump({"batch": rows_as_dicts(rows), "latency": rows_as_dicts(lat)}, fh, indent=2)
    return 0


def _latency_in_fresh_process(args: argparse.Namespace, argv: list[str] | None) -> list[LatencyRow]:
    """Run this script with ``--latency-only`` in a child process; its rows (and log lines)."""
    with tempfile.TemporaryDirectory() as tmp:
        out = os.path.join(tmp, "latency.json")
        rest = [a for a in (sys.argv[1:] if argv is None else argv)]
        # the child gets the same options, its own JSON file, and only the latency rows
        drop = {"--json"}
        clean: list[str] = []
        skip = False
        for a in rest:
            if skip:
                skip = False
                continue
            if a in drop:
                skip = True
                continue
            if a.startswith("--json="):
                continue
            clean.append(a)
        cmd = [sys.executable, os.path.abspath(__file__), *clean, "--latency-only", "--json", out]
        res = subprocess.run(cmd, capture_output=True, text=True, check=False)
        for line in res.stdout.splitlines():
            if line.startswith("# ") and not line.startswith(("# IK", "# latency", "# load")):
                print(line, flush=True)  # the child's log lines (not its tables or headers)
        if res.returncode != 0:
            sys.stderr.write(res.stderr)
            raise SystemExit(f"the latency child process failed (exit {res.returncode})")
        with open(out) as fh:
            return [LatencyRow(**d) for d in json.load(fh)["latency"]]


def main(argv: list[str] | None = None) -> int:
    """Run the benchmark; torch's thread count is restored afterwards (tests call this in-process)."""
    threads = torch.get_num_threads()
    try:
        return _main(argv)
    finally:
        torch.set_num_threads(threads)


if __name__ == "__main__":
    sys.exit(main())
