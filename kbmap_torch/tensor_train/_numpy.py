r"""A tensor train's value and joint Jacobian in numpy: the small-batch path.

At a few rows a :class:`~kbmap_torch.TensorTrainKBMap` evaluation is dispatch-bound: the
arithmetic of ``f(θ) = L · C_1(θ_1) ⋯ C_d(θ_d) · R`` is ``2 d`` products of ``r x r``
matrices per row, but each torch operator pays a fixed cost whatever its size and a numpy
operator's is several times smaller. :class:`TTNumpyKinematics` computes, in one pass,

    C_k = Σ_j φ_j(θ_k) G_k[j],   C_k' = Σ_j φ_j'(θ_k) G_k[j]     (one product per joint)
    w_k = C_k w_{k+1}  (w_d = R),    l_{k+1} = l_k C_k  (l_0 = L)  (suffixes, prefixes)
    f = L w_0,        ∂f/∂θ_k = l_k C_k' w_{k+1}                   (two stacked products)

on numpy views of the module's parameters (sharing their memory: every write, in place or
through ``.data``, is seen; the views are re-taken when a parameter's storage changes). It is
the ``numpy_kinematics()`` capability of the IK's small route (``NumpyKinematics`` of
``kbmap_torch.ik``) and the module's own small-batch path (:func:`small_batch`), tested
against the torch path and central differences (``tests/test_fast_kinematics.py``); the
gain is measured by ``scripts/bench_calibrated_ik.py``.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch
from torch import Tensor

from .._small_eval import is_functorch_wrapped

__all__ = ["SMALL_BATCH", "TTNumpyKinematics", "numpy_route", "small_batch"]

SMALL_BATCH = 1024
"""Batches up to this size take the numpy path of ``TensorTrainKBMap``, ``CompliantModel`` and
``CompliantChain`` (CPU, no autograd graph: :func:`numpy_route`). numpy wins at a few rows and
still at the IK's batch (768 rows in flight); the limit keeps numpy's largest 2-D products
(``B d x 9`` by ``9 x 3``) below OpenBLAS's threading threshold (``2^18`` multiply-adds: its own
threads, which stall on a busy machine). ``scripts/bench_calibrated_ik.py`` measures both sides
of it (docs/benchmarks.md, IK on calibrated models, the small-batch rule)."""


class TTNumpyKinematics:
    """numpy views of a :class:`~kbmap_torch.TensorTrainKBMap`'s parameters and the evaluation.

    Satisfies ``kbmap_torch.ik.NumpyKinematics``: ``dtype``, ``n_joints``, ``out_features``,
    :meth:`valid`, :meth:`evaluate` and :meth:`evaluate_one`, in the module's dtype.
    """

    def __init__(self, model: Any) -> None:
        self._model = model
        self.torch_dtype: torch.dtype = model.dtype
        self.dtype = np.dtype(str(model.dtype).removeprefix("torch."))
        self.n_joints: int = model.n_joints
        self.out_features: int = model.out_features
        self._p, self._q, self._r = model._p, model._q, model.rank
        self._index = None if model._identity_index else model.out_index.cpu().numpy().copy()
        d = self.n_joints
        pri = list(model._pri)
        self._pri = np.array(pri, dtype=np.intp)
        self._rev = np.array(model._rev, dtype=np.intp)
        center = model.prismatic_center.detach().cpu().numpy().astype(self.dtype)
        half = model.prismatic_half.detach().cpu().numpy().astype(self.dtype)
        self._center, self._inv_half = center, (1.0 / half).astype(self.dtype)
        # feature rows per joint: [[1, cos, sin], [0, -sin, cos]] or [[1, s, 0], [0, 1/h, 0]]
        tmpl = np.zeros((d, 2, 3), dtype=self.dtype)  # (the constant parts)
        tmpl[:, 0, 0] = 1.0
        tmpl[pri, 1, 1] = self._inv_half
        self._template = tmpl
        self._sizes = tuple(model.sizes)
        self._gbuf = np.zeros((d, 3, self._r * self._r), dtype=self.dtype)
        self._flat = self._gbuf.reshape(3 * d, -1) if set(self._sizes) == {3} else None
        self._objs: tuple[Tensor, ...] = model._objs()
        self._key: tuple[int, ...] | None = None
        self._views: tuple[np.ndarray, list[np.ndarray], np.ndarray] | None = None

    # ------------------------------------------------------------------ parameters
    def current(self, model: Any) -> bool:
        """Whether ``model``'s parameter objects are still the ones this snapshot reads."""
        now = model._objs()
        return len(now) == len(self._objs) and all(
            a is b for a, b in zip(now, self._objs, strict=True)
        )

    def _params(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``L (p, r)``, the stacked cores ``(d, 3, r r)`` (prismatic ones padded with a zero
        slice; copied from the parameters at every call) and ``R (r, q)``: from numpy views
        of the parameters' memory, re-taken when a storage (``data_ptr``) changes."""
        objs = self._objs
        key = tuple(p.data_ptr() for p in objs)
        if key != self._key or self._views is None:
            r = self._r
            cores = [c.detach().reshape(c.shape[0], r * r).numpy() for c in objs[1:-1]]
            self._views = (objs[0].detach().numpy(), cores, objs[-1].detach().numpy())
            self._key = key
        left, cores, right = self._views
        g = self._gbuf
        if self._flat is not None:  # every joint revolute: one copy into the buffer
            np.concatenate(cores, axis=0, out=self._flat)
        else:
            for k, c in enumerate(cores):
                g[k, : c.shape[0]] = c
        return left, g, right

    def valid(self, q: np.ndarray) -> bool:
        """Finite inputs (a tensor train has no range: the features extrapolate)."""
        return bool(np.isfinite(q).all())

    def _features(self, qt: np.ndarray, lead: tuple[int, ...]) -> np.ndarray:
        """``qt (d, *lead)`` -> ``(d, 2, *lead, 3)``: each joint's feature row
        (``[1, cos, sin]`` or ``[1, s, 0]``) and its derivative."""
        feats = np.empty((self.n_joints, 2, *lead, 3), dtype=self.dtype)
        tmpl = self._template if not lead else self._template[:, :, None]
        feats[...] = tmpl
        if self._pri.size == 0:
            c, s = np.cos(qt), np.sin(qt)
            feats[:, 0, ..., 1] = c
            feats[:, 0, ..., 2] = s
            np.negative(s, out=feats[:, 1, ..., 1])
            feats[:, 1, ..., 2] = c
            return feats
        rev, pri = self._rev, self._pri
        c, s = np.cos(qt[rev]), np.sin(qt[rev])
        feats[rev, 0, ..., 1] = c
        feats[rev, 0, ..., 2] = s
        feats[rev, 1, ..., 1] = -s
        feats[rev, 1, ..., 2] = c
        shape = (-1,) + (1,) * len(lead)
        s_p = (qt[pri] - self._center.reshape(shape)) * self._inv_half.reshape(shape)
        feats[pri, 0, ..., 1] = s_p
        return feats

    # ------------------------------------------------------------------ evaluation
    def _sweep(
        self, qt: np.ndarray, lead: tuple[int, ...], jacobian: bool
    ) -> tuple[np.ndarray, np.ndarray | None]:
        """``qt (d, *lead)`` -> ``M (*lead, p, q)`` and ``∂M/∂θ (d, *lead, p, q)``: one
        product for every ``C_k`` and ``C_k'``, the suffix and prefix sweeps, two stacked
        products for the Jacobian."""
        left, g, right = self._params()
        d, p, q, r = self.n_joints, self._p, self._q, self._r
        feats = self._features(qt, lead).reshape(d, -1, 3)
        cs = (feats @ g).reshape(d, 2, *lead, r, r)  # C_k, C_k'
        if not lead:  # one row: 2-D products on lists (a third of the calls' fixed cost)
            return self._sweep_one(left, cs, right, jacobian)
        ws = np.empty((d + 1, *lead, r, q), dtype=self.dtype)  # w_k
        ws[d] = right
        for k in range(d - 1, -1, -1):
            np.matmul(cs[k, 0], ws[k + 1], out=ws[k])
        value = left @ ws[0]
        if not jacobian:
            return value, None
        ls = np.empty((d, *lead, p, r), dtype=self.dtype)  # l_k
        ls[0] = left
        for k in range(d - 1):
            np.matmul(ls[k], cs[k, 0], out=ls[k + 1])
        return value, ls @ cs[:, 1] @ ws[1:]

    def _sweep_one(
        self, left: np.ndarray, cs: np.ndarray, right: np.ndarray, jacobian: bool
    ) -> tuple[np.ndarray, np.ndarray | None]:
        """:meth:`_sweep` of one row (``cs (d, 2, r, r)``): the same products, 2-D."""
        d = self.n_joints
        c0 = list(cs[:, 0])
        ws = [right]  # w_d, w_{d-1}, ..., w_0
        for k in range(d - 1, -1, -1):
            ws.append(c0[k].dot(ws[-1]))
        value = left.dot(ws[-1])
        if not jacobian:
            return value, None
        ls = [left]
        for k in range(d - 1):
            ls.append(ls[-1].dot(c0[k]))
        ws.reverse()  # w_0 ... w_d
        return value, np.stack(ls) @ cs[:, 1] @ np.stack(ws[1:])

    def evaluate(self, q: np.ndarray, jacobian: bool) -> tuple[np.ndarray, np.ndarray | None]:
        """``q (B, d)`` -> ``f (B, out)`` and ``J (B, out, d)`` (or ``None``)."""
        bsz = q.shape[0]
        if bsz == 1:
            value, jac = self._sweep(q[0], (), jacobian)
            f = self._out(value.reshape(1, -1))
            if jac is None:
                return f, None
            return f, self._out(jac.reshape(self.n_joints, -1).T[None])
        value, jac = self._sweep(q.T, (bsz,), jacobian)
        f = self._out(value.reshape(bsz, -1))
        if jac is None:
            return f, None
        return f, self._out(jac.reshape(self.n_joints, bsz, -1).transpose(1, 2, 0))

    def evaluate_one(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``q (d,)`` -> ``f (out,)`` and the transposed Jacobian ``J^T (d, out)``."""
        value, jac = self._sweep(q, (), True)
        assert jac is not None
        jt = jac.reshape(self.n_joints, -1)
        if self._index is None:
            return value.reshape(-1), jt
        return value.reshape(-1)[self._index], jt[:, self._index]

    def _out(self, a: np.ndarray) -> np.ndarray:
        """``(B, p q, ...)`` in the layout's output order."""
        return a if self._index is None else a[:, self._index]


def numpy_route(theta: Any, like: Tensor, n_joints: int, params: Any = ()) -> bool:
    """The one rule for a model's numpy small-batch path (``TensorTrainKBMap``,
    ``CompliantModel``, ``CompliantChain``): ``theta`` a plain CPU tensor ``(B, n_joints)`` of
    ``like``'s dtype (``like`` on the CPU), ``1 ≤ B ≤ SMALL_BATCH``, no autograd graph to
    record (grad mode off, or neither ``theta``, ``like`` nor any of ``params`` requires
    grad), not compiled, traced or under a ``torch.func`` transform (the conditions of
    :func:`kbmap_torch._small_eval.numpy_eligible`, with this module's batch limit)."""
    # (cheapest tests first: this runs on every small call)
    if type(theta) is not Tensor or theta.dim() != 2:
        return False
    b, d = theta.shape
    if not (0 < b <= SMALL_BATCH) or d != n_joints:
        return False
    if theta.dtype != like.dtype or not (theta.is_cpu and like.is_cpu):
        return False
    if torch.is_grad_enabled() and (
        theta.requires_grad or like.requires_grad or any(p.requires_grad for p in params)
    ):
        return False
    if theta.is_neg() or torch.compiler.is_compiling() or torch.jit.is_tracing():
        return False
    return not is_functorch_wrapped(theta)


def small_batch(model: Any, theta: Any, jacobian: bool) -> tuple[Tensor, Tensor | None] | None:
    """A :class:`~kbmap_torch.TensorTrainKBMap`'s small-batch path: ``theta (B, d)`` through
    :class:`TTNumpyKinematics` when :func:`numpy_route` allows (every parameter counted),
    else ``None`` (the torch path, which also raises the errors of invalid input)."""
    params = model._objs() if torch.is_grad_enabled() else ()
    if not numpy_route(theta, model.left, model.n_joints, params):
        return None
    nk = model.numpy_kinematics()
    if nk is None:
        return None
    th = theta.detach().numpy()
    if model.validate and not nk.valid(th):
        return None
    value, jac = nk.evaluate(th, jacobian)
    return torch.from_numpy(value), (None if jac is None else torch.from_numpy(jac))
