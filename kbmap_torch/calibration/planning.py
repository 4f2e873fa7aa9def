r"""Which poses to measure: :func:`plan_poses` (I-optimal, greedy, on the identification Jacobian).

The geometric model of :mod:`~kbmap_torch.calibration.geometric` (a twist on every joint
origin, the prismatic scales, the measurement frame ``Y`` and the tool ``X``), linearised at
the nominal chain (or at a calibration's frames), predicts the measurement of configuration
``θ_j`` with the Jacobian ``J_j (q, P)`` (``q`` residual components: 3 per point; for a pose
the position and the rotation columns weighted by ``ℓ / √2``, ``ℓ`` the arm's reach, as in
the fit). After measuring the set ``S`` the parameter covariance is ``σ² M_S⁻¹`` with
``M_S = M_0 + Σ_{j∈S} J_jᵀ J_j``, and the mean prediction variance over the candidates (the
region of interest) is ``σ² tr(M_S⁻¹ A)``, ``A = mean_j J_jᵀ J_j``. :func:`plan_poses` adds the
candidate that lowers it most, ``k`` times (the I-optimal criterion; D-optimal, maximising
``log det M_S``, is there for comparison: it spends measurements on parameters whatever
their effect on the predictions). Adding ``j`` (Woodbury, a rank-``q`` update):

    tr(M⁻¹A) - tr(M_new⁻¹A) = tr(S_j⁻¹ G_j A G_jᵀ),     G_j = J_j M⁻¹,  S_j = I_q + G_j J_jᵀ

and ``log det M_new - log det M = log det S_j``. ``M_0``: the information of the measurements a
``calibration`` was fitted on (to plan the next ones), plus ``10⁻⁹ · tr(A) / P · I`` so that it
is invertible before ``P`` parameters are covered (a numerical floor, not a prior belief: it
only orders the first picks while ``M_S`` is still singular).

Cost: the Jacobian O(m · P · d); each greedy step O(m · q · P²) and one ``P × P`` update.
"""

from __future__ import annotations

from typing import Any

import torch
from torch import Tensor

from .._batch import as_float_tensor
from ..tensor_train import ChainGeometry
from .data import MEASURES
from .geometric import _Problem
from .registration import _nominal_a, _reach, geometry_of
from .result import Calibration

__all__ = ["CRITERIA", "identification_jacobian", "plan_poses"]

F64 = torch.float64
CRITERIA = ("I", "D")
"""``"I"``: minimise the mean prediction variance over the candidates; ``"D"``: maximise
``log det`` of the information (for comparison)."""
_FLOOR = 1e-9
#: Markers of ``measure="points"`` without a calibration: 5 cm along the end link's x, y, z.
DEFAULT_MARKERS = 0.05 * torch.eye(3, dtype=F64)


def _frames(
    geometry: ChainGeometry, measure: str, calibration: Calibration | None
) -> tuple[Tensor, Tensor]:
    """``base (4, 4)`` and ``tool`` (``(n, 3)`` points or ``(4, 4)``) to linearise at."""
    if calibration is not None:
        base = calibration.base_transform.detach().to(F64).cpu()
        tool = calibration.tool.detach().to(F64).cpu()
        return base, (tool if measure == "pose" else tool.reshape(-1, 3))
    eye = torch.eye(4, dtype=F64)
    if measure == "pose":
        return eye, eye
    return eye, (torch.zeros(1, 3, dtype=F64) if measure == "point" else DEFAULT_MARKERS)


def identification_jacobian(
    robot: Any, theta: Tensor, *, measure: str = "pose", calibration: Calibration | None = None
) -> Tensor:
    """The geometric model's Jacobian per configuration (see the module docstring).

    Args:
        robot: the nominal :class:`~kbmap_torch.robots.Robot` (or a pytorch-kinematics chain).
        theta: ``(m, d)`` configurations (rad, m).
        measure: ``"point"``, ``"points"`` or ``"pose"``.
        calibration: linearise at its frames (its form must be ``measure``).

    Returns:
        ``(m, q, P)`` float64: ``q`` residual components (3 per point, 12 for a pose),
        ``P`` parameters (twists, prismatic scales, measurement frame, tool).
    """
    geometry, th = _checked(robot, theta, measure, calibration)
    return _jacobian(geometry, th, measure, calibration)


def _checked(
    robot: Any, theta: Any, measure: str, calibration: Calibration | None
) -> tuple[ChainGeometry, Tensor]:
    if measure not in MEASURES:
        raise ValueError(f"measure must be one of {MEASURES}, got {measure!r}")
    geometry = geometry_of(robot)
    d = geometry.n_joints
    th = as_float_tensor(theta, "candidates").detach().to(F64).cpu()
    if th.dim() != 2 or th.shape[1] != d or th.shape[0] < 1:
        raise ValueError(f"candidates: expected shape (m, {d}) with m >= 1, got {tuple(th.shape)}")
    if not bool(torch.isfinite(th).all()):
        raise ValueError("candidates: contain NaN or inf")
    if calibration is not None:
        if not isinstance(calibration, Calibration):
            raise TypeError(
                f"calibration: expected a Calibration, got {type(calibration).__name__}"
            )
        if calibration.form != measure:
            raise ValueError(
                f"measure={measure!r} differs from the calibration's form {calibration.form!r}"
            )
        if calibration.n_joints != d:
            raise ValueError(f"calibration: {calibration.n_joints} joints, the robot has {d}")
    return geometry, th


