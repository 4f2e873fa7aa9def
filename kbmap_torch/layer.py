"""``KBMapLayer``: a Kinematic Bézier Map as a PyTorch module.

The control net ``G`` (paper eq. 6, shape ``(3^d_r · n_p^d_p, out_features)``) is the module's
only parameter. The model is ``f(θ) = Σ_i w_i(θ) G_i`` with ``w_i(θ) = Π_k φ_{i_k}(θ_k)``
(MATH.md §1), the per-joint vectors ``φ`` coming from :mod:`kbmap_torch.basis`. Control points
are enumerated in C order over ``(n_1, ..., n_d)``: joint 1 is the most significant index.

Evaluation never builds the dense ``(B, num_control_points)`` feature matrix: the joints are
split into two groups A = joints ``[0, d_a)`` and B = ``[d_a, d)``, each group's Khatri-Rao
product is formed (``(B, N_a)`` and ``(B, N_b)``), and

    f(θ) = Σ_j F_B[b, j] · (F_A @ G.view(N_a, N_b · out))[b, j, :]

is one GEMM plus a small contraction. The Jacobian (Appendix IV: replace ``φ_k`` by ``φ_k'``)
reuses the same GEMM with the derivative rows stacked beside the value row.

Evaluation paths (all tested against the literal :meth:`KBMapLayer._contract_reference`, the
dense features and ``torch.func.jacrev`` in float64):

* *numpy* (B ≤ 32 on the CPU when no autograd graph is needed, outside ``torch.compile`` /
  ``torch.func``): the few-kernel contraction below on numpy views of the same constants and
  of the control net (:mod:`kbmap_torch._small_eval`; a numpy call costs a fraction of a torch
  operator's dispatch), returned as torch tensors.
* *few-kernel* (forward at B ≤ 2048, Jacobian at B ≤ 512 or d < 6): every joint's ``φ`` and
  ``φ'`` are affine in ``(cos θ, sin θ)`` (prismatic: ``(τ, τ²)``), so one ``addmm`` gives a
  table of all of them and one gather + product gives every Khatri-Rao row; then two GEMMs and
  two ``bmm``. About 10 kernels for the value, 14 with the Jacobian, whatever ``d``: small
  batches are dispatch-bound, so the kernel count is the cost.
* *block* (Jacobian at B > 512, d ≥ 6): per block of ≤ 3 joints one GEMM with an inner
  dimension ≥ 81 (the split above has one with K = 27 for d = 7, ~2x below peak) and the
  block's derivative rows, in chunks of 1024 samples; see :meth:`KBMapLayer._contract_blocks`.
  Its floor is the GEMMs: 3 forward GEMMs (d = 7) at ~110 GFLOP/s float32 on one core.
* *low-rank* (Jacobian at B > 512, forward at B > 2048, when no autograd graph is recorded, outside
  ``torch.compile`` / ``torch.func``): if ``G (N_a, N_b · out)`` equals ``U_r V_r`` up to the
  unit round-off of the module's dtype (float64 range finder + SVD, cached per net; see
  :meth:`KBMapLayer._lowrank_factors`) and ``r`` is small enough to be cheaper, the value and
  Jacobian are contracted through the factors (:meth:`KBMapLayer._contract_lowrank`). Value:
  per sample ``s = U_rᵀ F_A``, ``M = V_r F_B`` (two GEMMs), then ``r`` multiply-adds. Jacobian
  (:meth:`KBMapLayer._lowrank_jacobian`): the last joint of group A is summed out of the
  output of one GEMM with ``U_r`` (so group A needs the Khatri-Rao rows of ``d_a - 1`` joints
  only), giving ``s`` and its ``d_a`` derivatives ``S``; then ``M = V_r F_B`` and
  ``T = sᵀ V_r`` (GEMMs with a constant operand) and, per sample, ``[f; ∂f/∂θ_A] = S M`` and
  ``∂f/∂θ_B = F_B'ᵀ T`` (one batched product with a block-diagonal left operand): 15 k MACs
  per sample for d = 7, 12 outputs, r = 12 (20 k when every derivative row is contracted
  with ``V_r``). A float32 model of a rigid chain fitted from exact data qualifies (rank ≤ 12 for a full pose);
  full-rank nets never do. Its gain over the block path and pytorch-kinematics' Jacobian is
  measured by ``scripts/bench_core.py`` (docs/benchmarks.md).
* *literal* (forward at B > 2048): :meth:`KBMapLayer._contract_reference` itself, measured
  faster than the few-kernel gather for large value-only batches.

A 2-D input of the module's dtype skips conversion; its finiteness is checked by one reduction.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import torch
from torch import Tensor, nn

from . import basis as _basis
from ._batch import (
    as_float_tensor,
    check_finite,
    check_last_dim,
    check_memory,
    flatten,
    unflatten,
    validate_finite,
)
from ._joints import HALF_DTYPES, check_module_dtype
from ._joints import JointLayoutMixin as JointLayoutMixin
from ._joints import parse_joint_types as parse_joint_types
from ._model_file import read_model_file, write_model_file
from ._small_eval import (
    BoundSmallEvaluator,
    SmallEvaluator,
    is_functorch_wrapped,
    numpy_eligible,
)
from .fit import FitReport, solve_least_squares
from .pose import POSE_FEATURES, features_to_pose

if TYPE_CHECKING:  # pragma: no cover
    from os import PathLike

__all__ = ["JointLayoutMixin", "KBMapLayer", "parse_joint_types"]

# Largest condition number of the Bézier change of basis M_α accepted: the features lose about
# log10(cond) digits (cond ≈ 4.2 / α² for small α; α = 1e-8 gives NaN).
_MAX_BASIS_COND = 1e6
# A prismatic range is refused when its bounds are this many widths from zero (τ = (u - lo) /
# (hi - lo) would lose the digits), and a forward input when it lies this many widths outside.
_MAX_RANGE_OFFSET = 1e6
_MAX_EXTRAPOLATION = 1e6


def _khatri_rao(factors: Sequence[Tensor]) -> Tensor:
    """Row-wise Kronecker product: ``[(..., n_1), (..., n_2), ...] -> (..., n_1 · n_2 · ...)``.

    The first factor is the most significant index. Extra dims between batch and the last dim
    broadcast (used to stack value and derivative rows).
    """
    out = factors[0]
    for f in factors[1:]:
        out = (out[..., :, None] * f[..., None, :]).flatten(-2)
    return out


# Jacobian batches up to this size take the few-kernel path (one gather for every Khatri-Rao row);
# larger ones the block path (large-K GEMMs, chunked), see `KBMapLayer._contract`. Measured
# (iiwa14 pose model, float32, 1 thread): block/few-kernel time 1.2 at B = 256, 0.53 at 1024.
_SMALL_BATCH = 512
# Value-only batches above this size take the literal contraction (measured faster there).
_SMALL_FORWARD = 2048
# The block path aims at GEMMs with an inner dimension of at least this many control points.
_BLOCK_MIN_K = 81
# Samples per chunk of the block path (intermediates cache resident; measured at B = 10 000).
_BLOCK_CHUNK = 1024
# Samples per chunk of the low-rank path's value. Measured at B = 10 000 (panda pose, float32,
# 1 thread, shared machine, load 3.5-7; then the value and Jacobian shared it): 1024 and 2048
# within 10 % of each other, 512 up to 24 % and 256 up to 1.8x slower, 3334 and 10 000 15-40 %
# slower.
_LOWRANK_CHUNK = 1024
# Chunk and sub-chunk of the low-rank Jacobian: the Khatri-Rao rows and the sum over joint
# d_a - 1 run per chunk (fewer, larger element-wise kernels), the GEMMs for M = V_r F_B and
# T = sᵀ V_r (r · out and N_b · out floats per sample) and the batched product per sub-chunk,
# so they stay in cache. Measured (panda pose, float32, B = 10 000, 1 thread, CPU time,
# medians of 21 interleaved runs in one process, load 3.5): chunk/sub 2048/256 13.2 ms,
# 2048/128 14.5, 4096/256 16.5, 1024/256 16.1, 2048/512 14.6 (two products and copies into
# the outputs instead of one product in place: 15.0-17.2 at 2048/512, 16.2-17.2 at 1024/256).
_LOWRANK_JAC_CHUNK = 2048
_LOWRANK_SUB = 256
# Blocks with at most this many control points are finished by fused multiply-adds, not bmm.
# The low-rank path is taken when its rank r satisfies r * _LOWRANK_COST(per sample) < this
# share of the block path's GEMM work (see `KBMapLayer._lowrank_factors`).
_LOWRANK_MAX_SHARE = 1.0
_FMA_MAX_ND = 9
_TABLE_COLS = 7  # per joint: φ (3, zero-padded), φ' (3), 1
_ONE = 6  # flat table position of a constant 1 (joint 0's last column)


@dataclass(frozen=True)
class _EvalConstants:
    """Constants of the fast evaluation paths in one dtype/device (derived from the config)."""

    all_revolute: bool
    weight: Tensor  # (2d, 7d) block-diagonal: x = (x1, x2) per joint -> table row
    bias: Tensor  # (7d,)
    low: Tensor  # (d,) prismatic τ = (u - low) · scale (0 / 1 for revolute joints)
    scale: Tensor  # (d,)
    revolute: Tensor  # (d,) bool
    da: int
    db: int
    na: int
    nb: int
    n_factors: int
    index_val: Tensor  # flat gather index (n_factors · (N_a + N_b),)
    index_jac: Tensor  # (n_factors · ((1 + d_a) N_a + (1 + d_b) N_b),)
    blocks: tuple[tuple[int, int], ...] | None  # joint blocks [lo, hi) of the block path
    block_index: tuple[Tensor, ...]  # per block: gather index of [F_D; F_D'] rows

    @staticmethod
    def rows(sizes: Sequence[int], lo: int, hi: int, n_factors: int, derivatives: bool) -> Tensor:
        """Gather index ``(n_factors, (1 + [hi - lo]) · N_g)`` of the Khatri-Rao rows of joints
        ``[lo, hi)`` (C order): the value row, then (if asked) one row per joint with ``φ'``."""
        multi = list(itertools.product(*(range(n) for n in sizes[lo:hi])))
        n_rows = 1 + (hi - lo if derivatives else 0)
        idx = torch.full((n_factors, n_rows, len(multi)), _ONE, dtype=torch.long)
        for col, m in enumerate(multi):
            for f, i in enumerate(m):
                k = lo + f
                idx[f, :, col] = _TABLE_COLS * k + i
                if derivatives:
                    idx[f, 1 + f, col] = _TABLE_COLS * k + 3 + i
        return idx.reshape(n_factors, -1)

    @classmethod
    def build(cls, layer: KBMapLayer, dtype: torch.dtype, device: torch.device) -> _EvalConstants:
        d, sizes = layer.n_joints, layer.sizes
        m = _basis.revolute_matrix(layer.basis, layer.alpha, torch.float64)
        f64 = torch.float64
        weight = torch.zeros(2 * d, _TABLE_COLS * d, dtype=f64)
        bias = torch.zeros(_TABLE_COLS * d, dtype=f64)
        low = torch.zeros(d, dtype=f64)
        scale = torch.ones(d, dtype=f64)
        limits = dict(zip(layer._pri, layer.prismatic_limits, strict=True))
        for k in range(d):
            c = _TABLE_COLS * k
            if k in limits:  # φ = m0 + τ m1 + τ² m2, φ' = (m1 + 2τ m2) / (hi - lo)
                lo, hi = limits[k]
                low[k], scale[k] = lo, 1.0 / (hi - lo)
                if layer.prismatic == "affine":
                    cols = torch.tensor([[1.0, 0, 0], [-1.0, 1, 0], [0.0, 0, 0]], dtype=f64)
                else:
                    cols = torch.tensor([[1.0, 0, 0], [-2.0, 2, 0], [1.0, -2, 1]], dtype=f64)
                m0, m1, m2 = cols
                bias[c + 3 : c + 6] = m1 * scale[k]
                weight[2 * k, c + 3 : c + 6] = 2.0 * m2 * scale[k]
            else:  # φ = m0 + cos m1 + sin m2, φ' = -sin m1 + cos m2
                m0, m1, m2 = m.T
                weight[2 * k, c + 3 : c + 6] = m2
                weight[2 * k + 1, c + 3 : c + 6] = -m1
            bias[c : c + 3] = m0
            weight[2 * k, c : c + 3] = m1
            weight[2 * k + 1, c : c + 3] = m2
            bias[c + 6] = 1.0
        split = layer._split
        da, db = split, d - split
        nf = max(da, db, 1)
        val = [cls.rows(sizes, 0, split, nf, False), cls.rows(sizes, split, d, nf, False)]
        jac = [cls.rows(sizes, 0, split, nf, True), cls.rows(sizes, split, d, nf, True)]
        n = math.prod(sizes)
        blocks: tuple[tuple[int, int], ...] | None = None
        if d >= 6:
            # Block size s: the GEMM of each block has K = N / N_D >= _BLOCK_MIN_K; s <= 3.
            s = max(1, min(3, int(math.log(max(n / _BLOCK_MIN_K, 1.0), 3) + 1e-9)))
            nb_blocks = -(-d // s)
            base, extra = divmod(d, nb_blocks)
            edges = [0]
            for i in range(nb_blocks):
                edges.append(edges[-1] + base + (1 if i < extra else 0))
            blocks = tuple(zip(edges[:-1], edges[1:], strict=True))
        block_index = tuple(
            cls.rows(sizes, lo, hi, hi - lo, True).reshape(-1).to(device) for lo, hi in blocks or ()
        )
        return cls(
            all_revolute=not layer._pri,
            weight=weight.to(dtype=dtype, device=device),
            bias=bias.to(dtype=dtype, device=device),
            low=low.to(dtype=dtype, device=device),
            scale=scale.to(dtype=dtype, device=device),
            revolute=torch.tensor(
                [t == "revolute" for t in layer.joint_types], dtype=torch.bool, device=device
            ),
            da=da,
            db=db,
            na=math.prod(sizes[:split]),
            nb=math.prod(sizes[split:]),
            n_factors=nf,
            index_val=torch.cat(val, dim=1).reshape(-1).to(device),
            index_jac=torch.cat(jac, dim=1).reshape(-1).to(device),
            blocks=blocks,
            block_index=block_index,
        )


def _kr_t(a: Tensor, b: Tensor) -> Tensor:
    """Khatri-Rao product in feature-major layout: ``a (n_a, B), b (n_b, B) -> (n_a · n_b, B)``."""
    return (a[:, None, :] * b[None, :, :]).reshape(-1, a.shape[-1])


class KBMapLayer(JointLayoutMixin, nn.Module):
    r"""A Kinematic Bézier Map ``f(θ; G)`` (Ulbrich et al., eq. 3) as an ``nn.Module``.

    Args:
        joint_types: a string such as ``"RRPRRR"`` or a sequence of ``"revolute"``/
            ``"prismatic"`` (``"continuous"`` counts as revolute), one per joint, in chain order.
        out_features: outputs per sample: 3 for a position model, 12 for a full-pose model
            (``[x, y, z, R00, ..., R22]``, see :mod:`kbmap_torch.pose`), anything else for a
            custom output.
        basis: revolute basis, ``"spline"`` (Appendix III, default) or ``"bezier"`` (eq. 2-4).
        alpha: the Bézier form's angle α in (0, π) (γ = cos α); ignored by the spline.
        prismatic_limits: ``(low, high)`` per prismatic joint (a sequence of pairs in chain
            order, a ``(d_p, 2)`` array, or a mapping ``joint index -> (low, high)``); mapped to
            τ ∈ [0, 1]. Default ``(0, 1)``.
        prismatic: ``"affine"`` (2 control points per prismatic joint, ``3^d_r · 2^d_p`` in all)
            or ``"quadratic"`` (degree 2 with equal weights, ``3^d``).
        dtype: the module's floating dtype (default: ``torch.get_default_dtype()``); float32
            or float64 (float16/bfloat16 are refused, here and in ``.to()``).
        device: where the parameter and buffers live (default: the current default device),
            as for ``nn.Linear``; ``"meta"`` gives a shapes-only module.
        validate: check every ``theta`` for NaN/inf (and prismatic values absurdly far outside
            their limits) in ``forward``/``jacobian``/``pose``, raising ``ValueError``. The
            check reads one flag back to the host per call; ``validate=False`` (or setting the
            attribute later) skips it: no host synchronisation, so CUDA-graph capture works,
            and NaN in gives NaN out. Eager and ``torch.compile``-d code behave the same either
            way (compiled code runs the check outside the graph). Under ``torch.func``
            transforms (``vmap``, ``jacrev``) and ``torch.export`` the check is skipped.

    Shapes: ``theta (..., n_joints) -> (..., out_features)``; any leading batch dims; theta of
    any floating dtype is cast to the module's dtype; revolute angles outside [-π, π] wrap.

    The layout (:meth:`get_config`) travels in the state dict (``get_extra_state``):
    ``load_state_dict`` refuses a state of another layout with a ``ValueError``.

    Memory: the control net has ``3^d_r · n_p^d_p · out_features`` entries; a layout needing
    more than :func:`kbmap_torch._batch.memory_limit` (1 GiB by default) is refused before
    anything is allocated (use :class:`~kbmap_torch.tensor_train.TensorTrainKBMap`).
    """

    control_net: nn.Parameter
    basis_matrix: Tensor
    prismatic_low: Tensor
    prismatic_high: Tensor

    def __init__(
        self,
        joint_types: str | Sequence[str],
        out_features: int = 3,
        *,
        basis: str = "spline",
        alpha: float = math.pi / 3,
        prismatic_limits: Any = None,
        prismatic: str = "affine",
        dtype: torch.dtype | None = None,
        device: torch.device | str | None = None,
        validate: bool = True,
    ) -> None:
        super().__init__()
        self.joint_types: tuple[str, ...] = parse_joint_types(joint_types)
        if not isinstance(out_features, int) or isinstance(out_features, bool) or out_features < 1:
            raise ValueError(f"out_features must be a positive int, got {out_features!r}")
        if basis not in _basis.REVOLUTE_BASES:
            raise ValueError(f"unknown basis {basis!r}; expected one of {_basis.REVOLUTE_BASES}")
        if prismatic not in _basis.PRISMATIC_FORMS:
            raise ValueError(
                f"unknown prismatic form {prismatic!r}; expected one of {_basis.PRISMATIC_FORMS}"
            )
        alpha = float(alpha)
        if not (0.0 < alpha < math.pi):
            raise ValueError(f"alpha must lie in (0, pi), got {alpha}")
        if basis == "bezier":
            m_alpha = _basis.bezier_matrix(alpha, torch.float64).cpu()
            finite = bool(torch.isfinite(m_alpha).all())
            cond = float(torch.linalg.cond(m_alpha)) if finite else math.inf
            if not cond <= _MAX_BASIS_COND:
                raise ValueError(
                    f"alpha={alpha:.6g}: the Bézier basis matrix has condition number "
                    f"{cond:.3g} (> {_MAX_BASIS_COND:.0e}): the features would lose their "
                    "precision (NaN for alpha near 0 or pi); use alpha in about [0.002, 3.139] "
                    "(the paper: pi/3 to 2 pi/3) or basis='spline'"
                )
        dtype = dtype if dtype is not None else torch.get_default_dtype()
        check_module_dtype(dtype, "KBMapLayer")
        if not isinstance(validate, bool):
            raise ValueError(f"validate must be a bool, got {validate!r}")
        self.validate = validate
        self.out_features = out_features
        self.basis = basis
        self.alpha = alpha
        self.prismatic = prismatic
        self._rev = [k for k, t in enumerate(self.joint_types) if t == "revolute"]
        self._pri = [k for k, t in enumerate(self.joint_types) if t == "prismatic"]
        self.prismatic_limits: tuple[tuple[float, float], ...] = self._parse_limits(
            prismatic_limits
        )
        n_p = 2 if prismatic == "affine" else 3
        self._exact_cache: dict[tuple[torch.dtype, torch.device], tuple[Tensor, ...]] = {}
        self._eval_cache: dict[tuple[torch.dtype, torch.device], _EvalConstants] = {}
        self._numpy_cache: dict[torch.dtype, SmallEvaluator] = {}
        # (copy of the control net, its factors or None): see _lowrank_factors
        self._lowrank_cache: tuple[Tensor, tuple[Tensor, Tensor] | None] | None = None
        self.sizes: tuple[int, ...] = tuple(3 if t == "revolute" else n_p for t in self.joint_types)
        n_ctrl = math.prod(self.sizes)
        check_memory(
            n_ctrl * out_features,
            torch.empty(0, dtype=dtype).element_size(),
            f"KBMapLayer({self.joint_codes!r}, {out_features}): the ({n_ctrl}, {out_features}) "
            f"control net",
            "a dense KB-Map grows as 3^d; use TensorTrainKBMap (memory linear in the number "
            "of joints) for this many joints",
        )
        d = len(self.joint_types)
        self._split = (d + 1) // 2  # group A = joints [0, split): the larger half
        # Derived constants: buffers (they follow .to()/.cuda()) but not persistent, so a state
        # dict carries only the control net and cannot contradict the configuration (the layout
        # itself travels as extra state, see get_extra_state).
        kw: dict[str, Any] = {"dtype": dtype, "device": device}
        self.register_buffer("basis_matrix", torch.empty(3, 3, **kw), persistent=False)
        n_p = len(self._pri)
        self.register_buffer("prismatic_low", torch.empty(n_p, **kw), persistent=False)
        self.register_buffer("prismatic_high", torch.empty(n_p, **kw), persistent=False)
        self._reset_constants()
        self.control_net = nn.Parameter(torch.zeros(n_ctrl, out_features, **kw))

    # ------------------------------------------------------------------ configuration
    def _parse_limits(self, limits: Any) -> tuple[tuple[float, float], ...]:
        n = len(self._pri)
        what = "prismatic_limits: expected one (low, high) pair per prismatic joint"
        if limits is None:
            raw: list[Any] = [(0.0, 1.0)] * n
        elif isinstance(limits, Mapping):
            unknown = [k for k in limits if k not in self._pri]
            if unknown:
                raise ValueError(
                    f"prismatic_limits: joints {unknown} are not prismatic (prismatic: {self._pri})"
                )
            raw = [limits.get(k, (0.0, 1.0)) for k in self._pri]
        elif isinstance(limits, (str, bytes)):
            raise ValueError(f"{what}, got {limits!r}")
        else:
            try:
                arr = torch.as_tensor(limits, dtype=torch.float64)
            except (TypeError, ValueError, RuntimeError) as exc:
                raise ValueError(f"{what}, got {limits!r}") from exc
            if arr.numel() == 0:
                arr = arr.reshape(0, 2)
            if arr.dim() == 1 and arr.numel() == 2 * n:
                arr = arr.reshape(n, 2)  # a flat [lo, hi, lo, hi, ...]
            if arr.dim() != 2 or arr.shape[1] != 2:
                raise ValueError(f"{what} (shape ({n}, 2)), got shape {tuple(arr.shape)}")
            raw = arr.tolist()
        if len(raw) != n:
            raise ValueError(f"{what}: {n} pair(s), got {len(raw)}")
        out = []
        for k, pair in zip(self._pri, raw, strict=True):
            try:
                lo, hi = (float(v) for v in pair)
            except (TypeError, ValueError) as exc:
                raise ValueError(
                    f"prismatic_limits for joint {k}: expected (low, high), got {pair!r}"
                ) from exc
            if not (math.isfinite(lo) and math.isfinite(hi) and hi > lo):
                raise ValueError(
                    f"prismatic_limits for joint {k}: need finite low < high, got ({lo}, {hi})"
                )
            width = hi - lo
            if not math.isfinite(width) or max(abs(lo), abs(hi)) > _MAX_RANGE_OFFSET * width:
                raise ValueError(
                    f"prismatic_limits for joint {k}: ({lo:.6g}, {hi:.6g}) is unusable: the "
                    f"width {width:.3g} must be finite and at least 1e-6 of the bounds' "
                    "magnitude (the joint value is mapped to (u - low) / (high - low))"
                )
            out.append((lo, hi))
        return tuple(out)

    def _reset_constants(self) -> None:
        """(Re)derive the constant buffers exactly from the configuration in their dtype/device."""
        ref = self.basis_matrix
        self.basis_matrix = (
            _basis.revolute_matrix(self.basis, self.alpha, torch.float64)
            .to(ref.dtype)
            .to(ref.device)
        )
        lo = torch.tensor([a for a, _ in self.prismatic_limits], dtype=torch.float64)
        hi = torch.tensor([b for _, b in self.prismatic_limits], dtype=torch.float64)
        self.prismatic_low = lo.to(ref.dtype).to(ref.device)
        self.prismatic_high = hi.to(ref.dtype).to(ref.device)

    def _exact_constants(
        self, dtype: torch.dtype, device: torch.device
    ) -> tuple[Tensor, Tensor, Tensor]:
        """Basis matrix and prismatic limits derived from the configuration in ``dtype``."""
        key = (dtype, device)
        cached = self._exact_cache.get(key)
        if cached is None:
            m = _basis.revolute_matrix(self.basis, self.alpha, torch.float64)
            lo = torch.tensor([a for a, _ in self.prismatic_limits], dtype=torch.float64)
            hi = torch.tensor([b for _, b in self.prismatic_limits], dtype=torch.float64)
            cached = tuple(x.to(dtype=dtype, device=device) for x in (m, lo, hi))
            self._exact_cache[key] = cached
        return cached  # type: ignore[return-value]

    def _apply(self, fn: Any, recurse: bool = True) -> KBMapLayer:  # type: ignore[override]
        # Refuse a half-precision conversion before anything is converted (a probe tensor
        # tells where ``fn`` sends a floating tensor).
        probe = fn(torch.empty(0, dtype=self.control_net.dtype, device=self.control_net.device))
        if isinstance(probe, Tensor) and probe.dtype in HALF_DTYPES:
            check_module_dtype(probe.dtype, "KBMapLayer")
        # A dtype change (``.double()``) would otherwise keep float32-rounded basis constants.
        super()._apply(fn, recurse)
        if self.basis_matrix.is_floating_point():
            self._reset_constants()
        return self

    def get_config(self) -> dict[str, Any]:
        """The constructor arguments (JSON-compatible) that rebuild this layer's layout."""
        return {
            "joint_types": self.joint_codes,
            "out_features": self.out_features,
            "basis": self.basis,
            "alpha": self.alpha,
            "prismatic_limits": [list(p) for p in self.prismatic_limits],
            "prismatic": self.prismatic,
        }

    @property
    def num_control_points(self) -> int:
        """``3^d_r · 2^d_p`` (affine) or ``3^d`` (quadratic)."""
        return int(self.control_net.shape[0])

    @property
    def dtype(self) -> torch.dtype:
        return self.control_net.dtype

    @property
    def device(self) -> torch.device:
        return self.control_net.device

    def extra_repr(self) -> str:
        return (
            f"joint_types={self.joint_codes!r}, out_features={self.out_features}, basis={self.basis!r}"
            + (f", alpha={self.alpha:.6g}" if self.basis == "bezier" else "")
            + (
                f", prismatic={self.prismatic!r}, prismatic_limits={self.prismatic_limits}"
                if self._pri
                else ""
            )
            + f", num_control_points={self.num_control_points}"
        )

    # ------------------------------------------------------------------ constructors
    @classmethod
    def from_robot(cls, robot: Any, outputs: str = "position", **kwargs: Any) -> KBMapLayer:
        """A layer laid out for ``robot`` (a :class:`kbmap_torch.robots.Robot`).

        Joint types come from ``robot.joint_types`` (continuous counts as revolute) and the
        prismatic limits from ``robot.lower``/``robot.upper``. ``outputs`` is ``"position"``
        (3 outputs) or ``"pose"`` (12). Other keyword arguments go to the constructor.
        """
        if outputs not in ("position", "pose"):
            raise ValueError(f"outputs must be 'position' or 'pose', got {outputs!r}")
        types = tuple(robot.joint_types)
        if "prismatic_limits" not in kwargs:
            lo, hi = robot.lower, robot.upper
            kwargs["prismatic_limits"] = [
                (float(lo[k]), float(hi[k])) for k, t in enumerate(types) if t == "prismatic"
            ]
        return cls(types, 3 if outputs == "position" else POSE_FEATURES, **kwargs)

    # ------------------------------------------------------------------ evaluation
    def _prepare(self, theta: Any) -> tuple[Tensor, torch.Size]:
        net = self.control_net
        if (
            isinstance(theta, Tensor)
            and theta.dtype == net.dtype
            and theta.dim() == 2
            and theta.shape[1] == len(self.joint_types)
            and theta.device == net.device
        ):
            # Fast path (a 2-D tensor of the right dtype): no conversion; the validation (if on)
            # is one reduction and one host read-back (see _validate).
            if self.validate:
                self._validate(theta)
            return theta, theta.shape[:1]
        t = as_float_tensor(theta, "theta")
        check_last_dim(t, self.n_joints, "theta")
        if self.validate:
            self._validate(t)
        t = t.to(dtype=self.dtype, device=self.device)
        return flatten(t)

    def _validate(self, t: Tensor) -> None:
        """NaN/inf in ``theta``, and prismatic values more than 1e6 widths outside the limits
        (a quadratic basis would overflow): one fused reduction, one host read-back."""
        if not self._pri:
            validate_finite(t, "theta")
            return
        low, high = self.prismatic_low, self.prismatic_high
        width = high - low
        limits = ", ".join(f"({a:.6g}, {b:.6g})" for a, b in self.prismatic_limits)
        validate_finite(
            t,
            "theta",
            columns=self._pri,
            low=low - _MAX_EXTRAPOLATION * width,
            high=high + _MAX_EXTRAPOLATION * width,
            what=f"more than 1e6 widths outside the prismatic limits [{limits}]",
        )

    def _joint_bases(self, theta: Tensor, derivative: bool, exact: bool = False) -> list[Tensor]:
        """Per-joint vectors ``[(B, n_k)]``: the weights ``φ``, or ``dφ/dθ_k`` if ``derivative``."""
        phis, dphis = self._bases(theta, derivative, exact)
        return dphis if dphis is not None else phis

    def _bases(
        self, theta: Tensor, with_derivative: bool, exact: bool = False
    ) -> tuple[list[Tensor], list[Tensor] | None]:
        """Per-joint weight vectors ``[(B, n_k)]`` and, if asked, their derivatives ``dφ/dθ_k``.

        ``exact`` rebuilds the constants in ``theta``'s dtype from the configuration (used by
        float64 fitting of a float32 module).
        """
        if exact:
            m, lo, hi = self._exact_constants(theta.dtype, theta.device)
        else:
            m, lo, hi = self.basis_matrix, self.prismatic_low, self.prismatic_high
        d = self.n_joints
        phis: list[Tensor] = [theta] * d  # placeholders, all overwritten
        dphis: list[Tensor] = [theta] * d
        if self._rev:
            th = theta if len(self._rev) == d else theta[:, self._rev]
            c, s = torch.cos(th), torch.sin(th)
            mt = m.mT
            rev = torch.stack([torch.ones_like(c), c, s], dim=-1) @ mt  # (B, d_r, 3)
            drev = (
                torch.stack([torch.zeros_like(c), -s, c], dim=-1) @ mt if with_derivative else None
            )
            for j, k in enumerate(self._rev):
                phis[k] = rev[:, j]
                if drev is not None:
                    dphis[k] = drev[:, j]
        if self._pri:
            u = theta[:, self._pri]
            pri = _basis.prismatic_basis(u, lo, hi, self.prismatic)
            dpri = (
                _basis.prismatic_basis(u, lo, hi, self.prismatic, derivative=True)
                if with_derivative
                else None
            )
            for j, k in enumerate(self._pri):
                phis[k] = pri[:, j]
                if dpri is not None:
                    dphis[k] = dpri[:, j]
        return phis, (dphis if with_derivative else None)

    def features(self, theta: Tensor) -> Tensor:
        """The dense feature matrix ``W``: ``theta (..., n_joints) -> (..., num_control_points)``.

        ``forward(theta) == features(theta) @ control_net`` (the reference for the fast path;
        also what fitting uses). Memory grows as ``B · 3^d``: for evaluation use ``forward``.
        """
        t, batch = self._prepare(theta)
        check_memory(
            t.shape[0] * self.num_control_points,
            t.element_size(),
            f"features: the ({t.shape[0]}, {self.num_control_points}) feature matrix",
            "evaluate with forward(), which never builds it",
        )
        return unflatten(_khatri_rao(self._bases(t, False)[0]), batch)

    def _features_exact(
        self,
        theta: Any,
        dtype: torch.dtype = torch.float64,
        device: torch.device | None = None,
    ) -> Tensor:
        """``features`` computed in ``dtype`` on ``device`` (default: the module's) with
        exactly derived constants: ``(B, N)``."""
        t = as_float_tensor(theta, "theta")
        check_last_dim(t, self.n_joints, "theta")
        check_finite(t, "theta")
        dev = self.device if device is None else device
        t = t.to(dtype=dtype, device=dev).reshape(-1, self.n_joints)
        return _khatri_rao(self._bases(t, False, exact=True)[0])

    def _group_products(
        self, phis: Sequence[Tensor], dphis: Sequence[Tensor] | None, lo: int, hi: int
    ) -> tuple[Tensor, Tensor | None]:
        """Khatri-Rao product of joints ``[lo, hi)``: ``(B, N_g)``, and ``(B, hi - lo, N_g)``
        derivative rows (row ``j``: joint ``lo + j`` takes ``φ'``) if ``dphis`` is given."""
        bsz = phis[0].shape[0]
        if lo == hi:
            one = phis[0].new_ones(bsz, 1)
            return one, (one.new_zeros(bsz, 0, 1) if dphis is not None else None)
        if dphis is None:
            return _khatri_rao([phis[k] for k in range(lo, hi)]), None
        n = hi - lo
        factors = []
        for k in range(lo, hi):
            # rows: [value, d/dθ_lo, ..., d/dθ_{hi-1}]; joint k contributes φ' only to its own row
            p, dp = phis[k][:, None, :], dphis[k][:, None, :]
            parts = [p.expand(-1, 1 + k - lo, -1), dp, p.expand(-1, hi - k - 1, -1)]
            factors.append(torch.cat(parts, dim=1))
        rows = _khatri_rao(factors)  # (B, 1 + n, N_g)
        return rows[:, 0], rows[:, 1 : 1 + n]

    # ------------------------------------------------------------------ fast evaluation
    # The per-joint vectors of every joint are affine in two features ``x = (x1, x2)``:
    # ``(cos θ, sin θ)`` for a revolute joint, ``(τ, τ²)`` for a prismatic one. So are their
    # derivatives (revolute: ``φ' = -x2 M₁ + x1 M₂``; prismatic: ``φ' = (M₁ + 2 x1 M₂)/(hi - lo)``).
    # One ``addmm`` with a constant block-diagonal ``(2d, 7d)`` matrix therefore gives the table
    # ``T (B, d, 7) = [φ (3, zero-padded), φ' (3), 1]`` of all joints at once, and every
    # Khatri-Rao row (value or derivative, either group) is one gather from ``T`` and a product
    # over the joints: a constant number of kernels whatever ``d``.
    def _eval_constants(self, dtype: torch.dtype, device: torch.device) -> _EvalConstants:
        """The table matrix/bias and the gather indices in ``dtype``/``device`` (cached)."""
        key = (dtype, device)
        cached = self._eval_cache.get(key)
        if cached is None:
            cached = _EvalConstants.build(self, dtype, device)
            self._eval_cache[key] = cached
        return cached

    @staticmethod
    def _features_x(theta: Tensor, c: _EvalConstants) -> Tensor:
        """``theta (B, d) -> (B, 2d)``: ``(cos θ, sin θ)`` per revolute, ``(τ, τ²)`` per prismatic joint."""
        if c.all_revolute:
            x = torch.stack([torch.cos(theta), torch.sin(theta)], dim=-1)
        else:
            tau = (theta - c.low) * c.scale
            x = torch.stack(
                [
                    torch.where(c.revolute, torch.cos(theta), tau),
                    torch.where(c.revolute, torch.sin(theta), tau * tau),
                ],
                dim=-1,
            )
        return x.reshape(theta.shape[0], -1)

    def _contract_small(self, theta: Tensor, with_jacobian: bool) -> tuple[Tensor, Tensor | None]:
        """Few-kernel evaluation (the small-batch path); same contraction as :meth:`_contract_reference`.

        ``G`` viewed as ``(N_a, N_b, out)``; one gather + product gives ``F_A``, ``F_B`` and,
        with the Jacobian, the derivative rows ``F_A' (B, d_a, N_a)``, ``F_B' (B, d_b, N_b)``.
        Value and group-B Jacobian: ``[F_B; F_B'] · (F_A @ G)``; group A: ``F_A' · (F_B @ Gᵀ)``.
        """
        c = self._eval_constants(theta.dtype, theta.device)
        bsz = theta.shape[0]
        # Feature-major table (7d, B): the gather copies whole rows of length B and the product
        # reduces over the outer dim (both vectorise over B); at B = 1 the transposes are free.
        table_t = torch.addmm(c.bias[:, None], c.weight.T, self._features_x(theta, c).T)
        idx = c.index_jac if with_jacobian else c.index_val
        rows = table_t.index_select(0, idx).view(c.n_factors, -1, bsz).prod(0).T.contiguous()
        na, nb, out, da, db = c.na, c.nb, self.out_features, c.da, c.db
        g = self.control_net
        ta = (rows[:, :na] @ g.view(na, nb * out)).view(bsz, nb, out)
        if not with_jacobian:
            return torch.bmm(rows[:, None, na : na + nb], ta)[:, 0], None
        off = (1 + da) * na
        rows_b = rows[:, off:].view(bsz, 1 + db, nb)
        vb = torch.bmm(rows_b, ta)  # (B, 1 + d_b, out): value, then group-B derivatives
        g_t = g.view(na, nb, out).transpose(0, 1).reshape(nb, na * out)
        h = (rows_b[:, 0] @ g_t).view(bsz, na, out)
        jac_a = torch.bmm(rows[:, na:off].view(bsz, da, na), h)
        return vb[:, 0], torch.cat([jac_a, vb[:, 1:]], dim=1).transpose(1, 2)

    def _contract_blocks(self, theta: Tensor, chunk: int | None = None) -> tuple[Tensor, Tensor]:
        """Value and Jacobian for large batches, without a small-inner-dimension GEMM.

        The joints are cut into blocks ``D`` of at most 3 (``_EvalConstants.blocks``). For each
        block, the Khatri-Rao features ``F_C (N_C, B)`` of the *other* joints (a prefix product
        times a suffix product) contract ``G`` permuted to ``(N_C, N_D · out)`` in one GEMM with
        ``K = N_C ≥ 81``; the block's value and derivative rows ``[F_D; F_D'] (1 + |D|, N_D)``
        then finish value and ``∂f/∂θ_D``. Cost: one ``B · N · out`` GEMM per block (3 for
        d = 7), measured at ~110 GFLOP/s float32 on one core (K = 81 and 243), about half of the
        whole. The few-kernel path's two GEMMs are fewer flops, but one has ``K = 27`` (d = 7)
        and runs at about half that rate, and its ``(B, 81, out)`` intermediate needs a
        ``(4, 81, out)``-per-sample contraction that ``bmm`` runs at ~6 GMAC/s.

        The batch is processed in chunks of ``chunk`` samples (default ``_BLOCK_CHUNK``) so the
        intermediates (``(243, chunk)`` features, ``(chunk, N_D · out)`` GEMM outputs) stay in
        cache and their allocations are reused instead of page-faulted in on every call. The
        finishing contraction is a ``bmm`` for a block of ``N_D > 9`` control points; for the
        small blocks (``N_D ≤ 9``) ``bmm`` of ``(1 + |D|, N_D) @ (N_D, out)`` matrices is
        dispatch-bound (measured ~0.4 GMAC/s), so they are finished in the feature-major layout
        by ``N_D`` fused multiply-adds over the contiguous batch dimension.
        """
        c = self._eval_constants(theta.dtype, theta.device)
        assert c.blocks is not None
        bsz, d, out = theta.shape[0], self.n_joints, self.out_features
        step = _BLOCK_CHUNK if chunk is None else max(1, int(chunk))
        g = self.control_net.view(*self.sizes, out)
        nets = []  # per block: G permuted to (N_C, N_D · out), or its transpose (small blocks)
        for lo, hi in c.blocks:
            n_d = math.prod(self.sizes[lo:hi])
            g_perm = g.permute([*range(lo), *range(hi, d), *range(lo, hi), d])
            g_perm = g_perm.reshape(-1, n_d * out)
            nets.append(g_perm if n_d > _FMA_MAX_ND else g_perm.T.contiguous())
        starts = {lo for lo, _ in c.blocks}
        ends = {hi for _, hi in c.blocks}
        x = self._features_x(theta, c)
        # Results are written chunk by chunk into batch-major outputs (one transposing copy).
        value_out = theta.new_empty(bsz, out)
        jac_out = theta.new_empty(bsz, d, out)
        for s0 in range(0, bsz, step):
            xc = x[s0 : s0 + step]
            bc = xc.shape[0]
            # Feature-major layout ``(rows, chunk)``: every Khatri-Rao multiply, gather and
            # product below runs over a contiguous last dim (a last dim of 3 defeats
            # vectorisation), and the GEMMs take the transposed operand for free.
            table_t = torch.addmm(c.bias[:, None], c.weight.T, xc.T)
            phis = [table_t[_TABLE_COLS * k : _TABLE_COLS * k + self.sizes[k]] for k in range(d)]
            prefix: dict[int, Tensor] = {}
            suffix: dict[int, Tensor] = {}
            acc: Tensor | None = None
            for k in range(max(starts)):
                acc = phis[k] if acc is None else _kr_t(acc, phis[k])
                if k + 1 in starts:
                    prefix[k + 1] = acc  # F_[0, k] (rows, chunk)
            acc = None
            for k in range(d - 1, min(ends) - 1, -1):
                acc = phis[k] if acc is None else _kr_t(phis[k], acc)
                if k in ends:
                    suffix[k] = acc  # F_[k, d)
            first = True
            for (lo, hi), idx, net in zip(c.blocks, c.block_index, nets, strict=True):
                pre, suf = prefix.get(lo), suffix.get(hi)
                fc = pre if suf is None else (suf if pre is None else _kr_t(pre, suf))
                assert fc is not None
                n_d, n_rows = math.prod(self.sizes[lo:hi]), 1 + hi - lo
                rows = table_t.index_select(0, idx).view(hi - lo, -1, bc).prod(0)
                if n_d > _FMA_MAX_ND:
                    td = (fc.T @ net).view(bc, n_d, out)
                    # (chunk, 1 + |D|, out): batch-major like the outputs
                    od = torch.bmm(rows.T.contiguous().view(bc, n_rows, n_d), td)
                else:
                    td = (net @ fc).view(n_d, out, bc)
                    r3 = rows.view(n_rows, n_d, bc)
                    acc = r3[:, 0, None, :] * td[0]
                    for j in range(1, n_d):
                        acc = acc.addcmul_(r3[:, j, None, :], td[j])
                    od = acc.permute(2, 0, 1)  # (1 + |D|, out, chunk) -> (chunk, 1 + |D|, out)
                if first:
                    value_out[s0 : s0 + bc] = od[:, 0]
                    first = False
                jac_out[s0 : s0 + bc, lo:hi] = od[:, 1:]
        return value_out, jac_out.transpose(1, 2)  # (B, out), (B, out, d)

    def _lowrank_factors(self) -> tuple[Tensor, Tensor] | None:
        """The rank-revealing split ``G (N_a, N_b · out) = U_r V_r`` if it is exact to the
        rounding level of the module's dtype and cheap enough; else ``None``. Cached with a
        copy of the net it was computed from: a call compares the net with that copy (one
        ``torch.equal`` over ``N · out`` entries, ~10 µs) and recomputes on any change, however
        the net was changed (in place, ``.data`` swapped, ``load_state_dict``, ``.to()``).

        ``G`` viewed as ``(N_a, N_b · out)`` (groups A, B of the few-kernel path), in float64,
        is projected on an orthonormal ``Q (N_a, r_max + 4)`` spanning ``G Ω`` (refused if
        the residual ``G - Q Qᵀ G`` exceeds the tolerance below) and ``Qᵀ G`` has the SVD
        ``Σ_i s_i u_i v_iᵀ``. The rank ``r`` is the smallest with
        ``(Σ_{i>r} s_i² + ||G - Q Qᵀ G||²_F)^½ ≤ ε ||G||_F``, ``ε`` the unit round-off of the module's dtype
        (float32: 6e-8; float64: 1.1e-16), so the discarded part changes an output by at most
        ``ε ||w(θ)||₂ ||G||_F`` (Cauchy-Schwarz; the dense evaluation's own rounding is of the
        order ``ε Σ_i |w_i| |G_i|``). Returns ``((U_r diag(s))ᵀ (r, N_a), V_r (r · out, N_b))``
        (``V_r`` rows ordered ``(rank, output)``) in the module's dtype, or ``None`` when ``r``
        exceeds the rank at which the factored contraction stops being cheaper:
        ``r · ((1 + d_a) N_a + (1 + d_b) N_b · out) ≤ N · out`` (one forward GEMM's MACs; the
        block path needs three), i.e. ``r ≤ 15`` for 7 joints and 12 outputs, ``r ≤ 9`` for 3.
        A rigid 7R chain's full-pose KB-Map fitted from exact data has rank 12 at this cut in
        float32 (the left factor is the first 3 rows of a product of 4 x 4 link transforms) and
        qualifies; its position model (also rank 12) does not; a net fitted from noisy data is
        full rank and keeps the dense paths.
        """
        net = self.control_net.detach()
        cached = self._lowrank_cache
        if (
            cached is not None
            and cached[0].dtype == net.dtype
            and cached[0].device == net.device
            and cached[0].shape == net.shape
            and torch.equal(cached[0], net)
        ):
            return cached[1]
        d, out = self.n_joints, self.out_features
        na, nb = math.prod(self.sizes[: self._split]), math.prod(self.sizes[self._split :])
        da, db = self._split, d - self._split
        per_rank = (1 + da) * na + (1 + db) * nb * out
        max_rank = int(_LOWRANK_MAX_SHARE * na * nb * out / per_rank)
        factors: tuple[Tensor, Tensor] | None = None
        g64 = None
        if 1 <= max_rank < min(na, nb * out) and net.device.type != "meta":
            g64 = net.to(device="cpu", dtype=torch.float64).reshape(na, nb * out)
            if not bool(torch.isfinite(g64).all()):
                g64 = None  # NaN/inf in the net: the dense paths propagate them
        if g64 is not None:
            eps = torch.finfo(net.dtype).eps / 2  # unit round-off
            norm = float(torch.linalg.matrix_norm(g64))
            tol = eps * norm
            # Randomised range finder first (Halko et al. 2011): project G on the range of
            # G Ω (Ω Gaussian, fixed seed, max_rank + 4 columns). A net of higher rank leaves a
            # residual above tol and is refused at the cost of two thin GEMMs and a QR instead
            # of an SVD of G (1.7 ms for 7 joints, 100 ms for 10); the SVD then runs on the
            # small projection. The residual counts as discarded (in the tail below).
            k = min(max_rank + 4, na)
            omega = torch.randn(
                nb * out, k, generator=torch.Generator().manual_seed(0), dtype=g64.dtype
            )
            q = torch.linalg.qr(g64 @ omega).Q  # (N_a, k)
            proj = q.T @ g64  # (k, N_b · out)
            resid = float(torch.linalg.matrix_norm(g64 - q @ proj))
            keep = 0
            if resid <= tol:
                ub, sv, vh = torch.linalg.svd(proj, full_matrices=False)
                u = q @ ub
                # tail[r] = (Σ_{i ≥ r} s_i² + resid²)^½: all that rank r discards (Frobenius)
                tail = (sv.pow(2).flip(0).cumsum(0).flip(0) + resid**2).sqrt()
                keep = int((tail > tol).sum())  # tail is non-increasing
            if 1 <= keep <= max_rank and bool(torch.isfinite(sv).all()):
                ua = (u[:, :keep] * sv[:keep]).T.contiguous()  # (r, N_a)
                vb = vh[:keep].reshape(keep, nb, out).permute(0, 2, 1).reshape(keep * out, nb)
                factors = (
                    ua.to(dtype=net.dtype, device=net.device),
                    vb.contiguous().to(dtype=net.dtype, device=net.device),
                )
        self._lowrank_cache = (net.clone(), factors)
        return factors

    def _contract_lowrank(
        self,
        theta: Tensor,
        factors: tuple[Tensor, Tensor],
        chunk: int | None = None,
        with_jacobian: bool = True,
    ) -> tuple[Tensor, Tensor | None]:
        """Value ``(B, out)`` and (if asked) Jacobian ``(B, out, d)`` through ``G = U_r V_r``
        (see :meth:`_lowrank_factors`), chunk by chunk.

        With ``s = U_rᵀ F_A (r,)`` and ``M = V_r F_B (r, out)`` per sample, ``f = sᵀ M``.
        Value only (:meth:`_lowrank_value`): two GEMMs and ``r`` multiply-adds,
        ``r (N_a + N_b · out)`` MACs per sample instead of the dense ``N · out``. With the
        Jacobian: :meth:`_lowrank_jacobian`.
        """
        default = _LOWRANK_JAC_CHUNK if with_jacobian else _LOWRANK_CHUNK
        step = default if chunk is None else max(1, int(chunk))
        if with_jacobian:
            return self._lowrank_jacobian(theta, factors, step)
        return self._lowrank_value(theta, factors, step), None

    def _lowrank_value(self, theta: Tensor, factors: tuple[Tensor, Tensor], step: int) -> Tensor:
        """``f = sᵀ M`` in the feature-major layout: ``theta (B, d) -> (B, out)``."""
        c = self._eval_constants(theta.dtype, theta.device)
        ua, vb = factors
        r = ua.shape[0]
        bsz, d, out = theta.shape[0], self.n_joints, self.out_features
        x = self._features_x(theta, c)
        value_out = theta.new_empty(bsz, out)
        for s0 in range(0, bsz, step):
            xc = x[s0 : s0 + step]
            bc = xc.shape[0]
            table_t = torch.addmm(c.bias[:, None], c.weight.T, xc.T)  # (7d, chunk)
            phis = [table_t[_TABLE_COLS * k : _TABLE_COLS * k + self.sizes[k]] for k in range(d)]
            fa = self._kr_rows_t(phis, None, 0, c.da, bc).view(c.na, bc)
            fb = self._kr_rows_t(phis, None, c.da, d, bc).view(c.nb, bc)
            sa = ua @ fa  # (r, chunk)
            mb = (vb @ fb).view(r, out, bc)
            acc = sa[0][None] * mb[0]
            for i in range(1, r):
                acc.addcmul_(sa[i][None], mb[i])
            value_out[s0 : s0 + bc] = acc.T
        return value_out

    def _lowrank_jacobian(
        self, theta: Tensor, factors: tuple[Tensor, Tensor], step: int
    ) -> tuple[Tensor, Tensor]:
        """Value ``(B, out)`` and Jacobian ``(B, out, d)`` through ``G = U_r V_r``.

        Joint ``m = d_a - 1`` (the last of group A) is split off group A: ``A' = [0, m)``, with
        Khatri-Rao rows ``[F_A'; F_A''] ((1 + m), N_A')`` (value and derivative rows, as for
        group B), and ``U_r`` viewed as ``(n_m, r, N_A')``. Per chunk (``b`` a sample):

        * ``Y = U_r [F_A'; F_A''] (n_m, r, 1 + m)`` (one GEMM, ``K = N_A'``, constant left
          operand) and ``S = [Σ_j φ_m,j Y_j ; Σ_j φ_m,j' Y_j[:, 0]] (1 + d_a, r)``:
          ``s = U_rᵀ F_A`` and its ``d_a`` derivatives, without the ``N_a``-wide rows;
        * ``M = V_r F_B (r, out)`` and ``T = sᵀ V_r (N_b, out)`` (two GEMMs with the constant
          factor as right operand, batch-major results);
        * ``[f; ∂f/∂θ_A] = S M`` and ``∂f/∂θ_B = F_B'ᵀ T`` as one batched product per sample,
          ``[[S, 0], [0, F_B'ᵀ]] (1 + d, r + N_b) @ [M; T] (r + N_b, out)``, written in place
          into the result ``(B, 1 + d, out)``; value and Jacobian are returned as its views
          (``(B, out)`` and ``(B, out, d)``, not contiguous, as :meth:`_contract_blocks`'s
          Jacobian).

        MACs per sample: ``r (d_a N_a + 2 N_b · out) + (1 + d) (r + N_b) out`` (d = 7,
        12 outputs, r = 12: 15 k, a quarter of it the zero blocks) instead of
        ``r ((1 + d_a) N_a + (1 + d_b) N_b · out)`` (20 k) for contracting every derivative
        row with ``V_r``, and no ``r``-term multiply-add sweep over the ``(1 + d, out)``
        outputs. The element-wise products (the Khatri-Rao rows, the sum over ``φ_m``) run
        feature-major (contiguous over the chunk), the per-sample products batch-major; two
        transposing copies per sub-chunk fill the blocks of the left operand. The zero blocks
        cost MACs but save copying two products' results into the outputs (measured faster);
        an input that overflows ``M`` or ``T`` to inf gets NaN (0 · inf) in the other rows.
        """
        c = self._eval_constants(theta.dtype, theta.device)
        ua, vb = factors
        r = ua.shape[0]
        bsz, d, out = theta.shape[0], self.n_joints, self.out_features
        da, na, nb = c.da, c.na, c.nb
        m = da - 1  # the joint split off group A
        n_m = self.sizes[m]
        n_ap = na // n_m  # N_A': control points of joints [0, m)
        # U_r (r, N_A' · n_m) -> (n_m · r, N_A'); V_r (r · out, N_b) -> (N_b, r · out) and
        # (r, N_b · out): rows ordered as the GEMM outputs are consumed below.
        u_mix = ua.view(r, n_ap, n_m).permute(2, 0, 1).reshape(n_m * r, n_ap)
        v3 = vb.view(r, out, nb)
        v_m = v3.permute(2, 0, 1).reshape(nb, r * out)
        v_t = v3.permute(0, 2, 1).reshape(r, nb * out)
        x = self._features_x(theta, c)
        # res[b] = [f; ∂f/∂θ_0; ...; ∂f/∂θ_{d-1}] (1 + d, out), per sub-chunk one batched
        # product lhs @ rhs with lhs = [[S, 0], [0, F_B']] (1 + d, r + N_b), rhs = [M; T]
        # (r + N_b, out): ~2x the products' MACs of two separate ones, but written in place
        # (measured faster than two products whose results are copied into the outputs).
        res = theta.new_empty(bsz, 1 + d, out)
        sub = min(_LOWRANK_SUB, step, bsz)
        lhs = theta.new_zeros(sub, 1 + d, r + nb)
        rhs = theta.new_empty(sub, r + nb, out)
        for s0 in range(0, bsz, step):
            xc = x[s0 : s0 + step]
            bc = xc.shape[0]
            table_t = torch.addmm(c.bias[:, None], c.weight.T, xc.T)  # (7d, chunk)
            phis = [table_t[_TABLE_COLS * k : _TABLE_COLS * k + self.sizes[k]] for k in range(d)]
            dphis = [
                table_t[_TABLE_COLS * k + 3 : _TABLE_COLS * k + 3 + self.sizes[k]] for k in range(d)
            ]
            # Khatri-Rao rows (N_A', 1 + m, chunk) and (1 + d_b, N_b, chunk)
            rows_a = self._kr_rows_t(phis, dphis, 0, m, bc)
            rows_b = self._kr_rows_t(phis, dphis, da, d, bc, rows_first=True)
            y = (u_mix @ rows_a.view(n_ap, -1)).view(n_m, r, 1 + m, bc)
            # S (1 + d_a, r, chunk): [s, ∂s/∂θ_0 .. ∂s/∂θ_{m-1}, ∂s/∂θ_m]
            s_fm = theta.new_empty(1 + da, r, bc)
            s_a, s_m = s_fm[: 1 + m], s_fm[1 + m]
            p, dp = phis[m], dphis[m]
            torch.mul(y[0].transpose(0, 1), p[0], out=s_a)
            torch.mul(y[0, :, 0], dp[0], out=s_m)
            for j in range(1, n_m):
                s_a.addcmul_(y[j].transpose(0, 1), p[j])
                s_m.addcmul_(y[j, :, 0], dp[j])
            f_b, s_t = rows_b[0].T, s_fm[0].T  # (chunk, N_b), (chunk, r)
            # Sub-chunks keep M and T (r · out and N_b · out floats per sample) in cache.
            for t0 in range(0, bc, sub):
                t1 = min(bc, t0 + sub)
                n = t1 - t0
                lh, rh = lhs[:n], rhs[:n]
                # the blocks of lhs, batch-major (transposing copies); its zeros stay zero
                lh[:, : 1 + da, :r].copy_(s_fm[:, :, t0:t1].permute(2, 0, 1))
                lh[:, 1 + da :, r:].copy_(rows_b[1:, :, t0:t1].permute(2, 0, 1))
                rh2 = rh.view(n, (r + nb) * out)
                torch.mm(f_b[t0:t1], v_m, out=rh2[:, : r * out])  # M per sample
                torch.mm(s_t[t0:t1], v_t, out=rh2[:, r * out :])  # T per sample
                torch.bmm(lh, rh, out=res[s0 + t0 : s0 + t1])
        return res[:, 0], res[:, 1:].transpose(1, 2)

    @staticmethod
    def _kr_rows_t(
        phis: Sequence[Tensor],
        dphis: Sequence[Tensor] | None,
        lo: int,
        hi: int,
        bc: int,
        rows_first: bool = False,
    ) -> Tensor:
        """Feature-major Khatri-Rao rows of joints ``[lo, hi)``: ``(N_g, 1 + hi - lo, chunk)``
        (``(1 + hi - lo, N_g, chunk)`` if ``rows_first``), row 0 the value
        ``φ_lo ⊗ ... ⊗ φ_{hi-1}``, row ``1 + j`` with ``φ'`` for joint ``lo + j`` (prefix ⊗
        ``φ'`` ⊗ suffix products); ``(N_g, 1, chunk)`` (the value) without ``dphis``."""
        n = hi - lo
        if n == 0:
            return phis[0].new_ones(1, 1, bc)
        if dphis is None:
            only = phis[lo]
            for k in range(lo + 1, hi):
                only = _kr_t(only, phis[k])
            return only.view(-1, 1, bc)
        prefix: list[Tensor | None] = [None] * n  # prefix[j] = φ_lo ⊗ ... ⊗ φ_{lo+j-1}
        for j in range(n - 1):
            p, f = prefix[j], phis[lo + j]
            prefix[j + 1] = f if p is None else _kr_t(p, f)
        suffix: list[Tensor | None] = [None] * (n + 1)  # suffix[j] = φ_{lo+j} ⊗ ... ⊗ φ_{hi-1}
        for j in range(n - 1, 0, -1):
            s_, f = suffix[j + 1], phis[lo + j]
            suffix[j] = f if s_ is None else _kr_t(f, s_)
        ng = math.prod(ph.shape[0] for ph in phis[lo:hi])
        rows = phis[lo].new_empty((1 + n, ng, bc) if rows_first else (ng, 1 + n, bc))
        for j in range(-1, n):  # j = -1: the value row; else the row of φ' for joint lo + j
            dest = rows[1 + j] if rows_first else rows[:, 1 + j]
            if j < 0:  # value = prefix[n - 1] ⊗ φ_{hi-1}
                p, s_ = prefix[n - 1], phis[hi - 1]
                if p is None:
                    dest.copy_(s_)
                else:
                    torch.mul(p[:, None, :], s_[None], out=dest.view(-1, s_.shape[0], bc))
                continue
            p, s_, f = prefix[j], suffix[j + 1], dphis[lo + j]
            if s_ is None:  # the last joint: prefix ⊗ φ' written in place
                if p is None:
                    dest.copy_(f)
                else:
                    torch.mul(p[:, None, :], f[None], out=dest.view(-1, f.shape[0], bc))
            else:  # (prefix ⊗ φ') ⊗ suffix, the last product written in place
                row = f if p is None else _kr_t(p, f)
                torch.mul(row[:, None, :], s_[None], out=dest.view(-1, s_.shape[0], bc))
        return rows

    def _lowrank_eligible(self, theta: Tensor) -> bool:
        """The factored path needs no autograd graph (its factors are constants) and runs
        outside ``torch.compile`` / ``torch.func`` (it caches an SVD)."""
        if torch.is_grad_enabled() and (theta.requires_grad or self.control_net.requires_grad):
            return False
        if torch.compiler.is_compiling() or torch.jit.is_tracing():
            return False
        return type(theta) is Tensor and not is_functorch_wrapped(theta)

    def _contract(self, theta: Tensor, with_jacobian: bool) -> tuple[Tensor, Tensor | None]:
        """Value ``(B, out)`` and, if asked, Jacobian ``(B, out, d)`` for ``theta (B, d)``.

        Dispatches to the low-rank path (large batches of a net that is low rank at the
        dtype's rounding level, no autograd graph; :meth:`_lowrank_factors`), else the block
        path (large batches with the Jacobian, ``d >= 6``), the literal contraction (large
        value-only batches) or the few-kernel path. All are tested against
        :meth:`_contract_reference` and ``torch.func.jacrev``.
        """
        bsz = theta.shape[0]
        if with_jacobian and bsz > _SMALL_BATCH and self.n_joints >= 2:
            if self._lowrank_eligible(theta):
                factors = self._lowrank_factors()
                if factors is not None:
                    return self._contract_lowrank(theta, factors)
            if self._eval_constants(theta.dtype, theta.device).blocks is not None:
                return self._contract_blocks(theta)
        if not with_jacobian and bsz > _SMALL_FORWARD and self.n_joints >= 2:
            if self._lowrank_eligible(theta):
                factors = self._lowrank_factors()
                if factors is not None:
                    return self._contract_lowrank(theta, factors, with_jacobian=False)
        if not with_jacobian and bsz > _SMALL_FORWARD:
            # Large value-only batches: the literal contraction (batch-major Khatri-Rao rows,
            # one GEMM) was measured faster than the few-kernel gather here (iiwa14, B = 4096
            # and 10 000, float32: 10.0 vs 14.3 ms and 13.3 vs 22.9 ms for the pose model).
            return self._contract_reference(theta, False)
        return self._contract_small(theta, with_jacobian)

    def _contract_reference(
        self, theta: Tensor, with_jacobian: bool
    ) -> tuple[Tensor, Tensor | None]:
        """The literal factorised contraction (reference for the fast paths).

        Value ``(B, out)`` and, if asked, Jacobian ``(B, out, d)`` for ``theta (B, d)``.
        ``G`` viewed as ``(N_a, N_b, out)``. Value: ``T_A = F_A @ G`` (GEMM), then ``F_B · T_A``.
        Jacobian, group B joints: ``F_B' · T_A``; group A joints: ``F_A' · H`` with
        ``H = F_B @ Gᵀ`` (a second GEMM). So the Jacobian costs two forward GEMMs, not d.
        """
        phis, dphis = self._bases(theta, with_jacobian)
        fa, dfa = self._group_products(phis, dphis, 0, self._split)
        fb, dfb = self._group_products(phis, dphis, self._split, self.n_joints)
        na, nb, out = fa.shape[-1], fb.shape[-1], self.out_features
        bsz = theta.shape[0]
        g = self.control_net.view(na, nb, out)
        ta = (fa @ g.reshape(na, nb * out)).view(bsz, nb, out)
        value = torch.bmm(fb[:, None, :], ta)[:, 0]
        if not with_jacobian:
            return value, None
        assert dfa is not None and dfb is not None
        h = (fb @ g.transpose(0, 1).reshape(nb, na * out)).view(bsz, na, out)
        jac_a = torch.bmm(dfa, h)  # (B, d_a, out)
        jac_b = torch.bmm(dfb, ta)  # (B, d_b, out)
        return value, torch.cat([jac_a, jac_b], dim=1).transpose(1, 2)

    def _numpy_evaluator(self) -> SmallEvaluator:
        """The numpy evaluator of the module's dtype (CPU; cached; also used by the IK's
        small-problem loop, which calls ``evaluate`` on arrays directly)."""
        dtype = self.control_net.dtype
        ev = self._numpy_cache.get(dtype)
        if ev is None:
            width = self.prismatic_high - self.prismatic_low
            ev = SmallEvaluator(
                self._eval_constants(dtype, torch.device("cpu")),
                self.out_features,
                self._pri,
                self.prismatic_low - _MAX_EXTRAPOLATION * width,
                self.prismatic_high + _MAX_EXTRAPOLATION * width,
            )
            self._numpy_cache[dtype] = ev
        return ev

    def numpy_kinematics(self) -> BoundSmallEvaluator | None:
        """A numpy snapshot of the map for numpy loops (``kbmap_torch.ik.NumpyKinematics``),
        equal to :meth:`forward_and_jacobian` to rounding; ``None`` off the CPU or when a
        subclass overrides the evaluation. Detached; valid until the parameters change."""
        net = self.control_net
        if net.device.type != "cpu" or (
            type(self).forward_and_jacobian is not KBMapLayer.forward_and_jacobian
        ):
            return None
        ev = self._numpy_cache.get(net.dtype) or self._numpy_evaluator()
        return BoundSmallEvaluator(ev, net, len(self.joint_types))

    def _numpy_contract(
        self, theta: Tensor, with_jacobian: bool
    ) -> tuple[Tensor, Tensor | None] | None:
        """The small-batch inference path (:mod:`kbmap_torch._small_eval`), or ``None`` when
        ``theta`` is not eligible (autograd, a large batch, ...) or fails the validation (the
        torch path then raises the error)."""
        net = self.control_net
        if not numpy_eligible(theta, net, len(self.joint_types)):
            return None
        ev = self._numpy_cache.get(net.dtype) or self._numpy_evaluator()
        th = theta.detach().numpy() if theta.requires_grad else theta.numpy()
        if self.validate and not ev.valid(th):
            return None
        value, jac = ev.evaluate(th, net, with_jacobian)
        return torch.from_numpy(value), (torch.from_numpy(jac) if jac is not None else None)

    def forward(self, theta: Tensor) -> Tensor:
        """``theta (..., n_joints) -> (..., out_features)``: factorised evaluation of eq. (3)."""
        fast = self._numpy_contract(theta, False)
        if fast is not None:
            return fast[0]
        t, batch = self._prepare(theta)
        value, _ = self._contract(t, False)
        return unflatten(value, batch)

    def jacobian(self, theta: Tensor) -> Tensor:
        """Analytic Jacobian (Appendix IV): ``theta (..., n_joints) -> (..., out_features, n_joints)``."""
        return self.forward_and_jacobian(theta)[1]

    def forward_and_jacobian(self, theta: Tensor) -> tuple[Tensor, Tensor]:
        """Both at the cost of two GEMMs: ``(..., out_features)`` and ``(..., out_features, n_joints)``."""
        fast = self._numpy_contract(theta, True)
        if fast is not None and fast[1] is not None:
            return fast[0], fast[1]
        t, batch = self._prepare(theta)
        value, jac = self._contract(t, True)
        assert jac is not None
        return unflatten(value, batch), unflatten(jac, batch)

    def pose(self, theta: Tensor, project: bool = True) -> Tensor:
        """For a 12-output model: ``theta (..., n_joints) -> (..., 4, 4)`` (rotation on SO(3))."""
        if self.out_features != POSE_FEATURES:
            raise ValueError(
                f"pose() needs a 12-output (full pose) model, this one has {self.out_features}"
            )
        return features_to_pose(self(theta), project=project)

    # ------------------------------------------------------------------ learning
    def fit_exact(
        self,
        theta: Tensor,
        target: Tensor,
        *,
        ridge: float | str = 0.0,
        prior: Tensor | KBMapLayer | None = None,
        sample_weight: Tensor | None = None,
        driver: str = "gelsd",
    ) -> FitReport:
        """Exact (batch) learning, paper III-A: least squares for the control net, in float64.

        Minimises ``Σ_j w_j ||f(θ_j) - p_j||² + λ ||G - G_prior||²_F`` and writes ``G`` into
        ``control_net``. With ``ridge=0`` this is ``torch.linalg.lstsq`` (rank-revealing
        ``gelsd`` driver) on the prior's residual, so with fewer samples than control points the
        result is the solution closest to the prior (zero if none; paper III-A). ``ridge`` may
        be a float λ or ``"auto"``/``"gcv"`` (generalised cross-validation) or ``"loo"``
        (leave-one-out), chosen from one SVD of ``W``.

        Args:
            theta: ``(m, n_joints)`` joint values (any floating dtype).
            target: ``(m, out_features)`` observed outputs (positions, or 12 pose features).
            ridge: λ ≥ 0, or ``"auto"``/``"gcv"``/``"loo"``.
            prior: a ``(num_control_points, out_features)`` control net or a ``KBMapLayer`` of
                the same layout to regularise toward.
            sample_weight: ``(m,)`` non-negative weights ``w_j``.
            driver: ``"gelsd"`` (default; SVD, reports the exact condition number) or
                ``"gelsy"`` (pivoted QR, faster for many joints; condition number not computed).

        Returns:
            A :class:`FitReport` (rank, condition number, λ, train RMSE and max error). Warns
            (``UnderdeterminedFitWarning``) if the data cannot determine every control point.
        """
        th = as_float_tensor(theta, "theta")
        if th.dim() != 2:
            raise ValueError(f"theta: expected shape (m, {self.n_joints}), got {tuple(th.shape)}")
        self.check_fit_size(th.shape[0])
        if self.device.type == "meta":
            raise ValueError("fit_exact: a module on the meta device has no values to fit")
        # The fit runs in CPU float64 whatever the module's device, and is copied back.
        w_mat = self._features_exact(th.detach().cpu(), device=torch.device("cpu"))
        tgt = as_float_tensor(target, "target").detach().to(device="cpu", dtype=torch.float64)
        if tgt.dim() != 2 or tgt.shape[1] != self.out_features:
            raise ValueError(
                f"target: expected shape (m, {self.out_features}), got {tuple(tgt.shape)}"
            )
        if tgt.shape[0] != w_mat.shape[0]:
            raise ValueError(f"theta has {w_mat.shape[0]} samples but target has {tgt.shape[0]}")
        check_finite(tgt, "target")
        prior_net = self._prior_net(prior)
        g, report = solve_least_squares(
            w_mat, tgt, ridge=ridge, prior=prior_net, sample_weight=sample_weight, driver=driver
        )
        with torch.no_grad():
            self.control_net.copy_(g.to(self.control_net))
        return report

    def check_fit_size(self, n_samples: int) -> None:
        """Refuse (``ValueError``) a :meth:`fit_exact` from ``n_samples`` whose ``(m, N)``
        float64 feature matrix exceeds :func:`kbmap_torch._batch.memory_limit` (call it before
        drawing the samples: a 14-joint layout would ask for 7 M samples and a 185 TB matrix)."""
        n = self.num_control_points
        check_memory(
            int(n_samples) * n,
            8,
            f"fit_exact on {self.n_joints} joints: the ({n_samples}, {n}) float64 feature matrix",
            "fit from fewer samples, or use TensorTrainKBMap.fit (memory linear in the joints)",
        )

    def _prior_net(self, prior: Tensor | KBMapLayer | None) -> Tensor | None:
        if prior is None:
            return None
        if isinstance(prior, KBMapLayer):
            if prior.get_config() != self.get_config():
                raise ValueError(
                    f"prior layer has another layout ({prior.get_config()}) than this one ({self.get_config()})"
                )
            return prior.control_net.detach().to(torch.float64)
        p = as_float_tensor(prior, "prior").detach().to(torch.float64)
        if tuple(p.shape) != tuple(self.control_net.shape):
            raise ValueError(
                f"prior: expected shape {tuple(self.control_net.shape)}, got {tuple(p.shape)}"
            )
        check_finite(p, "prior")
        return p

    # ------------------------------------------------------------------ model files
    def save(self, path: str | PathLike[str]) -> None:
        """Write control net and layout metadata; see :func:`kbmap_torch.io.save_model`."""
        write_model_file(self, path, kinds={"KBMapLayer": KBMapLayer})

    @classmethod
    def load(cls, path: str | PathLike[str], *, dtype: torch.dtype | None = None) -> KBMapLayer:
        """Read a model written by :meth:`save` (``weights_only=True``); see :mod:`kbmap_torch.io`.

        A file holding another kind of model (a ``TensorTrainKBMap``) is refused with a
        ``ValueError``; read it with :func:`kbmap_torch.io.load_model_file`.
        """
        model = read_model_file(path, kinds={"KBMapLayer": KBMapLayer}, dtype=dtype).model
        assert isinstance(model, KBMapLayer)
        return model
