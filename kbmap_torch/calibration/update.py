r"""Keep calibrating while the robot works: predict, then update, and notice a change.

:func:`update_calibration` (``Calibration.update``) takes a stream of measurements in the
calibration's form and measurement frame, row by row:

1. **Predict** the row with the current chain (:class:`~.calibrated_chain.CalibratedChain`, compliance
   and tilt included) and record its position error *before* the row is learned (the
   prequential error: what the model would have told the user).
2. **Detect** a change of the kinematics (a tool knocked, a joint re-zeroed) with a one-sided
   CUSUM on ``z = e² / σ²`` (``e`` the row's position error: RMS over the points, the frame
   origin for poses; ``σ²`` the mean square of the calibration's own held-out errors):
   ``S ← max(0, S + z - k)`` with ``k = 2 ln 2``, the log-likelihood-ratio allowance for a
   doubling of the squared error, and an alarm when ``S > h``. The threshold ``h`` comes from
   the data: the CUSUM (restarted after each alarm) is run on streams drawn from the Gamma law
   with the mean and variance of the calibration's held-out ``z`` (:func:`cusum_threshold`)
   and ``h`` is set where its alarm count per row equals ``false_alarm_rate``: the designed
   rate for independent rows of that law. After an alarm the detector is
   restarted and held off for ``HOLD · settle`` rows (``settle = ⌈P / q⌉``, the rows that
   determine every parameter), during which the Huber weight is off (large errors are then
   the change, not outliers).
3. **Update** the chain's parameters by one Gauss-Newton step of recursive least squares
   with stabilised forgetting, in the local parameters ``δ`` of the chain (joint-origin
   twists, prismatic scales, the measurement frame if it was estimated, the tool; see
   :mod:`~.chains`): with the row's Jacobian ``H`` and residual ``r`` (position, and for poses
   the rotation vector times the reach ``ℓ``, as in the calibration), weighted by ``W = 1 /
   σ_c²`` (per component) and a Huber weight on ``√z``,

       Λ⁻ = λ Λ + (1 - λ) Λ₀,   Λ = Λ⁻ + Hᵀ W H,   δ = Λ⁻¹ Hᵀ W r,

   then ``δ`` is folded into the chain (the linearisation point moves with it, ``δ`` restarts
   at 0). ``Λ₀`` is the prior information (``prior_m`` metres per translation, ``prior_m /
   ℓ`` radians per rotation): the information never falls below it, so directions the stream
   does not excite keep their value (the calibration's, where it kept undetermined
   combinations at nominal) and their uncertainty stays bounded (no covariance wind-up).
   ``λ = 1 - 1 / memory``. The stream starts from the calibration's own information (its
   Jacobian at the configurations it was fitted on, :attr:`ErrorBound.reference`). After an
   alarm the data part of ``Λ`` shrinks to ``KEEP · settle`` rows' worth (``Λ ← Λ₀ + β (Λ -
   Λ₀)``): which directions are determined is kept, but the next rows outweigh everything
   learned before the change, so the parameters follow it within a few rows.

Memory is one ``P × P`` matrix (``P ≤ 6 d + d_p + 6 + 3 n``) whatever the stream's length; a
row costs one chain product with its prefix / suffix Jacobian and a ``P × P`` Cholesky
solve (timed in ``scripts/bench_online_calibration.py``). The compliance and tilt values are
kept; a TT model (the "TT" candidates) is not a chain and cannot be updated.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from torch import Tensor

from .. import so3
from .calibrated_chain import CalibratedChain
from .chain import chain_model

__all__ = ["CalibrationUpdate", "cusum_threshold", "update_calibration"]

F64 = torch.float64
ALLOWANCE = 2.0 * math.log(2.0)
"""CUSUM allowance ``k``: the log-likelihood ratio per row of a doubled squared error."""
HUBER = 3.0
"""Rows whose normalised error ``√z`` exceeds this are down-weighted by ``HUBER / √z``."""
KEEP = 0.5
"""After an alarm the data part of ``Λ`` keeps ``KEEP · settle`` rows' worth of information."""
HOLD = 4
"""After an alarm the detector waits ``HOLD · settle`` rows: until the rows since the change
determine every parameter several times over (a model still converging would raise again)."""
_STREAMS = 128
_MIN_REFERENCE = 5
_STATE = "kbmap_torch.calibration.online/1"


