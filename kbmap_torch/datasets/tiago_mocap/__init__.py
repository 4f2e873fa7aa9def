"""TIAGo arm + torso, Qualisys motion-capture static postures (Nov 2021): real measurements.

Recorded by Thanh Nguyen / CNRS / Toward (PAL TIAGo, LAAS), published in figaroh-examples
(``examples/tiago/data/calibration/mocap/``, Apache-2.0, see ``LICENSE-figaroh-plus.txt``). The
four CSV files and ``protocol.yaml`` in this directory are byte-identical copies of the upstream
files; ``SOURCE.md`` gives the commits, hashes, columns and caveats. If you use the data, keep
the Thanh Nguyen / CNRS / Toward attribution and cite FIGAROH (Nguyen et al., Humanoids 2023,
doi:10.1109/Humanoids57100.2023.10375232).

The held-out protocol (upstream ``docs/development/tiago-mocap-heldout-protocol.md``, v1,
frozen): fit on the ``training`` session only, choose hyper-parameters on ``validation`` only,
report once on the two ``confirmation`` sessions; metric: RMSE of the BL point in mm, by posture
group (:attr:`TiagoMocapSession.repeated` / ``new`` / ``out_of_range``).

Example::

    from kbmap_torch.datasets import load_tiago_mocap
    train = load_tiago_mocap("training")
    train.theta.shape, train.bl.shape      # (37, 8), (37, 3)
"""

from __future__ import annotations

import csv
import hashlib
import io
import re
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from typing import Any

import torch
from torch import Tensor

__all__ = [
    "END_LINK",
    "JOINT_NAMES",
    "PROTOCOL_SHA256",
    "ROOT_LINK",
    "TiagoMocapSession",
    "find_tiago_urdf",
    "load_tiago_mocap",
    "load_tiago_robot",
    "tiago_mocap_sessions",
]

URDF_RELPATH = "example-robot-data/robots/tiago_description/robots/tiago_no_hand.urdf"
ROOT_LINK = "base_footprint"
"""The root link of the measured chain ``base_footprint -> arm_7_link`` (torso prismatic + 7 revolute)."""
END_LINK = "arm_7_link"
"""The end link of the measured chain (the marker plate is fixed to it)."""

#: The 8 joints in the URDF chain order ``base_footprint -> arm_7_link`` (torso prismatic, m;
#: arm revolute, rad): the column order of :attr:`TiagoMocapSession.theta`.
JOINT_NAMES = ("torso_lift_joint",) + tuple(f"arm_{i}_joint" for i in range(1, 8))
"""The 8 joints of the data, in chain order: the prismatic torso lift, then arm joints 1-7."""
PROTOCOL_SHA256 = "727afce20bfaf57627f333def8f5646c7015756dd9eb0480d8064254022d1dec"
"""sha256 of ``protocol.yaml`` (SOURCE.md; upstream commit c41415e)."""
_POINTS = ("BL", "BR", "TR", "TL")
_REPEATED_TOL = 0.01  # rad (m): "every joint within 0.01 of a training posture" (protocol §3)
_RANGE_MARGIN = 0.05  # rad (m): "inside the training joint ranges (± 0.05)" (protocol §3)


