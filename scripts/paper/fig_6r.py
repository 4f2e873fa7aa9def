r"""The generic 6R arm experiments of the paper's Sec. IV-B/C: Fig. 11, 12, 13, 14, 15.

The arm (``robots.load("paper_6r")``): standard DH, ``a_i`` = 200 mm, ``d_i`` = 0,
``α_i`` = 90° for all six joints. Training configurations are uniform in ``Θ_in(δ)`` (eq. 7),
extrapolation tests in ``Θ_out(δ)`` (eq. 8); joint noise corrupts only the *observed* training
angles (the targets are the true positions); test sets are noise-free. Errors are Euclidean
end-effector position errors in millimetres.

``ν`` (the paper's grey line) is the mean end-effector displacement the angle noise itself
causes: ``mean ‖FK(θ + ε) − FK(θ)‖`` over the interpolation test configurations. The paper
reports ν = 63.81 mm for σ = 2°, Θ_in(45°); with standard DH we measure ~51 mm (MATH.md §7).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import torch
from torch import Tensor

from kbmap_torch.layer import KBMapLayer
from kbmap_torch.online import nlms_update
from kbmap_torch.sampling import theta_in, theta_out

from .fig_common import (
    ExperimentResult,
    Row,
    error_stats,
    errors_mm,
    fmt_mm,
    progress,
    quiet_fits,
)
from .fig_torus import log_checkpoints
from .psom import PSOM

__all__ = [
    "arm_robot",
    "bezier_vs_spline",
    "noise_sweep",
    "nu_mm",
    "psom_6r",
    "samples_sweep",
    "tool_adaptation_fig14",
]

F64 = torch.float64
DEG = math.pi / 180.0
N_JOINTS = 6


def arm_robot() -> Any:
    """The paper's generic 6R arm (``paper_6r``)."""
    from kbmap_torch.robots import load

    return load("paper_6r")


def nu_mm(robot: Any, theta: Tensor, sigma_deg: float, gen: torch.Generator) -> float:
    """``ν``: mean ``‖FK(θ + ε) − FK(θ)‖`` in mm, ``ε ~ N(0, σ²)`` per joint, over ``theta (n, d)``."""
    eps = torch.randn(theta.shape, generator=gen, dtype=F64) * (sigma_deg * DEG)
    return float(errors_mm(robot.position(theta + eps), robot.position(theta)).mean())


def _ridge_label(ridge: float | str) -> str:
    if isinstance(ridge, str):
        return f"ridge={ridge}"
    return "lstsq" if ridge == 0 else f"ridge={ridge:g}"


def _fit(
    theta: Tensor, target: Tensor, ridge: float | str, basis: str = "spline"
) -> tuple[KBMapLayer, Any]:
    layer = KBMapLayer("R" * theta.shape[-1], 3, basis=basis, dtype=F64)
    with quiet_fits():
        rep = layer.fit_exact(theta, target, ridge=ridge)
    return layer, rep


def _tests(
    robot: Any, delta: float, n_test: int, gen: torch.Generator, literal: bool = False
) -> dict[str, tuple[Tensor, Tensor]]:
    """Noise-free test sets: ``"in"`` Θ_in(δ), ``"out"`` Θ_out(δ) (the 12 face-adjacent boxes,
    :func:`~kbmap_torch.sampling.theta_out`'s default) and, with ``literal``, ``"out_literal"``
    (eq. 8 as printed: one joint inside, all others shifted)."""
    t_in = theta_in(delta, n_test, N_JOINTS, gen)
    t_out = theta_out(delta, n_test, N_JOINTS, gen)
    sets = {"in": (t_in, robot.position(t_in)), "out": (t_out, robot.position(t_out))}
    if literal:
        t_lit = theta_out(delta, n_test, N_JOINTS, gen, variant="literal")
        sets["out_literal"] = (t_lit, robot.position(t_lit))
    return sets


def _check_sizes(name: str, sizes: Sequence[int]) -> list[int]:
    out = [int(s) for s in sizes]
    if not out or any(s < 1 for s in out) or sorted(set(out)) != out:
        raise ValueError(f"{name} must be strictly increasing positive ints, got {list(sizes)!r}")
    return out


