"""Figures for the paper experiments (matplotlib, an optional extra, imported lazily; Agg backend).

Each ``plot_*`` function takes the :class:`~paper.fig_common.ExperimentResult`
of one experiment and a file path, writes one PNG and returns the path. Lengths are drawn in
millimetres.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from pathlib import Path
from typing import Any

import torch
from torch import Tensor

from .fig_common import ExperimentResult

__all__ = [
    "PLOTTERS",
    "plot_fig01",
    "plot_fig02",
    "plot_fig05",
    "plot_fig06",
    "plot_fig07",
    "plot_fig09",
    "plot_fig11",
    "plot_fig12",
    "plot_fig13",
    "plot_fig14",
    "plot_fig15",
]

F64 = torch.float64
DEG = math.pi / 180.0
DPI = 100


def _plt() -> Any:
    try:
        import matplotlib
    except ImportError as exc:  # pragma: no cover - optional extra
        raise ImportError("plotting needs matplotlib: pip install 'kbmap_torch[plot]'") from exc
    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt

    return plt


def _save(fig: Any, path: str | Path) -> Path:
    """Write ``fig`` as a PNG at :data:`DPI`, quantised to a 256-colour palette (3-4x smaller)."""
    import io

    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    buf = io.BytesIO()
    fig.savefig(buf, dpi=DPI, format="png")
    _plt().close(fig)
    try:
        from PIL import Image  # a matplotlib dependency
    except ImportError:  # pragma: no cover
        p.write_bytes(buf.getvalue())
        return p
    buf.seek(0)
    with Image.open(buf) as img:
        img.convert("RGB").quantize(colors=256).save(p, optimize=True)
    return p


# ------------------------------------------------------------------------------ 3-D helpers
def _surface_xyz(fn: Callable[[Tensor], Tensor], lo: float, hi: float, n: int) -> Tensor:
    a = torch.linspace(lo, hi, n, dtype=F64)
    t = torch.stack(torch.meshgrid(a, a, indexing="ij"), -1).reshape(-1, 2)
    with torch.no_grad():
        return (fn(t).to(F64) * 1000.0).reshape(n, n, 3)


def _draw_surface(ax: Any, xyz: Tensor, **kw: Any) -> None:
    x, y, z = (xyz[..., i].numpy() for i in range(3))
    ax.plot_surface(x, y, z, rstride=1, cstride=1, linewidth=0.2, antialiased=True, **kw)


def _draw_wire(ax: Any, xyz: Tensor, **kw: Any) -> None:
    x, y, z = (xyz[..., i].numpy() for i in range(3))
    ax.plot_wireframe(x, y, z, linewidth=0.3, **kw)


def _draw_net(ax: Any, net: Tensor, cyclic: bool = True) -> None:
    """The 3x3 control net of a 2-joint model (blue), cyclic for the spline's segment centres."""
    g = net.detach().to(F64).reshape(3, 3, 3) * 1000.0
    for i in range(3):
        for j in range(3):
            for di, dj in ((1, 0), (0, 1)):
                ii, jj = i + di, j + dj
                if not cyclic and (ii > 2 or jj > 2):
                    continue
                a, b = g[i, j], g[ii % 3, jj % 3]
                ax.plot(*[[float(a[k]), float(b[k])] for k in range(3)], color="tab:blue", lw=0.8)
    pts = g.reshape(-1, 3)
    ax.scatter(pts[:, 0], pts[:, 1], pts[:, 2], color="tab:blue", s=8)


def _points(ax: Any, x: Tensor, color: str = "red", s: float = 10) -> None:
    p = x.detach().to(F64).reshape(-1, 3) * 1000.0
    ax.scatter(p[:, 0], p[:, 1], p[:, 2], color=color, s=s, depthshade=False)


