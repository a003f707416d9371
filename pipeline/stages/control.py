"""Stage `control`: the body schema to steer with (a schema or a monitor state's current tree), and the
control error of a following log (`pipeline.control.following`)."""
from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

from pipeline.control.following import control_errors
from pipeline.errors import InputFileError, LogFormatError
from pipeline.io import contracts as C
from pipeline.io.logs import open_log
from pipeline.io.schemas import SCHEMA_FILE, load_schema
from pipeline.io.state import STATE_JSON, load_monitor
from pipeline.learn.schema import BodySchema
from pipeline.transforms import poses_from_tf


def load_control_schema(directory: Path) -> BodySchema:
    """The body schema in `directory`: a ``schema.json`` (`pipeline select`, `pipeline analytic`)
    or a monitor state (``pipeline detect --state``; its current tree)."""
    directory = Path(directory)
    if not directory.is_dir():
        raise InputFileError(f"{directory}: no such directory; expected a schema (pipeline select) or a monitor state")
    if (directory / SCHEMA_FILE).is_file():
        return load_schema(directory)
    if (directory / STATE_JSON).is_file():
        return load_monitor(directory).current_schema()
    raise InputFileError(f"{directory} has neither {SCHEMA_FILE} nor {STATE_JSON}; run `pipeline select` or "
                         "`pipeline detect --state` into it first")


def control_error(log: Path) -> dict[str, Any]:
    """The control error of a following log (see `pipeline.control.following.control_errors`)."""
    reader = open_log(log)
    records = []
    truth: dict[int, dict[str, np.ndarray]] = {}
    for m in reader.messages([C.TOPIC_WAYPOINTS, C.TOPIC_GROUND_TRUTH]):
        if m.topic == C.TOPIC_WAYPOINTS:
            try:
                records.append((m.log_time_ns, json.loads(m.message.data)))
            except (json.JSONDecodeError, AttributeError, TypeError):
                raise LogFormatError(f"{log}: a {C.TOPIC_WAYPOINTS} message is not a JSON record") from None
        else:
            try:
                truth[m.log_time_ns] = poses_from_tf(m.message)
            except (ValueError, AttributeError, TypeError):  # a zero or non-finite quaternion: no truth there
                continue
    return control_errors(records, truth, source=str(log))