@dataclass(frozen=True)
class CalibrationUpdate:
    """The result of one :func:`update_calibration` call.

    Attributes:
        errors: ``(m,)`` metres: each row's position error predicted *before* that row was
            learned (RMS over the points; the frame origin for poses).
        rotation_errors: ``(m,)`` radians (poses), else ``None``.
        change_at: the first row (of this call) where a change was detected, or ``None``.
        changes: every such row.
        statistic: ``(m,)`` the CUSUM after each row (an alarm when it exceeds ``threshold``;
            it restarts at 0 after one).
        threshold: ``h``; noise_m: ``σ``, the reference RMS position error (m).
    """

    errors: Tensor
    rotation_errors: Tensor | None
    change_at: int | None
    changes: tuple[int, ...]
    statistic: Tensor
    threshold: float
    noise_m: float


def cusum_threshold(
    z: Tensor,
    false_alarm_rate: float,
    *,
    allowance: float = ALLOWANCE,
    streams: int = _STREAMS,
    seed: int = 0,
) -> float:
    """The CUSUM threshold ``h`` for a false-alarm rate per row, from reference ``z``.

    The stationary law of ``z`` is taken as the Gamma distribution with the reference's mean
    and variance (``e²`` of Gaussian residuals is a scaled χ², a Gamma; matching two moments
    keeps the tail a few dozen rows cannot show, which resampling them would cut off).
    ``S ← max(0, S + z* - k)``, restarted at 0 after each alarm (``S > h``), is run on
    ``streams`` streams of ``4 L`` draws (``L = ⌈1 / false_alarm_rate⌉``) for a grid of ``h``
    at once; ``h`` is where the alarm count per row crosses the rate (interpolated in ``log``
    rate). The grid spans a first guess, the ``1 - e⁻¹`` quantile of the streams' maxima over
    ``L`` rows (exact for an exponential first passage), times 0.25 to 3.

    Args:
        z: ``(n,)`` reference values (``e² / σ²`` of stationary rows), ``n ≥ 5``.
        false_alarm_rate: alarms per row on stationary data, in ``(0, 0.5)``.
    """
    zz = z.detach().to(F64).reshape(-1)
    if zz.numel() < _MIN_REFERENCE or not bool(torch.isfinite(zz).all()):
        raise ValueError(f"z: need at least {_MIN_REFERENCE} finite reference values")
    if not (0.0 < false_alarm_rate < 0.5):
        raise ValueError(f"false_alarm_rate must be in (0, 0.5), got {false_alarm_rate!r}")
    length = math.ceil(1.0 / false_alarm_rate)
    mean, var = float(zz.mean()), float(zz.var())
    if not (mean > 0 and var > 0):
        raise ValueError("z: the reference values need a positive mean and spread")
    shape = mean * mean / var
    rng = np.random.default_rng(seed)

    def increments(n: int) -> Tensor:
        draw = rng.gamma(shape, mean / shape, size=(n, streams))
        return torch.from_numpy(draw) - allowance

    s = torch.zeros(streams, dtype=F64)
    top = torch.zeros(streams, dtype=F64)
    for start in range(0, length, 1024):
        inc = increments(min(1024, length - start))
        for t in range(inc.shape[0]):
            s = (s + inc[t]).clamp_min(0.0)
            top = torch.maximum(top, s)
    guess = max(float(torch.quantile(top, 1.0 - math.exp(-1.0))), 1e-6)
    grid = guess * torch.linspace(0.25, 3.0, 56, dtype=F64)
    s = torch.zeros(streams, grid.numel(), dtype=F64)
    count = torch.zeros(grid.numel(), dtype=F64)
    steps = 4 * length
    for start in range(0, steps, 1024):
        inc = increments(min(1024, steps - start))
        for t in range(inc.shape[0]):
            s = (s + inc[t][:, None]).clamp_min(0.0)
            hit = s > grid
            count += hit.sum(0)
            s = s.masked_fill(hit, 0.0)
    rate = count / (streams * steps)
    below = (rate <= false_alarm_rate).nonzero()
    if below.numel() == 0:
        return float(grid[-1])
    j = int(below[0])
    if j == 0:
        return float(grid[0])
    lo, hi = math.log(max(float(rate[j - 1]), 1e-300)), math.log(max(float(rate[j]), 1e-300))
    target = math.log(false_alarm_rate)
    w = 0.0 if hi == lo else (lo - target) / (lo - hi)
    return float(grid[j - 1] + w * (grid[j] - grid[j - 1]))


