r"""Tool adaptation while working: the paper's Fig. 14 protocol (Sec. IV-B-2), plus exact learners.

Protocol (paper IV-B-2): start from the *exact* KB-Map of the 6R arm without a tool; lengthen
the last link from ``a_6`` = 200 mm to 400 mm (an extra 200 mm along the end frame's x axis,
:func:`kbmap_torch.sampling.lengthen_last_link`); draw training configurations from
``Θ_in(δ)`` (eq. 7) and corrupt only the *observed* angles with σ = 2° Gaussian noise; learn
online and measure the error on a noise-free test set from the same region after a given number
of samples (and, optionally, on ``Θ_out(δ)``, eq. 8, for extrapolation).

Learners compared (all start from the same initial model):

- ``"nlms"``: normalised LMS, one pass (paper III-B, :func:`kbmap_torch.online.nlms_update`);
- ``"minibatch"``: the paper's mini-batch NLMS, blocks of 27 presented repeatedly
  (:func:`kbmap_torch.online.minibatch_nlms`);
- ``"rls"``: exact recursive least squares toward the initial net
  (:class:`kbmap_torch.online.RecursiveLeastSquares`; beyond the paper);
- ``"tool_offset"``: structured re-calibration, only the 3 numbers of the tool point are
  learned on a 12-output model (:func:`kbmap_torch.calibration.fit_tool_offset`; beyond the
  paper).

The initial exact model is obtained by interpolation on the ``3^d`` tensor grid of spline
centres (:func:`exact_model_on_grid`), which is exact for a revolute chain (MATH.md §3) and needs
no large least-squares solve.
"""

from __future__ import annotations

import copy
import functools
import math
import time
from collections.abc import Callable, Sequence
from typing import Any

import torch
from torch import Tensor

from kbmap_torch.calibration import fit_tool_offset, with_tool_offset
from kbmap_torch.layer import KBMapLayer
from kbmap_torch.online import RecursiveLeastSquares, minibatch_nlms, nlms_update

__all__ = ["METHODS", "exact_model_on_grid", "format_table", "tool_adaptation", "update_timings"]

METHODS = ("nlms", "minibatch", "rls", "tool_offset")
"""The adaptation methods :func:`tool_adaptation` compares."""
F64 = torch.float64
# Grid nodes per revolute joint: the spline's segment centres, where the 3x3 basis matrix is
# the well-conditioned circulant [2/3, 1/6, 1/6] (condition number 2).
_GRID_NODES = (-2.0 * math.pi / 3.0, 0.0, 2.0 * math.pi / 3.0)


def exact_model_on_grid(layer: KBMapLayer, fn: Callable[[Tensor], Tensor]) -> KBMapLayer:
    r"""Set ``layer.control_net`` by interpolating ``fn`` on the ``3^d`` grid of nodes per joint.

    On a tensor grid the feature matrix is a Kronecker product ``W = Φ ⊗ ... ⊗ Φ`` of the
    per-joint ``(3, 3)`` matrices ``Φ[j, i] = φ_i(node_j)``, so ``W G = F`` is solved exactly
    by applying ``Φ^{-1}`` along each of the ``d`` modes of ``F`` reshaped to
    ``(3, ..., 3, out)``: ``O(3^d · d)`` work instead of a ``3^d x 3^d`` least-squares solve.
    Because a KB-Map spans exactly ``⊗_k span{1, cos θ_k, sin θ_k}`` (MATH.md §3), the result
    reproduces ``fn`` everywhere whenever ``fn`` lies in that space (every position and
    rotation entry of a revolute chain does).

    Args:
        layer: a revolute-only layer; its control net is overwritten (in place).
        fn: ``theta (3^d, d) float64 -> (3^d, out_features)``.

    Returns:
        ``layer`` (for chaining).
    """
    if layer._pri:
        raise ValueError("exact_model_on_grid: only revolute-only layers are supported")
    d = layer.n_joints
    nodes = torch.tensor(_GRID_NODES, dtype=F64, device=layer.device)
    grid = torch.cartesian_prod(*([nodes] * d)).reshape(-1, d)  # C order, joint 1 first
    target = torch.as_tensor(fn(grid)).to(F64)
    if target.shape != (3**d, layer.out_features):
        raise ValueError(
            f"fn: expected shape ({3**d}, {layer.out_features}), got {tuple(target.shape)}"
        )
    # φ for one joint: the layout is separable, so read it off a 1-joint layer of the same basis.
    one = KBMapLayer("R", 1, basis=layer.basis, alpha=layer.alpha, dtype=F64)
    phi = one.features(nodes[:, None], dtype=torch.float64)  # (3 nodes, 3 basis functions)
    inv = torch.linalg.inv(phi)
    coef = target.reshape((3,) * d + (layer.out_features,))
    for k in range(d):
        coef = torch.movedim(torch.tensordot(inv, coef, dims=([1], [k])), 0, k)
    with torch.no_grad():
        layer.control_net.copy_(coef.reshape(3**d, layer.out_features).to(layer.control_net))
    return layer


