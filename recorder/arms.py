"""Arms: built-in and user spec files (generating a URDF), or any URDF plus a fiducial placement.

A spec describes a serial arm: a base box, a chain of revolute joints each followed by a link
(length, direction, cross-section), the fiducials (single ArUco markers or marker cubes) and a
default camera.  Every generated link is split at its middle by two hidden, never-commanded
joints (``<link>__bend`` revolute, ``<link>__stretch`` prismatic): deformation faults set them,
so a bent limb changes the geometry the camera sees.  The distal half is the link ``<link>_tip``.

On a URDF arm the joints to babble are read from the tree's structure (`joint_roles`): the serial
chain of movable joints from the base to the end of the arm; the gripper (mimic joints, their
masters and finger joints, with everything below them) is not babbled unless named, and a mimic
joint always follows its master (the simulation sets it; it is never an action).
"""
from __future__ import annotations

import dataclasses
import enum
import xml.etree.ElementTree as ET
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path

import numpy as np

from pipeline.errors import ConfigError, InputFileError
from pipeline.io.files import safe_file_name
from pipeline.transforms import matrix_from_xyz_rpy

from .yamlio import Section, load_yaml

ARUCO_DICTIONARY = "DICT_4X4_50"
#: quiet zone around each marker, in marker cells (a 4x4 marker is 6 cells with its border)
QUIET_CELLS = 1.0


class FiducialKind(str, enum.Enum):
    MARKER = "marker"  # one flat marker; the part frame is the marker frame
    CUBE = "cube"  # markers on the five faces other than -z; the part frame is the cube centre


@dataclass(frozen=True)
class FiducialSpec:
    part: str
    link: str
    kind: FiducialKind
    marker_size: float  # side of the black square, metres
    link_from_part: np.ndarray  # (4, 4)
    ids: tuple[int, ...]

    @property
    def face_size(self) -> float:
        """Side of one marker face including its white quiet zone (metres)."""
        return self.marker_size * (6 + 2 * QUIET_CELLS) / 6


@dataclass(frozen=True)
class CameraSpec:
    width: int = 640
    height: int = 480
    fov_deg: float = 50.0  # vertical field of view
    eye: tuple[float, float, float] = (1.2, -1.0, 0.9)
    target: tuple[float, float, float] = (0.0, 0.0, 0.4)
    up: tuple[float, float, float] = (0.0, 0.0, 1.0)
    near: float = 0.05
    far: float = 6.0
    #: render at this many times the resolution and average down to it (a box filter over each pixel,
    #: as a real sensor integrates light): marker edges then carry sub-pixel information that the
    #: renderer's point-sampled, hard-edged pixels do not. 1: the renderer's own pixels
    supersample: int = 1


@dataclass(frozen=True)
class Mimic:
    """A URDF ``<mimic>``: the joint is at ``multiplier * master + offset`` (rad or m)."""

    master: str
    multiplier: float = 1.0
    offset: float = 0.0

    def follow(self, master_value: float) -> float:
        return self.multiplier * master_value + self.offset


@dataclass(frozen=True)
class ArmModel:
    """Everything the simulator needs about an arm."""

    name: str
    urdf_path: Path  # file PyBullet loads (relative meshes resolve beside it)
    urdf_text: str  # exactly what was simulated
    commanded_joints: tuple[str, ...]
    bend_joints: dict[str, str]  # link -> hidden bend joint (generated arms only)
    stretch_joints: dict[str, str]  # link -> hidden stretch joint (generated arms only)
    deformable_links: tuple[str, ...]  # links in chain order that a deform fault may name
    fiducials: tuple[FiducialSpec, ...]
    camera: CameraSpec
    source_text: str  # the spec (or placement) file as given
    source_kind: str  # "spec" or "urdf"
    limits: dict[str, tuple[float, float]] = field(default_factory=dict)  # commanded joint -> (lower, upper) rad
    #: mimic joint -> the movable joint it follows (through chains of mimics); the simulation sets it from there
    mimic: dict[str, Mimic] = field(default_factory=dict)
    #: every joint of the gripper subtree (URDF arms): drive, mimic and finger joints and all below them
    gripper_joints: tuple[str, ...] = ()

    @property
    def arm_joints(self) -> tuple[str, ...]:
        """The commanded joints that move the arm, not its gripper (what a fault chosen by role names)."""
        return tuple(j for j in self.commanded_joints if j not in self.gripper_joints)


