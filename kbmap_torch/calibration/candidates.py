"""The candidate models of :func:`~kbmap_torch.calibration.calibrate` (one registry,
:func:`candidate_specs`), their λ grids and row caps, and the tensor-train fit."""

from __future__ import annotations

import copy
import math
from dataclasses import dataclass

import torch
from torch import Tensor, nn

from ..pose import features_to_pose
from ..tensor_train import TensorTrainKBMap
from .compliance import CompliantModel
from .registration import _Setup

F64 = torch.float64

CANDIDATES = (
    "registration",
    "joint offsets",
    "geometric",
    "geometric + compliance",
    "geometric + compliance + tilt",
    "TT, nominal prior",
    "TT residual",
)
"""Candidate names, in fitting order (``methods=`` takes a subset)."""
#: λ grids (per-sample mean squared error in m² + λ · ||penalised||²).
GEOMETRIC_RIDGES = tuple(10.0 ** (-k / 2) for k in range(4, 15))  # 1e-2 .. 1e-7, half decades
TT_RIDGES = tuple(10.0 ** (-k / 2) for k in range(0, 11))  # 1 .. 1e-5
#: The λ path (large to small, warm-started) stops after this many values without improvement.
RIDGE_PATIENCE = 3
GEOMETRIC_SELECT_ROWS = 1000
TT_SELECT_ROWS = 300
TT_SELECT_ITERATIONS = 40
TT_FINAL_ROWS = 1200


@dataclass(frozen=True)
class _Spec:
    """One candidate: name, parameter count and how it is fitted."""

    name: str
    n_parameters: int
    ridges: tuple[float, ...]
    twists: str = "none"  # geometric family: the fit_chain set-up
    compliance: bool | str = False
    prior: str = ""  # TT family: "registration" or "best geometric"

    @property
    def tt(self) -> bool:
        return bool(self.prior)


def _candidate_specs(setup: _Setup, n_pts: int) -> list[_Spec]:
    """The candidates of :data:`CANDIDATES`, in order (their parameter counts)."""
    d = setup.d
    n_frames = (6 if setup.fit_base else 0) + (6 if setup.form == "pose" else 3 * n_pts)
    pri = sum(t == "prismatic" for t in setup.geometry.joint_types)
    g = GEOMETRIC_RIDGES
    return [
        _Spec("registration", n_frames, (0.0,)),
        _Spec("joint offsets", n_frames + d, (0.0,), "offsets"),
        _Spec("geometric", n_frames + 6 * d + pri, g, "full"),
        _Spec("geometric + compliance", n_frames + 7 * d + pri, g, "full", True),
        _Spec("geometric + compliance + tilt", n_frames + 8 * d + pri, g, "full", "tilt"),
        _Spec("TT, nominal prior", 0, TT_RIDGES, prior="registration"),
        _Spec("TT residual", 0, TT_RIDGES, prior="best geometric"),
    ]


# ============================================================================== TT candidates
def _tt_target(y: Tensor, form: str, c: float) -> Tensor:
    if form == "points":
        return y.reshape(y.shape[0], -1)
    p = y[:, :3, 3] / c
    return torch.cat([p, y[:, :3, :3].reshape(-1, 9)], dim=1)


def _scaled(tt: TensorTrainKBMap, factor: float) -> TensorTrainKBMap:
    """A pose TT whose translation column is multiplied by ``factor`` (a copy)."""
    out = copy.deepcopy(tt)
    with torch.no_grad():
        out.right[:, 3] *= factor
    return out


def _fit_tt(
    prior_model: nn.Module,
    th: Tensor,
    y: Tensor,
    setup: _Setup,
    ridge: float,
    start: nn.Module | None,
    iterations: int,
) -> nn.Module:
    """TT with a ridge toward ``prior_model``'s cores (behind its compliance, if any)."""
    comp = prior_model if isinstance(prior_model, CompliantModel) else None
    prior = comp.model if comp is not None else prior_model
    assert isinstance(prior, TensorTrainKBMap)
    th_c = th if comp is None else comp.corrected(th)
    c = setup.rot_length / math.sqrt(2.0) if setup.form == "pose" else 1.0
    tgt = _tt_target(y, setup.form, c)
    n_rows = y.shape[1] if setup.form == "points" else 1
    lam = ridge * th.shape[0] * (n_rows if setup.form == "points" else 1.0 / c**2)
    pri = _scaled(prior, 1.0 / c) if setup.form == "pose" else prior
    model = TensorTrainKBMap(
        prior.joint_types,
        prior.out_features,
        rank=prior.rank,
        prismatic_limits=list(prior.prismatic_limits) or None,
        layout=prior.layout,
        dtype=F64,
    )
    init = "prior"
    if start is not None:
        st = start.model if isinstance(start, CompliantModel) else start
        assert isinstance(st, TensorTrainKBMap)
        s2 = _scaled(st, 1.0 / c) if setup.form == "pose" else st
        model.load_state_dict(s2.state_dict())
        init = "current"
    model.fit(th_c, tgt, prior=pri, ridge=lam, init=init, max_iterations=iterations)
    if setup.form == "pose":
        with torch.no_grad():
            model.right[:, 3] *= c
    return model if comp is None else comp.with_model(model)


def _model_predict(model: nn.Module, th: Tensor, setup: _Setup, n: int) -> Tensor:
    with torch.no_grad():
        out = model(th).to(F64)
    if setup.form == "points":
        return out.reshape(th.shape[0], n, 3)
    return features_to_pose(out, project=False)


def _subsample(idx: Tensor, cap: int, gen: torch.Generator) -> Tensor:
    if idx.numel() <= cap:
        return idx
    return idx[torch.randperm(idx.numel(), generator=gen)[:cap]].sort().values
