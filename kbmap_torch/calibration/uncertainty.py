r"""An error bound per query, calibrated on held-out residuals: :class:`ErrorBound`.

A covariance of the fitted parameters says how well the *model* is determined, not how wrong
it is: unmodelled effects dominate real calibrations. So the bound is calibrated on what the
model actually got wrong on rows it had not seen -- the held-out residuals of the region folds
(:func:`~kbmap_torch.calibration.selection.region_folds`) or of the validation set -- and grows
with the distance from the measured configurations, the way those residuals grew:

1. each held-out row ``j`` has its position error ``e_j`` (m; the measured point, the frame
   origin, or the worst marker) and its distance ``δ_j`` to the nearest configuration its
   model was fitted on (normalised joint space,
   :func:`~kbmap_torch.calibration.selection.nearest_distance`);
2. the error scale ``s(δ)² = a + b δ²`` (``b ≥ 0``, ``a`` at least the model's mean squared
   error on its own training rows) by least squares of ``e_j²`` on ``[1, δ_j²]`` (the mean
   squared error as it grows with the distance);
   With cross-validation the caller passes the residuals of both the region and the
   random-row folds: the first at extrapolation distances, the second at interpolation ones,
   so both ends of ``s(δ)`` are measured (each training row appears once in each);
3. the bound at level ``L``: ``q_L · s(δ(θ))``, where ``q_L`` is the ``⌈(n + 1) L⌉``-th
   smallest of the ratios ``e_j / s(δ_j)`` (the split-conformal quantile: for a query
   exchangeable with the held-out rows the bound holds with probability ``≥ L``; ``inf`` when
   ``n`` is too small for the level). ``a, b`` are fitted on the same residuals (two numbers;
   a mild optimism, measured in the benchmark on region splits of the shipped data).

``δ(θ)`` of a query is its distance to the configurations the final model was fitted on.
Cost per query block: one ``(q, m)`` distance matrix.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import torch
from torch import Tensor

from .selection import nearest_distance

__all__ = ["ErrorBound"]

F64 = torch.float64


@dataclass(frozen=True, eq=False)
class ErrorBound:
    """The calibrated error bound of a model (see the module docstring).

    Attributes:
        reference: ``(r, d)`` the configurations the model was fitted on (rad, m).
        scale: ``(d,)`` the joint normalisation of the distances.
        a: ``m²``, the squared error scale at a measured configuration.
        b: ``m²`` per unit of squared normalised distance.
        ratios: ``(n,)`` sorted held-out ``e_j / s(δ_j)``.
    """

    reference: Tensor
    scale: Tensor
    a: float
    b: float
    ratios: Tensor

    @classmethod
    def fit(
        cls,
        errors: Tensor,
        distances: Tensor,
        reference: Tensor,
        scale: Tensor,
        floor: float = 0.0,
    ) -> ErrorBound:
        """From held-out ``errors (n,)`` (m) at ``distances (n,)`` to their fitting rows;
        ``floor`` (m²): the least ``a`` (the model's mean squared error on the rows it was
        fitted on: no held-out row sits at distance 0, where a new measurement of a measured
        configuration does)."""
        e2 = errors.to(F64).pow(2)
        d2 = distances.to(F64).pow(2)
        if e2.shape != d2.shape or e2.dim() != 1 or e2.numel() < 1:
            raise ValueError(
                f"errors, distances: expected equal shapes (n,), got {tuple(errors.shape)}, "
                f"{tuple(distances.shape)}"
            )
        a, b = _nonnegative_line(d2, e2, max(float(floor), 0.0))
        s = (a + b * d2).sqrt()
        ratios = torch.where(s > 0, errors.to(F64).abs() / s.clamp_min(1e-300), 0.0)
        return cls(reference.to(F64).clone(), scale.to(F64).clone(), a, b, ratios.sort().values)

    @property
    def n(self) -> int:
        """Number of held-out rows the bound is calibrated on."""
        return int(self.ratios.numel())

    def quantile(self, level: float) -> float:
        """``q_L``: the ``⌈(n + 1) L⌉``-th smallest ratio (``inf`` if that exceeds ``n``)."""
        if not (isinstance(level, (int, float)) and 0.0 < float(level) < 1.0):
            raise ValueError(f"level must be a float in (0, 1), got {level!r}")
        rank = math.ceil((self.n + 1) * float(level))
        return math.inf if rank > self.n else float(self.ratios[rank - 1])

    def distance(self, theta: Tensor) -> Tensor:
        """``theta (q, d)`` -> ``(q,)`` normalised distance to the nearest fitted configuration."""
        return nearest_distance(theta, self.reference, self.scale)

    def __call__(self, theta: Tensor, level: float = 0.95) -> Tensor:
        """``theta (q, d)`` -> ``(q,)`` the bound (m) at ``level``."""
        q = self.quantile(level)
        d2 = self.distance(theta).pow(2)
        return q * (self.a + self.b * d2).sqrt()

    def state(self) -> dict[str, Any]:
        """Plain data (tensors, floats) for :meth:`from_state` (calibration files)."""
        return {
            "reference": self.reference.cpu(),
            "scale": self.scale.cpu(),
            "a": self.a,
            "b": self.b,
            "ratios": self.ratios.cpu(),
        }

    @classmethod
    def from_state(cls, st: dict[str, Any]) -> ErrorBound:
        """The inverse of :meth:`state`."""
        return cls(st["reference"], st["scale"], float(st["a"]), float(st["b"]), st["ratios"])


def _nonnegative_line(x: Tensor, y: Tensor, a_min: float = 0.0) -> tuple[float, float]:
    """``min Σ (a + b x - y)²`` over ``a ≥ a_min, b ≥ 0`` (2 variables, in closed form)."""
    xm, ym = float(x.mean()), float(y.mean())
    vx = float((x - xm).pow(2).sum())
    b = float(((x - xm) * (y - ym)).sum()) / vx if vx > 0 else 0.0
    a = ym - b * xm
    if b >= 0 and a >= a_min:
        return a, b
    cands = [(max(ym, a_min), 0.0)]  # b = 0
    sxx = float(x.pow(2).sum())
    if sxx > 0:  # a = a_min
        cands.append((a_min, max(float((x * (y - a_min)).sum()) / sxx, 0.0)))
    return min(cands, key=lambda ab: float((ab[0] + ab[1] * x - y).pow(2).sum()))