def builtin_arm_names() -> list[str]:
    return sorted(p.name[:-5] for p in (resources.files("recorder") / "builtin_arms").iterdir() if p.name.endswith(".yaml"))


def builtin_arm_description(name: str) -> str:
    data = load_yaml(Path(str(resources.files("recorder") / "builtin_arms" / f"{name}.yaml")))
    return str(data.get("description", "")).strip().splitlines()[0] if isinstance(data, dict) else ""


#: words that mark a gripper joint by name (in the joint's or its child link's name, any case): only the
#: tie-breaker of `joint_roles` when the tree branches into equally long chains
GRIPPER_WORDS = ("finger", "gripper", "grasp", "jaw", "claw")
#: ``--fiducials auto``: place marker cubes on the links automatically (`recorder.placement`)
AUTO_FIDUCIALS = "auto"
#: ``--fiducials end-effector``: only the fiducials of the last link of the chain (a built-in arm's, or
#: a URDF arm's auto placement's): one observed part behind every joint, as calibration data are
END_EFFECTOR_FIDUCIALS = "end-effector"
MOVABLE_TYPES = ("revolute", "prismatic", "continuous")
#: a branch of at most this many movable joints, with no branch of its own, beside another one from the same
#: link is a finger (a knuckle and its phalanges); a longer branch is an arm
MAX_FINGER_JOINTS = 3


def is_gripper_joint(joint: str, child_link: str) -> bool:
    """Whether a joint's name or its child link's name holds one of `GRIPPER_WORDS`. Names do not decide
    what is babbled (`joint_roles` reads the structure); this only breaks a tie between equally long
    branches."""
    text = f"{joint} {child_link}".lower()
    return any(w in text for w in GRIPPER_WORDS)


@dataclass(frozen=True)
class UrdfJoint:
    name: str
    kind: str  # the URDF type: revolute, prismatic, continuous, fixed, ...
    parent: str
    child: str

    @property
    def movable(self) -> bool:
        return self.kind in MOVABLE_TYPES


@dataclass(frozen=True)
class JointRoles:
    """What the movable joints of a URDF are, read from its tree (`joint_roles`)."""

    arm: tuple[str, ...]  # the serial chain from the base to the end of the arm, base first
    gripper: tuple[str, ...]  # movable joints of the gripper subtree: drive, mimic and finger joints, all below
    drive: tuple[str, ...]  # the masters of mimic joints (a gripper's drive joint)
    mimic: dict[str, Mimic]  # mimic joint -> its master, resolved through chains of mimics to a joint that is not one
    gripper_links: tuple[str, ...]  # the links the gripper joints move
    #: why the arm chain stops short of the end of the tree (it branches into equally long chains); None: it does not
    ambiguity: str | None = None


def urdf_joints(root: ET.Element) -> list[UrdfJoint]:
    """The URDF's ``<joint>`` elements, in document order."""
    out = []
    for el in root.findall("joint"):
        parent, child = el.find("parent"), el.find("child")
        out.append(UrdfJoint(el.get("name", ""), el.get("type", ""), "" if parent is None else parent.get("link", ""),
                             "" if child is None else child.get("link", "")))
    return out


def _mimics(root: ET.Element, joints: dict[str, UrdfJoint], where: str) -> dict[str, Mimic]:
    """Every movable joint's ``<mimic>``, its master resolved to a joint that mimics none."""
    direct: dict[str, Mimic] = {}
    for el in root.findall("joint"):
        name, tag = el.get("name", ""), el.find("mimic")
        if tag is None or not joints[name].movable:
            continue
        master = tag.get("joint", "")
        if master not in joints or not joints[master].movable:
            movable = ", ".join(j for j, v in joints.items() if v.movable and j != name)
            raise ConfigError(f"{where}: joint {name!r} mimics {master!r}, which is not a movable joint of the URDF "
                              f"(movable joints: {movable}); fix its <mimic joint=...>")
        try:
            direct[name] = Mimic(master, float(tag.get("multiplier", "1")), float(tag.get("offset", "0")))
        except ValueError:
            raise ConfigError(f"{where}: joint {name!r} has a non-numeric <mimic> multiplier or offset") from None
    resolved: dict[str, Mimic] = {}
    for name, m in direct.items():
        seen = [name]
        while m.master in direct:
            if m.master in seen:
                raise ConfigError(f"{where}: joint {name!r} mimics itself through {' -> '.join([*seen, m.master])}")
            seen.append(m.master)
            up = direct[m.master]
            m = Mimic(up.master, m.multiplier * up.multiplier, m.multiplier * up.offset + m.offset)
        resolved[name] = m
    return resolved


