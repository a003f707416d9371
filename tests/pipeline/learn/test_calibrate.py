"""Calibration from a nominal URDF: a perturbed arm recovered from noisy poses of its tool."""
from __future__ import annotations

import math

import numpy as np
import pytest

from pipeline.errors import BodySchemaError
from pipeline.io.urdf import parse_urdf
from pipeline.learn import calibrate as K
from pipeline.learn.dataset import CAMERA, Dataset
from pipeline.learn.schema import BodySchema
from pipeline.transforms import invert, matrix_from_rotvec, pose_errors

ARM = """<robot name="arm3">
  <link name="base"/><link name="l1"/><link name="l2"/><link name="l3"/><link name="tool"/>
  <joint name="j1" type="revolute"><parent link="base"/><child link="l1"/>
    <origin xyz="0 0 0.1" rpy="0 0 0"/><axis xyz="0 0 1"/><limit lower="-2" upper="2"/></joint>
  <joint name="j2" type="revolute"><parent link="l1"/><child link="l2"/>
    <origin xyz="0 0 0.3" rpy="0 0 0"/><axis xyz="0 1 0"/><limit lower="-1.5" upper="1.5"/></joint>
  <joint name="j3" type="prismatic"><parent link="l2"/><child link="l3"/>
    <origin xyz="0.25 0 0" rpy="0 0.3 0"/><axis xyz="1 0 0"/><limit lower="0" upper="0.2"/></joint>
  <joint name="flange" type="fixed"><parent link="l3"/><child link="tool"/>
    <origin xyz="0.05 0 0" rpy="0 0 0"/></joint>
</robot>"""

CAM_FROM_ROOT = invert(matrix_from_rotvec([1.2, -1.2, 1.2], [1.2, 0.2, 0.5]))
LINK_FROM_PART = matrix_from_rotvec([0.1, 0.2, 0.3], [0.02, 0.01, 0.03])


def perturbed(tree, rng: np.random.Generator):  # type: ignore[no-untyped-def]
    origins = {}
    for name in ("j1", "j2", "j3"):
        j = tree.joint(name)
        origins[name] = j.origin @ matrix_from_rotvec(rng.normal(0, math.radians(1.0), 3), rng.normal(0, 3e-3, 3))
    return tree.with_origins(origins)


def observations(tree, q: np.ndarray, sigma_t: float, sigma_r: float, rng: np.random.Generator) -> Dataset:  # type: ignore[no-untyped-def]
    names = ("j1", "j2", "j3")
    f = tree.link_from_link(tree.root, "tool", {n: q[:, k] for k, n in enumerate(names)}, len(q))
    poses = CAM_FROM_ROOT @ f @ LINK_FROM_PART
    noisy = poses.copy()
    for k in range(len(q)):
        noisy[k] = noisy[k] @ matrix_from_rotvec(rng.normal(0, sigma_r, 3))
        noisy[k, :3, 3] += rng.normal(0, sigma_t, 3)
    n = len(q)
    all_poses = np.stack([np.broadcast_to(np.eye(4), (n, 4, 4)), noisy])
    return Dataset(np.arange(n), names, q, (CAMERA, "marker"), all_poses, np.ones((2, n), dtype=bool))


def configurations(n: int, rng: np.random.Generator) -> np.ndarray:
    return np.column_stack([rng.uniform(-2, 2, n), rng.uniform(-1.5, 1.5, n), rng.uniform(0, 0.2, n)])


def test_hand_eye_recovers_camera_and_part_exactly() -> None:
    tree = parse_urdf(ARM)
    rng = np.random.default_rng(1)
    q = configurations(20, rng)
    ds = observations(tree, q, 0.0, 0.0, rng)
    chains = tree.link_from_link(tree.root, "tool", {n: q[:, k] for k, n in enumerate(ds.joints)}, len(q))
    cam, (x,) = K.hand_eye([ds.poses[1]], [chains])
    np.testing.assert_allclose(cam, CAM_FROM_ROOT, atol=1e-9)
    np.testing.assert_allclose(x, LINK_FROM_PART, atol=1e-9)


def test_calibration_recovers_a_perturbed_arm() -> None:
    nominal = parse_urdf(ARM)
    rng = np.random.default_rng(2)
    truth = perturbed(nominal, rng)
    sigma_t, sigma_r = 5e-4, math.radians(0.05)
    ds = observations(truth, configurations(80, rng), sigma_t, sigma_r, rng)
    cal = K.calibrate(nominal, ds, {"marker": "tool"})
    assert cal.joints == ("j1", "j2", "j3") and cal.held == ()
    assert cal.noise_estimated and abs(cal.sigma_t / sigma_t - 1) < 0.25 and abs(cal.sigma_r / sigma_r - 1) < 0.25
    # the calibrated model against the noise-free truth at fresh configurations
    fresh = configurations(50, rng)
    exact = observations(truth, fresh, 0.0, 0.0, rng).poses[1]
    dt, dr = pose_errors(cal.predict(ds.joints, fresh, "marker"), exact)
    assert np.median(dt) < 0.5 * sigma_t and np.median(dr) < 0.5 * sigma_r
    # held out: the nominal joints cannot explain the data, the calibrated ones reach the noise
    h = K.heldout_errors(nominal, ds, {"marker": "tool"}, folds=4, noise=(cal.sigma_t, cal.sigma_r))
    floor = 1.5382 * sigma_t
    assert h.calibrated.translation_median < 1.3 * floor
    assert h.nominal.translation_median > 2 * h.calibrated.translation_median
    # the schema predicts what the calibration does
    schema = BodySchema.from_document(K.schema_document(cal, ds.joints))
    np.testing.assert_allclose(schema.predict(fresh, ["marker"])["marker"], cal.predict(ds.joints, fresh, "marker"),
                               atol=1e-9)


def test_huber_and_linear_losses_also_fit() -> None:
    nominal = parse_urdf(ARM)
    rng = np.random.default_rng(3)
    ds = observations(perturbed(nominal, rng), configurations(40, rng), 5e-4, math.radians(0.05), rng)
    for loss in (K.CalibrationLoss.HUBER, K.CalibrationLoss.LINEAR):
        cal = K.calibrate(nominal, ds, {"marker": "tool"}, params=K.CalibrationParams(loss=loss))
        assert cal.fit_errors.translation_median < 1.5382 * 5e-4 * 1.2


def test_uncommanded_joints_are_held_at_zero_and_unknown_links_refused() -> None:
    nominal = parse_urdf(ARM)
    rng = np.random.default_rng(4)
    q = configurations(30, rng)
    q[:, 2] = 0.0
    ds = observations(nominal, q, 1e-4, 1e-3, rng)
    ds2 = Dataset(ds.steps, ("j1", "j2"), q[:, :2], ds.parts, ds.poses, ds.seen)
    cal = K.calibrate(nominal, ds2, {"marker": "tool"})
    assert cal.joints == ("j1", "j2") and cal.held == ("j3",)
    with pytest.raises(BodySchemaError, match="has no link 'nowhere'"):
        K.calibrate(nominal, ds, {"marker": "nowhere"})
    with pytest.raises(BodySchemaError, match="no observations of part 'ghost'"):
        K.calibrate(nominal, ds, {"ghost": "tool"})
