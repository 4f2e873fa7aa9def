r"""The 2R torus experiments of the paper's Sec. IV-A: Fig. 1, 2, 5, 6 (batch), 7 and 9 (online).

The mechanism (``robots.load("paper_2r")``): standard DH, ``a_1`` = 100 mm, ``α_1`` = 90°,
``a_2`` = 50 mm, ``d`` = 0; its workspace is a torus with major radius 100 mm and minor radius
50 mm. Angles below are in degrees in the arguments and radians inside.

Test regions for the batch experiments, all noise-free:

- ``"in"``: uniform in the training box ``[0°, 160°]²`` (interpolation);
- ``"band"``: eq. (8) around the box (centre 80°, δ = 80°): one angle inside the box's range,
  the other within one box width outside it (the paper's Fig. 8 red regions: "only one of the
  angle parameters lies outside the interval used for training");
- ``"whole"``: uniform on the whole torus ``[−180°, 180°]²``.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import torch
from torch import Tensor

from kbmap_torch.layer import KBMapLayer
from kbmap_torch.online import nlms_update
from kbmap_torch.sampling import theta_out

from .fig_common import ExperimentResult, Row, error_stats, errors_mm, fmt_mm, quiet_fits
from .psom import PSOM

__all__ = [
    "circle_knots",
    "log_checkpoints",
    "psom_fk",
    "torus_batch",
    "torus_robot",
    "torus_one_step",
    "torus_online",
]

F64 = torch.float64
DEG = math.pi / 180.0


def torus_robot(a2: float = 0.05) -> Any:
    """The paper's 2R mechanism (``paper_2r``), or the same with another minor radius ``a2`` (m)."""
    from kbmap_torch.robots import dh_urdf, load, load_urdf

    if a2 == 0.05:
        return load("paper_2r")
    urdf = dh_urdf([0.1, float(a2)], [0.0, 0.0], [math.pi / 2, 0.0], name="paper_2r_modified")
    return load_urdf(urdf, "tool0")


def circle_knots(n: int, dtype: torch.dtype = F64) -> Tensor:
    """``n`` angles equally spaced on the circle and centred on 0 (5 -> −144°, −72°, …, 144°)."""
    return (torch.arange(n, dtype=dtype) - (n - 1) / 2.0) * (2.0 * math.pi / n)


def psom_fk(psom: PSOM, theta: Tensor, n_joints: int) -> Tensor:
    """FK of a PSOM whose reference vectors are ``[θ_a, x_a]``: completion with θ known.

    ``theta (..., d) -> x (..., out − d)``. With noise-free angles at the nodes the angle part is
    the identity and this equals ``psom(theta)[..., d:]``; with noisy node angles it is the best
    match ``s*`` with ``θ(s*) = θ`` (paper Fig. 5: the lattice passes through the noisy data).
    """
    out = psom.out_features
    mask = torch.zeros(out, dtype=torch.bool)
    mask[:n_joints] = True
    x = torch.cat([theta.to(psom.dtype), theta.new_zeros(theta.shape[:-1] + (out - n_joints,))], -1)
    return psom.complete(x, mask).value[..., n_joints:]


def _uniform_box(n: int, lo: float, hi: float, gen: torch.Generator) -> Tensor:
    return lo + (hi - lo) * torch.rand(n, 2, generator=gen, dtype=F64)


def _test_sets(
    rob: Any, box: tuple[float, float], n_test: int, gen: torch.Generator
) -> dict[str, tuple[Tensor, Tensor]]:
    lo, hi = box
    centre, half = (lo + hi) / 2.0, (hi - lo) / 2.0
    sets = {
        "in": _uniform_box(n_test, lo, hi, gen),
        "band": theta_out(half, n_test, 2, gen) + centre,
        "whole": _uniform_box(n_test, -math.pi, math.pi, gen),
    }
    return {k: (t, rob.position(t)) for k, t in sets.items()}


def _kbmap(theta: Tensor, target: Tensor, ridge: float | str = 0.0) -> KBMapLayer:
    layer = KBMapLayer("RR", 3, dtype=F64)
    with quiet_fits():
        layer.fit_exact(theta, target, ridge=ridge)
    return layer


