"""kbmap_torch: Kinematic Bézier Maps for PyTorch (Ulbrich et al., "Kinematic Bézier Maps").

Learn a robot's forward kinematics exactly from samples, re-learn it online, and invert it.

Modules (one idea each, data flowing one way: robot -> sampling -> basis/model -> fit/online
-> IK): :mod:`~kbmap_torch.basis`, :mod:`~kbmap_torch.layer`, :mod:`~kbmap_torch.fit`,
:mod:`~kbmap_torch.pose`, :mod:`~kbmap_torch.robots`, :mod:`~kbmap_torch.sampling`,
:mod:`~kbmap_torch.online`, :mod:`~kbmap_torch.calibration`, :mod:`~kbmap_torch.ik`,
:mod:`~kbmap_torch.tensor_train`, :mod:`~kbmap_torch.io`, :mod:`~kbmap_torch.evaluation`
(regions, error statistics, a model measured on a robot or a data file). See docs/ARCHITECTURE.md.
"""

from __future__ import annotations

from . import robots as robots
from . import sampling as sampling
from ._batch import KBMapDtypeError as KBMapDtypeError
from ._version import __version__ as __version__
from .calibration import Calibration as Calibration
from .calibration import calibrate as calibrate
from .fit import FitReport as FitReport
from .fit import UnderdeterminedFitWarning as UnderdeterminedFitWarning
from .ik import ChainModel as ChainModel
from .ik import DampedLeastSquaresIK as DampedLeastSquaresIK
from .ik import GradientIK as GradientIK
from .ik import IKResult as IKResult
from .ik import differentiable_ik as differentiable_ik
from .io import load_model as load_model
from .io import save_model as save_model
from .layer import KBMapLayer as KBMapLayer
from .online import RecursiveLeastSquares as RecursiveLeastSquares
from .robots import Robot as Robot
from .robots import load_urdf as load_urdf
from .tensor_train import TensorTrainKBMap as TensorTrainKBMap
from .tensor_train import TTFitReport as TTFitReport

__all__ = [
    "Calibration",
    "ChainModel",
    "DampedLeastSquaresIK",
    "FitReport",
    "GradientIK",
    "IKResult",
    "KBMapDtypeError",
    "KBMapLayer",
    "RecursiveLeastSquares",
    "Robot",
    "TTFitReport",
    "TensorTrainKBMap",
    "UnderdeterminedFitWarning",
    "__version__",
    "calibrate",
    "differentiable_ik",
    "load_model",
    "load_urdf",
    "robots",
    "sampling",
    "save_model",
]
