"""A monitor's state on disk: ``monitor.json`` (contracts.MonitorState) and ``monitor.npz`` (arrays,
never pickle), written together and read together."""
from __future__ import annotations

import zipfile
from pathlib import Path

import numpy as np

from pipeline.errors import BodySchemaError, InputFileError
from pipeline.io import contracts as C
from pipeline.io.files import atomic_write, read_document, regular_file, write_document
from pipeline.monitor import Monitor
from pipeline.monitor.state import monitor_from_state, state_of

STATE_JSON = C.MonitorState.FILE
STATE_ARRAYS = "monitor.npz"
MAX_STATE_BYTES = 4 << 30


def save_monitor(monitor: Monitor, directory: Path) -> None:
    """The whole state into `directory`."""
    d = Path(directory)
    doc, arrays = state_of(monitor)

    def write(tmp: str) -> None:
        with open(tmp, "wb") as f:
            np.savez_compressed(f, **arrays)  # type: ignore[arg-type]

    atomic_write(d / STATE_ARRAYS, write)
    write_document(d / STATE_JSON, doc)


def has_state(directory: Path) -> bool:
    return (Path(directory) / STATE_JSON).is_file()


def load_monitor(directory: Path) -> Monitor:
    """A monitor saved by `save_monitor`, ready to take the next step."""
    d = Path(directory)
    doc = read_document(d / STATE_JSON, C.MonitorState,
                        missing=f"{d} has no {STATE_JSON}; save a monitor there first (save_monitor / --state)")
    path = d / STATE_ARRAYS
    if not path.exists():
        raise InputFileError(f"{d} has no {STATE_ARRAYS} beside {STATE_JSON}")
    regular_file(path, "monitor state array file")
    try:
        with zipfile.ZipFile(path) as z:
            if sum(i.file_size for i in z.infolist()) > MAX_STATE_BYTES:
                raise InputFileError(f"{path} decompresses to more than {MAX_STATE_BYTES >> 30} GB")
        with np.load(path, allow_pickle=False) as data:
            arrays = {k: data[k] for k in data.files}
    except InputFileError:
        raise
    except (OSError, ValueError, zipfile.BadZipFile, KeyError):
        raise InputFileError(f"{path} is not the array file of a monitor state (an .npz written by save_monitor / "
                             "pipeline detect --state)") from None
    try:
        return monitor_from_state(doc, arrays)
    except BodySchemaError as exc:
        raise InputFileError(f"{d / STATE_JSON}: {exc}") from None
