r"""Closed-form value and joint Jacobian of the gravity lever and of the compliant chain.

One implementation, written once on an array namespace ``xp`` (``numpy`` or ``torch``: only
``@``, broadcasting, ``einsum``, ``stack``, ``concatenate``, ``where``, ``cos``, ``sin``,
``sinc``, ``sqrt`` are used): in torch it is :class:`~.compliance.GravityLever`'s,
:class:`~.compliance.CompliantModel`'s and :class:`~.chain.CompliantChain`'s evaluation
(any batch, any device, differentiable by autograd); in numpy it is their ``numpy_kinematics()``
(the small-batch capability of the IK, ``kbmap_torch.ik.NumpyKinematics``).

The nominal chain's frames after each joint's motion ``T_k = A_1 ⋯ A_k`` (``A_k = O_k J_k``)
give the world axes ``z_k = R_k a_k``, the joint origins ``o_k`` and the load point ``p``;
with ``b_k = p - o_k``, ``n_k = z_k × b_k`` and the unit gravity ``g = -e_z``:

    τ_k = a_k · (b_k × g) = g · n_k,        v_k = P⊥_k R_kᵀ (b_k × g)      (the bearing moment)

and, since a revolute joint ``j`` turns everything distal to it about ``z_j`` (a prismatic
one moves it along ``z_j``), with ``V_j = n_j`` (revolute) or ``z_j`` (prismatic) the
velocity of ``p``:

    ∂τ_k/∂θ_j = g · (z_j × n_k)  (j < k, revolute j),    g · (z_k × V_j)  (j ≥ k)
    ∂v_k/∂θ_j = -P⊥_k R_kᵀ (b_k × (z_j × g))  (j ≤ k, revolute j),  P⊥_k R_kᵀ (V_j × g)  (j > k)

(zero for a prismatic ``k``, and for a prismatic ``j < k``). The compliant chain
``M = Y Π_k (A'_k(θ'_k) B_k) X`` (calibrated cores ``A'``, ``θ' = θ + c ⊙ τ``,
``B_k = exp([e_k v_k]×)``) has, with prefixes ``P_k``, suffixes ``S_{k+1}`` and
``D = I + diag(c) ∂τ/∂θ``,

    ∂M/∂θ_i = Σ_k P_k A'_k,θ B_k S_{k+1} D_ki + Σ_k P_k A'_k [δ_ki]× B_k S_{k+1}

where ``δ_ki = J_l(w_k) e_k ∂v_k/∂θ_i`` (``J_l`` the left Jacobian of SO(3): ``d exp([w]×) =
[J_l(w) dw]× exp([w]×)``). Everything is a product of small per-joint matrices: ``O(d²)``
work per row, ``O(d)`` array calls whatever the batch. Tested in float64 against the torch
references (autograd through the pre-existing formulas) and central differences, far outside
the measured region too (``tests/test_fast_kinematics.py``).
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Any

import numpy as np
import torch

__all__ = [
    "ChainConstants",
    "ChainNumpyKinematics",
    "CompliantNumpyKinematics",
    "LeverConstants",
    "chain_terms",
    "lever_terms",
]

_POSE_INDEX = (3, 7, 11, 0, 1, 2, 4, 5, 6, 8, 9, 10)  # M (3, 4) row-major -> pose features
# E[m] = [e_m]×: [δ]× = Σ_m δ_m E[m]
_LEVI = np.zeros((3, 3, 3))
for _m, _x, _y in ((0, 1, 2), (1, 2, 0), (2, 0, 1)):
    _LEVI[_m, _y, _x], _LEVI[_m, _x, _y] = 1.0, -1.0


def _to(xp: Any, a: np.ndarray, like: Any) -> Any:
    """A float64 numpy constant on ``xp``'s side (``like``: a tensor giving dtype and device)."""
    if xp is np:
        return a
    return torch.as_tensor(a, dtype=like.dtype, device=like.device)


