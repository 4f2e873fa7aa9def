r"""Reproduce the paper's Section IV: run every experiment, write figures, CSVs and ``results.md``.

:func:`run_all` wires the experiment functions of :mod:`.fig_torus` and :mod:`.fig_6r` (and
the Fig. 14 protocol of :mod:`.tool_adaptation`), with the sizes of a :class:`PaperConfig`
preset (``full``, ``quick`` or ``tiny``), and writes into one directory:

- ``results.md``: the command that regenerates it, then one table row per reported quantity,
  the paper's statement next to our measurement, then what differs and why;
- ``summary.csv`` (the same rows) and one CSV per experiment table;
- PNG figures (matplotlib, optional; 100 dpi).

``scripts/reproduce_paper.py`` is the command-line wrapper.
"""

from __future__ import annotations

import csv
import math
import os
import platform
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch

from . import fig_6r, fig_torus
from .fig_common import ExperimentResult, Row, fmt_mm, limit_threads

__all__ = ["EXPERIMENTS", "PaperConfig", "RunSummary", "format_results_md", "run_all", "write_csv"]

EXPERIMENTS: dict[str, Callable[..., ExperimentResult]] = {
    "torus_batch": fig_torus.torus_batch,
    "fig07_one_step": fig_torus.torus_one_step,
    "fig09_online": fig_torus.torus_online,
    "fig11_samples": fig_6r.samples_sweep,
    "fig12_noise": fig_6r.noise_sweep,
    "fig13_psom": fig_6r.psom_6r,
    "fig14_tool": fig_6r.tool_adaptation_fig14,
    "fig15_bezier_spline": fig_6r.bezier_vs_spline,
}
"""Experiment name -> function (called with the keyword arguments of the config)."""

_PROGRESS = {"fig11_samples", "fig12_noise", "fig13_psom", "fig15_bezier_spline"}


@dataclass(frozen=True)
class PaperConfig:
    """The sizes of every experiment: ``kwargs[name]`` is passed to ``EXPERIMENTS[name]``.

    Attributes:
        name: the preset's name (``"full"``, ``"quick"``, ``"tiny"`` or your own).
        kwargs: per-experiment keyword arguments (missing experiments use their defaults).
    """

    name: str
    kwargs: dict[str, dict[str, Any]] = field(default_factory=dict)

    @classmethod
    def full(cls) -> PaperConfig:
        """The committed run (``docs/results``): paper-like sizes, ~5-10 min on 2 cores."""
        sigmas = (0.0, 0.5, 1.0, 2.0, 3.0, 4.0, 5.0)
        return cls(
            "full",
            {
                "torus_batch": {"n_test": 2000, "n_repeats": 20},
                "fig07_one_step": {"n_test": 2000},
                "fig09_online": {"n_samples": 5000, "n_test": 2000},
                "fig11_samples": {
                    "sizes": (100, 200, 364, 500, 729, 1000, 1458, 2187, 2916),
                    "n_test": 3000,
                    "n_repeats": 10,
                },
                "fig12_noise": {
                    "sizes": (729, 1458, 2187, 2916),
                    "sigmas_deg": sigmas,
                    "n_test": 3000,
                    "n_repeats": 3,
                },
                "fig13_psom": {
                    "sigmas_deg": sigmas,
                    "n_test": 3000,
                    "n_repeats": 2,
                    "ls_samples": 2916,
                },
                "fig14_tool": {
                    "deltas_deg": (15.0, 45.0, 90.0),
                    "checkpoints": (10, 27, 54, 100, 200, 400, 729, 1000, 2000),
                    "n_test": 3000,
                },
                "fig15_bezier_spline": {"n_samples": 30000, "n_test": 2000},
            },
        )

    @classmethod
    def quick(cls) -> PaperConfig:
        """``--quick``: every experiment at small sizes (well under 2 minutes)."""
        return cls(
            "quick",
            {
                "torus_batch": {"n_test": 500, "n_repeats": 2},
                "fig07_one_step": {"n_test": 500},
                "fig09_online": {"n_samples": 1000, "n_test": 500},
                "fig11_samples": {"sizes": (200, 729, 1458), "n_test": 500, "n_repeats": 1},
                "fig12_noise": {
                    "sizes": (729, 2187),
                    "sigmas_deg": (0.0, 2.0, 4.0),
                    "n_test": 500,
                    "n_repeats": 1,
                    "ridges": (0.0, "auto"),
                },
                "fig13_psom": {"sigmas_deg": (0.0, 2.0), "n_test": 300, "ls_samples": 1458},
                "fig14_tool": {
                    "deltas_deg": (15.0, 90.0),
                    "checkpoints": (10, 54, 200),
                    "n_test": 500,
                },
                "fig15_bezier_spline": {"n_samples": 2000, "n_test": 500},
            },
        )

    @classmethod
    def tiny(cls) -> PaperConfig:
        """For tests: every code path in seconds (the numbers mean little)."""
        return cls(
            "tiny",
            {
                "torus_batch": {"n_test": 100, "n_repeats": 1},
                "fig07_one_step": {"n_test": 100},
                "fig09_online": {"n_samples": 100, "n_test": 100, "snapshots": (1, 10, 100)},
                "fig11_samples": {"sizes": (100, 729), "n_test": 100, "n_repeats": 1},
                "fig12_noise": {
                    "sizes": (729,),
                    "sigmas_deg": (0.0, 2.0),
                    "n_test": 100,
                    "n_repeats": 1,
                },
                "fig13_psom": {"sigmas_deg": (0.0, 2.0), "n_test": 50, "ls_samples": 0},
                "fig14_tool": {"deltas_deg": (15.0,), "checkpoints": (10, 27), "n_test": 100},
                "fig15_bezier_spline": {
                    "deltas_deg": (45.0, 180.0),
                    "n_samples": 100,
                    "n_test": 100,
                },
            },
        )


