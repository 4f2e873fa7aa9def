"""Evaluation: joint-space regions, error statistics, and a model measured on a robot or a file.

The vocabulary the ``kbmap`` command, :mod:`kbmap_torch.demo`, the experiments and the scripts
share (this module does no printing; :mod:`kbmap_torch.cli` parses arguments and prints):

* :class:`RegionSpec` / :func:`parse_region`: where to sample, ``limits``, ``whole``,
  ``in:DEG`` (Θ_in(δ), eq. 7), ``out:DEG`` (Θ_out(δ), eq. 8) or ``shrink:F``.
* :func:`position_rotation_errors`: ``pred, true (m, k)`` -> per-sample position error ``(m,)``
  (metres) and, for pose models (``k = 12``), the geodesic angle ``(m,)`` between the true
  rotation and the model's rotation block projected onto SO(3),
  ``2 asin(||R_model - R_true||_F / sqrt 8)`` (accurate for small angles).
* :func:`error_stats` -> :class:`ErrorStats` (mean / median / max in mm and degrees).
* :func:`sample_targets`: ``(theta_observed (n, d), target (n, 3 | 12), theta_true (n, d))``
  from a robot's FK in a region, in chunks of :data:`CHUNK` samples (optional tqdm bar).
* :func:`evaluate_on_robot`, :func:`evaluate_on_data`: errors of a model against a robot's FK
  or on a data file; :func:`check_model_for_robot` refuses a model file for another robot.
* :func:`load_robot`, :func:`robot_metadata`, :func:`robot_from_metadata`: a robot from a shipped
  name or a URDF, and the plain model-file metadata that finds it again.
* :func:`layer_for_data`, :func:`default_joint_limits`: the model and the IK box for a data file
  or a model file without a robot.

Cost: evaluation is one forward pass per sample, ``O(n · M · out)`` for a model of ``M``
control points, plus the robot's FK for the targets (pytorch-kinematics, ``O(n · d)``).

Heavy imports (torch, pytorch-kinematics) happen inside the functions, so ``kbmap --help`` stays
fast.
"""

from __future__ import annotations

import math
import sys
import warnings
from collections.abc import Iterable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, TypeVar

if TYPE_CHECKING:  # pragma: no cover
    import torch
    from torch import Tensor

    from .data_files import DataTable
    from .layer import KBMapLayer
    from .robots import Robot

__all__ = [
    "CHUNK",
    "ErrorStats",
    "RegionSpec",
    "check_model_for_robot",
    "default_joint_limits",
    "error_stats",
    "evaluate_on_data",
    "evaluate_on_robot",
    "layer_for_data",
    "load_robot",
    "parse_region",
    "position_rotation_errors",
    "predict_chunked",
    "progress",
    "robot_from_metadata",
    "robot_metadata",
    "sample_targets",
]

CHUNK = 2000
"""Samples per FK / evaluation chunk (one progress-bar step)."""
_T = TypeVar("_T")


# =============================================================================== progress, chunks
def progress(
    iterable: Iterable[_T], *, total: int | None = None, desc: str = "", enabled: bool = True
) -> Iterable[_T]:
    """Wrap ``iterable`` in a tqdm progress bar on stderr if tqdm is installed.

    tqdm is optional (``pip install kbmap_torch[progress]``); without it, or with
    ``enabled=False``, the iterable is returned unchanged. The bar only shows on a terminal.
    """
    if not enabled:
        return iterable
    try:
        from tqdm.auto import tqdm
    except ImportError:
        return iterable
    return tqdm(iterable, total=total, desc=desc, disable=None, leave=False, file=sys.stderr)


def _chunks(n: int, size: int = CHUNK) -> Iterator[tuple[int, int]]:
    for start in range(0, n, size):
        yield start, min(n, start + size)


