"""URDF reading, clean-up and validation; :func:`load_urdf` builds a :class:`Robot`.

pytorch-kinematics' URDF parser chokes on several things that kinematics never needs (XML
declarations it refuses, ``xacro:`` / ``gazebo:`` namespaces, ``<transmission>`` blocks: see
:func:`clean_urdf`); this module removes them first, checks the
chain itself so that bad input gets a ``ValueError`` naming the problem (instead of a deep
``KeyError``/``UnboundLocalError``), prunes the tree to the ``root -> end`` path and hands the
result to :func:`pytorch_kinematics.build_serial_chain_from_urdf` as bytes.

That builder converts every origin through float32 (~1e-8 m, ~1e-7 rad, surviving
``.to(float64)``), so the serial chain is then rebuilt from pytorch-kinematics' own ``Frame``/
``Joint``/``Link``/``SerialChain`` classes with the parsed origins in float64, checked against
pk's chain, and only then cast to the requested dtype: a float64 robot reproduces the URDF's
numbers to round-off (~1e-16).
"""

from __future__ import annotations

import copy
import math
import os
import re
import warnings
import xml.etree.ElementTree as ET
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any, TypeAlias

import torch

from ._robot import JointLimitWarning, Robot, URDFWarning

__all__ = ["UrdfSource", "clean_urdf", "load_urdf"]

UrdfSource: TypeAlias = str | bytes | bytearray | os.PathLike[str]
"""A URDF path, its bytes, or a string holding the XML."""

MOVABLE = ("revolute", "continuous", "prismatic")
_KNOWN_TYPES = MOVABLE + ("fixed", "floating", "planar")
# Blocks that only matter for simulation, control or rendering; some of them make the
# pytorch-kinematics parser fail (<transmission>, empty <material>/<texture/>, <mesh> or
# <inertia> with missing attributes). Kinematics needs only links, joints and their origins.
_DROP_TAGS = frozenset({"transmission", "gazebo", "material", "visual", "collision", "inertial"})
_PRISMATIC_FALLBACK = (-1.0, 1.0)
_FULL_TURN = 2.0 * math.pi


# ---------------------------------------------------------------------------------------------
# reading and clean-up
def _decode(data: bytes) -> str:
    try:
        return data.decode("utf-8-sig")
    except UnicodeDecodeError:
        pass
    m = re.match(rb"\s*<\?xml[^>]*encoding\s*=\s*[\"']([A-Za-z0-9._-]+)[\"']", data)
    if m is not None:
        try:
            return data.decode(m.group(1).decode("ascii"))
        except (LookupError, UnicodeDecodeError):
            pass
    raise ValueError("URDF bytes are neither UTF-8 nor in the encoding their XML declaration names")


def _read_source(urdf: object) -> tuple[str, str]:
    """``(xml text, description for messages)`` from a path, bytes or an XML string."""
    if isinstance(urdf, (bytes, bytearray)):
        if not bytes(urdf).strip():
            raise ValueError("urdf: got empty bytes; expected the XML of a URDF")
        return _decode(bytes(urdf)), "<bytes>"
    if isinstance(urdf, str) and not urdf.strip():
        # Path("") is ".", which would be reported as "not a file: '.'".
        raise ValueError("urdf: got an empty string; expected a URDF path or its XML text")
    if isinstance(urdf, str) and urdf.lstrip("\ufeff \t\r\n").startswith("<"):
        return urdf, "<string>"
    if isinstance(urdf, (str, os.PathLike)):
        path = Path(os.fspath(urdf))
        shown = str(path) if len(str(path)) < 200 else str(path)[:200] + "..."
        if not path.exists():
            raise ValueError(
                f"URDF file not found: {shown!r} (a string is read as XML only if it starts "
                "with '<')"
            )
        if not path.is_file():
            raise ValueError(f"URDF path is not a file: {shown!r}")
        return _decode(path.read_bytes()), str(path)
    raise TypeError(f"urdf: expected a path, bytes or an XML string, got {type(urdf).__name__}")


