"""Command decoding (`pipeline.perception.commands`) and exposure-time pairing (`pipeline.perception.timing`)."""
from __future__ import annotations

from types import SimpleNamespace as NS

import numpy as np
import pytest

from pipeline.perception import commands as cmd
from pipeline.perception.timing import CommandTrack, estimate_latency


def test_a_float_array_of_the_wrong_length_is_invalid() -> None:
    np.testing.assert_array_equal(cmd.array_command(NS(data=[0.1, 0.2]), ["a", "b"]), [0.1, 0.2])
    with pytest.raises(cmd.Invalid, match=r"has 3 values for 2 joints \(a, b\); check --joint-names"):
        cmd.array_command(NS(data=[0.1, 0.2, 0.3]), ["a", "b"])
    with pytest.raises(cmd.Invalid, match="position of b is nan"):
        cmd.array_command(NS(data=[0.1, float("nan")]), ["a", "b"])


def test_trajectory_points_are_commands_at_their_time_from_start() -> None:
    def point(v: float, sec: int, nsec: int) -> NS:
        return NS(positions=[v, -v], time_from_start=NS(sec=sec, nanosec=nsec))

    msg = NS(header=NS(stamp=NS(sec=0, nanosec=0)), joint_names=["a", "b"],
             points=[point(0.0, 0, 0), point(1.0, 0, 500_000_000)])
    names, points = cmd.trajectory_commands(msg, 2_000_000_000)
    assert names == ["a", "b"] and [t for t, _ in points] == [2_000_000_000, 2_500_000_000]
    np.testing.assert_array_equal(points[1][1], [1.0, -1.0])
    stamped = NS(header=NS(stamp=NS(sec=5, nanosec=0)), joint_names=["a", "b"], points=[point(0.0, 0, 0)])
    assert cmd.trajectory_commands(stamped, 2_000_000_000)[1][0][0] == 5_000_000_000
    with pytest.raises(cmd.Invalid, match="go back in time"):
        cmd.trajectory_commands(NS(header=msg.header, joint_names=["a", "b"],
                                   points=[point(0.0, 1, 0), point(1.0, 0, 0)]), 0)
    with pytest.raises(cmd.Invalid, match="names 2 joints but gives 1"):
        cmd.trajectory_commands(NS(header=msg.header, joint_names=["a", "b"],
                                   points=[NS(positions=[1.0], time_from_start=NS(sec=0, nanosec=0))]), 0)


def test_urdf_joints_come_from_ros2_control_else_the_movable_ones() -> None:
    urdf = ('<robot name="r"><joint name="j1" type="revolute"/><joint name="f" type="fixed"/>'
            '<joint name="j2" type="prismatic"/><joint name="m" type="revolute"><mimic joint="j1"/></joint>%s</robot>')
    assert cmd.urdf_command_joints(urdf % "") == ["j1", "j2"]
    block = ('<ros2_control name="a" type="system"><joint name="j2"><command_interface name="position"/></joint>'
             '<joint name="j1"><state_interface name="position"/></joint></ros2_control>')
    assert cmd.urdf_command_joints(urdf % block) == ["j2"]
    assert cmd.urdf_command_joints("not xml <") == []


def test_a_topic_named_like_joint_states_is_warned_about_with_the_topic_to_use() -> None:
    topics = {"/joint_states": ("sensor_msgs/msg/JointState", 9), "/fwd/commands": ("std_msgs/msg/Float64MultiArray", 9),
              "/camera/image": ("sensor_msgs/msg/Image", 3)}
    assert cmd.measured_looking("/arm/joint_state") and cmd.measured_looking("/joint_states")
    assert not cmd.measured_looking("/fwd/commands")
    others = cmd.command_alternatives("/joint_states", topics)
    assert others == ["/fwd/commands"]
    text = cmd.measured_warning("/joint_states", cmd.measured_looking("/joint_states"), others)
    assert "faults of the body (a blocked joint) will be invisible" in text and "--command-topic /fwd/commands" in text


def test_streaming_commands_are_interpolated_and_held_ones_held() -> None:
    stream = CommandTrack(np.arange(0, 100_000_000, 10_000_000), np.arange(10.0)[:, None])
    assert stream.streams
    values, valid = stream.at(np.array([-1, 15_000_000, 95_000_000]))
    np.testing.assert_allclose(values[:, 0], [0.0, 1.5, 9.0])
    assert valid.tolist() == [False, True, True]
    held = CommandTrack(np.array([0, 2_000_000_000, 4_000_000_000]), np.array([[0.0], [1.0], [2.0]]))
    assert not held.streams
    np.testing.assert_allclose(held.at(np.array([1_999_000_000]))[0][:, 0], [0.0])


