"""The paper experiments at tiny sizes: each function runs and shows the paper's key facts.

Sizes are chosen so that each fact is robust (seeded, margins of several times); the numbers
themselves are produced by the full run in docs/results.
"""

from __future__ import annotations

import math
from collections.abc import Iterator
from pathlib import Path

import pytest
from paper import fig_6r, fig_torus
from paper.fig_common import error_stats, fmt_mm, limit_threads
from paper.paper import EXPERIMENTS, PaperConfig, RunSummary, run_all


@pytest.fixture(autouse=True, scope="module")
def _one_thread() -> Iterator[None]:
    # Small per-sample ops and medium SVDs are much slower with 2 threads on a loaded machine.
    with limit_threads(1):
        yield


def test_torus_kbmap_is_exact_and_psom_extrapolates_worse() -> None:
    res = fig_torus.torus_batch(n_test=200, n_repeats=1)
    s = res.data["summary"]
    # Fig. 1: noise-free KB-Map is exact inside and outside the training box (< 1e-9 m).
    for region in ("in", "band", "whole"):
        assert s["kb1"][region + "_max"] < 1e-6, (region, s["kb1"])
        assert s["kb9"][region + "_max"] < 1e-6, (region, s["kb9"])
    # Fig. 2: the PSOM interpolates well (< 1 mm) but extrapolates badly (> 50 mm mean).
    assert s["psom2"]["in_max"] < 1.0
    assert s["psom2"]["band"] > 50.0 and s["psom2"]["whole"] > 50.0
    # Fig. 5/6: with noise, the KB-Map from the same data beats the PSOM on the whole torus.
    assert s["kb5"]["whole"] < s["psom5"]["whole"]
    assert s["kb6"]["band"] < s["psom6"]["band"]
    assert 1.0 < res.data["nu_mm"] < 10.0
    assert {r.figure for r in res.rows} == {"Fig. 1", "Fig. 2", "Fig. 5", "Fig. 6"}
    assert {t["region"] for t in res.tables["torus_batch"]} == {"in", "band", "whole"}


def test_one_nlms_step_learns_the_sample_and_only_its_neighbourhood() -> None:
    res = fig_torus.torus_one_step(n_test=300)
    tab = {r["region"]: r for r in res.tables["fig07_one_step"]}
    at = tab["θ*"]
    assert abs(at["before_mean"] - 50.0) < 1e-6  # a_2 grew by 50 mm: the point moved radially
    assert at["after_mean"] < 1e-9
    assert tab["±5°"]["after_mean"] < 0.2 * tab["±5°"]["before_mean"]
    assert tab["whole"]["after_mean"] > 0.8 * tab["whole"]["before_mean"]  # only local


def test_online_net_unfolds_from_zero() -> None:
    res = fig_torus.torus_online(n_samples=600, n_test=200, snapshots=(1, 10))
    tab = res.tables["fig09_online"]
    assert tab[0]["n_samples"] == 0 and tab[-1]["n_samples"] == 600
    assert tab[-1]["mean"] < 1e-3 * tab[0]["mean"]
    assert set(res.data["snapshots"]) == {1, 10, 600}
    assert fig_torus.log_checkpoints(60) == [1, 2, 5, 10, 20, 50, 60]


def test_gcv_ridge_beats_plain_lstsq_at_3_pow_6_noisy_samples() -> None:
    res = fig_6r.samples_sweep(sizes=(729,), n_test=200, n_repeats=1)
    by = {r["method"]: r for r in res.tables["fig11_samples"]}
    assert by["ridge=auto"]["in_mean"] < 0.1 * by["lstsq"]["in_mean"]
    assert by["ridge=auto"]["in_mean"] < res.data["nu_mm"]
    assert 40.0 < res.data["nu_mm"] < 65.0  # ~51 mm with standard DH (MATH.md §7)
    with pytest.raises(ValueError, match="increasing"):
        fig_6r.samples_sweep(sizes=(729, 100))


def test_noise_sweep_is_exact_without_noise() -> None:
    res = fig_6r.noise_sweep(
        sizes=(729,), sigmas_deg=(0.0, 2.0), n_test=200, n_repeats=1, ridges=(0.0,)
    )
    by = {(r["sigma_deg"]): r for r in res.tables["fig12_noise"]}
    assert by[0.0]["in_mean"] < 1e-6 and by[0.0]["out_mean"] < 1e-6
    assert by[2.0]["in_mean"] > 1.0
    assert res.data["nu_by_sigma"][0.0] == 0.0