def _errors_mm(model: KBMapLayer, theta: Tensor, positions: Tensor) -> Tensor:
    with torch.no_grad():
        return (model(theta).to(F64) - positions).norm(dim=-1) * 1000.0


def _row(
    method: str,
    n: int,
    model: KBMapLayer,
    *,
    test: Any,
    out: Any,
    delta_deg: float,
    noise_mm: float,
) -> dict[str, Any]:
    """One table row: the errors of ``model`` on the in-region (and out-of-region) test sets."""
    e = _errors_mm(model, test.theta_true, test.target)
    ex = None if out is None else float(_errors_mm(model, out.theta_true, out.target).mean())
    return {
        "delta_deg": delta_deg,
        "method": method,
        "n_samples": n,
        "mean_mm": float(e.mean()),
        "median_mm": float(e.median()),
        "max_mm": float(e.max()),
        "extrap_mean_mm": ex,
        "noise_mm": noise_mm,
    }


def _generator(seed: int, delta_deg: float, part: int) -> torch.Generator:
    return torch.Generator().manual_seed(
        (int(seed) * 1_000_003 + round(float(delta_deg) * 1000)) * 2 + part
    )


def _check_sizes(checkpoints: Sequence[int], n_test: int) -> list[int]:
    cps = [int(c) for c in checkpoints]
    if not cps or any(c < 1 for c in cps) or sorted(set(cps)) != cps:
        raise ValueError(
            f"checkpoints must be strictly increasing positive ints, got {checkpoints!r}"
        )
    if int(n_test) < 1:
        raise ValueError(f"n_test must be >= 1, got {n_test!r}")
    return cps


