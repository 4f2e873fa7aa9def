"""What every backend shares: the constants of one layout in one dtype/device, Khatri-Rao products.

The per-joint vectors of every joint are affine in two features ``x = (x1, x2)``:
``(cos θ, sin θ)`` for a revolute joint, ``(τ, τ²)`` for a prismatic one. So are their
derivatives (revolute: ``φ' = -x2 M₁ + x1 M₂``; prismatic: ``φ' = (M₁ + 2 x1 M₂)/(hi - lo)``).
One ``addmm`` with a constant block-diagonal ``(2d, 7d)`` matrix therefore gives the table
``T (B, d, 7) = [φ (3, zero-padded), φ' (3), 1]`` of all joints at once, and every Khatri-Rao
row (value or derivative, either group) is one gather from ``T`` and a product over the joints:
a constant number of kernels whatever ``d`` (:mod:`.few_kernel`, and the numpy evaluator of
:mod:`kbmap_torch._small_eval`, which reads the same constants).
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, Protocol

import torch
from torch import Tensor

from .. import basis as _basis

__all__ = [
    "BLOCK_MIN_JOINTS",
    "TABLE_COLS",
    "EvalConstants",
    "Layout",
    "features_x",
    "joint_bases",
    "khatri_rao",
    "kr_t",
]

TABLE_COLS = 7  # per joint: φ (3, zero-padded), φ' (3), 1
_ONE = 6  # flat table position of a constant 1 (joint 0's last column)
# The block path (`.blocks`) exists for this many joints and more.
BLOCK_MIN_JOINTS = 6
# The block path aims at GEMMs with an inner dimension of at least this many control points.
_BLOCK_MIN_K = 81


class Layout(Protocol):
    """What the constants are derived from (a ``KBMapLayer``'s configuration)."""

    joint_types: tuple[str, ...]
    sizes: tuple[int, ...]
    basis: str
    alpha: float
    prismatic: str
    prismatic_limits: tuple[tuple[float, float], ...]


def khatri_rao(factors: Sequence[Tensor]) -> Tensor:
    """Row-wise Kronecker product: ``[(..., n_1), (..., n_2), ...] -> (..., n_1 · n_2 · ...)``.

    The first factor is the most significant index. Extra dims between batch and the last dim
    broadcast (used to stack value and derivative rows).
    """
    out = factors[0]
    for f in factors[1:]:
        out = (out[..., :, None] * f[..., None, :]).flatten(-2)
    return out


def kr_t(a: Tensor, b: Tensor) -> Tensor:
    """Khatri-Rao product in feature-major layout: ``a (n_a, B), b (n_b, B) -> (n_a · n_b, B)``."""
    return (a[:, None, :] * b[None, :, :]).reshape(-1, a.shape[-1])


def joint_bases(
    theta: Tensor,
    basis_matrix: Tensor,
    low: Tensor,
    high: Tensor,
    rev: Sequence[int],
    pri: Sequence[int],
    prismatic: str,
    with_derivative: bool,
) -> tuple[list[Tensor], list[Tensor] | None]:
    """Per-joint weight vectors ``[(B, n_k)]`` of ``theta (B, d)`` and, if asked, their
    derivatives ``dφ/dθ_k``, literally from :mod:`kbmap_torch.basis`: ``basis_matrix (3, 3)``
    for the revolute joints ``rev``, ``low, high (d_p,)`` the limits of the prismatic joints
    ``pri``, all in ``theta``'s dtype."""
    d = len(rev) + len(pri)
    phis: list[Tensor] = [theta] * d  # placeholders, all overwritten
    dphis: list[Tensor] = [theta] * d
    if rev:
        th = theta if len(rev) == d else theta[:, list(rev)]
        c, s = torch.cos(th), torch.sin(th)
        mt = basis_matrix.mT
        values = torch.stack([torch.ones_like(c), c, s], dim=-1) @ mt  # (B, d_r, 3)
        derivs = torch.stack([torch.zeros_like(c), -s, c], dim=-1) @ mt if with_derivative else None
        for j, k in enumerate(rev):
            phis[k] = values[:, j]
            if derivs is not None:
                dphis[k] = derivs[:, j]
    if pri:
        u = theta[:, list(pri)]
        values = _basis.prismatic_basis(u, low, high, prismatic)
        derivs = (
            _basis.prismatic_basis(u, low, high, prismatic, derivative=True)
            if with_derivative
            else None
        )
        for j, k in enumerate(pri):
            phis[k] = values[:, j]
            if derivs is not None:
                dphis[k] = derivs[:, j]
    return phis, (dphis if with_derivative else None)


def _block_edges(d: int, n: int) -> tuple[tuple[int, int], ...] | None:
    """Joint blocks ``[lo, hi)`` of the block path (``d >= BLOCK_MIN_JOINTS``), else None."""
    if d < BLOCK_MIN_JOINTS:
        return None
    # Block size s: the GEMM of each block has K = N / N_D >= _BLOCK_MIN_K; s <= 3.
    s = max(1, min(3, int(math.log(max(n / _BLOCK_MIN_K, 1.0), 3) + 1e-9)))
    nb_blocks = -(-d // s)
    base, extra = divmod(d, nb_blocks)
    edges = [0]
    for i in range(nb_blocks):
        edges.append(edges[-1] + base + (1 if i < extra else 0))
    return tuple(zip(edges[:-1], edges[1:], strict=True))


def _table(layout: Layout) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """Float64 ``weight (2d, 7d)``, ``bias (7d,)``, ``low, scale (d,)`` of the table (module doc)."""
    d = len(layout.sizes)
    m = _basis.revolute_matrix(layout.basis, layout.alpha, torch.float64)
    f64 = torch.float64
    weight = torch.zeros(2 * d, TABLE_COLS * d, dtype=f64)
    bias = torch.zeros(TABLE_COLS * d, dtype=f64)
    low = torch.zeros(d, dtype=f64)
    scale = torch.ones(d, dtype=f64)
    pri = [k for k, t in enumerate(layout.joint_types) if t == "prismatic"]
    limits = dict(zip(pri, layout.prismatic_limits, strict=True))
    for k in range(d):
        c = TABLE_COLS * k
        if k in limits:  # φ = m0 + τ m1 + τ² m2, φ' = (m1 + 2τ m2) / (hi - lo)
            lo, hi = limits[k]
            low[k], scale[k] = lo, 1.0 / (hi - lo)
            if layout.prismatic == "affine":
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
    return weight, bias, low, scale


@dataclass(frozen=True)
class EvalConstants:
    """Constants of the evaluation backends for one layout in one dtype/device.

    Derived exactly (in float64, then cast) from the configuration, never from the module's
    buffers; :meth:`build` makes them, a ``KBMapLayer`` caches them per ``(dtype, device)``.
    """

    sizes: tuple[int, ...]
    rev: tuple[int, ...]  # the revolute joints
    pri: tuple[int, ...]  # the prismatic joints
    prismatic: str  # the prismatic form ("affine" / "quadratic")
    basis_matrix: Tensor  # (3, 3) the revolute basis (the literal path's)
    prismatic_low: Tensor  # (d_p,)
    prismatic_high: Tensor  # (d_p,)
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
                idx[f, :, col] = TABLE_COLS * k + i
                if derivatives:
                    idx[f, 1 + f, col] = TABLE_COLS * k + 3 + i
        return idx.reshape(n_factors, -1)

    @classmethod
    def build(cls, layout: Layout, dtype: torch.dtype, device: torch.device) -> EvalConstants:
        """The constants of ``layout`` in ``dtype`` on ``device``; group A = joints
        ``[0, ⌈d/2⌉)`` (the larger half), group B the rest."""
        d, sizes = len(layout.sizes), layout.sizes
        split = (d + 1) // 2
        nf = max(split, d - split, 1)
        val = [cls.rows(sizes, 0, split, nf, False), cls.rows(sizes, split, d, nf, False)]
        jac = [cls.rows(sizes, 0, split, nf, True), cls.rows(sizes, split, d, nf, True)]
        blocks = _block_edges(d, math.prod(sizes))
        block_index = tuple(
            cls.rows(sizes, lo, hi, hi - lo, True).reshape(-1).to(device) for lo, hi in blocks or ()
        )
        weight, bias, low, scale = _table(layout)
        kw: dict[str, Any] = {"dtype": dtype, "device": device}
        limits = torch.tensor(layout.prismatic_limits, dtype=torch.float64).reshape(-1, 2)
        matrix = _basis.revolute_matrix(layout.basis, layout.alpha, torch.float64)
        return cls(
            sizes=tuple(sizes),
            rev=tuple(k for k, t in enumerate(layout.joint_types) if t == "revolute"),
            pri=tuple(k for k, t in enumerate(layout.joint_types) if t == "prismatic"),
            prismatic=layout.prismatic,
            basis_matrix=matrix.to(**kw),
            prismatic_low=limits[:, 0].to(**kw),
            prismatic_high=limits[:, 1].to(**kw),
            all_revolute=all(t == "revolute" for t in layout.joint_types),
            weight=weight.to(**kw),
            bias=bias.to(**kw),
            low=low.to(**kw),
            scale=scale.to(**kw),
            revolute=torch.tensor(
                [t == "revolute" for t in layout.joint_types], dtype=torch.bool, device=device
            ),
            da=split,
            db=d - split,
            na=math.prod(sizes[:split]),
            nb=math.prod(sizes[split:]),
            n_factors=nf,
            index_val=torch.cat(val, dim=1).reshape(-1).to(device),
            index_jac=torch.cat(jac, dim=1).reshape(-1).to(device),
            blocks=blocks,
            block_index=block_index,
        )


def features_x(theta: Tensor, c: EvalConstants) -> Tensor:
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