@dataclass(frozen=True)
class LeverConstants:
    """The nominal chain of a :class:`~.compliance.GravityLever` as arrays (one backend).

    ``cores (d, 3, 4, 4)`` (prismatic ones padded with a zero slice), ``axes (d, 3)``,
    ``load (4,)`` the load point after the last joint (``end · [point, 1]``), ``rev (d,)``
    revolute mask, ``center, inv_half (d,)`` the prismatic features' affine map (0 / 1 for
    revolute joints), ``proj (d, 3, 3)`` ``P⊥_k`` (zero for prismatic joints),
    ``lower_tau, upper_tau, lower_v, upper_v (d, d)`` the masks of the formulas above.
    """

    cores: Any
    axes: Any
    load: Any
    rev: Any
    center: Any
    inv_half: Any
    proj: Any
    lower_tau: Any
    upper_tau: Any
    lower_v: Any
    upper_v: Any

    @classmethod
    def build(cls, lever: Any) -> LeverConstants:
        """numpy float64 constants of ``lever`` (its ``geometry``, ``point``)."""
        g = lever.geometry
        d = g.n_joints
        cores = np.zeros((d, 3, 4, 4))
        for k, c in enumerate(g.cores()):
            cores[k, : c.shape[0]] = c.detach().cpu().numpy()
        axes = g.axes.detach().cpu().numpy().astype(np.float64)
        rev = np.array([t != "prismatic" for t in g.joint_types])
        center, inv_half = _prismatic_map(g.joint_types, g.prismatic_limits)
        unit = axes / np.linalg.norm(axes, axis=1, keepdims=True)
        proj = (np.eye(3) - unit[:, :, None] * unit[:, None, :]) * rev[:, None, None]
        pt = lever.point.detach().cpu().numpy().astype(np.float64)
        load = g.end.detach().cpu().numpy() @ np.append(pt, 1.0)
        kk, jj = np.meshgrid(np.arange(d), np.arange(d), indexing="ij")  # [k, j]
        revf = rev.astype(np.float64)
        return cls(
            cores=cores,
            axes=axes,
            load=load,
            rev=revf,
            center=center,
            inv_half=inv_half,
            proj=proj,
            lower_tau=(jj < kk) * revf[None, :] * revf[:, None],
            upper_tau=(jj >= kk) * revf[:, None],
            lower_v=(jj <= kk) * revf[None, :],
            upper_v=(jj > kk) * 1.0,
        )

    def on(self, xp: Any, like: Any) -> LeverConstants:
        """The same constants on ``xp``'s side (torch: ``like``'s dtype and device)."""
        if xp is np:
            return self
        return replace(self, **{k: _to(xp, v, like) for k, v in self.__dict__.items()})


def _prismatic_map(
    types: tuple[str, ...], limits: tuple[tuple[float, float], ...]
) -> tuple[np.ndarray, np.ndarray]:
    """``(center, 1 / half) (d,)``: a prismatic joint's feature ``s = (θ - center) / half``."""
    d = len(types)
    center, inv_half = np.zeros(d), np.ones(d)
    j = 0
    for k, t in enumerate(types):
        if t == "prismatic":
            lo, hi = limits[j]
            center[k], inv_half[k] = (lo + hi) / 2, 2.0 / (hi - lo)
            j += 1
    return center, inv_half


def _features(xp: Any, th: Any, rev: Any, center: Any, inv_half: Any, deriv: bool) -> Any:
    """``th (B, d)`` -> ``(B, d, 3)`` feature rows ``[1, cos, sin]`` / ``[1, s, 0]`` (or their
    θ-derivatives ``[0, -sin, cos]`` / ``[0, 1 / half, 0]``)."""
    c, s = xp.cos(th), xp.sin(th)
    zero = th * 0.0
    if deriv:
        return xp.stack([zero, rev * -s + (1 - rev) * inv_half, rev * c], -1)
    sp = (th - center) * inv_half
    return xp.stack([zero + 1.0, rev * c + (1 - rev) * sp, rev * s], -1)


def _mix(xp: Any, phi: Any, cores: Any) -> Any:
    """``Σ_j φ_j G_k[j]``: ``phi (B, d, 3)``, ``cores (d, 3, 4, 4)`` -> ``(B, d, 4, 4)`` (one
    batched product over the joints)."""
    b, d = phi.shape[0], phi.shape[1]
    out = phi.swapaxes(0, 1) @ cores.reshape(d, 3, 16)  # (d, B, 16)
    return out.swapaxes(0, 1).reshape(b, d, 4, 4)


def _skew(xp: Any, w: Any) -> Any:
    """``w (..., 3) -> [w]× (..., 3, 3)``."""
    x, y, z = w[..., 0], w[..., 1], w[..., 2]
    o = x * 0.0
    return xp.stack(
        [xp.stack([o, -z, y], -1), xp.stack([z, o, -x], -1), xp.stack([-y, x, o], -1)], -2
    )