@dataclass
class RunSummary:
    """What :func:`run_all` did.

    Attributes:
        results: experiment name -> its :class:`ExperimentResult`.
        seconds: experiment name -> wall time (s).
        files: every file written.
        total_seconds: wall time of the whole run.
        threads: the torch thread count used (``None``: left as it was).
    """

    results: dict[str, ExperimentResult]
    seconds: dict[str, float]
    files: list[Path]
    total_seconds: float
    threads: int | None = None

    @property
    def rows(self) -> list[Row]:
        return [r for res in self.results.values() for r in res.rows]


def write_csv(rows: Sequence[dict[str, Any]], path: str | Path) -> Path:
    """Write a list of flat dicts as CSV (header: the union of keys, first-seen order)."""
    p = Path(path)
    keys: list[str] = list(dict.fromkeys(k for r in rows for k in r))
    with p.open("w", newline="", encoding="utf-8") as f:
        w = csv.DictWriter(f, fieldnames=keys, extrasaction="ignore")
        w.writeheader()
        for r in rows:
            w.writerow({k: _csv_cell(r.get(k)) for k in keys})
    return p


def _csv_cell(v: Any) -> Any:
    if isinstance(v, float):
        return f"{v:.6g}"
    return "" if v is None else v


def run_all(
    out_dir: str | Path,
    config: PaperConfig | None = None,
    *,
    experiments: Sequence[str] | None = None,
    plots: bool = True,
    show_progress: bool = True,
    threads: int | None = 1,
    command: str | None = None,
) -> RunSummary:
    """Run the experiments of ``config`` (default :meth:`PaperConfig.full`), write every file.

    Args:
        out_dir: the output directory (created).
        config: the sizes.
        experiments: a subset of :data:`EXPERIMENTS` (default: all, in order).
        plots: draw PNG figures (needs matplotlib).
        show_progress: progress bars (tqdm if installed, else one line per step).
        threads: ``torch.set_num_threads`` during the run (default 1, see
            :func:`~paper.fig_common.limit_threads`); ``None`` leaves it.
        command: the command line to print at the top of ``results.md``.

    Returns:
        A :class:`RunSummary`.
    """
    cfg = config if config is not None else PaperConfig.full()
    names = list(EXPERIMENTS) if experiments is None else list(experiments)
    unknown = [n for n in names if n not in EXPERIMENTS]
    if unknown:
        raise ValueError(f"unknown experiments {unknown}; choose from {list(EXPERIMENTS)}")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    results: dict[str, ExperimentResult] = {}
    seconds: dict[str, float] = {}
    files: list[Path] = []
    t_all = time.perf_counter()
    with limit_threads(threads):
        for name in names:
            kw = dict(cfg.kwargs.get(name, {}))
            if name in _PROGRESS:
                kw.setdefault("show_progress", show_progress)
            if show_progress:
                print(f"== {name} {kw if kw else ''}", flush=True)
            t0 = time.perf_counter()
            res = EXPERIMENTS[name](**kw)
            seconds[name] = time.perf_counter() - t0
            results[name] = res
            for tname, table in res.tables.items():
                files.append(write_csv(table, out / f"{tname}.csv"))
            if plots:
                from .fig_plots import PLOTTERS

                for fname, fn in PLOTTERS.get(name, []):
                    if name == "fig14_tool" and not res.tables.get("fig14_tool"):
                        continue
                    files.append(fn(res, out / fname))
            if show_progress:
                print(f"   done in {seconds[name]:.1f} s", flush=True)
    total = time.perf_counter() - t_all
    summary = RunSummary(
        results=results, seconds=seconds, files=files, total_seconds=total, threads=threads
    )
    rows = summary.rows
    files.append(
        write_csv(
            [
                {
                    "figure": r.figure,
                    "quantity": r.quantity,
                    "paper": r.paper,
                    "ours": r.ours,
                    "note": r.note,
                }
                for r in rows
            ],
            out / "summary.csv",
        )
    )
    md = format_results_md(
        summary, cfg, command=command, figures=[f.name for f in files if f.suffix == ".png"]
    )
    p = out / "results.md"
    p.write_text(md, encoding="utf-8")
    files.append(p)
    return summary