def _axes3d(
    fig: Any, pos: int | tuple[int, int, int], title: str, lim: float | None = 200.0
) -> Any:
    args = (pos // 100, pos // 10 % 10, pos % 10) if isinstance(pos, int) else pos
    ax = fig.add_subplot(*args, projection="3d")
    ax.set_title(title, fontsize=9)
    if lim is not None:
        ax.set_xlim(-lim, lim)
        ax.set_ylim(-lim, lim)
        ax.set_zlim(-lim, lim)
    ax.set_box_aspect((1, 1, 1))
    ax.tick_params(labelsize=6)
    ax.set_xlabel("x [mm]", fontsize=7)
    ax.set_ylabel("y [mm]", fontsize=7)
    ax.set_zlabel("z [mm]", fontsize=7)
    return ax


def _torus(res: ExperimentResult) -> Any:
    return res.data["robot"]


# ------------------------------------------------------------------------------ panel helpers
def _figure3d(title: str, lim: float | None = 200.0) -> tuple[Any, Any]:
    """A one-panel 3-D figure (5 x 4.6 in), axes in mm within ``±lim``."""
    fig = _plt().figure(figsize=(5, 4.6))
    return fig, _axes3d(fig, 111, title, lim=lim)


def _draw_model(ax: Any, model: Callable[[Tensor], Tensor], n: int = 37) -> None:
    """A 2-joint model's surface over the whole torus [-π, π]² (green, ``n x n`` grid)."""
    _draw_surface(ax, _surface_xyz(model, -math.pi, math.pi, n), color="tab:green", alpha=0.55)


def _draw_torus_wire(ax: Any, fk: Callable[[Tensor], Tensor], color: str) -> None:
    """The true surface ``fk`` over [-π, π]² as a grey 25 x 25 wireframe."""
    _draw_wire(ax, _surface_xyz(fk, -math.pi, math.pi, 25), color=color)


def _panel_row(n: int, width: float, height: float) -> tuple[Any, Any]:
    """A figure with ``n`` 2-D panels side by side (``width x height`` in each); ``(fig, axes)``."""
    fig, axes = _plt().subplots(1, n, figsize=(width * n, height), squeeze=False)
    return fig, axes[0]


def _style(
    ax: Any, title: str, xlabel: str, ylabel: str, *, logx: bool = False, logy: bool = False
) -> None:
    """The 2-D panel finish every curve figure shares: scales, labels, title, grid, legend."""
    if logx:
        ax.set_xscale("log")
    if logy:
        ax.set_yscale("log")
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    ax.set_title(title, fontsize=9)
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=7)


def _finish(fig: Any, path: str | Path) -> Path:
    """Lay out ``fig`` and write it (:func:`_save`)."""
    fig.tight_layout()
    return _save(fig, path)


# ------------------------------------------------------------------------------ torus figures
def plot_fig01(res: ExperimentResult, path: str | Path) -> Path:
    """Fig. 1: the KB-Map learned from 25 noise-free samples, whole torus, with its control net."""
    fig, ax = _figure3d("Fig. 1: KB-Map from 25 noise-free samples in [0°,160°]²", lim=320.0)
    kb = res.data["kb1"]
    _draw_model(ax, kb)
    _draw_net(ax, kb.control_net)
    _points(ax, _torus(res).position(res.data["grid"]))
    return _finish(fig, path)


def plot_fig02(res: ExperimentResult, path: str | Path) -> Path:
    """Fig. 2: the 5x5 PSOM from the same grid, on its lattice and over the whole parameter space."""
    plt = _plt()
    fig = plt.figure(figsize=(9, 4.4))
    rob, psom = _torus(res), res.data["psom2"]
    lo, hi = res.data["box"]
    for k, (a, b, lim, title) in enumerate(
        [
            (lo, hi, 200.0, "on its lattice [0°,160°]²"),
            (-math.pi, math.pi, 500.0, "whole parameter space (cut at 500 mm)"),
        ]
    ):
        ax = _axes3d(fig, 121 + k, f"Fig. 2: PSOM {title}", lim=lim)
        _draw_torus_wire(ax, rob.position, "0.6")
        xyz = _surface_xyz(psom, a, b, 37)
        # Hide the faces beyond the display box instead of squashing them onto its walls.
        xyz = torch.where((xyz.abs() > lim).any(-1, keepdim=True), torch.nan, xyz)
        _draw_surface(ax, xyz, color="tab:orange", alpha=0.6)
        _points(ax, rob.position(res.data["grid"]))
    return _finish(fig, path)


