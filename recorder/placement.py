"""Automatic fiducial placement on a URDF arm (``--fiducials auto``) and its check (``recorder placement``).

The rule: walking the babbled joints from the base, a marker cube sits on the child link of every
second joint and on the last joint's, so that neighbouring parts are at most two commanded joints
apart (what a complexity-2 structure search can learn). A cube is sized to its link (its face
0.8 of the link's middle extent, within 4-10 cm), hangs off the link's collision box on the side
(+-x, +-y, +-z of the link frame) that is seen best over a set of random configurations, and turns
its marker-free bottom face to the link. Seen is the prediction of `recorder.visibility`: a marker in
the image, facing the camera, not hidden by the arm (rays against its collision shapes) and at least
``DetectionLimits.min_side_px`` on its shortest projected side. A cube 1.5 or 2 times the rule's size
(at most 10 cm) is taken instead when it is expected in `SIZE_GAIN` more of the configurations (a small
link far from the camera). The placement is then rendered (`VALIDATE_FRAMES` frames, the recorder's
camera and the pipeline's perception); a part posed in under half of them moves to its best larger
cube, else its next-best side, for up to `VALIDATE_ROUNDS` rounds, and is warned about (one line on
stderr) if it stays under half. Cost: a few seconds per arm (about 5 s of CPU for the Panda's four
cubes; half of it the rendering).
"""
from __future__ import annotations

import dataclasses
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from scipy.spatial.transform import Rotation

from pipeline.errors import ConfigError
from pipeline.io.files import work_directory
from pipeline.transforms import invert, matrix_from_pose

from ._pybullet import pb
from .arms import ArmModel, CameraSpec, FiducialKind, FiducialSpec
from .sim import CameraModel, Simulation, hidden_by
from .visibility import DETECTION_LIMITS, DetectionLimits, rendered_visibility, visible_markers

MIN_FACE, MAX_FACE = 0.04, 0.10
#: cube faces tried per link, as multiples of the size rule's (capped at MAX_FACE): a small link far from
#: the camera needs a larger cube than its width suggests
SIZE_STEPS = (1.0, 1.5, 2.0)
#: auto placement: frames rendered per validation round, rounds at most (a round costs a simulation and
#: that many TinyRenderer frames with perception: about 0.1 s a frame at 640x480)
VALIDATE_FRAMES, VALIDATE_ROUNDS = 8, 3
#: a part posed in fewer of the rendered frames than this is warned about
WARN_BELOW = 0.5
#: a larger cube than the size rule's is taken only when it is expected to be seen in this many more of the
#: configurations (a clearly better one: a larger cube changes the placement other measurements were made with)
SIZE_GAIN = 0.25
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


def _stderr_warning(message: str) -> None:
    print(f"recorder: warning: {message}", file=sys.stderr)


def collision_free_configurations(sim: Simulation, n: int, rng: np.random.Generator) -> list[dict[str, float]]:
    """Up to `n` random configurations of the commanded joints within their limits that neither collide
    with the arm itself nor with the floor (at most ``50 n`` tries)."""
    out: list[dict[str, float]] = []
    for _ in range(50 * n):
        if len(out) >= n:
            break
        q = {j: float(rng.uniform(*sim.limits[j])) for j in sim.arm.commanded_joints}
        if not sim.collides(q):
            out.append(q)
    return out


def _cube(part: str, link: str, face: float, link_from_part: np.ndarray, ids: tuple[int, ...]) -> FiducialSpec:
    return FiducialSpec(part, link, FiducialKind.CUBE, face * 6 / 8, link_from_part, ids)


