r"""The inference fast path of a dense KB-Map at small batches: the few-kernel contraction in numpy.

At ``B ≲ 32`` a ``KBMapLayer`` evaluation is dispatch-bound: its arithmetic (one
``(B, 81) @ (81, 324)`` GEMM and a ``(27, 12)`` contraction for 7 joints) is tiny, but each of
the ~25 torch operators of the few-kernel path (``layer.py``) pays a fixed dispatch cost
whatever its size, and autograd bookkeeping comes on top; a numpy operator's is smaller
(``scripts/bench_core.py`` measures the B = 1 rows, docs/benchmarks.md).
So when no autograd graph is needed (grad mode off, or neither ``theta`` nor the control net
requires grad), on the CPU, outside ``torch.compile`` / ``torch.func`` transforms / tensor
subclasses, :class:`KBMapLayer` runs the *same* contraction here, on numpy views of its
constants and of the control net, and returns torch tensors (``torch.from_numpy``, no copy):

    x     = (cos θ, sin θ) per revolute joint, (τ, τ²) per prismatic one        (B, 2d)
    T     = x W + b                   the table [φ (3), φ' (3), 1] of every joint (B, 7d)
    rows  = Π_f T[:, index[f]]        every Khatri-Rao row (value, derivatives)   (B, L)
    f     = F_B · (F_A @ G)           (B, out);   ∂f/∂θ_B = F_B' · (F_A @ G)
    ∂f/∂θ_A = F_B · (F_A' @ G)        (B, out, d) with the Jacobian

``W, b, index`` are the layer's ``_EvalConstants`` (one definition for both paths); the
computation runs in the module's dtype, as the torch path does (float32 stays float32).
Cost: ~12 numpy calls for the value, ~20 with the Jacobian, whatever ``d``; the ``@ G``
product runs in numpy below OpenBLAS's single-thread limit (``2^18`` multiply-adds: the value
up to ``B = 9`` and the Jacobian at ``B = 1`` for 7 joints), else through torch; at ``B = 1``
the contractions are plain 2-D products (cheaper than a stacked matmul of one matrix).

Freshness: the control net is read through a numpy view sharing its memory, re-taken when the
parameter's storage (``data_ptr``) or strides change; nothing derived from its values is
cached, so every write (in place, ``load_state_dict``, an optimiser step, even through
``.data``, which bumps no version counter) is seen at once. For the same reason the
Jacobian's group-A rows use ``F_B · ([F_A'] @ G)`` (one GEMM with the value rows) rather than
the torch path's ``F_A' · (F_B @ Gᵀ)``, which would need a transposed copy of ``G``. Tested against the torch path
(``tests/test_small_paths.py``) in float32 and float64, revolute and prismatic, B = 1 and more.

:meth:`SmallEvaluator.evaluate_one` is the same contraction for one row with its Jacobian,
returning a 1-D value and the transposed Jacobian ``(d, out)`` in ~15 numpy calls (the
Khatri-Rao rows by one ``multiply.reduce``, 2-D ``dot`` products): the IK's tracking loop
calls it once per iteration (``tests/test_tracking_step.py``).
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from typing import Any

import numpy as np
import torch
from torch import Tensor

__all__ = [
    "NUMPY_GEMM_MACS",
    "SMALL_NUMPY_BATCH",
    "BoundSmallEvaluator",
    "SmallEvaluator",
    "numpy_eligible",
]

# Batches up to this size (and at least one row) take the numpy path: above it the GEMM's
# arithmetic, not dispatch, dominates and torch's kernels win (measured: scripts/bench_core.py).
SMALL_NUMPY_BATCH = 32

# OpenBLAS (numpy's BLAS) runs a GEMM on one thread below 65536 · 4 multiply-adds
# (``SMP_THRESHOLD_MIN · GEMM_MULTITHREAD_THRESHOLD`` in its gemm interface); such a product
# is cheaper in numpy than through torch (``from_numpy`` + ``mm`` + ``numpy``; the numpy path's
# latency: docs/benchmarks.md, Throughput and latency, B = 1 and 10).
# Larger ones go through torch, whose GEMM follows ``torch.set_num_threads``.
NUMPY_GEMM_MACS = 65536 * 4

_is_wrapped = getattr(getattr(torch._C, "_functorch", None), "is_functorch_wrapped_tensor", None)


def is_functorch_wrapped(t: Tensor) -> bool:
    """Whether ``t`` is a ``torch.func`` transform's wrapper (vmap, grad, jacrev, ...)."""
    return _is_wrapped is not None and bool(_is_wrapped(t))


