from __future__ import annotations

from pathlib import Path

import pytest

from pipeline.errors import ConfigError
from recorder.scenarios import Action, FaultKind, builtin_scenario_names, load_scenario
from tests.helpers import load

BUILTINS = ["babble", "blocked-joint", "deformed-limb", "bent-middle-limb", "camera-moved"]


def test_builtins_listed() -> None:
    assert set(BUILTINS) <= set(builtin_scenario_names())


@pytest.mark.parametrize("arm", ["sturm2", "sturm4", "sturm6", "sturm7"])
@pytest.mark.parametrize("name", BUILTINS)
def test_builtins_resolve_on_every_arm(arm: str, name: str, arm_workdir: Path) -> None:
    if (name, arm) == ("bent-middle-limb", "sturm2"):
        with pytest.raises(ConfigError, match="'middle' needs an arm with at least three links"):
            load_scenario(name, load(arm, arm_workdir))
        return
    scenario = load_scenario(name, load(arm, arm_workdir))
    assert scenario.name == name


def test_paper_blocks_of_one_hundred(arm_workdir: Path) -> None:
    arm = load("sturm6", arm_workdir)
    s = load_scenario("blocked-joint", arm)
    assert [(e.step, e.action, e.repeat) for e in s.events] == [
        (100, Action.FAULT, False), (200, Action.REPAIR, False), (300, Action.FAULT, True)]
    assert s.events[0].fault.kind is FaultKind.BLOCK_JOINT
    assert s.events[0].fault.joint == arm.commanded_joints[-1]
    bent = load_scenario("bent-middle-limb", load("sturm4", arm_workdir))
    assert bent.events[0].fault.link == "forearm" and bent.events[0].fault.bend_deg == 45


@pytest.mark.parametrize(
    ("events", "message"),
    [
        ("- {step: 5, fault: a, kind: melt}", r"unknown fault kind 'melt'"),
        ("- {step: 5, repair: a}", r"fault 'a' is not active at step 5"),
        ("- {step: 5, fault: a}", r"needs a 'kind'"),
        ("- {step: 5, fault: a, kind: block-joint, joint: knee}", r"no joint 'knee'.*shoulder_yaw"),
        ("- {step: 5, fault: a, kind: block-joint, bend_deg: 3}", r"'bend_deg' does not apply to a block-joint"),
        ("- {step: 5, fault: a, kind: deform-link}", r"needs bend_deg or stretch_m"),
        ("- {step: 9, fault: a, kind: block-joint}\n- {step: 5, repair: a}", r"events must be in step order"),
        ("- {step: -1, fault: a, kind: block-joint}", r"step: expected an integer >= 0"),
        ("- {stepp: 1}", r"unknown key 'stepp'"),
    ],
)
def test_malformed_scenarios(tmp_path: Path, arm_workdir: Path, events: str, message: str) -> None:
    path = tmp_path / "s.yaml"
    path.write_text("events:\n" + "\n".join("  " + line for line in events.splitlines()) + "\n")
    with pytest.raises(ConfigError, match=message):
        load_scenario(str(path), load("sturm6", arm_workdir))


def test_unknown_scenario_lists_builtins(arm_workdir: Path) -> None:
    with pytest.raises(ConfigError, match=r"unknown scenario 'melted'.*blocked-joint"):
        load_scenario("melted", load("sturm6", arm_workdir))
