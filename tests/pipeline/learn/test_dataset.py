"""A continuous log's frames become the monitor's steps as the arm moves (`moved_steps`)."""
from __future__ import annotations

import numpy as np
import pytest

from pipeline.errors import ConfigError
from pipeline.learn.dataset import (
    MIN_MOTION,
    Dataset,
    auto_min_motion,
    motion_per_step,
    moved_steps,
    take_steps,
)


def _dataset(actions: np.ndarray, steps: np.ndarray | None = None) -> Dataset:
    n = len(actions)
    poses = np.tile(np.eye(4), (2, n, 1, 1))
    return Dataset(np.arange(n) if steps is None else steps, ("a", "b"), actions, ("camera_optical", "p"), poses,
                   np.ones((2, n), dtype=bool), np.full((2, n, 2), 0.01))


def test_a_smooth_trajectory_is_kept_once_each_time_a_joint_moved_its_fraction() -> None:
    t = np.linspace(0.0, 1.0, 1001)
    actions = np.stack([2.0 * t, np.zeros_like(t)], axis=1)  # joint a sweeps its span once, b never moves
    ds = _dataset(actions)
    assert np.allclose(motion_per_step(ds), 1e-3)
    assert auto_min_motion(ds) == MIN_MOTION
    kept = moved_steps(ds, 0.05)
    # a step every 5 % of a's span (50 frames; rounding may take the next frame), the first frame too
    assert kept[0] == 0 and 20 <= len(kept) <= 21 and np.all(np.diff(kept) >= 50) and np.all(np.diff(kept) <= 51)
    sub = take_steps(ds, kept)
    n = len(kept)
    assert sub.steps.tolist() == kept.tolist() and sub.poses.shape == (2, n, 4, 4) and sub.sigma is not None
    assert sub.sigma.shape == (2, n, 2) and sub.seen.shape == (2, n) and np.array_equal(sub.actions, actions[kept])


def test_stop_and_go_babbling_keeps_every_step() -> None:
    rng = np.random.default_rng(3)
    ds = _dataset(rng.uniform(-2.0, 2.0, size=(300, 2)))  # a random target at every step
    assert auto_min_motion(ds) == 0.0
    assert moved_steps(ds, 0.0).tolist() == list(range(300))


def test_the_order_is_the_steps_and_a_still_log_keeps_its_first_step() -> None:
    ds = _dataset(np.array([[0.0, 0.0], [1.0, 0.0], [0.5, 0.0]]), steps=np.array([5, 3, 4]))
    assert ds.steps[moved_steps(ds, 0.3)].tolist() == [3, 4, 5]  # steps 3 (a=1), 4 (0.5), 5 (0)
    still = _dataset(np.zeros((4, 2)))
    assert moved_steps(still, 0.05).tolist() == [0] and motion_per_step(still).tolist() == [0.0, 0.0, 0.0]
    with pytest.raises(ConfigError, match=r"min_motion must be a fraction .* got 1.5"):
        moved_steps(ds, 1.5)
