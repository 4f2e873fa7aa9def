r"""The Parametrised Self-Organising Map (PSOM, Walter & Ritter), the paper's comparison model.

A PSOM is a lattice ``A`` of nodes ``a = (a_1, ..., a_d)`` placed at knots ``s_a`` of a
``d``-dimensional parameter space, each carrying a reference vector ``w_a`` of the embedding
space (here: joint angles and/or end-effector coordinates). The lattice spans the continuous
manifold

    w(s) = Σ_a H(a, s) w_a,     H(a, s) = Π_k l_{a_k}^{(k)}(s_k),

where ``l_j^{(k)}`` is the 1-D Lagrange polynomial of knot ``j`` along lattice axis ``k``
(``l_j(x_m) = δ_jm``). ``w`` is a tensor-product polynomial of degree ``n_k − 1`` along axis
``k`` that passes through every reference vector: with ``n_k`` knots it reproduces every
polynomial of degree ``< n_k`` per axis exactly, and nothing else (paper, Sec. I: "the best
that a usual interpolator can do when all inputs but one are fixed is to behave like a
quadratic function — what PSOMs really do", for 3 knots).

*Associative completion* (the PSOM's "best-match search by minimisation"): given a partial
vector ``x`` whose known components are selected by a boolean ``mask``, find

    s* = argmin_s Σ_{k ∈ mask} (w_k(s) − x_k)²

and return the whole completed vector ``w(s*)``. :meth:`PSOM.complete` solves this by
Levenberg–Marquardt, started at the discrete best-matching node (as in Walter's PSOM). When the
lattice parameters *are* the joint angles and the reference vectors are end-effector
positions, the forward (FK) direction needs no search: it is :meth:`PSOM.forward` at ``θ``;
the inverse direction ``x -> θ`` is ``complete(x, mask=all)``. When the reference vectors also
carry the (noisy) observed angles, ``w_a = [θ_a, x_a]``, FK is the completion with the angle
components masked in, which is how a PSOM trained on noisy data is queried.

Not implemented: PSOM+ (Klanke & Ritter 2005), which drops the lattice restriction of the
training data and regularises curvature. :meth:`PSOM.fit_lattice` fits the node vectors by
(optionally ridge-regularised) least squares from samples at known lattice parameters; with one
sample per node at the knots it is the classic PSOM construction (exact interpolation).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import torch
from torch import Tensor, nn

from kbmap_torch import KBMapDtypeError
from kbmap_torch.fit import FitReport, solve_least_squares

__all__ = ["PSOM", "PSOMCompletion", "lagrange_basis"]

_CHUNK_ENTRIES = 1 << 22


# ----------------------------------------------------------------------------- input handling
# (this baseline uses the library as a user does: its own checks, with the library's error type)
def as_float_tensor(x: object, name: str) -> Tensor:
    """``x`` (tensor, array, nested numbers) as a floating tensor; ``KBMapDtypeError`` (a
    ``TypeError`` and a ``ValueError``) for integer, boolean or complex input."""
    if isinstance(x, Tensor):
        t = x
    else:
        try:
            keep = hasattr(x, "__array__") and hasattr(x, "dtype")  # numpy keeps its dtype
            t = torch.as_tensor(x) if keep else torch.as_tensor(x, dtype=torch.float64)
        except (TypeError, ValueError, RuntimeError) as exc:
            raise KBMapDtypeError(f"{name}: cannot convert a {type(x).__name__}") from exc
    if not t.is_floating_point():
        raise KBMapDtypeError(f"{name}: expected a floating-point tensor, got dtype {t.dtype}")
    return t


def check_last_dim(x: Tensor, size: int, name: str, what: str) -> None:
    if x.dim() == 0 or x.shape[-1] != size:
        raise ValueError(
            f"{name}: expected shape (..., {size}) ({size} {what}), got {tuple(x.shape)}"
        )


def check_finite(x: Tensor, name: str) -> None:
    """``ValueError`` for NaN/inf (skipped under ``torch.func`` transforms and ``torch.compile``,
    where a data-dependent check cannot run, and on the meta device)."""
    wrapped = torch._C._functorch.is_functorch_wrapped_tensor(x)
    if x.device.type == "meta" or wrapped or torch.compiler.is_compiling():
        return
    if not bool(torch.isfinite(x).all()):
        raise ValueError(f"{name}: contains {int((~torch.isfinite(x)).sum())} NaN/inf value(s)")


def flatten(x: Tensor) -> tuple[Tensor, torch.Size]:
    """``(..., k) -> (B, k)`` and the batch shape."""
    return x.reshape(-1, x.shape[-1]), x.shape[:-1]


def unflatten(x: Tensor, batch: Sequence[int]) -> Tensor:
    return x.reshape(tuple(batch) + tuple(x.shape[1:]))


def _lagrange_parts(knots: Tensor, x: Tensor) -> tuple[Tensor, Tensor]:
    """``diff (B, n, n)`` = ``x − x_m`` per (j, m) with the diagonal set to 1, and ``den (n,)``."""
    n = knots.shape[0]
    eye = torch.eye(n, dtype=torch.bool, device=knots.device)
    kd = knots[:, None] - knots[None, :]  # (n, n): x_j − x_m
    den = torch.where(eye, torch.ones_like(kd), kd).prod(1)  # Π_{m≠j} (x_j − x_m)
    diff = (x[:, None] - knots[None, :])[:, None, :].expand(-1, n, -1)  # (B, j, m)
    diff = torch.where(eye, torch.ones_like(diff), diff)
    return diff, den


def lagrange_basis(knots: Tensor, x: Tensor, derivative: bool = False) -> Tensor:
    """1-D Lagrange basis on ``knots (n,)``: ``x (B,) -> (B, n)``, or its derivative.

    ``l_j(x) = Π_{m≠j} (x − x_m) / (x_j − x_m)``; the derivative is
    ``l_j'(x) = Σ_{m≠j} Π_{l≠j,m} (x − x_l) / Π_{m≠j} (x_j − x_m)``, written without division
    by ``x − x_m`` so that it is exact at the knots.
    """
    n = knots.shape[0]
    if n == 1:
        return torch.zeros_like(x)[:, None] if derivative else torch.ones_like(x)[:, None]
    diff, den = _lagrange_parts(knots, x)
    if not derivative:
        return diff.prod(-1) / den
    # Σ over the dropped factor m ≠ j of the product of the others: leave-one-out products.
    eye = torch.eye(n, dtype=torch.bool, device=knots.device)
    d3 = diff[:, :, None, :].expand(-1, n, n, n)  # (B, j, m, l)
    drop = eye[None, None, :, :]  # l == m is dropped
    loo = torch.where(drop, torch.ones_like(d3), d3).prod(-1)  # (B, j, m)
    loo = torch.where(eye[None], torch.zeros_like(loo), loo)  # m ≠ j only
    return loo.sum(-1) / den


@dataclass(frozen=True)
class PSOMCompletion:
    """The result of an associative completion :meth:`PSOM.complete`.

    Attributes:
        s: ``(..., d)`` best-match lattice parameters ``s*``.
        value: ``(..., out)`` the completed vector ``w(s*)`` (all components).
        residual: ``(...,)`` ``‖(w(s*) − x)[mask]‖``.
        converged: ``(...,)`` bool: the step or the gradient became negligible (a local
            minimum; a non-zero ``residual`` then means ``x`` is off the manifold).
        iterations: Levenberg–Marquardt iterations run (for the whole batch).
    """

    s: Tensor
    value: Tensor
    residual: Tensor
    converged: Tensor
    iterations: int


class PSOM(nn.Module):
    r"""A PSOM: the tensor-product Lagrange interpolant of reference vectors on a lattice.

    Args:
        knots_per_dim: ``d`` 1-D tensors, the knot positions ``s`` along each lattice axis
            (distinct, any order; ``n_k ≥ 1`` knots on axis ``k``).
        values: ``(n_1, ..., n_d, out)`` reference vectors ``w_a`` (C order: axis 1 most
            significant).

    Shapes: ``s (..., d) -> (..., out)`` with any leading batch dims. The module's dtype is
    ``values``' dtype; inputs are cast to it. Use float64: Lagrange bases of many knots are
    ill-conditioned away from the knots.
    """

    values: Tensor

    def __init__(self, knots_per_dim: Sequence[Tensor], values: Tensor) -> None:
        super().__init__()
        vals = as_float_tensor(values, "values")
        if len(knots_per_dim) == 0:
            raise ValueError("knots_per_dim: at least one lattice axis is required")
        d = len(knots_per_dim)
        if vals.dim() != d + 1:
            raise ValueError(
                f"values: expected shape (n_1, ..., n_{d}, out) for {d} lattice axes, "
                f"got {tuple(vals.shape)}"
            )
        check_finite(vals, "values")
        knots: list[Tensor] = []
        for k, kn in enumerate(knots_per_dim):
            t = as_float_tensor(kn, f"knots_per_dim[{k}]").to(dtype=vals.dtype, device=vals.device)
            if t.dim() != 1 or t.numel() == 0:
                raise ValueError(
                    f"knots_per_dim[{k}]: expected a non-empty 1-D tensor, got shape {tuple(t.shape)}"
                )
            check_finite(t, f"knots_per_dim[{k}]")
            if t.numel() != vals.shape[k]:
                raise ValueError(
                    f"values: axis {k} has {vals.shape[k]} entries but knots_per_dim[{k}] has "
                    f"{t.numel()} knots"
                )
            if torch.unique(t).numel() != t.numel():
                raise ValueError(f"knots_per_dim[{k}]: knots must be distinct, got {t.tolist()}")
            knots.append(t)
        for k, t in enumerate(knots):
            self.register_buffer(f"knots_{k}", t.clone())
        self.register_buffer("values", vals.detach().clone())
        self._d = d

    # ------------------------------------------------------------------ layout
    @property
    def knots(self) -> list[Tensor]:
        """The knot vectors, one ``(n_k,)`` tensor per lattice axis."""
        return [getattr(self, f"knots_{k}") for k in range(self._d)]

    @property
    def lattice_shape(self) -> tuple[int, ...]:
        """``(n_1, ..., n_d)``."""
        return tuple(self.values.shape[:-1])

    @property
    def n_dims(self) -> int:
        """``d``, the dimension of the lattice (parameter) space."""
        return self._d

    @property
    def out_features(self) -> int:
        """Components of a reference vector."""
        return int(self.values.shape[-1])

    @property
    def num_nodes(self) -> int:
        return math.prod(self.lattice_shape)

    @property
    def dtype(self) -> torch.dtype:
        return self.values.dtype

    def extra_repr(self) -> str:
        return f"lattice={self.lattice_shape}, out_features={self.out_features}"

    @staticmethod
    def grid(knots_per_dim: Sequence[Tensor]) -> Tensor:
        """The lattice's parameter points: ``(n_1, ..., n_d, d)``, C order (axis 1 slowest)."""
        ks = [as_float_tensor(k, f"knots_per_dim[{i}]") for i, k in enumerate(knots_per_dim)]
        if not ks:
            raise ValueError("knots_per_dim: at least one lattice axis is required")
        dtype = ks[0].dtype
        mesh = torch.meshgrid(*[k.to(dtype) for k in ks], indexing="ij")
        return torch.stack(mesh, dim=-1)

    @classmethod
    def from_function(cls, knots_per_dim: Sequence[Tensor], fn: Callable[[Tensor], Tensor]) -> PSOM:
        """The classic PSOM construction: reference vectors ``w_a = fn(s_a)`` at every node.

        ``fn`` maps ``(M, d)`` lattice points to ``(M, out)``.
        """
        pts = cls.grid(knots_per_dim)
        shape = pts.shape[:-1]
        vals = as_float_tensor(fn(pts.reshape(-1, pts.shape[-1])), "fn(grid)")
        if vals.dim() != 2 or vals.shape[0] != pts[..., 0].numel():
            raise ValueError(
                f"fn(grid) must return shape ({pts[..., 0].numel()}, out), got {tuple(vals.shape)}"
            )
        return cls(knots_per_dim, vals.reshape(*shape, vals.shape[-1]))

    # ------------------------------------------------------------------ evaluation
    def _prepare(self, s: object) -> tuple[Tensor, torch.Size]:
        t = as_float_tensor(s, "s")
        check_last_dim(t, self._d, "s", "lattice dims")
        check_finite(t, "s")
        return flatten(t.to(dtype=self.dtype, device=self.values.device))

    def _bases(self, s: Tensor, derivative: bool) -> list[Tensor]:
        return [lagrange_basis(k, s[:, i], derivative) for i, k in enumerate(self.knots)]

    def _rows_per_chunk(self, rows: int) -> int:
        # Dense (B, rows, N) basis blocks are built in chunks of ~2^22 entries (32 MiB float64).
        return max(1, _CHUNK_ENTRIES // (rows * self.num_nodes))

    def _eval_flat(self, t: Tensor, with_jacobian: bool) -> tuple[Tensor, Tensor | None]:
        """``t (B, d)`` -> ``w(t) (B, out)`` and, if asked, ``∂w/∂s (B, out, d)``.

        The dense tensor-product basis (value row, plus one row per axis with that axis'
        Lagrange derivative) is formed chunk by chunk and multiplied by the ``(N, out)`` node
        matrix: one GEMM per chunk for the value and the whole Jacobian.
        """
        vals = self.values.reshape(self.num_nodes, self.out_features)
        nrow = 1 + self._d if with_jacobian else 1
        step = self._rows_per_chunk(nrow)
        outs, jacs = [], []
        for a in range(0, t.shape[0], step):
            tc = t[a : a + step]
            phis = self._bases(tc, False)
            if with_jacobian:
                dphis = self._bases(tc, True)
                factors = []
                for k in range(self._d):
                    rows = phis[k][:, None, :].expand(-1, nrow, -1)
                    is_k = torch.zeros(nrow, 1, dtype=torch.bool, device=t.device)
                    is_k[1 + k] = True  # row 1 + k differentiates along axis k
                    factors.append(torch.where(is_k, dphis[k][:, None, :], rows))
            else:
                factors = [p[:, None, :] for p in phis]
            h = factors[0]
            for f in factors[1:]:
                h = (h[..., :, None] * f[..., None, :]).flatten(-2)
            res = h @ vals  # (b, nrow, out)
            outs.append(res[:, 0])
            if with_jacobian:
                jacs.append(res[:, 1:].mT)
        value = torch.cat(outs) if outs else t.new_zeros(0, self.out_features)
        if not with_jacobian:
            return value, None
        jac = torch.cat(jacs) if jacs else t.new_zeros(0, self.out_features, self._d)
        return value, jac

    def features(self, s: Tensor) -> Tensor:
        """The dense basis ``H(a, s)``: ``s (..., d) -> (..., num_nodes)`` (C order over ``a``).

        ``forward(s) == features(s) @ values.reshape(num_nodes, out)``; also the design matrix
        of :meth:`fit_lattice`. Memory grows as ``B · num_nodes``.
        """
        t, batch = self._prepare(s)
        bases = self._bases(t, False)
        out = bases[0]
        for f in bases[1:]:
            out = (out[:, :, None] * f[:, None, :]).flatten(1)
        return unflatten(out, batch)

    def forward(self, s: Tensor) -> Tensor:
        """``w(s) = Σ_a H(a, s) w_a``: ``s (..., d) -> (..., out)``.

        For a lattice over joint angles with end-effector positions as reference vectors this
        is the PSOM's forward-kinematics completion (no search needed).
        """
        t, batch = self._prepare(s)
        return unflatten(self._eval_flat(t, False)[0], batch)

    def jacobian(self, s: Tensor) -> Tensor:
        """``∂w/∂s``: ``s (..., d) -> (..., out, d)``."""
        return self.forward_and_jacobian(s)[1]

    def forward_and_jacobian(self, s: Tensor) -> tuple[Tensor, Tensor]:
        """Both at once: ``(..., out)`` and ``(..., out, d)``."""
        t, batch = self._prepare(s)
        value, jac = self._eval_flat(t, True)
        assert jac is not None
        return unflatten(value, batch), unflatten(jac, batch)

    # ------------------------------------------------------------------ learning
    def fit_lattice(self, s: Tensor, target: Tensor, *, ridge: float | str = 0.0) -> FitReport:
        """Set the reference vectors from samples at known lattice parameters (float64 LS).

        Minimises ``Σ_j ‖w(s_j) − x_j‖² + λ ‖W‖²`` over the node vectors (the model is linear
        in them). With exactly one sample at each node this is the classic PSOM: the lattice
        interpolates the samples. More samples than nodes give the least-squares lattice
        polynomial (a regression, *not* PSOM+: no curvature metric, no self-organisation).

        Args:
            s: ``(m, d)`` lattice parameters of the samples.
            target: ``(m, out)`` their reference vectors.
            ridge: λ ≥ 0 or ``"auto"``/``"gcv"``/``"loo"`` (see :func:`kbmap_torch.fit.solve_least_squares`).

        Returns:
            The :class:`~kbmap_torch.FitReport`.
        """
        x = as_float_tensor(target, "target")
        if x.dim() != 2 or x.shape[1] != self.out_features:
            raise ValueError(
                f"target: expected shape (m, {self.out_features}), got {tuple(x.shape)}"
            )
        check_finite(x, "target")
        t = as_float_tensor(s, "s")
        if t.dim() != 2:
            raise ValueError(f"s: expected shape (m, {self._d}), got {tuple(t.shape)}")
        if t.shape[0] != x.shape[0]:
            raise ValueError(f"s has {t.shape[0]} samples but target has {x.shape[0]}")
        h = self.features(t.to(torch.float64)).to(torch.float64)
        g, report = solve_least_squares(h, x.to(torch.float64), ridge=ridge)
        with torch.no_grad():
            self.values.copy_(g.reshape(self.values.shape).to(self.values))
        return report

    # ------------------------------------------------------------------ completion
    def best_node(self, x_partial: Tensor, mask: Tensor) -> Tensor:
        """Discrete best match: the node parameters ``s_a`` minimising ``‖(w_a − x)[mask]‖``.

        ``x_partial (..., out)``, ``mask (out,)`` bool ``-> (..., d)``.
        """
        x, m, batch = self._completion_inputs(x_partial, mask)
        return unflatten(self._best_node_flat(x, m), batch)

    def _best_node_flat(self, x: Tensor, m: Tensor) -> Tensor:
        nodes = self.values.reshape(-1, self.out_features)[:, m]  # (N, k)
        pts = self.grid(self.knots).reshape(-1, self._d).to(x)
        idx = torch.empty(x.shape[0], dtype=torch.long, device=x.device)
        rows = max(1, _CHUNK_ENTRIES // max(1, nodes.shape[0]))
        for a in range(0, x.shape[0], rows):
            idx[a : a + rows] = torch.cdist(x[a : a + rows, m], nodes).argmin(1)
        return pts[idx]

    def _completion_inputs(
        self, x_partial: object, mask: object
    ) -> tuple[Tensor, Tensor, torch.Size]:
        x = as_float_tensor(x_partial, "x_partial")
        check_last_dim(x, self.out_features, "x_partial", "components")
        m = torch.as_tensor(mask, device=self.values.device)
        if m.dtype != torch.bool or m.shape != (self.out_features,):
            raise ValueError(
                f"mask: expected a bool tensor of shape ({self.out_features},), got "
                f"dtype {m.dtype}, shape {tuple(m.shape)}"
            )
        if not bool(m.any()):
            raise ValueError("mask: select at least one known component")
        x = x.to(dtype=self.dtype, device=self.values.device)
        # Unknown components may hold anything (NaN included); only the known ones must be finite.
        check_finite(x[..., m], "x_partial[..., mask]")
        xf, batch = flatten(x)
        return xf, m, batch

    def complete(
        self,
        x_partial: Tensor,
        mask: Tensor,
        *,
        s0: Tensor | None = None,
        max_iter: int = 100,
        tol: float = 1e-12,
    ) -> PSOMCompletion:
        r"""Associative completion: ``s* = argmin_s ‖(w(s) − x)[mask]‖²``, returns ``w(s*)``.

        Levenberg–Marquardt, batched, per-sample damping ``λ``: the step solves
        ``(JᵀJ + λ·(diag(JᵀJ) + ε I)) δ = −Jᵀ r`` with ``r = (w(s) − x)[mask]``,
        ``J = ∂r/∂s``; a step that lowers the cost is taken and ``λ`` divided by 3, otherwise
        ``λ`` is multiplied by 4. Started at ``s0`` or, by default, at the discrete best-matching
        node (:meth:`best_node`).

        Args:
            x_partial: ``(..., out)``; only the components where ``mask`` is true are read
                (others may hold anything, NaN included).
            mask: ``(out,)`` bool, the known components.
            s0: optional ``(..., d)`` start.
            max_iter: iteration cap.
            tol: convergence threshold (> 0) on the relative step ``‖δ‖ / (1 + ‖s‖)``, on the
                relative cost decrease of a taken step and on the gradient norm. A sample whose
                damping saturates (no descent direction left) also counts as converged: it sits
                at a numerical local minimum, possibly with a non-zero residual.

        Returns:
            A :class:`PSOMCompletion`.
        """
        if not isinstance(max_iter, int) or isinstance(max_iter, bool) or max_iter < 0:
            raise ValueError(f"max_iter must be a non-negative int, got {max_iter!r}")
        if not (isinstance(tol, (int, float)) and math.isfinite(tol) and tol > 0):
            raise ValueError(f"tol must be a positive finite float, got {tol!r}")
        x, m, batch = self._completion_inputs(x_partial, mask)
        xk = x[:, m]
        if s0 is None:
            s = self._best_node_flat(x, m)
        else:
            s0t = as_float_tensor(s0, "s0")
            check_last_dim(s0t, self._d, "s0", "lattice dims")
            check_finite(s0t, "s0")
            s = s0t.to(x).reshape(-1, self._d).clone()
            if s.shape[0] != x.shape[0]:
                raise ValueError(
                    f"s0: expected batch shape {tuple(batch)}, got {tuple(s0t.shape[:-1])}"
                )
        b = x.shape[0]
        eye = torch.eye(self._d, dtype=x.dtype, device=x.device)
        lam = torch.full((b,), 1e-3, dtype=x.dtype, device=x.device)
        r = self._eval_flat(s, False)[0][:, m] - xk
        cost = (r * r).sum(1)
        done = torch.zeros(b, dtype=torch.bool, device=x.device)
        it = 0
        for it in range(1, max_iter + 1):  # noqa: B007 - the count is reported
            act = ~done
            if not bool(act.any()):
                it -= 1
                break
            sa, ra, la = s[act], r[act], lam[act]
            jac_full = self._eval_flat(sa, True)[1]
            assert jac_full is not None
            jac = jac_full[:, m, :]  # (b, k, d)
            jtj = jac.mT @ jac
            grad = (jac.mT @ ra[:, :, None])[..., 0]
            diag = torch.diagonal(jtj, dim1=-2, dim2=-1)
            scale = diag.amax(-1).clamp_min(1.0)
            a_mat = jtj + la[:, None, None] * (
                torch.diag_embed(diag) + 1e-12 * scale[:, None, None] * eye
            )
            step = -torch.linalg.solve(a_mat, grad[:, :, None])[..., 0]
            s_new = sa + step
            r_new = self._eval_flat(s_new, False)[0][:, m] - xk[act]
            c_new = (r_new * r_new).sum(1)
            c_old = cost[act]
            ok = torch.isfinite(c_new) & (c_new <= c_old)
            idx = act.nonzero()[:, 0]
            s[idx[ok]] = s_new[ok]
            r[idx[ok]] = r_new[ok]
            cost[idx[ok]] = c_new[ok]
            lam[idx] = torch.where(ok, la / 3.0, la * 4.0).clamp(1e-12, 1e12)
            small_step = step.norm(dim=1) <= tol * (1.0 + sa.norm(dim=1))
            small_grad = grad.norm(dim=1) <= tol * (1.0 + cost[idx].sqrt())
            stalled = lam[idx] >= 1e12
            # A taken step that barely lowers the cost: a (possibly non-zero) local minimum.
            flat = ok & (c_old - c_new <= tol * c_old)
            done[idx] = (ok & (small_step | flat)) | small_grad | (cost[idx] == 0) | stalled
        value = self._eval_flat(s, False)[0]
        residual = (value[:, m] - xk).norm(dim=1)
        return PSOMCompletion(
            s=unflatten(s, batch),
            value=unflatten(value, batch),
            residual=unflatten(residual, batch),
            converged=unflatten(done, batch),
            iterations=it,
        )
