"""The simulated world: a PyBullet arm carrying fiducials, a floor and a fixed pinhole camera.

PyBullet runs headless (DIRECT) and renders with TinyRenderer.  A second copy of the arm (the
*checker*, in a PyBullet world of its own that is never stepped) tests candidate configurations
for collisions and marker visibility without disturbing the simulated arm.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from pipeline.errors import InputFileError
from pipeline.transforms import CV_FROM_GL, invert, matrix_from_pose, matrix_from_rotvec, pose_from_matrix

from ._pybullet import pb
from .arms import ArmModel, CameraSpec, FiducialSpec
from .fiducials import marker_corners, part_from_markers, visual_mesh

TIME_STEP = 1.0 / 240.0
MAX_SETTLE_STEPS = 1200  # 5 s of simulated time
SETTLE_VELOCITY = 2e-3  # rad/s (or m/s): below this on every joint, the arm has settled
JAM_TOLERANCE = 0.05  # rad: a settled joint this far from its target is caught on something
#: PyBullet's position-control gain. At 0.2 the loaded elbow of sturm6 settled 0.4 deg (std) off its
#: command, about 4 mm at the tool, more than the camera's noise; at 1.0 it settles to 0.08 deg, like a
#: servo holding its encoder position (measured on 60 steps, seed 0)
POSITION_GAIN = 1.0
FACING_COS = np.cos(np.radians(75.0))  # markers seen more obliquely than this are not observable


@dataclass(frozen=True)
class CameraModel:
    """Pinhole camera: OpenCV intrinsics and the optical frame's pose in the world."""

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    near: float
    far: float
    world_from_cam: np.ndarray  # (4, 4), camera_optical frame (OpenCV: z forward, y down)
    supersample: int = 1  # rendered at this many times the resolution, then averaged down

    @classmethod
    def from_spec(cls, spec: CameraSpec) -> CameraModel:
        view = np.array(pb.computeViewMatrix(spec.eye, spec.target, spec.up)).reshape(4, 4, order="F")
        proj = np.array(pb.computeProjectionMatrixFOV(spec.fov_deg, spec.width / spec.height, spec.near, spec.far))
        proj = proj.reshape(4, 4, order="F")
        cam_from_world = CV_FROM_GL @ view
        # TinyRenderer's pixel centres: principal point (W/2, H/2 - 1) reproduces its rasterisation. Rendered
        # s times larger it is (sW/2, sH/2 - 1) there; averaging s x s blocks puts big pixel x at (x + 0.5)/s - 0.5
        s = spec.supersample
        return cls(spec.width, spec.height, proj[0, 0] * spec.width / 2, proj[1, 1] * spec.height / 2,
                   spec.width / 2 + 0.5 / s - 0.5, spec.height / 2 - 0.5 / s - 0.5, spec.near, spec.far,
                   invert(cam_from_world), s)

    def moved(self, cam_from_newcam: np.ndarray) -> CameraModel:
        return CameraModel(self.width, self.height, self.fx, self.fy, self.cx, self.cy, self.near, self.far,
                           self.world_from_cam @ cam_from_newcam, self.supersample)

    @property
    def K(self) -> np.ndarray:  # noqa: N802 - the usual name
        return np.array([[self.fx, 0, self.cx], [0, self.fy, self.cy], [0, 0, 1.0]])

    def view_matrix(self) -> list[float]:
        gl_from_world = CV_FROM_GL @ invert(self.world_from_cam)
        return gl_from_world.flatten(order="F").tolist()

    def projection_matrix(self) -> list[float]:
        fov = np.degrees(2 * np.arctan(self.height / (2 * self.fy)))
        return list(pb.computeProjectionMatrixFOV(fov, self.width / self.height, self.near, self.far))

    def project(self, points_cam: np.ndarray) -> np.ndarray:
        """Pixel coordinates ``(..., 2)`` of camera-frame points ``(..., 3)``."""
        z = points_cam[..., 2]
        return np.stack([self.fx * points_cam[..., 0] / z + self.cx, self.fy * points_cam[..., 1] / z + self.cy], -1)


