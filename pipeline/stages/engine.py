"""Where independent tasks run: in this process, in a local joblib pool (``--jobs N``) or on a Dask
cluster (``--scheduler ADDRESS``, or ``--scheduler local:N`` for a `distributed.LocalCluster` of N
single-threaded worker processes started for the run).

A task is a picklable callable applied to one item; results come back in the items' order, whatever
the order they finished in. Tasks should not raise for bad input (`pipeline.stages.fleet` turns a bad
log into a row of its own): an exception that escapes a task (a bug, a worker that died) is
re-raised here and ends the map. Dask workers need only this package installed (and the input files reachable under
the same paths): the task functions are imported on the worker by name, never shipped as code.
"""
from __future__ import annotations

import os
import resource
import socket
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any, Literal, TypeVar

from pipeline.errors import BodySchemaError, ConfigError

T = TypeVar("T")
R = TypeVar("R")

LOCAL_PREFIX = "local:"
#: how long to try to reach a remote Dask scheduler (seconds)
CONNECT_TIMEOUT_S = 10.0


class SchedulerError(BodySchemaError):
    """The Dask scheduler named by ``--scheduler`` cannot be reached."""


@dataclass(frozen=True)
class Engine:
    """How to run tasks: ``serial`` (this process), ``joblib`` (`jobs` local processes) or ``dask``
    (a scheduler at `address`, or a LocalCluster of `local_workers` processes)."""

    kind: Literal["serial", "joblib", "dask"] = "serial"
    jobs: int = 1
    address: str | None = None
    local_workers: int | None = None

    @classmethod
    def from_options(cls, *, jobs: int | None = None, scheduler: str | None = None) -> Engine:
        """The engine of ``--jobs`` and ``--scheduler`` (giving both is a `ConfigError`; the CLI
        reports it as a usage error first)."""
        if scheduler is not None and jobs is not None:
            raise ConfigError("--jobs runs on this machine and --scheduler on a Dask cluster: give one of them")
        if scheduler is not None:
            return parse_scheduler(scheduler)
        n = 1 if jobs is None else int(jobs)
        if n < 1:
            raise ConfigError(f"--jobs must be at least 1, got {n}")
        return cls("joblib", jobs=n) if n > 1 else cls()

    @property
    def parallel(self) -> bool:
        return self.kind != "serial"

    def describe(self) -> str:
        if self.kind == "dask":
            return (f"Dask LocalCluster of {self.local_workers} worker(s)" if self.local_workers
                    else f"Dask scheduler {self.address}")
        return f"{self.jobs} local process(es)" if self.kind == "joblib" else "this process"

    def map(self, task: Callable[[T], R], items: Sequence[T], *,
            on_done: Callable[[int, R], None] | None = None) -> list[R]:
        """``[task(item) for item in items]`` on this engine, in the items' order; `on_done(index,
        result)` is called in this process as each task finishes."""
        if not items:
            return []
        if self.kind == "dask":
            return _map_dask(self, task, items, on_done)
        if self.kind == "joblib" and len(items) > 1:
            from joblib import Parallel, delayed

            results: list[R] = []
            parallel = Parallel(n_jobs=min(self.jobs, len(items)), return_as="generator")
            for k, r in enumerate(parallel(delayed(task)(item) for item in items)):
                if on_done is not None:
                    on_done(k, r)
                results.append(r)
            return results
        out = []
        for k, item in enumerate(items):
            r = task(item)
            if on_done is not None:
                on_done(k, r)
            out.append(r)
        return out


def parse_scheduler(text: str) -> Engine:
    """``local:N`` (N >= 1 worker processes on this machine) or a Dask scheduler address
    (``tcp://host:8786``, ``host:8786``)."""
    value = text.strip()
    if value.startswith(LOCAL_PREFIX):
        n = value[len(LOCAL_PREFIX):]
        if not n.isdigit() or int(n) < 1:
            raise ConfigError(f"--scheduler {text!r}: expected local:N with N >= 1 worker processes, "
                              "e.g. local:2")
        return Engine("dask", local_workers=int(n))
    host_port = value.split("://", 1)[-1]
    if not value or ":" not in host_port or not host_port.rsplit(":", 1)[1].isdigit():
        raise ConfigError(f"--scheduler {text!r}: expected a Dask scheduler address such as tcp://HOST:8786 "
                          "(what `dask scheduler` prints) or local:N")
    return Engine("dask", address=value if "://" in value else f"tcp://{value}")