def numpy_eligible(theta: Any, net: Tensor, d: int) -> bool:
    """Whether ``theta`` may take the numpy path of a module with control net ``net``: a plain
    CPU tensor ``(B, d)`` of the net's dtype, ``1 ≤ B ≤ SMALL_NUMPY_BATCH``, no autograd graph
    to record, not under ``torch.compile`` or a ``torch.func`` transform."""
    # (cheapest tests first: this runs on every small call)
    if type(theta) is not Tensor or theta.dim() != 2:
        return False
    b, dd = theta.shape
    if not (0 < b <= SMALL_NUMPY_BATCH) or dd != d:
        return False
    if theta.dtype != net.dtype or not (theta.is_cpu and net.is_cpu):
        return False
    if torch.is_grad_enabled() and (theta.requires_grad or net.requires_grad):
        return False
    if theta.is_neg() or torch.compiler.is_compiling() or torch.jit.is_tracing():
        return False
    return not is_functorch_wrapped(theta)


class SmallEvaluator:
    """numpy views of one ``_EvalConstants`` (one dtype) and the evaluation on them.

    Args:
        consts: the layer's ``_EvalConstants`` on the CPU in the module's dtype.
        out_features: outputs per sample.
        prismatic_columns: indices of the prismatic joints.
        valid_low, valid_high: ``(d_p,)`` the range a prismatic input must lie in (the torch
            path's validation); an input outside it, or a non-finite one, is left to the torch
            path, which raises the error.
    """

    def __init__(
        self,
        consts: Any,
        out_features: int,
        prismatic_columns: list[int],
        valid_low: Tensor,
        valid_high: Tensor,
    ) -> None:
        def arr(t: Tensor) -> np.ndarray:
            return t.detach().cpu().numpy().copy()

        self.all_revolute: bool = consts.all_revolute
        self.weight_t = np.ascontiguousarray(arr(consts.weight).T)  # (7d, 2d)
        self.bias_col = arr(consts.bias)[:, None]  # (7d, 1)
        self.bias = self.bias_col[:, 0]  # (7d,)
        self.low = arr(consts.low)
        self.scale = arr(consts.scale)
        self.revolute = arr(consts.revolute)
        self.na, self.nb, self.da, self.db = consts.na, consts.nb, consts.da, consts.db
        nf = consts.n_factors
        self.index_val = arr(consts.index_val).reshape(nf, -1)
        self.index_jac = arr(consts.index_jac).reshape(nf, -1)
        self.rev_cols = np.flatnonzero(self.revolute)  # (revolute joints, for evaluate_one)
        self.out = out_features
        self.pri = list(prismatic_columns)
        self.valid_low = arr(valid_low)
        self.valid_high = arr(valid_high)
        self.dtype = self.weight_t.dtype
        self._net_key: tuple[int, tuple[int, ...]] | None = None
        self._g: Tensor | None = None  # (N_a, N_b · out), a view of the parameter
        self._g_np: np.ndarray | None = None  # the same memory as a numpy array

    def valid(self, th: np.ndarray) -> bool:
        """Finite, and the prismatic joints within the validation range (else: torch path)."""
        if not np.isfinite(th).all():
            return False
        if self.pri:
            u = th[:, self.pri]
            return bool(((u >= self.valid_low) & (u <= self.valid_high)).all())
        return True

    def _net(self, net: Tensor) -> Tensor:
        """``G`` as a detached ``(N_a, N_b · out)`` view sharing the parameter's memory (so every
        write is seen, also through ``.data``), re-taken when its storage or strides change."""
        key = (net.data_ptr(), net.stride())
        if self._net_key != key or self._g is None:
            self._g = net.detach().view(self.na, self.nb * self.out)
            self._g_np = self._g.numpy()
            self._net_key = key
        return self._g

    def _gemm(self, a: np.ndarray, g: Tensor) -> np.ndarray:
        """``a (M, N_a) @ G``: in numpy below OpenBLAS's threading threshold (one thread, no
        torch round trip), else by torch, whose GEMM follows ``torch.set_num_threads`` (numpy's
        OpenBLAS would start its own threads, which stall on a busy machine)."""
        g_np = self._g_np
        if g_np is not None and a.shape[0] * a.shape[1] * g_np.shape[1] < NUMPY_GEMM_MACS:
            return a @ g_np
        return torch.mm(torch.from_numpy(np.ascontiguousarray(a)), g).numpy()

    def g_array(self, net: Tensor) -> np.ndarray:
        """``G`` as a numpy ``(N_a, N_b · out)`` view of ``net``'s memory (see :meth:`_net`);
        valid while the parameter's storage is (take it again for every solve)."""
        self._net(net)
        assert self._g_np is not None
        return self._g_np

    def evaluate_one(self, th: np.ndarray, g_np: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """:meth:`evaluate` with the Jacobian for one row ``th (d,)``: value ``(out,)`` and the
        *transposed* Jacobian ``(d, out)``, in the fewest numpy calls (~15; the IK's tracking
        loop calls it once per iteration). ``g_np``: :meth:`g_array`. Same products as
        :meth:`evaluate` at ``B = 1`` (the GEMM by torch above ``NUMPY_GEMM_MACS``, as there)."""
        d = th.shape[0]
        x = np.empty((d, 2), dtype=self.dtype)  # (cos, sin) per revolute joint, (τ, τ²) else
        if self.all_revolute:
            np.cos(th, out=x[:, 0])
            np.sin(th, out=x[:, 1])
        else:
            tau = (th - self.low) * self.scale
            x[:, 0] = tau
            x[:, 1] = tau * tau
            rc = self.rev_cols
            x[rc, 0] = np.cos(th[rc])
            x[rc, 1] = np.sin(th[rc])
        table = self.weight_t @ x.reshape(2 * d)  # (7d,)
        table += self.bias
        # the Khatri-Rao rows: the product over the factors, in order (a reduction over the
        # outer axis multiplies row after row, as the loop of evaluate does)
        rows = np.multiply.reduce(table.take(self.index_jac), axis=0)  # (L,)
        na, nb, out, da = self.na, self.nb, self.out, self.da
        off = (1 + da) * na
        a = rows[:off].reshape(1 + da, na)
        if a.size * g_np.shape[1] < NUMPY_GEMM_MACS:
            t_all = (a @ g_np).reshape(1 + da, nb, out)
        else:  # a large model: torch's GEMM (follows set_num_threads)
            t_all = torch.mm(torch.from_numpy(a), torch.from_numpy(g_np)).numpy()
            t_all = t_all.reshape(1 + da, nb, out)
        rows_b = rows[off:].reshape(1 + self.db, nb)
        vb1 = rows_b @ t_all[0]  # (1 + d_b, out): value, then group-B derivatives
        jac_t = np.empty((d, out), dtype=vb1.dtype)
        jac_t[:da] = rows_b[0] @ t_all[1:]  # F_B · (F_A' @ G): (d_a, out)
        jac_t[da:] = vb1[1:]
        return vb1[0], jac_t

    def evaluate(
        self, th: np.ndarray, net: Tensor, with_jacobian: bool
    ) -> tuple[np.ndarray, np.ndarray | None]:
        """``th (B, d)`` (the module's dtype) -> value ``(B, out)``, Jacobian ``(B, out, d)``."""
        bsz, d = th.shape
        # Feature-major (rows, B), as the torch path: the gather copies whole rows of length B.
        th_t = th.T
        if self.all_revolute:
            x_t = np.empty((d, 2, bsz), dtype=self.dtype)
            np.cos(th_t, out=x_t[:, 0])
            np.sin(th_t, out=x_t[:, 1])
        else:
            tau = (th_t - self.low[:, None]) * self.scale[:, None]
            rev = self.revolute[:, None]
            x_t = np.stack(
                [np.where(rev, np.cos(th_t), tau), np.where(rev, np.sin(th_t), tau * tau)], axis=1
            )
        table_t = self.weight_t @ x_t.reshape(2 * d, bsz)  # (7d, B)
        table_t += self.bias_col
        idx = self.index_jac if with_jacobian else self.index_val
        factors = table_t.take(idx, axis=0)  # (n_factors, L, B)
        rows_t = factors[0] * factors[1] if len(factors) > 1 else factors[0].copy()
        for f in factors[2:]:
            rows_t *= f
        rows = rows_t.T  # (B, L)
        g = self._net(net)
        na, nb, out = self.na, self.nb, self.out
        if not with_jacobian:
            ta = self._gemm(rows[:, :na], g)
            if bsz == 1:  # plain 2-D products (cheaper than a batched matmul)
                return rows[:, na : na + nb] @ ta.reshape(nb, out), None
            return (rows[:, None, na : na + nb] @ ta.reshape(bsz, nb, out))[:, 0], None
        da, db = self.da, self.db
        off = (1 + da) * na
        # One GEMM for group A's value and derivative rows: [F_A; F_A'] @ G -> (B, 1 + d_a, N_b, out)
        # (no transposed copy of G, so nothing to keep in sync with the parameter).
        t_all = self._gemm(rows[:, :off].reshape(bsz * (1 + da), na), g)
        t_all = t_all.reshape(bsz, 1 + da, nb, out)
        rows_b = rows[:, off:].reshape(bsz, 1 + db, nb)
        if bsz == 1:
            vb1 = rows_b[0] @ t_all[0, 0]  # (1 + d_b, out): value, then group-B derivatives
            jac1 = np.empty((d, out), dtype=vb1.dtype)
            jac1[:da] = rows_b[0, 0] @ t_all[0, 1:]  # F_B · (F_A' @ G): (d_a, out)
            jac1[da:] = vb1[1:]
            return vb1[None, 0], jac1.T[None]
        vb = rows_b @ t_all[:, 0]  # (B, 1 + d_b, out): value, then group-B derivatives
        jac_a = (rows_b[:, None, :1] @ t_all[:, 1:])[:, :, 0]  # F_B · (F_A' @ G): (B, d_a, out)
        jac = np.concatenate([jac_a, vb[:, 1:]], axis=1).transpose(0, 2, 1)
        return vb[:, 0], jac


class BoundSmallEvaluator:
    """A :class:`SmallEvaluator` bound to one control net: the ``NumpyKinematics`` capability
    of :class:`~kbmap_torch.KBMapLayer` (``kbmap_torch.ik.NumpyKinematics``; returned by
    ``KBMapLayer.numpy_kinematics()``). ``G`` is read through a numpy view of the parameter's
    memory, so in-place writes are seen; take a new one after the storage changes (``.to``).

    Attributes:
        dtype, n_joints, out_features: the model's (``q`` and outputs live in ``dtype``).
        snapshot_key: the ``(N_a, N_b · out)`` control-net view; its bits determine every
            output (the IK's tracking memo compares it with a copy).
    """

    __slots__ = ("_ev", "_net", "dtype", "evaluate_one", "n_joints", "out_features", "snapshot_key")

    def __init__(self, ev: SmallEvaluator, net: Tensor, n_joints: int) -> None:
        self._ev, self._net = ev, net
        self.dtype: np.dtype[Any] = ev.dtype
        self.n_joints, self.out_features = n_joints, ev.out
        self.snapshot_key: np.ndarray = ev.g_array(net)
        # ``q (d,)`` -> value ``(out,)``, transposed Jacobian ``(d, out)``: the evaluator's
        # own method bound to G (the tracking loop's call: no Python frame in between)
        self.evaluate_one: Callable[[np.ndarray], tuple[np.ndarray, np.ndarray]] = (
            functools.partial(ev.evaluate_one, g_np=self.snapshot_key)
        )

    def valid(self, q: np.ndarray) -> bool:
        """``q (B, d)`` finite and the prismatic joints within the validation range."""
        return self._ev.valid(q)

    def evaluate(self, q: np.ndarray, jacobian: bool) -> tuple[np.ndarray, np.ndarray | None]:
        """``q (B, d)`` -> value ``(B, out)``, Jacobian ``(B, out, d)`` or ``None``."""
        return self._ev.evaluate(q, self._net, jacobian)