# --------------------------------------------------------------------------------- Fig. 11
def samples_sweep(
    *,
    sizes: Sequence[int] = (100, 200, 364, 500, 729, 1000, 1458, 2187, 2916),
    n_test: int = 3000,
    n_repeats: int = 3,
    delta_deg: float = 45.0,
    noise_deg: float = 2.0,
    ridges: Sequence[float | str] = (0.0, "auto"),
    seed: int = 0,
    show_progress: bool = False,
) -> ExperimentResult:
    """Fig. 11: error against the number of training samples, σ = 2°, Θ_in(45°).

    For each repetition a fresh training stream (noisy angles) is drawn; the models for the
    different sizes are fitted from its prefixes, once per ``ridges`` entry (``0.0``: plain
    least squares, as in the paper; ``"auto"``: GCV ridge). Interpolation errors on a
    noise-free ``Θ_in(δ)`` test set, extrapolation errors on ``Θ_out(δ)``; statistics pool the
    test errors of all repetitions. Returns ``"fig11_samples"``.
    """
    sizes = _check_sizes("sizes", sizes)
    rob = arm_robot()
    gen = torch.Generator().manual_seed(seed)
    delta = delta_deg * DEG
    tests = _tests(rob, delta, n_test, gen, literal=True)
    nu = nu_mm(rob, tests["in"][0], noise_deg, gen)
    errs: dict[tuple[str, int, str], list[Tensor]] = {}
    lams: dict[tuple[str, int], list[float]] = {}
    jobs = [(rep, m) for rep in range(n_repeats) for m in sizes]
    train: dict[int, tuple[Tensor, Tensor]] = {}
    for rep, m in progress(jobs, "Fig. 11", show_progress):
        if rep not in train:
            t = theta_in(delta, sizes[-1], N_JOINTS, gen)
            obs = t + torch.randn(t.shape, generator=gen, dtype=F64) * (noise_deg * DEG)
            train = {rep: (obs, rob.position(t))}
        obs, x = train[rep]
        for ridge in ridges:
            lab = _ridge_label(ridge)
            layer, report = _fit(obs[:m], x[:m], ridge)
            lams.setdefault((lab, m), []).append(report.ridge)
            with torch.no_grad():
                for region, (t_r, x_r) in tests.items():
                    errs.setdefault((lab, m, region), []).append(errors_mm(layer(t_r), x_r))
    table = []
    summary: dict[tuple[str, int], dict[str, float]] = {}
    for ridge in ridges:
        lab = _ridge_label(ridge)
        for m in sizes:
            si = error_stats(torch.cat(errs[(lab, m, "in")]))
            so = error_stats(torch.cat(errs[(lab, m, "out")]))
            sl = error_stats(torch.cat(errs[(lab, m, "out_literal")]))
            summary[(lab, m)] = {
                "in_mean": si["mean"],
                "in_median": si["median"],
                "out_mean": so["mean"],
                "out_median": so["median"],
                "out_literal_mean": sl["mean"],
            }
            table.append(
                {
                    "method": lab,
                    "n_samples": m,
                    **{f"in_{k}": v for k, v in si.items()},
                    **{f"out_{k}": v for k, v in so.items()},
                    **{f"out_literal_{k}": v for k, v in sl.items()},
                    "ridge_median": float(torch.tensor(lams[(lab, m)]).median()),
                    "nu_mm": nu,
                }
            )
    rows = [
        Row(
            "Fig. 11",
            f"ν: mean end-effector error caused by σ = {noise_deg:g}° joint noise in Θ_in({delta_deg:g}°)",
            "ν = 63.81 mm",
            fmt_mm(nu),
            "computed, not hard-coded; standard DH gives ~51 mm (MATH.md §7): the paper's arm or "
            "convention differed in some detail",
        )
    ]
    for ridge in ridges:
        lab = _ridge_label(ridge)
        below = [m for m in sizes if summary[(lab, m)]["in_mean"] < nu]
        rows.append(
            Row(
                "Fig. 11",
                f"{lab}: fewest training samples (of {sizes}) with mean interpolation error < ν",
                "about 3^6 = 729",
                str(below[0]) if below else f"none up to {sizes[-1]}",
                "plain least squares interpolates the noise when m ≈ 3^6 (square, ill-conditioned "
                "system, MATH.md §6)"
                if lab == "lstsq"
                else "GCV ridge tames the square system",
            )
        )
    for m in [s for s in (729, sizes[-1]) if s in sizes]:
        rows.append(
            Row(
                "Fig. 11",
                f"m = {m}: mean (median) interpolation error, "
                + " vs ".join(_ridge_label(r) for r in ridges),
                "not stated in the text (plot only)",
                " vs ".join(
                    f"{fmt_mm(summary[(_ridge_label(r), m)]['in_mean'])} "
                    f"({fmt_mm(summary[(_ridge_label(r), m)]['in_median'])})"
                    for r in ridges
                ),
                "mean ≠ median: the errors are skewed (paper: not normally distributed, a few "
                "large outliers)",
            )
        )
        rows.append(
            Row(
                "Fig. 11",
                f"m = {m}: mean extrapolation error on Θ_out({delta_deg:g}°), "
                + " vs ".join(_ridge_label(r) for r in ridges),
                "not stated in the text (plot only)",
                " vs ".join(fmt_mm(summary[(_ridge_label(r), m)]["out_mean"]) for r in ridges),
                "Θ_out = the 12 boxes sharing a face with Θ_in; on eq. (8) as printed (192 boxes "
                "farther out): "
                + " vs ".join(
                    fmt_mm(summary[(_ridge_label(r), m)]["out_literal_mean"]) for r in ridges
                ),
            )
        )
    return ExperimentResult(
        name="fig11_samples",
        rows=rows,
        tables={"fig11_samples": table},
        data={"nu_mm": nu, "table": table},
        params={
            "sizes": sizes,
            "n_test": n_test,
            "n_repeats": n_repeats,
            "delta_deg": delta_deg,
            "noise_deg": noise_deg,
            "ridges": [str(r) for r in ridges],
            "seed": seed,
        },
    )