def tool_adaptation(
    *,
    deltas_deg: Sequence[float] = (15.0, 45.0, 90.0),
    checkpoints: Sequence[int] = (10, 50, 200),
    n_test: int = 3000,
    noise_deg: float = 2.0,
    tool_extra: float = 0.2,
    methods: Sequence[str] = METHODS,
    nlms_mu0: float = 0.5,
    block_size: int = 27,
    minibatch_repeats: int = 10,
    minibatch_mu0: float = 0.5,
    rls_prior_strength: float = 1e-3,
    extrapolation: bool = True,
    robot: Any = "paper_6r",
    n_runs: int = 1,
    seed: int = 0,
) -> list[dict[str, Any]]:
    r"""Run the Fig. 14 protocol and return one row per (δ, method, number of samples).

    Args:
        deltas_deg: half-widths δ of the training/test region ``Θ_in(δ)``, degrees.
        checkpoints: numbers of training samples after which the error is measured.
        n_test: noise-free test samples per region (paper: 3000).
        noise_deg: σ of the joint noise on the training angles only (paper: 2°).
        tool_extra: how much the last link grows, metres (paper: 0.2).
        methods: a subset of :data:`METHODS`.
        nlms_mu0: ``μ0`` of the one-pass NLMS.
        block_size, minibatch_repeats, minibatch_mu0: the mini-batch scheme (paper: blocks of
            27; the paper gives no repeat count or step, these are this implementation's).
        rls_prior_strength: ``δ`` of :class:`~kbmap_torch.online.RecursiveLeastSquares`, the
            ridge weight toward the initial model (chosen from a small sweep over 1e-8..1e-2 on
            this protocol).
        extrapolation: also measure the mean error on ``Θ_out(δ)`` (eq. 8).
        robot: a shipped arm name or a :class:`kbmap_torch.robots.Robot` (revolute only).
        n_runs: independent repetitions (seeds ``seed, seed + 1, ...``) averaged per row.
        seed: base seed of the ``torch.Generator`` streams.

    Returns:
        A list of dicts with keys ``delta_deg``, ``method`` (``"initial"`` for the model
        before learning), ``n_samples``, ``mean_mm``, ``median_mm`` (in-region, noise-free test
        set; averaged over runs), ``max_mm`` (largest over runs), ``mean_mm_sd`` (standard
        deviation of ``mean_mm`` over runs, 0 for one run), ``extrap_mean_mm`` (mean error on
        ``Θ_out(δ)``, ``None`` unless ``extrapolation``), ``noise_mm`` (ν: the mean tool-point
        displacement the angle noise causes on the training samples, the paper's grey line)
        and ``n_runs``.

    The mini-batch learner after ``n`` samples is the initial model trained on the first ``n``
    samples in blocks (the last block possibly partial); NLMS and RLS run incrementally.
    """
    from kbmap_torch import sampling
    from kbmap_torch.robots import load

    bad = [m for m in methods if m not in METHODS]
    if bad or not methods:
        raise ValueError(f"methods must be a non-empty subset of {METHODS}, got {list(methods)!r}")
    cps = _check_sizes(checkpoints, n_test)
    if not isinstance(n_runs, int) or n_runs < 1:
        raise ValueError(f"n_runs must be a positive int, got {n_runs!r}")
    rob = load(robot) if isinstance(robot, str) else robot
    if "P" in rob.joint_codes:
        raise ValueError(
            f"robot {rob.name!r} has prismatic joints; Θ_in/Θ_out need revolute joints"
        )
    d = rob.n_joints
    tool = sampling.lengthen_last_link(tool_extra)

    pose0 = exact_model_on_grid(KBMapLayer("R" * d, 12, dtype=F64), rob.pose_features)
    pos0 = with_tool_offset(pose0, torch.zeros(3, dtype=F64), outputs="position")

    rows: list[dict[str, Any]] = []
    for delta_deg in deltas_deg:
        runs: list[list[dict[str, Any]]] = []
        for run in range(n_runs):
            delta = math.radians(float(delta_deg))
            # Separate streams per run, δ and set: a δ's rows do not depend on the other δs,
            # and its test sets do not depend on the number of training samples.
            g_train, g_test = (_generator(seed + run, delta_deg, part) for part in (0, 1))
            train = sampling.make_dataset(
                rob,
                cps[-1],
                region=("in", delta),
                joint_noise_deg=noise_deg,
                tool=tool,
                generator=g_train,
            )
            test = sampling.make_dataset(
                rob, n_test, region=("in", delta), tool=tool, generator=g_test
            )
            out = (
                sampling.make_dataset(
                    rob, n_test, region=("out", delta), tool=tool, generator=g_test
                )
                if extrapolation
                else None
            )
            observed_at_noisy = tool.fk(rob, train.theta_observed)[..., :3, 3]
            noise_mm = float((observed_at_noisy - train.target).norm(dim=-1).mean()) * 1000.0
            row = functools.partial(
                _row, test=test, out=out, delta_deg=float(delta_deg), noise_mm=noise_mm
            )
            one: list[dict[str, Any]] = [row("initial", 0, pos0)]
            th, x = train.theta_observed, train.target
            for method in methods:
                if method in ("nlms", "rls"):
                    model = copy.deepcopy(pos0)
                    rls = (
                        RecursiveLeastSquares(model, prior_strength=rls_prior_strength)
                        if method == "rls"
                        else None
                    )
                    prev = 0
                    for n in cps:
                        if rls is not None:
                            rls.update(th[prev:n], x[prev:n])
                        else:
                            nlms_update(model, th[prev:n], x[prev:n], mu0=nlms_mu0)
                        prev = n
                        one.append(row(method, n, model))
                elif method == "minibatch":
                    for n in cps:
                        model = copy.deepcopy(pos0)
                        minibatch_nlms(
                            model,
                            th[:n],
                            x[:n],
                            block_size=block_size,
                            repeats=minibatch_repeats,
                            mu0=minibatch_mu0,
                        )
                        one.append(row(method, n, model))
                else:  # tool_offset: 3 numbers on the full-pose model
                    for n in cps:
                        t = fit_tool_offset(pose0, th[:n], x[:n])
                        one.append(row(method, n, with_tool_offset(pose0, t, outputs="position")))
            runs.append(one)
        rows.extend(_average_runs(runs))
    return rows


def _average_runs(runs: list[list[dict[str, Any]]]) -> list[dict[str, Any]]:
    """Combine the same rows of several runs: means, the largest max, the sd of the means."""
    out = []
    for same in zip(*runs, strict=True):
        means = torch.tensor([r["mean_mm"] for r in same], dtype=F64)
        ex = [r["extrap_mean_mm"] for r in same]
        out.append(
            {
                **same[0],
                "mean_mm": float(means.mean()),
                "median_mm": sum(r["median_mm"] for r in same) / len(same),
                "max_mm": max(r["max_mm"] for r in same),
                "mean_mm_sd": float(means.std(correction=0)),
                "extrap_mean_mm": None if ex[0] is None else sum(ex) / len(ex),
                "noise_mm": sum(r["noise_mm"] for r in same) / len(same),
                "n_runs": len(same),
            }
        )
    return out


