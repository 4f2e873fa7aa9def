"""Franka Research 3, eye-in-hand checkerboard poses (Nadeau 2024): real measurements.

114 configurations of a Franka FR3 with a RealSense D405 on the hand, looking at a checkerboard
fixed on the table. Published by Philippe Nadeau in robot-arm-kinematic-calibration
(``Examples/calib_data.pickle``, commit 6e0292a, MIT, see ``LICENSE``, which stays with the
data); ``calib_data.csv`` is a lossless conversion, ``SOURCE.md`` gives the provenance,
columns and caveats.

Frames: the measurement is the camera's pose in the board frame (``cam_T``), i.e. a pose of
a frame rigidly attached to the end link, seen from a fixed unknown frame: exactly the
``(m, 4, 4)`` form of :func:`kbmap_torch.calibration.calibrate`. ``tcp_T`` is *not* a
measurement: it is the controller's own nominal forward kinematics (SOURCE.md).

Example::

    from kbmap_torch.datasets import load_franka_fr3
    data = load_franka_fr3()
    data.theta.shape, data.camera_poses.shape      # (114, 7), (114, 4, 4)
"""

from __future__ import annotations

import csv
import hashlib
import io
from dataclasses import dataclass
from importlib import resources

import torch
from torch import Tensor

__all__ = ["CSV_SHA256", "FrankaFR3Data", "load_franka_fr3"]

CSV_SHA256 = "0c67be2195c3b87c1bccc7919691e4393e9abc0c583f47d8df50a6c813059047"
"""sha256 of the shipped ``calib_data.csv``."""
JOINT_NAMES = tuple(f"fr3_joint{i}" for i in range(1, 8))
CSV_NAME = "calib_data.csv"


@dataclass(frozen=True, eq=False)
class FrankaFR3Data:
    """The 114 samples.

    Attributes:
        theta: ``(m, 7)`` float64 joint angles (rad), chain order (``q1..q7``).
        camera_poses: ``(m, 4, 4)`` float64 camera pose in the checkerboard frame (m).
        tcp_poses: ``(m, 4, 4)`` float64 the controller's nominal TCP pose (base frame; not a
            measurement).
        joint_names: the column names of ``theta``.
    """

    theta: Tensor
    camera_poses: Tensor
    tcp_poses: Tensor
    joint_names: tuple[str, ...] = tuple(f"q{i}" for i in range(1, 8))

    def __len__(self) -> int:
        return int(self.theta.shape[0])


def csv_path() -> str:
    """File-system path of the shipped CSV (for the ``kbmap`` command line)."""
    return str(resources.files(__name__).joinpath(CSV_NAME))


def load_franka_fr3() -> FrankaFR3Data:
    """Load the data set, checking the CSV's sha256.

    Raises:
        ValueError: the file differs from the shipped one.
    """
    raw = resources.files(__name__).joinpath(CSV_NAME).read_bytes()
    digest = hashlib.sha256(raw).hexdigest()
    if digest != CSV_SHA256:
        raise ValueError(f"{CSV_NAME}: sha256 {digest} differs from the shipped {CSV_SHA256}")
    rows = list(csv.reader(io.StringIO(raw.decode("utf-8"))))
    header, body = rows[0], [r for r in rows[1:] if r]
    cols = {
        h: torch.tensor([float(r[i]) for r in body], dtype=torch.float64)
        for i, h in enumerate(header)
    }
    m = len(body)
    theta = torch.stack([cols[f"q{i}"] for i in range(1, 8)], dim=1)

    def poses(prefix: str) -> Tensor:
        t = torch.zeros(m, 4, 4, dtype=torch.float64)
        for i in range(3):
            for j in range(4):
                t[:, i, j] = cols[f"{prefix}_T_{i}{j}"]
        t[:, 3, 3] = 1.0
        return t

    return FrankaFR3Data(theta=theta, camera_poses=poses("cam"), tcp_poses=poses("tcp"))