# --------------------------------------------------------------------------------- Fig. 12
def noise_sweep(
    *,
    sizes: Sequence[int] = (729, 1458, 2187, 2916),
    sigmas_deg: Sequence[float] = (0.0, 0.5, 1.0, 2.0, 3.0, 4.0),
    n_test: int = 3000,
    n_repeats: int = 2,
    delta_deg: float = 90.0,
    ridges: Sequence[float | str] = (0.0, "auto"),
    seed: int = 0,
    show_progress: bool = False,
) -> ExperimentResult:
    """Fig. 12: mean error against the noise σ for several training-set sizes, Θ_in(90°).

    The noise of a repetition is one standard-normal draw scaled by each σ (common random
    numbers: the curves over σ are smooth). ``ν(σ)`` uses the same construction on the test
    configurations. Returns ``"fig12_noise"``.
    """
    sizes = _check_sizes("sizes", sizes)
    sigmas = [float(s) for s in sigmas_deg]
    rob = arm_robot()
    gen = torch.Generator().manual_seed(seed)
    delta = delta_deg * DEG
    tests = _tests(rob, delta, n_test, gen)
    z_test = torch.randn(tests["in"][0].shape, generator=gen, dtype=F64)
    x_in = tests["in"][1]
    nus = {
        s: float(errors_mm(rob.position(tests["in"][0] + s * DEG * z_test), x_in).mean())
        for s in sigmas
    }
    acc: dict[tuple[str, int, float, str], list[float]] = {}
    jobs = [(rep, s) for rep in range(n_repeats) for s in sigmas]
    stream: dict[int, tuple[Tensor, Tensor, Tensor]] = {}
    for rep, s in progress(jobs, "Fig. 12", show_progress):
        if rep not in stream:
            t = theta_in(delta, sizes[-1], N_JOINTS, gen)
            stream = {rep: (t, torch.randn(t.shape, generator=gen, dtype=F64), rob.position(t))}
        t, z, x = stream[rep]
        obs = t + s * DEG * z
        for m in sizes:
            for ridge in ridges:
                lab = _ridge_label(ridge)
                layer, _ = _fit(obs[:m], x[:m], ridge)
                with torch.no_grad():
                    for region, (t_r, x_r) in tests.items():
                        acc.setdefault((lab, m, s, region), []).append(
                            float(errors_mm(layer(t_r), x_r).mean())
                        )
    table = []
    mean = {k: sum(v) / len(v) for k, v in acc.items()}
    for ridge in ridges:
        lab = _ridge_label(ridge)
        for m in sizes:
            for s in sigmas:
                table.append(
                    {
                        "method": lab,
                        "n_samples": m,
                        "sigma_deg": s,
                        "in_mean": mean[(lab, m, s, "in")],
                        "out_mean": mean[(lab, m, s, "out")],
                        "nu_mm": nus[s],
                    }
                )
    noisy = [s for s in sigmas if s > 0]
    rows: list[Row] = []
    if 0.0 in sigmas:
        worst = {
            _ridge_label(r): max(
                mean[(_ridge_label(r), m, 0.0, reg)] for m in sizes for reg in ("in", "out")
            )
            for r in ridges
        }
        rows.append(
            Row(
                "Fig. 12",
                f"σ = 0: largest mean error over all sizes, interpolation and extrapolation, Θ_in({delta_deg:g}°): "
                + " / ".join(worst),
                "exact without noise",
                " / ".join(fmt_mm(v) for v in worst.values()),
                "plain least squares is exact; GCV ridge (chosen for noisy data) biases a noise-free fit, "
                "most at m = 3^6 where GCV is uninformative (square system)"
                if len(worst) > 1
                else "",
            )
        )
    if noisy:
        for ridge in ridges:
            lab = _ridge_label(ridge)
            ok = [m for m in sizes if all(mean[(lab, m, s, "in")] < nus[s] for s in noisy)]
            rows.append(
                Row(
                    "Fig. 12",
                    f"{lab}: fewest samples (of {sizes}) whose mean interpolation error is below ν(σ) "
                    f"for every σ in {noisy}°",
                    "about 3·3^6 = 2187 (then for any reasonable noise)",
                    str(ok[0]) if ok else f"none up to {sizes[-1]}",
                    "",
                )
            )
        lab = _ridge_label(ridges[-1])
        m = sizes[-1]
        ratios = [mean[(lab, m, s, "in")] / s for s in noisy]
        rows.append(
            Row(
                "Fig. 12",
                f"{lab}, m = {m}: mean interpolation error per degree of noise, min-max over σ in {noisy}°",
                "position errors and noise intensity are proportional",
                f"{fmt_mm(min(ratios))}/° - {fmt_mm(max(ratios))}/°",
                f"ν(σ) per degree: {fmt_mm(nus[noisy[-1]] / noisy[-1])}/°",
            )
        )
        s_ref = 2.0 if 2.0 in noisy else noisy[-1]
        rows.append(
            Row(
                "Fig. 12",
                f"σ = {s_ref:g}°: mean extrapolation error on Θ_out({delta_deg:g}°) at m = {sizes[0]} / {m} ({lab})",
                "extrapolation error increases rapidly as soon as the data are noisy",
                f"{fmt_mm(mean[(lab, sizes[0], s_ref, 'out')])} / {fmt_mm(mean[(lab, m, s_ref, 'out')])}",
                f"interpolation: {fmt_mm(mean[(lab, sizes[0], s_ref, 'in')])} / "
                f"{fmt_mm(mean[(lab, m, s_ref, 'in')])}; ν = {fmt_mm(nus[s_ref])}",
            )
        )
    return ExperimentResult(
        name="fig12_noise",
        rows=rows,
        tables={"fig12_noise": table},
        data={"nu_by_sigma": nus, "table": table},
        params={
            "sizes": sizes,
            "sigmas_deg": sigmas,
            "n_test": n_test,
            "n_repeats": n_repeats,
            "delta_deg": delta_deg,
            "ridges": [str(r) for r in ridges],
            "seed": seed,
        },
    )


