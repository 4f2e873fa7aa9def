"""The end-to-end demonstration behind ``make demo`` / ``kbmap demo``.

1. Learn a shipped arm's full pose (12 outputs: position and rotation) by exact least squares
   from samples in a sub-range of its joint limits (default: the centred half of every range).
2. Measure errors on new samples inside that sub-range (interpolation) and over the whole joint
   space, revolute joints in [-180°, 180°] (extrapolation). A KB-Map spans exactly the functions
   a serial chain's kinematics is made of (MATH.md §3), so with noise-free samples both are at
   round-off level: the model learned from half the range is exact over all of it.
3. Solve pose IK on the learned model for targets reached by random configurations anywhere in
   the joint limits, and verify each solution on the true chain (pytorch-kinematics FK).
4. Save the model, a JSON report and (if matplotlib is installed) a figure to ``out_dir``.

Everything printed is measured in this run.
"""

from __future__ import annotations

import json
import math
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import torch
from torch import Tensor

from .evaluation import (
    ErrorStats,
    RegionSpec,
    error_stats,
    parse_region,
    position_rotation_errors,
    sample_targets,
)
from .io import save_model
from .layer import KBMapLayer
from .sampling import seeded_generator

__all__ = ["DemoReport", "IKSummary", "plot_demo", "run_demo"]


@dataclass(frozen=True)
class IKSummary:
    """IK on the learned model, verified on the true chain.

    Attributes:
        n_targets: pose targets (FK of random configurations in the joint limits).
        converged_on_model: targets whose solution meets the tolerances on the model.
        verified_on_robot: targets whose solution meets the same tolerances on the true chain.
        pos_tol_mm, rot_tol_deg: the tolerances.
        true_pos_mm: :class:`ErrorStats`-like dict of true-chain errors of the solutions.
        seconds: wall time of the solve.
    """

    n_targets: int
    converged_on_model: int
    verified_on_robot: int
    pos_tol_mm: float
    rot_tol_deg: float
    true_errors: ErrorStats
    seconds: float


@dataclass(frozen=True)
class DemoReport:
    """What :func:`run_demo` measured (plain numbers; ``to_json`` writes it)."""

    robot: str
    joint_types: str
    num_control_points: int
    n_train: int
    region: str
    joint_noise_deg: float
    fit_seconds: float
    rank: int
    condition_number: float
    ridge: float
    interpolation: ErrorStats
    extrapolation: ErrorStats
    ik: IKSummary
    model_path: str
    figure_path: str | None
    timings: dict[str, float] = field(default_factory=dict)

    def to_json(self) -> str:
        return json.dumps(asdict(self), indent=2)


def _fmt_mm(v: float) -> str:
    return f"{v:.2e}" if v < 1e-2 else f"{v:.3f}"