# --------------------------------------------------------------------------------- Fig. 1/2/5/6
def torus_batch(
    *,
    n_test: int = 2000,
    n_repeats: int = 10,
    noise_deg: float = 2.0,
    lattice: int = 5,
    box_deg: tuple[float, float] = (0.0, 160.0),
    seed: int = 0,
) -> ExperimentResult:
    """Fig. 1, 2, 5, 6: KB-Map and a 5x5 PSOM on the torus, noise-free and with joint noise.

    Models (errors on the three test regions of the module docstring):

    - Fig. 1: KB-Map from the ``lattice²`` noise-free grid samples in the box (exact fit);
      also from only ``3² = 9`` random samples ("9 points would suffice").
    - Fig. 2: PSOM with a ``lattice x lattice`` lattice on the same grid.
    - Fig. 5: PSOM whose lattice covers the whole torus (knots equally spaced on the circle),
      angles observed with σ = ``noise_deg``; its reference vectors are ``[θ_observed, x]`` and
      it is queried by completion (:func:`psom_fk`). The KB-Map from the same 25 samples is
      given for comparison.
    - Fig. 6: KB-Map from 25 *uniformly random* samples in the box with noisy angles, and the
      PSOM from the noisy grid in the box.

    Noisy cases are repeated ``n_repeats`` times (new samples and noise); reported means are
    means over repetitions of the per-run mean error. Returns an :class:`ExperimentResult`
    named ``"torus_batch"``.
    """
    if n_test < 1 or n_repeats < 1 or lattice < 2:
        raise ValueError(
            f"need n_test >= 1, n_repeats >= 1, lattice >= 2; got {n_test}, {n_repeats}, {lattice}"
        )
    rob = torus_robot()
    gen = torch.Generator().manual_seed(seed)
    box = (box_deg[0] * DEG, box_deg[1] * DEG)
    tests = _test_sets(rob, box, n_test, gen)
    sigma = noise_deg * DEG
    n_train = lattice * lattice
    knots = torch.linspace(box[0], box[1], lattice, dtype=F64)
    grid = PSOM.grid([knots, knots]).reshape(-1, 2)
    wknots = circle_knots(lattice)
    wgrid = PSOM.grid([wknots, wknots]).reshape(-1, 2)
    table: list[dict[str, Any]] = []

    def record(model: str, fig: str, preds: dict[str, Tensor], rep: int) -> dict[str, float]:
        means = {}
        for region, (_, x) in tests.items():
            st = error_stats(errors_mm(preds[region], x))
            table.append({"figure": fig, "model": model, "repeat": rep, "region": region, **st})
            means[region] = st["mean"]
            means[region + "_max"] = st["max"]
        return means

    def predict_all(fn: Any) -> dict[str, Tensor]:
        return {k: fn(t) for k, (t, _) in tests.items()}

    # Fig. 1: noise-free grid; and 9 random samples.
    kb1 = _kbmap(grid, rob.position(grid))
    r1 = record("KB-Map, noise-free 5x5 grid", "Fig. 1", predict_all(kb1), 0)
    th9 = _uniform_box(9, box[0], box[1], gen)
    kb9 = _kbmap(th9, rob.position(th9))
    r9 = record("KB-Map, 9 random noise-free samples", "Fig. 1", predict_all(kb9), 0)
    # Fig. 2: PSOM, noise-free grid in the box.
    ps2 = PSOM.from_function([knots, knots], rob.position)
    r2 = record("PSOM 5x5, noise-free grid", "Fig. 2", predict_all(ps2), 0)
    # Fig. 5 reference without noise: PSOM lattice over the whole torus.
    ps5c = PSOM.from_function([wknots, wknots], rob.position)
    r5c = record("PSOM 5x5 whole torus, noise-free", "Fig. 5", predict_all(ps5c), 0)

    acc: dict[str, list[dict[str, float]]] = {
        "psom5": [],
        "kb5": [],
        "kb6": [],
        "psom6": [],
    }
    nu_runs = []
    keep: dict[str, Any] = {}
    for rep in range(n_repeats):
        # Fig. 5: noisy observed angles on the whole-torus lattice (true angles on the lattice).
        th_obs = wgrid + sigma * torch.randn(wgrid.shape, generator=gen, dtype=F64)
        xw = rob.position(wgrid)
        vals = torch.cat([th_obs, xw], -1).reshape(lattice, lattice, 5)
        ps5 = PSOM([wknots, wknots], vals)
        acc["psom5"].append(
            record(
                "PSOM 5x5 whole torus, noisy",
                "Fig. 5",
                predict_all(lambda t, p=ps5: psom_fk(p, t, 2)),
                rep,
            )
        )
        kb5 = _kbmap(th_obs, xw)
        acc["kb5"].append(
            record("KB-Map, same noisy whole-torus lattice", "Fig. 5", predict_all(kb5), rep)
        )
        # Fig. 6: uniform random noisy samples in the box.
        th_true = _uniform_box(n_train, box[0], box[1], gen)
        th_noisy = th_true + sigma * torch.randn(th_true.shape, generator=gen, dtype=F64)
        x6 = rob.position(th_true)
        kb6 = _kbmap(th_noisy, x6)
        acc["kb6"].append(
            record("KB-Map, 25 random noisy samples in box", "Fig. 6", predict_all(kb6), rep)
        )
        # PSOM under the Fig. 6 conditions (noisy grid in the box; a PSOM needs the lattice).
        g_obs = grid + sigma * torch.randn(grid.shape, generator=gen, dtype=F64)
        ps6 = PSOM(
            [knots, knots], torch.cat([g_obs, rob.position(grid)], -1).reshape(lattice, lattice, 5)
        )
        acc["psom6"].append(
            record(
                "PSOM 5x5, noisy grid in box",
                "Fig. 6",
                predict_all(lambda t, p=ps6: psom_fk(p, t, 2)),
                rep,
            )
        )
        # ν: the end-effector error the angle noise itself causes in the box.
        t_in = tests["in"][0]
        moved = rob.position(t_in + sigma * torch.randn(t_in.shape, generator=gen, dtype=F64))
        nu_runs.append(float(errors_mm(moved, tests["in"][1]).mean()))
        if rep == 0:
            keep.update(
                psom5=ps5,
                psom5_train=(th_obs, xw),
                kb5=kb5,
                kb6=kb6,
                kb6_train=(th_noisy, x6),
                psom6=ps6,
            )

    def avg(key: str, region: str) -> float:
        return sum(r[region] for r in acc[key]) / len(acc[key])

    nu = sum(nu_runs) / len(nu_runs)
    rows = [
        Row(
            "Fig. 1",
            "KB-Map from 25 noise-free grid samples in [0°,160°]²: max error inside / band / whole torus",
            "exact: coincides with the torus inside and outside the training region",
            f"{fmt_mm(r1['in_max'])} / {fmt_mm(r1['band_max'])} / {fmt_mm(r1['whole_max'])}",
            "round-off level: exact, as claimed",
        ),
        Row(
            "Fig. 1",
            "KB-Map from only 9 random noise-free samples in the box: max error on the whole torus",
            "3² = 9 points would suffice",
            fmt_mm(r9["whole_max"]),
            "",
        ),
        Row(
            "Fig. 2",
            "PSOM 5x5 on the same grid: mean error inside / band / whole torus",
            "very good interpolation; diverges quickly outside the lattice",
            f"{fmt_mm(r2['in'])} / {fmt_mm(r2['band'])} / {fmt_mm(r2['whole'])}",
            f"max inside {fmt_mm(r2['in_max'])}; KB-Map under the same conditions is exact",
        ),
        Row(
            "Fig. 5",
            f"PSOM 5x5 lattice over the whole torus, σ = {noise_deg:g}°: mean error on the whole torus",
            "the interpolation passes through the erroneous data: a distorted surface",
            f"{fmt_mm(avg('psom5', 'whole'))} (noise-free lattice: {fmt_mm(r5c['whole'])})",
            f"KB-Map from the same 25 noisy samples: {fmt_mm(avg('kb5', 'whole'))}; "
            f"noise-induced error ν = {fmt_mm(nu)}",
        ),
        Row(
            "Fig. 6",
            f"KB-Map from 25 uniform random samples in the box, σ = {noise_deg:g}°: mean error inside / band / whole",
            "still resembles a torus; extrapolation stays very good if only one angle is outside; "
            "degrades more gracefully than the PSOM",
            f"{fmt_mm(avg('kb6', 'in'))} / {fmt_mm(avg('kb6', 'band'))} / {fmt_mm(avg('kb6', 'whole'))}",
            f"PSOM from the noisy 5x5 grid in the box: {fmt_mm(avg('psom6', 'in'))} / "
            f"{fmt_mm(avg('psom6', 'band'))} / {fmt_mm(avg('psom6', 'whole'))}; ν = {fmt_mm(nu)}; "
            f"means over {n_repeats} runs",
        ),
    ]
    return ExperimentResult(
        name="torus_batch",
        rows=rows,
        tables={"torus_batch": table},
        data={
            "robot": rob,
            "box": box,
            "grid": grid,
            "kb1": kb1,
            "psom2": ps2,
            "nu_mm": nu,
            "summary": {
                "kb1": r1,
                "kb9": r9,
                "psom2": r2,
                "psom5_clean": r5c,
                **{k: {reg: avg(k, reg) for reg in tests} for k in acc},
            },
            **keep,
        },
        params={
            "n_test": n_test,
            "n_repeats": n_repeats,
            "noise_deg": noise_deg,
            "lattice": lattice,
            "box_deg": list(box_deg),
            "seed": seed,
        },
    )