def camera_bump(translation_m: tuple[float, ...], rotation_deg: tuple[float, ...]) -> np.ndarray:
    """``cam_from_newcam`` for a camera bumped by a translation and rotation vector in its own frame."""
    return matrix_from_rotvec(np.radians(rotation_deg), translation_m)


@dataclass(frozen=True)
class JointLink:
    """A URDF joint: the PyBullet indices of its parent and child links (-1: the base link)."""

    name: str
    parent: int
    child: int
    fixed: bool


def hidden_by(client: int, body: int, eye: np.ndarray, points: np.ndarray) -> bool:
    """Whether `body`'s collision shapes hide any of the world `points` ``(k, 3)`` from `eye`: a ray from
    the eye to the point hits the body before reaching it."""
    hits = pb.rayTestBatch([list(map(float, eye))] * len(points), np.asarray(points, dtype=float).tolist(),
                           physicsClientId=client)
    return any(hit[0] == body and hit[2] < 1.0 - 1e-6 for hit in hits)


class Simulation:
    """One PyBullet world with the arm, its checker twin, the fiducials and the camera."""

    def __init__(self, arm: ArmModel, workdir: Path, *, render: bool) -> None:
        self.arm = arm
        self.render_enabled = render
        self.client = pb.connect(pb.DIRECT)
        self.check_client = pb.connect(pb.DIRECT)
        c = self.client
        pb.setGravity(0, 0, -9.81, physicsClientId=c)
        pb.setTimeStep(TIME_STEP, physicsClientId=c)
        self._floor = self._make_floor(c)
        self._checker_floor = self._make_floor(self.check_client)
        try:
            self.body = pb.loadURDF(str(arm.urdf_path), useFixedBase=True, physicsClientId=c)
            self.checker = pb.loadURDF(str(arm.urdf_path), useFixedBase=True, physicsClientId=self.check_client)
        except pb.error:
            self.close()
            raise InputFileError(f"PyBullet cannot load the URDF {arm.urdf_path} (check its syntax and mesh paths)") from None
        self.joint_index: dict[str, int] = {}
        self.link_index: dict[str, int] = {}
        self.joint_tree: list[JointLink] = []  # every URDF joint, in PyBullet's (parent-first) order
        self.limits: dict[str, tuple[float, float]] = {}
        self.effort: dict[str, float] = {}
        base_name = pb.getBodyInfo(self.body, physicsClientId=c)[0].decode()
        self.link_index[base_name] = -1
        for i in range(pb.getNumJoints(self.body, physicsClientId=c)):
            info = pb.getJointInfo(self.body, i, physicsClientId=c)
            name, link = info[1].decode(), info[12].decode()
            self.joint_index[name] = i
            self.link_index[link] = i
            self.joint_tree.append(JointLink(name, int(info[16]), i, info[2] == pb.JOINT_FIXED))
            self.limits[name] = (float(info[8]), float(info[9]))
            self.effort[name] = float(info[10]) if info[10] > 0 else 100.0
        for j in arm.commanded_joints:
            lo, hi = self.limits[j]
            if not lo < hi:  # continuous joints: babble over one turn
                self.limits[j] = (-np.pi, np.pi)
        self.hidden_joints = [n for n in self.joint_index if n not in arm.commanded_joints]
        self.hidden_targets: dict[str, float] = {n: 0.0 for n in self.hidden_joints}
        # PyBullet ignores <mimic>: every time a master is set or driven, its mimic joints are set or driven with it
        self.mimic = {n: m for n, m in arm.mimic.items() if n in self.joint_index and m.master in self.joint_index}
        self.blocked: dict[str, float] = {}
        self.fiducial_offsets: dict[str, np.ndarray] = {}  # part -> link_from_part override (URDF arms)
        self._fiducial_bodies: list[int] = []
        if render:
            for fid in arm.fiducials:
                mesh, texture = visual_mesh(fid, workdir)
                shape = pb.createVisualShape(pb.GEOM_MESH, physicsClientId=c, **mesh)
                body = pb.createMultiBody(baseMass=0, baseCollisionShapeIndex=-1, baseVisualShapeIndex=shape,
                                          basePosition=[0, 0, -10], physicsClientId=c)
                tex = pb.loadTexture(str(texture), physicsClientId=c)
                pb.changeVisualShape(body, -1, textureUniqueId=tex, rgbaColor=[1, 1, 1, 1], physicsClientId=c)
                self._fiducial_bodies.append(body)
        self._markers = [(fid, part_from_markers(fid), marker_corners(fid.marker_size)) for fid in arm.fiducials]
        for name, value in self.with_mimics(dict(self.hidden_targets)).items():  # a mimic's offset, at the start
            pb.resetJointState(self.body, self.joint_index[name], value, physicsClientId=c)
        self._collision_pairs = self._find_collision_pairs()
        self.camera = CameraModel.from_spec(arm.camera)
        self.t_ns = 0
        self.unjammed = 0  # drives that ended caught on something and were placed at their targets

    def close(self) -> None:
        for client in (self.client, self.check_client):
            if pb.isConnected(client):
                pb.disconnect(client)

    # -- world set-up ---------------------------------------------------------------------------
    @staticmethod
    def _make_floor(c: int) -> int:
        half = [2.0, 2.0, 0.01]
        col = pb.createCollisionShape(pb.GEOM_BOX, halfExtents=half, physicsClientId=c)
        vis = pb.createVisualShape(pb.GEOM_BOX, halfExtents=half, rgbaColor=[0.78, 0.78, 0.76, 1], physicsClientId=c)
        return pb.createMultiBody(baseMass=0, baseCollisionShapeIndex=col, baseVisualShapeIndex=vis,
                                  basePosition=[0, 0, -0.01], physicsClientId=c)

    def _find_collision_pairs(self) -> list[tuple[int, int]]:
        """Link pairs to test for self-collision: those apart at the home configuration."""
        c = self.check_client
        links = [i for i in range(-1, pb.getNumJoints(self.checker, physicsClientId=c))
                 if pb.getCollisionShapeData(self.checker, i, physicsClientId=c)]
        # links joined to the base by fixed joints only are the mount: the arm stands on the floor
        # with them (xarm6's link_base hangs from a geometry-less `world` link and touches it)
        mount = {-1}
        for j in self.joint_tree:
            if j.fixed and j.parent in mount:
                mount.add(j.child)
        self._collision_links = [i for i in links if i not in mount]
        self._set_checker({j: 0.0 for j in self.arm.commanded_joints})
        pairs = []
        for a_i, a in enumerate(links):
            for b in links[a_i + 1:]:
                pts = pb.getClosestPoints(self.checker, self.checker, 0.01, linkIndexA=a, linkIndexB=b, physicsClientId=c)
                if not pts:
                    pairs.append((a, b))
        return pairs

    # -- configurations ---------------------------------------------------------------------------
    def actual_targets(self, command: dict[str, float]) -> dict[str, float]:
        """Where the joints will go for a command: blocked joints ignore it."""
        return {j: self.blocked.get(j, a) for j, a in command.items()}

    def with_mimics(self, values: dict[str, float]) -> dict[str, float]:
        """`values` (joint -> rad or m) with every mimic joint at ``multiplier * master + offset``; a master
        not in `values` is at its hidden target."""
        out = dict(values)
        for name, m in self.mimic.items():
            out[name] = m.follow(out.get(m.master, self.hidden_targets.get(m.master, 0.0)))
        return out

    def _set_checker(self, joints: dict[str, float]) -> None:
        c = self.check_client
        for name, value in self.with_mimics({**joints, **self.hidden_targets}).items():
            pb.resetJointState(self.checker, self.joint_index[name], value, physicsClientId=c)

    def collides(self, joints: dict[str, float]) -> bool:
        """Self-collision or contact with the floor at a configuration (tested on the checker)."""
        c = self.check_client
        self._set_checker(joints)
        for i in self._collision_links:
            if pb.getClosestPoints(self.checker, self._checker_floor, 0.0, linkIndexA=i, physicsClientId=c):
                return True
        for a, b in self._collision_pairs:
            if pb.getClosestPoints(self.checker, self.checker, 0.0, linkIndexA=a, linkIndexB=b, physicsClientId=c):
                return True
        return False

    def path_collides(self, start: dict[str, float], end: dict[str, float], samples: int = 8) -> bool:
        """Whether the straight joint-space path from `start` to `end` (what position control of
        every joint with the same gains roughly follows) passes through a collision, at `samples`
        evenly spaced intermediate configurations."""
        for s in np.linspace(0.0, 1.0, samples + 2)[1:-1]:
            if self.collides({j: start[j] + s * (end[j] - start[j]) for j in end}):
                return True
        return False

    def visible_parts(self, joints: dict[str, float], *, occlusion: bool = False) -> list[bool]:
        """Per fiducial: could at least one of its markers be seen (in the image, facing the camera)?

        Occlusion by the arm itself is tested only with `occlusion` (rays from the camera to the
        marker's centre and near its corners against the arm's collision shapes); otherwise the
        renderer decides it.
        """
        self._set_checker(joints)
        world_from_parts = self._world_from_parts(self.checker, self.check_client)
        cam_from_world = invert(self.camera.world_from_cam)
        out = []
        margin = 3.0
        for (_fid, frames, corners), world_from_part in zip(self._markers, world_from_parts):
            seen = False
            for part_from_marker in frames:
                cam_from_marker = cam_from_world @ world_from_part @ part_from_marker
                pts = corners @ cam_from_marker[:3, :3].T + cam_from_marker[:3, 3]
                if np.any(pts[:, 2] <= self.camera.near):
                    continue
                centre = cam_from_marker[:3, 3]
                facing = -cam_from_marker[:3, 2] @ centre / np.linalg.norm(centre)
                if facing < FACING_COS:
                    continue
                uv = self.camera.project(pts)
                if not np.all((uv[:, 0] > margin) & (uv[:, 0] < self.camera.width - margin)
                              & (uv[:, 1] > margin) & (uv[:, 1] < self.camera.height - margin)):
                    continue
                if occlusion and self._hidden(world_from_part @ part_from_marker, corners):
                    continue
                seen = True
                break
            out.append(seen)
        return out

    def _hidden(self, world_from_marker: np.ndarray, corners: np.ndarray) -> bool:
        """Whether the arm (on the checker) hides the marker's centre or a point near one of its corners."""
        points = np.vstack([np.zeros(3), 0.9 * corners]) @ world_from_marker[:3, :3].T + world_from_marker[:3, 3]
        return hidden_by(self.check_client, self.checker, self.camera.world_from_cam[:3, 3], points)

    # -- the simulated arm ------------------------------------------------------------------------
    def drive(self, targets: dict[str, float], *, teleport: bool = False) -> int:
        """Position-control the arm to `targets` (and hidden joints to theirs) until settled.

        With `teleport` the joints are first placed at their targets (the path is not simulated)
        and only the settling under gravity is; much faster, for large experiments.
        Returns the simulated time it took, in nanoseconds; the simulation clock advances by it.
        """
        c = self.client
        goal = self.with_mimics({**targets, **self.hidden_targets})
        followers = [n for n, m in self.mimic.items() if m.master in targets]  # mimics of driven joints
        if teleport:
            for name in [*targets, *followers]:
                pb.resetJointState(self.body, self.joint_index[name], goal[name], physicsClientId=c)
        names = list(goal)
        idx = [self.joint_index[n] for n in names]
        # hidden joints are the structure itself and a blocked joint is seized: both hold rigidly
        forces = [1e5 if n not in targets or n in self.blocked else self.effort.get(n, 100.0) for n in names]
        pb.setJointMotorControlArray(self.body, idx, pb.POSITION_CONTROL, targetPositions=[goal[n] for n in names],
                                     forces=forces, positionGains=[POSITION_GAIN] * len(idx), velocityGains=[1.0] * len(idx),
                                     physicsClientId=c)
        steps = 0
        while steps < MAX_SETTLE_STEPS:
            self._follow_masters(followers)
            pb.stepSimulation(physicsClientId=c)
            steps += 1
            if steps >= 12 and steps % 4 == 0:
                states = pb.getJointStates(self.body, idx, physicsClientId=c)
                if max(abs(s[1]) for s in states) < SETTLE_VELOCITY:
                    break
        reached = np.array([s[0] for s in pb.getJointStates(self.body, idx, physicsClientId=c)])
        if not teleport and np.max(np.abs(reached - np.array([goal[n] for n in names]))) > JAM_TOLERANCE:
            # caught on the floor or itself on the way (a path check samples the path, it cannot
            # prove it free): the operator frees the arm and places it at its target
            self.unjammed += 1
            for name in [*targets, *followers]:
                pb.resetJointState(self.body, self.joint_index[name], goal[name], physicsClientId=c)
            for _ in range(MAX_SETTLE_STEPS // 4):
                self._follow_masters(followers)
                pb.stepSimulation(physicsClientId=c)
                steps += 1
        self._follow_masters(followers, snap=True)
        dt = int(round(steps * TIME_STEP * 1e9))
        self.t_ns += dt
        return dt

    def place(self, joints: dict[str, float]) -> None:
        """Put the commanded `joints` (and their mimics) at these values at once, blocked joints at their
        blocked angle: the arm of a continuous log follows its commanded trajectory kinematically."""
        c = self.client
        for name, value in self.with_mimics(self.actual_targets(joints)).items():
            if name in joints or name in self.mimic:
                pb.resetJointState(self.body, self.joint_index[name], value, physicsClientId=c)

    def _follow_masters(self, followers: list[str], *, snap: bool = False) -> None:
        """Drive the mimic joints `followers` to follow their masters' present positions (`snap`: place them
        there), so that the gripper moves with its drive joint on the way, not only at the end."""
        if not followers:
            return
        c = self.client
        masters = [self.mimic[n].master for n in followers]
        now = dict(zip(masters, self.joint_positions(tuple(masters))))
        values = [self.mimic[n].follow(float(now[self.mimic[n].master])) for n in followers]
        idx = [self.joint_index[n] for n in followers]
        if snap:
            for i, v in zip(idx, values):
                pb.resetJointState(self.body, i, v, physicsClientId=c)
        pb.setJointMotorControlArray(self.body, idx, pb.POSITION_CONTROL, targetPositions=values,
                                     forces=[1e5] * len(idx), positionGains=[POSITION_GAIN] * len(idx),
                                     velocityGains=[1.0] * len(idx), physicsClientId=c)

    def set_hidden(self, values: dict[str, float], *, snap: bool) -> None:
        """Set hidden (deformation) joints, and the mimic joints that follow them; `snap` moves them at once,
        as a sudden deformation does."""
        self.hidden_targets.update(values)
        if snap:
            moved = {n for n, m in self.mimic.items() if m.master in values}
            for name, value in self.with_mimics(dict(self.hidden_targets)).items():
                if name in values or name in moved:
                    pb.resetJointState(self.body, self.joint_index[name], value, physicsClientId=self.client)

    def current(self) -> dict[str, float]:
        """The commanded joints' present angles (rad)."""
        joints = self.arm.commanded_joints
        return dict(zip(joints, map(float, self.joint_positions(joints))))

    def joint_positions(self, names: tuple[str, ...]) -> np.ndarray:
        states = pb.getJointStates(self.body, [self.joint_index[n] for n in names], physicsClientId=self.client)
        return np.array([s[0] for s in states])

    @staticmethod
    def _world_from_link(body: int, link: int, c: int) -> np.ndarray:
        """The URDF frame of a link (-1: the base) in the world. PyBullet gives the base's inertial
        frame; its URDF frame is that less the inertial offset (not zero on e.g. kuka_iiwa)."""
        if link == -1:
            pos, orn = pb.getBasePositionAndOrientation(body, physicsClientId=c)
            inertial_pos, inertial_orn = pb.getDynamicsInfo(body, -1, physicsClientId=c)[3:5]
            return matrix_from_pose(pos, orn) @ invert(matrix_from_pose(inertial_pos, inertial_orn))
        state = pb.getLinkState(body, link, computeForwardKinematics=True, physicsClientId=c)
        return matrix_from_pose(state[4], state[5])

    def world_from_links(self) -> dict[int, np.ndarray]:
        """The URDF frame of every link of the simulated arm in the world, by PyBullet link index
        (-1: the base link)."""
        links = [-1, *(j.child for j in self.joint_tree)]
        return {i: self._world_from_link(self.body, i, self.client) for i in links}

    def link_names(self) -> dict[int, str]:
        """PyBullet link index -> URDF link name."""
        return {i: name for name, i in self.link_index.items()}

    def _world_from_parts(self, body: int, client: int) -> list[np.ndarray]:
        out = []
        for fid in self.arm.fiducials:
            world_from_link = self._world_from_link(body, self.link_index[fid.link], client)
            out.append(world_from_link @ self.link_from_part(fid))
        return out

    def link_from_part(self, fid: FiducialSpec) -> np.ndarray:
        return self.fiducial_offsets.get(fid.part, fid.link_from_part)

    def healthy_cam_from_parts(self, joints: dict[str, float], camera: CameraModel) -> list[np.ndarray]:
        """What the parts' poses would be at `joints` with no deformation, seen by `camera`.

        Kinematic (on the checker): the reference against which a fault's effect is measured.
        """
        saved = dict(self.hidden_targets)
        self.hidden_targets = {n: 0.0 for n in saved}
        try:
            self._set_checker(joints)
        finally:
            self.hidden_targets = saved
        cam_from_world = invert(camera.world_from_cam)
        return [cam_from_world @ self._world_from_link(self.checker, self.link_index[f.link], self.check_client)
                @ f.link_from_part for f in self.arm.fiducials]

    def cam_from_parts(self) -> list[np.ndarray]:
        """Ground-truth pose of every part in the camera_optical frame."""
        cam_from_world = invert(self.camera.world_from_cam)
        return [cam_from_world @ m for m in self._world_from_parts(self.body, self.client)]

    def render(self) -> np.ndarray:
        """``(H, W, 3)`` uint8 RGB frame from the camera."""
        c = self.client
        for body, world_from_part in zip(self._fiducial_bodies, self._world_from_parts(self.body, self.client)):
            quat = pose_from_matrix(world_from_part)[1].tolist()
            pb.resetBasePositionAndOrientation(body, world_from_part[:3, 3].tolist(), quat, physicsClientId=c)
        cam = self.camera
        s = cam.supersample
        width, height = cam.width * s, cam.height * s
        img = pb.getCameraImage(width, height, cam.view_matrix(), cam.projection_matrix(),
                                renderer=pb.ER_TINY_RENDERER, shadow=0, lightDirection=[0.4, -0.6, 1.0],
                                lightAmbientCoeff=0.65, lightDiffuseCoeff=0.35, lightSpecularCoeff=0.0,
                                physicsClientId=c)
        rgb = np.asarray(img[2], dtype=np.uint8).reshape(height, width, 4)[:, :, :3]
        if s > 1:  # the mean of each s x s block, rounded
            blocks = rgb.reshape(cam.height, s, cam.width, s, 3).astype(np.uint16).sum(axis=(1, 3))
            rgb = ((blocks + (s * s) // 2) // (s * s)).astype(np.uint8)
        return np.ascontiguousarray(rgb)