@dataclass(frozen=True, eq=False)
class TiagoMocapSession:
    """One recording session: ``n`` static postures (one row = one averaged plateau).

    Attributes:
        session_id: e.g. ``"2021-11-30-1403"`` (protocol.yaml).
        role: ``"training"``, ``"validation"`` or ``"confirmation"``.
        file: the CSV file name.
        joint_names: :data:`JOINT_NAMES`.
        theta: ``(n, 8)`` float64 joint values in URDF chain order (m, then rad).
        bl: ``(n, 3)`` float64 BL point (``x1, y1, z1``) in metres, Qualisys ``base_frame``.
        points: ``(n, 4, 3)`` float64 points BL, BR, TR, TL (one rigid body) in metres.
        repeated: ``(n,)`` bool, every joint within 0.01 rad (m) of some training posture
            (strictly, as upstream's ``posture_strata``): the same configuration another day.
        new: ``(n,)`` bool, not repeated and every joint inside the training range ± 0.05.
        out_of_range: ``(n,)`` bool, not repeated and some joint outside the training range
            ± 0.05 (extrapolation).
        marker_std_mm: ``(n,)`` largest marker std over the averaging window.
        t_start, t_end: ``(n,)`` float64 averaging window, robot clock (Unix s).
    """

    session_id: str
    role: str
    file: str
    joint_names: tuple[str, ...]
    theta: Tensor
    bl: Tensor
    points: Tensor
    repeated: Tensor
    new: Tensor
    out_of_range: Tensor
    marker_std_mm: Tensor
    t_start: Tensor
    t_end: Tensor

    def __len__(self) -> int:
        return int(self.theta.shape[0])

    def __repr__(self) -> str:
        return (
            f"TiagoMocapSession(id={self.session_id!r}, role={self.role!r}, n={len(self)}, "
            f"repeated={int(self.repeated.sum())}, new={int(self.new.sum())}, "
            f"out_of_range={int(self.out_of_range.sum())})"
        )


def _read_bytes(name: str) -> bytes:
    return resources.files(__name__).joinpath(name).read_bytes()


def _protocol() -> list[dict[str, str]]:
    """Sessions of protocol.yaml as ``[{id, role, file, sha256}]`` (hash of the file checked).

    protocol.yaml has one fixed, simple shape; it is read with a small line parser so that the
    package does not depend on PyYAML.
    """
    raw = _read_bytes("protocol.yaml")
    digest = hashlib.sha256(raw).hexdigest()
    if digest != PROTOCOL_SHA256:
        raise ValueError(
            f"protocol.yaml: sha256 {digest} differs from the frozen {PROTOCOL_SHA256}"
        )
    sessions: list[dict[str, str]] = []
    for line in raw.decode("utf-8").splitlines():
        if line.lstrip().startswith("#"):
            continue
        m = re.match(r"^- id: (\S+)\s*$", line)
        if m:
            sessions.append({"id": m.group(1)})
            continue
        m = re.match(r"^\s+role: (\S+)\s*$", line)
        if m and sessions:
            sessions[-1]["role"] = m.group(1)
            continue
        m = re.match(r"^\s+(\S+\.csv): ([0-9a-f]{64})\s*$", line)
        if m and sessions:
            sessions[-1]["file"], sessions[-1]["sha256"] = m.group(1), m.group(2)
    if len(sessions) != 4 or any(set(s) != {"id", "role", "file", "sha256"} for s in sessions):
        raise ValueError(
            f"protocol.yaml: could not read the 4 sessions, got {sessions}"
        )  # pragma: no cover
    return sessions


def tiago_mocap_sessions(role: str | None = None) -> tuple[str, ...]:
    """Session ids in protocol order, optionally only those of one ``role``."""
    return tuple(s["id"] for s in _protocol() if role is None or s["role"] == role)


def _read_csv(name: str, sha256: str) -> dict[str, Tensor]:
    raw = _read_bytes(name)
    digest = hashlib.sha256(raw).hexdigest()
    if digest != sha256:
        raise ValueError(
            f"{name}: sha256 {digest} differs from protocol.yaml's {sha256}: the file was changed"
        )
    rows = list(csv.reader(io.StringIO(raw.decode("utf-8"))))
    header, body = rows[0], [r for r in rows[1:] if r]
    cols = list(zip(*body, strict=True))
    return {
        h: torch.tensor([float(v) for v in c], dtype=torch.float64)
        for h, c in zip(header, cols, strict=True)
    }