# ------------------------------------------------------------------------------ results.md
def _esc(s: str) -> str:
    return s.replace("|", "\\|").replace("\n", " ")


def _md_table(headers: Sequence[str], rows: Sequence[Sequence[Any]]) -> str:
    out = ["| " + " | ".join(headers) + " |", "|" + "|".join("---" for _ in headers) + "|"]
    out += ["| " + " | ".join(_esc(str(c)) for c in r) + " |" for r in rows]
    return "\n".join(out)


def _details(results: dict[str, ExperimentResult]) -> list[str]:
    """Compact per-experiment tables (the full data are in the CSVs)."""
    out: list[str] = []
    r11 = results.get("fig11_samples")
    if r11:
        tab = r11.tables["fig11_samples"]
        methods = list(dict.fromkeys(r["method"] for r in tab))
        sizes = sorted({r["n_samples"] for r in tab})
        by = {(r["method"], r["n_samples"]): r for r in tab}
        out += [
            "### Fig. 11: error vs. training samples (σ = 2°, Θ_in(45°); mean / median, mm)",
            "",
            _md_table(
                ["m"] + [f"{m} interp." for m in methods] + [f"{m} extrap." for m in methods],
                [
                    [s]
                    + [
                        f"{by[(m, s)]['in_mean']:.4g} / {by[(m, s)]['in_median']:.4g}"
                        for m in methods
                    ]
                    + [
                        f"{by[(m, s)]['out_mean']:.4g} / {by[(m, s)]['out_median']:.4g}"
                        for m in methods
                    ]
                    for s in sizes
                ],
            ),
            "",
            f"ν = {r11.data['nu_mm']:.2f} mm (paper: 63.81 mm).",
            "",
        ]
    r12 = results.get("fig12_noise")
    if r12:
        tab = r12.tables["fig12_noise"]
        methods = list(dict.fromkeys(r["method"] for r in tab))
        sizes = sorted({r["n_samples"] for r in tab})
        sigmas = sorted({r["sigma_deg"] for r in tab})
        by12 = {(r["method"], r["n_samples"], r["sigma_deg"]): r for r in tab}
        nus = r12.data["nu_by_sigma"]
        for m in methods:
            out += [
                f"### Fig. 12: mean error vs. noise, Θ_in(90°), {m} (interp. / extrap., mm)",
                "",
                _md_table(
                    ["σ [°]", "ν(σ)"] + [f"m = {s}" for s in sizes],
                    [
                        [f"{g:g}", f"{nus[g]:.3g}"]
                        + [
                            f"{by12[(m, s, g)]['in_mean']:.3g} / {by12[(m, s, g)]['out_mean']:.3g}"
                            for s in sizes
                        ]
                        for g in sigmas
                    ],
                ),
                "",
            ]
    r13 = results.get("fig13_psom")
    if r13:
        tab = r13.tables["fig13_psom"]
        sigmas = sorted({r["sigma_deg"] for r in tab})
        by13 = {(r["model"], r["sigma_deg"]): r for r in tab}
        out += [
            "### Fig. 13: PSOM (3^6 lattice) vs. KB-Map, Θ_in(90°) (mean interp. / extrap., mm)",
            "",
            _md_table(
                ["model"] + [f"σ = {g:g}°" for g in sigmas],
                [
                    [n]
                    + [
                        f"{by13[(n, g)]['in_mean']:.3g} / {by13[(n, g)]['out_mean']:.3g}"
                        for g in sigmas
                    ]
                    for n in r13.data["names"]
                ],
            ),
            "",
        ]
    r14 = results.get("fig14_tool")
    if r14 and r14.tables.get("fig14_tool"):
        tab = r14.tables["fig14_tool"]
        methods = [m for m in dict.fromkeys(r["method"] for r in tab) if m != "initial"]
        cps = sorted({r["n_samples"] for r in tab if r["method"] != "initial"})
        deltas = list(dict.fromkeys(r["delta_deg"] for r in tab))
        by14 = {(r["delta_deg"], r["method"], r["n_samples"]): r for r in tab}
        out += ["### Fig. 14: tool adaptation, mean in-region error (mm) after n noisy samples", ""]
        rows = []
        for dd in deltas:
            init = by14[(dd, "initial", 0)]
            for m in methods:
                rows.append(
                    [f"{dd:g}", m, f"{init['noise_mm']:.3g}", f"{init['mean_mm']:.3g}"]
                    + [f"{by14[(dd, m, c)]['mean_mm']:.3g}" for c in cps]
                )
        out += [_md_table(["δ [°]", "learner", "ν", "n = 0"] + [f"n = {c}" for c in cps], rows), ""]
    r15 = results.get("fig15_bezier_spline")
    if r15:
        tab = r15.tables["fig15_bezier_spline"]
        deltas = list(dict.fromkeys(r["delta_deg"] for r in tab))
        ns = sorted({r["n_samples"] for r in tab})
        pick = [n for n in ns if n in (0, 10, 100, 1000, 10000) or n == ns[-1]]
        by15 = {(r["delta_deg"], r["variant"], r["n_samples"]): r["mean"] for r in tab}
        out += ["### Fig. 15: NLMS from a zero net, mean in-region error (mm)", ""]
        out += [
            _md_table(
                ["δ [°]", "basis"] + [f"n = {n}" for n in pick],
                [
                    [f"{dd:g}", lab] + [f"{by15[(dd, lab, n)]:.3g}" for n in pick]
                    for dd in deltas
                    for lab in r15.data["labels"]
                ],
            ),
            "",
        ]
    return out