# ============================================================================== the state
@dataclass
class _Online:
    """The online state (see :func:`_new_state` / :meth:`state`)."""

    information: Tensor  # (P, P) Λ
    prior: Tensor  # (P,) diagonal of Λ₀
    forgetting: float
    noise_m: float
    huber: float
    threshold: float
    allowance: float
    false_alarm_rate: float
    settle: int
    rows_worth: float  # the data in Λ, in rows (forgetting-weighted)
    cusum: float = 0.0
    hold: int = 0
    rows: int = 0
    alarms: int = 0

    def state(self) -> dict[str, Any]:
        return {"format": _STATE, **{k: getattr(self, k) for k in self.__dataclass_fields__}}

    @classmethod
    def from_state(cls, st: dict[str, Any]) -> _Online:
        if st.get("format") != _STATE:
            raise ValueError(f"not an online-calibration state (format {_STATE})")
        return cls(**{k: st[k] for k in cls.__dataclass_fields__})


def _reference_errors(cal: Any) -> Tensor:
    """The chosen candidate's held-out per-row errors (m)."""
    for c in cal.candidates:
        if c.name == cal.method and len(c.errors_mm) >= _MIN_REFERENCE:
            return torch.tensor(c.errors_mm, dtype=F64) * 1e-3
    raise ValueError(
        "the calibration has fewer than 5 held-out errors of its chosen model; pass "
        "reference_errors= (stationary per-row position errors, metres)"
    )


def _prior_diagonal(chain: CalibratedChain, prior_m: float, reach: float) -> Tensor:
    units = chain.local_units()
    span = [
        max(abs(hi - lo), 1e-3)
        for (lo, hi), k in zip(
            zip(chain.lower, chain.upper, strict=True), chain.geometry.joint_types, strict=True
        )
        if k == "prismatic"
    ]
    std = []
    j = 0
    for u in units:
        if u == "rad":
            std.append(prior_m / reach)
        elif u == "1":
            std.append(prior_m / span[j])
            j += 1
        else:
            std.append(prior_m)
    return torch.tensor(std, dtype=F64).pow(-2)


def _new_state(
    cal: Any,
    chain: CalibratedChain,
    *,
    memory: float,
    prior_m: float,
    false_alarm_rate: float,
    reference_errors: Any,
) -> _Online:
    if not (math.isfinite(memory) and memory >= 1.0):
        raise ValueError(f"memory must be a number of rows >= 1, got {memory!r}")
    if not (math.isfinite(prior_m) and prior_m > 0):
        raise ValueError(f"prior_m must be a positive length (m), got {prior_m!r}")
    ref = (
        _reference_errors(cal)
        if reference_errors is None
        else torch.as_tensor(reference_errors, dtype=F64).reshape(-1)
    )
    if ref.numel() < _MIN_REFERENCE or not bool(torch.isfinite(ref).all() and (ref >= 0).all()):
        raise ValueError(f"reference_errors: need at least {_MIN_REFERENCE} finite errors >= 0 (m)")
    sigma2 = float(ref.pow(2).mean())
    if sigma2 <= 0:
        raise ValueError("reference_errors are all 0: no scale for the residuals")
    reach = max(float(getattr(cal, "rot_length", 0.0)), 0.05)
    prior = _prior_diagonal(chain, prior_m, reach)
    rows = 6 if chain.form == "pose" else 3 * chain.n_points
    return _Online(
        information=_calibration_information(cal, chain, prior, 3.0 / sigma2),
        prior=prior,
        forgetting=1.0 - 1.0 / float(memory),
        noise_m=math.sqrt(sigma2),
        huber=HUBER,
        threshold=cusum_threshold(ref.pow(2) / sigma2, false_alarm_rate),
        allowance=ALLOWANCE,
        false_alarm_rate=float(false_alarm_rate),
        settle=math.ceil(chain.n_local / rows),
        rows_worth=0.0 if cal.bound is None else float(cal.bound.reference.shape[0]),
    )


