"""What the monitor reports: events (a detected change and its repair) and the status after each step."""
from __future__ import annotations

import enum
from collections.abc import Mapping
from dataclasses import asdict, dataclass, replace
from typing import Any


class EventKind(str, enum.Enum):
    BODY_CHANGE = "body-change"  # some edges of the arm stopped explaining the data
    CAMERA_MOVED = "camera-moved"  # every edge at the camera failed at once, the arm's edges did not


class EventTrigger(str, enum.Enum):
    NO_VALID_TREE = "no-valid-tree"  # the detection rule: no valid tree for d_test consecutive steps
    RECALLED = "recalled"  # an invalid edge was replaced by a remembered model before the rule fired


class ReplacementSource(str, enum.Enum):
    HISTORY = "history"  # a model that was once valid in the tree
    NEW = "new"  # a candidate instantiated for the failing pair and trained after that


@dataclass(frozen=True)
class EdgeRef:
    """A tree edge: ``parent -> child`` predicted by held model `model_id` on `actions`."""

    label: str
    parent: str
    child: str
    actions: tuple[str, ...]
    model_id: int


@dataclass(frozen=True)
class Replacement:
    replaced: str  # label of the failing edge
    source: ReplacementSource
    edge: EdgeRef  # the edge that took its place
    step: int  # the step it joined the tree
    candidates_tried: int  # new candidates instantiated for the failing edge (this one included)


@dataclass(frozen=True)
class Evidence:
    """What the test judged of a mismatching edge at the step it was found failing: the statistic that
    crossed and its threshold (the window means in m / rad and the edge's limits, or the CUSUM
    statistics and their threshold)."""

    label: str
    step: int
    test: str  # "window", "cusum", or "switch" (a remembered model that explained the edge's pair better)
    statistic_t: float
    statistic_r: float
    threshold_t: float
    threshold_r: float
    #: the switch test's CUSUM of the two ratios summed (its threshold is the same); None for the others
    statistic_joint: float | None = None


@dataclass(frozen=True)
class Event:
    """A detected change of the body (or the camera). Updated snapshots are returned by `Monitor.update`."""

    index: int
    kind: EventKind
    trigger: EventTrigger
    detected_step: int
    first_invalid_step: int | None  # first step of the run without a valid tree (None: the tree never was invalid)
    mismatching: tuple[EdgeRef, ...]
    replacements: tuple[Replacement, ...] = ()
    recovered_step: int | None = None
    evidence: tuple[Evidence, ...] = ()  # per mismatching edge, what its test judged when it was found failing

    def to_dict(self) -> dict[str, Any]:
        doc = asdict(self)
        doc["kind"], doc["trigger"] = self.kind.value, self.trigger.value
        for r in doc["replacements"]:
            r["source"] = r["source"].value
        return doc

    @classmethod
    def from_dict(cls, doc: Mapping[str, Any]) -> Event:
        def edge(d: Mapping[str, Any]) -> EdgeRef:
            return EdgeRef(d["label"], d["parent"], d["child"], tuple(d["actions"]), int(d["model_id"]))

        reps = tuple(Replacement(r["replaced"], ReplacementSource(r["source"]), edge(r["edge"]), int(r["step"]),
                                 int(r["candidates_tried"])) for r in doc["replacements"])
        return cls(int(doc["index"]), EventKind(doc["kind"]), EventTrigger(doc["trigger"]), int(doc["detected_step"]),
                   doc["first_invalid_step"], tuple(edge(e) for e in doc["mismatching"]), reps, doc["recovered_step"],
                   tuple(Evidence(str(v["label"]), int(v["step"]), str(v["test"]), float(v["statistic_t"]),
                                  float(v["statistic_r"]), float(v["threshold_t"]), float(v["threshold_r"]),
                                  None if v.get("statistic_joint") is None else float(v["statistic_joint"]))
                         for v in doc.get("evidence", ())))


@dataclass(frozen=True)
class EdgeStatus:
    edge: EdgeRef
    error_t: float  # this step's error (m), NaN if a part was not seen
    error_r: float  # rad, NaN if a part was not seen
    window_t: float  # mean of the window (m), NaN if empty
    window_r: float  # rad
    n_window: int
    valid: bool
    #: what the test judges and its thresholds (window means m / rad against the edge's limits, or the
    #: CUSUM statistics against their threshold)
    statistic_t: float = float("nan")
    statistic_r: float = float("nan")
    threshold_t: float = float("nan")
    threshold_r: float = float("nan")


@dataclass(frozen=True)
class StepStatus:
    """What the monitor knew after one step (a row of the timeline)."""

    step: int
    learning: bool  # still buffering steps to learn the initial schema
    tree_id: int | None  # the same set of models always gets the same id; the initial tree is 0
    tree_valid: bool  # a valid tree holds after this step's update
    invalid_run: int  # consecutive steps without a valid tree
    n_models: int  # local models held (tree, history, candidates)
    n_training: int  # of which still learning
    end_effector: str | None
    end_effector_error_t: float  # m, prediction of the tree in use at the start of the step; NaN if unseen
    end_effector_error_r: float  # rad
    edges: tuple[EdgeStatus, ...]  # the tree's edges after the update, breadth-first from the camera


@dataclass(frozen=True)
class StepResult:
    """What `Monitor.update` returns: the events created or changed at the step, and the status after it."""

    events: list[Event]
    status: StepStatus


class EventLog:
    """The events so far; at most one is open (not yet recovered) at a time."""

    def __init__(self) -> None:
        self.events: list[Event] = []
        self.open: int | None = None

    def open_event(self, event: Event, changed: set[int]) -> None:
        self.events.append(event)
        self.open = event.index
        changed.add(event.index)

    def new_index(self) -> int:
        return len(self.events)

    def current(self) -> Event | None:
        return None if self.open is None else self.events[self.open]

    def update_open(self, changed: set[int], **fields: Any) -> None:
        assert self.open is not None
        self.events[self.open] = replace(self.events[self.open], **fields)
        changed.add(self.open)

    def add_replacement(self, old: EdgeRef, replacement: Replacement, changed: set[int]) -> None:
        """Record a replacement in the open event (the failing edge joins its mismatching edges)."""
        event = self.current()
        if event is None:
            return
        mismatching = event.mismatching
        if all(r.model_id != old.model_id for r in mismatching):
            mismatching = (*mismatching, old)
        self.update_open(changed, mismatching=mismatching, replacements=(*event.replacements, replacement))

    def recovered(self, step: int, changed: set[int]) -> None:
        self.update_open(changed, recovered_step=step)
        self.open = None