def _differences(results: dict[str, ExperimentResult]) -> list[str]:
    out = ["## What differs from the paper, and why", ""]
    r11 = results.get("fig11_samples")
    if r11:
        nu = r11.data["nu_mm"]
        tab = r11.tables["fig11_samples"]
        at = {(r["method"], r["n_samples"]): r for r in tab}
        ls729 = at.get(("lstsq", 729))
        out.append(
            f"- **ν (Fig. 11)**: the paper reports ν = 63.81 mm; we compute {nu:.1f} mm "
            f"({100 * (nu / 63.81 - 1):+.0f}%) for the same protocol on a standard-DH arm with "
            "a = 200 mm, d = 0, α = 90° (MATH.md §7). The text does not give enough to recover the "
            "paper's arm exactly (convention, offsets or angle ranges); every 'below ν' comparison "
            "here uses our ν."
        )
        if ls729 is not None:
            out.append(
                f"- **Plain least squares at m ≈ 3^6 (Fig. 11, 12)**: the paper says the mean error drops "
                f"below ν with about 3^6 samples. With plain least squares (`ridge=0`) the m = 729 fit is a "
                f"square, ill-conditioned system that interpolates the noise: mean error "
                f"{fmt_mm(ls729['in_mean'])} here (MATH.md §6). The paper does not say which solver or "
                'regularisation it used; with the GCV ridge (`ridge="auto"`) the error is below ν '
                "already with fewer samples than 3^6 (see the table)."
            )
    r13 = results.get("fig13_psom")
    if r13:
        t0 = [r for r in r13.tables["fig13_psom"] if r["model"] == "PSOM"]
        if t0:
            first = min(t0, key=lambda r: r["sigma_deg"])
            out.append(
                f"- **PSOM at σ = {first['sigma_deg']:g}° (Fig. 13)**: our plain PSOM on the 3^6 lattice has a "
                f"mean interpolation error of {fmt_mm(first['in_mean'])}, below the paper's 'never below "
                "300 mm' for PSOM+. A plain PSOM passes exactly through its (here noise-free) nodes; "
                "PSOM+ trades that for smoothness, and the paper's PSOM+ settings (λ, training sets) are "
                "not given. Both are far from the KB-Map, which is exact from the same lattice."
            )
    out += [
        '- **GCV ridge on noise-free data**: `ridge="auto"` has λ = 0 among its candidates, but it is '
        "uninformative for a square system (m = N, on the Fig. 13 lattice and at m = 729: no residual "
        "degrees of freedom, and the library warns), so noise-free exactness is shown with plain "
        "least squares.",
        "- **Angle convention of the extrapolation sets**: Θ_out(δ) angles are used as drawn, up to "
        "±3δ (±270° at δ = 90°), not wrapped into [−180°, 180°). A KB-Map is 2π-periodic, so this "
        "changes nothing for it; a PSOM is a polynomial in the raw angle, so its extrapolation "
        "errors depend strongly on this convention (the Fig. 13 row reports the PSOM both ways; for "
        "the [0°, 160°] torus lattice wrapping would move test angles away from it). The paper does "
        "not say which it used. The Fig. 5 lattice spans ±144°, so part "
        "of its 'whole torus' test set is extrapolation for the PSOM.",
        "- **Fig. 9 sample counts** are the first checkpoint (on a 1-2-5 grid) at which the error is "
        "below the threshold, not exact counts. **Fig. 14**'s summary quotes one point of the learning "
        "curves (n = 400); the curves (CSV, figure) are not monotone for NLMS and mini-batch: "
        "replaying noisy samples can raise the error again.",
        "- **Θ_out(δ) (eq. 8)**: the text describes the extrapolation regions as having the volume of "
        "the training region, touching it in n − 1 dimensions, disjoint from it, and Θ_out as twelve "
        "times larger than Θ_in for d = 6: the 2d boxes sharing a face with Θ_in (one joint shifted by "
        "±2δ). Eq. (8) as printed swaps the roles (one joint inside, all others shifted; 192 times "
        "Θ_in's volume for d = 6). We use the face-adjacent reading (`kbmap_torch.sampling.theta_out`'s "
        "default) and also report Fig. 11's extrapolation on the literal eq. (8) (`out_literal_*` "
        "columns). For d = 2 (the torus 'band' region) both coincide.",
        "- **PSOM+ is not implemented** (Klanke & Ritter's smoothness-regularised PSOM, which the paper "
        "uses in Fig. 13). Fig. 13 here compares a plain PSOM on the noisy 3^6 lattice (queried by "
        "associative completion) and 'PSOM-LS' (the same Lagrange lattice fitted by GCV least squares "
        "to random samples; our stand-in, not PSOM+). A plain PSOM interpolates its noisy lattice "
        "exactly, so its noise sensitivity and its σ = 0 error differ from PSOM+'s.",
        "- **Parameters the paper does not give (our choices)**: Fig. 5 lattice knots equally spaced on "
        "the circle (−144°, −72°, 0°, 72°, 144°); Fig. 7 learning sample θ* = (45°, 90°); Fig. 9 and "
        "Fig. 15 use μ0 = 1 and noise-free samples; Fig. 14 uses the tool-adaptation defaults (NLMS "
        "μ0 = 0.5, mini-batch blocks of 27 presented 10 times with μ0 = 0.5, RLS prior strength 1e-3); "
        "the σ grid of Fig. 12/13, the sample counts and the numbers of repetitions are ours.",
        "- **The paper's figures are plots**; only its text is available here. The 'Paper' column quotes "
        "or paraphrases the text; where the text gives no number we say so, and no value is read off "
        "a plot.",
        "- KB-Maps use the spline basis everywhere (the paper: 'if not stated otherwise, KB-Map refers "
        "to the spline representation') except the Bézier variants of Fig. 15; all fits are float64.",
        "",
        "## Not reproduced",
        "",
        "- Fig. 16–18 (ARMAR-IIIa humanoid, real encoder and stereo-camera data): the data are not "
        "available.",
        "- PSOM+ (see above).",
        "- Fig. 3, 4, 8, 10 and 19 are illustrations (Fig. 8's regions are used as test regions).",
        "",
    ]
    return out


