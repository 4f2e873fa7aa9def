"""Robots: URDF loading with clean-up, DH tables as URDF, and shipped arms.

* :func:`load_urdf` builds a :class:`Robot` (a pytorch-kinematics ``SerialChain`` plus joint
  types and finite sampling limits) from a URDF path, bytes or string.
* :func:`dh_urdf` writes a kinematics-only URDF for a standard or modified DH table, so DH arms
  take the same path as every other robot.
* :func:`load` / :func:`available`: arms shipped as package data (``paper_2r``, ``paper_6r``,
  ``puma560``, ``ur5``, ``iiwa14``, ``panda``, ``stanford``, ``cobra600``), generated from
  published parameter tables (see each file's leading comment).

Example::

    from kbmap_torch.robots import load
    robot = load("paper_6r")
    x = robot.position(theta)          # theta (..., 6) -> (..., 3)
"""

from __future__ import annotations

from ._catalog import CATALOG as CATALOG
from ._catalog import available as available
from ._catalog import load as load
from ._dh import dh_urdf as dh_urdf
from ._robot import JointLimitWarning as JointLimitWarning
from ._robot import Robot as Robot
from ._robot import URDFWarning as URDFWarning
from ._urdf import load_urdf as load_urdf
from ._writer import URDFJoint as URDFJoint
from ._writer import write_urdf as write_urdf

__all__ = [
    "CATALOG",
    "JointLimitWarning",
    "Robot",
    "URDFJoint",
    "URDFWarning",
    "available",
    "dh_urdf",
    "load",
    "load_urdf",
    "write_urdf",
]
