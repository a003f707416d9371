"""Scoring detections against a log's ground truth (`match_events`)."""
from __future__ import annotations

from pipeline.monitor.events import EdgeRef, Event, EventKind, EventTrigger, Replacement, ReplacementSource
from pipeline.stages.detect import match_events

EDGE = EdgeRef("hand -> tool", "hand", "tool", ("tool_roll",), 3)
OTHER = EdgeRef("column -> upper_arm", "column", "upper_arm", ("shoulder",), 1)
TRUTH = [{"step": 100, "action": "fault", "fault": "block", "joint": "tool_roll"},
         {"step": 200, "action": "repair", "fault": "block", "joint": "tool_roll"}]


def event(index: int, detected: int, recovered: int | None, reps: list[tuple[EdgeRef, int]],
          mismatching: EdgeRef = EDGE) -> Event:
    return Event(index, EventKind.BODY_CHANGE, EventTrigger.NO_VALID_TREE, detected, None, (mismatching,),
                 tuple(Replacement(r.label, ReplacementSource.HISTORY, r, s, 0) for r, s in reps), recovered)


def test_each_change_is_scored_by_the_first_detection_in_its_interval() -> None:
    got = match_events([event(0, 104, 111, [(EDGE, 110)]), event(1, 201, 203, [(EDGE, 203)])], TRUTH, 399)
    (fault, repair) = got.matched
    assert (fault.detected_step, fault.delay, fault.recovery_time, fault.carried_by) == (104, 4, 11, None)
    assert (repair.detected_step, repair.delay, repair.recovery_time) == (201, 1, 3)
    assert got.false_detections == 0


def test_a_change_acted_on_inside_an_event_still_open_is_detected_there() -> None:
    # a false alarm at 191 is still open when the repair comes at 200; the monitor recalls the repaired
    # model at 201 inside it: the repair was detected at 201, not missed
    events = [event(0, 104, 111, [(EDGE, 110)]), event(1, 191, 205, [(OTHER, 195), (EDGE, 201)], mismatching=OTHER)]
    repair = match_events(events, TRUTH, 399).matched[1]
    assert repair.detected and repair.carried_by == 1
    assert (repair.detected_step, repair.delay, repair.recovered_step, repair.recovery_time) == (201, 1, 205, 5)
    assert repair.localised == ["hand -> tool"]


def test_a_replacement_of_an_edge_the_change_does_not_act_on_is_not_its_detection() -> None:
    # the open false alarm replaces column -> upper_arm at 202 (shoulder_pitch) and recalls hand -> tool
    # (tool_roll, the repaired joint) at 204, after the tree was valid again at 203
    events = [event(0, 104, 111, [(EDGE, 110)]), event(1, 191, 203, [(OTHER, 202), (EDGE, 204)], mismatching=OTHER)]
    repair = match_events(events, TRUTH, 399).matched[1]
    assert (repair.detected_step, repair.localised, repair.recovered_step, repair.recovery_time) == \
        (204, ["hand -> tool"], 204, 4)


def test_a_change_nothing_acted_on_needed_nothing() -> None:
    events = [event(0, 104, 111, [(EDGE, 110)]), event(1, 150, 160, [(OTHER, 155)], mismatching=OTHER)]
    repair = match_events(events, TRUTH, 399).matched[1]
    assert not repair.detected and repair.recovery_time == 0 and repair.carried_by is None
    only = match_events([event(0, 190, 260, [(OTHER, 250)], mismatching=OTHER)], TRUTH, 399).matched[1]
    assert not only.detected  # an unrelated edge replaced in the change's interval


def test_a_carried_change_is_localised_to_the_edges_it_acts_on() -> None:
    events = [event(0, 104, 111, [(EDGE, 110)]), event(1, 191, 205, [(OTHER, 201), (EDGE, 201)], mismatching=OTHER)]
    repair = match_events(events, TRUTH, 399).matched[1]
    assert (repair.detected_step, repair.localised) == (201, ["hand -> tool"])
