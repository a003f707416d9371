"""Fault scenarios: a schedule of faults, repairs and repeats, from a YAML file or a built-in name.

A fault event names an id and a kind; a later event ``{step, repair: ID}`` undoes it and
``{step, fault: ID}`` without a kind repeats it with the same parameters (a joint is blocked at
the same angle again, as in the paper).  Joints and links may be named, or chosen by role:
``end-effector`` (the last commanded arm joint, the last arm link) and ``middle`` (the middle link).
A role never picks a gripper joint or link (`ArmModel.arm_joints`): a seized finger is not the
paper's blocked joint.
"""
from __future__ import annotations

import enum
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np

from pipeline.errors import ConfigError

from .arms import ArmModel
from .yamlio import Section, load_yaml


class FaultKind(str, enum.Enum):
    BLOCK_JOINT = "block-joint"
    DEFORM_LINK = "deform-link"
    MOVE_CAMERA = "move-camera"


@dataclass(frozen=True)
class Fault:
    fault_id: str
    kind: FaultKind
    joint: str | None = None  # BLOCK_JOINT
    angle_deg: float | None = None  # BLOCK_JOINT: None = where the joint is when first blocked
    link: str | None = None  # DEFORM_LINK
    bend_deg: float = 0.0
    stretch_m: float = 0.0
    translation_m: tuple[float, float, float] = (0.0, 0.0, 0.0)  # MOVE_CAMERA, in the camera frame
    rotation_deg: tuple[float, float, float] = (0.0, 0.0, 0.0)  # MOVE_CAMERA, rotation vector

    def describe(self) -> dict[str, Any]:
        out: dict[str, Any] = {"fault": self.fault_id, "kind": self.kind.value}
        if self.kind is FaultKind.BLOCK_JOINT:
            out["joint"] = self.joint
        elif self.kind is FaultKind.DEFORM_LINK:
            out.update(link=self.link, bend_deg=self.bend_deg, stretch_m=self.stretch_m)
        else:
            out.update(translation_m=list(self.translation_m), rotation_deg=list(self.rotation_deg))
        return out


class Action(str, enum.Enum):
    FAULT = "fault"
    REPAIR = "repair"


@dataclass(frozen=True)
class ScheduledEvent:
    step: int
    action: Action
    fault: Fault
    repeat: bool = False


@dataclass(frozen=True)
class Scenario:
    name: str
    description: str
    events: tuple[ScheduledEvent, ...] = field(default_factory=tuple)
    source_text: str = ""

    def at(self, step: int) -> list[ScheduledEvent]:
        return [e for e in self.events if e.step == step]


def builtin_scenario_names() -> list[str]:
    return sorted(p.name[:-5] for p in (resources.files("recorder") / "builtin_scenarios").iterdir() if p.name.endswith(".yaml"))


def _builtin_path(name: str) -> Path:
    return Path(str(resources.files("recorder") / "builtin_scenarios" / f"{name}.yaml"))


def builtin_scenario_description(name: str) -> str:
    data = load_yaml(_builtin_path(name))
    return str(data.get("description", "")) if isinstance(data, dict) else ""


_EVENT_KEYS = ("step", "fault", "repair", "kind", "joint", "angle_deg", "link", "bend_deg", "stretch_m",
               "translation_m", "rotation_deg")
_KIND_KEYS = {
    FaultKind.BLOCK_JOINT: {"joint", "angle_deg"},
    FaultKind.DEFORM_LINK: {"link", "bend_deg", "stretch_m"},
    FaultKind.MOVE_CAMERA: {"translation_m", "rotation_deg"},
}