_DECL = re.compile(r"^\s*<\?xml\b.*?\?>", re.DOTALL | re.IGNORECASE)
_TAG_PREFIX = re.compile(r"</?\s*([A-Za-z_][\w.\-]*):[A-Za-z_]")
_ATTR_PREFIX = re.compile(r"\s([A-Za-z_][\w.\-]*):[A-Za-z_][\w.\-]*\s*=")
_DECLARED = re.compile(r"xmlns:([A-Za-z_][\w.\-]*)\s*=")
_ROOT_TAG = re.compile(r"<(?![?!/])([^\s/>]+)")


def _declare_prefixes(text: str) -> str:
    """Declare namespace prefixes that are used but never declared (e.g. ``xacro:``)."""
    used = set(_TAG_PREFIX.findall(text)) | set(_ATTR_PREFIX.findall(text))
    missing = sorted(used - set(_DECLARED.findall(text)) - {"xml", "xmlns"})
    if not missing:
        return text
    m = _ROOT_TAG.search(text)
    if m is None:
        return text
    decl = "".join(f' xmlns:{p}="urn:kbmap-torch:undeclared:{p}"' for p in missing)
    return text[: m.end()] + decl + text[m.end() :]


def _strip(el: ET.Element) -> None:
    """Drop namespaced and simulation-only children/attributes, recursively, in place."""
    for child in list(el):
        tag = child.tag
        if not isinstance(tag, str) or tag.startswith("{") or tag in _DROP_TAGS:
            el.remove(child)
        else:
            _strip(child)
    for key in [k for k in el.attrib if k.startswith("{")]:
        del el.attrib[key]


def clean_urdf(text: str) -> ET.Element:
    """Parse URDF text into a cleaned ``<robot>`` element.

    Removes the XML declaration (pytorch-kinematics' parser refuses e.g. ``version="0.0"``),
    declares undeclared namespace prefixes, then drops every namespaced element or attribute
    (``xacro:``, ``gazebo:`` ...) and the ``<transmission>``, ``<gazebo>``, ``<material>``,
    ``<visual>``, ``<collision>`` and ``<inertial>`` blocks; adds ``effort``/``velocity``
    (required by the schema, unused by kinematics) to ``<limit>`` tags that lack them.

    Raises:
        ValueError: malformed XML or a root element other than ``<robot>``.
    """
    text = _DECL.sub("", text.lstrip("\ufeff"), count=1)
    text = _declare_prefixes(text)
    try:
        root = ET.fromstring(text)
    except ET.ParseError as exc:
        raise ValueError(f"malformed URDF XML: {exc}") from exc
    if root.tag.startswith("{") and root.tag.endswith("}robot"):
        # A default namespace on <robot xmlns="...">: its elements are plain URDF tags.
        ns = root.tag[: -len("robot")]
        for el in root.iter():
            if isinstance(el.tag, str) and el.tag.startswith(ns):
                el.tag = el.tag[len(ns) :]
    if root.tag != "robot":
        raise ValueError(f"not a URDF: the root element is <{root.tag}>, expected <robot>")
    _strip(root)
    for limit in root.iter("limit"):
        limit.attrib.setdefault("effort", "0")
        limit.attrib.setdefault("velocity", "0")
    return root


# ---------------------------------------------------------------------------------------------
# structure
@dataclass(frozen=True)
class _JointInfo:
    name: str
    type: str
    parent: str
    child: str
    element: ET.Element


def _few(names: list[str], k: int = 8) -> str:
    shown = ", ".join(repr(n) for n in names[:k])
    return shown + (f", ... ({len(names)} in all)" if len(names) > k else "")