def _cross(a: Any, b: Any, xp: Any) -> Any:
    """``a × b`` on the last axis (broadcast)."""
    ax, ay, az = a[..., 0], a[..., 1], a[..., 2]
    bx, by, bz = b[..., 0], b[..., 1], b[..., 2]
    return xp.stack([ay * bz - az * by, az * bx - ax * bz, ax * by - ay * bx], -1)


def lever_terms(
    xp: Any, k: LeverConstants, th: Any, jacobian: bool, moments: bool
) -> tuple[Any, Any, Any, Any]:
    """``th (B, d)`` (float64) -> ``τ (B, d)``, ``∂τ/∂θ (B, d, d)`` (``[b, k, j]``),
    ``v (B, d, 3)`` and ``∂v/∂θ (B, d, d, 3)`` (``[b, k, j, :]``); the derivatives only with
    ``jacobian``, the moments only with ``moments`` (else ``None``)."""
    d = th.shape[1]
    a = _mix(xp, _features(xp, th, k.rev, k.center, k.inv_half, False), k.cores)
    frames = [a[:, 0]]
    for i in range(1, d):
        frames.append(frames[-1] @ a[:, i])
    t = xp.stack(frames, 1)  # (B, d, 4, 4): the frames after each joint's motion
    rot, org = t[..., :3, :3], t[..., :3, 3]
    z = (rot @ k.axes[:, :, None])[..., 0]
    p = t[:, -1, :3] @ k.load  # (B, 3)
    b = p[:, None] - org
    n = _cross(z, b, xp)
    tau = -n[..., 2] * k.rev
    dtau = v = dv = None
    vel = None
    if jacobian:
        vel = xp.where(k.rev[:, None] > 0, n, z)  # (B, d, 3): ∂p/∂θ_j
        lower = n[:, :, None, 0] * z[:, None, :, 1] - n[:, :, None, 1] * z[:, None, :, 0]
        upper = z[:, :, None, 1] * vel[:, None, :, 0] - z[:, :, None, 0] * vel[:, None, :, 1]
        dtau = k.lower_tau * lower + k.upper_tau * upper
    if moments:
        w = k.proj @ rot.swapaxes(-1, -2)  # P⊥_k R_kᵀ
        mom = xp.stack([-b[..., 1], b[..., 0], b[..., 0] * 0.0], -1)  # b × g
        v = (w @ mom[..., None])[..., 0]
        if jacobian:
            assert vel is not None
            bz = b[:, :, None, 2]
            zx, zy = z[:, None, :, 0], z[:, None, :, 1]
            low = xp.stack([bz * zx, bz * zy, -(b[:, :, None, 0] * zx + b[:, :, None, 1] * zy)], -1)
            vx, vy = vel[:, None, :, 0], vel[:, None, :, 1]
            up = xp.stack([-vy, vx, vx * 0.0], -1)
            dw = k.lower_v[..., None] * low + k.upper_v[..., None] * up  # (B, k, j, 3)
            dv = dw @ w.swapaxes(-1, -2)
    return tau, dtau, v, dv


def _rodrigues(xp: Any, w: Any, left_jacobian: bool) -> tuple[Any, Any]:
    """``w (..., 3)`` -> ``exp([w]×) (..., 3, 3)`` and (optionally) ``J_l(w)``; coefficients
    without cancellation near 0 (``sinc`` forms; ``(t - sin t) / t³`` by its series below 0.1)."""
    eye = _to(xp, np.eye(3), w)
    kx = _skew(xp, w)
    kx2 = kx @ kx
    t2 = (w * w).sum(-1)[..., None, None]
    pos = t2 > 0  # (sqrt's derivative at 0 is not finite: keep autograd away from it)
    t = xp.where(pos, xp.sqrt(xp.where(pos, t2, t2 * 0.0 + 1.0)), t2 * 0.0)
    a = xp.sinc(t / np.pi)
    half = xp.sinc(t / (2 * np.pi))
    b = 0.5 * half * half  # (1 - cos t) / t²
    rot = eye + a * kx + b * kx2
    if not left_jacobian:
        return rot, None
    small = t < 0.1
    ts = xp.where(small, t * 0.0 + 1.0, t)
    direct = (ts - xp.sin(ts)) / (ts * ts * ts)
    series = 1 / 6 - t2 / 120 + t2 * t2 / 5040 - t2 * t2 * t2 / 362880
    c = xp.where(small, series, direct)
    return rot, eye + b * kx + c * kx2