@dataclass(frozen=True)
class RegionSpec:
    """A joint-space region, as written on the command line.

    ``limits`` (uniform in the joint limits), ``in:DEG`` (Θ_in(δ), eq. 7), ``out:DEG``
    (Θ_out(δ), eq. 8), ``shrink:F`` (the centred fraction ``F`` of every joint's range) or
    ``whole`` (revolute joints in [-180°, 180°], prismatic joints in their limits: every
    distinct configuration, since a revolute joint's kinematics is 2π-periodic).

    Attributes:
        kind: ``"limits"``, ``"in"``, ``"out"``, ``"shrink"`` or ``"whole"``.
        value: δ in degrees (``in``/``out``), the factor (``shrink``), else ``None``.
    """

    kind: str
    value: float | None = None

    def __str__(self) -> str:
        return self.kind if self.value is None else f"{self.kind}:{self.value:g}"

    @property
    def label(self) -> str:
        """Human-readable description, e.g. ``"Θ_in(45°)"``."""
        if self.kind == "limits":
            return "joint limits"
        if self.kind == "whole":
            return "whole joint space (revolute ±180°)"
        if self.kind == "shrink":
            return f"centred {self.value:g} x limits"
        sub = "in" if self.kind == "in" else "out"
        return f"Θ_{sub}({self.value:g}°)"

    def extrapolation(self) -> RegionSpec:
        """Where to measure extrapolation: ``out:δ`` for ``in:δ``, else the whole joint space."""
        if self.kind == "in":
            return RegionSpec("out", self.value)
        return RegionSpec("whole")

    def sampler(self, robot: Robot) -> Any:
        """The ``region`` argument of :func:`kbmap_torch.sampling.make_dataset` for ``robot``."""
        if self.kind == "limits":
            return "limits"
        if self.kind == "shrink":
            return float(self.value)  # type: ignore[arg-type]
        if self.kind in ("in", "out"):
            return (self.kind, math.radians(float(self.value)))  # type: ignore[arg-type]
        import torch

        lo, hi = robot.lower.clone(), robot.upper.clone()
        rev = torch.tensor([t != "prismatic" for t in robot.joint_types])
        lo[rev], hi[rev] = -math.pi, math.pi

        def whole(n: int, generator: torch.Generator | None) -> torch.Tensor:
            u = torch.rand(n, lo.shape[0], generator=generator, dtype=lo.dtype)
            return lo + u * (hi - lo)

        return whole


def parse_region(spec: str | RegionSpec) -> RegionSpec:
    """``"limits"``, ``"whole"``, ``"in:45"``, ``"out:45"`` or ``"shrink:0.5"`` -> :class:`RegionSpec`.

    Raises:
        ValueError: anything else (δ must lie in (0, 180], the factor in (0, 1]).
    """
    if isinstance(spec, RegionSpec):
        return spec
    text = str(spec).strip().lower()
    if text in ("limits", "whole"):
        return RegionSpec(text)
    kind, sep, num = text.partition(":")
    if sep and kind in ("in", "out", "shrink"):
        try:
            v = float(num)
        except ValueError:
            v = math.nan
        if kind == "shrink" and 0.0 < v <= 1.0:
            return RegionSpec(kind, v)
        if kind in ("in", "out") and 0.0 < v <= 180.0:
            return RegionSpec(kind, v)
        want = "a factor in (0, 1]" if kind == "shrink" else "an angle in degrees in (0, 180]"
        raise ValueError(f"region {spec!r}: {kind}: needs {want}")
    raise ValueError(
        f"unknown region {spec!r}; expected limits, whole, in:DEG, out:DEG or shrink:F"
    )


@dataclass(frozen=True)
class ErrorStats:
    """Errors of a model on ``n`` samples: position in mm, rotation in degrees (pose models).

    Attributes:
        n: number of samples.
        mean_mm, median_mm, max_mm: Euclidean position error statistics.
        rot_mean_deg, rot_median_deg, rot_max_deg: geodesic angle between the true rotation
            and the model's rotation block projected onto SO(3) (``None`` for position
            models).
    """

    n: int
    mean_mm: float
    median_mm: float
    max_mm: float
    rot_mean_deg: float | None = None
    rot_median_deg: float | None = None
    rot_max_deg: float | None = None