def format_table(rows: Sequence[dict[str, Any]]) -> str:
    """A fixed-width text table of :func:`tool_adaptation` rows (errors in mm)."""
    head = (
        f"{'delta':>6} {'method':>12} {'n':>5} {'mean':>8} {'(sd)':>7} {'median':>8} "
        f"{'max':>8} {'extrap':>8} {'noise':>7}"
    )
    lines = [head, "-" * len(head)]
    for r in rows:
        ex = "-" if r["extrap_mean_mm"] is None else f"{r['extrap_mean_mm']:8.1f}"
        lines.append(
            f"{r['delta_deg']:6.0f} {r['method']:>12} {r['n_samples']:5d} {r['mean_mm']:8.1f} "
            f"{r.get('mean_mm_sd', 0.0):7.1f} {r['median_mm']:8.1f} {r['max_mm']:8.1f} {ex:>8} "
            f"{r['noise_mm']:7.1f}"
        )
    return "\n".join(lines)


def update_timings(
    n_joints: Sequence[int] = (6, 7),
    *,
    n_updates: int = 300,
    warmup: int = 20,
    methods: Sequence[str] = ("rls", "nlms"),
    threads: int | None = None,
    delta_deg: float = 45.0,
    seed: int = 0,
) -> list[dict[str, Any]]:
    """Wall time of single-sample online updates of a position model (the 1 kHz question).

    For each ``d`` a float64 ``"R" * d`` position model (``3^d`` control points) learns samples
    from ``Θ_in(δ)`` one at a time; every call is timed on its own with
    ``time.perf_counter`` (after ``warmup`` untimed calls), so the spread shows what a control
    loop would see. ``"rls"`` times ``RecursiveLeastSquares.update(theta (d,), target (3,))``,
    ``"nlms"`` times ``nlms_update(model, theta (d,), target (3,))``; both include computing the
    feature row and writing the net back into the model.

    Args:
        n_joints: numbers of revolute joints to time.
        n_updates: timed updates per (d, method).
        warmup: untimed updates first.
        methods: a subset of ``("rls", "nlms")``.
        threads: ``torch.set_num_threads`` for the measurement (restored afterwards);
            ``None`` keeps the current setting.
        delta_deg: half-width of the sampling region, degrees.
        seed: seed of the samples.

    Returns:
        One dict per (d, method): ``n_joints``, ``num_control_points``, ``method``,
        ``threads``, ``n_updates``, ``median_ms``, ``mean_ms`` (the folds of the pending RLS
        downdates, one sample in 32, are in the mean, not the median), ``p90_ms``, ``max_ms``.
    """
    from kbmap_torch.sampling import theta_in

    bad = [m for m in methods if m not in ("rls", "nlms")]
    if bad or not methods:
        raise ValueError(f"methods must be a non-empty subset of ('rls', 'nlms'), got {methods!r}")
    if int(n_updates) < 1 or int(warmup) < 0:
        raise ValueError(f"need n_updates >= 1 and warmup >= 0, got {n_updates}, {warmup}")
    old_threads = torch.get_num_threads()
    if threads is not None:
        torch.set_num_threads(int(threads))
    try:
        rows: list[dict[str, Any]] = []
        gen = torch.Generator().manual_seed(int(seed))
        for d in n_joints:
            total = int(warmup) + int(n_updates)
            theta = theta_in(math.radians(delta_deg), total, int(d), gen)
            target = 0.5 * torch.randn(total, 3, generator=gen, dtype=F64)
            for method in methods:
                model = KBMapLayer("R" * int(d), 3, dtype=F64)
                rls = RecursiveLeastSquares(model) if method == "rls" else None
                times = []
                for j in range(total):
                    t0 = time.perf_counter()
                    if rls is not None:
                        rls.update(theta[j], target[j])
                    else:
                        nlms_update(model, theta[j], target[j])
                    dt = time.perf_counter() - t0
                    if j >= warmup:
                        times.append(dt)
                times.sort()
                k = len(times)
                rows.append(
                    {
                        "n_joints": int(d),
                        "num_control_points": model.num_control_points,
                        "method": method,
                        "threads": torch.get_num_threads(),
                        "n_updates": k,
                        "median_ms": 1e3 * times[k // 2],
                        "mean_ms": 1e3 * math.fsum(times) / k,
                        "p90_ms": 1e3 * times[min(k - 1, (9 * k) // 10)],
                        "max_ms": 1e3 * times[-1],
                    }
                )
        return rows
    finally:
        torch.set_num_threads(old_threads)
