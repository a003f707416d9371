"""Automatic fiducial placement on a URDF arm (``--fiducials auto``) and its check (``recorder placement``).

The rule: walking the babbled joints from the base, a marker cube sits on the child link of every
second joint and on the last joint's, so that neighbouring parts are at most two commanded joints
apart (what a complexity-2 structure search can learn). A cube is sized to its link (its face
0.8 of the link's middle extent, within 4-10 cm), hangs off the link's collision box on the side
(+-x, +-y, +-z of the link frame) that is seen best over a set of random configurations (in the
image, facing the camera and not hidden by the arm: rays against its collision shapes), and turns
its marker-free bottom face to the link.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from scipy.spatial.transform import Rotation

from pipeline.errors import ConfigError
from pipeline.transforms import invert, matrix_from_pose

from ._pybullet import pb
from .arms import ArmModel, CameraSpec, FiducialKind, FiducialSpec
from .sim import FACING_COS, CameraModel, hidden_by

MIN_FACE, MAX_FACE = 0.04, 0.10
#: markers per cube and the ids available (DICT_4X4_50)
MAX_CUBES = 10


@dataclass(frozen=True)
class _Robot:
    client: int
    body: int
    joint_index: dict[str, int]
    joint_child: dict[str, str]
    link_index: dict[str, int]
    limits: dict[str, tuple[float, float]]

    def set(self, q: dict[str, float]) -> None:
        for name, v in q.items():
            pb.resetJointState(self.body, self.joint_index[name], v, physicsClientId=self.client)

    def world_from_link(self, link: str) -> np.ndarray:
        i = self.link_index[link]
        if i == -1:
            pos, orn = pb.getBasePositionAndOrientation(self.body, physicsClientId=self.client)
            ipos, iorn = pb.getDynamicsInfo(self.body, -1, physicsClientId=self.client)[3:5]
            return matrix_from_pose(pos, orn) @ invert(matrix_from_pose(ipos, iorn))
        s = pb.getLinkState(self.body, i, computeForwardKinematics=True, physicsClientId=self.client)
        return matrix_from_pose(s[4], s[5])


def _open(urdf: Path) -> _Robot:
    client = pb.connect(pb.DIRECT)
    try:
        body = pb.loadURDF(str(urdf), useFixedBase=True, physicsClientId=client)
    except pb.error:
        pb.disconnect(client)
        raise ConfigError(f"PyBullet cannot load the URDF {urdf} (check its syntax and mesh paths)") from None
    joints, children, links, limits = {}, {}, {pb.getBodyInfo(body, physicsClientId=client)[0].decode(): -1}, {}
    for i in range(pb.getNumJoints(body, physicsClientId=client)):
        info = pb.getJointInfo(body, i, physicsClientId=client)
        name, link = info[1].decode(), info[12].decode()
        joints[name], children[name], links[link] = i, link, i
        lo, hi = float(info[8]), float(info[9])
        limits[name] = (lo, hi) if lo < hi else (-np.pi, np.pi)
    return _Robot(client, body, joints, children, links, limits)


def chosen_links(commanded: tuple[str, ...], joint_child: dict[str, str], gripper: tuple[str, ...] = ()) -> list[str]:
    """The links that carry a cube: the child of every second commanded arm joint and of the last. The
    `gripper` joints (`recorder.arms.joint_roles`: drive, mimic and finger joints) are left out even when
    babbled: no cube on a finger or knuckle."""
    arm = [j for j in commanded if j not in gripper]
    if not arm:
        raise ConfigError(f"--fiducials auto puts cubes on arm links only, and the babbled joints "
                          f"({', '.join(commanded)}) move only the gripper; babble an arm joint too or write a placement")
    picks = [k for k in range(len(arm)) if k % 2 == 1 or k == len(arm) - 1]
    return list(dict.fromkeys(joint_child[arm[k]] for k in picks))


def _link_box(robot: _Robot, link: str) -> tuple[np.ndarray, np.ndarray]:
    """The link's collision box in its own frame at the home configuration: centre, extents."""
    i = robot.link_index[link]
    if not pb.getCollisionShapeData(robot.body, i, physicsClientId=robot.client):
        return np.zeros(3), np.full(3, 0.02)
    lo, hi = (np.array(v) for v in pb.getAABB(robot.body, i, physicsClientId=robot.client))
    corners = np.array([[x, y, z, 1.0] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
    local = (invert(robot.world_from_link(link)) @ corners.T).T[:, :3]
    lo, hi = local.min(0), local.max(0)
    return (lo + hi) / 2, hi - lo


def _frame_with_z(direction: np.ndarray, centre: np.ndarray) -> np.ndarray:
    z = direction / np.linalg.norm(direction)
    x = np.cross([0.0, 0.0, 1.0], z) if abs(z[2]) < 0.9 else np.cross([0.0, 1.0, 0.0], z)
    x /= np.linalg.norm(x)
    out = np.eye(4)
    out[:3, 0], out[:3, 1], out[:3, 2], out[:3, 3] = x, np.cross(z, x), z, centre
    return out


def random_configurations(limits: dict[str, tuple[float, float]], commanded: tuple[str, ...], n: int, seed: int
                          ) -> list[dict[str, float]]:
    rng = np.random.default_rng(seed)
    return [{j: float(rng.uniform(*limits[j])) for j in commanded} for _ in range(n)]


def _visible(cam: CameraModel, world_from_part: np.ndarray, outward_world: np.ndarray) -> bool:
    """Whether the part's outward face is in the image and turned to the camera (occlusion aside)."""
    cam_from_part = invert(cam.world_from_cam) @ world_from_part
    centre = cam_from_part[:3, 3]
    if centre[2] <= cam.near:
        return False
    uv = cam.project(centre)
    if not (0 <= uv[0] < cam.width and 0 <= uv[1] < cam.height):
        return False
    normal = invert(cam.world_from_cam)[:3, :3] @ outward_world
    return bool(-normal @ centre / np.linalg.norm(centre) > FACING_COS)


def _occluded(robot: _Robot, cam: CameraModel, world_from_part: np.ndarray, face: float) -> bool:
    """Whether the arm hides any of five points of the part's outward face (its centre and four points
    near its corners) from the camera: a ray from the camera to the point hits a link first. The
    collision shapes stand in for the visual ones (a cube hung off a small link can sit inside its
    neighbour's housing)."""
    h = 0.4 * face
    local = np.array([[0.0, 0.0, face / 2], [h, h, face / 2], [h, -h, face / 2], [-h, h, face / 2], [-h, -h, face / 2]])
    points = local @ world_from_part[:3, :3].T + world_from_part[:3, 3]
    return hidden_by(robot.client, robot.body, cam.world_from_cam[:3, 3], points)


def auto_fiducials(urdf: Path, commanded: tuple[str, ...], camera: CameraSpec, *, configurations: int = 64,
                   seed: int = 0) -> tuple[FiducialSpec, ...]:
    """Marker cubes on the links by the module's rule."""
    robot = _open(urdf)
    try:
        from .arms import urdf_joint_roles

        links = chosen_links(commanded, robot.joint_child, urdf_joint_roles(urdf).gripper)
        if len(links) > MAX_CUBES:
            raise ConfigError(f"{urdf}: --fiducials auto would place {len(links)} cubes; at most {MAX_CUBES} fit the "
                              "marker dictionary; name fewer --joints or write a placement")
        cam = CameraModel.from_spec(camera)
        home = {j: 0.0 for j in commanded}
        robot.set(home)
        boxes = {link: _link_box(robot, link) for link in links}
        configs = random_configurations(robot.limits, commanded, configurations, seed)
        candidates: dict[str, list[tuple[float, np.ndarray]]] = {link: [] for link in links}
        for link, (centre, extent) in boxes.items():
            face = float(np.clip(0.8 * np.median(extent), MIN_FACE, MAX_FACE))
            for axis in range(3):
                for sign in (1.0, -1.0):
                    d = np.zeros(3)
                    d[axis] = sign
                    offset = centre + d * (extent[axis] / 2 + face / 2 + 0.005)
                    candidates[link].append((face, _frame_with_z(d, offset)))
        score = {link: np.zeros(len(c)) for link, c in candidates.items()}
        for q in configs:
            robot.set(q)
            for link, cands in candidates.items():
                w = robot.world_from_link(link)
                for k, (face, link_from_part) in enumerate(cands):
                    world_from_part = w @ link_from_part
                    score[link][k] += (_visible(cam, world_from_part, world_from_part[:3, 2])
                                       and not _occluded(robot, cam, world_from_part, face))
        out = []
        for n, link in enumerate(links):
            face, link_from_part = candidates[link][int(np.argmax(score[link]))]
            out.append(FiducialSpec(f"part{n}_{link}", link, FiducialKind.CUBE, face * 6 / 8, link_from_part,
                                    tuple(range(5 * n, 5 * n + 5))))
        return tuple(out)
    finally:
        pb.disconnect(robot.client)


def check_placement(arm: ArmModel, workdir: Path, *, configurations: int = 200, seed: int = 0) -> dict[str, Any]:
    """The placement's facts: per part its link, frame (link_from_part), the commanded joints from
    its parent part (the nearest part up the chain, else the camera) and its visibility over random
    collision-free configurations; warnings where a rule is broken."""
    from .sim import Simulation

    sim = Simulation(arm, workdir, render=False)
    try:
        by_child = {}
        for j in sim.joint_tree:
            by_child[j.child] = j
        names = sim.link_names()

        def ancestors(link: str) -> list[tuple[str, str]]:  # (joint, parent link) up to the base
            out, i = [], sim.link_index[link]
            while i in by_child:
                j = by_child[i]
                out.append((j.name, names[j.parent]))
                i = j.parent
            return out

        rng = np.random.default_rng(seed)
        seen = np.zeros(len(arm.fiducials))
        tested = 0
        for _ in range(50 * configurations):
            if tested >= configurations:
                break
            q = {j: float(rng.uniform(*sim.limits[j])) for j in arm.commanded_joints}
            if sim.collides(q):
                continue
            tested += 1
            seen += np.array(sim.visible_parts(q, occlusion=True), dtype=float)
        parts, warnings = [], []
        links = {f.link: f.part for f in arm.fiducials}
        for k, f in enumerate(arm.fiducials):
            between, parent = [], "camera"
            for joint, up in ancestors(f.link):
                if joint in arm.commanded_joints:
                    between.append(joint)
                if up in links and links[up] != f.part:
                    parent = links[up]
                    break
            t, rpy = f.link_from_part[:3, 3], np.degrees(Rotation.from_matrix(f.link_from_part[:3, :3]).as_euler("xyz"))
            visible = float(seen[k] / max(tested, 1))
            parts.append({"part": f.part, "link": f.link, "marker_size": f.marker_size, "xyz": t.tolist(),
                          "rpy_deg": rpy.tolist(), "parent": parent, "joints_from_parent": between[::-1],
                          "visible": visible})
            if len(between) > 2:
                warnings.append(f"part {f.part} is {len(between)} commanded joints from {parent}: a complexity-2 "
                                "structure search cannot learn that edge")
            if visible < 0.5:
                warnings.append(f"part {f.part} is visible in only {visible:.0%} of the configurations")
        if tested < configurations:
            warnings.append(f"only {tested} collision-free configurations found in {50 * configurations} tries")
        return {"arm": arm.name, "commanded_joints": list(arm.commanded_joints), "configurations": tested,
                "parts": parts, "warnings": warnings}
    finally:
        sim.close()