def _probe(address: str) -> None:
    """Fail at once when nothing listens at a ``tcp://HOST:PORT`` scheduler address (the Dask client would
    retry for `CONNECT_TIMEOUT_S`); other protocols are left to the client."""
    scheme, _, host_port = address.rpartition("://")
    if scheme not in ("tcp", ""):
        return
    host, _, port = host_port.rpartition(":")
    try:
        socket.create_connection((host.strip("[]"), int(port)), timeout=CONNECT_TIMEOUT_S).close()
    except OSError as exc:
        raise SchedulerError(f"cannot reach the Dask scheduler at {address} ({exc.strerror or exc}); start one "
                             "with `dask scheduler` and workers with `dask worker ADDRESS`, or pass "
                             "--scheduler local:N") from None


def _map_dask(engine: Engine, task: Callable[[T], R], items: Sequence[T],
              on_done: Callable[[int, R], None] | None) -> list[R]:
    try:
        from distributed import Client, LocalCluster, as_completed
    except ImportError:  # pragma: no cover - distributed is a dependency
        raise ConfigError("--scheduler needs dask.distributed: pip install 'distributed'") from None
    cluster = None
    try:
        if engine.local_workers is not None:
            # single-threaded worker processes: the monitor's small factorisations gain nothing from
            # threads, and the GIL would serialise them anyway
            cluster = LocalCluster(n_workers=engine.local_workers, threads_per_worker=1, processes=True,
                                   dashboard_address=":0", silence_logs=40)  # any free port: no clash
            client = Client(cluster)
        else:
            assert engine.address is not None
            _probe(engine.address)  # a refused connection fails now, not after the connect timeout
            try:
                client = Client(engine.address, timeout=f"{CONNECT_TIMEOUT_S}s")
            except (OSError, TimeoutError) as exc:
                raise SchedulerError(f"cannot reach the Dask scheduler at {engine.address} ({exc}); start one "
                                     "with `dask scheduler` and workers with `dask worker ADDRESS`, or pass "
                                     "--scheduler local:N") from None
        with client:
            futures = client.map(task, list(items), pure=False)
            index = {f.key: k for k, f in enumerate(futures)}
            results: dict[int, Any] = {}
            for future in as_completed(futures):
                k = index[future.key]
                results[k] = future.result()
                if on_done is not None:
                    on_done(k, results[k])
            return [results[k] for k in range(len(items))]
    finally:
        if cluster is not None:
            cluster.close()


def peak_rss_mb() -> float:
    """Peak resident memory of this process so far (MB)."""
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0  # Linux: kB


def worker_name() -> str:
    """The Dask worker's address when run on one, else ``host:pid``."""
    try:
        from distributed import get_worker

        return str(get_worker().address)
    except (ImportError, ValueError):
        return f"{socket.gethostname()}:{os.getpid()}"


def add_engine_arguments(parser: Any) -> None:
    """``--jobs N`` and ``--scheduler ADDRESS|local:N`` (exclusive) on an `argparse` parser, for the
    benchmark scripts' seed sweeps; `engine_from_arguments` reads them back."""
    group = parser.add_mutually_exclusive_group()
    group.add_argument("--jobs", type=int, default=None, help="seeds run in parallel on this machine (default 1)")
    group.add_argument("--scheduler", default=None, metavar="ADDRESS",
                       help="run one task per seed on a Dask cluster: tcp://HOST:8786, or local:N")


def engine_from_arguments(args: Any) -> Engine:
    try:
        return Engine.from_options(jobs=args.jobs, scheduler=args.scheduler)
    except ConfigError as exc:
        raise SystemExit(f"error: {exc}") from None
