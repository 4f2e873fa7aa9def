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
from .calibration import fit_base_transform as fit_base_transform
from .calibration import fit_tool_offset as fit_tool_offset
from .calibration import with_base_transform as with_base_transform
from .calibration import with_tool_offset as with_tool_offset
from .data_files import DataTable as DataTable
from .data_files import read_data as read_data
from .data_files import write_data as write_data
from .evaluation import ErrorStats as ErrorStats
from .evaluation import RegionSpec as RegionSpec
from .evaluation import check_model_for_robot as check_model_for_robot
from .evaluation import error_stats as error_stats
from .evaluation import evaluate_on_data as evaluate_on_data
from .evaluation import evaluate_on_robot as evaluate_on_robot
from .evaluation import load_robot as load_robot
from .evaluation import parse_region as parse_region
from .evaluation import position_rotation_errors as position_rotation_errors
from .evaluation import sample_targets as sample_targets
from .fit import FitReport as FitReport
from .fit import UnderdeterminedFitWarning as UnderdeterminedFitWarning
from .ik import ChainModel as ChainModel
from .ik import DampedLeastSquaresIK as DampedLeastSquaresIK
from .ik import GradientIK as GradientIK
from .ik import IKModel as IKModel
from .ik import IKResult as IKResult
from .ik import differentiable_ik as differentiable_ik
from .io import ModelFile as ModelFile
from .io import load_model as load_model
from .io import load_model_file as load_model_file
from .io import save_model as save_model
from .layer import KBMapLayer as KBMapLayer
from .layer import parse_joint_types as parse_joint_types
from .online import RecursiveLeastSquares as RecursiveLeastSquares
from .online import compiled_step_available as compiled_step_available
from .online import minibatch_nlms as minibatch_nlms
from .online import nlms_update as nlms_update
from .pose import features_to_pose as features_to_pose
from .pose import pose_to_features as pose_to_features
from .pose import project_to_so3 as project_to_so3
from .robots import Robot as Robot
from .robots import load_urdf as load_urdf
from .tensor_train import TensorTrainKBMap as TensorTrainKBMap
from .tensor_train import TTFitReport as TTFitReport

__all__ = [
    "Calibration",
    "ChainModel",
    "DampedLeastSquaresIK",
    "DataTable",
    "ErrorStats",
    "FitReport",
    "GradientIK",
    "IKModel",
    "IKResult",
    "KBMapDtypeError",
    "KBMapLayer",
    "ModelFile",
    "RecursiveLeastSquares",
    "RegionSpec",
    "Robot",
    "TTFitReport",
    "TensorTrainKBMap",
    "UnderdeterminedFitWarning",
    "__version__",
    "check_model_for_robot",
    "calibrate",
    "compiled_step_available",
    "differentiable_ik",
    "error_stats",
    "evaluate_on_data",
    "evaluate_on_robot",
    "features_to_pose",
    "fit_base_transform",
    "fit_tool_offset",
    "load_model",
    "load_model_file",
    "load_robot",
    "load_urdf",
    "minibatch_nlms",
    "nlms_update",
    "parse_joint_types",
    "parse_region",
    "pose_to_features",
    "position_rotation_errors",
    "project_to_so3",
    "read_data",
    "robots",
    "sample_targets",
    "sampling",
    "save_model",
    "with_base_transform",
    "with_tool_offset",
    "write_data",
]
