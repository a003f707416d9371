"""How far `pipeline detect --follow` lags behind a recorder that is still writing its log.

The recorder runs in a process of its own (a fast-mode blocked-joint log of sturm4, teleported
motion) and counts the steps it has simulated in shared memory; the follower (`run_follow`, as
``pipeline detect LOG --follow`` runs it) reads the log in this process. After each step the
follower has processed, the lag is the number of steps the recorder has simulated beyond it: the
steps still in the recorder's open chunk, plus those written but not yet read. For every
``--chunk-steps`` value the median, p95 and maximum lag are printed, and the lag at each event (how
many steps after the step that showed it the follower printed it).

    python benchmarks/bench_follow.py [--steps 300] [--chunk-steps 1 5 10] [--json FILE]
"""
from __future__ import annotations

import argparse
import multiprocessing as mp
import tempfile
import time
from pathlib import Path

import numpy as np

from pipeline.io.benchmarks import write_benchmark
from pipeline.monitor import MonitorParams
from pipeline.stages.follow import LiveEvent, run_follow


def _record(path: str, steps: int, chunk_steps: int, counter: mp.sharedctypes.Synchronized[int]) -> None:
    from recorder.arms import load_arm
    from recorder.babble import ObserveMode, RecordSettings, record
    from recorder.scenarios import load_scenario

    def tick(n: int) -> None:
        with counter.get_lock():
            counter.value += n

    with tempfile.TemporaryDirectory() as tmp:
        arm = load_arm("sturm4", fiducials=None, workdir=Path(tmp))
        settings = RecordSettings(steps=steps, seed=3, observe=ObserveMode.SYNTHETIC, noise_mm=2.0, noise_deg=0.5,
                                  teleport=True, chunk_steps=chunk_steps)
        record(arm, load_scenario("blocked-joint", arm), settings, Path(path), progress=tick)


def measure(steps: int, chunk_steps: int, workdir: Path) -> dict[str, object]:
    log = workdir / f"live-{chunk_steps}.mcap"
    counter = mp.get_context("fork").Value("i", 0)
    proc = mp.get_context("fork").Process(target=_record, args=(str(log), steps, chunk_steps, counter))
    lags: list[int] = []
    event_lags: list[tuple[int, int]] = []  # (detected step, steps recorded when it was printed)

    def on_step(step: int) -> None:
        lags.append(int(counter.value) - (step + 1))

    def on_event(ev: LiveEvent) -> None:
        if ev.event.recovered_step is None and not any(d == ev.event.detected_step for d, _ in event_lags):
            event_lags.append((ev.event.detected_step, int(counter.value)))

    t0 = time.perf_counter()
    proc.start()
    try:
        result = run_follow(log, workdir / f"run-{chunk_steps}", MonitorParams(theta_t=0.075, theta_r_deg=18.0),
                            cache_root=workdir / "cache", idle_timeout_s=60.0, on_event=on_event, on_step=on_step)
    finally:
        proc.join(timeout=600)
    seconds = time.perf_counter() - t0
    lag = np.array(lags)
    return {"chunk_steps": chunk_steps, "steps": len(lags), "finished": result.finished,
            "median": float(np.median(lag)), "p95": float(np.percentile(lag, 95)), "max": int(lag.max()),
            "events": [(d, n - d) for d, n in event_lags], "seconds": seconds,
            "offline_events": [e.detected_step for e in result.summary.events]}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=300)
    ap.add_argument("--chunk-steps", type=int, nargs="+", default=[1, 5, 10])
    ap.add_argument("--json", dest="json_path", type=Path, default=None)
    args = ap.parse_args()
    rows, notes = [], []
    with tempfile.TemporaryDirectory(prefix="bench-follow-") as tmp:
        for n in args.chunk_steps:
            r = measure(args.steps, n, Path(tmp))
            events = ", ".join(f"step {d} printed {lag} step(s) later" for d, lag in r["events"])  # type: ignore[attr-defined]
            print(f"--chunk-steps {n:3d}: lag median {r['median']:.1f}, p95 {r['p95']:.1f}, max {r['max']} steps over "
                  f"{r['steps']} steps ({r['seconds']:.1f} s, log {'finished' if r['finished'] else 'idle'}); "
                  f"events: {events or 'none'}; offline detect: {r['offline_events']}")
            rows.append([n, r["median"], r["p95"], r["max"], events])
    notes.append(f"sturm4 blocked-joint, {args.steps} steps, fast mode (teleport, synthetic poses 2 mm / 0.5 deg): "
                 "the recorder simulates in its own process and counts its steps in shared memory; the lag after "
                 "each step the follower processed is the steps the recorder had simulated beyond it")
    if args.json_path is not None:
        write_benchmark(args.json_path, name="follow", title="Following a log while it is written: the lag",
                        script="benchmarks/bench_follow.py",
                        columns=["--chunk-steps", "median lag (steps)", "p95", "max", "events"], rows=rows, notes=notes,
                        figures={f"median_lag_steps_chunk_{r[0]}": r[1] for r in rows})


if __name__ == "__main__":
    main()