def load_scenario(scenario: str, arm: ArmModel) -> Scenario:
    """Resolve ``--scenario`` (built-in name or YAML path) against an arm."""
    path = Path(scenario)
    if scenario in builtin_scenario_names() and not path.exists():
        path, name = _builtin_path(scenario), scenario
    elif path.is_file():
        name = path.stem
    elif path.is_dir():
        raise ConfigError(f"scenario {scenario} is a directory, expected a YAML file or a built-in name")
    else:
        raise ConfigError(
            f"unknown scenario {scenario!r}; built-in scenarios: {', '.join(builtin_scenario_names())} (or a YAML path)"
        )
    text = path.read_text()
    top = Section(load_yaml(path), str(path), ("name", "description", "events"))
    events: list[ScheduledEvent] = []
    faults: dict[str, Fault] = {}
    active: set[str] = set()
    raw_events = top.sections("events", _EVENT_KEYS, required=False)
    last_step = -1
    for ev in raw_events:
        step = ev.integer("step", minimum=0)
        if step < last_step:
            raise ConfigError(f"{ev.where}.step: events must be in step order ({step} after {last_step})")
        last_step = step
        if ev.has("repair"):
            if ev.has("fault") or ev.has("kind"):
                raise ConfigError(f"{ev.where}: an event either repairs or faults, not both")
            fid = ev.string("repair")
            if fid not in active:
                raise ConfigError(f"{ev.where}.repair: fault {fid!r} is not active at step {step}")
            active.discard(fid)
            events.append(ScheduledEvent(step, Action.REPAIR, faults[fid]))
            continue
        fid = str(ev.required("fault"))
        if fid in active:
            raise ConfigError(f"{ev.where}.fault: fault {fid!r} is already active at step {step}")
        if not ev.has("kind"):
            if fid not in faults:
                raise ConfigError(f"{ev.where}: fault {fid!r} appears first here, so it needs a 'kind' "
                                  f"({', '.join(k.value for k in FaultKind)})")
            extra = set(ev.data) - {"step", "fault"}
            if extra:
                raise ConfigError(f"{ev.where}: a repeated fault takes no parameters (got {sorted(extra)[0]!r})")
            events.append(ScheduledEvent(step, Action.FAULT, faults[fid], repeat=True))
            active.add(fid)
            continue
        if fid in faults:
            raise ConfigError(f"{ev.where}.fault: id {fid!r} is defined twice; repeat it without a 'kind'")
        fault = _parse_fault(ev, fid, arm)
        faults[fid] = fault
        active.add(fid)
        events.append(ScheduledEvent(step, Action.FAULT, fault))
    return Scenario(top.string("name", name), str(top.get("description", "")).strip(), tuple(events), text)


def _parse_fault(ev: Section, fid: str, arm: ArmModel) -> Fault:
    kind_name = ev.string("kind")
    try:
        kind = FaultKind(kind_name)
    except ValueError:
        raise ConfigError(f"{ev.where}.kind: unknown fault kind {kind_name!r} "
                          f"(expected {', '.join(k.value for k in FaultKind)})") from None
    extra = set(ev.data) - {"step", "fault", "kind"} - _KIND_KEYS[kind]
    if extra:
        raise ConfigError(f"{ev.where}: key {sorted(extra)[0]!r} does not apply to a {kind.value} fault")
    if kind is FaultKind.BLOCK_JOINT:
        joint = _resolve(ev.string("joint", "end-effector"), arm.commanded_joints, "joint", ev.where,
                         by_role=arm.arm_joints or arm.commanded_joints)
        angle = ev.number("angle_deg") if ev.has("angle_deg") else None
        if angle is not None and joint in arm.limits:
            lo, hi = (np.degrees(v) for v in arm.limits[joint])
            if not lo <= angle <= hi:
                raise ConfigError(f"{ev.where}.angle_deg: {angle} is outside the limits of {joint} "
                                  f"[{lo:.1f}, {hi:.1f}] degrees")
        return Fault(fid, kind, joint=joint, angle_deg=angle)
    if kind is FaultKind.DEFORM_LINK:
        link = _resolve(ev.string("link", "end-effector"), arm.deformable_links, "link", ev.where)
        bend = ev.number("bend_deg", 0.0)
        stretch = ev.number("stretch_m", 0.0)
        if bend == 0.0 and stretch == 0.0:
            raise ConfigError(f"{ev.where}: a deform-link fault needs bend_deg or stretch_m")
        if abs(stretch) > 0.5:
            raise ConfigError(f"{ev.where}.stretch_m: at most 0.5 m, got {stretch}")
        return Fault(fid, kind, link=link, bend_deg=bend, stretch_m=stretch)
    return Fault(fid, kind, translation_m=ev.vector("translation_m", 3, (0, 0, 0)),  # type: ignore[arg-type]
                 rotation_deg=ev.vector("rotation_deg", 3, (0, 0, 0)))  # type: ignore[arg-type]


def _resolve(name: str, options: tuple[str, ...], what: str, where: str, *, by_role: tuple[str, ...] | None = None
             ) -> str:
    """A named joint or link among `options`, or one chosen by its role among `by_role` (default: `options`)."""
    roles = options if by_role is None else by_role
    if not roles and (name == "end-effector" or (name == "middle" and what == "link")):
        raise ConfigError(f"{where}.{what}: no commanded arm {what} to choose as {name!r} (the commanded joints "
                          "move only the gripper); babble an arm joint too")
    if name == "end-effector":
        return roles[-1]
    if name == "middle" and what == "link":
        if len(roles) < 3:
            raise ConfigError(f"{where}.link: 'middle' needs an arm with at least three links (this one has "
                              f"{', '.join(roles)}); name the link")
        return roles[len(roles) // 2]
    if name not in options:
        raise ConfigError(f"{where}.{what}: no {what} {name!r} in this arm (it has: {', '.join(options)}; "
                          f"or 'end-effector'{', middle' if what == 'link' else ''})")
    return name