# --------------------------------------------------------------------------------- Fig. 13
def psom_6r(
    *,
    sigmas_deg: Sequence[float] = (0.0, 0.5, 1.0, 2.0, 3.0, 4.0),
    n_test: int = 3000,
    n_repeats: int = 1,
    delta_deg: float = 90.0,
    knots_per_joint: int = 3,
    ls_samples: int = 2916,
    seed: int = 0,
    show_progress: bool = False,
) -> ExperimentResult:
    """Fig. 13: a PSOM on a ``3^6`` lattice in Θ_in(90°) against KB-Maps, over the noise σ.

    - ``PSOM``: the lattice knots are ``linspace(−δ, δ, knots_per_joint)`` per joint; the
      training samples are the lattice configurations, observed with noisy angles; reference
      vectors ``[θ_observed, x]``; FK by associative completion (:func:`psom_fk`).
    - ``KB-Map (same lattice)``: the KB-Map fitted to the same noisy lattice samples (lstsq and
      GCV ridge).
    - ``PSOM-LS``: the same Lagrange lattice with its node vectors fitted by GCV-ridge least
      squares to ``ls_samples`` random noisy samples (``fit_lattice``) — our stand-in for "more
      samples than nodes"; it is *not* PSOM+ (no curvature metric, no self-organisation).
      Skipped if ``ls_samples == 0``.

    Returns ``"fig13_psom"``.
    """
    sigmas = [float(s) for s in sigmas_deg]
    rob = arm_robot()
    gen = torch.Generator().manual_seed(seed)
    delta = delta_deg * DEG
    tests = _tests(rob, delta, n_test, gen)
    # the same extrapolation set with angles wrapped into [-pi, pi): identical for a (periodic)
    # KB-Map, but a PSOM is a polynomial in the raw angle (see results.md, angle convention)
    t_out, x_out = tests["out"]
    tests["out_wrapped"] = (torch.remainder(t_out + math.pi, 2 * math.pi) - math.pi, x_out)
    knots = torch.linspace(-delta, delta, knots_per_joint, dtype=F64)
    kn = [knots] * N_JOINTS
    lat = PSOM.grid(kn)
    grid = lat.reshape(-1, N_JOINTS)
    x_grid = rob.position(grid)
    shape = tuple(lat.shape[:-1])
    acc: dict[tuple[str, float, str], list[float]] = {}
    conv: dict[float, list[float]] = {}
    jobs = [(rep, s) for rep in range(n_repeats) for s in sigmas]
    noise: dict[int, tuple[Tensor, Tensor, Tensor, Tensor]] = {}
    for rep, s in progress(jobs, "Fig. 13", show_progress):
        if rep not in noise:
            t_ls = theta_in(delta, max(ls_samples, 1), N_JOINTS, gen)
            noise = {
                rep: (
                    torch.randn(grid.shape, generator=gen, dtype=F64),
                    t_ls,
                    torch.randn(t_ls.shape, generator=gen, dtype=F64),
                    rob.position(t_ls),
                )
            }
        z, t_ls, z_ls, x_ls = noise[rep]
        obs = grid + s * DEG * z
        psom = PSOM(kn, torch.cat([obs, x_grid], -1).reshape(*shape, N_JOINTS + 3))
        models: dict[str, Any] = {}
        for region, (t_r, x_r) in tests.items():
            mask = torch.zeros(N_JOINTS + 3, dtype=torch.bool)
            mask[:N_JOINTS] = True
            xq = torch.cat([t_r, torch.zeros(t_r.shape[0], 3, dtype=F64)], -1)
            comp = psom.complete(xq, mask)
            acc.setdefault(("PSOM", s, region), []).append(
                float(errors_mm(comp.value[:, N_JOINTS:], x_r).mean())
            )
            conv.setdefault(s, []).append(float(comp.converged.to(F64).mean()))
        for ridge in (0.0, "auto"):
            models[f"KB-Map same lattice, {_ridge_label(ridge)}"] = _fit(obs, x_grid, ridge)[0]
        if ls_samples > 0:
            pls = PSOM(kn, torch.zeros(*shape, 3, dtype=F64))
            with quiet_fits():
                pls.fit_lattice(t_ls + s * DEG * z_ls, x_ls, ridge="auto")
            models[f"PSOM-LS, {ls_samples} random samples"] = pls
        with torch.no_grad():
            for name, mdl in models.items():
                for region, (t_r, x_r) in tests.items():
                    acc.setdefault((name, s, region), []).append(
                        float(errors_mm(mdl(t_r), x_r).mean())
                    )
    mean = {k: sum(v) / len(v) for k, v in acc.items()}
    names = sorted(
        {k[0] for k in acc}, key=lambda n: (not n.startswith("PSOM ") and n != "PSOM", n)
    )
    table = [
        {
            "model": n,
            "sigma_deg": s,
            "in_mean": mean[(n, s, "in")],
            "out_mean": mean[(n, s, "out")],
            "out_wrapped_mean": mean[(n, s, "out_wrapped")],
            **({"psom_converged_fraction": sum(conv[s]) / len(conv[s])} if n == "PSOM" else {}),
        }
        for n in names
        for s in sigmas
    ]
    rows: list[Row] = []
    s0 = sigmas[0]
    kb_ls, kb_gcv = "KB-Map same lattice, lstsq", "KB-Map same lattice, ridge=auto"
    rows.append(
        Row(
            "Fig. 13",
            f"PSOM, {knots_per_joint}^6 lattice in Θ_in({delta_deg:g}°), σ = {s0:g}°: mean interpolation / extrapolation error",
            "PSOM+: interpolation never below 300 mm even at σ = 0°; extrapolation difference more blatant",
            f"{fmt_mm(mean[('PSOM', s0, 'in')])} / {fmt_mm(mean[('PSOM', s0, 'out')])}",
            f"plain PSOM on the lattice (PSOM+ not implemented); with extrapolation angles wrapped "
            f"into [−180°, 180°) the PSOM's extrapolation error is {fmt_mm(mean[('PSOM', s0, 'out_wrapped')])}. "
            f"KB-Map from the same lattice: "
            f"lstsq {fmt_mm(mean[(kb_ls, s0, 'in')])} / {fmt_mm(mean[(kb_ls, s0, 'out')])}, GCV ridge "
            f"{fmt_mm(mean[(kb_gcv, s0, 'in')])} / {fmt_mm(mean[(kb_gcv, s0, 'out')])}"
            + (
                " (GCV is uninformative for a square system, m = N, and biases a noise-free fit)"
                if s0 == 0
                else ""
            ),
        )
    )
    if ls_samples > 0:
        pl = f"PSOM-LS, {ls_samples} random samples"
        rows.append(
            Row(
                "Fig. 13",
                f"lattice polynomial fitted to {ls_samples} random samples (PSOM-LS), σ = {s0:g}°: mean interpolation / extrapolation error",
                "for a lattice of this size the error cannot be improved by more training samples",
                f"{fmt_mm(mean[(pl, s0, 'in')])} / {fmt_mm(mean[(pl, s0, 'out')])}",
                f"more samples do help the interpolation here ({fmt_mm(mean[('PSOM', s0, 'in')])} on the "
                "lattice alone), not the extrapolation; a tensor-product quadratic cannot represent "
                "the FK exactly, so the error plateaus",
            )
        )
    if len(sigmas) > 1:
        s1 = sigmas[-1]
        rows.append(
            Row(
                "Fig. 13",
                f"noise σ = {s0:g}° -> {s1:g}°, mean interpolation error: PSOM vs KB-Map same lattice (lstsq / GCV)",
                "the influence of noise is smaller for PSOM+ than for the KB-Map",
                f"{fmt_mm(mean[('PSOM', s0, 'in')])} -> {fmt_mm(mean[('PSOM', s1, 'in')])} vs "
                f"{fmt_mm(mean[(kb_ls, s0, 'in')])} -> {fmt_mm(mean[(kb_ls, s1, 'in')])} / "
                f"{fmt_mm(mean[(kb_gcv, s0, 'in')])} -> {fmt_mm(mean[(kb_gcv, s1, 'in')])}",
                f"extrapolation: PSOM {fmt_mm(mean[('PSOM', s0, 'out')])} -> {fmt_mm(mean[('PSOM', s1, 'out')])} "
                f"vs KB-Map lstsq {fmt_mm(mean[(kb_ls, s0, 'out')])} -> {fmt_mm(mean[(kb_ls, s1, 'out')])}; "
                f"PSOM completions converged: {100 * sum(conv[s1]) / len(conv[s1]):.1f}% at σ = {s1:g}°",
            )
        )
    return ExperimentResult(
        name="fig13_psom",
        rows=rows,
        tables={"fig13_psom": table},
        data={"table": table, "names": names},
        params={
            "sigmas_deg": sigmas,
            "n_test": n_test,
            "n_repeats": n_repeats,
            "delta_deg": delta_deg,
            "knots_per_joint": knots_per_joint,
            "ls_samples": ls_samples,
            "seed": seed,
        },
    )