def urdf_joint_roles(urdf: Path) -> JointRoles:
    """`joint_roles` of a URDF file."""
    try:
        return joint_roles(ET.fromstring(urdf.read_text()), str(urdf))
    except OSError as exc:
        raise InputFileError(f"cannot read {urdf}: {exc.strerror or exc}") from None
    except (ET.ParseError, UnicodeDecodeError) as exc:
        raise InputFileError(f"{urdf} is not a loadable URDF: {exc}") from None


def joint_roles(root: ET.Element, where: str) -> JointRoles:
    """The roles of a URDF's movable joints, from its structure (names do not decide them).

    The gripper is the subtree below its seeds: mimic joints, their masters (the drive joint) and
    fingers (two or more revolute or prismatic joints from the same rigid body, links joined by fixed
    joints counting as one, each starting a serial branch of at most `MAX_FINGER_JOINTS` movable joints).
    A mimic joint or master with a joint below it that is neither a mimic nor itself couples arm
    joints (a parallelogram linkage): it is no gripper seed, and the mimic is passive.
    The arm is the serial chain of the other movable joints, mimics passed like fixed joints, from the
    root link; where the tree branches,
    it follows the branch with the longest chain (a tie: the branch whose joints are not all named like a
    gripper's, `is_gripper_joint`; else `ambiguity` says where, and the chain stops there).
    """
    listed = urdf_joints(root)
    joints = {j.name: j for j in listed}
    parent_joint: dict[str, UrdfJoint] = {}
    for j in listed:
        if j.child in parent_joint:
            raise ConfigError(f"{where}: link {j.child!r} is the child of two joints ({parent_joint[j.child].name}, "
                              f"{j.name}); a URDF is a tree")
        parent_joint[j.child] = j
    for j in listed:  # a loop would never reach a root
        link, steps = j.child, 0
        while link in parent_joint:
            link, steps = parent_joint[link].parent, steps + 1
            if steps > len(listed):
                raise ConfigError(f"{where}: the joints form a loop through joint {j.name!r}; a URDF is a tree")
    mimic = _mimics(root, joints, where)
    children: dict[str, list[UrdfJoint]] = {}
    for j in listed:
        children.setdefault(j.parent, []).append(j)

    def body(link: str) -> str:  # the rigid body of a link: the top link of its fixed-joint group
        while link in parent_joint and not parent_joint[link].movable:
            link = parent_joint[link].parent
        return link

    def movable_from(link: str, through: frozenset[str] = frozenset()) -> list[UrdfJoint]:
        """The movable joints whose parent is in the link's rigid body (`through`: joints crossed as if fixed)."""
        out = []
        for j in children.get(link, []):
            out.extend([j] if j.movable and j.name not in through else movable_from(j.child, through))
        return out

    def below(j: UrdfJoint) -> list[UrdfJoint]:  # j and every joint under it
        out = [j]
        for k in children.get(j.child, []):
            out.extend(below(k))
        return out

    def serial_length(j: UrdfJoint) -> int | None:  # movable joints of j's branch if it does not branch, else None
        n, nxt = 1, movable_from(j.child)
        while len(nxt) == 1:
            n, nxt = n + 1, movable_from(nxt[0].child)
        return n if not nxt else None

    seeds = set(mimic) | {m.master for m in mimic.values()}  # a chain's middle masters are mimics themselves
    # a mimic coupling arm joints (a parallelogram linkage) carries the rest of the arm: not a gripper
    seeds = {s for s in seeds if not any(k.movable and k.name not in mimic and k.name != s for k in below(joints[s]))}
    for link in {body(j.parent) for j in listed}:
        fingers = [j for j in movable_from(link) if j.kind in ("revolute", "prismatic")
                   and (n := serial_length(j)) is not None and n <= MAX_FINGER_JOINTS]
        if len(fingers) >= 2:
            seeds |= {j.name for j in fingers}
    subtree = [k for name in seeds for k in below(joints[name])]
    gripper = {k.name for k in subtree if k.movable}
    gripper_links = {k.child for k in subtree}

    passive = frozenset(mimic)  # never babbled: the arm's chain passes them like fixed joints

    def arm_from(link: str) -> list[UrdfJoint]:
        return [k for k in movable_from(link, passive) if k.name not in gripper]

    def depth(j: UrdfJoint) -> int:  # the longest chain of arm joints from j down
        return 1 + max((depth(k) for k in arm_from(j.child)), default=0)

    roots = [link for link in (el.get("name", "") for el in root.findall("link")) if link not in parent_joint]
    arm: list[str] = []
    ambiguity = None
    link = roots[0] if roots else ""
    while True:
        kids = arm_from(link)
        if not kids:
            break
        longest = max(depth(j) for j in kids)
        best = [j for j in kids if depth(j) == longest]
        if len(best) > 1:
            best = [j for j in best if not all(is_gripper_joint(k.name, k.child) for k in below(j) if k.movable)]
        if len(best) != 1:
            ambiguity = (f"{where}: the arm branches at link {link!r} into equally long chains (joints "
                         f"{', '.join(j.name for j in kids if depth(j) == longest)}); name the joints to babble "
                         "with --joints (or commanded_joints in a placement)")
            break
        arm.append(best[0].name)
        link = best[0].child
    order = [j.name for j in listed]
    return JointRoles(tuple(arm), tuple(n for n in order if n in gripper),
                      tuple(n for n in order if n in {m.master for m in mimic.values()}), mimic,
                      tuple(j.child for j in listed if j.child in gripper_links), ambiguity)