def _calibration_information(
    cal: Any, chain: CalibratedChain, prior: Tensor, weight: float
) -> Tensor:
    """``Λ₀ + W Σ_j H_jᵀ H_j`` over the configurations the calibration was fitted on (its
    error bound's reference rows): the Gauss-Newton information the stream starts from.
    Only ``Λ₀`` for a calibration without them."""
    info = torch.diag(prior)
    bound = getattr(cal, "bound", None)
    if bound is None:
        return info
    th = bound.reference.to(F64)
    mots = chain.motions(th)
    for i in range(th.shape[0]):
        _, jac = chain.row_jacobian(mots[i], th[i])
        info = info + weight * (jac.T @ jac)
    return info


# ============================================================================== one row
def _residual(pred: Tensor, y: Tensor, pose: bool, reach: float) -> tuple[Tensor, float, float]:
    """``(r, e, φ)``: the residual vector, the position error (m) and the rotation error."""
    if pose:
        dp = y[:3, 3] - pred[:3, 3]
        rot = so3.log(y[:3, :3] @ pred[:3, :3].T)
        r = torch.cat([dp, reach * rot])
        return r, float(dp.norm()), float(rot.norm())
    diff = y - pred
    return diff.reshape(-1), float(diff.pow(2).sum(-1).mean().sqrt()), math.nan


def _step(
    st: _Online, chain: CalibratedChain, motions: Tensor, theta: Tensor, y: Tensor, reach: float
) -> tuple[CalibratedChain, float, float, bool]:
    """Predict, detect, update one row; ``(chain, error, rotation error, alarm)``."""
    pose = chain.form == "pose"
    pred, jac = chain.row_jacobian(motions, theta)
    r, e, phi = _residual(pred, y, pose, reach)
    z = e * e / (st.noise_m**2)
    alarm = False
    if st.hold > 0:
        st.hold -= 1
    else:
        st.cusum = max(0.0, st.cusum + z - st.allowance)
        if st.cusum > st.threshold:
            alarm = True
            st.cusum, st.hold, st.alarms = 0.0, HOLD * st.settle, st.alarms + 1
            # the data part of Λ shrunk to KEEP · settle rows' worth: its shape (which
            # directions are determined) stays, the next rows outweigh the old ones
            keep = min(1.0, KEEP * st.settle / max(st.rows_worth, 1.0))
            prior = torch.diag(st.prior)
            st.information = prior + keep * (st.information - prior)
            st.rows_worth *= keep
    # Huber weight against outliers, but not while adapting after an alarm (large errors
    # are then the change itself)
    huber = 1.0 if st.hold > 0 or math.sqrt(z) <= st.huber else st.huber / math.sqrt(z)
    w = huber * 3.0 / st.noise_m**2  # 1 / σ_c²: σ² is the mean square of a 3-vector error
    lam = st.forgetting
    info = lam * st.information + torch.diag((1.0 - lam) * st.prior)
    info = info + w * (jac.T @ jac)
    st.information = 0.5 * (info + info.T)
    fac = torch.linalg.cholesky(st.information)
    delta = torch.cholesky_solve((w * (jac.T @ r))[:, None], fac)[:, 0]
    st.rows += 1
    st.rows_worth = lam * st.rows_worth + 1.0
    return chain.moved(delta), e, phi, alarm


