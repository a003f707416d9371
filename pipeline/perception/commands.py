"""Joint commands as robots publish them: decoded into timed joint-value vectors.

Three message types carry a robot's commands: ``sensor_msgs/JointState`` (names and positions),
ros2_control's forward controllers' ``std_msgs/Float64MultiArray`` on ``/<controller>/commands`` (values
only: the joint names come from the controller's parameters, given here as ``--joint-names``, or from
the URDF's ``<ros2_control>`` block or movable joints in ``/robot_description``) and
JointTrajectoryController's ``trajectory_msgs/JointTrajectory`` (every point is a command at the
message's time plus its ``time_from_start``). `/joint_states` is what the joints did, not what they
were told: learning from it hides the body's faults, so a command topic that looks measured is
warned about (`measured_looking`).
"""
from __future__ import annotations

import xml.etree.ElementTree as ET
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from pipeline.params import parse_joint_names as parse_joint_names

#: the last names of the command message types understood
JOINT_STATE = "JointState"
FLOAT_ARRAY = "Float64MultiArray"
TRAJECTORY = "JointTrajectory"
COMMAND_KINDS = (JOINT_STATE, FLOAT_ARRAY, TRAJECTORY)
#: topic names (their last part) of measured joint states
MEASURED_NAMES = ("joint_states", "joint_state")


class Invalid(Exception):
    """A message that decoded but whose content cannot be used (the message says why)."""


def kind_of(typename: str) -> str:
    """The command kind (`COMMAND_KINDS`) of a message type name, '' if it is none of them."""
    last = typename.split("/")[-1]
    return last if last in COMMAND_KINDS else ""


@dataclass(frozen=True)
class TimedCommand:
    """Joint values requested from ``t_ns`` on (rad or m), in the order of `names`."""

    t_ns: int
    names: tuple[str, ...]
    positions: np.ndarray  # (n_joints,)


def _finite(names: Sequence[str], positions: np.ndarray, what: str) -> np.ndarray:
    if positions.ndim != 1 or len(positions) != len(names):
        raise Invalid(f"the {what} names {len(names)} joints but gives {positions.size} positions")
    if not np.all(np.isfinite(positions)):
        k = int(np.flatnonzero(~np.isfinite(positions))[0])
        raise Invalid(f"the {what}'s position of {str(names[k])[:40]} is {positions[k]}")
    return positions


def joint_state_command(msg: Any) -> tuple[list[str], np.ndarray]:
    """Joint names and requested positions of a ``JointState`` command; `Invalid` if unusable."""
    try:
        names = [str(n) for n in msg.name]
        positions = np.array(list(msg.position), dtype=np.float64)
    except (AttributeError, TypeError, ValueError):
        raise Invalid("the command is not a JointState with names and positions") from None
    return names, _finite(names, positions, "command")


def array_command(msg: Any, names: Sequence[str]) -> np.ndarray:
    """The values of a ``Float64MultiArray`` command, one per joint of `names`; `Invalid` if there
    are not as many or they are not finite."""
    try:
        values = np.array(list(msg.data), dtype=np.float64)
    except (AttributeError, TypeError, ValueError):
        raise Invalid("the command is not a Float64MultiArray with data") from None
    if values.ndim != 1 or values.size != len(names):
        raise Invalid(f"the Float64MultiArray command has {values.size} values for {len(names)} joints "
                      f"({', '.join(list(names)[:8])}); check --joint-names")
    return _finite(names, values, "command")


def _duration_ns(d: Any) -> int:
    sec, nsec = int(getattr(d, "sec", 0)), int(getattr(d, "nanosec", getattr(d, "nsec", 0)))
    return sec * 10**9 + nsec


def trajectory_commands(msg: Any, t_ns: int) -> tuple[list[str], list[tuple[int, np.ndarray]]]:
    """Joint names and the timed points of a ``JointTrajectory`` received at `t_ns`: a point is the
    command from ``t_ns + time_from_start`` on (the header's stamp when it is set, as the controller
    reads it); `Invalid` for points without positions for every joint, or going back in time."""
    try:
        names = [str(n) for n in msg.joint_names]
        points = list(msg.points)
        stamp = getattr(msg.header, "stamp", None)
    except (AttributeError, TypeError):
        raise Invalid("the command is not a JointTrajectory with joint names and points") from None
    start = t_ns
    if stamp is not None:
        s = _duration_ns(stamp)
        start = s if s > 0 else t_ns
    out: list[tuple[int, np.ndarray]] = []
    for p in points:
        try:
            positions = np.array(list(p.positions), dtype=np.float64)
            at = start + _duration_ns(p.time_from_start)
        except (AttributeError, TypeError, ValueError):
            raise Invalid("a JointTrajectory point has no positions or time_from_start") from None
        _finite(names, positions, "trajectory point")
        if out and at < out[-1][0]:
            raise Invalid("the JointTrajectory's points go back in time")
        out.append((at, positions))
    if not out:
        raise Invalid("the JointTrajectory has no points")
    return names, out


def urdf_command_joints(urdf: str) -> list[str]:
    """The joints a URDF's robot takes commands for: those of its ``<ros2_control>`` block with a
    position command interface, else its movable (not fixed, not mimic) joints in document order;
    [] if the text is not a URDF."""
    try:
        root = ET.fromstring(urdf)
    except ET.ParseError:
        return []
    controlled = [j.get("name", "") for block in root.iter("ros2_control") for j in block.findall("joint")
                  if any(ci.get("name") == "position" for ci in j.findall("command_interface"))]
    if controlled:
        return controlled
    return [j.get("name", "") for j in root.findall("joint")
            if j.get("type") not in ("fixed", "floating", "planar") and j.find("mimic") is None]


def measured_looking(topic: str) -> list[str]:
    """Why a command topic looks like measured joint states by its name (empty: it does not)."""
    last = topic.rstrip("/").split("/")[-1]
    return [f"it is named like /{MEASURED_NAMES[0]}"] if last in MEASURED_NAMES else []


def command_alternatives(topic: str, topics: Mapping[str, tuple[str, int]]) -> list[str]:
    """The log's other topics that could carry commands (a command type, not named like measured states)."""
    return sorted(t for t, (typ, _) in topics.items()
                  if t != topic and kind_of(typ) and t.rstrip("/").split("/")[-1] not in MEASURED_NAMES)


def measured_warning(topic: str, reasons: Sequence[str], others: Sequence[str]) -> str:
    """The one-line warning for a command topic that looks like measured joint states; `others`, the
    log's topics that could carry the commands instead (`command_alternatives`)."""
    use = (f"use the controller's command topic instead: --command-topic {others[0]}"
           + (f" (or {', '.join(others[1:4])})" if len(others) > 1 else "")) if others else \
        ("record the controller's command topic (ros2_control: /<controller>/commands, Float64MultiArray, or "
         "a JointTrajectory) and pass it as --command-topic")
    return (f"--command-topic {topic} looks like measured joint states ({'; '.join(reasons)}): the schema learns "
            f"what the joints did, not what they were told, so faults of the body (a blocked joint) will be "
            f"invisible; {use}")
