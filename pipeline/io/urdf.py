"""URDF files: read into a `pipeline.learn.robot.RobotTree`, and written from one.

Only the kinematics is read (links, joints, origins, axes, limits); geometry, inertia and
materials are kept untouched where a file is rewritten (`replace_origins`). Values are checked:
a malformed file, a non-numeric or non-finite value, a zero axis, a joint type that is not
revolute, continuous, prismatic or fixed are each one line naming the file and the element.
"""
from __future__ import annotations

import math
import xml.etree.ElementTree as ET
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from pipeline.errors import BodySchemaError, InputFileError
from pipeline.io.files import read_bytes
from pipeline.learn.robot import JointType, RobotJoint, RobotTree
from pipeline.transforms import matrix_from_xyz_rpy, xyz_rpy_from_matrix

#: URDF files larger than this are refused (meshes are separate files; 64 MB of XML is no robot)
MAX_URDF_BYTES = 64 << 20


def read_urdf(path: Path) -> tuple[RobotTree, str]:
    """The robot of a URDF file and the file's text."""
    path = Path(path)
    if path.is_dir():
        raise InputFileError(f"{path} is a directory, expected a URDF file")
    data = read_bytes(path, limit=MAX_URDF_BYTES, what="URDF file")
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError:
        raise InputFileError(f"{path} is not a text (URDF) file") from None
    return parse_urdf(text, source=str(path)), text


def _numbers(el: ET.Element | None, key: str, default: str, where: str, n: int = 3) -> list[float]:
    raw = default if el is None else el.get(key, default)
    try:
        values = [float(v) for v in raw.split()]
    except ValueError:
        raise InputFileError(f"{where}: {key}={raw!r} is not {n} numbers") from None
    if len(values) != n:
        raise InputFileError(f"{where}: {key}={raw!r} is not {n} numbers")
    if not all(math.isfinite(v) for v in values):
        raise InputFileError(f"{where}: {key}={raw!r} has a value that is not finite")
    return values


def parse_urdf(text: str, *, source: str = "the URDF") -> RobotTree:
    """A `RobotTree` from URDF text; `source` names it in errors."""
    try:
        root = ET.fromstring(text)
    except ET.ParseError as exc:
        raise InputFileError(f"{source} is not valid XML ({exc})") from None
    if root.tag != "robot":
        raise InputFileError(f"{source} is not a URDF (root element <{root.tag}>, expected <robot>)")
    links = tuple(el.get("name", "") for el in root.findall("link"))
    if not links or any(not n for n in links):
        raise InputFileError(f"{source}: every <link> needs a name, and a robot at least one link")
    joints = []
    for el in root.findall("joint"):
        name = el.get("name", "")
        where = f"{source}: joint {name or '(unnamed)'}"
        if not name:
            raise InputFileError(f"{where}: a <joint> needs a name")
        try:
            kind = JointType(el.get("type", ""))
        except ValueError:
            raise InputFileError(f"{where}: type {el.get('type')!r} is not supported (revolute, continuous, "
                                 "prismatic or fixed)") from None
        parent, child = el.find("parent"), el.find("child")
        if parent is None or child is None or not parent.get("link") or not child.get("link"):
            raise InputFileError(f"{where}: needs <parent link=...> and <child link=...>")
        origin = el.find("origin")
        xyz = _numbers(origin, "xyz", "0 0 0", where)
        rpy = _numbers(origin, "rpy", "0 0 0", where)
        axis = np.array(_numbers(el.find("axis"), "xyz", "1 0 0", where))
        norm = float(np.linalg.norm(axis))
        if kind.movable and norm < 1e-9:
            raise InputFileError(f"{where}: its axis is zero")
        limits = None
        limit = el.find("limit")
        if kind in (JointType.REVOLUTE, JointType.PRISMATIC) and limit is not None:
            lo, hi = (_numbers(limit, key, "0", where, 1)[0] for key in ("lower", "upper"))
            limits = (lo, hi) if lo < hi else None
        mimic = el.find("mimic")
        joints.append(RobotJoint(name, kind, str(parent.get("link")), str(child.get("link")),
                                 matrix_from_xyz_rpy(xyz, rpy), axis / norm if norm > 0 else np.array([1.0, 0, 0]),
                                 limits, mimic=None if mimic is None else mimic.get("joint")))
    try:
        return RobotTree(root.get("name") or "robot", links, tuple(joints))
    except BodySchemaError as exc:
        raise InputFileError(f"{source}: {exc}") from None