def position_rotation_errors(pred: Tensor, true: Tensor) -> tuple[Tensor, Tensor | None]:
    """Per-sample errors: ``pred, true (m, k)`` -> position ``(m,)`` (metres) and, for
    ``k = 12``, rotation ``(m,)`` (radians, model rotation projected onto SO(3)), else ``None``."""
    import torch

    from .pose import project_to_so3

    pred, true = pred.detach().to(torch.float64), true.detach().to(torch.float64)
    pos = torch.linalg.vector_norm(pred[:, :3] - true[:, :3], dim=-1)
    if pred.shape[-1] != 12:
        return pos, None
    r_m = project_to_so3(pred[:, 3:].reshape(-1, 3, 3))
    r_t = true[:, 3:].reshape(-1, 3, 3)
    # 2 asin(||R1 - R2||_F / sqrt 8): accurate for small angles, unlike acos((tr - 1) / 2).
    dist = torch.linalg.matrix_norm(r_m - r_t) / math.sqrt(8.0)
    return pos, 2.0 * torch.asin(dist.clamp(max=1.0))


def error_stats(pred: Tensor, true: Tensor) -> ErrorStats:
    """Error statistics of predictions ``pred (m, k)`` against ``true (m, k)``, k = 3 or 12.

    Position errors use the first three columns (metres in, millimetres out); with ``k = 12``
    rotation errors are reported too (degrees).

    Raises:
        ValueError: shapes differ, no samples, or NaN/inf in ``pred`` (a model that produced
            NaN is reported, never averaged away).
    """
    import torch

    if pred.shape != true.shape or pred.dim() != 2 or pred.shape[1] < 3:
        raise ValueError(
            f"error_stats: expected two (m, k) tensors with k >= 3, got {tuple(pred.shape)} "
            f"and {tuple(true.shape)}"
        )
    if pred.shape[0] == 0:
        raise ValueError("error_stats: no samples")
    if not bool(torch.isfinite(pred).all()):
        raise ValueError("error_stats: the model produced NaN/inf values")
    pos, rot = position_rotation_errors(pred, true)
    mm = pos * 1000.0
    out: dict[str, Any] = {
        "n": int(pred.shape[0]),
        "mean_mm": float(mm.mean()),
        "median_mm": float(mm.median()),
        "max_mm": float(mm.max()),
    }
    if rot is not None:
        deg = torch.rad2deg(rot)
        out.update(
            rot_mean_deg=float(deg.mean()),
            rot_median_deg=float(deg.median()),
            rot_max_deg=float(deg.max()),
        )
    return ErrorStats(**out)


def _outputs_name(model: Any) -> str:
    out = int(model.out_features)
    if out == 3:
        return "position"
    if out == 12:
        return "pose"
    raise ValueError(
        f"the model has {out} outputs; evaluation against a robot needs a position (3) or "
        "full-pose (12) model"
    )


def sample_targets(
    robot: Robot,
    n: int,
    region: RegionSpec,
    *,
    outputs: str = "position",
    joint_noise_deg: float = 0.0,
    position_noise_mm: float = 0.0,
    generator: torch.Generator | None = None,
    show_progress: bool = False,
    desc: str = "sampling",
) -> tuple[Tensor, Tensor, Tensor]:
    """``(theta_observed (n, d), target (n, 3 | 12), theta_true (n, d))`` from ``region``.

    :func:`kbmap_torch.sampling.make_dataset` in chunks (with a progress bar if asked).
    """
    import torch

    from .sampling import make_dataset

    if n < 1:
        raise ValueError(f"number of samples must be positive, got {n}")
    sampler = region.sampler(robot)
    parts = []
    for a, b in progress(
        list(_chunks(n)), total=math.ceil(n / CHUNK), desc=desc, enabled=show_progress
    ):
        parts.append(
            make_dataset(
                robot,
                b - a,
                region=sampler,
                joint_noise_deg=joint_noise_deg,
                position_noise_mm=position_noise_mm,
                outputs=outputs,
                generator=generator,
            )
        )
    return (
        torch.cat([p.theta_observed for p in parts]),
        torch.cat([p.target for p in parts]),
        torch.cat([p.theta_true for p in parts]),
    )