# --------------------------------------------------------------------------------- Fig. 14
def tool_adaptation_fig14(
    *,
    deltas_deg: Sequence[float] = (15.0, 45.0, 90.0),
    checkpoints: Sequence[int] = (10, 27, 54, 100, 200, 400, 729, 1000),
    n_test: int = 2000,
    methods: Sequence[str] = ("nlms", "minibatch", "rls"),
    seed: int = 0,
) -> ExperimentResult:
    """Fig. 14: tool adaptation (``a_6`` 200 -> 400 mm), NLMS / mini-batch (27) / RLS.

    Runs :func:`paper.tool_adaptation.tool_adaptation` (written alongside)
    and summarises it. Returns ``"fig14_tool"``; if that module is missing, a result whose
    single row says so.
    """
    try:
        from .tool_adaptation import tool_adaptation
    except ImportError as exc:  # pragma: no cover - depends on the other module being present
        return ExperimentResult(
            name="fig14_tool",
            rows=[
                Row(
                    "Fig. 14",
                    "tool adaptation",
                    "-",
                    "not run",
                    f"tool_adaptation unavailable: {exc}",
                )
            ],
        )
    rows_raw = tool_adaptation(
        deltas_deg=deltas_deg, checkpoints=checkpoints, n_test=n_test, methods=methods, seed=seed
    )
    rows: list[Row] = []
    cps = sorted(int(c) for c in checkpoints)
    small = [c for c in cps if c < 729]
    for dd in deltas_deg:
        rs = [r for r in rows_raw if r["delta_deg"] == float(dd)]
        init = next(r for r in rs if r["method"] == "initial")
        nu = init["noise_mm"]
        parts, extr = [], []
        for meth in methods:
            mr = [r for r in rs if r["method"] == meth]
            at = [r for r in mr if small and r["n_samples"] == small[-1]]
            last = mr[-1]
            if at:
                parts.append(f"{meth} {fmt_mm(at[0]['mean_mm'])} ({at[0]['mean_mm'] / nu:.2f} ν)")
            if last["extrap_mean_mm"] is not None and init["extrap_mean_mm"] is not None:
                extr.append(f"{meth} {fmt_mm(last['extrap_mean_mm'])}")
        rows.append(
            Row(
                "Fig. 14",
                f"δ = {dd:g}°: mean in-region error after {small[-1] if small else cps[-1]} noisy samples "
                f"(initial {fmt_mm(init['mean_mm'])}, ν = {fmt_mm(nu)})",
                "drops very fast for small δ and approaches the noise error with fewer than 3^6 = 729 samples",
                "; ".join(parts),
                (
                    f"extrapolation Θ_out({dd:g}°) after {cps[-1]}: initial {fmt_mm(init['extrap_mean_mm'])} -> "
                    + ", ".join(extr)
                    + " (paper: the more local the samples, the less extrapolation is affected)"
                )
                if extr
                else "",
            )
        )
    return ExperimentResult(
        name="fig14_tool",
        rows=rows,
        tables={"fig14_tool": rows_raw},
        data={"rows": rows_raw},
        params={
            "deltas_deg": list(deltas_deg),
            "checkpoints": cps,
            "n_test": n_test,
            "methods": list(methods),
            "seed": seed,
        },
    )


