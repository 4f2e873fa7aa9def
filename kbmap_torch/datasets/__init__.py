"""Real measurement data sets shipped with kbmap_torch (each with its source and licence)."""

from __future__ import annotations

from .franka_fr3 import FrankaFR3Data as FrankaFR3Data
from .franka_fr3 import load_franka_fr3 as load_franka_fr3
from .tiago_mocap import JOINT_NAMES as TIAGO_JOINT_NAMES
from .tiago_mocap import TiagoMocapSession as TiagoMocapSession
from .tiago_mocap import load_tiago_mocap as load_tiago_mocap
from .tiago_mocap import tiago_mocap_sessions as tiago_mocap_sessions

__all__ = [
    "FrankaFR3Data",
    "TIAGO_JOINT_NAMES",
    "TiagoMocapSession",
    "load_franka_fr3",
    "load_tiago_mocap",
    "tiago_mocap_sessions",
]