def _structure(root: ET.Element) -> tuple[dict[str, ET.Element], dict[str, _JointInfo]]:
    """Links by name and joints by child link; validates names and the tree shape."""
    links: dict[str, ET.Element] = {}
    for el in root.findall("link"):
        name = el.get("name")
        if not name:
            raise ValueError("URDF has a <link> without a name")
        if name in links:
            raise ValueError(f"URDF defines link {name!r} twice")
        links[name] = el
    by_child: dict[str, _JointInfo] = {}
    names: set[str] = set()
    for el in root.findall("joint"):
        name = el.get("name")
        if not name:
            raise ValueError("URDF has a <joint> without a name")
        if name in names:
            raise ValueError(f"URDF defines joint {name!r} twice")
        names.add(name)
        parent_el, child_el = el.find("parent"), el.find("child")
        parent = parent_el.get("link") if parent_el is not None else None
        child = child_el.get("link") if child_el is not None else None
        if not parent or not child:
            raise ValueError(f"joint {name!r} needs <parent link=...> and <child link=...>")
        for role, link in (("parent", parent), ("child", child)):
            if link not in links:
                raise ValueError(f"joint {name!r}: {role} link {link!r} is not defined")
        if child in by_child:
            raise ValueError(
                f"link {child!r} is the child of two joints ({by_child[child].name!r} and "
                f"{name!r}): not a tree"
            )
        by_child[child] = _JointInfo(name, (el.get("type") or "").strip(), parent, child, el)
    return links, by_child


def _chain_joints(
    links: dict[str, ET.Element],
    by_child: dict[str, _JointInfo],
    end_link: str,
    root_link: str | None,
) -> tuple[str, list[_JointInfo]]:
    """``(root, joints from root to end)``; validates the link names and the ancestry."""
    names = list(links)
    if not isinstance(end_link, str) or end_link not in links:
        raise ValueError(f"unknown end link {end_link!r}; the URDF has links: {_few(names)}")
    if root_link is not None and root_link not in links:
        raise ValueError(f"unknown root link {root_link!r}; the URDF has links: {_few(names)}")
    path: list[_JointInfo] = []
    link = end_link
    seen = {link}
    while link != root_link and link in by_child:
        j = by_child[link]
        path.append(j)
        link = j.parent
        if link in seen:
            raise ValueError(f"the URDF's joints form a cycle through link {link!r}")
        seen.add(link)
    if root_link is not None and link != root_link:
        ancestors = [end_link] + [j.parent for j in path]
        raise ValueError(
            f"root link {root_link!r} is not an ancestor of end link {end_link!r}; the "
            f"ancestors of {end_link!r} are: {_few(ancestors[1:] or ['(none)'])}"
        )
    path.reverse()
    return link, path


def _check_types(path: list[_JointInfo], root: str, end: str) -> None:
    for j in path:
        if j.type in ("floating", "planar"):
            raise ValueError(
                f"joint {j.name!r} between {root!r} and {end!r} is {j.type}: only revolute, "
                "continuous, prismatic and fixed joints can be modelled"
            )
        if j.type not in _KNOWN_TYPES:
            raise ValueError(
                f"joint {j.name!r} has unknown type {j.type!r}; expected one of {_KNOWN_TYPES}"
            )
    if not any(j.type in MOVABLE for j in path):
        raise ValueError(f"no movable joints between root link {root!r} and end link {end!r}")


def _pruned_bytes(
    robot: ET.Element, links: dict[str, ET.Element], path: list[_JointInfo], root: str
) -> bytes:
    """A URDF holding only the ``root -> end`` path (other branches cannot break the parser)."""
    out = ET.Element("robot", {"name": robot.get("name") or "robot"})
    keep = [root] + [j.child for j in path]
    for name in keep:
        out.append(copy.deepcopy(links[name]))
    for j in path:
        out.append(copy.deepcopy(j.element))
    return ET.tostring(out, encoding="unicode").encode("utf-8")


# ---------------------------------------------------------------------------------------------
# pytorch-kinematics
def _ignore(message: str) -> None:
    del message