def format_results_md(
    summary: RunSummary,
    config: PaperConfig,
    *,
    command: str | None = None,
    figures: Sequence[str] = (),
) -> str:
    """The ``results.md`` text: command, summary table, figures, details, differences."""
    cmd = command or "python scripts/reproduce_paper.py --out docs/results"
    lines = [
        '# Reproducing Section IV of "Kinematic Bézier Maps" (Ulbrich et al.)',
        "",
        f"Regenerate with: `{cmd}` (preset `{config.name}`; every experiment is seeded).",
        "",
        f"Run: {summary.total_seconds / 60:.1f} min wall time on {platform.machine()} with "
        f"{summary.threads if summary.threads is not None else torch.get_num_threads()} torch "
        f"thread(s) ({os.cpu_count()} CPUs, possibly shared), torch {torch.__version__}, "
        f"Python {platform.python_version()}. Per experiment: "
        + ", ".join(f"{k} {v:.0f} s" for k, v in summary.seconds.items())
        + ".",
        "",
        "'Paper' is what the paper's text states (quoted or paraphrased); 'Ours' is measured by this "
        "run. Errors are end-effector position errors on noise-free test sets; 'interp.' = test set "
        "from the training region, 'extrap.' = Θ_out(δ) (eq. 8, read as the text describes it: "
        "see 'What differs'). Raw data: the CSV files beside this one.",
        "",
        "## Summary",
        "",
        _md_table(
            ["Fig.", "Quantity", "Paper (text)", "Ours (measured)", "Note"],
            [[r.figure, r.quantity, r.paper, r.ours, r.note] for r in summary.rows],
        ),
        "",
    ]
    if figures:
        lines += ["## Figures", ""]
        lines += [f"![{f}]({f})" for f in figures]
        lines.append("")
    lines += ["## Details", ""] + _details(summary.results)
    lines += _differences(summary.results)
    lines += ["## Settings", ""]
    for name, res in summary.results.items():
        lines.append(f"- `{name}`: " + ", ".join(f"{k}={_short(v)}" for k, v in res.params.items()))
    lines.append("")
    return "\n".join(lines)


def _short(v: Any) -> str:
    if isinstance(v, float):
        return f"{v:g}" if math.isfinite(v) else str(v)
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_short(x) for x in v) + "]"
    return str(v)
