"""Kill a stage at chosen moments and look at what it left.

A stage runs in a forked child (the parent has imported the pipeline already, so a run costs its
own work only). The child counts the calls that change the file system (`MUTATING`) and, with
``kill_at=k``, sends itself SIGKILL just before the k-th: every step of a stage's commit can be hit
exactly, not by luck of timing. ``kill_after_s`` kills it from outside at a moment of its work.
"""
from __future__ import annotations

import hashlib
import io
import json
import os
import shutil
import signal
import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

#: the calls that change the file system, patched in the child (os.* as the stage code calls them)
MUTATING = ("replace", "rename", "link", "unlink", "mkdir", "rmdir")


def _patch_child(kill_at: int | None, counter: list[int]) -> None:
    import pipeline.io.files as files

    def wrap(fn: Callable[..., Any]) -> Callable[..., Any]:
        def inner(*args: Any, **kwargs: Any) -> Any:
            counter[0] += 1
            if kill_at is not None and counter[0] == kill_at:
                os.kill(os.getpid(), signal.SIGKILL)
            return fn(*args, **kwargs)
        return inner

    for name in MUTATING:
        setattr(os, name, wrap(getattr(os, name)))
    shutil.rmtree = wrap(shutil.rmtree)  # type: ignore[assignment]
    files._exchange = wrap(files._exchange)  # type: ignore[attr-defined]


def run_forked(argv: Sequence[str], *, kill_at: int | None = None, kill_after_s: float | None = None,
               timeout_s: float = 300.0) -> tuple[int, int]:
    """Run ``pipeline ARGV`` in a forked child; returns (exit status, or -9 if killed; the number of
    mutating calls it made, -1 if it was killed)."""
    read_end, write_end = os.pipe()
    pid = os.fork()
    if pid == 0:  # the child: never returns
        code = 0
        try:
            os.close(read_end)
            devnull = os.open(os.devnull, os.O_WRONLY)
            os.dup2(devnull, 1)
            os.dup2(devnull, 2)
            counter = [0]
            _patch_child(kill_at, counter)
            from pipeline.cli.main import main

            sys.argv = ["pipeline", *argv]
            try:
                main()
            except SystemExit as exc:
                code = exc.code if isinstance(exc.code, int) else 1
            os.write(write_end, str(counter[0]).encode())
        except BaseException:
            code = 3
        os._exit(code)
    os.close(write_end)
    start = time.monotonic()
    status = None
    while status is None:
        done, st = os.waitpid(pid, os.WNOHANG)
        if done:
            status = st
            break
        elapsed = time.monotonic() - start
        if (kill_after_s is not None and elapsed >= kill_after_s) or elapsed > timeout_s:
            os.kill(pid, signal.SIGKILL)
            _, status = os.waitpid(pid, 0)
            break
        time.sleep(0.002)
    with os.fdopen(read_end, "rb") as f:
        out = f.read().decode() or "-1"
    if os.WIFSIGNALED(status):
        return -os.WTERMSIG(status), -1
    return os.WEXITSTATUS(status), int(out)


def _strip_timings(value: Any) -> Any:
    if isinstance(value, dict):
        return {k: _strip_timings(v) for k, v in value.items() if "seconds" not in k and "per_second" not in k}
    if isinstance(value, list):
        return [_strip_timings(v) for v in value]
    return value


def file_signature(path: Path) -> str:
    """A digest of a file's content that ignores what differs between two runs on the same input:
    timings in JSON documents, the time stamps of an ``.npz``'s zip entries."""
    h = hashlib.sha256()
    if path.suffix == ".json":
        h.update(json.dumps(_strip_timings(json.loads(path.read_text())), sort_keys=True).encode())
    elif path.suffix == ".npz":
        with np.load(path, allow_pickle=False) as z:
            for name in sorted(z.files):
                h.update(name.encode())
                a = z[name]
                h.update(str((a.dtype, a.shape)).encode())
                h.update(a.tobytes())
    elif path.suffix == ".html":  # a report states when it was made
        import re

        h.update(re.sub(rb"\d{4}-\d\d-\d\d[ T]\d\d:\d\d(:\d\d)?[^<\"]*", b"", path.read_bytes()))
    else:
        h.update(path.read_bytes())
    return h.hexdigest()


def set_signature(path: Path) -> dict[str, str] | None:
    """Each visible file of a set (a directory, or one file) by its relative path and signature;
    None if there is nothing there."""
    path = Path(path)
    if path.is_file():
        return {path.name: file_signature(path)}
    if not path.is_dir():
        return None
    return {str(p.relative_to(path)): file_signature(p) for p in sorted(path.rglob("*"))
            if p.is_file() and not any(part.startswith(".") for part in p.relative_to(path).parts)}


def leftovers(path: Path) -> list[str]:
    """Temporaries of `path`'s set, beside it or inside it."""
    path = Path(path)
    out = [p.name for p in path.parent.iterdir() if p.name.startswith(f".{path.name}.")]
    if path.is_dir():
        out += [str(p.relative_to(path)) for p in path.rglob(".*")]
    return sorted(out)


def clear_leftovers(path: Path) -> None:
    """Remove the temporaries killed runs left beside or inside `path` (with the library's own
    `remove_stale`), so that the next run makes exactly the calls a clean run makes."""
    from pipeline.io.files import remove_stale

    path = Path(path)
    places = [path.parent] + ([path] if path.is_dir() else [])
    for place in places:
        for p in list(place.iterdir()):
            parts = p.name.split(".")
            if p.name.startswith(".") and len(parts) > 2:
                remove_stale(place, f".{parts[1]}.")


def describe(sig: dict[str, str] | None, sets: dict[str, dict[str, str]]) -> str:
    if sig is None:
        return "nothing"
    for name, s in sets.items():
        if s == sig:
            return name
    diff = {name: sorted(set(s.items()) ^ set(sig.items()))[:4] for name, s in sets.items()}
    return f"a mixed set ({io.StringIO(str(diff)).read()[:600]})"