def is_urdf_arm(arm: str) -> bool:
    """``--arm`` names a URDF (a path, or ``pybullet_data:REL``) rather than a built-in arm or a spec file."""
    return arm.endswith(".urdf") or arm.startswith("pybullet_data:")


def arm_label(arm: str) -> str:
    """A short name for an ``--arm`` in tables: a URDF arm by its file's stem (``xarm6_robot.urdf``: xarm6)."""
    return Path(arm.split(":", 1)[-1]).stem.removesuffix("_robot") if is_urdf_arm(arm) else arm


def load_arm(arm: str, *, fiducials: str | None, workdir: Path, joints: tuple[str, ...] | None = None) -> ArmModel:
    """Resolve ``--arm`` (a built-in name, a spec file, or a URDF with ``--fiducials``: a placement
    file or ``auto``; ``pybullet_data:REL`` names a model shipped with PyBullet).

    Generated URDFs are written into `workdir` (a temporary directory owned by the caller).
    `joints`: the joints to babble (a URDF arm's; default: every movable joint but the gripper's).
    """
    if fiducials == END_EFFECTOR_FIDUCIALS:
        model = load_arm(arm, fiducials=AUTO_FIDUCIALS if is_urdf_arm(arm) else None, workdir=workdir, joints=joints)
        return end_effector_only(model)
    if arm.startswith("pybullet_data:"):
        arm = str(_resolve_urdf(arm, Path(".")))
    path = Path(arm)
    if joints is not None and path.suffix != ".urdf" and not (path.exists() and "urdf" in _placement_keys(path)):
        raise ConfigError("--joints is for URDF arms; a spec file commands all its joints")
    if arm in builtin_arm_names() and not path.exists():
        path = Path(str(resources.files("recorder") / "builtin_arms" / f"{arm}.yaml"))
    elif not path.exists():
        if path.suffix in (".yaml", ".yml", ".urdf"):
            raise InputFileError(f"arm file {arm} does not exist")
        raise ConfigError(f"unknown arm {arm!r}; built-in arms: {', '.join(builtin_arm_names())} (or a spec/URDF path)")
    if path.suffix == ".urdf":
        if fiducials is None:
            raise ConfigError(f"arm {arm} is a URDF: pass --fiducials PLACEMENT.yaml to say where the markers sit "
                              "(or --fiducials auto)")
        return _load_urdf_arm(path, None if fiducials == AUTO_FIDUCIALS else Path(fiducials), joints)
    if fiducials is not None:
        raise ConfigError("--fiducials is only for URDF arms; a spec file places its own fiducials")
    raw = load_yaml(path)
    if isinstance(raw, dict) and "urdf" in raw:  # a placement that names its URDF
        return _load_urdf_arm(_resolve_urdf(str(raw["urdf"]), path), path, joints)
    return _load_spec_arm(path, workdir)


def end_effector_only(model: ArmModel) -> ArmModel:
    """`model` with only the fiducials of its last link along the chain (the deepest link that carries
    one): the recorder's end-effector-only observation mode (`END_EFFECTOR_FIDUCIALS`)."""
    parent_of = {j.child: j.parent for j in urdf_joints(ET.fromstring(model.urdf_text))}

    def depth(link: str) -> int:
        d = 0
        while link in parent_of:
            link, d = parent_of[link], d + 1
        return d

    if not model.fiducials:
        raise ConfigError(f"arm {model.name} has no fiducials to keep")
    deepest = max(depth(f.link) for f in model.fiducials)
    kept = tuple(f for f in model.fiducials if depth(f.link) == deepest)
    return dataclasses.replace(model, fiducials=kept)


