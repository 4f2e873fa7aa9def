r"""Calibrate a real robot from its measurements (points, marker sets or poses; unknown frames).

One idea per module, lowest first:

* :mod:`~kbmap_torch.calibration.frames`: tool / base algebra on KB-Maps (exact control-net
  algebra), rigid registration of point sets, hand-eye ``A X = Y B`` in closed form;
* :mod:`~kbmap_torch.calibration.compliance`: the gravity-lever joint compliance and the
  bearing tilt under the same load;
* :mod:`~kbmap_torch.calibration.geometric`: joint-origin twists (joint offsets included),
  prismatic scale, frames and compliance fitted by Levenberg-Marquardt;
* :mod:`~kbmap_torch.calibration.chain`: the fitted chain (:class:`ChainFit`) and the models
  it becomes (:func:`chain_model`: an exact TT model, :class:`CompliantModel`,
  :class:`CompliantChain`), whose closed-form Jacobians live in ``_kinematics``;
* :mod:`~kbmap_torch.calibration.checks`: plausibility checks before and after the fit (units,
  degrees, joint order, copied rows, exceeded limits);
* :mod:`~kbmap_torch.calibration.pipeline`: :func:`calibrate` (candidates fitted and chosen on
  validation data or by cross-validation) and its :class:`Calibration` result;
* :mod:`~kbmap_torch.calibration.selection`: region folds (blocks of nearby configurations)
  and the one-standard-error choice;
* :mod:`~kbmap_torch.calibration.uncertainty`: the error bound per query, calibrated on
  held-out residuals;
* :mod:`~kbmap_torch.calibration.planning`: :func:`plan_poses`, which poses to measure;
* :mod:`~kbmap_torch.calibration.data`: measurements from CSV / NPZ files (for the CLI);
* :mod:`~kbmap_torch.calibration.calibrated_chain`: :class:`CalibratedChain`, the chain part of a
  calibration as plain data (what a URDF holds, what the online update moves);
* :mod:`~kbmap_torch.calibration.export`: :func:`export_urdf` and :func:`parameter_table`;
* :mod:`~kbmap_torch.calibration.update`: :func:`update_calibration`, predict-then-update
  with change detection.
"""

from __future__ import annotations

from typing import Any

import torch

from .calibrated_chain import CalibratedChain as CalibratedChain
from .candidates import CANDIDATES as CANDIDATES
from .chain import ChainFit as ChainFit
from .chain import CompliantChain as CompliantChain
from .chain import Identification as Identification
from .chain import chain_model as chain_model
from .chain import chain_predict as chain_predict
from .checks import PlausibilityWarning as PlausibilityWarning
from .checks import check_joint_origins as check_joint_origins
from .checks import check_measurements as check_measurements
from .checks import duplicate_groups as duplicate_groups
from .checks import group_folds as group_folds
from .compliance import CompliantModel as CompliantModel
from .compliance import GravityLever as GravityLever
from .data import calibration_report as calibration_report
from .data import evaluate_file as evaluate_file
from .data import is_calibration_file as is_calibration_file
from .data import plot_calibration_errors as plot_calibration_errors
from .data import read_like_training as read_like_training
from .data import read_measurements as read_measurements
from .export import ExportReport as ExportReport
from .export import export_urdf as export_urdf
from .export import parameter_table as parameter_table
from .frames import check_poses as check_poses
from .frames import fit_base_transform as fit_base_transform
from .frames import fit_tool_offset as fit_tool_offset
from .frames import hand_eye as hand_eye
from .frames import invert_rigid as invert_rigid
from .frames import make_rigid as make_rigid
from .frames import register_points as register_points
from .frames import with_base_transform as with_base_transform
from .frames import with_tool_offset as with_tool_offset
from .geometric import fit_chain as fit_chain
from .pipeline import calibrate as calibrate
from .planning import identification_jacobian as identification_jacobian
from .planning import plan_poses as plan_poses
from .result import Calibration as Calibration
from .result import CalibrationCandidate as CalibrationCandidate
from .result import measurement_errors as measurement_errors
from .selection import OneSEChoice as OneSEChoice
from .selection import joint_scale as joint_scale
from .selection import nearest_distance as nearest_distance
from .selection import one_standard_error as one_standard_error
from .selection import region_folds as region_folds
from .uncertainty import ErrorBound as ErrorBound
from .update import CalibrationUpdate as CalibrationUpdate
from .update import cusum_threshold as cusum_threshold
from .update import update_calibration as update_calibration

__all__ = [
    "CANDIDATES",
    "CalibratedChain",
    "Calibration",
    "CalibrationCandidate",
    "CalibrationUpdate",
    "ChainFit",
    "CompliantChain",
    "CompliantModel",
    "ErrorBound",
    "ExportReport",
    "GravityLever",
    "Identification",
    "OneSEChoice",
    "PlausibilityWarning",
    "calibrate",
    "calibration_report",
    "chain_model",
    "chain_predict",
    "check_joint_origins",
    "check_measurements",
    "check_poses",
    "cusum_threshold",
    "duplicate_groups",
    "evaluate_file",
    "export_urdf",
    "is_calibration_file",
    "plot_calibration_errors",
    "read_like_training",
    "read_measurements",
    "fit_base_transform",
    "fit_chain",
    "fit_tool_offset",
    "group_folds",
    "hand_eye",
    "identification_jacobian",
    "invert_rigid",
    "joint_scale",
    "make_rigid",
    "measurement_errors",
    "nearest_distance",
    "one_standard_error",
    "parameter_table",
    "plan_poses",
    "region_folds",
    "register_points",
    "update_calibration",
    "with_base_transform",
    "with_tool_offset",
]


def _register_model_files() -> None:
    """``save_model`` / ``load_model_file`` write and read the calibrated model classes."""
    from ..io import register_model_class
    from .model_state import model_from_state, model_state

    def build(state: dict[str, Any], dtype: torch.dtype | None) -> torch.nn.Module:
        model = model_from_state(state)
        return model if dtype is None else model.to(dtype=dtype)

    for cls in (CompliantModel, CompliantChain):
        register_model_class(cls, model_state, build)


_register_model_files()
