#!/usr/bin/env python
"""Online-learning benchmark: per-update time of RLS and NLMS, and the Fig. 14 tool table.

Usage: python scripts/bench_online.py [--quick] [--threads 1 2] [--json PATH]

Part 0 times the RLS single-sample update (covariance form, one read pass over P's upper
triangle per sample, the compiled step when built), the same call with ``(1, d)`` inputs (a
batch of one) and per sample in batches of 16, against the same step in numpy, the
square-root (Potter) form of the same recursion (two passes over S; the learner still runs it
for λ < 1 without a covariance cap), and its literal step, interleaved sample by sample in this
process, 1 thread, float64. Part 1 times single-sample updates of float64 position models (6R: 729 control points, 7R:
2187), every update timed on its own (median, p90, max over many updates), for each requested
torch thread count. Part 2 runs the paper's Fig. 14 protocol (tool change a_6 200 -> 400 mm,
σ = 2° joint noise on the training angles, noise-free test set from Θ_in(δ)); errors in mm.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import time

import torch
from paper.tool_adaptation import format_table, tool_adaptation, update_timings

from kbmap_torch import KBMapLayer
from kbmap_torch.online import RecursiveLeastSquares


def rls_versus_literal(n_joints: int, n_updates: int, warmup: int) -> dict:
    """Median ms of ``update(theta (d,), p (3,))``: the covariance form (upper triangle, BLAS
    ``dsymv``; the compiled step, ``kbmap_torch/_ext/_rls_kernel.c``, when built), the same with
    ``(1, d)`` / ``(1, 3)`` inputs and per sample in batches of 16, vs the same step in numpy vs
    the Potter square-root form vs the literal Potter step."""
    gen = torch.Generator().manual_seed(n_joints)
    theta = (
        torch.rand(warmup + n_updates, n_joints, generator=gen, dtype=torch.float64) - 0.5
    ) * 1.5
    target = torch.randn(warmup + n_updates, 3, generator=gen, dtype=torch.float64)
    backends = {"fast": "auto", "batch1": "auto", "batch16": "auto", "numpy": "numpy"}
    backends |= {"potter": "potter", "literal": "reference-potter"}
    learners = {
        name: RecursiveLeastSquares(KBMapLayer("R" * n_joints, 3, dtype=torch.float64), backend=b)
        for name, b in backends.items()
    }
    times: dict[str, list[float]] = {name: [] for name in learners}
    total = warmup + n_updates
    for j in range(total):
        for name, rls in learners.items():
            if name == "batch16":  # a batch of 16 every 16 samples, timed per sample
                if (j + 1) % 16 == 0:
                    t0 = time.perf_counter()
                    rls.update(theta[j - 15 : j + 1], target[j - 15 : j + 1])
                    if j >= warmup:
                        times[name].append((time.perf_counter() - t0) / 16)
                continue
            # "batch1": the same sample as a batch of one, (1, d) and (1, 3)
            t, p = (
                (theta[j : j + 1], target[j : j + 1]) if name == "batch1" else (theta[j], target[j])
            )
            t0 = time.perf_counter()
            rls.update(t, p)
            if j >= warmup:
                times[name].append(time.perf_counter() - t0)
    others = ["batch1", "numpy", "potter", "literal"]
    if total % 16 == 0:  # then the batch learner saw every sample too
        others.append("batch16")
    diff = max(
        float((learners["fast"].control_net - learners[k].control_net).abs().max()) for k in others
    )
    return {
        "n_joints": n_joints,
        "num_control_points": 3**n_joints,
        "n_updates": n_updates,
        "median_ms": statistics.median(times["fast"]) * 1e3,
        "mean_ms": statistics.fmean(times["fast"]) * 1e3,
        "compiled_step": learners["fast"]._kernel is not None,
        "batch1_median_ms": statistics.median(times["batch1"]) * 1e3,
        "batch16_per_sample_median_ms": statistics.median(times["batch16"]) * 1e3,
        "numpy_median_ms": statistics.median(times["numpy"]) * 1e3,
        "numpy_mean_ms": statistics.fmean(times["numpy"]) * 1e3,
        "potter_median_ms": statistics.median(times["potter"]) * 1e3,
        "literal_median_ms": statistics.median(times["literal"]) * 1e3,
        "max_net_difference": diff,
    }


def _main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="small sizes (seconds)")
    ap.add_argument(
        "--threads",
        type=int,
        nargs="+",
        default=None,
        help="torch thread counts to time (default: the current setting, then 1)",
    )
    ap.add_argument("--json", default=None, help="also write all rows to this JSON file")
    args = ap.parse_args(argv)

    default_threads = torch.get_num_threads()
    threads = args.threads or sorted({default_threads, 1}, reverse=True)
    n_updates = 29 if args.quick else 492  # with the warm-up a multiple of 16 (the batch rows)
    warmup = 3 if args.quick else 20

    print(f"torch {torch.__version__}, default threads {default_threads}")
    if hasattr(os, "getloadavg"):  # shared machines: the load explains slow absolute figures
        print("load average (1/5/15 min): " + ", ".join(f"{x:.1f}" for x in os.getloadavg()))
    print(
        "== RLS single-sample update: covariance form on P's upper triangle (BLAS dsymv), "
        "compiled step; the same call with (1, d) inputs and per sample in batches of 16 "
        "('16/call': a call's time / 16, so it includes the fold every 32 samples: compare it "
        "with the mean); "
        "vs the same step in numpy vs Potter vs literal Potter step (1 thread, interleaved "
        "sample by sample) =="
    )
    print(
        f"{'d':>2} {'N':>5} {'n':>5} {'median ms':>10} {'mean ms':>8} {'(1,d) ms':>9} "
        f"{'16/call':>8} {'numpy ms':>9} "
        f"{'mean':>7} {'vs np':>6} "
        f"{'Potter ms':>10} {'literal ms':>11} {'max |ΔG|':>9}"
    )
    torch.set_num_threads(1)
    versus = []
    for d in (6, 7):
        r = rls_versus_literal(
            d,
            n_updates=n_updates if d == 6 else max(16, (n_updates + warmup) // 32 * 16) - warmup,
            warmup=warmup,
        )
        versus.append(r)
        print(
            f"{d:>2} {r['num_control_points']:>5} {r['n_updates']:>5} {r['median_ms']:>10.3f} "
            f"{r['mean_ms']:>8.3f} {r['batch1_median_ms']:>9.3f} "
            f"{r['batch16_per_sample_median_ms']:>8.3f} "
            f"{r['numpy_median_ms']:>9.3f} {r['numpy_mean_ms']:>7.3f} "
            f"{r['numpy_median_ms'] / r['median_ms']:>6.2f} {r['potter_median_ms']:>10.3f} "
            f"{r['literal_median_ms']:>11.3f} {r['max_net_difference']:>9.1e}"
        )
        if not r["compiled_step"]:
            print("   (the compiled step is not built: the first column is the numpy step too)")
    torch.set_num_threads(default_threads)
    print("== single-sample update time (float64 position model) ==")
    print(
        f"{'d':>2} {'N':>5} {'method':>6} {'threads':>7} {'n':>5} {'median ms':>10} {'mean ms':>8} "
        f"{'p90 ms':>8} {'max ms':>8}"
    )
    timing_rows = []
    for th in threads:
        for r in update_timings((6, 7), n_updates=n_updates, warmup=warmup, threads=th):
            timing_rows.append(r)
            print(
                f"{r['n_joints']:>2} {r['num_control_points']:>5} {r['method']:>6} "
                f"{r['threads']:>7} {r['n_updates']:>5} {r['median_ms']:>10.3f} "
                f"{r['mean_ms']:>8.3f} {r['p90_ms']:>8.3f} {r['max_ms']:>8.3f}"
            )

    print("\n== Fig. 14 protocol: tool change, errors in mm on the noise-free test set ==")
    kw = (
        dict(deltas_deg=(15.0,), checkpoints=(10, 50), n_test=300)
        if args.quick
        else dict(deltas_deg=(15.0, 45.0, 90.0), checkpoints=(10, 50, 200), n_test=3000, n_runs=3)
    )
    t0 = time.perf_counter()
    rows = tool_adaptation(**kw)  # type: ignore[arg-type]
    print(format_table(rows))
    print(
        f"({time.perf_counter() - t0:.1f} s; 'extrap' = mean error on Θ_out(δ); "
        "'noise' = mean displacement caused by the angle noise, the paper's grey line)"
    )
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(
                {"rls_versus_literal": versus, "timings": timing_rows, "tool_adaptation": rows},
                fh,
                indent=1,
            )


def main(argv: list[str] | None = None) -> None:
    """Run the benchmark; torch's thread count is restored afterwards (tests call this in-process)."""
    threads = torch.get_num_threads()
    try:
        return _main(argv)
    finally:
        torch.set_num_threads(threads)


if __name__ == "__main__":
    main()