def _groups(theta: Tensor, train: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """Posture groups relative to the training postures (protocol §3)."""
    nearest = (theta[:, None, :] - train[None, :, :]).abs().amax(-1).amin(-1)
    repeated = nearest < _REPEATED_TOL
    lo = train.amin(0) - _RANGE_MARGIN
    hi = train.amax(0) + _RANGE_MARGIN
    outside = ((theta < lo) | (theta > hi)).any(-1)
    return repeated, ~repeated & ~outside, outside & ~repeated


def load_tiago_mocap(session: str) -> TiagoMocapSession:
    """Load one session, checking each CSV's sha256 against protocol.yaml.

    Args:
        session: a role with a single session (``"training"``, ``"validation"``), a session id
            (``"2021-11-30-1544"``, ``"2021-11-26-1105"``, ``"2021-11-30-1403"``,
            ``"2021-11-30-1504"``) or a CSV file name. ``"confirmation"`` names two sessions:
            pass their ids (:func:`tiago_mocap_sessions` ``("confirmation")``).

    Returns:
        A :class:`TiagoMocapSession` (float64 tensors; posture groups relative to training).

    Raises:
        ValueError: unknown or ambiguous session, or a file whose hash differs from the
            frozen protocol.
    """
    if not isinstance(session, str):
        raise ValueError(
            f"session: expected a role, id or file name (str), got {type(session).__name__}"
        )
    sessions = _protocol()
    match = [s for s in sessions if session in (s["id"], s["file"])]
    if not match:
        match = [s for s in sessions if s["role"] == session]
        if len(match) > 1:
            ids = ", ".join(s["id"] for s in match)
            raise ValueError(
                f"session {session!r} is ambiguous: {len(match)} sessions have that role ({ids})"
            )
    if not match:
        known = sorted({s["role"] for s in sessions}) + [s["id"] for s in sessions]
        raise ValueError(f"unknown session {session!r}; expected one of {known}")
    info = match[0]
    train_info = next(s for s in sessions if s["role"] == "training")
    cols = _read_csv(info["file"], info["sha256"])
    train_cols = cols if train_info is info else _read_csv(train_info["file"], train_info["sha256"])
    theta = torch.stack([cols[j] for j in JOINT_NAMES], dim=1)
    train_theta = torch.stack([train_cols[j] for j in JOINT_NAMES], dim=1)
    points = torch.stack(
        [torch.stack([cols[f"{a}{i}"] for a in "xyz"], dim=1) for i in range(1, len(_POINTS) + 1)],
        dim=1,
    )
    repeated, new, out_of_range = _groups(theta, train_theta)
    return TiagoMocapSession(
        session_id=info["id"],
        role=info["role"],
        file=info["file"],
        joint_names=JOINT_NAMES,
        theta=theta,
        bl=points[:, 0].clone(),
        points=points,
        repeated=repeated,
        new=new,
        out_of_range=out_of_range,
        marker_std_mm=cols["marker_std_mm"],
        t_start=cols["t_start_robot"],
        t_end=cols["t_end_robot"],
    )


# ------------------------------------------------------------------------------ robot
def find_tiago_urdf() -> Path:
    """Locate ``tiago_no_hand.urdf`` of the installed ``example-robot-data`` distribution.

    Looks through the distribution's recorded files (``importlib.metadata``), then under
    ``sys.prefix``. Raises ``FileNotFoundError`` naming the extra to install otherwise.
    """
    import importlib.metadata as md
    import sys

    try:
        dist = md.distribution("example-robot-data")
    except md.PackageNotFoundError:
        dist = None
    if dist is not None:
        for f in dist.files or ():
            if str(f).replace("\\", "/").endswith(URDF_RELPATH):
                path = Path(str(dist.locate_file(f)))
                if path.is_file():
                    return path
    for base in {Path(sys.prefix), Path(sys.base_prefix)}:
        for path in base.glob("lib/python*/site-packages/cmeel.prefix/share/" + URDF_RELPATH):
            if path.is_file():
                return path
        path = base / "share" / URDF_RELPATH
        if path.is_file():
            return path
    raise FileNotFoundError(
        "TIAGo URDF not found: install example-robot-data (pip install 'kbmap_torch[robots]')"
    )


def load_tiago_robot(dtype: torch.dtype = torch.float64) -> Any:
    """The nominal TIAGo chain ``base_footprint -> arm_7_link`` as a :class:`~kbmap_torch.robots.Robot`."""
    from ...robots import load_urdf

    return load_urdf(find_tiago_urdf(), END_LINK, ROOT_LINK, dtype=dtype)
