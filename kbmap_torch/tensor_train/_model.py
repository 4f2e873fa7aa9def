r"""The :class:`TensorTrainKBMap` module: ``f(θ) = L · C_1(θ_1) ⋯ C_d(θ_d) · R``.

Parameters ``left (p, r)``, ``cores[k] (n_k, r, r)``, ``right (r, q)``; ``theta (..., d) ->
(..., out_features)`` in ``d`` small matrix products per sample (:mod:`._kernels`). Built by
fitting (:mod:`._fit`), from a chain's geometry (:mod:`._geometry`), or from a dense
:class:`~kbmap_torch.KBMapLayer` by TT-SVD; converted back exactly by one change of basis per
joint (``3^d · out`` numbers).
"""

from __future__ import annotations

import math
import time
import warnings
from collections.abc import Sequence
from typing import Any

import torch
from torch import Tensor, nn

from .. import basis as _basis
from .._batch import (
    as_float_tensor,
    check_finite,
    check_last_dim,
    check_memory,
    flatten,
    unflatten,
    validate_finite,
)
from .._joints import (
    HALF_DTYPES,
    JointLayoutMixin,
    check_module_dtype,
    parse_joint_types,
)
from ..layer import KBMapLayer
from ..pose import POSE_FEATURES, features_to_pose
from ._fit import TTFitReport, _fit_starts, _Problem, _single_thread
from ._geometry import ChainGeometry, chain_geometry
from ._kernels import _evaluate_fast
from ._numpy import TTNumpyKinematics, small_batch

__all__ = ["LAYOUTS", "TensorTrainKBMap"]

LAYOUTS = ("vector", "pose", "points")
"""Output layouts of a :class:`TensorTrainKBMap` (package docstring, "Output layouts")."""
_INITS = ("auto", "rigid", "random", "prior", "current")
F64 = torch.float64
# M (3, 4) flattened row-major -> pose features [x, y, z, R00, R01, R02, R10, ..., R22].
_POSE_INDEX = (3, 7, 11, 0, 1, 2, 4, 5, 6, 8, 9, 10)