def _placement_keys(path: Path) -> set[str]:
    try:
        raw = load_yaml(path)
    except (ConfigError, InputFileError):
        return set()
    return set(raw) if isinstance(raw, dict) else set()


def _resolve_urdf(ref: str, placement: Path) -> Path:
    """``pybullet_data:REL`` (a model shipped with PyBullet) or a path relative to the placement."""
    if ref.startswith("pybullet_data:"):
        import pybullet_data

        return Path(pybullet_data.getDataPath()) / ref.split(":", 1)[1]
    p = Path(ref)
    return p if p.is_absolute() else placement.parent / p


# --- spec files -------------------------------------------------------------------------------
_SPEC_KEYS = ("name", "description", "base", "joints", "fiducials", "camera", "module")
_JOINT_KEYS = ("name", "axis", "limits_deg", "offset", "rpy_deg", "link", "effort")
_LINK_KEYS = ("name", "length", "direction", "width", "bend_axis", "color")
_FIDUCIAL_KEYS = ("part", "link", "kind", "marker_size", "xyz", "rpy_deg", "ids")
_CAMERA_KEYS = ("width", "height", "fov_deg", "eye", "target", "up", "near", "far", "supersample")


def _load_spec_arm(path: Path, workdir: Path) -> ArmModel:
    raw = load_yaml(path)
    spec = Section(raw, str(path), _SPEC_KEYS)
    name = spec.string("name")
    module = spec.number("module", 0.1, positive=True)
    base = Section(spec.required("base"), f"{path}.base", ("size", "color"))
    base_size = base.vector("size", 3)
    joints = spec.sections("joints", _JOINT_KEYS)
    if not joints:
        raise ConfigError(f"{path}.joints: an arm needs at least one joint")

    robot = ET.Element("robot", name=name)
    _add_link(robot, "base", box=(base_size, (0, 0, base_size[2] / 2)), mass=0.0, color=base.get("color", [0.25, 0.25, 0.3, 1]))
    parent, parent_end = "base", np.array([0.0, 0.0, base_size[2]])
    commanded: list[str] = []
    bends: dict[str, str] = {}
    stretches: dict[str, str] = {}
    links: list[str] = []
    limits: dict[str, tuple[float, float]] = {}
    seen = {"base"}
    for j in joints:
        jname = j.string("name")
        axis = np.array(j.vector("axis", 3))
        if np.linalg.norm(axis) < 1e-9:
            raise ConfigError(f"{j.where}.axis: must not be zero")
        lo, hi = j.vector("limits_deg", 2)
        if not -360.0 <= lo < hi <= 360.0:
            raise ConfigError(f"{j.where}.limits_deg: expected [lower, upper] with -360 <= lower < upper <= 360, "
                              f"got {[lo, hi]}")
        link = Section(j.required("link"), f"{j.where}.link", _LINK_KEYS)
        lname = link.string("name")
        for n in (jname, lname, lname + "_tip"):
            if n in seen:
                raise ConfigError(f"{j.where}: name {n!r} is used twice")
            seen.add(n)
        length = link.number("length", positive=True)
        direction = np.array(link.vector("direction", 3, (0, 0, 1)))
        direction = direction / max(np.linalg.norm(direction), 1e-12)
        width = link.number("width", module * 0.8, positive=True)
        bend_axis = np.array(link.vector("bend_axis", 3, _perpendicular(direction)))
        color = link.get("color", [0.15, 0.3, 0.7, 1])
        origin = parent_end + np.array(j.vector("offset", 3, (0, 0, 0)))
        rpy = np.radians(j.vector("rpy_deg", 3, (0, 0, 0)))
        effort = j.number("effort", 200.0, positive=True)

        half = length / 2
        seg = _segment_box(direction, half, width)
        _add_link(robot, lname, box=seg, mass=1.0, color=color)
        _add_joint(robot, jname, "revolute", parent, lname, origin, rpy, axis,
                   (np.radians(lo), np.radians(hi)), effort)
        mid = lname + "__mid"
        _add_link(robot, mid, box=None, mass=0.05, color=color)
        _add_joint(robot, lname + "__bend", "revolute", lname, mid, direction * half, (0, 0, 0), bend_axis,
                   (-np.pi, np.pi), 5000.0)
        tip = lname + "_tip"
        _add_link(robot, tip, box=seg, mass=0.8, color=color)
        _add_joint(robot, lname + "__stretch", "prismatic", mid, tip, (0, 0, 0), (0, 0, 0), direction,
                   (-0.5, 0.5), 5000.0)
        commanded.append(jname)
        limits[jname] = (float(np.radians(lo)), float(np.radians(hi)))
        bends[lname] = lname + "__bend"
        stretches[lname] = lname + "__stretch"
        links.append(lname)
        parent, parent_end = tip, direction * half

    all_links = seen - {j.string("name") for j in joints}
    fiducials = _parse_fiducials(spec.sections("fiducials", _FIDUCIAL_KEYS), all_links, where=str(path))
    camera = _parse_camera(spec.get("camera"), f"{path}.camera")
    ET.indent(robot)
    urdf_text = ET.tostring(robot, encoding="unicode") + "\n"
    urdf_path = workdir / safe_file_name(name, ".urdf")  # the name is the spec's: never a path
    urdf_path.write_text(urdf_text)
    return ArmModel(name, urdf_path, urdf_text, tuple(commanded), bends, stretches, tuple(links), fiducials,
                    camera, path.read_text(), "spec", limits)