def auto_fiducials(urdf: Path, commanded: tuple[str, ...], camera: CameraSpec, *, configurations: int = 64,
                   seed: int = 0, render: int = VALIDATE_FRAMES, limits: DetectionLimits = DETECTION_LIMITS,
                   warn: Callable[[str], None] | None = _stderr_warning) -> tuple[FiducialSpec, ...]:
    """Marker cubes on the links by the module's rule, validated on `render` rendered frames (0: not
    validated); `warn` gets one line per part that perception still poses in under half of them."""
    robot = _open(urdf)
    try:
        from .arms import urdf_joint_roles

        links = chosen_links(commanded, robot.joint_child, urdf_joint_roles(urdf).gripper)
        if len(links) > MAX_CUBES:
            raise ConfigError(f"{urdf}: --fiducials auto would place {len(links)} cubes; at most {MAX_CUBES} fit the "
                              "marker dictionary; name fewer --joints or write a placement")
        cam = CameraModel.from_spec(camera)
        cam_from_world = invert(cam.world_from_cam)
        eye = cam.world_from_cam[:3, 3]
        home = {j: 0.0 for j in commanded}
        robot.set(home)
        boxes = {link: _link_box(robot, link) for link in links}
        configs = random_configurations(robot.limits, commanded, configurations, seed)
        # six sides per link, scored at the size rule's cube: a larger cube on the same side is seen in the
        # same frames with its projected sides scaled by its size (its small offset outwards aside)
        sides: dict[str, list[tuple[np.ndarray, float]]] = {}  # link -> per side: (direction, base face)
        for link, (_, extent) in boxes.items():
            base = float(np.clip(0.8 * np.median(extent), MIN_FACE, MAX_FACE))
            sides[link] = [(sign * np.eye(3)[axis], base) for axis in range(3) for sign in (1.0, -1.0)]

        def link_from_cube(link: str, direction: np.ndarray, face: float) -> np.ndarray:
            centre, extent = boxes[link]
            return _frame_with_z(direction, centre + direction * (extent[np.argmax(np.abs(direction))] / 2 + face / 2
                                                                  + 0.005))

        def hidden(points_cam: np.ndarray) -> bool:
            return hidden_by(robot.client, robot.body, eye, points_cam @ cam.world_from_cam[:3, :3].T
                             + cam.world_from_cam[:3, 3])

        trial = {link: [_cube("candidate", link, base, link_from_cube(link, direction, base), ())
                        for direction, base in link_sides] for link, link_sides in sides.items()}
        largest = {link: np.zeros((len(s), len(configs))) for link, s in sides.items()}  # px, 0: not seen
        for n, q in enumerate(configs):
            robot.set(q)
            for link, cubes in trial.items():
                cam_from_link = cam_from_world @ robot.world_from_link(link)
                for k, fid in enumerate(cubes):
                    seen = visible_markers(cam, (fid,), (cam_from_link @ fid.link_from_part,), hidden, limits)[0]
                    largest[link][k, n] = max((side for side, _ in seen), default=0.0)
        candidates: dict[str, list[tuple[float, np.ndarray]]] = {link: [] for link in links}
        score: dict[str, list[float]] = {link: [] for link in links}
        for link, link_sides in sides.items():
            for k, (direction, base) in enumerate(link_sides):
                for face in sorted({min(base * s, MAX_FACE) for s in SIZE_STEPS}):
                    candidates[link].append((face, link_from_cube(link, direction, face)))
                    score[link].append(sum(limits.marker_chance(v * face / base) for v in largest[link][k]))
    finally:
        pb.disconnect(robot.client)
    # the smallest cube seen within 5 % of the best one's frames; a part posed too rarely on rendered
    # frames moves to its best-scored larger cube (or, when none is larger, the next-best side)
    order = {}
    for link in links:
        faces, scores = np.array([f for f, _ in candidates[link]]), np.array(score[link])
        near_best = scores >= scores.max() - SIZE_GAIN * len(configs)
        first = min(np.flatnonzero(near_best), key=lambda k: (faces[k], -scores[k]))
        order[link] = [int(first)] + [int(k) for k in np.argsort(-scores, kind="stable") if k != first]
    choice = {link: order[link][0] for link in links}

    def placed() -> tuple[FiducialSpec, ...]:
        return tuple(_cube(f"part{n}_{link}", link, *candidates[link][choice[link]], tuple(range(5 * n, 5 * n + 5)))
                     for n, link in enumerate(links))

    if render <= 0:
        return placed()
    best: dict[str, tuple[float, int]] = {}
    tried = {link: {choice[link]} for link in links}
    for _ in range(VALIDATE_ROUNDS):
        rates = _rendered_rates(urdf, commanded, camera, placed(), render, seed)
        for link, r in zip(links, rates):
            if link not in best or r > best[link][0]:
                best[link] = (float(r), choice[link])
        low = [link for link in links if best[link][0] < WARN_BELOW]
        moved = False
        for link in low:
            face = candidates[link][best[link][1]][0]
            rest = [k for k in order[link] if k not in tried[link]]
            larger = [k for k in rest if candidates[link][k][0] > face]
            if larger or rest:
                choice[link] = (larger or rest)[0]
                tried[link].add(choice[link])
                moved = True
        if not moved:
            break
    choice = {link: best[link][1] for link in links}
    out = placed()
    if warn is not None:
        for fid in out:
            rate = best[fid.link][0]
            if rate < WARN_BELOW:
                warn(f"--fiducials auto: part {fid.part} is posed in only {rate:.0%} of {render} rendered test frames "
                     f"even with its best cube ({fid.face_size * 1e3:.0f} mm); bring the camera closer (a placement "
                     "file's camera) or place it by hand")
    return out