def predict_chunked(
    model: Any, theta: Tensor, show_progress: bool = False, desc: str = ""
) -> Tensor:
    """``model(theta)`` for ``theta (m, d)`` -> ``(m, out)`` float64, without autograd, in chunks of
    :data:`CHUNK` rows (one progress-bar step each); ``theta`` is cast to ``model.dtype``."""
    import torch

    outs = []
    with torch.no_grad():
        for a, b in progress(
            list(_chunks(theta.shape[0])),
            total=math.ceil(theta.shape[0] / CHUNK),
            desc=desc,
            enabled=show_progress,
        ):
            outs.append(model(theta[a:b].to(model.dtype)).to(torch.float64))
    return torch.cat(outs)


def check_model_for_robot(model: Any, robot: Robot, metadata: dict[str, Any] | None = None) -> None:
    """``ValueError`` unless ``model`` fits ``robot``: same joint layout and, when the model
    file names the robot it was fitted for (``metadata["robot"]``, ``["joint_names"]``), the
    same robot — two 6R arms share a layout, and a PUMA model silently "evaluated" on a UR5 is
    off by a metre."""
    have, want = str(model.joint_codes), robot.joint_codes
    if have != want:
        raise ValueError(
            f"the model is for joint layout {have!r} ({len(have)} joints), but robot "
            f"{robot.name!r} has {want!r} ({len(want)} joints): a model file for another robot?"
        )
    meta = metadata or {}
    fitted_for = meta.get("robot")
    if isinstance(fitted_for, str) and fitted_for and fitted_for != robot.name:
        raise ValueError(
            f"the model was fitted for robot {fitted_for!r}, not {robot.name!r}: a model file "
            "for another robot? (refit, or evaluate against the robot it was fitted for)"
        )
    names = meta.get("joint_names")
    if isinstance(names, list) and names and list(names) != list(robot.joint_names):
        raise ValueError(
            f"the model was fitted for joints {names}, but robot {robot.name!r} has "
            f"{list(robot.joint_names)}"
        )


def evaluate_on_robot(
    model: Any,
    robot: Robot,
    region: RegionSpec | str,
    n: int,
    *,
    generator: torch.Generator | None = None,
    show_progress: bool = False,
) -> ErrorStats:
    """Errors of ``model`` (3 or 12 outputs) against ``robot``'s FK on ``n`` samples of ``region``.

    Raises:
        ValueError: the joint layouts differ, or the model has another number of outputs.
    """
    check_model_for_robot(model, robot)
    spec = parse_region(region)
    outputs = _outputs_name(model)
    _, target, theta = sample_targets(
        robot,
        n,
        spec,
        outputs=outputs,
        generator=generator,
        show_progress=show_progress,
        desc=f"eval {spec}",
    )
    return error_stats(predict_chunked(model, theta, show_progress, "predict"), target)


# =============================================================================== robots and model-file metadata
def _shipped_urdf(name: str) -> bytes:
    from importlib import resources

    from .robots import available

    if name not in available():
        raise ValueError(f"unknown robot {name!r}; available: {', '.join(available())}")
    return (resources.files("kbmap_torch.robots") / "data" / f"{name}.urdf").read_bytes()


def load_robot(
    urdf: str | None = None,
    robot: str | None = None,
    end_link: str | None = None,
    root_link: str | None = None,
) -> tuple[Robot, dict[str, Any]]:
    """The robot of ``--urdf PATH --end-link E [--root-link R]`` or ``--robot NAME``.

    Returns ``(robot, source)`` where ``source`` is plain metadata that finds it again
    (``{"kind": "shipped", "name": ...}`` or ``{"kind": "urdf", "path": ...}``).

    Raises:
        ValueError: neither or both given, no end link for a URDF, or anything
            :func:`kbmap_torch.robots.load_urdf` refuses (missing/malformed file, unknown link).
    """
    import torch

    from .robots import load, load_urdf

    if (urdf is None) == (robot is None):
        raise ValueError("give exactly one of --urdf PATH or --robot NAME")
    if robot is not None:
        if end_link is None and root_link is None:
            return load(robot), {"kind": "shipped", "name": robot}
        from .robots import JointLimitWarning

        end = end_link or "tool0"
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", JointLimitWarning)
            r = load_urdf(_shipped_urdf(robot), end, root_link, dtype=torch.float64)
        return r, {"kind": "shipped", "name": robot, "end_link": end, "root_link": root_link}
    assert urdf is not None
    if end_link is None:
        raise ValueError("--urdf needs --end-link (the end-effector link of the chain)")
    path = Path(urdf)
    if not path.exists():
        raise FileNotFoundError(f"URDF file not found: {urdf!r}")
    r = load_urdf(path, end_link, root_link, dtype=torch.float64)
    return r, {
        "kind": "urdf",
        "path": str(path.resolve()),
        "end_link": end_link,
        "root_link": root_link,
    }