@dataclass(frozen=True)
class ChainConstants:
    """A :class:`~.chain.CompliantChain` as arrays (one backend): the calibrated cores
    ``(d, 3, 4, 4)``, ``base (3, 4)``, ``right (4, q)``, ``compliance, tilt (d,)``, the
    output ``index`` into ``M (3, q)`` flattened, and the lever's constants."""

    cores: Any
    base: Any
    right: Any
    compliance: Any
    tilt: Any
    index: Any
    lever: LeverConstants

    @classmethod
    def build(cls, chain: Any) -> ChainConstants:
        """numpy float64 constants of a :class:`~.chain.CompliantChain`."""
        g = chain.lever.geometry
        scale = chain.prismatic_scale if chain.prismatic_scale.numel() else None
        cal = g.cores(chain.origins.detach().cpu(), None if scale is None else scale.cpu())
        d = g.n_joints
        cores = np.zeros((d, 3, 4, 4))
        for k, c in enumerate(cal):
            cores[k, : c.shape[0]] = c.detach().numpy()
        tool = chain.tool.detach().cpu().numpy()
        end = g.end.detach().cpu().numpy()
        if chain.form == "points":
            right = end @ np.concatenate([tool.T, np.ones((1, tool.shape[0]))], 0)
            q = tool.shape[0]
            index = np.array([a * q + i for i in range(q) for a in range(3)])
        else:
            right, index = end @ tool, np.array(_POSE_INDEX)
        return cls(
            cores=cores,
            base=chain.base.detach().cpu().numpy()[:3],
            right=right,
            compliance=chain.compliance.detach().cpu().numpy(),
            tilt=chain.tilt.detach().cpu().numpy(),
            index=index,
            lever=LeverConstants.build(chain.lever),
        )

    def on(self, xp: Any, like: Any) -> ChainConstants:
        """The same constants on ``xp``'s side (torch: ``like``'s dtype and device; the output
        index stays an integer array)."""
        if xp is np:
            return self
        fields = {k: _to(xp, v, like) for k, v in self.__dict__.items() if k not in ("index", "lever")}
        index = torch.as_tensor(self.index, device=like.device)
        return replace(self, **fields, index=index, lever=self.lever.on(xp, like))


def chain_terms(xp: Any, k: ChainConstants, th: Any, jacobian: bool) -> tuple[Any, Any]:
    """``th (B, d)`` (float64) -> ``f (B, out)`` and ``J (B, out, d)`` (or ``None``) of the
    compliant chain (module docstring)."""
    bsz, d = th.shape
    lv = k.lever
    tau, dtau, v, dv = lever_terms(xp, lv, th, jacobian, True)
    corr = th + tau * k.compliance
    a = _mix(xp, _features(xp, corr, lv.rev, lv.center, lv.inv_half, False), k.cores)
    rt, jl = _rodrigues(xp, v * k.tilt[:, None], jacobian)  # B_k's rotation (B, d, 3, 3)
    ab = xp.concatenate([a[..., :3] @ rt, a[..., 3:]], -1)  # A_k B_k
    sfx = [k.right + 0.0 * th[:, 0, None, None]]  # S_d, then S_k (B, 4, q)
    for i in range(d - 1, -1, -1):
        sfx.append(ab[:, i] @ sfx[-1])
    sfx.reverse()
    m = k.base @ sfx[0]  # (B, 3, q)
    f = m.reshape(bsz, -1)[:, k.index]
    if not jacobian:
        return f, None
    assert dtau is not None and dv is not None and jl is not None
    pfx = [k.base + 0.0 * th[:, 0, None, None]]  # P_k (B, 3, 4)
    for i in range(d - 1):
        pfx.append(pfx[-1] @ ab[:, i])
    p_k, s_k1 = xp.stack(pfx, 1), xp.stack(sfx[1:], 1)  # (B, d, 3, 4), (B, d, 4, q)
    da = _mix(xp, _features(xp, corr, lv.rev, lv.center, lv.inv_half, True), k.cores)
    dab = xp.concatenate([da[..., :3] @ rt, da[..., 3:]], -1)
    u = (p_k @ dab @ s_k1).reshape(bsz, d, -1).swapaxes(1, 2)  # (B, 3 q, d): ∂M/∂θ'_k
    jac = u @ (_to(xp, np.eye(d), th) + k.compliance[:, None] * dtau)  # · ∂θ'/∂θ
    # the tilts: P_k A_k [δ]× B_k S_{k+1} = [ω]× (M - o_k h) with ω = R_k δ (R_k, o_k: the
    # rotation and origin of P_k A_k; h the bottom row of S, 1 per point, 0 per rotation column)
    pa = p_k @ a
    g = m[:, None] - pa[..., 3, None] * k.right[3]  # (B, d, 3, q)
    omega = (dv * k.tilt[:, None, None]) @ (pa[..., :3] @ jl).swapaxes(-1, -2)  # (B, k, i, 3)
    gx, gy, gz = g[:, :, 0], g[:, :, 1], g[:, :, 2]
    o = gx * 0.0
    x = xp.stack(  # e_m × g: (B, d, m, 3, q)
        [xp.stack([o, -gz, gy], 2), xp.stack([gz, o, -gx], 2), xp.stack([-gy, gx, o], 2)], 2
    )
    jac = jac + x.reshape(bsz, 3 * d, -1).swapaxes(1, 2) @ omega.swapaxes(2, 3).reshape(
        bsz, 3 * d, d
    )
    return f, jac[:, k.index]