class TensorTrainKBMap(JointLayoutMixin, nn.Module):
    r"""A KB-Map whose control tensor is a tensor train: ``f(θ) = L · C_1(θ_1) ⋯ C_d(θ_d) · R``.

    Args:
        joint_types: ``"RRPRRR"`` or a sequence of ``"revolute"``/``"prismatic"``
            (``"continuous"`` counts as revolute), one per joint, in chain order.
        out_features: outputs per sample; 3 for a position model, 12 for a full-pose model
            (``[x, y, z, R00, ..., R22]``), ``3 n`` for ``layout="points"``.
        rank: the tensor-train rank ``r`` (4 represents every rigid chain exactly; larger
            ranks represent more, at ``n r²`` numbers per core).
        prismatic_limits: ``(low, high)`` per prismatic joint (a sequence of pairs in chain
            order, or ``(d_p, 2)``); the joint's feature is ``s = (2u - low - high) / (high -
            low)`` (the [-1, 1] image of the range, for conditioning). Default ``(0, 1)``.
        layout: ``"auto"`` (``"pose"`` when ``out_features == 12``, else ``"vector"``),
            ``"vector"``, ``"pose"`` or ``"points"``; see the module docstring.
        dtype: the module's floating dtype (default ``torch.get_default_dtype()``).

    Parameters: ``left (p, r)``, ``cores[k] (n_k, r, r)`` (``n_k = 3`` for a revolute joint
    over ``[1, cos θ, sin θ]``, 2 for a prismatic joint over ``[1, s]``), ``right (r, q)``.
    A fresh module is zero; build it with :meth:`fit`, :meth:`from_robot` or :meth:`from_dense`.

    Shapes: ``theta (..., d) -> (..., out_features)``; any leading batch dims; ``theta`` of any
    floating dtype is cast to the module's dtype.
    """

    left: nn.Parameter
    right: nn.Parameter
    prismatic_center: Tensor
    prismatic_half: Tensor
    out_index: Tensor

    def __init__(
        self,
        joint_types: str | Sequence[str],
        out_features: int = 3,
        *,
        rank: int = 4,
        prismatic_limits: Any = None,
        layout: str = "auto",
        dtype: torch.dtype | None = None,
        device: torch.device | str | None = None,
        validate: bool = True,
    ) -> None:
        super().__init__()
        self.joint_types: tuple[str, ...] = parse_joint_types(joint_types)
        if not isinstance(out_features, int) or isinstance(out_features, bool) or out_features < 1:
            raise ValueError(f"out_features must be a positive int, got {out_features!r}")
        if not isinstance(rank, int) or isinstance(rank, bool) or rank < 1:
            raise ValueError(f"rank must be a positive int, got {rank!r}")
        if layout == "auto":
            layout = "pose" if out_features == POSE_FEATURES else "vector"
        if layout not in LAYOUTS:
            raise ValueError(f"unknown layout {layout!r}; expected 'auto' or one of {LAYOUTS}")
        if layout == "pose" and out_features != POSE_FEATURES:
            raise ValueError(f"layout='pose' needs out_features=12, got {out_features}")
        if layout == "points" and out_features % 3:
            raise ValueError(
                f"layout='points' needs out_features = 3 * n_points, got {out_features}"
            )
        dtype = dtype if dtype is not None else torch.get_default_dtype()
        check_module_dtype(dtype, "TensorTrainKBMap")
        if not isinstance(validate, bool):
            raise ValueError(f"validate must be a bool, got {validate!r}")
        self.validate = validate
        self.out_features = out_features
        self.rank = rank
        self.layout = layout
        self._rev = [k for k, t in enumerate(self.joint_types) if t == "revolute"]
        self._pri = [k for k, t in enumerate(self.joint_types) if t == "prismatic"]
        self.prismatic_limits: tuple[tuple[float, float], ...] = self._parse_limits(
            prismatic_limits
        )
        if layout == "vector":
            self._p, self._q = out_features, 1
            index = list(range(out_features))
        elif layout == "pose":
            self._p, self._q = 3, 4
            index = list(_POSE_INDEX)
        else:
            self._p, self._q = 3, out_features // 3
            # output 3 i + a  <->  M[a, i]  (flattened row-major: a * q + i)
            index = [a * self._q + i for i in range(self._q) for a in range(3)]
        self._identity_index = index == list(range(out_features))
        self.sizes: tuple[int, ...] = tuple(3 if t == "revolute" else 2 for t in self.joint_types)
        n_params = self._p * rank + sum(self.sizes) * rank * rank + rank * self._q
        check_memory(
            n_params,
            torch.empty(0, dtype=dtype).element_size(),
            f"TensorTrainKBMap({self.joint_codes!r}, {out_features}, rank={rank}): the "
            f"{n_params} parameters",
            "use a smaller rank",
        )
        kw: dict[str, Any] = {"dtype": dtype, "device": device}
        self.register_buffer(
            "out_index", torch.tensor(index, dtype=torch.long, device=device), persistent=False
        )
        self.register_buffer(
            "prismatic_center", torch.empty(len(self._pri), **kw), persistent=False
        )
        self.register_buffer("prismatic_half", torch.empty(len(self._pri), **kw), persistent=False)
        self._reset_constants()
        self.left = nn.Parameter(torch.zeros(self._p, rank, **kw))
        self.cores = nn.ParameterList(
            [nn.Parameter(torch.zeros(n, rank, rank, **kw)) for n in self.sizes]
        )
        self.right = nn.Parameter(torch.zeros(rank, self._q, **kw))
        self._numpy_kin: TTNumpyKinematics | None = None

    # ------------------------------------------------------------------ configuration
    def _parse_limits(self, limits: Any) -> tuple[tuple[float, float], ...]:
        n = len(self._pri)
        if limits is None:
            pairs: list[tuple[float, float]] = [(0.0, 1.0)] * n
        else:
            try:
                arr = (
                    torch.as_tensor(limits, dtype=F64).reshape(-1, 2)
                    if len(limits)
                    else torch.zeros(0, 2)
                )
            except (TypeError, ValueError, RuntimeError) as exc:
                raise ValueError(
                    f"prismatic_limits: expected (low, high) pairs, got {limits!r}"
                ) from exc
            pairs = [(float(a), float(b)) for a, b in arr.tolist()]
        if len(pairs) != n:
            raise ValueError(
                f"prismatic_limits: expected {n} (low, high) pairs, one per prismatic joint, got {len(pairs)}"
            )
        for k, (lo, hi) in zip(self._pri, pairs, strict=True):
            if not (math.isfinite(lo) and math.isfinite(hi) and hi > lo):
                raise ValueError(
                    f"prismatic_limits for joint {k}: need finite low < high, got ({lo}, {hi})"
                )
        return tuple(pairs)

    def _reset_constants(self) -> None:
        ref = self.prismatic_center
        c = torch.tensor([(a + b) / 2 for a, b in self.prismatic_limits], dtype=F64)
        h = torch.tensor([(b - a) / 2 for a, b in self.prismatic_limits], dtype=F64)
        self.prismatic_center = c.to(dtype=ref.dtype, device=ref.device)
        self.prismatic_half = h.to(dtype=ref.dtype, device=ref.device)

    def _apply(self, fn: Any, recurse: bool = True) -> TensorTrainKBMap:  # type: ignore[override]
        # Refuse a half-precision conversion before anything is converted (a probe tensor
        # tells where ``fn`` sends a floating tensor).
        probe = fn(torch.empty(0, dtype=self.left.dtype, device=self.left.device))
        if isinstance(probe, Tensor) and probe.dtype in HALF_DTYPES:
            check_module_dtype(probe.dtype, "TensorTrainKBMap")
        # A dtype change would otherwise keep float32-rounded prismatic constants.
        super()._apply(fn, recurse)
        if self.prismatic_center.is_floating_point():
            self._reset_constants()
        self._numpy_kin = None
        return self

    def get_config(self) -> dict[str, Any]:
        """The constructor arguments (JSON-compatible) that rebuild this module's layout."""
        return {
            "joint_types": self.joint_codes,
            "out_features": self.out_features,
            "rank": self.rank,
            "prismatic_limits": [list(p) for p in self.prismatic_limits],
            "layout": self.layout,
        }

    @property
    def num_parameters(self) -> int:
        """Numbers stored: ``p r + Σ n_k r² + r q`` (vs ``3^d_r 2^d_p · out`` for a dense KB-Map)."""
        return sum(int(p.numel()) for p in self.parameters())

    @property
    def dtype(self) -> torch.dtype:
        return self.left.dtype

    @property
    def device(self) -> torch.device:
        return self.left.device

    def extra_repr(self) -> str:
        return (
            f"joint_types={self.joint_codes!r}, out_features={self.out_features}, rank={self.rank}, "
            f"layout={self.layout!r}"
            + (f", prismatic_limits={self.prismatic_limits}" if self._pri else "")
            + f", num_parameters={self.num_parameters}"
        )

    # ------------------------------------------------------------------ evaluation
    def _prepare(self, theta: Any, dtype: torch.dtype | None = None) -> tuple[Tensor, torch.Size]:
        t = as_float_tensor(theta, "theta")
        check_last_dim(t, self.n_joints, "theta")
        if self.validate:
            validate_finite(t, "theta")
        t = t.to(dtype=dtype or self.dtype, device=self.device)
        return flatten(t)

    def _joint_features(self, theta: Tensor, center: Tensor, half: Tensor) -> list[Tensor]:
        """Batch-first feature rows ``[(B, n_k)]`` (``[1, cos, sin]`` or ``[1, s]``), for fitting."""
        c, s = torch.cos(theta), torch.sin(theta)
        one = torch.ones_like(theta)
        rev = torch.stack([one, c, s], dim=-1)  # (B, d, 3); prismatic columns replaced below
        phis: list[Tensor] = [rev[:, k] for k in range(self.n_joints)]
        for j, k in enumerate(self._pri):
            phis[k] = torch.stack([one[:, k], (theta[:, k] - center[j]) / half[j]], dim=-1)
        return phis

    def _fast_features(
        self, theta: Tensor, derivative: bool
    ) -> tuple[list[list[Tensor]], list[list[Tensor]] | None]:
        """Batch-last non-constant feature rows per joint: ``[cos, sin]`` or ``[s]`` (each ``(B,)``)."""
        tt = theta.T.contiguous()  # (d, B)
        c, s = torch.cos(tt), torch.sin(tt)
        feats: list[list[Tensor]] = [[c[k], s[k]] for k in range(self.n_joints)]
        dfeats: list[list[Tensor]] | None = (
            [[-s[k], c[k]] for k in range(self.n_joints)] if derivative else None
        )
        if self._pri:
            center, half = self.prismatic_center.to(theta), self.prismatic_half.to(theta)
            for j, k in enumerate(self._pri):
                feats[k] = [(tt[k] - center[j]) / half[j]]
                if dfeats is not None:
                    dfeats[k] = [(1.0 / half[j]).expand(tt.shape[1])]
        return feats, dfeats

    def _to_out(self, m: Tensor) -> Tensor:
        """``(B, p, q, ...) -> (B, out, ...)`` in the layout's output order."""
        flat = m.reshape((m.shape[0], self._p * self._q) + tuple(m.shape[3:]))
        return flat if self._identity_index else flat[:, self.out_index]

    def _from_out(self, y: Tensor) -> Tensor:
        """``(B, out) -> (B, p, q)``: targets into the product's matrix layout."""
        m = torch.empty(y.shape[0], self._p * self._q, dtype=y.dtype, device=y.device)
        m[:, self.out_index.to(y.device)] = y
        return m.view(-1, self._p, self._q)

    def _objs(self) -> tuple[Tensor, ...]:
        """The parameters in train order (left, cores, right): cheaper than ``parameters()``."""
        return (self.left, *self.cores._parameters.values(), self.right)  # type: ignore[arg-type]

    def numpy_kinematics(self) -> TTNumpyKinematics | None:
        """The value and Jacobian in numpy (``kbmap_torch.ik.NumpyKinematics``; ``None`` off the
        CPU): :class:`~kbmap_torch.tensor_train._numpy.TTNumpyKinematics` on views of the
        parameters, so it stays valid when they change in place. Detached (no autograd)."""
        if self.left.device.type != "cpu":
            return None
        nk = self._numpy_kin
        if nk is None or nk.torch_dtype is not self.left.dtype or not nk.current(self):
            nk = self._numpy_kin = TTNumpyKinematics(self)
        return nk

    def forward(self, theta: Tensor) -> Tensor:
        """``theta (..., n_joints) -> (..., out_features)``: ``d`` small matrix products per sample.

        A small CPU batch ``(B, d)`` without an autograd graph to record runs in numpy
        (:func:`~kbmap_torch.tensor_train._numpy.small_batch`: the same products, fewer
        dispatches)."""
        fast = small_batch(self, theta, False)
        if fast is not None:
            return fast[0]
        return self._torch_path(theta, False)[0]

    def _torch_path(self, theta: Tensor, jacobian: bool) -> tuple[Tensor, Tensor | None]:
        """The torch evaluation (any batch and device, differentiable): the batch-last sweeps
        of :func:`~kbmap_torch.tensor_train._kernels._evaluate_fast`."""
        t, batch = self._prepare(theta)
        feats, dfeats = self._fast_features(t, jacobian)
        value, jac = _evaluate_fast(self.left, list(self.cores), self.right, feats, dfeats)
        out = unflatten(self._to_out(value.permute(2, 0, 1)), batch)
        if jac is None:
            return out, None
        return out, unflatten(self._to_out(jac.permute(3, 1, 2, 0)), batch)

    def jacobian(self, theta: Tensor) -> Tensor:
        """Analytic Jacobian: ``theta (..., n_joints) -> (..., out_features, n_joints)``."""
        return self.forward_and_jacobian(theta)[1]

    def forward_and_jacobian(self, theta: Tensor) -> tuple[Tensor, Tensor]:
        """Both in one right-to-left and one left-to-right sweep.

        ``∂f/∂θ_k = L C_1 ⋯ C_{k-1} C_k'(θ_k) C_{k+1} ⋯ C_d R``: the right sweep also forms
        ``C_k' W_{k+1}``, the left sweep the prefixes.

        A small CPU batch without an autograd graph runs in numpy (as :meth:`forward`).

        Returns:
            ``(..., out_features)`` and ``(..., out_features, n_joints)``.
        """
        fast = small_batch(self, theta, True)
        if fast is None:
            fast = self._torch_path(theta, True)
        assert fast[1] is not None
        return fast[0], fast[1]

    def pose(self, theta: Tensor, project: bool = True) -> Tensor:
        """For a pose-layout model: ``theta (..., n_joints) -> (..., 4, 4)``."""
        if self.layout != "pose":
            raise ValueError(f"pose() needs a layout='pose' model, this one is {self.layout!r}")
        return features_to_pose(self(theta), project=project)

    # ------------------------------------------------------------------ conversions
    def _params64(self) -> tuple[Tensor, list[Tensor], Tensor]:
        return (
            self.left.detach().to(F64).cpu(),
            [c.detach().to(F64).cpu() for c in self.cores],
            self.right.detach().to(F64).cpu(),
        )

    def _set_params(self, left: Tensor, cores: Sequence[Tensor], right: Tensor) -> None:
        with torch.no_grad():
            self.left.copy_(left.to(self.left))
            for p, c in zip(self.cores, cores, strict=True):
                p.copy_(c.to(p))
            self.right.copy_(right.to(self.right))

    def _change_of_basis(self, k: int, basis: str, alpha: float) -> Tensor:
        """``M_k`` with ``φ_KB(θ_k) = M_k @ φ_TT(θ_k)`` (float64; n_k x n_k)."""
        if self.joint_types[k] == "revolute":
            return _basis.revolute_matrix(basis, alpha, F64)
        # affine [1 - τ, τ] with τ = (s + 1) / 2  =>  [[1/2, -1/2], [1/2, 1/2]] @ [1, s]
        return torch.tensor([[0.5, -0.5], [0.5, 0.5]], dtype=F64)

    def to_dense(self, *, basis: str = "spline", alpha: float = math.pi / 3) -> KBMapLayer:
        """The exact dense :class:`KBMapLayer` (``3^d_r 2^d_p`` control points) of this model.

        Each core is re-expressed in the KB-Map basis (``G_KB[i] = Σ_l M⁻¹[l, i] G[l]``) and the
        train contracted; prismatic joints use the affine form with the same limits. Memory is
        ``3^d · out`` numbers: refused above 5e7.
        """
        n_points = math.prod(self.sizes)
        if n_points * self.out_features > 5e7:
            raise ValueError(
                f"to_dense: {n_points} control points x {self.out_features} outputs is too large"
            )
        layer = KBMapLayer(
            self.joint_types,
            self.out_features,
            basis=basis,
            alpha=alpha,
            prismatic_limits=list(self.prismatic_limits) if self._pri else None,
            prismatic="affine",
            dtype=self.dtype,
        )
        left, cores, right = self._params64()
        acc = left  # (p, N_so_far * r) -> carried as (p, N, r)
        acc = acc[:, None, :]
        for k, g in enumerate(cores):
            minv = torch.linalg.inv(self._change_of_basis(k, layer.basis, layer.alpha))
            h = torch.einsum("li,lac->iac", minv, g)  # core over the KB basis
            acc = torch.einsum("pna,iac->pnic", acc, h).reshape(acc.shape[0], -1, g.shape[2])
        m = torch.einsum("pnc,cq->npq", acc, right)  # (N, p, q)
        net = m.reshape(m.shape[0], -1)[:, self.out_index]
        with torch.no_grad():
            layer.control_net.copy_(net.to(layer.control_net))
        return layer

    @classmethod
    def from_dense(
        cls,
        layer: KBMapLayer,
        rank: int = 4,
        *,
        layout: str = "auto",
        dtype: torch.dtype | None = None,
    ) -> TensorTrainKBMap:
        """TT-SVD of a dense KB-Map's control tensor (exact when its TT ranks are ≤ ``rank``).

        Warns (``UserWarning``) with the relative Frobenius error when truncation discards more
        than 1e-10 of the tensor's norm.

        The control net is first re-expressed over the trigonometric basis (a per-joint change
        of basis), then split left to right by truncated SVDs; bonds of lower rank are padded
        with zeros. A rigid chain's KB-Map is reproduced exactly with ``rank=4``.

        Raises:
            ValueError: for a ``prismatic="quadratic"`` layer (its degree-2 joints have no
                affine cores).
        """
        if not isinstance(layer, KBMapLayer):
            raise ValueError(f"from_dense: expected a KBMapLayer, got {type(layer).__name__}")
        if layer.prismatic != "affine" and any(t == "prismatic" for t in layer.joint_types):
            raise ValueError(
                "from_dense: prismatic='quadratic' layers are not supported (degree-2 prismatic "
                "joints have no affine cores); use prismatic='affine'"
            )
        model = cls(
            layer.joint_types,
            layer.out_features,
            rank=rank,
            prismatic_limits=list(layer.prismatic_limits) if layer.prismatic_limits else None,
            layout=layout,
            dtype=dtype if dtype is not None else layer.dtype,
        )
        net = layer.control_net.detach().to(F64).cpu()  # (N, out)
        n_ctrl = net.shape[0]
        m = torch.empty(n_ctrl, model._p * model._q, dtype=F64)
        m[:, model.out_index] = net
        t = m.reshape(*layer.sizes, model._p, model._q)
        d = model.n_joints
        # over the TT basis: T[l...] = Σ_i Π_k M_k[i_k, l_k] G[i...]
        for k in range(d):
            mk = model._change_of_basis(k, layer.basis, layer.alpha)
            t = torch.movedim(torch.tensordot(t, mk, dims=([k], [0])), -1, k)
        # order (p, n_1, ..., n_d, q) and sweep left to right
        t = torch.movedim(t, d, 0)  # (p, n_1..n_d, q)
        p, q = model._p, model._q
        total = float((t**2).sum())
        u, s, vh = torch.linalg.svd(t.reshape(p, -1), full_matrices=False)
        r0 = min(rank, s.numel())
        discarded = float((s[r0:] ** 2).sum())
        left = torch.zeros(p, rank, dtype=F64)
        left[:, :r0] = u[:, :r0]
        rest = (s[:r0, None] * vh[:r0]).reshape(r0, -1)  # (r_prev, n_k ... q)
        cores = []
        r_prev = r0
        for k in range(d):
            nk = layer.sizes[k]
            u, s, vh = torch.linalg.svd(rest.reshape(r_prev * nk, -1), full_matrices=False)
            rk = min(rank, s.numel())
            discarded += float((s[rk:] ** 2).sum())
            g = torch.zeros(nk, rank, rank, dtype=F64)
            g[:, :r_prev, :rk] = u[:, :rk].reshape(r_prev, nk, rk).permute(1, 0, 2)
            cores.append(g)
            rest = s[:rk, None] * vh[:rk]
            r_prev = rk
        right = torch.zeros(rank, q, dtype=F64)
        right[:r_prev] = rest.reshape(r_prev, q)
        model._set_params(left, cores, right)
        # Each truncated SVD discards an orthogonal part, so the relative Frobenius error of the
        # whole control tensor is sqrt(Σ discarded σ² / ||T||²): say so instead of hiding it.
        rel = math.sqrt(discarded / total) if total > 0 else 0.0
        if rel > 1e-10:
            warnings.warn(
                f"from_dense: the control tensor has TT rank > {rank}; truncation discards "
                f"{rel:.3g} of its norm (relative Frobenius error), so the TT model is approximate",
                UserWarning,
                stacklevel=2,
            )
        return model

    @classmethod
    def from_robot(
        cls,
        robot: Any,
        outputs: str = "position",
        *,
        rank: int = 4,
        tool: Any = None,
        dtype: torch.dtype | None = None,
        device: torch.device | str | None = None,
    ) -> TensorTrainKBMap:
        """The exact nominal model of a serial chain, as cores (the prior for calibration).

        Walks the chain's frames: fixed transforms accumulate into the next joint's origin
        ``O_k``; joint ``k`` becomes ``O_k · Rot(axis_k, θ)`` (or ``O_k · Trans(axis_k u)``) as
        cores; the transform after the last joint goes into the right boundary. Geometry is
        taken from pytorch-kinematics' own offsets (parsed in float32 by pk, so compare against
        the pk chain, not the URDF text).

        Args:
            robot: a :class:`kbmap_torch.robots.Robot` or a ``pytorch_kinematics.SerialChain``.
            outputs: ``"position"`` (3 outputs, the end-link origin or ``tool``), ``"pose"``
                (12 outputs), or ``"points"`` (``tool (n, 3)`` points in the end frame,
                ``3 n`` outputs).
            rank: ≥ 4; extra bond dimensions are zero.
            tool: ``(3,)`` (position) or ``(n, 3)`` (points) tool point(s) in the end frame.
            dtype: the module's dtype (default: the default dtype).
            device: the module's device (built in float64 on the CPU, then moved).
        """
        if outputs not in ("position", "pose", "points"):
            raise ValueError(f"outputs must be 'position', 'pose' or 'points', got {outputs!r}")
        if rank < 4:
            raise ValueError(f"from_robot needs rank >= 4 (a rigid transform is 4x4), got {rank}")
        geom = chain_geometry(robot)  # the chain walk (fixed transforms folded into origins)
        if tool is None:
            tools = torch.zeros(1, 3, dtype=F64)
        else:
            raw = as_float_tensor(tool, "tool").detach().to(device="cpu", dtype=F64)
            want = "(3,)" if outputs == "position" else "(n, 3)"
            if raw.dim() not in (1, 2) or raw.shape[-1] != 3 or raw.numel() == 0:
                raise ValueError(
                    f"tool: expected shape {want} (point(s) in the end frame, metres), got "
                    f"{tuple(raw.shape)}"
                )
            check_finite(raw, "tool")
            tools = raw.reshape(-1, 3)
        if outputs == "position":
            if tools.shape[0] != 1:
                raise ValueError(
                    f"tool: expected shape (3,) for outputs='position', got {tuple(tools.shape)}"
                )
            out, layout = 3, "vector"
        elif outputs == "pose":
            if tool is not None:
                raise ValueError(
                    "tool: not used with outputs='pose' (append it to the chain instead)"
                )
            out, layout = POSE_FEATURES, "pose"
        else:
            out, layout = 3 * tools.shape[0], "points"
        model = cls(
            geom.joint_types,
            out,
            rank=rank,
            prismatic_limits=list(geom.prismatic_limits) or None,
            layout=layout,
            dtype=dtype,
        )
        t_end = geom.end
        left = torch.zeros(3, rank, dtype=F64)
        left[:, :3] = torch.eye(3, dtype=F64)
        if layout == "pose":
            right4 = t_end
        else:
            pts = torch.cat([tools.T, torch.ones(1, tools.shape[0], dtype=F64)], dim=0)  # (4, n)
            right4 = t_end @ pts
        right = torch.zeros(rank, right4.shape[1], dtype=F64)
        right[:4] = right4
        model._set_params(left, geom.cores(rank=rank), right)
        return model.to(device) if device is not None else model

    @classmethod
    def from_geometry(
        cls,
        geometry: ChainGeometry,
        *,
        left: Tensor | None = None,
        points: Tensor | None = None,
        origins: Tensor | None = None,
        prismatic_scale: Tensor | None = None,
        rank: int = 4,
        dtype: torch.dtype | None = None,
    ) -> TensorTrainKBMap:
        """The exact TT model of a (possibly perturbed) rigid chain with a base frame and points.

        ``f(θ) = left · O_1 J_1(θ_1) ⋯ O_d J_d(θ_d) · T_end · [points; 1]``.

        Args:
            geometry: the chain (:func:`chain_geometry`).
            left: ``(3, 4)`` output rows of the base transform (default ``[I | 0]``).
            points: ``(3,)`` one tool point (``layout="vector"``, 3 outputs) or ``(n, 3)``
                points of the end body (``layout="points"``, ``3 n`` outputs); default the
                end-frame origin.
            origins, prismatic_scale: as :meth:`ChainGeometry.cores`.
            rank: ≥ 4.
            dtype: the module's dtype (default: the default dtype).
        """
        lft = torch.eye(3, 4, dtype=F64) if left is None else as_float_tensor(left, "left").to(F64)
        if tuple(lft.shape) != (3, 4):
            raise ValueError(f"left: expected shape (3, 4), got {tuple(lft.shape)}")
        if points is None:
            pts, layout = torch.zeros(1, 3, dtype=F64), "vector"
        else:
            pts = as_float_tensor(points, "points").to(F64)
            layout = "vector" if pts.dim() == 1 else "points"
            pts = pts.reshape(-1, 3)
        if layout == "vector" and pts.shape[0] != 1:
            raise ValueError(f"points: expected (3,) or (n, 3), got {tuple(pts.shape)}")
        cores = geometry.cores(
            None if origins is None else origins.detach().to(F64),
            None if prismatic_scale is None else prismatic_scale.detach().to(F64),
            rank=rank,
        )
        model = cls(
            geometry.joint_types,
            3 * pts.shape[0],
            rank=rank,
            prismatic_limits=list(geometry.prismatic_limits) or None,
            layout=layout,
            dtype=dtype,
        )
        left_r = torch.zeros(3, rank, dtype=F64)
        left_r[:, :4] = lft
        hom = torch.cat([pts.T, torch.ones(1, pts.shape[0], dtype=F64)], dim=0)  # (4, n)
        right = torch.zeros(rank, pts.shape[0], dtype=F64)
        right[:4] = geometry.end.to(F64) @ hom
        model._set_params(left_r, cores, right)
        return model

    # ------------------------------------------------------------------ fitting
    def _fit_data(
        self, theta: Any, target: Any, sample_weight: Any
    ) -> tuple[Tensor, Tensor, Tensor | None]:
        """:meth:`fit`'s data, checked: ``theta (m, d)``, ``target (m, out)``, weights ``(m,)``
        (float64, CPU)."""
        th = as_float_tensor(theta, "theta").to(F64).cpu()
        if th.dim() != 2 or th.shape[1] != self.n_joints:
            raise ValueError(f"theta: expected shape (m, {self.n_joints}), got {tuple(th.shape)}")
        y = as_float_tensor(target, "target").to(F64).cpu()
        if y.dim() != 2 or y.shape[1] != self.out_features:
            raise ValueError(
                f"target: expected shape (m, {self.out_features}), got {tuple(y.shape)}"
            )
        if y.shape[0] != th.shape[0]:
            raise ValueError(f"theta has {th.shape[0]} samples but target has {y.shape[0]}")
        if th.shape[0] == 0:
            raise ValueError("cannot fit from 0 samples")
        check_finite(th, "theta")
        check_finite(y, "target")
        sw = None
        if sample_weight is not None:
            sw = as_float_tensor(sample_weight, "sample_weight").to(F64).cpu().reshape(-1)
            if sw.shape[0] != th.shape[0]:
                raise ValueError(
                    f"sample_weight: expected {th.shape[0]} weights, got {sw.shape[0]}"
                )
            check_finite(sw, "sample_weight")
            if bool((sw < 0).any()):
                raise ValueError("sample_weight: weights must be non-negative")
            if not bool((sw > 0).any()):
                raise ValueError("sample_weight: all weights are zero")
        return th, y, sw

    def _prior_cores(self, prior: Any) -> list[Tensor] | None:
        """:meth:`fit`'s ``prior``, checked against this model: its cores (float64, CPU)."""
        if prior is None:
            return None
        if not isinstance(prior, TensorTrainKBMap):
            raise ValueError(f"prior: expected a TensorTrainKBMap, got {type(prior).__name__}")
        if prior.joint_types != self.joint_types or prior.rank != self.rank:
            raise ValueError(
                f"prior has joints {prior.joint_codes!r} / rank {prior.rank}, this model "
                f"{self.joint_codes!r} / rank {self.rank}"
            )
        if prior.prismatic_limits != self.prismatic_limits:
            raise ValueError(
                f"prior has prismatic_limits {prior.prismatic_limits}, this model {self.prismatic_limits}"
            )
        return [c.detach().to(F64).cpu() for c in prior.cores]

    def fit(
        self,
        theta: Tensor,
        target: Tensor,
        *,
        prior: TensorTrainKBMap | None = None,
        ridge: float = 0.0,
        restarts: int | None = None,
        max_iterations: int = 200,
        als_sweeps: int = 0,
        init: str = "auto",
        tol: float | None = None,
        generator: torch.Generator | None = None,
        sample_weight: Tensor | None = None,
    ) -> TTFitReport:
        r"""Nonlinear least squares for all cores and boundaries, in float64; writes the result.

        Minimises ``Σ_j w_j ||f(θ_j) - y_j||² + λ · P(cores)`` where, with a ``prior``,
        ``P = Σ_k ||G_k - G_k^prior||²_F`` (the boundaries, i.e. the output frame and the tool
        point(s), stay free: calibration toward a nominal model), and without one
        ``P = ||all parameters||²`` (weight decay, balanced across the train).

        Each start: optional ALS sweeps (each core, then the boundaries, solved exactly with the
        others fixed), then Levenberg-Marquardt on all parameters with the analytic parameter
        Jacobian, the step ``δ = -(JᵀJ + λD + μI)⁻¹ (Jᵀe + λD(x - x_prior))`` (Nielsen's damping
        update; without a prior each accepted step is followed by a norm-balancing gauge move).
        Starts race: each gets up to 60 LM iterations, the one with the lowest objective then
        continues to ``max_iterations``; the race stops as soon as one start reaches ``tol``.

        Measured (noise-free positions, samples uniform in the joint limits, 16 random rigid
        starts of ≤ 150 LM iterations each; exact = whole-range max error ≤ 2e-9 m): iiwa14
        from 120 samples 14/16 starts exact (7/16 with 4 ALS sweeps first, so ALS is off by
        default: it drives starts into "swamps" where LM crawls), panda 120: 15/16, a random
        6R chain 120: 16/16, 9R 240: 10/16, 10R 300: 11/16.

        Args:
            theta: ``(m, n_joints)`` joint values.
            target: ``(m, out_features)`` observations.
            prior: a :class:`TensorTrainKBMap` of the same joint layout and rank (any output
                layout) whose cores the fit is pulled toward.
            ridge: λ ≥ 0 (in target units², like :meth:`KBMapLayer.fit_exact`).
            restarts: starts to try (default 8 without a prior, 1 with one). Start 0 is
                ``init``; further starts are random rigid chains.
            max_iterations: Levenberg-Marquardt iterations per start.
            als_sweeps: ALS sweeps before LM (left-to-right plus right-to-left counts as one;
                default 0, see above).
            init: ``"auto"`` (``"prior"`` if a prior is given else ``"rigid"``), ``"rigid"``
                (random rigid chains turned into cores), ``"random"`` (Gaussian cores),
                ``"prior"`` or ``"current"`` (this module's parameters).
            tol: train RMSE (target units) counted as an exact fit; default
                ``1e-9 · RMS(target)``.
            generator: a seeded ``torch.Generator`` for the random starts (``None``: one
                seeded with 0, so that a fit is repeatable and leaves the global RNG alone).
            sample_weight: ``(m,)`` non-negative weights.

        Returns:
            A :class:`TTFitReport`.
        """
        t0 = time.perf_counter()
        th, y, sw = self._fit_data(theta, target, sample_weight)
        if not (isinstance(ridge, (int, float)) and not isinstance(ridge, bool)) or not (
            math.isfinite(ridge) and ridge >= 0
        ):
            raise ValueError(f"ridge must be a finite float >= 0, got {ridge!r}")
        if init not in _INITS:
            raise ValueError(f"unknown init {init!r}; expected one of {_INITS}")
        if not isinstance(max_iterations, int) or max_iterations < 0:
            raise ValueError(f"max_iterations must be an int >= 0, got {max_iterations!r}")
        if not isinstance(als_sweeps, int) or als_sweeps < 0:
            raise ValueError(f"als_sweeps must be an int >= 0, got {als_sweeps!r}")
        prior_cores = self._prior_cores(prior)
        if init == "auto":
            init = "prior" if prior is not None else "rigid"
        if init == "prior" and prior is None:
            raise ValueError("init='prior' needs a prior")
        if restarts is None:
            restarts = 1 if init in ("prior", "current") else 8
        if not isinstance(restarts, int) or restarts < 1:
            raise ValueError(f"restarts must be an int >= 1, got {restarts!r}")

        problem = _Problem(self, th, y, sw, prior_cores, float(ridge))
        tol_eff = float(tol) if tol is not None else 1e-9 * problem.scale
        if not (math.isfinite(tol_eff) and tol_eff >= 0):
            raise ValueError(f"tol must be a finite float >= 0, got {tol!r}")

        with _single_thread():
            return _fit_starts(
                self,
                problem,
                prior,
                init,
                restarts,
                als_sweeps,
                max_iterations,
                tol_eff,
                torch.Generator().manual_seed(0) if generator is None else generator,
                t0,
            )