def robot_from_metadata(meta: dict[str, Any]) -> Robot | None:
    """The robot a model file's metadata names (``meta["robot_source"]``: a shipped name or a
    URDF path, as written by :func:`robot_metadata`), or ``None`` if it cannot be found again."""
    src = meta.get("robot_source")
    if not isinstance(src, dict):
        return None
    if src.get("kind") == "shipped" and isinstance(src.get("name"), str):
        return load_robot(
            robot=src["name"], end_link=src.get("end_link"), root_link=src.get("root_link")
        )[0]
    if src.get("kind") == "urdf" and isinstance(src.get("path"), str):
        if not Path(src["path"]).exists():
            return None
        return load_robot(
            urdf=src["path"], end_link=src.get("end_link"), root_link=src.get("root_link")
        )[0]
    return None


def robot_metadata(robot: Robot, source: dict[str, Any]) -> dict[str, Any]:
    """Plain model-file metadata naming ``robot`` (``source`` from :func:`load_robot`): its name,
    source, joint names/types, joint limits (``(d,)`` lists, radians/metres) and links, read back
    by :func:`robot_from_metadata`, :func:`check_model_for_robot` and
    :func:`kbmap_torch.io.joint_limits_from_metadata`."""
    return {
        "robot": source.get("name", robot.name),
        "robot_source": source,
        "joint_names": list(robot.joint_names),
        "joint_types": list(robot.joint_types),
        "joint_lower": [float(v) for v in robot.lower],
        "joint_upper": [float(v) for v in robot.upper],
        "root_link": robot.root_link,
        "end_link": robot.end_link,
    }


# =============================================================================== data files
def evaluate_on_data(
    model: Any,
    path: str | Path,
    *,
    metadata: dict[str, Any] | None = None,
    robot: Robot | None = None,
    joint_columns: Sequence[str] | str | None = None,
    target_columns: Sequence[str] | str | None = None,
) -> list[tuple[str, ErrorStats]]:
    """Errors of ``model`` on the data file ``path`` (CSV/NPZ, :func:`kbmap_torch.data_files.read_data`).

    Returns ``[("data: NAME", stats)]``, followed by ``("  inside training range", ...)`` and
    ``("  outside training range", ...)`` rows when ``metadata`` records the training joint box
    (``train_theta_min`` / ``train_theta_max``, ``(d,)`` lists) and the file has samples there.

    Columns: ``joint_columns`` / ``target_columns`` if given, else the columns the model was
    fitted from (``metadata["joint_columns"]`` ...) if the file has them, else
    :func:`~kbmap_torch.data_files.read_data`'s defaults (joint names from ``robot`` or ``metadata``).

    Raises:
        ValueError: ``robot`` does not fit the model (:func:`check_model_for_robot`), or the file
            is missing columns / malformed (:func:`~kbmap_torch.data_files.read_data`).
    """
    import torch

    from .data_files import column_names, read_data

    meta = metadata or {}
    if robot is not None:
        check_model_for_robot(model, robot, meta)
    names = robot.joint_names if robot is not None else meta.get("joint_names")
    columns = set(column_names(path))

    def stored(key: str) -> list[str] | None:
        # the columns the model was fitted from, if this file has them too
        cols = meta.get(key)
        ok = isinstance(cols, list) and all(isinstance(c, str) and c in columns for c in cols)
        return cols if ok else None

    jcols = joint_columns or stored("joint_columns")
    tcols = target_columns or stored("target_columns")
    table = read_data(
        path,
        joint_columns=jcols,
        target_columns=tcols,
        outputs=int(model.out_features),
        n_joints=model.n_joints,
        joint_names=names,
    )
    pred = predict_chunked(model, table.theta)
    rows = [(f"data: {Path(path).name}", error_stats(pred, table.target))]
    lo, hi = meta.get("train_theta_min"), meta.get("train_theta_max")
    if isinstance(lo, list) and isinstance(hi, list) and len(lo) == len(hi) == model.n_joints:
        lo_t = torch.tensor(lo, dtype=torch.float64)
        hi_t = torch.tensor(hi, dtype=torch.float64)
        inside = ((table.theta >= lo_t) & (table.theta <= hi_t)).all(dim=1)
        for label, mask in (("inside training range", inside), ("outside training range", ~inside)):
            if bool(mask.any()):
                rows.append((f"  {label}", error_stats(pred[mask], table.target[mask])))
    return rows


