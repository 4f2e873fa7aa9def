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

The contraction runs in one of several backends (:mod:`kbmap_torch._backends`: numpy for small
inference batches, few-kernel, block, low-rank, literal), chosen per call by one function,
``kbmap_torch._backends.select_backend``, from the batch size, grad mode, tracing, device and
the net's rank; all are tested against the literal contraction, the dense features and
``torch.func.jacrev`` in float64. This module keeps the parameters, the layout, the input
validation, fitting and model files. A 2-D input of the module's dtype skips conversion; its
finiteness is checked by one reduction.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import TYPE_CHECKING, Any

import torch
from torch import Tensor, nn

from . import basis as _basis
from ._backends import (
    Backend,
    EvalConstants,
    LowRankCache,
    contract_blocks,
    contract_lowrank,
    contract_reference,
    contract_small,
    joint_bases,
    khatri_rao,
    select_backend,
)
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
from ._small_eval import BoundSmallEvaluator, SmallEvaluator, is_functorch_wrapped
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
_F64 = torch.float64
_NUMPY = Backend.NUMPY  # (a module constant: compared on every call)
_CPU = torch.device("cpu")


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
        self._pri = [k for k, t in enumerate(self.joint_types) if t == "prismatic"]
        self.prismatic_limits: tuple[tuple[float, float], ...] = self._parse_limits(
            prismatic_limits
        )
        n_p = 2 if prismatic == "affine" else 3
        # the backends' constants per (dtype, device), the numpy evaluator per dtype, the net's
        # low-rank split (see _lowrank_factors)
        self._eval_cache: dict[tuple[torch.dtype, torch.device], EvalConstants] = {}
        self._numpy_cache: dict[torch.dtype, SmallEvaluator] = {}
        self._lowrank = LowRankCache()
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

    def _eval_constants(self, dtype: torch.dtype, device: torch.device) -> EvalConstants:
        """The backends' constants in ``dtype``/``device``, derived exactly from the layout (cached)."""
        key = (dtype, device)
        cached = self._eval_cache.get(key)
        if cached is None:
            cached = EvalConstants.build(self, dtype, device)
            self._eval_cache[key] = cached
        return cached

    def _inputs(self, theta: Any, dtype: torch.dtype | None) -> tuple[Tensor, torch.Size]:
        """``theta (..., d)`` validated and flattened to ``(B, d)``, in ``dtype`` (default: the
        module's, with the module's validation) on the module's device."""
        if dtype is None:
            return self._prepare(theta)
        t = as_float_tensor(theta, "theta")
        check_last_dim(t, self.n_joints, "theta")
        check_finite(t, "theta")
        return flatten(t.to(dtype=dtype, device=self.device))

    def joint_bases(
        self, theta: Any, *, derivative: bool = False, dtype: torch.dtype | None = None
    ) -> list[Tensor]:
        """The per-joint basis vectors: ``theta (..., n_joints) -> [φ_k(θ_k) (..., n_k)]``, one
        per joint in chain order (``n_k`` = ``sizes[k]``), or their derivatives ``dφ_k/dθ_k``.

        ``features`` is their row-wise Kronecker product (joint 1 most significant). ``dtype``
        (e.g. ``torch.float64`` for a float32 module): computed in that dtype from exactly
        derived constants; default the module's dtype.
        """
        t, batch = self._inputs(theta, dtype)
        c = self._eval_constants(t.dtype, t.device)
        phis, dphis = self._bases(t, c, derivative)
        rows = dphis if dphis is not None else phis
        return rows if len(batch) == 1 else [unflatten(v, batch) for v in rows]

    @staticmethod
    def _bases(
        t: Tensor, c: EvalConstants, with_derivative: bool
    ) -> tuple[list[Tensor], list[Tensor] | None]:
        m, lo, hi = c.basis_matrix, c.prismatic_low, c.prismatic_high
        return joint_bases(t, m, lo, hi, c.rev, c.pri, c.prismatic, with_derivative)

    def _feature_rows(self, t: Tensor, c: EvalConstants) -> Tensor:
        """``features`` of validated ``t (B, d)`` in the constants' dtype: ``(B, N)``."""
        check_memory(
            t.shape[0] * self.num_control_points,
            t.element_size(),
            f"features: the ({t.shape[0]}, {self.num_control_points}) feature matrix",
            "evaluate with forward(), which never builds it",
        )
        return khatri_rao(self._bases(t, c, False)[0])

    def features(self, theta: Any, *, dtype: torch.dtype | None = None) -> Tensor:
        """The dense feature matrix ``W``: ``theta (..., n_joints) -> (..., num_control_points)``.

        ``forward(theta) == features(theta) @ control_net``: the model is linear in its control
        net, and ``W`` is what fitting and the online learners use. ``dtype`` (e.g.
        ``torch.float64`` for a float32 module): computed in that dtype from exactly derived
        constants; default the module's dtype. Memory grows as ``B · 3^d`` (refused past
        :func:`kbmap_torch._batch.memory_limit`): for evaluation use ``forward``.
        """
        t, batch = self._inputs(theta, dtype)
        return unflatten(self._feature_rows(t, self._eval_constants(t.dtype, t.device)), batch)

    # ------------------------------------------------------------------ evaluation backends
    def _lowrank_factors(self) -> tuple[Tensor, Tensor] | None:
        """The net's low-rank split (``kbmap_torch._backends.LowRankCache.factors``), or None."""
        net = self.control_net
        return self._lowrank.factors(net, self._eval_constants(net.dtype, net.device))

    def _select(
        self, t: Tensor, with_jacobian: bool, net: Tensor, native: bool = False, cpu: bool = False
    ) -> Backend:
        """The backend for ``t (B, d)`` (``native``: passed as given, not converted; then
        ``cpu``: ``t`` and the net are on the CPU)."""
        traced = (
            type(t) is not Tensor
            or torch.compiler.is_compiling()
            or torch.jit.is_tracing()
            or is_functorch_wrapped(t)
        )
        if not native:
            cpu = t.is_cpu and net.is_cpu
        return select_backend(
            t.shape[0],
            with_jacobian,
            len(self.joint_types),
            native=native and cpu and not traced and not t.is_neg(),
            cpu=cpu,
            graph=torch.is_grad_enabled() and (t.requires_grad or net.requires_grad),
            traced=traced,
            low_rank=True,
        )

    def _contract(
        self, t: Tensor, with_jacobian: bool, backend: Backend | str | None = None
    ) -> tuple[Tensor, Tensor | None]:
        """Value ``(B, out)`` and, if asked, Jacobian ``(B, out, d)`` of validated ``t (B, d)``
        by ``backend`` (a :class:`Backend` or its name; default: the torch backend
        :func:`select_backend` picks)."""
        net = self.control_net
        if type(backend) is str:
            backend = Backend(backend)
        if backend is None or backend is Backend.NUMPY:
            backend = self._select(t, with_jacobian, net)
        c = self._eval_constants(t.dtype, t.device)
        if backend is Backend.LOW_RANK:
            factors = self._lowrank.factors(net, c)
            if factors is not None:
                return contract_lowrank(factors, c, t, with_jacobian)
            backend = select_backend(
                t.shape[0], with_jacobian, self.n_joints,
                native=False, cpu=False, graph=False, traced=False, low_rank=False,
            )  # fmt: skip
        if backend is Backend.BLOCK:
            return contract_blocks(net, c, t, with_jacobian)
        if backend is Backend.LITERAL:
            return contract_reference(net, c, t, with_jacobian)
        return contract_small(net, c, t, with_jacobian)

    def _contract_reference(self, t: Tensor, with_jacobian: bool) -> tuple[Tensor, Tensor | None]:
        """The literal contraction (``kbmap_torch._backends.contract_reference``): the reference."""
        return self._contract(t, with_jacobian, Backend.LITERAL)

    def _contract_small(self, t: Tensor, with_jacobian: bool) -> tuple[Tensor, Tensor | None]:
        """The few-kernel torch backend (``kbmap_torch._backends.contract_small``)."""
        return self._contract(t, with_jacobian, Backend.FEW_KERNEL)

    def _numpy_evaluator(self) -> SmallEvaluator:
        """The numpy evaluator of the module's dtype (CPU; cached; also used by the IK's
        small-problem loop, which calls ``evaluate`` on arrays directly)."""
        dtype = self.control_net.dtype
        ev = self._numpy_cache.get(dtype)
        if ev is None:
            width = self.prismatic_high - self.prismatic_low
            ev = SmallEvaluator(
                self._eval_constants(dtype, _CPU),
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
        """The numpy backend (:mod:`kbmap_torch._small_eval`) on ``theta (B, d)``, or ``None``
        when :func:`select_backend` does not choose it or ``theta`` fails the validation (the
        torch path then raises the error)."""
        return self._evaluate(theta, with_jacobian, numpy_only=True)

    def _evaluate(
        self, theta: Any, with_jacobian: bool, numpy_only: bool = False
    ) -> tuple[Tensor, Tensor | None] | Any:  # (None with numpy_only)
        """Value ``(..., out)`` and, if asked, Jacobian ``(..., out, d)`` of ``theta (..., d)``
        (``numpy_only``: the numpy backend's result, or None where another would run)."""
        net = self.control_net
        cpu = isinstance(theta, Tensor) and theta.is_cpu and net.is_cpu
        if not (  # native: a (B, d) tensor of the net's dtype and device, used as it is
            isinstance(theta, Tensor)
            and theta.dtype == net.dtype
            and theta.dim() == 2
            and theta.shape[1] == len(self.joint_types)
            and (cpu or theta.device == net.device)
        ):
            if numpy_only:
                return None
            t, batch = self._prepare(theta)
            value, jac = self._contract(t, with_jacobian, self._select(t, with_jacobian, net))
            return unflatten(value, batch), (unflatten(jac, batch) if jac is not None else None)
        backend = self._select(theta, with_jacobian, net, True, cpu)
        if backend is _NUMPY:
            ev = self._numpy_cache.get(net.dtype) or self._numpy_evaluator()
            th = theta.detach().numpy() if theta.requires_grad else theta.numpy()
            if not self.validate or ev.valid(th):
                v_np, j_np = ev.evaluate(th, net, with_jacobian)
                return torch.from_numpy(v_np), (
                    torch.from_numpy(j_np) if j_np is not None else None
                )
            backend = Backend.FEW_KERNEL  # an invalid input: the validation below raises
        if numpy_only:
            return None
        if self.validate:
            self._validate(theta)
        return self._contract(theta, with_jacobian, backend)

    def forward(self, theta: Tensor) -> Tensor:
        """``theta (..., n_joints) -> (..., out_features)``: factorised evaluation of eq. (3)."""
        return self._evaluate(theta, False)[0]

    def jacobian(self, theta: Tensor) -> Tensor:
        """Analytic Jacobian (Appendix IV): ``theta (..., n_joints) -> (..., out_features, n_joints)``."""
        return self.forward_and_jacobian(theta)[1]

    def forward_and_jacobian(self, theta: Tensor) -> tuple[Tensor, Tensor]:
        """Both at the cost of two GEMMs: ``(..., out_features)`` and ``(..., out_features, n_joints)``."""
        value, jac = self._evaluate(theta, True)
        assert jac is not None
        return value, jac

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
        w_mat = self._feature_rows(th.detach().to(_CPU, _F64), self._eval_constants(_F64, _CPU))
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