def _perpendicular(direction: np.ndarray) -> tuple[float, float, float]:
    trial = np.array([1.0, 0.0, 0.0]) if abs(direction[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    perp = np.cross(direction, trial)
    perp /= np.linalg.norm(perp)
    return (float(perp[0]), float(perp[1]), float(perp[2]))


def _segment_box(direction: np.ndarray, half: float, width: float) -> tuple[tuple[float, ...], tuple[float, ...]]:
    # axis-aligned box along the dominant axis of `direction`
    size = [width, width, width]
    k = int(np.argmax(np.abs(direction)))
    size[k] = max(half - 0.004, 0.01)
    centre = direction * half / 2
    return (tuple(size), tuple(float(c) for c in centre))


def _fmt(values: object) -> str:
    return " ".join(f"{float(v):.9g}" for v in values)  # type: ignore[attr-defined]


def _add_link(robot: ET.Element, name: str, *, box: tuple | None, mass: float, color: object) -> None:
    link = ET.SubElement(robot, "link", name=name)
    inertial = ET.SubElement(link, "inertial")
    ET.SubElement(inertial, "origin", xyz="0 0 0", rpy="0 0 0")
    ET.SubElement(inertial, "mass", value=f"{mass:g}")
    i = max(mass, 0.01) * 0.004
    ET.SubElement(inertial, "inertia", ixx=f"{i:g}", ixy="0", ixz="0", iyy=f"{i:g}", iyz="0", izz=f"{i:g}")
    if box is None:
        return
    size, centre = box
    for tag in ("visual", "collision"):
        el = ET.SubElement(link, tag)
        ET.SubElement(el, "origin", xyz=_fmt(centre), rpy="0 0 0")
        geom = ET.SubElement(el, "geometry")
        ET.SubElement(geom, "box", size=_fmt(size))
        if tag == "visual":
            mat = ET.SubElement(el, "material", name=f"{name}_material")
            ET.SubElement(mat, "color", rgba=_fmt(color))  # type: ignore[arg-type]


def _add_joint(robot: ET.Element, name: str, kind: str, parent: str, child: str, xyz: object, rpy: object,
               axis: object, limits: tuple[float, float], effort: float) -> None:
    joint = ET.SubElement(robot, "joint", name=name, type=kind)
    ET.SubElement(joint, "parent", link=parent)
    ET.SubElement(joint, "child", link=child)
    ET.SubElement(joint, "origin", xyz=_fmt(xyz), rpy=_fmt(rpy))
    ET.SubElement(joint, "axis", xyz=_fmt(axis))
    ET.SubElement(joint, "limit", lower=f"{limits[0]:.9g}", upper=f"{limits[1]:.9g}", effort=f"{effort:g}", velocity="3")
    ET.SubElement(joint, "dynamics", damping="1.0", friction="0.0")


def _parse_fiducials(items: list[Section], links: set[str], where: str) -> tuple[FiducialSpec, ...]:
    if not items:
        raise ConfigError(f"{where}.fiducials: at least one fiducial is needed")
    out: list[FiducialSpec] = []
    next_id = 0
    used: set[int] = set()
    parts: set[str] = set()
    for f in items:
        part = f.string("part")
        if part in parts:
            raise ConfigError(f"{f.where}.part: part {part!r} is placed twice")
        parts.add(part)
        link = f.string("link")
        if link not in links:
            raise ConfigError(f"{f.where}.link: no link {link!r} in the arm (links: {', '.join(sorted(links))})")
        kind_name = f.string("kind", "cube")
        try:
            kind = FiducialKind(kind_name)
        except ValueError:
            raise ConfigError(f"{f.where}.kind: expected 'marker' or 'cube', got {kind_name!r}") from None
        size = f.number("marker_size", positive=True)
        n_markers = 5 if kind is FiducialKind.CUBE else 1
        if f.has("ids"):
            ids_raw = f.get("ids")
            if not isinstance(ids_raw, list) or len(ids_raw) != n_markers or not all(isinstance(i, int) for i in ids_raw):
                raise ConfigError(f"{f.where}.ids: expected a list of {n_markers} integers")
            ids = tuple(ids_raw)
        else:
            ids = tuple(range(next_id, next_id + n_markers))
        if used & set(ids) or min(ids) < 0 or max(ids) >= 50:
            raise ConfigError(f"{f.where}.ids: marker ids must be distinct and in 0..49 ({ARUCO_DICTIONARY})")
        used |= set(ids)
        next_id = max(used) + 1
        link_from_part = matrix_from_xyz_rpy(f.vector("xyz", 3, (0, 0, 0)), np.radians(f.vector("rpy_deg", 3, (0, 0, 0))))
        out.append(FiducialSpec(part, link, kind, size, link_from_part, ids))
    return tuple(out)


def validate_camera(cam: CameraSpec, where: str) -> None:
    """Refuse camera set-ups that cannot render: checked before any output is opened."""
    values = [*cam.eye, *cam.target, *cam.up, cam.fov_deg, cam.near, cam.far]
    if not all(np.isfinite(values)):
        raise ConfigError(f"{where}: camera eye, target, up, fov, near and far must be finite numbers")
    if not (16 <= cam.width <= 8192 and 16 <= cam.height <= 8192):
        raise ConfigError(f"{where}: image size {cam.width}x{cam.height} outside 16..8192 pixels")
    if not (isinstance(cam.supersample, int) and 1 <= cam.supersample <= 4):
        raise ConfigError(f"{where}: supersample must be an integer from 1 to 4, got {cam.supersample!r}")
    if cam.width * cam.supersample > 8192 or cam.height * cam.supersample > 8192:
        raise ConfigError(f"{where}: {cam.width}x{cam.height} supersampled {cam.supersample}x exceeds 8192 pixels")
    if not 0 < cam.fov_deg < 170:
        raise ConfigError(f"{where}: fov_deg must be in (0, 170), got {cam.fov_deg}")
    if not 0 < cam.near < cam.far:
        raise ConfigError(f"{where}: expected 0 < near < far, got near {cam.near}, far {cam.far}")
    view = np.subtract(cam.target, cam.eye)
    if np.linalg.norm(view) < 1e-6:
        raise ConfigError(f"{where}: the camera eye and target are the same point")
    if np.linalg.norm(np.cross(view / np.linalg.norm(view), cam.up)) < 1e-3 * max(float(np.linalg.norm(cam.up)), 1e-12):
        raise ConfigError(f"{where}: the camera looks along its up vector {list(cam.up)}; choose another up or eye")


def _parse_camera(raw: object, where: str) -> CameraSpec:
    if raw is None:
        return CameraSpec()
    c = Section(raw, where, _CAMERA_KEYS)
    d = CameraSpec()
    cam = CameraSpec(
        width=c.integer("width", d.width, minimum=16),
        height=c.integer("height", d.height, minimum=16),
        fov_deg=c.number("fov_deg", d.fov_deg, positive=True),
        eye=c.vector("eye", 3, d.eye),  # type: ignore[arg-type]
        target=c.vector("target", 3, d.target),  # type: ignore[arg-type]
        up=c.vector("up", 3, d.up),  # type: ignore[arg-type]
        near=c.number("near", d.near, positive=True),
        far=c.number("far", d.far, positive=True),
        supersample=c.integer("supersample", d.supersample, minimum=1),
    )
    validate_camera(cam, where)
    return cam


# --- URDF + placement -------------------------------------------------------------------------
_PLACEMENT_KEYS = ("name", "description", "urdf", "commanded_joints", "fiducials", "camera")


def _load_urdf_arm(urdf: Path, placement_path: Path | None, joints: tuple[str, ...] | None = None) -> ArmModel:
    """A URDF arm with a placement file, or (`placement_path` None) with fiducials placed automatically."""
    if not urdf.is_file():
        raise InputFileError(f"URDF {urdf} does not exist")
    try:
        urdf_text = urdf.read_text()
        root = ET.fromstring(urdf_text)
    except OSError as exc:
        raise InputFileError(f"cannot read {urdf}: {exc.strerror or exc}") from None
    except (ET.ParseError, UnicodeDecodeError) as exc:
        raise InputFileError(f"{urdf} is not a loadable URDF: {exc}") from None
    if root.tag != "robot":
        raise InputFileError(f"{urdf} is not a URDF (root element <{root.tag}>, expected <robot>)")
    links = {el.get("name", "") for el in root.findall("link")}
    movable = [j.name for j in urdf_joints(root) if j.movable]
    where = str(placement_path) if placement_path is not None else f"{urdf} (--fiducials auto)"
    spec = Section(load_yaml(placement_path) if placement_path is not None else {}, where, _PLACEMENT_KEYS)
    if not movable:
        raise InputFileError(f"{urdf} has no movable (revolute, prismatic or continuous) joint to babble with")
    roles = joint_roles(root, str(urdf))
    named = joints is not None or spec.has("commanded_joints")
    if not named and roles.ambiguity is not None:
        raise ConfigError(roles.ambiguity)
    default = list(roles.arm) or [j for j in movable if j not in roles.mimic]
    commanded = list(joints) if joints is not None else spec.get("commanded_joints", default)
    what = "--joints" if joints is not None else f"{where}.commanded_joints"
    if not isinstance(commanded, list) or not commanded:
        raise ConfigError(f"{what}: expected a non-empty list of joint names")
    for j in commanded:
        if j not in movable:
            raise ConfigError(f"{what}: no movable joint {j!r} in {urdf} (it has: {', '.join(movable)})")
        if j in roles.mimic:
            raise ConfigError(f"{what}: joint {j!r} is a mimic joint: it follows {roles.mimic[j].master!r} and is "
                              f"never commanded; name {roles.mimic[j].master!r} instead")
    if len(set(commanded)) != len(commanded):
        raise ConfigError(f"{what}: a joint is named twice ({', '.join(commanded)})")
    camera = _parse_camera(spec.get("camera"), f"{where}.camera")
    if placement_path is not None:
        fiducials = _parse_fiducials(spec.sections("fiducials", _FIDUCIAL_KEYS), links, where=where)
    else:
        from .placement import auto_fiducials

        fiducials = auto_fiducials(urdf, tuple(commanded), camera)
    # faults chosen by role deform arm links: a finger is not the arm's tool
    chain_links = [j.child for j in urdf_joints(root) if j.name in commanded and j.name not in roles.gripper]
    name = spec.string("name", root.get("name") or urdf.stem)
    limits = {}
    for el in root.findall("joint"):
        limit = el.find("limit")
        if el.get("name") in commanded and el.get("type") != "continuous" and limit is not None:
            try:
                limits[el.get("name", "")] = (float(limit.get("lower", "0")), float(limit.get("upper", "0")))
            except ValueError:
                raise InputFileError(f"{urdf}: joint {el.get('name')} has a non-numeric limit") from None
    source = placement_path.read_text() if placement_path is not None else placement_yaml(urdf, tuple(commanded),
                                                                                          fiducials)
    return ArmModel(name, urdf.resolve(), urdf_text, tuple(commanded), {}, {}, tuple(chain_links), fiducials,
                    camera, source, "urdf", limits, roles.mimic, roles.gripper)


def placement_yaml(urdf: Path, commanded: tuple[str, ...], fiducials: tuple[FiducialSpec, ...]) -> str:
    """A placement file (the form `--fiducials FILE` reads) for these joints and fiducials."""
    import yaml

    from pipeline.transforms import xyz_rpy_from_matrix

    items = []
    for f in fiducials:
        xyz, rpy = xyz_rpy_from_matrix(f.link_from_part)
        items.append({"part": f.part, "link": f.link, "kind": f.kind.value, "marker_size": round(f.marker_size, 4),
                      "xyz": [round(float(v), 4) for v in xyz], "rpy_deg": [round(float(np.degrees(v)), 2) for v in rpy],
                      "ids": list(f.ids)})
    return yaml.safe_dump({"urdf": str(urdf), "commanded_joints": list(commanded), "fiducials": items},
                          sort_keys=False)