def layer_for_data(
    path: str | Path,
    robot: Robot | None = None,
    *,
    outputs: str = "position",
    basis: str = "spline",
    joint_types: str | None = None,
    joint_columns: Sequence[str] | str | None = None,
    target_columns: Sequence[str] | str | None = None,
) -> tuple[KBMapLayer, DataTable]:
    """An unfitted float64 :class:`~kbmap_torch.KBMapLayer` for the data file ``path`` and the
    file's table (``theta (m, d)``, ``target (m, 3 | 12)``).

    With a ``robot`` the layer is :meth:`KBMapLayer.from_robot` (``joint_types``, if given, must
    agree with it); without one ``joint_types`` (e.g. ``"PRRRRRRR"``) is required and each
    prismatic joint's basis range is the data's range of that column (the affine prismatic basis
    spans the same functions for any range; the data range only sets the conditioning).

    Raises:
        ValueError: no ``joint_types`` without a robot, ``joint_types`` disagreeing with the
            robot, or a missing / malformed file (:func:`~kbmap_torch.data_files.read_data`).
    """
    import torch

    from .data_files import read_data
    from .layer import KBMapLayer, parse_joint_types

    if robot is not None:
        if joint_types is not None:
            parse_joint_types(joint_types)
            if joint_types.upper() != robot.joint_codes:
                raise ValueError(
                    f"--joint-types {joint_types} disagrees with the robot's {robot.joint_codes}"
                )
        table = read_data(
            path,
            joint_columns=joint_columns,
            target_columns=target_columns,
            outputs=outputs,
            n_joints=robot.n_joints,
            joint_names=robot.joint_names,
        )
        layer = KBMapLayer.from_robot(robot, outputs, basis=basis, dtype=torch.float64)
        return layer, table
    if joint_types is None:
        raise ValueError(
            "--data without --urdf/--robot needs --joint-types (one letter per joint column, "
            "R revolute, P prismatic, e.g. PRRRRRRR)"
        )
    types = parse_joint_types(joint_types)
    table = read_data(
        path,
        joint_columns=joint_columns,
        target_columns=target_columns,
        outputs=outputs,
        n_joints=len(types),
    )
    # The affine prismatic basis spans the same functions for any (low, high); the data range
    # only sets the conditioning, so it is the natural default.
    limits = []
    for k, t in enumerate(types):
        if t == "prismatic":
            lo, hi = float(table.theta[:, k].min()), float(table.theta[:, k].max())
            if not hi > lo:
                lo, hi = lo - 0.5, lo + 0.5
            limits.append((lo, hi))
    layer = KBMapLayer(
        types,
        3 if outputs == "position" else 12,
        basis=basis,
        prismatic_limits=limits,
        dtype=torch.float64,
    )
    return layer, table


def default_joint_limits(model: Any) -> tuple[Tensor, Tensor]:
    """Joint limits ``(lower (d,), upper (d,))`` float64 for a model without a robot: revolute
    joints ±π, prismatic joints the model's basis range (``model.prismatic_limits``)."""
    import torch

    d = int(model.n_joints)
    lower = torch.full((d,), -math.pi, dtype=torch.float64)
    upper = torch.full((d,), math.pi, dtype=torch.float64)
    pl = list(getattr(model, "prismatic_limits", ()))
    for k, t in enumerate(model.joint_types):
        if t == "prismatic":
            lower[k], upper[k] = pl.pop(0)
    return lower, upper