class ChainNumpyKinematics:
    """A :class:`~.chain.CompliantChain` in numpy (``kbmap_torch.ik.NumpyKinematics``):
    :func:`chain_terms` on float64 arrays, outputs in the module's ``dtype``."""

    def __init__(self, constants: ChainConstants, dtype: np.dtype, n_joints: int) -> None:
        self.constants = constants
        self.dtype = np.dtype(dtype)
        self.n_joints = n_joints
        self.out_features = int(constants.index.shape[0])

    def valid(self, q: np.ndarray) -> bool:
        """Finite inputs (the chain product has no range)."""
        return bool(np.isfinite(q).all())

    def evaluate(self, q: np.ndarray, jacobian: bool) -> tuple[np.ndarray, np.ndarray | None]:
        """``q (B, d)`` -> ``f (B, out)`` and ``J (B, out, d)`` (or ``None``)."""
        f, jac = chain_terms(np, self.constants, q.astype(np.float64), jacobian)
        dt = self.dtype
        return f.astype(dt, copy=False), None if jac is None else jac.astype(dt, copy=False)

    def evaluate_one(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``q (d,)`` -> ``f (out,)`` and ``J^T (d, out)``."""
        f, jac = self.evaluate(q[None], True)
        assert jac is not None
        return f[0], jac[0].T


class CompliantNumpyKinematics:
    """A :class:`~.compliance.CompliantModel` in numpy (``kbmap_torch.ik.NumpyKinematics``):
    the lever's ``τ`` and ``∂τ/∂θ`` (:func:`lever_terms`, float64), the wrapped model's own
    numpy kinematics at ``θ' = θ + c ⊙ τ``, ``J = J_f(θ') (I + diag(c) ∂τ/∂θ)``."""

    def __init__(self, lever: LeverConstants, compliance: np.ndarray, inner: Any) -> None:
        self.lever = lever
        self.compliance = compliance
        self.inner = inner
        self.key: tuple[int, int] = (0, 0)  # the compliance buffer's (storage, version)
        self.dtype = np.dtype(inner.dtype)
        self.n_joints = int(inner.n_joints)
        self.out_features = int(inner.out_features)
        self._eye = np.eye(self.n_joints)

    def valid(self, q: np.ndarray) -> bool:
        """Finite inputs the wrapped model accepts."""
        return bool(np.isfinite(q).all()) and bool(self.inner.valid(q))

    def evaluate(self, q: np.ndarray, jacobian: bool) -> tuple[np.ndarray, np.ndarray | None]:
        """``q (B, d)`` -> ``f (B, out)`` and ``J (B, out, d)`` (or ``None``)."""
        th = q.astype(np.float64)
        tau, dtau, _, _ = lever_terms(np, self.lever, th, jacobian, False)
        corr = (th + tau * self.compliance).astype(self.dtype)
        f, jf = self.inner.evaluate(corr, jacobian)
        if jf is None:
            return f, None
        assert dtau is not None
        dcorr = (self._eye + self.compliance[:, None] * dtau).astype(self.dtype)
        return f, jf @ dcorr

    def evaluate_one(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``q (d,)`` -> ``f (out,)`` and ``J^T (d, out)``."""
        f, jac = self.evaluate(q[None], True)
        assert jac is not None
        return f[0], jac[0].T
