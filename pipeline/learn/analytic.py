"""The engineered body schema: fixed transform chains read from the log's URDF (the paper's
hand-calibrated starting model), for comparison with learned schemas and as `detect --initial`.

It needs what an engineer knows and the learning stages never read: the URDF simulated, where each
fiducial sits on which link, and the camera's pose (the log's ground-truth attachments).
"""
from __future__ import annotations

import xml.etree.ElementTree as ET
from typing import Any

import numpy as np

from pipeline.errors import LogFormatError
from pipeline.io import contracts as C
from pipeline.learn.schema import analytic_model_doc
from pipeline.transforms import CAMERA_FRAME, invert, matrix_from_pose, matrix_from_xyz_rpy


def _joints(urdf_text: str) -> dict[str, tuple[str, str, np.ndarray, np.ndarray, str]]:
    """child link -> (parent link, joint name, parent_from_joint origin, axis, type)."""
    out = {}
    for j in ET.fromstring(urdf_text).findall("joint"):
        origin = j.find("origin")
        xyz = [float(v) for v in (origin.get("xyz", "0 0 0") if origin is not None else "0 0 0").split()]
        rpy = [float(v) for v in (origin.get("rpy", "0 0 0") if origin is not None else "0 0 0").split()]
        axis_el = j.find("axis")
        axis = np.array([float(v) for v in (axis_el.get("xyz", "1 0 0") if axis_el is not None else "1 0 0").split()])
        parent, child = j.find("parent"), j.find("child")
        assert parent is not None and child is not None
        out[child.get("link", "")] = (parent.get("link", ""), j.get("name", ""), matrix_from_xyz_rpy(xyz, rpy),
                                      axis / np.linalg.norm(axis), j.get("type", "fixed"))
    return out


def _limits(urdf_text: str, joints: list[str]) -> dict[str, list[float]] | None:
    """The URDF's position limits of the commanded joints (None if any has none)."""
    out = {}
    for j in ET.fromstring(urdf_text).findall("joint"):
        limit = j.find("limit")
        if j.get("name") in joints and limit is not None and "lower" in limit.attrib and "upper" in limit.attrib:
            out[j.get("name", "")] = [float(limit.get("lower", "0")), float(limit.get("upper", "0"))]
    return out if len(out) == len(joints) else None


def _chain(joints: dict[str, Any], ancestor: str, link: str) -> list[tuple[str, np.ndarray, np.ndarray, str]]:
    """Joints from `ancestor` down to `link`: (name, origin, axis, type), root first."""
    out = []
    seen = set()
    while link != ancestor:
        if link not in joints or link in seen:
            raise LogFormatError(f"link {ancestor} is not an ancestor of {link} in the URDF")
        seen.add(link)
        parent, name, origin, axis, kind = joints[link]
        out.append((name, origin, axis, kind))
        link = parent
    return out[::-1]


def analytic_document(header: C.LogHeader) -> C.SchemaDoc:
    """The engineered schema of a log (its URDF, fiducial placement and camera pose)."""
    try:
        return _analytic_document(header)
    except ET.ParseError as exc:
        raise LogFormatError(f"the log's {C.ATTACHMENT_URDF} attachment is not valid XML ({exc})") from None
    except (KeyError, TypeError, ValueError, IndexError, AttributeError) as exc:
        raise LogFormatError(f"the log's {C.ATTACHMENT_GROUND_TRUTH} or {C.ATTACHMENT_URDF} attachment is incomplete "
                             f"({type(exc).__name__}: {exc})") from None


def _analytic_document(header: C.LogHeader) -> C.SchemaDoc:
    urdf = header.attachments.get(C.ATTACHMENT_URDF)
    gt = header.json_attachment(C.ATTACHMENT_GROUND_TRUTH)
    if urdf is None or gt is None:
        raise LogFormatError(f"the log has no {C.ATTACHMENT_URDF} or {C.ATTACHMENT_GROUND_TRUTH} attachment: an "
                             "analytic schema needs the robot's URDF, the fiducial placement and the camera pose")
    joints = _joints(urdf.decode("utf-8", errors="replace"))
    commanded = list(gt["commanded_joints"])
    parts = gt["parts"]
    order = sorted(parts, key=lambda p: len(parts[p]["joints_to_root"]))
    world_from_cam = matrix_from_pose(gt["world_from_camera"]["t"], gt["world_from_camera"]["q"])
    # the world is the URDF's root link (the one no joint has as its child)
    children = set(joints)
    parents = {v[0] for v in joints.values()}
    roots = sorted(parents - children)
    root_link = roots[0] if roots else next(iter({p["link"] for p in parts.values() if not p["joints_to_root"]}), None)
    edges = []
    placed: list[str] = []
    for part in order:
        info = parts[part]
        link_from_part = matrix_from_pose(info["link_from_part"]["t"], info["link_from_part"]["q"])
        # parent: the placed part whose link is the nearest ancestor (or the same link); else the camera
        parent, chain = CAMERA_FRAME, None
        parent_from_link = np.eye(4)
        best = -1
        for other in placed:
            o = parts[other]
            try:
                c = _chain(joints, o["link"], info["link"])
            except LogFormatError:
                continue
            depth = len(o["joints_to_root"])
            if depth > best:
                best, parent, chain = depth, other, c
                parent_from_link = invert(matrix_from_pose(o["link_from_part"]["t"], o["link_from_part"]["q"]))
        if chain is None:
            root = root_link or info["link"]
            chain = _chain(joints, root, info["link"])
            parent_from_link = invert(world_from_cam)  # the root link is the world frame
        fixed = [parent_from_link]
        axes, actions, types = [], [], []
        for name, origin, axis, kind in chain:
            fixed[-1] = fixed[-1] @ origin
            if name in commanded:
                if kind not in ("revolute", "continuous", "prismatic"):
                    raise LogFormatError(f"commanded joint {name} is {kind!r} in the URDF; expected revolute, "
                                         "continuous or prismatic")
                axes.append(axis)
                actions.append(name)
                types.append("prismatic" if kind == "prismatic" else "revolute")
                fixed.append(np.eye(4))
        fixed[-1] = fixed[-1] @ link_from_part
        model = analytic_model_doc(fixed, axes, types).model_dump()
        edges.append({"parent": parent, "child": part, "actions": actions, "model": model})
        placed.append(part)
    return C.SchemaDoc.model_validate({
            "root": CAMERA_FRAME, "joints": commanded, "valid": True, "layer": None, "edges": edges,
            "joint_ranges": _limits(urdf.decode("utf-8", errors="replace"), commanded),
            "structure": [f"{e['child']} {'moves with ' + ' and '.join(e['actions']) if e['actions'] else 'is rigidly attached'}"
                          f" {'relative to' if e['actions'] else 'to'} {e['parent']}" for e in edges],
            "thresholds": None})