def plot_fig05(res: ExperimentResult, path: str | Path) -> Path:
    """Fig. 5: the PSOM lattice over the whole torus, trained with σ = 2° angle noise."""
    fig, ax = _figure3d("Fig. 5: PSOM 5x5 over the whole torus, σ = 2°")
    psom = res.data["psom5"]
    xyz = _surface_xyz(lambda s: psom(s)[..., 2:], -math.pi, math.pi, 37)
    _draw_surface(ax, xyz.clamp(-250.0, 250.0), color="tab:orange", alpha=0.6)
    _points(ax, res.data["psom5_train"][1])
    return _finish(fig, path)


def plot_fig06(res: ExperimentResult, path: str | Path) -> Path:
    """Fig. 6: the KB-Map from 25 random noisy samples in the box, over the whole torus."""
    fig, ax = _figure3d("Fig. 6: KB-Map, 25 random samples in [0°,160°]², σ = 2°", lim=320.0)
    kb = res.data["kb6"]
    _draw_model(ax, kb)
    _draw_net(ax, kb.control_net)
    _points(ax, res.data["kb6_train"][1])
    return _finish(fig, path)


def plot_fig07(res: ExperimentResult, path: str | Path) -> Path:
    """Fig. 7: the model after one NLMS step; the new torus (a_2 = 100 mm) as a wireframe."""
    fig, ax = _figure3d("Fig. 7: one NLMS step after the minor radius doubled", lim=220.0)
    _draw_torus_wire(ax, res.data["new_robot"].position, "0.55")
    _draw_model(ax, res.data["model"])
    _points(ax, res.data["x_star"], color="blue", s=70)
    return _finish(fig, path)


def plot_fig09(res: ExperimentResult, path: str | Path) -> Path:
    """Fig. 9: snapshots of the net unfolding from zero, and the error against samples."""
    from kbmap_torch.layer import KBMapLayer

    plt = _plt()
    snaps: dict[int, Tensor] = res.data["snapshots"]
    fig = plt.figure(figsize=(11, 6.2))
    for k, (n, net) in enumerate(sorted(snaps.items())[:5]):
        ax = _axes3d(fig, (2, 3, k + 1), f"after {n} sample{'s' if n > 1 else ''}", lim=320.0)
        layer = KBMapLayer("RR", 3, dtype=F64)
        with torch.no_grad():
            layer.control_net.copy_(net)
        _draw_model(ax, layer, n=25)
        _draw_net(ax, net)
    ax2 = fig.add_subplot(2, 3, 6)
    tab = [r for r in res.tables["fig09_online"] if r["n_samples"] > 0]
    ax2.loglog(
        [r["n_samples"] for r in tab],
        [max(r["mean"], 1e-12) for r in tab],
        "o-",
        ms=3,
        label="mean",
    )
    ax2.loglog(
        [r["n_samples"] for r in tab], [max(r["max"], 1e-12) for r in tab], "--", label="max"
    )
    _style(
        ax2,
        "Fig. 9: unfolding from a zero net",
        "samples learned (NLMS, μ0 = 1)",
        "error on the whole torus [mm]",
    )
    return _finish(fig, path)