# ============================================================================== the driver
def update_calibration(
    cal: Any,
    theta: Any,
    measured: Any,
    *,
    memory: float = 200.0,
    prior_m: float = 1e-3,
    false_alarm_rate: float = 1e-3,
    reference_errors: Any = None,
) -> CalibrationUpdate:
    """Predict-then-update ``cal`` on new measurements, in place (see the module docstring).

    Args:
        cal: a :class:`~kbmap_torch.calibration.Calibration` of a chain model (every
            candidate but the TT ones). Its ``model``, ``chain``, ``base_transform``, ``tool``
            and ``online`` state are replaced; ``save`` / ``load`` keep them.
        theta: ``(m, d)`` joint values, in time order.
        measured: ``(m, 3)``, ``(m, n, 3)`` or ``(m, 4, 4)`` as in :func:`calibrate`, in the
            same measurement frame.
        memory: effective number of past rows (``λ = 1 - 1 / memory``).
        prior_m: the prior's standard deviation per translation parameter (m; rotations
            ``prior_m / ℓ``).
        false_alarm_rate: the change detector's false alarms per row on stationary data.
        reference_errors: stationary per-row position errors (m) to set the residual scale
            and the threshold from (default: the calibration's held-out errors).

    The options apply when the online state is created (the first call); later calls
    continue it (``cal.online = None`` starts afresh).

    Returns:
        A :class:`CalibrationUpdate`.

    Raises:
        ValueError: bad shapes or values, a different form, a TT model, no reference errors.
    """
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # P x P solves: threads only add synchronisation cost
    try:
        return _update(cal, theta, measured, memory, prior_m, false_alarm_rate, reference_errors)
    finally:
        torch.set_num_threads(threads)


def _update(
    cal: Any,
    theta: Any,
    measured: Any,
    memory: float,
    prior_m: float,
    false_alarm_rate: float,
    reference_errors: Any,
) -> CalibrationUpdate:
    from .inputs import _prepare

    chain = getattr(cal, "chain", None)
    if not isinstance(chain, CalibratedChain):
        raise ValueError("this calibration has no chain record (an older file): calibrate again")
    th, y, _ = _prepare(theta, measured, cal.n_joints, "update", cal.form)
    if cal.online is None:
        _check_chain_model(cal, chain)
        st = _new_state(
            cal,
            chain,
            memory=float(memory),
            prior_m=float(prior_m),
            false_alarm_rate=float(false_alarm_rate),
            reference_errors=reference_errors,
        )
    else:
        st = _Online.from_state(cal.online)
    reach = max(float(cal.rot_length), 0.05)
    mots = chain.motions(th)
    m = th.shape[0]
    errors = torch.empty(m, dtype=F64)
    rot = torch.empty(m, dtype=F64)
    stat = torch.empty(m, dtype=F64)
    changes: list[int] = []
    for i in range(m):
        chain, errors[i], rot[i], alarm = _step(st, chain, mots[i], th[i], y[i], reach)
        stat[i] = st.cusum
        if alarm:
            changes.append(i)
    _store(cal, chain, st)
    return CalibrationUpdate(
        errors=errors,
        rotation_errors=rot if chain.form == "pose" else None,
        change_at=changes[0] if changes else None,
        changes=tuple(changes),
        statistic=stat,
        threshold=st.threshold,
        noise_m=st.noise_m,
    )


def _check_chain_model(cal: Any, chain: CalibratedChain) -> None:
    """The calibration's model must be its chain (not a TT fitted beyond it)."""
    lo = torch.tensor(chain.lower, dtype=F64)
    hi = torch.tensor(chain.upper, dtype=F64)
    th = lo + (hi - lo) * torch.rand(
        8, chain.n_joints, generator=torch.Generator().manual_seed(0), dtype=F64
    )
    full = cal.predict(th).to(F64).cpu()
    mine = chain.predict(th)
    if cal.form == "point":
        mine = mine[:, 0]
    scale = float(full.abs().max()) + 1.0
    tol = 1e-9 if cal.dtype == F64 else 1e-4
    if float((full - mine).abs().max()) > tol * scale:
        raise ValueError(
            f"update: the model {cal.method!r} is not the calibrated chain (a TT model); "
            "online updates work on the chain candidates (calibrate with methods= excluding "
            "the TT ones)"
        )


def _store(cal: Any, chain: CalibratedChain, st: _Online) -> None:
    """The updated chain into the calibration: model, frames, chain record, online state."""
    model = chain_model(chain.geometry, chain.to_fit())
    ref = next(iter(cal.model.buffers()), None)
    params = list(cal.model.parameters())
    like = params[0] if params else ref
    if like is not None:
        model = model.to(dtype=like.dtype, device=like.device)
    cal.model = model
    cal.chain = chain
    cal.base_transform = chain.base.to(cal.base_transform)
    tool = chain.tool[0] if cal.form == "point" else chain.tool
    cal.tool = tool.to(cal.tool)
    cal.online = st.state()
    if cal.method in getattr(cal, "models", {}):
        cal.models[cal.method] = model