def _moving(latency_s: float, *, seconds: float = 20.0, still: bool = False) -> tuple[CommandTrack, np.ndarray, dict]:
    """Commands at 200 Hz of a smooth two-joint planar arm; frames at 30 Hz stamped `latency_s` after
    their exposure, seeing its base, elbow and tip (1 mm, 0.5 deg noise)."""
    from pipeline.transforms import matrix_from_rotvec, pose_from_matrix

    rng = np.random.default_rng(4)
    t = np.arange(0, seconds, 1 / 200)
    q = np.stack([0.8 * np.sin(0.9 * t) + 0.3 * np.sin(2.3 * t + 1), 0.7 * np.sin(1.3 * t + 0.5)], axis=1)
    if still:
        q = q[:1].repeat(len(t), axis=0)
    track = CommandTrack((t * 1e9).astype(np.int64), q)
    exposure = np.arange(0.3, seconds - 0.1, 1 / 30)
    qe = np.stack([np.interp(exposure, t, q[:, k]) for k in range(2)], axis=1)
    cam_from_base = matrix_from_rotvec(np.array([0.3, 0.2, 0.1]), (0.1, 0.0, 1.0))
    poses = {}
    for name, chain in (("base", []), ("elbow", [(0, 0.4)]), ("tip", [(0, 0.4), (1, 0.3)])):
        ts, qs = [], []
        for qi in qe:
            m = cam_from_base.copy()
            for joint, length in chain:
                m = m @ matrix_from_rotvec(np.array([0.0, 0.0, qi[joint]])) @ matrix_from_rotvec(np.zeros(3),
                                                                                              (length, 0.0, 0.0))
            m = m @ matrix_from_rotvec(rng.normal(0, np.radians(0.5), 3), tuple(rng.normal(0, 1e-3, 3)))
            tv, qv = pose_from_matrix(m)
            ts.append(tv)
            qs.append(qv)
        poses[name] = (np.arange(len(qe)), np.array(ts), np.array(qs))
    return track, ((exposure + latency_s) * 1e9).astype(np.int64), poses


@pytest.mark.slow  # about 2 s each, most of it making the poses
@pytest.mark.parametrize("latency_s", [0.0, 0.04, 0.1])
def test_the_latency_that_explains_the_positions_is_found(latency_s: float) -> None:
    est = estimate_latency(*_moving(latency_s))
    assert est.method == "estimated"
    assert abs(est.latency_s - latency_s) < 0.003
    if latency_s > 0:
        assert est.residual_m is not None and est.residual_at_zero_m is not None
        assert est.residual_m < est.residual_at_zero_m


@pytest.mark.slow
def test_a_still_arm_gives_no_latency_and_says_so() -> None:
    est = estimate_latency(*_moving(0.04, still=True))
    assert est.latency_s == 0.0 and est.method == "none" and "too little motion" in est.note


def test_blur_raises_the_uncertainty_of_a_moving_part_and_drops_a_smeared_one() -> None:
    from pipeline.perception.extraction import ExtractCounts, ExtractParams, _blurred

    # part "slow" moves 1 mm per 33 ms frame (30 mm/s), "fast" 0.1 m per frame (3 m/s)
    n = 5
    rows: dict[str, list] = {k: [] for k in ("step", "t_ns", "part", "tx", "ty", "tz", "sigma_t_m")}
    for part, step_m in (("slow", 0.001), ("fast", 0.1)):
        for i in range(n):
            for k, v in zip(rows, (i, i * 33_333_333, part, i * step_m, 0.0, 1.0, 0.001)):
                rows[k].append(v)
    counts = ExtractCounts(per_part={"slow": n, "fast": n})
    out = _blurred(rows, ExtractParams(exposure_ms=8.0), counts)
    assert set(out["part"]) == {"slow"} and counts.blurred_poses == n and "fast" not in counts.per_part
    blur = 0.03 * 0.008  # m: 30 mm/s across 8 ms
    np.testing.assert_allclose(out["sigma_t_m"], np.sqrt(0.001**2 + blur**2 / 12), rtol=1e-6)