# ------------------------------------------------------------------------------ 6R figures
def plot_fig11(res: ExperimentResult, path: str | Path) -> Path:
    """Fig. 11: error against the number of samples (mean, median, IQR), interpolation/extrapolation."""
    tab = res.tables["fig11_samples"]
    methods = list(dict.fromkeys(r["method"] for r in tab))
    fig, axes = _panel_row(len(methods), 5.2, 4.2)
    nu = res.data["nu_mm"]
    for ax, meth in zip(axes, methods, strict=True):
        rs = [r for r in tab if r["method"] == meth]
        m = [r["n_samples"] for r in rs]
        ax.fill_between(
            m,
            [r["in_q25"] for r in rs],
            [r["in_q75"] for r in rs],
            color="tab:green",
            alpha=0.35,
            label="interp. IQR",
        )
        ax.plot(m, [r["in_mean"] for r in rs], "-o", color="darkgreen", ms=3, label="interp. mean")
        ax.plot(m, [r["in_median"] for r in rs], "--", color="darkgreen", label="interp. median")
        ax.fill_between(
            m,
            [r["out_q25"] for r in rs],
            [r["out_q75"] for r in rs],
            color="tab:blue",
            alpha=0.25,
            label="extrap. IQR",
        )
        ax.plot(m, [r["out_median"] for r in rs], "--", color="tab:blue", label="extrap. median")
        ax.axhline(nu, color="0.5", lw=1.2, label=f"ν = {nu:.1f} mm")
        ax.axvline(729, color="0.8", lw=0.8, ls=":")
        _style(
            ax,
            f"Fig. 11: σ = 2°, Θ_in(45°), {meth}",
            "training samples m",
            "position error [mm]",
            logx=True,
            logy=True,
        )
    return _finish(fig, path)


def plot_fig12(res: ExperimentResult, path: str | Path) -> Path:
    """Fig. 12: mean error against noise σ for several sizes (solid interpolation, dashed extrapolation)."""
    plt = _plt()
    tab = res.tables["fig12_noise"]
    methods = list(dict.fromkeys(r["method"] for r in tab))
    sizes = sorted({r["n_samples"] for r in tab})
    fig, axes = _panel_row(len(methods), 5.2, 4.2)
    cmap = plt.get_cmap("viridis")
    for ax, meth in zip(axes, methods, strict=True):
        for i, m in enumerate(sizes):
            rs = sorted(
                (r for r in tab if r["method"] == meth and r["n_samples"] == m),
                key=lambda r: r["sigma_deg"],
            )
            c = cmap(i / max(1, len(sizes) - 1))
            s = [r["sigma_deg"] for r in rs]
            ax.plot(s, [r["in_mean"] for r in rs], "-o", ms=3, color=c, label=f"m = {m}")
            ax.plot(s, [r["out_mean"] for r in rs], "--", color=c)
        nus = res.data["nu_by_sigma"]
        ax.plot(sorted(nus), [nus[k] for k in sorted(nus)], color="0.5", lw=1.5, label="ν(σ)")
        # Linear axes show the proportionality; exploded fits (lstsq at m = 3^6) leave the chart.
        ax.set_ylim(0.0, 3.0 * max(max(nus.values()), 1e-3))
        ax.set_xlim(left=0.0)
        _style(
            ax,
            f"Fig. 12: Θ_in(90°), {meth} (dashed: Θ_out; clipped at 3 ν)",
            "joint noise σ [deg]",
            "mean position error [mm]",
        )
    return _finish(fig, path)


def plot_fig13(res: ExperimentResult, path: str | Path) -> Path:
    """Fig. 13: PSOM (3^6 lattice) vs KB-Maps against noise (solid interpolation, dashed extrapolation)."""
    tab = res.tables["fig13_psom"]
    fig, (ax,) = _panel_row(1, 6.4, 4.4)
    for i, name in enumerate(res.data["names"]):
        rs = sorted((r for r in tab if r["model"] == name), key=lambda r: r["sigma_deg"])
        c = f"C{i}"
        s = [r["sigma_deg"] for r in rs]
        ax.plot(s, [max(r["in_mean"], 1e-9) for r in rs], "-o", ms=3, color=c, label=name)
        ax.plot(s, [max(r["out_mean"], 1e-9) for r in rs], "--", color=c)
    _style(
        ax,
        "Fig. 13: PSOM vs KB-Map, Θ_in(90°) (dashed: Θ_out(90°); below 0.01 mm not shown)",
        "joint noise σ [deg]",
        "mean position error [mm]",
        logy=True,
    )
    ax.set_ylim(bottom=1e-2)
    return _finish(fig, path)


