"""Arms: built-in and user spec files (generating a URDF), or any URDF plus a fiducial placement.

A spec describes a serial arm: a base box, a chain of revolute joints each followed by a link
(length, direction, cross-section), the fiducials (single ArUco markers or marker cubes) and a
default camera.  Every generated link is split at its middle by two hidden, never-commanded
joints (``<link>__bend`` revolute, ``<link>__stretch`` prismatic): deformation faults set them,
so a bent limb changes the geometry the camera sees.  The distal half is the link ``<link>_tip``.
"""
from __future__ import annotations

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


def builtin_arm_names() -> list[str]:
    return sorted(p.name[:-5] for p in (resources.files("recorder") / "builtin_arms").iterdir() if p.name.endswith(".yaml"))


def builtin_arm_description(name: str) -> str:
    data = load_yaml(Path(str(resources.files("recorder") / "builtin_arms" / f"{name}.yaml")))
    return str(data.get("description", "")).strip().splitlines()[0] if isinstance(data, dict) else ""


#: words that mark a gripper joint (in the joint's or its child link's name, any case): not babbled by default
GRIPPER_WORDS = ("finger", "gripper", "grasp", "jaw", "claw")
#: ``--fiducials auto``: place marker cubes on the links automatically (`recorder.placement`)
AUTO_FIDUCIALS = "auto"


def is_gripper_joint(joint: str, child_link: str) -> bool:
    """The documented rule: a joint whose name or child link's name holds one of `GRIPPER_WORDS`
    opens and closes a gripper; it is not babbled unless named (``--joints``, ``commanded_joints``)."""
    text = f"{joint} {child_link}".lower()
    return any(w in text for w in GRIPPER_WORDS)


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
    movable_el = [el for el in root.findall("joint") if el.get("type") in ("revolute", "prismatic", "continuous")]
    movable = [el.get("name", "") for el in movable_el]
    where = str(placement_path) if placement_path is not None else f"{urdf} (--fiducials auto)"
    spec = Section(load_yaml(placement_path) if placement_path is not None else {}, where, _PLACEMENT_KEYS)
    if not movable:
        raise InputFileError(f"{urdf} has no movable (revolute, prismatic or continuous) joint to babble with")
    arm_joints = [el.get("name", "") for el in movable_el if not is_gripper_joint(el.get("name", ""), _child(el))]
    commanded = list(joints) if joints is not None else spec.get("commanded_joints", arm_joints or movable)
    what = "--joints" if joints is not None else f"{where}.commanded_joints"
    if not isinstance(commanded, list) or not commanded:
        raise ConfigError(f"{what}: expected a non-empty list of joint names")
    for j in commanded:
        if j not in movable:
            raise ConfigError(f"{what}: no movable joint {j!r} in {urdf} (it has: {', '.join(movable)})")
    camera = _parse_camera(spec.get("camera"), f"{where}.camera")
    if placement_path is not None:
        fiducials = _parse_fiducials(spec.sections("fiducials", _FIDUCIAL_KEYS), links, where=where)
    else:
        from .placement import auto_fiducials

        fiducials = auto_fiducials(urdf, tuple(commanded), camera)
    chain_links = [el.find("child").get("name", "") for el in root.findall("joint")  # type: ignore[union-attr]
                   if el.get("name") in commanded]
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
                    camera, source, "urdf", limits)


def _child(joint: ET.Element) -> str:
    child = joint.find("child")
    return "" if child is None else child.get("link", "")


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
