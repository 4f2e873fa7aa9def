"""TIAGo mocap calibration on real measurements: this project's models beside upstream's.

Runs the data's frozen held-out protocol (:func:`paper.tiago.run_tiago_protocol`):
fit on the training session only, choose hyper-parameters on the validation session only,
report once on the two confirmation sessions. Prints the table and optionally writes JSON
(keys ``validation_rmse_mm``, ``confirmation_rmse_mm``, ``new_postures_confirmation_rmse_mm``,
``chosen``, plus every model's figures). Upstream's baselines are quoted from SOURCE.md.

    python scripts/bench_tiago.py [--json PATH] [--quick]
"""

from __future__ import annotations

import argparse
import json
import sys

import torch
from paper.tiago import format_tiago_table, run_tiago_protocol

QUICK_METHODS = ("registration", "joint offsets")


def _main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--json", metavar="PATH", help="write the results as JSON")
    parser.add_argument(
        "--quick",
        action="store_true",
        help=f"only the candidates {QUICK_METHODS} (seconds; for tests)",
    )
    parser.add_argument(
        "--measure", choices=("bl", "points"), default="points", help="measurement form"
    )
    args = parser.parse_args(argv)
    torch.set_num_threads(1)  # small dense problems: threads only add synchronisation cost
    if args.quick:
        result = run_tiago_protocol(methods=QUICK_METHODS)
        result.notes.append(f"--quick: only {QUICK_METHODS}")
    else:
        result = run_tiago_protocol(measure=args.measure)
    print(format_tiago_table(result))
    print(f"time: {result.time_s:.1f} s")
    if args.json:
        with open(args.json, "w", encoding="utf-8") as fh:
            json.dump(result.to_json(), fh, indent=2)
        print(f"wrote {args.json}")
    return 0


def main(argv: list[str] | None = None) -> int:
    """Run the benchmark; torch's thread count is restored afterwards (tests call this in-process)."""
    threads = torch.get_num_threads()
    try:
        return _main(argv)
    finally:
        torch.set_num_threads(threads)


if __name__ == "__main__":
    sys.exit(main())
