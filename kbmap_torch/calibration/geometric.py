r"""Geometric calibration: a small twist on every joint origin, frames, prismatic scale, compliance.

The nominal chain (:class:`~kbmap_torch.tensor_train.ChainGeometry`) is
``T(θ) = O_1 J_1(θ_1) ⋯ O_d J_d(θ_d) T_end``. The calibrated chain, seen in the measurement
frame, is

    M(θ) = [Y]_{3×4} · O_1 Δ_1 J_1(θ'_1) ⋯ O_d Δ_d J_d(θ'_d) · T_end · X,     Δ_k = [[exp ω_k, v_k], [0, 1]]

with ``Y`` the base transform (measurement <- robot base; identity for ``frame="base"``),
``X`` the tool: ``[p_1 … p_n; 1 … 1]`` (``(4, n)``, the measured points in the end frame) or a
rigid ``(4, 4)`` (a measured pose), ``θ' = θ + c ⊙ τ(θ)`` the compliance deflection
(:mod:`~kbmap_torch.calibration.compliance`) and prismatic joints moving by ``(1 + s_k) u``.
Parameter sets (``twists``):

* ``"none"``: registration only (``Y``, ``X``);
* ``"offsets"``: ``Δ_k`` a rotation about joint ``k``'s own axis (a translation along it for a
  prismatic joint): the joint offsets, one number per joint;
* ``"full"``: all six twist components per joint (joint offsets included) and the prismatic
  scales ``s``.

Fit (:func:`fit_chain`): ``min Σ_j w_j e_j / Σ_j w_j + λ (||ξ||² + ||s||² + ||c||²)`` with the
per-sample squared error ``e_j`` = mean over the points of ``||Δp||²``, or for poses
``||Δp||² + (ℓ² / 2) ||ΔR||²_F`` (``||ΔR||_F ≈ √2 · angle``: a rotation error ``φ`` counts like a
position error ``ℓ φ``, ``ℓ`` the arm's reach, see :mod:`~kbmap_torch.calibration.pipeline`).
The frames are not penalised. Levenberg-Marquardt with the forward-mode autograd Jacobian
(``≤ 6 d + d + d_p + 12`` parameters): per iteration one batched chain evaluation per
parameter, O(m · P · d) work, and a ``P × P`` solve. Everything in float64 on the CPU.

The result (:class:`~kbmap_torch.calibration.chain.ChainFit`) converts exactly to a
:class:`~kbmap_torch.TensorTrainKBMap` (:func:`~kbmap_torch.calibration.chain.chain_model`):
the cores of a rigid chain, so the model extrapolates like one.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import torch
from torch import Tensor

from .. import so3
from ..tensor_train import ChainGeometry
from .chain import ChainFit, Identification, _tilt_matrices
from .compliance import GravityLever, _features
from .frames import make_rigid

__all__ = ["TWISTS", "fit_chain"]

F64 = torch.float64
TWISTS = ("none", "offsets", "full")
"""Joint-origin error models: none, joint offsets only, or a full 6-parameter twist per joint."""


def _twist(xi: Tensor) -> Tensor:
    """``(6,) [ω, v] -> (4, 4) [[exp ω, v], [0, 1]]``."""
    return make_rigid(so3.exp(xi[:3]), xi[3:])


class _Problem:
    """Residual of :func:`fit_chain` as a function of the parameter vector."""

    def __init__(
        self,
        geometry: ChainGeometry,
        theta: Tensor,
        target: Tensor,
        form: str,
        *,
        base0: Tensor,
        tool0: Tensor,
        fit_base: bool,
        twists: str,
        lever: GravityLever | None,
        ridge: float,
        weights: Tensor | None,
        rot_length: float,
        tilt: bool = False,
    ) -> None:
        if tilt and lever is None:
            raise ValueError("tilt=True needs a lever (the gravity load of the bearing tilt)")
        self.g = geometry
        self.th = theta
        self.y = target
        self.form = form
        self.base0 = base0
        self.tool0 = tool0
        self.twists = twists
        d = geometry.n_joints
        self.pri = [k for k, t in enumerate(geometry.joint_types) if t == "prismatic"]
        n_tw = {"none": 0, "offsets": d, "full": 6 * d}[twists]
        n_s = len(self.pri) if twists == "full" else 0
        n_c = d if lever is not None else 0
        n_b = 6 if fit_base else 0
        n_t = 6 if form == "pose" else 3 * tool0.shape[0]
        n_e = d if tilt else 0
        # tilt last: the frames keep their slots; penalised are [0, offs[3]) and the tilt
        self.sizes = [n_tw, n_s, n_c, n_b, n_t, n_e]
        self.offs = [0]
        for z in self.sizes:
            self.offs.append(self.offs[-1] + z)
        self.n_pen = self.offs[3]
        self.pen_idx = torch.cat(
            [torch.arange(self.offs[3]), torch.arange(self.offs[5], self.offs[6])]
        )
        self.tau = None if lever is None else lever(theta)
        self.moments = None if not tilt or lever is None else lever.tilt_moments(theta)
        m = theta.shape[0]
        w = torch.ones(m, dtype=F64) if weights is None else weights.to(F64)
        n_rows = target.shape[1] if form == "points" else 1
        self.sw = (w / w.sum() / n_rows).sqrt()
        self.sqrt_lam = math.sqrt(ridge)
        self.rot_w = rot_length / math.sqrt(2.0)
        # Offsets: the twist of joint k is δ_k times this unit twist (rotation about / move
        # along the joint's own axis).
        unit = torch.zeros(d, 6, dtype=F64)
        for k, kind in enumerate(geometry.joint_types):
            col = slice(3, 6) if kind == "prismatic" else slice(0, 3)
            unit[k, col] = geometry.axes[k].to(F64)
        self.unit = unit
        self.phis0 = None if lever is not None else _features(geometry, theta)

    @property
    def n(self) -> int:
        return self.offs[-1]

    def unpack(self, x: Tensor) -> tuple[Tensor, Tensor, Tensor, Tensor | None, Tensor, Tensor]:
        o = self.offs
        d = self.g.n_joints
        if self.twists == "full":
            tw = x[o[0] : o[1]].reshape(d, 6)
        elif self.twists == "offsets":
            tw = x[o[0] : o[1]][:, None] * self.unit
        else:
            tw = torch.zeros(d, 6, dtype=F64)
        origins = torch.stack([self.g.origins[k] @ _twist(tw[k]) for k in range(d)])
        sc = x[o[1] : o[2]] if self.sizes[1] else torch.zeros(len(self.pri), dtype=F64)
        comp = x[o[2] : o[3]] if self.sizes[2] else None
        if self.sizes[3]:
            b = x[o[3] : o[4]]
            base = make_rigid(so3.exp(b[:3]) @ self.base0[:3, :3], self.base0[:3, 3] + b[3:])
        else:
            base = self.base0
        t = x[o[4] : o[5]]
        tool = self.tool0 @ _twist(t) if self.form == "pose" else self.tool0 + t.reshape(-1, 3)
        return origins, sc, tw, comp, base, tool

    def tilt_of(self, x: Tensor) -> Tensor | None:
        """``x`` -> the tilt compliances ``e (d,)`` or ``None``."""
        return x[self.offs[5] : self.offs[6]] if self.sizes[5] else None

    def _tilt_vectors(self, x: Tensor) -> Tensor | None:
        e = self.tilt_of(x)
        if e is None or self.moments is None:
            return None
        return self.moments * e[:, None]

    def _right(self, tool: Tensor) -> Tensor:
        """The right boundary ``T_end X`` ``(4, q)``: the points (homogeneous) or the tool."""
        if self.form == "points":
            return self.g.end @ torch.cat([tool.T, torch.ones(1, tool.shape[0], dtype=F64)], 0)
        return self.g.end @ tool

    def structure(self, x: Tensor) -> tuple[Tensor, list[Tensor], Tensor, Tensor]:
        """``x`` -> base rows ``(3, 4)``, cores ``[(n_k, 4, 4)]``, right ``(4, q)``, ``c (d,)``."""
        origins, sc, _, comp, base, tool = self.unpack(x)
        cores = self.g.cores(origins, sc if self.pri else None)
        right = self._right(tool)
        c = comp if comp is not None else torch.zeros(self.g.n_joints, dtype=F64)
        return base[:3], cores, right, c

    def predict(self, x: Tensor) -> Tensor:
        base, cores, right, c = self.structure(x)
        th = self.th if self.tau is None else self.th + self.tau * c
        tilts = _tilt_matrices(self._tilt_vectors(x))
        w = right.expand(th.shape[0], *right.shape)
        for k, phi in reversed(list(enumerate(_features(self.g, th)))):
            if tilts is not None:
                w = tilts[:, k] @ w
            w = torch.einsum("bj,jac->bac", phi, cores[k]) @ w
        out = base @ w
        return out.transpose(1, 2) if self.form == "points" else out

    def _target_blocks(self) -> tuple[Tensor, Tensor]:
        """Targets as ``(m, 3, q)`` blocks and the column weights ``(q,)``."""
        if self.form == "points":
            y = self.y.transpose(1, 2)
            colw = torch.ones(y.shape[2], dtype=F64)
        else:
            y = self.y[:, :3, :]
            colw = torch.tensor([self.rot_w] * 3 + [1.0], dtype=F64)
        return y, colw

    def _setup_fast(self) -> None:
        """Constants of the analytic Jacobian: joint cores with identity origins, their
        derivative in the prismatic scale, padded to 3 features."""
        g = self.g
        d = g.n_joints
        eye = torch.eye(4, dtype=F64).expand(d, 4, 4)
        jc = g.cores(eye.clone(), None)
        self.jc = torch.zeros(d, 3, 4, 4, dtype=F64)
        self.djc = torch.zeros(d, 3, 4, 4, dtype=F64)  # ∂jc / ∂s (prismatic joints)
        for k in range(d):
            self.jc[k, : jc[k].shape[0]] = jc[k]
            if g.joint_types[k] == "prismatic":
                self.djc[k, 0] = jc[k][0] - torch.eye(4, dtype=F64)
                self.djc[k, 1] = jc[k][1]
        self.pri_index = {k: j for j, k in enumerate(self.pri)}
        self._dexp = torch.func.vmap(torch.func.jacfwd(so3.exp))

    def _phis(self, th: Tensor, derivative: bool) -> Tensor:
        """Padded features ``(m, d, 3)`` (or their θ-derivatives)."""
        rows = _feature_derivatives(self.g, th) if derivative else _features(self.g, th)
        out = torch.zeros(th.shape[0], self.g.n_joints, 3, dtype=F64)
        for k, r in enumerate(rows):
            out[:, k, : r.shape[1]] = r
        return out

    def residual_and_jacobian(
        self, x: Tensor, jacobian: bool = True
    ) -> tuple[Tensor, Tensor | None]:
        """Residual ``(R,)`` and its analytic Jacobian ``(R, P)`` (prefix / suffix products).

        ``M = Y · Π_k (O_k Δ_k J_k(θ'_k)) · right``: the derivative in a parameter of joint
        ``k`` is ``prefix_{k-1} · ∂(O_k Δ_k J_k) · suffix_{k+1}``, each parameter touching
        one factor, so the whole Jacobian costs O(m · d · 7) small products
        (:meth:`residual_jacobian_reference` is the autograd reference).
        """
        if not hasattr(self, "jc"):
            self._setup_fast()
        g = self.g
        d = g.n_joints
        o = self.offs
        m = self.th.shape[0]
        _, sc, tw, comp, base, tool = self.unpack(x)
        rot = so3.exp(tw[:, :3])
        delta = make_rigid(rot, tw[:, 3:])
        od = g.origins @ delta  # (d, 4, 4)
        jc = self.jc.clone()
        for k, j in self.pri_index.items():
            if self.sizes[1]:
                jc[k] = self.jc[k] + sc[j] * self.djc[k]
        th = self.th if comp is None else self.th + self.tau * comp  # type: ignore[operator]
        phis = self._phis(th, False)
        jth = torch.einsum("mkj,kjab->mkab", phis, jc)  # J_k(θ'_k)
        tv = self._tilt_vectors(x)
        tilts = _tilt_matrices(tv)  # (m, d, 4, 4): the bearing tilt after joint k's motion
        jtt = jth if tilts is None else jth @ tilts
        cs = od[None] @ jtt  # (m, d, 4, 4)
        right = self._right(tool)
        q = right.shape[1]
        suffix: list[Tensor] = [right.expand(m, 4, q)] * (d + 1)
        for k in range(d - 1, -1, -1):
            suffix[k] = cs[:, k] @ suffix[k + 1]
        out = base[:3] @ suffix[0]  # (m, 3, q)
        y, colw = self._target_blocks()
        scale = self.sw[:, None, None] * colw
        body = ((out - y) * scale).reshape(-1)
        r = torch.cat([body, self.sqrt_lam * x[self.pen_idx]])
        if not jacobian:
            return r, None
        jac = torch.zeros(m, self.n, 3, q, dtype=F64)  # parameter-major: contiguous blocks
        dphis = self._phis(th, True) if comp is not None else None
        prefix = base[:3].expand(m, 3, 4)
        dexp = self._dexp(tw[:, :3])  # (d, 3, 3, 3): ∂exp(ω)/∂ω_i
        for k in range(d):
            pre_o = prefix @ g.origins[k]  # (m, 3, 4)
            s_t = suffix[k + 1] if tilts is None else tilts[:, k] @ suffix[k + 1]
            post = jth[:, k] @ s_t  # (m, 4, q)
            if self.sizes[0]:
                dd = torch.zeros(4, 4, 6, dtype=F64)
                dd[:3, :3, :3] = dexp[k]
                dd[0, 3, 3] = dd[1, 3, 4] = dd[2, 3, 5] = 1.0
                if self.twists == "offsets":
                    cols = slice(o[0] + k, o[0] + k + 1)
                    dd = (dd @ self.unit[k])[:, :, None]
                else:
                    cols = slice(o[0] + 6 * k, o[0] + 6 * k + 6)
                t1 = torch.einsum("mab,bci->miac", pre_o, dd)
                jac[:, cols] += t1 @ post[:, None]
            pre_od = prefix @ od[k]
            if self.sizes[1] and k in self.pri_index:
                dj = torch.einsum("mj,jab->mab", phis[:, k], self.djc[k])
                jac[:, o[1] + self.pri_index[k]] += pre_od @ dj @ s_t
            if dphis is not None:
                dj = torch.einsum("mj,jab->mab", dphis[:, k], jc[k])
                assert self.tau is not None
                jac[:, o[2] + k] += (pre_od @ dj @ s_t) * self.tau[:, k, None, None]
            if tilts is not None and self.moments is not None:
                # d/de exp(e [v]×) = [v]× exp(e [v]×) (v = M⊥_k fixed)
                dt = torch.zeros(m, 4, 4, dtype=F64)
                dt[:, :3, :3] = so3.skew(self.moments[:, k]) @ tilts[:, k, :3, :3]
                jac[:, o[5] + k] += pre_od @ jth[:, k] @ dt @ suffix[k + 1]
            prefix = prefix @ cs[:, k]
        if self.sizes[3]:
            b = x[o[3] : o[4]]
            db = torch.zeros(3, 4, 6, dtype=F64)
            db[:, :3, :3] = torch.einsum(
                "abi,bc->aci", self._dexp(b[None, :3])[0], self.base0[:3, :3]
            )
            db[0, 3, 3] = db[1, 3, 4] = db[2, 3, 5] = 1.0
            jac[:, o[3] : o[4]] = torch.einsum("abi,mbq->miaq", db, suffix[0])
        if self.form == "pose":
            t = x[o[4] : o[5]]
            dd = torch.zeros(4, 4, 6, dtype=F64)
            dd[:3, :3, :3] = self._dexp(t[None, :3])[0]
            dd[0, 3, 3] = dd[1, 3, 4] = dd[2, 3, 5] = 1.0
            dright = torch.einsum("ab,bc,cqi->aqi", g.end, self.tool0, dd)
            jac[:, o[4] : o[5]] = torch.einsum("mab,bqi->miaq", prefix, dright)
        else:
            pe = prefix @ g.end[:, :3]  # (m, 3, 3): ∂ point / ∂ p
            for i in range(q):
                jac[:, o[4] + 3 * i : o[4] + 3 * i + 3, :, i] = pe.transpose(1, 2)
        jb = (jac * scale[:, None]).permute(0, 2, 3, 1).reshape(-1, self.n)
        pen = torch.zeros(self.pen_idx.numel(), self.n, dtype=F64)
        pen[torch.arange(self.pen_idx.numel()), self.pen_idx] = self.sqrt_lam
        return r, torch.cat([jb, pen], dim=0)

    def residual_jacobian_reference(self, x: Tensor) -> Tensor:
        """The Jacobian by forward-mode autograd through :meth:`predict` (slow reference)."""

        def res(z: Tensor) -> Tensor:
            y, colw = self._target_blocks()
            out = self.predict(z)
            out = out.transpose(1, 2) if self.form == "points" else out
            body = ((out - y) * (self.sw[:, None, None] * colw)).reshape(-1)
            return torch.cat([body, self.sqrt_lam * z[self.pen_idx]])

        return torch.func.jacfwd(res)(x)

    def residual(self, x: Tensor) -> Tensor:
        return self.residual_and_jacobian(x, jacobian=False)[0]


def _feature_derivatives(g: ChainGeometry, th: Tensor) -> list[Tensor]:
    """``∂φ_k / ∂θ_k`` rows: ``[0, -sin, cos]`` or ``[0, 1 / half]`` per joint."""
    out: list[Tensor] = []
    j = 0
    zero = torch.zeros_like(th[:, 0])
    for k, kind in enumerate(g.joint_types):
        if kind == "prismatic":
            lo, hi = g.prismatic_limits[j]
            j += 1
            out.append(torch.stack([zero, torch.full_like(zero, 2.0 / (hi - lo))], 1))
        else:
            out.append(torch.stack([zero, -th[:, k].sin(), th[:, k].cos()], 1))
    return out


def _levenberg_marquardt(
    fun: Callable[[Tensor, bool], tuple[Tensor, Tensor | None]],
    x0: Tensor,
    *,
    iterations: int,
    tol: float = 1e-12,
) -> tuple[Tensor, float]:
    """Minimise ``||r(x)||²`` (Nielsen's damping); ``fun(x, jacobian) -> (r, J or None)``."""
    x = x0.clone()
    r, _ = fun(x, False)
    cost = float(r @ r)
    mu, nu = None, 2.0
    small = False
    for _ in range(iterations):
        _, jac = fun(x, True)
        assert jac is not None
        jtj = jac.T @ jac
        g = jac.T @ r
        diag = jtj.diagonal().clamp_min(1e-12)
        if mu is None:
            mu = 1e-3 * float(diag.max())
        improved = False
        for _ in range(20):
            step = torch.linalg.solve(jtj + mu * torch.diag(diag), -g)
            x_new = x + step
            r_new, _ = fun(x_new, False)
            c_new = float(r_new @ r_new)
            pred = float(-(step @ g) - 0.5 * step @ (jtj @ step))
            if math.isfinite(c_new) and c_new < cost:
                rho = (cost - c_new) / max(pred, 1e-300)
                mu *= max(1.0 / 3.0, 1.0 - (2.0 * rho - 1.0) ** 3)
                nu = 2.0
                small = cost - c_new <= tol * max(cost, 1e-300)
                x, r, cost = x_new, r_new, c_new
                improved = True
                break
            mu *= nu
            nu *= 2.0
        if not improved or small or float(step.norm()) <= tol * (1.0 + float(x.norm())):
            break
    return x, cost


_COMPONENTS = ("rot x", "rot y", "rot z", "x", "y", "z")


def _parameter_names(prob: _Problem) -> list[str]:
    """A readable name per entry of the parameter vector (1-based joints, as in a URDF list)."""
    d = prob.g.n_joints
    names: list[str] = []
    if prob.twists == "full":
        names += [f"joint {k + 1} origin {c}" for k in range(d) for c in _COMPONENTS]
    elif prob.twists == "offsets":
        names += [f"joint {k + 1} offset" for k in range(d)]
    names += [f"joint {k + 1} prismatic scale" for k in prob.pri][: prob.sizes[1]]
    names += [f"joint {k + 1} compliance" for k in range(prob.sizes[2])]
    names += [f"base {c}" for c in _COMPONENTS][: prob.sizes[3]]
    if prob.form == "pose":
        names += [f"tool {c}" for c in _COMPONENTS]
    else:
        names += [f"marker {i + 1} {c}" for i in range(prob.tool0.shape[0]) for c in "xyz"]
    names += [f"joint {k + 1} tilt" for k in range(prob.sizes[5])]
    return names


def _combination(v: Tensor, names: list[str], top: int = 3) -> str:
    """``v (P,)`` unit vector -> ``"0.71 joint 6 origin z - 0.70 tool z"`` (largest entries)."""
    idx = v.abs().argsort(descending=True)[:top].tolist()
    sign = 1.0 if float(v[idx[0]]) >= 0 else -1.0
    parts = [f"{sign * float(v[i]):+.2f} {names[i]}" for i in idx if abs(float(v[i])) >= 0.1]
    return " ".join(parts).lstrip("+").replace(" +", " + ").replace(" -", " - ")


def _identify(prob: _Problem, x: Tensor, n_worst: int = 3) -> tuple[Tensor, Identification]:
    r"""The directions of the penalised parameters that the data determine, linearised at the
    prior: ``x`` with its penalised entries set to 0 (nominal), its frames kept.

    There ``r_0`` and ``J`` are whitened by the noise of the linearised full fit,
    ``r_lin = (I - P_J) r_0`` (:func:`_whitening`: unit variance per component group); the
    frame columns are projected out of the penalised ones (``J_p⊥``, SVD ``U S Vᵀ``).
    Direction ``v_i`` is determined when the data's projection on it, ``|u_iᵀ r_0⊥|``, exceeds
    ``κ = sqrt(2 ln P_pen)`` (the universal threshold: a direction that carries noise only
    passes it with probability ``2 (1 - Φ(κ)) → 0``), else it stays at the prior: a truncated
    SVD whose cut follows the noise, not a fixed condition number. It does not depend on λ.

    Returns:
        ``basis (P, r)``: orthonormal columns spanning the frames and the determined
        directions; and the :class:`Identification`.
    """
    n_pen = int(prob.pen_idx.numel())
    x0 = x.clone()
    x0[prob.pen_idx] = 0.0
    r, jac = prob.residual_and_jacobian(x0)
    assert jac is not None
    n_body = r.numel() - n_pen
    r0, j0 = r[:n_body], jac[:n_body]
    q_all = _range(j0)
    w, noise = _whitening(prob, r0 - q_all @ (q_all.T @ r0), n_body, q_all.shape[1])
    j_u, r_u = j0 * w[:, None], r0 * w
    free = torch.ones(prob.n, dtype=torch.bool)
    free[prob.pen_idx] = False
    q_f = _range(j_u[:, free])
    j_p = j_u[:, prob.pen_idx]
    j_p = j_p - q_f @ (q_f.T @ j_p)
    u, sv, vh = torch.linalg.svd(j_p, full_matrices=False)
    z = u.T @ (r_u - q_f @ (q_f.T @ r_u))
    kappa = math.sqrt(2.0 * math.log(max(n_pen, 2)))
    keep = (z.abs() > kappa) & (sv > _rank_cut(sv, j_p.shape))
    names = _parameter_names(prob)
    pen_names = [names[i] for i in prob.pen_idx.tolist()]
    order = sv.argsort().tolist()  # weakest first
    worst = tuple(_combination(vh[i], pen_names) for i in order[:n_worst])
    basis = torch.zeros(prob.n, int(free.sum()) + int(keep.sum()), dtype=F64)
    basis[free.nonzero()[:, 0], torch.arange(int(free.sum()))] = 1.0
    basis[prob.pen_idx, int(free.sum()) :] = vh[keep].T
    ident = Identification(n_pen, int(keep.sum()), noise, kappa, sv, worst)
    return basis, ident


def _rank_cut(sv: Tensor, shape: torch.Size) -> float:
    """The numerical-rank cut ``max(shape) · ε · s_max`` (LAPACK's, numpy's matrix_rank):
    singular values below it are round-off of exact zeros (confounded parameters)."""
    return float(sv.max()) * max(shape) * torch.finfo(F64).eps if sv.numel() else 0.0


def _range(a: Tensor) -> Tensor:
    """An orthonormal basis ``(n, rank)`` of the column space of ``a (n, p)`` (SVD; not QR,
    whose extra columns for a rank-deficient ``a`` are round-off and vary run to run)."""
    if a.shape[1] == 0:
        return a
    u, sv, _ = torch.linalg.svd(a, full_matrices=False)
    return u[:, sv > _rank_cut(sv, a.shape)]


def _whitening(prob: _Problem, body: Tensor, n_body: int, rank: int) -> tuple[Tensor, float]:
    """Per residual component ``1 / σ̂_g`` (``(n_body,)``) and the position ``σ̂`` (m), from
    the residuals ``body`` of a fit of all parameters (``rank`` of them identifiable).

    Groups ``g``: the position components, and for poses the (``ℓ / √2``-weighted) rotation
    components, each with its own noise ``σ̂_g² = Σ_g r² / (N_g (1 - rank / N))`` (the degrees
    of freedom shared in proportion), so that whitened components have unit variance.
    """
    m = prob.th.shape[0]
    n_rows = prob.y.shape[1] if prob.form == "points" else 1
    r_u = body * math.sqrt(m * n_rows)  # the per-sample weights' normalisation undone
    q = n_body // (3 * m)
    col = torch.arange(n_body) % q
    position = col == 3 if prob.form == "pose" else torch.ones(n_body, dtype=torch.bool)
    share = max(1.0 - rank / n_body, 1.0 / n_body)
    w = torch.empty(n_body, dtype=F64)
    noise = 0.0
    for g in (position, ~position):
        if not bool(g.any()):
            continue
        sigma = max(float(r_u[g].pow(2).sum() / (int(g.sum()) * share)) ** 0.5, 1e-300)
        w[g] = math.sqrt(m * n_rows) / sigma
        noise = sigma if g is position else noise
    return w, noise


def _fit_in_subspace(prob: _Problem, x: Tensor, basis: Tensor, iterations: int) -> Tensor:
    """Levenberg-Marquardt over ``x = basis · y`` (the other directions held at 0)."""

    def fun(y: Tensor, jacobian: bool) -> tuple[Tensor, Tensor | None]:
        r, jac = prob.residual_and_jacobian(basis @ y, jacobian)
        return r, None if jac is None else jac @ basis

    y, _ = _levenberg_marquardt(fun, basis.T @ x, iterations=iterations)
    return basis @ y


def fit_chain(
    geometry: ChainGeometry,
    theta: Tensor,
    target: Tensor,
    form: str,
    *,
    base0: Tensor,
    tool0: Tensor,
    fit_base: bool = True,
    twists: str = "full",
    lever: GravityLever | None = None,
    ridge: float = 0.0,
    weights: Tensor | None = None,
    rot_length: float = 0.5,
    x0: Tensor | None = None,
    iterations: int = 50,
    tilt: bool = False,
    identify: bool = False,
) -> ChainFit:
    """Fit a geometric model of the chain to measurements (see the module docstring).

    Args:
        geometry: the nominal chain.
        theta: ``(m, d)`` joint values.
        target: ``(m, n, 3)`` points (``form="points"``) or ``(m, 4, 4)`` poses (``"pose"``),
            in the measurement frame.
        form: ``"points"`` or ``"pose"``.
        base0: ``(4, 4)`` start (or fixed value, ``fit_base=False``) of ``Y``.
        tool0: ``(n, 3)`` start points or ``(4, 4)`` start tool transform.
        fit_base: estimate ``Y`` (``False``: the measurements are in the base frame).
        twists: ``"none"``, ``"offsets"`` or ``"full"``.
        lever: a :class:`GravityLever` to fit one compliance per joint with, or ``None``.
        ridge: λ ≥ 0 on the twists, scales and compliances.
        weights: ``(m,)`` non-negative sample weights.
        rot_length: ``ℓ`` (m) weighting rotation errors of poses.
        x0: warm-start parameter vector (from a :class:`ChainFit` with the same set-up).
        iterations: Levenberg-Marquardt iterations.
        tilt: also fit one bearing-tilt compliance per joint (needs ``lever``; see
            :mod:`~kbmap_torch.calibration.compliance`), ridge λ like the compliances.
        identify: keep the combinations of the penalised parameters that the data do not
            determine at the prior (0: nominal; see :func:`_identify`: a truncated SVD of the
            identification Jacobian at the prior, threshold from the estimated noise) and fit
            only the determined ones (and the frames); the result's ``identification``
            reports them. One more Jacobian, an SVD, then the fit in the subspace.
    """
    if twists not in TWISTS:
        raise ValueError(f"twists must be one of {TWISTS}, got {twists!r}")
    if form not in ("points", "pose"):
        raise ValueError(f"form must be 'points' or 'pose', got {form!r}")
    if not (math.isfinite(ridge) and ridge >= 0):
        raise ValueError(f"ridge must be a finite float >= 0, got {ridge!r}")
    prob = _Problem(
        geometry,
        theta.to(F64),
        target.to(F64),
        form,
        base0=base0.to(F64),
        tool0=tool0.to(F64),
        fit_base=fit_base,
        twists=twists,
        lever=lever,
        ridge=float(ridge),
        weights=weights,
        rot_length=rot_length,
        tilt=tilt,
    )
    start = torch.zeros(prob.n, dtype=F64) if x0 is None else x0.to(F64).clone()
    if start.shape != (prob.n,):
        raise ValueError(f"x0: expected shape ({prob.n},), got {tuple(start.shape)}")
    ident: Identification | None = None
    if identify and prob.pen_idx.numel():
        basis, ident = _identify(prob, start)
        x = _fit_in_subspace(prob, start, basis, iterations)
        r = prob.residual(x)
        cost = float(r @ r)
    else:
        x, cost = _levenberg_marquardt(prob.residual_and_jacobian, start, iterations=iterations)
    with torch.no_grad():
        origins, sc, tw, comp, base, tool = prob.unpack(x)
    return ChainFit(
        form=form,
        twists=twists,
        origins=origins.detach(),
        joint_twists=tw.detach().clone(),
        prismatic_scale=sc.detach().clone(),
        compliance=None if comp is None else comp.detach().clone(),
        lever=lever,
        base=base.detach(),
        tool=tool.detach(),
        ridge=float(ridge),
        n_parameters=prob.n,
        objective=cost,
        x=x.detach(),
        tilt=None if (e := prob.tilt_of(x)) is None else e.detach().clone(),
        identification=ident,
    )