def test_psom_cannot_represent_the_6r_fk_but_the_kbmap_can() -> None:
    res = fig_6r.psom_6r(sigmas_deg=(0.0,), n_test=200, ls_samples=800)
    by = {r["model"]: r for r in res.tables["fig13_psom"]}
    assert by["PSOM"]["in_mean"] > 50.0
    assert by["PSOM"]["out_mean"] > 3 * by["PSOM"]["in_mean"]  # heavy-tailed: far from the lattice
    assert by["KB-Map same lattice, lstsq"]["in_mean"] < 1e-6
    assert by["KB-Map same lattice, lstsq"]["out_mean"] < 1e-6
    assert by["PSOM-LS, 800 random samples"]["in_mean"] > 50.0


def test_tool_adaptation_wrapper() -> None:
    res = fig_6r.tool_adaptation_fig14(deltas_deg=(15.0,), checkpoints=(10, 54), n_test=100)
    rows = res.tables["fig14_tool"]
    init = next(r for r in rows if r["method"] == "initial")
    rls = [r for r in rows if r["method"] == "rls"]
    assert rls[-1]["mean_mm"] < init["mean_mm"]
    assert len(res.rows) == 1 and res.rows[0].figure == "Fig. 14"


def test_bezier_vs_spline_from_zero() -> None:
    res = fig_6r.bezier_vs_spline(deltas_deg=(180.0,), n_samples=200, n_test=100)
    tab = res.tables["fig15_bezier_spline"]
    final = {r["variant"]: r["mean"] for r in tab if r["n_samples"] == 200}
    assert set(final) == {"Bézier α=45°", "Bézier α=60°", "spline"}
    assert all(math.isfinite(v) for v in final.values())
    # Θ_in(180°): the Bézier form cannot learn, the spline does (paper Fig. 15).
    assert final["spline"] < final["Bézier α=45°"]


def test_helpers() -> None:
    import torch

    st = error_stats(torch.tensor([1.0, 2.0, 3.0, 10.0], dtype=torch.float64))
    assert st["mean"] == 4.0 and st["max"] == 10.0 and st["median"] == 2.5
    assert fmt_mm(0.0) == "0 mm" and fmt_mm(51.234) == "51.2 mm" and fmt_mm(1e-13) == "1.0e-13 mm"
    with pytest.raises(ValueError, match="threads"):
        with limit_threads(0):
            pass


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, RunSummary]:
    out = tmp_path_factory.mktemp("paper_tiny")
    with limit_threads(1):
        return out, run_all(out, PaperConfig.tiny(), plots=False, show_progress=False)


def test_run_all_tiny_writes_results_and_csvs(tiny_run: tuple[Path, RunSummary]) -> None:
    out, summary = tiny_run
    assert set(summary.results) == set(EXPERIMENTS)
    md = (out / "results.md").read_text(encoding="utf-8")
    assert "Regenerate with: `python scripts/reproduce_paper.py" in md
    assert "| Fig. 1 |" in md and "| Fig. 15 |" in md and "63.81 mm" in md
    assert "PSOM+" in md and "not implemented" in md.lower()
    for name in ("summary.csv", "torus_batch.csv", "fig11_samples.csv", "fig15_bezier_spline.csv"):
        assert (out / name).stat().st_size > 0
    assert not list(out.glob("*.png"))
    with pytest.raises(ValueError, match="unknown experiments"):
        run_all(out, PaperConfig.tiny(), experiments=["fig99"])


def test_plots_are_written_small(tiny_run: tuple[Path, RunSummary], tmp_path: Path) -> None:
    """One 3-D and one 2-D figure here; all eleven in the slow --quick test."""
    from paper.fig_plots import PLOTTERS, plot_fig01, plot_fig11

    _, summary = tiny_run
    assert sum(len(v) for v in PLOTTERS.values()) == 11
    for fn, name in ((plot_fig01, "torus_batch"), (plot_fig11, "fig11_samples")):
        p = fn(summary.results[name], tmp_path / f"{name}.png")
        assert p.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
        assert 5_000 < p.stat().st_size < 300_000


@pytest.mark.slow
def test_reproduce_script_quick(tmp_path: Path) -> None:
    """The documented ``--quick`` smoke run, end to end (figures included)."""
    import importlib.util

    path = Path(__file__).resolve().parents[1] / "scripts" / "reproduce_paper.py"
    spec = importlib.util.spec_from_file_location("reproduce_paper", path)
    assert spec is not None and spec.loader is not None
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    assert mod.main(["--quick", "--out", str(tmp_path), "--no-progress"]) == 0
    assert (tmp_path / "results.md").exists() and len(list(tmp_path.glob("*.png"))) == 11
