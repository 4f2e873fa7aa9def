r"""Closed-form value and joint Jacobian of the gravity lever and of the compliant chain.

One implementation, written once on an array namespace ``xp`` (``numpy`` or ``torch``: only
``@``, broadcasting, ``swapaxes``, ``stack``, ``concatenate``, ``where``, ``cos``, ``sin``,
``sqrt`` are used): in torch it is :class:`~.compliance.GravityLever`'s,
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
[J_l(w) dw]× exp([w]×)``); the tilt term is ``[ω_ki]× (M - o_k h)`` with ``ω = R_k δ``
(``R_k``, ``o_k`` of ``P_k A'_k``, ``h`` the bottom row of ``X``), and the moment derivatives
are contracted with it before they are formed (:func:`_lever_chain`: ``d x d`` scalar blocks
only). Everything is a product of small per-joint matrices, ``O(d)`` array calls whatever the
batch; in numpy the 2-D products stay below OpenBLAS's threading threshold up to
``kbmap_torch.tensor_train.SMALL_BATCH`` rows (the larger ones are stacked products). Tested in float64 against the torch
references (autograd through the pre-existing formulas) and central differences, far outside
the measured region too (``tests/test_fast_kinematics.py``).
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Any

import numpy as np
import torch

from ..so3 import exp_array, skew_array

__all__ = [
    "ChainConstants",
    "ChainNumpyKinematics",
    "CompliantNumpyKinematics",
    "LeverConstants",
    "chain_terms",
    "lever_terms",
]

_POSE_INDEX = (3, 7, 11, 0, 1, 2, 4, 5, 6, 8, 9, 10)  # M (3, 4) row-major -> pose features
_EPS = np.zeros((3, 3, 3))  # the Levi-Civita symbol ε_pxy
for _p, _x, _y in ((0, 1, 2), (1, 2, 0), (2, 0, 1)):
    _EPS[_p, _x, _y], _EPS[_p, _y, _x] = 1.0, -1.0
_CROSS = _EPS.transpose(1, 2, 0).reshape(9, 3)  # (a ⊗ b) flattened · _CROSS = a × b
_CROSS_LEFT = _EPS.transpose(2, 0, 1).reshape(3, 9)  # g · _CROSS_LEFT = (-[g]×) as (p, m)
_GX = np.array([[0.0, 1.0, 0.0], [-1.0, 0.0, 0.0], [0.0, 0.0, 0.0]])  # x · _GX = x × (-e_z)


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
    all_revolute: bool = False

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
            all_revolute=bool(rev.all()),
        )

    def on(self, xp: Any, like: Any) -> LeverConstants:
        """The same constants on ``xp``'s side (torch: ``like``'s dtype and device)."""
        if xp is np:
            return self
        arrays = {k: v for k, v in self.__dict__.items() if isinstance(v, np.ndarray)}
        return replace(self, **{k: _to(xp, v, like) for k, v in arrays.items()})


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


def _features(xp: Any, th: Any, k: LeverConstants, deriv: bool) -> tuple[Any, Any]:
    """``th (B, d)`` -> the feature rows ``(B, d, 3)`` ``[1, cos, sin]`` / ``[1, s, 0]`` and (with
    ``deriv``, else ``None``) their θ-derivatives ``[0, -sin, cos]`` / ``[0, 1 / half, 0]``."""
    c, s = xp.cos(th), xp.sin(th)
    zero = th * 0.0
    if k.all_revolute:
        phi = _stack(xp, [zero + 1.0, c, s], -1)
        return phi, _stack(xp, [zero, -s, c], -1) if deriv else None
    rev = k.rev
    sp = (th - k.center) * k.inv_half
    phi = _stack(xp, [zero + 1.0, rev * c + (1 - rev) * sp, rev * s], -1)
    if not deriv:
        return phi, None
    return phi, _stack(xp, [zero, rev * -s + (1 - rev) * k.inv_half, rev * c], -1)


def _stack(xp: Any, arrays: list[Any], axis: int) -> Any:
    """``xp.stack`` of same-shape arrays; in numpy by assignment into one new array (a
    tenth of ``np.stack``'s fixed cost, which dominates at the sizes here)."""
    if xp is not np:
        return xp.stack(arrays, axis)
    first = arrays[0]
    ax = axis % (first.ndim + 1)
    out = np.empty((len(arrays), *first.shape), dtype=first.dtype)
    for i, a in enumerate(arrays):
        out[i] = a
    return out.transpose((*range(1, ax + 1), 0, *range(ax + 1, first.ndim + 1)))


def _mix(xp: Any, phi: Any, cores: Any) -> Any:
    """``Σ_j φ_j G_k[j]``: ``phi (B, d, 3)``, ``cores (d, 3, 4, 4)`` -> ``(B, d, 4, 4)`` (one
    batched product over the joints)."""
    b, d = phi.shape[0], phi.shape[1]
    out = phi.swapaxes(0, 1) @ cores.reshape(d, 3, 16)  # (d, B, 16)
    return out.swapaxes(0, 1).reshape(b, d, 4, 4)


def _lever_blocks(xp: Any, k: LeverConstants, th: Any, jacobian: bool) -> dict[str, Any]:
    """The nominal chain's per-joint blocks at ``th (B, d)``: ``z`` (world axes), ``b``
    (``p - o_k``), ``n`` (``z × b``), ``tau``, and with ``jacobian`` ``vel`` (``∂p/∂θ_j``),
    ``rot`` (the frames' rotations), all ``(B, d, ...)``. Cross products are products with
    constant matrices (``x × g = x · _GX``, ``a × b = (a ⊗ b) · _CROSS``)."""
    d = th.shape[1]
    a = _mix(xp, _features(xp, th, k, False)[0], k.cores)
    frames = [a[:, 0]]
    for i in range(1, d):
        frames.append(frames[-1] @ a[:, i])
    t = _stack(xp, frames, 1)  # (B, d, 4, 4): the frames after each joint's motion
    rot = t[..., :3, :3]
    z = (rot @ k.axes[:, :, None])[..., 0]
    b = (t[:, -1, :3] @ k.load)[:, None] - t[..., :3, 3]  # p - o_k
    n = ((z[..., :, None] * b[..., None, :]).reshape(-1, 9) @ _to(xp, _CROSS, th)).reshape(b.shape)
    out = {"z": z, "b": b, "n": n, "tau": -n[..., 2] * k.rev, "rot": rot}
    if jacobian:
        out["vel"] = xp.where(k.rev[:, None] > 0, n, z)  # (B, d, 3): ∂p/∂θ_j
    return out


def lever_terms(
    xp: Any, k: LeverConstants, th: Any, jacobian: bool, moments: bool
) -> tuple[Any, Any, Any, Any]:
    """``th (B, d)`` (float64) -> ``τ (B, d)``, ``∂τ/∂θ (B, d, d)`` (``[b, k, j]``),
    ``v (B, d, 3)`` and ``∂v/∂θ (B, d, d, 3)`` (``[b, k, j, :]``); the derivatives only with
    ``jacobian``, the moments only with ``moments`` (else ``None``)."""
    blk = _lever_blocks(xp, k, th, jacobian)
    z, b, n = blk["z"], blk["b"], blk["n"]
    gx = _to(xp, _GX, th)
    dtau = v = dv = None
    if jacobian:
        vel = blk["vel"]
        lower = -(n @ (z @ gx).swapaxes(-1, -2))  # g · (z_j × n_k)
        upper = z @ (vel @ gx).swapaxes(-1, -2)  # g · (z_k × V_j)
        dtau = k.lower_tau * lower + k.upper_tau * upper
    if moments:
        w = k.proj @ blk["rot"].swapaxes(-1, -2)  # P⊥_k R_kᵀ
        v = (w @ (b @ gx)[..., None])[..., 0]  # P⊥_k R_kᵀ (b_k × g)
        if jacobian:
            outer = b[:, :, None, :, None] * (z @ gx)[:, None, :, None, :]  # b_k ⊗ (z_j × g)
            low = -(outer.reshape(*outer.shape[:-2], 9) @ _to(xp, _CROSS, th))
            dw = k.lower_v[..., None] * low + k.upper_v[..., None] * (blk["vel"] @ gx)[:, None]
            dv = dw @ w.swapaxes(-1, -2)
    return blk["tau"], dtau, v, dv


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
        fields = {
            k: _to(xp, v, like) for k, v in self.__dict__.items() if k not in ("index", "lever")
        }
        index = torch.as_tensor(self.index, device=like.device)
        return replace(self, **fields, index=index, lever=self.lever.on(xp, like))


def chain_terms(xp: Any, k: ChainConstants, th: Any, jacobian: bool) -> tuple[Any, Any]:
    """``th (B, d)`` (float64) -> ``f (B, out)`` and ``J (B, out, d)`` (or ``None``) of the
    compliant chain (module docstring)."""
    bsz, d = th.shape
    lv = k.lever
    blk = _lever_blocks(xp, lv, th, jacobian)
    w = lv.proj @ blk["rot"].swapaxes(-1, -2)  # P⊥_k R_kᵀ (nominal)
    gx = _to(xp, _GX, th)
    v = (w @ (blk["b"] @ gx)[..., None])[..., 0]  # the bearing moments
    corr = th + blk["tau"] * k.compliance
    phi, dphi = _features(xp, corr, lv, jacobian)
    a = _mix(xp, phi, k.cores)
    rt, jl = exp_array(v * k.tilt[:, None], jacobian)  # B_k's rotation (B, d, 3, 3)
    ab = xp.concatenate([a[..., :3] @ rt, a[..., 3:]], -1)  # A_k B_k
    sfx = [k.right + 0.0 * th[:, 0, None, None]]  # S_d, then S_k (B, 4, q)
    for i in range(d - 1, -1, -1):
        sfx.append(ab[:, i] @ sfx[-1])
    sfx.reverse()
    m = k.base @ sfx[0]  # (B, 3, q)
    f = m.reshape(bsz, -1)[:, k.index]
    if not jacobian:
        return f, None
    assert jl is not None
    pfx = [k.base + 0.0 * th[:, 0, None, None]]  # P_k (B, 3, 4)
    for i in range(d - 1):
        pfx.append(pfx[-1] @ ab[:, i])
    p_k, s_k1 = _stack(xp, pfx, 1), _stack(xp, sfx[1:], 1)  # (B, d, 3, 4), (B, d, 4, q)
    da = _mix(xp, dphi, k.cores)
    dab = xp.concatenate([da[..., :3] @ rt, da[..., 3:]], -1)
    u = (p_k @ dab @ s_k1).reshape(bsz, d, -1)  # (B, d, 3 q): ∂M/∂θ'_k
    pa = p_k @ a  # (B, d, 3, 4): P_k A_k (rotation R_k, origin o_k)
    g = m[:, None] - pa[..., 3, None] * k.right[3]  # (B, d, 3, q): M - o_k h
    # ω × g_c = X_k ω (X_k (3 q, 3)); the tilt's ω_ki = R_k J_l,k e_k W_k dw_ki
    x = (g.swapaxes(-1, -2) @ _to(xp, _CROSS_LEFT, th)).reshape(bsz, d, -1, 3, 3)
    x = x.swapaxes(2, 3).reshape(bsz, d, -1, 3)
    zt = x @ (pa[..., :3] @ jl @ w) * k.tilt[:, None, None]  # (B, d, 3 q, 3)
    jac = _lever_chain(xp, lv, blk, u, k.compliance, zt)
    return f, jac[:, k.index]


def _lever_chain(xp: Any, lv: LeverConstants, blk: dict[str, Any], u: Any, c: Any, zt: Any) -> Any:
    """``(B, 3 q, d)``: ``∂M/∂θ`` from ``∂M/∂θ'_k`` (``u (B, d, 3 q)``) and the tilt blocks
    ``zt`` (``Z_k (B, d, 3 q, 3)``: ``∂M/∂w_k``, ``w_k`` the world-frame moment of joint
    ``k``), as two batched products over the joints:

        ∂M/∂θ_i = u_i + Σ_k c_k u_k ∂τ_k/∂θ_i
                  - [i rev] Σ_{k≥i} Z_k [b_k]× (z_i × g) + Σ_{k<i} Z_k (V_i × g)

    (the moment derivatives of the module docstring, contracted with ``Z_k`` before they are
    formed: only ``d x d`` scalar blocks, no ``(d, d, 3)`` ones)."""
    gx = _to(xp, _GX, u)
    z, n, b, vel = blk["z"], blk["n"], blk["b"], blk["vel"]
    bsz, d = z.shape[0], z.shape[1]
    zg, vg = z @ gx, vel @ gx  # (B, d, 3): z_i × g, V_i × g
    dtau = lv.lower_tau * -(n @ zg.swapaxes(-1, -2)) + lv.upper_tau * (z @ vg.swapaxes(-1, -2))
    ut = u.swapaxes(1, 2)  # (B, 3 q, d)
    jac = ut + ut @ (c[:, None] * dtau)
    a = -(zt @ skew_array(b))  # -Z_k [b_k]×, (B, d, 3 q, 3)
    # [k, m] x [i] weights: lower_v[k, i] (z_i × g)_m and upper_v[k, i] (V_i × g)_m
    h_low = lv.lower_v[None, :, None, :] * zg.swapaxes(1, 2)[:, None]  # (B, d_k, 3, d_i)
    h_up = lv.upper_v[None, :, None, :] * vg.swapaxes(1, 2)[:, None]
    lhs = xp.concatenate([a, zt], -1).swapaxes(2, 3).reshape(bsz, 6 * d, -1)  # (B, 6 d, 3 q)
    rhs = xp.concatenate([h_low, h_up], 2).reshape(bsz, 6 * d, d)
    return jac + lhs.swapaxes(1, 2) @ rhs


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