def plot_fig14(res: ExperimentResult, path: str | Path) -> Path:
    """Fig. 14: tool adaptation, error against samples per δ and learner; ν as a grey line."""
    rows = res.tables.get("fig14_tool", [])
    deltas = list(dict.fromkeys(r["delta_deg"] for r in rows))
    fig, axes = _panel_row(max(1, len(deltas)), 4.2, 3.9)
    for ax, dd in zip(axes, deltas, strict=False):
        rs = [r for r in rows if r["delta_deg"] == dd]
        init = next(r for r in rs if r["method"] == "initial")
        methods = [m for m in dict.fromkeys(r["method"] for r in rs) if m != "initial"]
        for i, meth in enumerate(methods):
            mr = [r for r in rs if r["method"] == meth]
            n = [r["n_samples"] for r in mr]
            ax.plot(n, [r["mean_mm"] for r in mr], "-o", ms=3, color=f"C{i}", label=meth)
            if mr[0]["extrap_mean_mm"] is not None:
                ax.plot(n, [r["extrap_mean_mm"] for r in mr], "--", color=f"C{i}")
        ax.axhline(init["mean_mm"], color="k", lw=0.8, ls=":", label="initial")
        ax.axhline(init["noise_mm"], color="0.5", lw=1.5, label="ν (noise)")
        _style(
            ax,
            f"Fig. 14: tool a6 200->400 mm, δ = {dd:g}°",
            "training samples",
            "mean position error [mm]",
            logx=True,
            logy=True,
        )
    return _finish(fig, path)


def plot_fig15(res: ExperimentResult, path: str | Path) -> Path:
    """Fig. 15: NLMS from zero, Bézier (α = 45°, 60°) vs spline, per training region."""
    tab = res.tables["fig15_bezier_spline"]
    deltas = list(dict.fromkeys(r["delta_deg"] for r in tab))
    fig, axes = _panel_row(len(deltas), 4.2, 3.9)
    colors = {"spline": "tab:red"}
    for ax, dd in zip(axes, deltas, strict=True):
        for i, lab in enumerate(res.data["labels"]):
            rs = [
                r
                for r in tab
                if r["delta_deg"] == dd and r["variant"] == lab and r["n_samples"] > 0
            ]
            ax.plot(
                [r["n_samples"] for r in rs],
                [r["mean"] for r in rs],
                "-",
                ms=3,
                color=colors.get(lab, ("tab:blue", "tab:green", "tab:purple")[i % 3]),
                label=lab,
            )
        _style(
            ax,
            f"Fig. 15: Θ_in({dd:g}°)",
            "samples learned (NLMS from zero)",
            "mean position error [mm]",
            logx=True,
            logy=True,
        )
    return _finish(fig, path)


PLOTTERS: dict[str, list[tuple[str, Callable[[ExperimentResult, str | Path], Path]]]] = {
    "torus_batch": [
        ("fig01_kbmap_torus.png", plot_fig01),
        ("fig02_psom_torus.png", plot_fig02),
        ("fig05_psom_noisy_torus.png", plot_fig05),
        ("fig06_kbmap_noisy_torus.png", plot_fig06),
    ],
    "fig07_one_step": [("fig07_one_step.png", plot_fig07)],
    "fig09_online": [("fig09_online.png", plot_fig09)],
    "fig11_samples": [("fig11_samples.png", plot_fig11)],
    "fig12_noise": [("fig12_noise.png", plot_fig12)],
    "fig13_psom": [("fig13_psom.png", plot_fig13)],
    "fig14_tool": [("fig14_tool.png", plot_fig14)],
    "fig15_bezier_spline": [("fig15_bezier_spline.png", plot_fig15)],
}
"""Experiment name -> the (file name, plot function) pairs drawn from its result."""
