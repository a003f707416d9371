"""A held model in training: the joint model it learns sample by sample."""
from __future__ import annotations

from collections import deque
from pathlib import Path

import numpy as np

from pipeline.learn.schema import ModelKind
from pipeline.monitor.held import HeldModel
from pipeline.transforms import transform_from_vector

DATA = Path(__file__).resolve().parents[2] / "data" / "deformed_tool_samples.npz"


def test_a_joint_model_learned_sample_by_sample_leaves_a_wrong_early_basin() -> None:
    # the hand -> tool candidate's first 16 training samples on a rendered sturm6 log after the tool was
    # bent (seed 0, from step 108): warm-started alone from the fit of its first few rows, the revolute
    # model stayed in a wrong basin (150 mm / 60 deg window errors) and the first failure took 124
    # steps to recover
    data = np.load(DATA)
    x = data["tool_roll"][:, None]
    y = data["hand_from_tool"]  # 12-vectors: rotation row-major, then translation
    m = HeldModel(0, "hand", "tool", ("tool_roll",), "new", 108, np.array([0]), deque(maxlen=15),
                  learns=ModelKind.KINEMATIC, joint_kinds=("revolute",), noise=tuple(data["noise"]), training=True)
    errors = []
    for k in range(len(x)):
        if len(m.train_steps) >= 4:  # judged out of sample before it learns the row, as the monitor does
            errors.append(np.linalg.norm(m.predict(x[k])[:3, 3] - y[k, 9:]))
        m.add_sample(k, x[k], transform_from_vector(y[k]))
        if len(m.train_steps) >= 2:
            m.refit()
    assert m.kind is ModelKind.KINEMATIC
    assert np.median(errors[-6:]) < 0.015, errors  # the camera sees the tool to a few mm


def test_the_monitors_scalar_pose_error_is_the_batch_one() -> None:
    from scipy.spatial.transform import Rotation

    from pipeline.monitor.core import _errors
    from pipeline.transforms import pose_errors

    rng = np.random.default_rng(3)
    for angle in (0.0, 1e-7, 0.3, np.pi - 1e-6, np.pi):
        a, b = np.eye(4), np.eye(4)
        a[:3, :3] = Rotation.random(random_state=rng).as_matrix()
        b[:3, :3] = a[:3, :3] @ Rotation.from_rotvec(angle * np.array([0.6, 0.0, 0.8])).as_matrix()
        a[:3, 3], b[:3, 3] = rng.normal(size=3), rng.normal(size=3)
        et, er = pose_errors(a, b)
        assert np.allclose(_errors(a, b), (et, er), rtol=1e-12, atol=1e-12)
        assert abs(_errors(a, b)[1] - angle) < 1e-6