def _rendered_rates(urdf: Path, commanded: tuple[str, ...], camera: CameraSpec, fiducials: tuple[FiducialSpec, ...],
                    frames: int, seed: int) -> np.ndarray:
    """Per fiducial: the fraction of `frames` rendered collision-free configurations in which perception poses it."""
    arm = ArmModel(name=urdf.stem, urdf_path=urdf.resolve(), urdf_text=urdf.read_text(), commanded_joints=commanded,
                   bend_joints={}, stretch_joints={}, deformable_links=(), fiducials=fiducials, camera=camera,
                   source_text="", source_kind="urdf")
    with work_directory("recorder-placement-") as tmp:
        sim = Simulation(arm, tmp, render=True)
        try:
            configs = collision_free_configurations(sim, frames, np.random.default_rng([seed, 1]))
            seen = rendered_visibility(sim, configs)
        finally:
            sim.close()
    return seen.mean(axis=0) if len(seen) else np.zeros(len(fiducials))


def check_placement(arm: ArmModel, workdir: Path, *, configurations: int = 200, seed: int = 0, render: int = 40,
                    limits: DetectionLimits = DETECTION_LIMITS, per_frame: bool = False) -> dict[str, Any]:
    """The placement's facts: per part its link, frame (link_from_part), the commanded joints from
    its parent part (the nearest part up the chain, else the camera) and its visibility over random
    collision-free configurations; warnings where a rule is broken.

    Visibility comes three ways: ``visible``, the prediction (`predicted_visibility` with `limits`:
    marker size in pixels, viewing angle, occlusion by the arm and the other fiducials); ``in_view``,
    the bare ray test (in the image, facing the camera within 75 degrees, not hidden by the arm); and
    ``rendered``, the fraction of the first `render` configurations whose rendered frame the
    pipeline's perception poses the part in (None with `render` 0). Rendering costs about 0.1 s a
    configuration at 640x480. With `per_frame`, ``frames`` lists per rendered configuration and part the
    shortest projected side (px) and viewing angle (degrees) of each of its markers that `visible_markers`
    lists with any viewing angle up to 89 degrees, and whether it was posed (what calibrating `limits`
    needs)."""
    sim = Simulation(arm, workdir, render=render > 0)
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

        world_from_cam = sim.camera.world_from_cam

        def hidden(points_cam: np.ndarray) -> bool:  # on the checker, where healthy_cam_from_parts put the arm
            return hidden_by(sim.check_client, sim.checker, world_from_cam[:3, 3],
                             points_cam @ world_from_cam[:3, :3].T + world_from_cam[:3, 3])

        configs = collision_free_configurations(sim, configurations, np.random.default_rng(seed))
        tested = len(configs)
        wide = dataclasses.replace(limits, max_angle_deg=max(limits.max_angle_deg, 89.0))  # the angle is tested below
        in_view = np.zeros(len(arm.fiducials))
        predicted = np.zeros(len(arm.fiducials))
        sides = []
        for q in configs:
            in_view += np.array(sim.visible_parts(q, occlusion=True), dtype=float)
            cam_from_parts = sim.healthy_cam_from_parts(q, sim.camera)
            sides.append(visible_markers(sim.camera, arm.fiducials, cam_from_parts, hidden, wide))
            predicted += np.array([limits.part_chance(views) for views in sides[-1]])
        started = time.perf_counter()
        frames = configs[:render]
        posed_in = rendered_visibility(sim, frames)
        rendered = posed_in.mean(axis=0) if frames else None
        render_seconds = time.perf_counter() - started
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
            visible = float(predicted[k] / max(tested, 1))
            posed = None if rendered is None else float(rendered[k])
            parts.append({"part": f.part, "link": f.link, "marker_size": f.marker_size, "xyz": t.tolist(),
                          "rpy_deg": rpy.tolist(), "parent": parent, "joints_from_parent": between[::-1],
                          "visible": visible, "in_view": float(in_view[k] / max(tested, 1)), "rendered": posed})
            if len(between) > 2:
                warnings.append(f"part {f.part} is {len(between)} commanded joints from {parent}: a complexity-2 "
                                "structure search cannot learn that edge")
            if posed is not None and posed < WARN_BELOW:
                warnings.append(f"part {f.part} is posed in only {posed:.0%} of {len(frames)} rendered frames "
                                f"(predicted {visible:.0%}); give it a larger cube, another side, or bring the camera "
                                "closer")
            elif posed is None and visible < WARN_BELOW:
                warnings.append(f"part {f.part} is predicted visible in only {visible:.0%} of the configurations")
        if tested < configurations:
            warnings.append(f"only {tested} collision-free configurations found in {50 * configurations} tries")
        out = {"arm": arm.name, "commanded_joints": list(arm.commanded_joints), "configurations": tested,
               "rendered_frames": len(frames), "render_seconds": round(render_seconds, 2),
               "limits": dataclasses.asdict(limits), "parts": parts, "warnings": warnings}
        if per_frame:
            out["frames"] = [{f.part: {"markers": [[round(side, 2), round(angle, 1)] for side, angle in s],
                                       "posed": bool(seen)}
                              for f, s, seen in zip(arm.fiducials, sides[n], posed_in[n])} for n in range(len(frames))]
        return out
    finally:
        sim.close()