def _fmt(values: Sequence[float] | np.ndarray) -> str:
    return " ".join(f"{float(v):.12g}" if abs(float(v)) > 1e-15 else "0" for v in values)


def _set_origin(el: ET.Element, origin: np.ndarray) -> None:
    xyz, rpy = xyz_rpy_from_matrix(origin)
    o = el.find("origin")
    if o is None:
        o = ET.Element("origin")
        el.insert(0, o)
    o.set("xyz", _fmt(xyz))
    o.set("rpy", _fmt(rpy))


def replace_origins(text: str, origins: Mapping[str, np.ndarray], *, extra: Sequence[ExtraLink] = (),
                    comment: str = "") -> str:
    """URDF text with the named joints' origins replaced (everything else kept), links added (each
    hung from an existing link by a fixed joint) and a comment at the top."""
    root = ET.fromstring(text)
    for el in root.findall("joint"):
        if el.get("name") in origins:
            _set_origin(el, origins[str(el.get("name"))])
    _add_extra(root, extra)
    if comment:
        root.insert(0, ET.Comment(f" {comment} "))
    ET.indent(root)
    return ET.tostring(root, encoding="unicode") + "\n"


@dataclass(frozen=True)
class ExtraLink:
    """A geometry-less link hung from `parent` by a fixed joint ``<name>_joint`` (``parent_from_link``)."""

    name: str
    parent: str
    parent_from_link: np.ndarray
    comment: str = ""


@dataclass(frozen=True)
class JointComment:
    joint: str
    text: str


def _add_extra(root: ET.Element, extra: Sequence[ExtraLink]) -> None:
    for x in extra:
        if x.comment:
            root.append(ET.Comment(f" {x.comment} "))
        ET.SubElement(root, "link", name=x.name)
        joint = ET.SubElement(root, "joint", name=f"{x.name}_joint", type="fixed")
        ET.SubElement(joint, "parent", link=x.parent)
        ET.SubElement(joint, "child", link=x.name)
        _set_origin(joint, x.parent_from_link)


def _inertial(link: ET.Element) -> None:
    # PyBullet gives a link without an inertial a mass of 1 kg; a tiny one keeps the model light
    inertial = ET.SubElement(link, "inertial")
    ET.SubElement(inertial, "mass", value="0.001")
    ET.SubElement(inertial, "inertia", ixx="1e-6", ixy="0", ixz="0", iyy="1e-6", iyz="0", izz="1e-6")


def write_urdf_text(tree: RobotTree, *, comments: Sequence[JointComment] = (), header: str = "") -> str:
    """URDF text of a tree (links without geometry, joints with origins, axes and limits); a comment
    before each joint named in `comments`."""
    root = ET.Element("robot", name=tree.name)
    if header:
        root.append(ET.Comment(f" {header} "))
    for link in tree.links:
        _inertial(ET.SubElement(root, "link", name=link))
    notes: dict[str, list[str]] = {}
    for c in comments:
        notes.setdefault(c.joint, []).append(c.text)
    for j in tree.joints:
        for text in notes.get(j.name, []):
            root.append(ET.Comment(f" {text} "))
        el = ET.SubElement(root, "joint", name=j.name, type=j.type.value)
        ET.SubElement(el, "parent", link=j.parent)
        ET.SubElement(el, "child", link=j.child)
        _set_origin(el, j.origin)
        if j.type.movable:
            ET.SubElement(el, "axis", xyz=_fmt(j.axis))
        if j.type in (JointType.REVOLUTE, JointType.PRISMATIC):
            lo, hi = j.limits or ((-math.pi, math.pi) if j.type is JointType.REVOLUTE else (-1.0, 1.0))
            ET.SubElement(el, "limit", lower=f"{lo:.12g}", upper=f"{hi:.12g}", effort="100", velocity="1")
        if j.mimic:
            ET.SubElement(el, "mimic", joint=j.mimic, multiplier="1", offset="0")
    ET.indent(root)
    return '<?xml version="1.0"?>\n' + ET.tostring(root, encoding="unicode") + "\n"