# --------------------------------------------------------------------------------- Fig. 7
def torus_one_step(
    *,
    theta_star_deg: tuple[float, float] = (45.0, 90.0),
    a2_new: float = 0.1,
    radii_deg: Sequence[float] = (5.0, 15.0, 45.0),
    n_test: int = 2000,
    mu0: float = 1.0,
    seed: int = 0,
) -> ExperimentResult:
    """Fig. 7: one NLMS step (``μ0`` = 1) on an exact torus model after the minor radius doubles.

    The initial model is the exact KB-Map of the original torus (``a_2`` = 50 mm); the robot
    changes to ``a_2`` = ``a2_new``; the model learns the single sample at ``θ*`` once. Errors
    against the *new* kinematics: at ``θ*``, in boxes ``θ* ± r`` (uniform samples) and on the
    whole torus, before and after the step. Returns ``"fig07_one_step"``.
    """
    old, new = torus_robot(), torus_robot(a2_new)
    gen = torch.Generator().manual_seed(seed)
    kn = circle_knots(5)
    g = PSOM.grid([kn, kn]).reshape(-1, 2)
    model = _kbmap(g, old.position(g))
    before = KBMapLayer("RR", 3, dtype=F64)
    before.load_state_dict(model.state_dict())
    ts = torch.tensor(theta_star_deg, dtype=F64) * DEG
    x_star = new.position(ts)
    nlms_update(model, ts[None], x_star[None], mu0=mu0)
    regions: dict[str, Tensor] = {}
    for r in radii_deg:
        regions[f"±{r:g}°"] = (
            ts + (2.0 * torch.rand(n_test, 2, generator=gen, dtype=F64) - 1.0) * r * DEG
        )
    regions["whole"] = _uniform_box(n_test, -math.pi, math.pi, gen)
    table: list[dict[str, Any]] = [
        {
            "region": "θ*",
            "before_mean": float(errors_mm(before(ts), x_star)),
            "after_mean": float(errors_mm(model(ts), x_star)),
        }
    ]
    for name, t in regions.items():
        x = new.position(t)
        table.append(
            {
                "region": name,
                "before_mean": float(errors_mm(before(t), x).mean()),
                "after_mean": float(errors_mm(model(t), x).mean()),
            }
        )
    near = table[1]
    rows = [
        Row(
            "Fig. 7",
            f"one NLMS step (μ0 = {mu0:g}) after a_2 = 50 -> {a2_new * 1000:.0f} mm: error at the learning sample θ* = "
            f"({theta_star_deg[0]:g}°, {theta_star_deg[1]:g}°), before -> after",
            "the new model touches the new constraint space at the learning sample",
            f"{fmt_mm(table[0]['before_mean'])} -> {fmt_mm(table[0]['after_mean'])}",
            "NLMS with μ0 = 1 learns the presented sample exactly",
        ),
        Row(
            "Fig. 7",
            f"same step: mean error within θ* {near['region']} / on the whole torus, before -> after",
            "the model is valid within a small region around the training sample",
            f"{fmt_mm(near['before_mean'])} -> {fmt_mm(near['after_mean'])} / "
            f"{fmt_mm(table[-1]['before_mean'])} -> {fmt_mm(table[-1]['after_mean'])}",
            "; ".join(
                f"{r['region']}: {fmt_mm(r['before_mean'])} -> {fmt_mm(r['after_mean'])}"
                for r in table[2:-1]
            ),
        ),
    ]
    return ExperimentResult(
        name="fig07_one_step",
        rows=rows,
        tables={"fig07_one_step": table},
        data={
            "model": model,
            "before": before,
            "new_robot": new,
            "theta_star": ts,
            "x_star": x_star,
        },
        params={
            "theta_star_deg": list(theta_star_deg),
            "a2_new": a2_new,
            "radii_deg": list(radii_deg),
            "n_test": n_test,
            "mu0": mu0,
            "seed": seed,
        },
    )