# --------------------------------------------------------------------------------- Fig. 15
def bezier_vs_spline(
    *,
    deltas_deg: Sequence[float] = (45.0, 90.0, 180.0),
    variants: Sequence[tuple[str, float]] = (("bezier", 45.0), ("bezier", 60.0), ("spline", 60.0)),
    n_samples: int = 20000,
    n_test: int = 2000,
    mu0: float = 1.0,
    noise_deg: float = 0.0,
    seed: int = 0,
    show_progress: bool = False,
) -> ExperimentResult:
    """Fig. 15: gradient (NLMS) learning from a zero net, Bézier (α = 45°, 60°) vs spline.

    For each δ one training stream in Θ_in(δ) (noise ``noise_deg``) is shared by all variants;
    every variant starts from a zero control net and learns each sample once with ``μ0``. The
    mean error on a noise-free Θ_in(δ) test set is recorded at log-spaced sample counts.
    ``variants`` are ``(basis, α in degrees)`` (α is ignored by the spline, fixed at 60°).
    Returns ``"fig15_bezier_spline"``.
    """
    rob = arm_robot()
    gen = torch.Generator().manual_seed(seed)
    cps = log_checkpoints(n_samples)
    table: list[dict[str, Any]] = []
    final: dict[tuple[float, str], float] = {}
    jobs = [(dd, v) for dd in deltas_deg for v in variants]
    data: dict[float, tuple[Tensor, Tensor, Tensor, Tensor]] = {}
    for dd, (basis, alpha) in progress(jobs, "Fig. 15", show_progress):
        if dd not in data:
            delta = dd * DEG
            t = theta_in(delta, n_samples, N_JOINTS, gen)
            obs = t + noise_deg * DEG * torch.randn(t.shape, generator=gen, dtype=F64)
            tt = theta_in(delta, n_test, N_JOINTS, gen)
            data[dd] = (obs, rob.position(t), tt, rob.position(tt))
        obs, x, tt, xt = data[dd]
        label = f"Bézier α={alpha:g}°" if basis == "bezier" else "spline"
        layer = KBMapLayer("R" * N_JOINTS, 3, basis=basis, alpha=alpha * DEG, dtype=F64)
        prev = 0
        e0 = float(errors_mm(layer(tt), xt).mean())
        table.append({"delta_deg": dd, "variant": label, "n_samples": 0, "mean": e0})
        for n in cps:
            nlms_update(layer, obs[prev:n], x[prev:n], mu0=mu0)
            prev = n
            with torch.no_grad():
                table.append(
                    {
                        "delta_deg": dd,
                        "variant": label,
                        "n_samples": n,
                        "mean": float(errors_mm(layer(tt), xt).mean()),
                    }
                )
        final[(dd, label)] = table[-1]["mean"]
    labels = [("spline" if b != "bezier" else f"Bézier α={a:g}°") for b, a in variants]
    # Learning speed: the errors after ~1000 samples too (the test error of NLMS is not monotone).
    at = {(r["delta_deg"], r["variant"], r["n_samples"]): r["mean"] for r in table}
    mid = 1000 if 1000 in cps and n_samples > 1000 else None
    rows = []
    for dd in deltas_deg:
        init = next(r["mean"] for r in table if r["delta_deg"] == dd and r["n_samples"] == 0)
        best = min(labels, key=lambda lab: final[(dd, lab)])
        rows.append(
            Row(
                "Fig. 15",
                f"Θ_in({dd:g}°), NLMS from zero: mean error after {n_samples} samples ("
                + ", ".join(labels)
                + f"; initial {fmt_mm(init)})",
                {
                    45.0: "Bézier clearly outperforms the spline form; fastest when α ≈ δ",
                    90.0: "Bézier learning slows down when samples are widely spread",
                    180.0: "Bézier: learning becomes impossible; the spline is much less affected",
                }.get(float(dd), "-"),
                ", ".join(fmt_mm(final[(dd, lab)]) for lab in labels),
                f"best at the end: {best}"
                + (
                    f"; after {mid} samples: "
                    + ", ".join(fmt_mm(at[(dd, lab, mid)]) for lab in labels)
                    if mid is not None
                    else ""
                ),
            )
        )
    return ExperimentResult(
        name="fig15_bezier_spline",
        rows=rows,
        tables={"fig15_bezier_spline": table},
        data={"table": table, "labels": labels},
        params={
            "deltas_deg": list(deltas_deg),
            "variants": [list(v) for v in variants],
            "n_samples": n_samples,
            "n_test": n_test,
            "mu0": mu0,
            "noise_deg": noise_deg,
            "seed": seed,
        },
    )