@contextmanager
def quiet_urdf_parser() -> Iterator[None]:
    """Silence the URDF parser's stderr warnings (``xml_reflection.core.on_error``).

    ``urdf.py`` calls ``xml_reflection.on_error`` (a copy made by ``from .core import *``) and
    ``core`` calls its own, so both are replaced and restored afterwards.
    """
    from pytorch_kinematics.urdf_parser_py import xml_reflection as xr
    from pytorch_kinematics.urdf_parser_py.xml_reflection import core

    old = (xr.on_error, core.on_error)
    xr.on_error = core.on_error = _ignore  # type: ignore[attr-defined]
    try:
        yield
    finally:
        xr.on_error, core.on_error = old  # type: ignore[attr-defined]


def _transform(origin: Any) -> Any:
    """A float64 ``Transform3d`` for a URDF ``<origin>`` (``R = Rz(yaw) Ry(pitch) Rx(roll)``)."""
    import pytorch_kinematics.transforms as tf

    f64 = torch.float64
    if origin is None:
        return tf.Transform3d(dtype=f64)
    roll, pitch, yaw = (float(v) for v in origin.rpy)
    cr, sr, cp, sp = math.cos(roll), math.sin(roll), math.cos(pitch), math.sin(pitch)
    cy, sy = math.cos(yaw), math.sin(yaw)
    rot = torch.tensor(
        [
            [cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
            [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
            [-sp, cp * sr, cp * cr],
        ],
        dtype=f64,
    )
    pos = torch.tensor([float(v) for v in origin.xyz], dtype=f64)
    return tf.Transform3d(rot=rot, pos=pos, dtype=f64)


def _exact_serial_chain(raw: Any, path: list[_JointInfo], root: str, end: str) -> Any:
    """The ``root -> end`` SerialChain built from pytorch-kinematics frames in float64.

    ``pk.build_serial_chain_from_urdf`` converts every origin through float32 (errors of
    ~1e-8 m and ~1e-7 rad that survive ``.to(float64)``). This mirrors its construction
    (``pytorch_kinematics.urdf._build_chain_recurse``) for the already-pruned serial path,
    with the origins and axes taken in float64 from the parsed URDF, so a float64 chain
    reproduces the file's numbers to round-off.
    """
    from pytorch_kinematics import chain as pk_chain
    from pytorch_kinematics import frame as pk_frame

    f64 = torch.float64
    root_link = raw.link_map[root]
    top = pk_frame.Frame(root)
    top.joint = pk_frame.Joint(dtype=f64)
    top.link = pk_frame.Link(root, offset=_transform(getattr(root_link, "origin", None)))
    parent = top
    for info in path:
        j = raw.joint_map[info.name]
        lim = j.limit
        frame = pk_frame.Frame(j.child)
        frame.joint = pk_frame.Joint(
            j.name,
            offset=_transform(j.origin),
            joint_type="fixed"
            if j.type == "fixed"
            else ("prismatic" if j.type == "prismatic" else "revolute"),
            axis=None if j.axis is None else [float(v) for v in j.axis],
            dtype=f64,
            limits=None if lim is None else (lim.lower, lim.upper),
            velocity_limits=None if lim is None else (-lim.velocity, lim.velocity),
            effort_limits=None if lim is None else (-lim.effort, lim.effort),
        )
        frame.link = pk_frame.Link(
            j.child, offset=_transform(getattr(raw.link_map[j.child], "origin", None))
        )
        parent.children = [frame]
        parent = frame
    return pk_chain.SerialChain(pk_chain.Chain(top, dtype=f64), end, root, dtype=f64)


def _check_geometry(raw: Any, path: list[_JointInfo]) -> None:
    """Each chain joint's origin finite and its axis finite and non-zero, naming the joint.

    (A zero axis or a NaN origin would otherwise surface as NaN poses, or as a failed
    cross-check that reads like an internal bug.)
    """
    for info in path:
        j = raw.joint_map[info.name]
        origin = j.origin
        for part in ("xyz", "rpy"):
            vals = [] if origin is None else [float(v) for v in getattr(origin, part, None) or []]
            if not all(math.isfinite(v) for v in vals):
                raise ValueError(
                    f"joint {info.name!r}: <origin {part}=...> is not finite ({vals}); every "
                    "origin must be finite numbers"
                )
        if info.type in MOVABLE and j.axis is not None:
            axis = [float(v) for v in j.axis]
            if not all(math.isfinite(v) for v in axis):
                raise ValueError(f"joint {info.name!r}: <axis xyz=...> is not finite ({axis})")
            if math.sqrt(sum(v * v for v in axis)) < 1e-12:
                raise ValueError(
                    f"joint {info.name!r}: <axis xyz=...> has zero length ({axis}); a "
                    f"{info.type} joint needs a direction"
                )


def _cross_check(chain: Any, pk_chain: Any) -> None:
    """The float64 rebuild must agree with pytorch-kinematics' own (float32-origin) chain."""
    gen = torch.Generator().manual_seed(0)
    d = len(chain.get_joint_parameter_names())
    th = (torch.rand(8, d, generator=gen, dtype=torch.float64) * 2 - 1) * math.pi
    ours = chain.forward_kinematics(th).get_matrix()
    theirs = pk_chain.to(dtype=torch.float64).forward_kinematics(th).get_matrix()
    err = float((ours - theirs).abs().max())
    if not err < 1e-4:  # pragma: no cover - would be a construction bug
        raise RuntimeError(f"float64 chain rebuild disagrees with pytorch-kinematics by {err:.3g}")


def _limits(
    joint: Any, jtype: str, notes: list[str], warn: list[tuple[str, type[Warning]]]
) -> tuple[float, float]:
    """Finite sampling limits for one joint, with the documented fallbacks."""
    name = joint.name
    if jtype == "continuous":
        notes.append(f"joint {name!r} is continuous: sampling limits [-pi, pi]")
        return -math.pi, math.pi
    lim = joint.limit
    lo = None if lim is None or lim.lower is None else float(lim.lower)
    hi = None if lim is None or lim.upper is None else float(lim.upper)
    fallback = (-math.pi, math.pi) if jtype == "revolute" else _PRISMATIC_FALLBACK
    unit = "rad" if jtype == "revolute" else "m"
    if lo is None or hi is None or not (math.isfinite(lo) and math.isfinite(hi)) or lo == hi:
        why = "no <limit>" if lim is None else f"limits ({lo}, {hi}) are missing or empty"
        msg = (
            f"joint {name!r} ({jtype}): {why}; using [{fallback[0]:.6g}, {fallback[1]:.6g}] {unit}"
        )
        notes.append(msg)
        warn.append((msg, JointLimitWarning))
        return fallback
    if lo > hi:
        raise ValueError(f"joint {name!r}: lower limit {lo} is above upper limit {hi}")
    if jtype == "revolute" and hi - lo > _FULL_TURN + 1e-9:
        msg = (
            f"joint {name!r}: range [{lo:.6g}, {hi:.6g}] rad is wider than a full turn "
            f"({math.degrees(hi - lo):.1f} deg); kept as is"
        )
        notes.append(msg)
        warn.append((msg, JointLimitWarning))
    return lo, hi


def _parse(data: bytes, path: list[Any], root: str, end_link: str, where: str) -> tuple[Any, Any]:
    """The pruned URDF through pytorch-kinematics' parser: its ``URDF`` object (geometry
    checked) and its serial chain; ``ValueError`` for whatever the parser refuses."""
    import pytorch_kinematics as pk
    from pytorch_kinematics.urdf_parser_py.urdf import URDF

    with quiet_urdf_parser():
        try:
            raw = URDF.from_xml_string(data)
        except Exception as exc:  # the parser raises assorted types; report them uniformly
            raise ValueError(
                f"pytorch-kinematics could not parse URDF {where}: {type(exc).__name__}: {exc}"
            ) from exc
        _check_geometry(raw, path)
        try:
            pk_chain = pk.build_serial_chain_from_urdf(data, end_link, root)
        except Exception as exc:
            raise ValueError(
                f"pytorch-kinematics could not parse URDF {where}: {type(exc).__name__}: {exc}"
            ) from exc
    return raw, pk_chain


def load_urdf(
    urdf: UrdfSource,
    end_link: str,
    root_link: str | None = None,
    *,
    dtype: torch.dtype = torch.float64,
) -> Robot:
    """Load the serial chain ``root_link -> end_link`` of a URDF as a :class:`Robot`.

    Args:
        urdf: a path (``str`` or ``os.PathLike``) to an existing file, ``bytes``, or a string
            holding the XML (a string is taken as XML when it starts with ``<``).
        end_link: the end-effector link.
        root_link: the chain's base link (default: the root of the tree above ``end_link``).
        dtype: floating dtype of the chain and of the limits.

    Returns:
        The :class:`Robot`. Its chain is a ``pytorch_kinematics.SerialChain`` for a cleaned
        URDF (see :func:`clean_urdf`) holding only the ``root_link -> end_link`` path (visual,
        collision and inertial data are dropped), with the joint origins in float64 (see the
        module docstring), cast to ``dtype``. Joint types come from the raw URDF (pk maps
        continuous joints to revolute).

    Sampling limits (``Robot.lower``/``upper``, always finite):
        * continuous joints: ``[-π, π]`` (noted);
        * a revolute joint without ``<limit>``, with non-finite limits or with
          ``lower == upper`` (the parser reports a bare ``<limit/>`` as ``(0, 0)``):
          ``[-π, π]``; a prismatic joint in that case: ``[-1, 1]`` m (noted, and warned with
          :class:`JointLimitWarning`);
        * a revolute range wider than a full turn is kept (noted and warned);
        * mimic joints are modelled as independent joints (pytorch-kinematics ignores
          ``<mimic>``; noted and warned with :class:`URDFWarning`).

    Raises:
        ValueError: missing file, malformed XML, unknown end/root link, root not an ancestor of
            the end link, no movable joint in the chain, floating/planar or unknown joint types
            in the chain, ``lower > upper``, or anything else the parser refuses.
        TypeError: ``urdf`` of an unsupported type.
    """
    if not isinstance(dtype, torch.dtype) or not dtype.is_floating_point:
        raise ValueError(f"dtype must be a floating torch dtype, got {dtype!r}")
    text, where = _read_source(urdf)
    robot_el = clean_urdf(text)
    links, by_child = _structure(robot_el)
    if not by_child:
        raise ValueError(f"URDF {where} has no joints: there is no chain to model")
    root, path = _chain_joints(links, by_child, end_link, root_link)
    _check_types(path, root, end_link)
    data = _pruned_bytes(robot_el, links, path, root)

    raw, pk_chain = _parse(data, path, root, end_link, where)
    chain = _exact_serial_chain(raw, path, root, end_link)
    _cross_check(chain, pk_chain)
    chain = chain.to(dtype=dtype)
    joint_names = tuple(chain.get_joint_parameter_names())
    expected = tuple(j.name for j in path if j.type in MOVABLE)
    if joint_names != expected:  # pragma: no cover - would be a pytorch-kinematics change
        raise ValueError(f"joint order mismatch: pytorch-kinematics {joint_names}, URDF {expected}")

    notes: list[str] = []
    warn: list[tuple[str, type[Warning]]] = []
    types: list[str] = []
    lower: list[float] = []
    upper: list[float] = []
    for name in joint_names:
        joint = raw.joint_map[name]
        jtype = str(joint.type)
        types.append(jtype)
        lo, hi = _limits(joint, jtype, notes, warn)
        lower.append(lo)
        upper.append(hi)
        if getattr(joint, "mimic", None) is not None:
            msg = f"joint {name!r} mimics {joint.mimic.joint!r}; modelled as an independent joint"
            notes.append(msg)
            warn.append((msg, URDFWarning))
    for msg, category in warn:
        warnings.warn(msg, category, stacklevel=2)
    return Robot(
        name=str(raw.name or "robot"),
        chain=chain,
        joint_names=joint_names,
        joint_types=tuple(types),
        lower=torch.tensor(lower, dtype=dtype),
        upper=torch.tensor(upper, dtype=dtype),
        notes=tuple(notes),
        root_link=root,
        end_link=end_link,
    )