# --------------------------------------------------------------------------------- Fig. 9
def log_checkpoints(n: int, per_decade: Sequence[int] = (1, 2, 5)) -> list[int]:
    """``1, 2, 5, 10, 20, 50, ...`` up to and including ``n``."""
    if n < 1:
        raise ValueError(f"n must be >= 1, got {n}")
    out, scale = [], 1
    while scale <= n:
        out += [m * scale for m in per_decade if m * scale <= n]
        scale *= 10
    if out[-1] != n:
        out.append(n)
    return sorted(set(out))


def torus_online(
    *,
    n_samples: int = 20000,
    snapshots: Sequence[int] = (1, 10, 100, 1000),
    n_test: int = 2000,
    mu0: float = 1.0,
    noise_deg: float = 0.0,
    seed: int = 0,
) -> ExperimentResult:
    """Fig. 9: the net unfolding from zero under NLMS, samples uniform on the whole torus.

    All control points start at the origin; samples are learned once each, in order, with
    ``μ0``. The mean error on the whole torus is recorded at log-spaced sample counts, the net
    at ``snapshots``. For contrast, the batch fit from the first 9 samples (paper: batch is much
    faster). Returns ``"fig09_online"``.
    """
    rob = torus_robot()
    gen = torch.Generator().manual_seed(seed)
    th = _uniform_box(n_samples, -math.pi, math.pi, gen)
    x = rob.position(th)
    th_obs = th + noise_deg * DEG * torch.randn(th.shape, generator=gen, dtype=F64)
    t_test = _uniform_box(n_test, -math.pi, math.pi, gen)
    x_test = rob.position(t_test)
    cps = sorted(set(log_checkpoints(n_samples)) | {s for s in snapshots if s <= n_samples})
    model = KBMapLayer("RR", 3, dtype=F64)
    table = [{"n_samples": 0, **error_stats(errors_mm(model(t_test), x_test))}]
    snaps: dict[int, Tensor] = {}
    prev = 0
    for n in cps:
        nlms_update(model, th_obs[prev:n], x[prev:n], mu0=mu0)
        prev = n
        table.append({"n_samples": n, **error_stats(errors_mm(model(t_test), x_test))})
        if n in snapshots:
            snaps[n] = model.control_net.detach().clone()
    snaps.setdefault(n_samples, model.control_net.detach().clone())
    batch = _kbmap(th_obs[:9], x[:9])
    batch_max = float(errors_mm(batch(t_test), x_test).max())

    def first_below(thr: float) -> str:
        for r in table:
            if r["mean"] < thr:
                return str(r["n_samples"])
        return f"> {n_samples}"

    rows = [
        Row(
            "Fig. 9",
            f"NLMS (μ0 = {mu0:g}) from a zero net, whole torus{'' if noise_deg == 0 else f', σ = {noise_deg:g}°'}: "
            "samples until the mean error < 10 mm / < 1 mm / < 0.01 mm",
            "incremental learning is significantly slower than batch learning",
            f"{first_below(10.0)} / {first_below(1.0)} / {first_below(0.01)}",
            f"mean error after {n_samples}: {fmt_mm(table[-1]['mean'])}; batch fit from 9 samples: "
            f"max {fmt_mm(batch_max)}",
        )
    ]
    return ExperimentResult(
        name="fig09_online",
        rows=rows,
        tables={"fig09_online": table},
        data={"robot": rob, "snapshots": snaps, "model": model},
        params={
            "n_samples": n_samples,
            "snapshots": list(snapshots),
            "n_test": n_test,
            "mu0": mu0,
            "noise_deg": noise_deg,
            "seed": seed,
        },
    )