def _jacobian(
    geometry: ChainGeometry, th: Tensor, measure: str, calibration: Calibration | None
) -> Tensor:
    base, tool = _frames(geometry, measure, calibration)
    form = "pose" if measure == "pose" else "points"
    m = th.shape[0]
    target = (
        torch.zeros(m, 4, 4, dtype=F64)
        if form == "pose"
        else torch.zeros(m, *tool.shape, dtype=F64)
    )
    rot_length = _reach(_nominal_a(geometry, th), tool, form)
    prob = _Problem(
        geometry,
        th,
        target,
        form,
        base0=base,
        tool0=tool,
        fit_base=True,
        twists="full",
        lever=None,
        ridge=0.0,
        weights=None,
        rot_length=rot_length,
    )
    _, jac = prob.residual_and_jacobian(torch.zeros(prob.n, dtype=F64))
    assert jac is not None
    q = 12 if form == "pose" else 3 * tool.shape[0]
    n_rows = 1 if form == "pose" else tool.shape[0]
    return jac[: m * q].reshape(m, q, prob.n) * (m * n_rows) ** 0.5


def plan_poses(
    robot: Any,
    candidates: Any,
    k: int,
    *,
    measure: str = "pose",
    seed: int = 0,
    calibration: Calibration | None = None,
    criterion: str = "I",
) -> Tensor:
    """The ``k`` candidate rows whose measurement most lowers the mean prediction variance.

    Args:
        robot: the nominal :class:`~kbmap_torch.robots.Robot` (or a pytorch-kinematics chain).
        candidates: ``(m, d)`` reachable configurations (rad, m); also the region of interest.
        k: how many to choose, ``1 <= k <= m``.
        measure: ``"point"`` (one marker at the end-link origin, or the calibration's),
            ``"points"`` (:data:`DEFAULT_MARKERS` or the calibration's) or ``"pose"``.
        seed: the order in which exact ties are broken.
        calibration: plan the next measurements after the ones it was fitted on (their
            information is the start ``M_0``; its frames are used).
        criterion: ``"I"`` (default) or ``"D"`` (see the module docstring).

    Returns:
        ``(k,)`` distinct row indices (int64), in the order chosen.

    Raises:
        ValueError: bad shapes, NaN / inf, ``k`` out of range, unknown measure / criterion,
            or a calibration of another form. TypeError: not a robot or a Calibration.
    """
    geometry, th = _checked(robot, candidates, measure, calibration)
    m = th.shape[0]
    if not isinstance(k, int) or isinstance(k, bool) or not 1 <= k <= m:
        raise ValueError(f"k must be an int in [1, {m}] (the number of candidates), got {k!r}")
    if criterion not in CRITERIA:
        raise ValueError(f"criterion must be one of {CRITERIA}, got {criterion!r}")
    if not isinstance(seed, int) or isinstance(seed, bool):
        raise ValueError(f"seed must be an int, got {seed!r}")
    jac = _jacobian(geometry, th, measure, calibration)
    a = torch.einsum("jqp,jqr->pr", jac, jac) / m
    p = a.shape[0]
    info = _FLOOR * float(a.trace()) / p * torch.eye(p, dtype=F64)
    if calibration is not None and calibration.bound is not None:
        done = _jacobian(geometry, calibration.bound.reference, measure, calibration)
        info = info + torch.einsum("jqp,jqr->pr", done, done)
    return _greedy(jac, a, info, k, criterion, seed)


def _greedy(jac: Tensor, a: Tensor, info: Tensor, k: int, criterion: str, seed: int) -> Tensor:
    """``k`` greedy picks by the rank-``q`` Woodbury gains of the module docstring."""
    m, q, _ = jac.shape
    cov = torch.linalg.inv(info)
    cov = 0.5 * (cov + cov.T)
    eye = torch.eye(q, dtype=F64)
    order = torch.randperm(m, generator=torch.Generator().manual_seed(seed))
    jo = jac[order]
    taken = torch.zeros(m, dtype=torch.bool)
    picks: list[int] = []
    for _ in range(k):
        g = jo @ cov  # (m, q, P)
        s = eye + g @ jo.transpose(1, 2)
        if criterion == "I":
            gain = torch.linalg.solve(s, g @ a @ g.transpose(1, 2)).diagonal(dim1=1, dim2=2).sum(1)
        else:
            gain = torch.linalg.slogdet(s).logabsdet
        gain[taken] = -torch.inf
        j = int(gain.argmax())
        taken[j] = True
        picks.append(int(order[j]))
        gj = g[j]
        cov = cov - gj.T @ torch.linalg.solve(s[j], gj)
        cov = 0.5 * (cov + cov.T)
    return torch.tensor(picks, dtype=torch.long)
