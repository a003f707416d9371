"""A robot's kinematic tree as a URDF describes it: links joined by joints with origins and axes.

No file format here (`pipeline.io.urdf` reads and writes URDF text): a `RobotTree` is the nominal
model that `pipeline.learn.calibrate` refines and that a body schema is exported to. Conventions
are URDF's: a joint's ``origin`` is ``parent_from_joint`` at position 0; the child link's frame is
the joint frame moved by the joint, a rotation about ``axis`` (unit, joint frame) by ``q`` radians
(revolute, continuous) or a translation along it by ``q`` metres (prismatic); ``fixed`` joints do
not move.
"""
from __future__ import annotations

import enum
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, replace

import numpy as np
from scipy.spatial.transform import Rotation

from pipeline.errors import BodySchemaError


class JointType(str, enum.Enum):
    REVOLUTE = "revolute"
    CONTINUOUS = "continuous"
    PRISMATIC = "prismatic"
    FIXED = "fixed"

    @property
    def movable(self) -> bool:
        return self is not JointType.FIXED

    @property
    def kind(self) -> str:
        """The body schema's joint kind: ``revolute`` (also continuous) or ``prismatic``."""
        return "prismatic" if self is JointType.PRISMATIC else "revolute"


@dataclass(frozen=True)
class RobotJoint:
    name: str
    type: JointType
    parent: str
    child: str
    origin: np.ndarray  # (4, 4) parent_from_joint at position 0
    axis: np.ndarray = field(default_factory=lambda: np.array([1.0, 0.0, 0.0]))  # (3,) unit, joint frame
    limits: tuple[float, float] | None = None  # (lower, upper) rad or m; None: none given (or continuous)
    mimic: str | None = None  # the joint whose position this one follows (multiplier 1, offset 0)

    def motion(self, q: np.ndarray) -> np.ndarray:
        """``(n, 4, 4)`` joint_from_child at positions ``q (n,)``."""
        q = np.asarray(q, dtype=np.float64).reshape(-1)
        out = np.broadcast_to(np.eye(4), (len(q), 4, 4)).copy()
        if self.type is JointType.PRISMATIC:
            out[:, :3, 3] = np.outer(q, self.axis)
        elif self.type.movable:
            out[:, :3, :3] = Rotation.from_rotvec(np.outer(q, self.axis)).as_matrix()
        return out


@dataclass(frozen=True)
class RobotTree:
    """Links and the joints between them; every link but the root is the child of one joint."""

    name: str
    links: tuple[str, ...]
    joints: tuple[RobotJoint, ...]

    def __post_init__(self) -> None:
        names = [j.name for j in self.joints]
        if len(set(names)) != len(names):
            dup = next(n for n in names if names.count(n) > 1)
            raise BodySchemaError(f"robot {self.name}: joint name {dup!r} is used twice")
        if len(set(self.links)) != len(self.links):
            dup = next(n for n in self.links if self.links.count(n) > 1)
            raise BodySchemaError(f"robot {self.name}: link name {dup!r} is used twice")
        known = set(self.links)
        children: set[str] = set()
        for j in self.joints:
            for link in (j.parent, j.child):
                if link not in known:
                    raise BodySchemaError(f"robot {self.name}: joint {j.name} names link {link!r}, which is not "
                                          "defined")
            if j.child in children:
                raise BodySchemaError(f"robot {self.name}: link {j.child} is the child of more than one joint")
            children.add(j.child)
        roots = [link for link in self.links if link not in children]
        if len(roots) != 1:
            raise BodySchemaError(f"robot {self.name}: expected one root link (no joint's child), found "
                                  f"{len(roots)}: {', '.join(roots) or 'none (a cycle)'}")
        for link in self.links:  # every link reaches the root (no cycle)
            self.chain(link)

    @property
    def root(self) -> str:
        children = {j.child for j in self.joints}
        return next(link for link in self.links if link not in children)

    @property
    def by_child(self) -> dict[str, RobotJoint]:
        return {j.child: j for j in self.joints}

    @property
    def by_name(self) -> dict[str, RobotJoint]:
        return {j.name: j for j in self.joints}

    def joint(self, name: str) -> RobotJoint:
        try:
            return self.by_name[name]
        except KeyError:
            raise BodySchemaError(f"robot {self.name} has no joint {name!r} (joints: "
                                  f"{', '.join(j.name for j in self.joints)})") from None

    def check_link(self, link: str) -> str:
        if link not in self.links:
            raise BodySchemaError(f"robot {self.name} has no link {link!r} (links: {', '.join(self.links)})")
        return link

    def chain(self, link: str, ancestor: str | None = None) -> list[RobotJoint]:
        """The joints from `ancestor` (default: the root) down to `link`, in order."""
        self.check_link(link)
        by_child = self.by_child
        out: list[RobotJoint] = []
        stop = self.root if ancestor is None else ancestor
        while link != stop:
            j = by_child.get(link)
            if j is None:
                raise BodySchemaError(f"robot {self.name}: link {stop} is not an ancestor of {link}")
            out.append(j)
            link = j.parent
            if len(out) > len(self.joints):
                raise BodySchemaError(f"robot {self.name}: its joints form a cycle through link {link}")
        return out[::-1]

    def is_ancestor(self, ancestor: str, link: str) -> bool:
        try:
            self.chain(link, ancestor)
        except BodySchemaError:
            return False
        return True

    @property
    def movable_joints(self) -> tuple[str, ...]:
        """Movable joints, parents before children (a breadth-first walk from the root)."""
        out, frontier = [], [self.root]
        kids: dict[str, list[RobotJoint]] = {}
        for j in self.joints:
            kids.setdefault(j.parent, []).append(j)
        while frontier:
            nxt = []
            for link in frontier:
                for j in kids.get(link, []):
                    if j.type.movable:
                        out.append(j.name)
                    nxt.append(j.child)
            frontier = nxt
        return tuple(out)

    @property
    def leaves(self) -> tuple[str, ...]:
        parents = {j.parent for j in self.joints}
        return tuple(link for link in self.links if link not in parents)

    def link_from_link(self, ancestor: str, link: str, positions: Mapping[str, np.ndarray], n: int) -> np.ndarray:
        """``(n, 4, 4)`` ancestor_from_link at joint positions (name -> ``(n,)``; a movable joint
        not given is at 0)."""
        out = np.broadcast_to(np.eye(4), (n, 4, 4)).copy()
        for j in self.chain(link, ancestor):
            out = out @ j.origin
            source = j.mimic or j.name
            if j.type.movable and source in positions:
                out = out @ j.motion(np.broadcast_to(np.asarray(positions[source], dtype=np.float64), (n,)))
        return out

    def forward(self, positions: Mapping[str, np.ndarray], links: Sequence[str] | None = None) -> dict[str, np.ndarray]:
        """root_from_link ``(n, 4, 4)`` of each link (default: all) at joint positions ``(n,)`` each."""
        n = len(next(iter(positions.values()))) if positions else 1
        return {link: self.link_from_link(self.root, link, positions, n) for link in (links or self.links)}

    def with_origins(self, origins: Mapping[str, np.ndarray]) -> RobotTree:
        """The same tree with some joints' origins replaced (by joint name)."""
        unknown = [n for n in origins if n not in self.by_name]
        if unknown:
            raise BodySchemaError(f"robot {self.name} has no joint {unknown[0]!r}")
        joints = tuple(replace(j, origin=np.asarray(origins[j.name], dtype=np.float64)) if j.name in origins else j
                       for j in self.joints)
        return replace(self, joints=joints)
