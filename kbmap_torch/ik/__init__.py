"""Inverse kinematics on learned (or true) forward models.

The paper's third way to use a KB-Map (Introduction, approach 3; Appendix IV): invert the
learned model numerically with its analytic Jacobian.

* :class:`DampedLeastSquaresIK`: batched Levenberg-Marquardt with adaptive damping, restarts
  and joint limits (the fast one);
* :class:`GradientIK`: the same objective through autograd (Adam or L-BFGS), with an optional
  differentiable ``extra_cost(q)`` that can change between calls (rest posture, barriers);
* :func:`differentiable_ik`: solutions differentiable w.r.t. the targets and the model's
  parameters (implicit function theorem at the solution);
* :class:`IKModel`: the protocol a model must satisfy (``KBMapLayer`` does), and
  :class:`NumpyKinematics`, the optional numpy capability of the small-problem route;
  :class:`ChainModel` gives a pytorch-kinematics chain the same interface;
* :class:`IKResult`: solutions, convergence and errors, best and per restart;
* :class:`Damping`, :class:`Stopping`, :class:`Batching`, :class:`GradientStopping`: the
  solvers' option groups (frozen, keyword-only dataclasses).
"""

from __future__ import annotations

from ._common import IKResult as IKResult
from ._common import JointLimits as JointLimits
from ._common import geodesic_angle as geodesic_angle
from ._dls import DampedLeastSquaresIK as DampedLeastSquaresIK
from ._gradient import GradientIK as GradientIK
from ._implicit import differentiable_ik as differentiable_ik
from ._model import ChainModel as ChainModel
from ._model import IKModel as IKModel
from ._model import NumpyKinematics as NumpyKinematics
from ._options import Batching as Batching
from ._options import Damping as Damping
from ._options import GradientStopping as GradientStopping
from ._options import Stopping as Stopping

__all__ = [
    "Batching",
    "ChainModel",
    "DampedLeastSquaresIK",
    "Damping",
    "GradientIK",
    "GradientStopping",
    "IKModel",
    "IKResult",
    "JointLimits",
    "NumpyKinematics",
    "Stopping",
    "differentiable_ik",
    "geodesic_angle",
]