def _fit(
    arm: Any,
    layer: KBMapLayer,
    spec: RegionSpec,
    n_train: int,
    joint_noise_deg: float,
    gen: torch.Generator,
    show_progress: bool,
    timings: dict[str, float],
    log: Callable[[str], None],
) -> Any:
    """Step 1: ``n_train`` samples in ``spec`` and the exact fit (GCV ridge with noise)."""
    t0 = time.perf_counter()
    theta, target, _ = sample_targets(
        arm,
        n_train,
        spec,
        outputs="pose",
        joint_noise_deg=joint_noise_deg,
        generator=gen,
        show_progress=show_progress,
        desc="training samples",
    )
    timings["sample"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    fit = layer.fit_exact(theta, target, ridge="auto" if joint_noise_deg > 0 else 0.0)
    timings["fit"] = time.perf_counter() - t0
    log(
        f"  fit: {timings['fit']:.2f} s, rank {fit.rank}/{fit.num_control_points}, "
        f"condition number {fit.condition_number:.3g}, ridge {fit.ridge:.3g}"
    )

    return fit


def _errors(
    arm: Any,
    layer: KBMapLayer,
    spec: RegionSpec,
    n_eval: int,
    gen: torch.Generator,
    show_progress: bool,
    log: Callable[[str], None],
) -> dict[str, tuple[ErrorStats, Tensor, Tensor | None]]:
    """Step 2: errors on ``n_eval`` new samples inside the training region and outside it;
    per region the stats and the per-sample position / rotation errors."""
    errs: dict[str, tuple[ErrorStats, Tensor, Tensor | None]] = {}
    for key, reg in (("interpolation", spec), ("extrapolation", spec.extrapolation())):
        _, tgt, th = sample_targets(
            arm,
            n_eval,
            reg,
            outputs="pose",
            generator=gen,
            show_progress=show_progress,
            desc=key,
        )
        with torch.no_grad():
            pred = layer(th)
        pos, rot = position_rotation_errors(pred, tgt)
        errs[key] = (error_stats(pred, tgt), pos, rot)
    interp, extrap = errs["interpolation"][0], errs["extrapolation"][0]
    log(f"  errors of the learned model on {n_eval} new samples per region:")
    log(f"    {'region':<50} {'mean mm':>9} {'max mm':>9} {'max deg':>9}")
    for label, st in (
        (f"interpolation: {spec.label}", interp),
        (f"extrapolation: {spec.extrapolation().label}", extrap),
    ):
        log(
            f"    {label:<50} {_fmt_mm(st.mean_mm):>9} {_fmt_mm(st.max_mm):>9} "
            f"{_fmt_mm(st.rot_max_deg or 0.0):>9}"
        )

    return errs


def _inverse_kinematics(
    arm: Any,
    layer: KBMapLayer,
    n_targets: int,
    gen: torch.Generator,
    seed: int,
    log: Callable[[str], None],
) -> tuple[IKSummary, dict[str, Any]]:
    """Step 3: pose IK on the learned model for FK targets of random configurations in the
    joint limits, verified on the true chain; the summary and what the figure needs."""
    from .ik import DampedLeastSquaresIK

    pos_tol, rot_tol = 1e-4, 1e-3  # 0.1 mm, 0.057 deg
    q_true = torch.rand(n_targets, arm.n_joints, generator=gen, dtype=torch.float64)
    q_true = arm.lower + q_true * (arm.upper - arm.lower)
    poses = arm.fk(q_true)
    solver = DampedLeastSquaresIK(
        layer, joint_limits=arm, num_restarts=8, pos_tol=pos_tol, rot_tol=rot_tol, seed=seed
    )
    t0 = time.perf_counter()
    res = solver.solve(poses)
    seconds = time.perf_counter() - t0
    reached = arm.pose_features(res.q)
    true_pos, true_rot = position_rotation_errors(reached, arm.pose_features(q_true))
    assert true_rot is not None
    ok_true = (true_pos <= pos_tol) & (true_rot <= rot_tol)
    # Only the converged ones are "solutions"; the stats cover them (all if none converged).
    conv = res.converged
    sel = conv if bool(conv.any()) else torch.ones_like(conv)
    ik = IKSummary(
        n_targets=n_targets,
        converged_on_model=int(conv.sum()),
        verified_on_robot=int((ok_true & conv).sum()),
        pos_tol_mm=pos_tol * 1000,
        rot_tol_deg=math.degrees(rot_tol),
        true_errors=error_stats(reached[sel], arm.pose_features(q_true)[sel]),
        seconds=seconds,
    )
    log(
        f"  IK on the learned model: {ik.converged_on_model}/{n_targets} pose targets from "
        f"random configurations in the joint limits converged in {ik.seconds:.2f} s "
        f"(tolerance {ik.pos_tol_mm:g} mm, {ik.rot_tol_deg:.2f} deg)"
    )
    log(
        f"  verified on the true chain: {ik.verified_on_robot}/{ik.converged_on_model} within "
        f"tolerance; error of the solutions: max {_fmt_mm(ik.true_errors.max_mm)} mm, "
        f"{_fmt_mm(ik.true_errors.rot_max_deg or 0.0)} deg"
    )

    fig = {"targets": poses[:, :3, 3], "q": res.q, "ik_pos_err": true_pos, "ik_converged": conv}
    return ik, fig


def _metadata(
    arm: Any, robot: str, spec: RegionSpec, n_train: int, joint_noise_deg: float, seed: int
) -> dict[str, Any]:
    """The model file's metadata: the robot (to find it again), the region and the samples."""
    return {
        "created_by": "kbmap demo",
        "robot": robot,
        "robot_source": {"kind": "shipped", "name": robot},
        "joint_names": list(arm.joint_names),
        "joint_types": list(arm.joint_types),
        "joint_lower": [float(v) for v in arm.lower],
        "joint_upper": [float(v) for v in arm.upper],
        "region": str(spec),
        "samples": n_train,
        "joint_noise_deg": joint_noise_deg,
        "seed": seed,
    }


def _figure(
    out: Path,
    arm: Any,
    errs: dict[str, tuple[ErrorStats, Tensor, Tensor | None]],
    spec: RegionSpec,
    ik: IKSummary,
    ik_fig: dict[str, Any],
    log: Callable[[str], None],
) -> str | None:
    """Step 4's figure (:func:`plot_demo`); ``None`` without matplotlib."""
    return plot_demo(
        out / "demo.png",
        robot=arm,
        errors={k: (v[1], v[2]) for k, v in errs.items()},
        labels={"interpolation": spec.label, "extrapolation": spec.extrapolation().label},
        pos_tol=ik.pos_tol_mm / 1000.0,
        **ik_fig,
        log=log,
    )


def run_demo(
    robot: str = "iiwa14",
    *,
    out_dir: str | Path = "demo_out",
    quick: bool = False,
    region: str | RegionSpec = "shrink:0.5",
    joint_noise_deg: float = 0.0,
    seed: int = 0,
    n_eval: int | None = None,
    n_targets: int | None = None,
    show_progress: bool = False,
    figure: bool = True,
    log: Callable[[str], None] = print,
) -> DemoReport:
    """Run the demonstration (see the module docstring) and print a short report.

    Args:
        robot: a shipped arm (``kbmap_torch.robots.available()``).
        out_dir: directory for ``model.pt``, ``report.json`` and ``demo.png`` (created).
        quick: smaller evaluation and IK batches (the fit is the same: it needs 1.5 x the
            control points to be determined).
        region: training region (``"shrink:0.5"``, ``"in:45"``, ...; see
            :func:`kbmap_torch.evaluation.parse_region`).
        joint_noise_deg: Gaussian noise on the training joint values (degrees); with noise the
            ridge λ is chosen by GCV.
        seed: seed of every random draw.
        n_eval: samples per error region (default 2000, quick 300).
        n_targets: IK targets (default 100, quick 20).
        show_progress: tqdm progress bars (if installed).
        figure: write the figure (skipped with a note if matplotlib is missing).
        log: where report lines go.

    Returns:
        The :class:`DemoReport`.
    """
    from .robots import load

    t_start = time.perf_counter()
    timings: dict[str, float] = {}
    spec = parse_region(region)
    n_eval = n_eval if n_eval is not None else (300 if quick else 2000)
    n_targets = n_targets if n_targets is not None else (20 if quick else 100)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    gen = seeded_generator(seed)

    arm = load(robot)
    layer = KBMapLayer.from_robot(arm, "pose", dtype=torch.float64)
    n_train = math.ceil(1.5 * layer.num_control_points)
    log(
        f"kbmap demo: learning the full pose of {arm.name} ({arm.n_joints} joints "
        f"{arm.joint_codes}) with {layer.num_control_points} control points x 12 outputs"
    )
    noise = f", joint noise {joint_noise_deg:g} deg" if joint_noise_deg else ", noise-free"
    log(f"  training: {n_train} samples in {spec.label}{noise}")

    # ---- 1. fit
    fit = _fit(arm, layer, spec, n_train, joint_noise_deg, gen, show_progress, timings, log)

    # ---- 2. errors
    t0 = time.perf_counter()
    errs = _errors(arm, layer, spec, n_eval, gen, show_progress, log)
    timings["evaluate"] = time.perf_counter() - t0
    interp, extrap = errs["interpolation"][0], errs["extrapolation"][0]

    # ---- 3. IK on the learned model, verified on the true chain
    ik, ik_fig = _inverse_kinematics(arm, layer, n_targets, gen, seed, log)
    timings["ik"] = ik.seconds

    # ---- 4. files
    model_path = out / "model.pt"
    save_model(
        layer, model_path, metadata=_metadata(arm, robot, spec, n_train, joint_noise_deg, seed)
    )
    fig_path = _figure(out, arm, errs, spec, ik, ik_fig, log) if figure else None
    timings["total"] = time.perf_counter() - t_start
    report = DemoReport(
        robot=robot,
        joint_types=arm.joint_codes,
        num_control_points=layer.num_control_points,
        n_train=n_train,
        region=str(spec),
        joint_noise_deg=joint_noise_deg,
        fit_seconds=timings["fit"],
        rank=fit.rank,
        condition_number=fit.condition_number,
        ridge=fit.ridge,
        interpolation=interp,
        extrapolation=extrap,
        ik=ik,
        model_path=str(model_path),
        figure_path=fig_path,
        timings=timings,
    )
    (out / "report.json").write_text(report.to_json() + "\n", encoding="utf-8")
    written = [str(model_path), str(out / "report.json")] + ([fig_path] if fig_path else [])
    log(f"  wrote {', '.join(written)} ({timings['total']:.1f} s in all)")
    return report


def plot_demo(
    path: str | Path,
    *,
    robot: Any,
    errors: dict[str, tuple[Tensor, Tensor | None]],
    labels: dict[str, str],
    targets: Tensor,
    q: Tensor,
    ik_pos_err: Tensor,
    ik_converged: Tensor,
    pos_tol: float,
    log: Callable[[str], None] = print,
) -> str | None:
    """Write the demo figure; returns its path, or ``None`` (with a note) without matplotlib.

    Panels: (a) histograms of the model's position errors, interpolation vs extrapolation;
    (b) true-chain position error of every IK solution; (c) targets and a few solved arm
    configurations in 3-D (link origins from the true chain).
    """
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        log("  matplotlib is not installed (pip install 'kbmap_torch[plot]'): skipping the figure")
        return None
    fig = plt.figure(figsize=(15, 4.6))
    ax1 = fig.add_subplot(1, 3, 1)
    floor = 1e-12  # mm; exact errors of 0 would break the log axis
    all_mm = torch.cat([e[0] for e in errors.values()]) * 1000
    lo = math.floor(math.log10(max(float(all_mm.min()), floor)))
    hi = math.ceil(math.log10(max(float(all_mm.max()), floor * 10)))
    bins = torch.logspace(lo, max(hi, lo + 1), 40).tolist()
    for key, (pos, _) in errors.items():
        ax1.hist(
            (pos * 1000).clamp_min(floor).numpy(), bins=bins, alpha=0.6, label=labels.get(key, key)
        )
    ax1.set_xscale("log")
    ax1.set_xlabel("position error of the learned model (mm)")
    ax1.set_ylabel("samples")
    ax1.set_title("(a) learned from a sub-range, tested everywhere")
    ax1.legend(fontsize=8)

    ax2 = fig.add_subplot(1, 3, 2)
    err_mm = (ik_pos_err * 1000).clamp_min(floor).numpy()
    idx = list(range(len(err_mm)))
    colors = ["tab:green" if bool(c) else "tab:red" for c in ik_converged]
    ax2.scatter(idx, err_mm, c=colors, s=12)
    ax2.axhline(pos_tol * 1000, color="k", lw=0.8, ls="--")
    ax2.set_yscale("log")
    ax2.set_xlabel("IK target (green: converged on the model; dashed: tolerance)")
    ax2.set_ylabel("true-chain position error (mm)")
    ax2.set_title("(b) IK on the model, checked on the robot")

    ax3 = fig.add_subplot(1, 3, 3, projection="3d")
    tg = targets.detach().cpu().numpy()
    ax3.scatter(tg[:, 0], tg[:, 1], tg[:, 2], s=6, c="tab:blue", label="targets")
    with torch.no_grad():
        frames = robot.chain.forward_kinematics(q[:4].to(robot.dtype), end_only=False)
    pts = torch.stack([t.get_matrix()[:, :3, 3] for t in frames.values()], dim=1)
    for k in range(pts.shape[0]):
        p = pts[k].numpy()
        ax3.plot(p[:, 0], p[:, 1], p[:, 2], "-o", ms=2, lw=1.5, color="tab:orange")
    ax3.set_title("(c) targets and four IK solutions")
    ax3.set_xlabel("x (m)")
    ax3.set_ylabel("y (m)")
    ax3.set_zlabel("z (m)")
    fig.suptitle(f"KB-Map of {robot.name}: full pose learned by exact least squares")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return str(path)
