"""Continuous motion and a late camera: the latency estimated from the data, the schema learned from
frames paired at their exposure time, and a blocked joint detected while the arm never stops.

1. A rendered sturm6 log (`recorder record --motion continuous --duration-s 20 --fps 30
   --camera-latency-ms 40 --exposure-ms 8 --width 640 --height 480`), and the same frames restamped for each other latency
   of `--latencies` (rendering is the cost; the latency moves only the stamps), each extracted with no
   hint (`pipeline extract`); the estimated `camera_latency_s` against the truth.
2. On the `--learn-latency` log: a schema fitted on the first 80 % of the frames (`fit --theta auto
   --learn-steps N`, `select`) predicts the end-effector on the other 20 %; its median distance to the ground
   truth against the camera's own (ratio); and the same with the frames paired with the command at
   their stamp (`--camera-latency-ms 0`: what the previous release did).
3. A stop-and-go rendered log (`--motion teleport`): the latency is 0 and the actions are the
   commands of the frames' own steps, as before.
4. A blocked joint (the blocked-joint scenario: four blocks of 100 targets, which a stop-and-go log
   stops at and a continuous one passes through) in a continuous fast-mode log with a 40 ms camera
   latency at `--detect-fps` (default 10), against the stop-and-go log of the same scenario and noise:
   detection delay and recovery (`pipeline detect --theta auto`, its defaults; the continuous log's
   frames replayed one each time the commands moved 5 % of a joint's span, `--min-motion auto`).
   Delays are counted in the steps the monitor replayed (a stop-and-go step, a replayed frame) and,
   for the continuous log, in frames too.

    python benchmarks/bench_continuous.py [--latencies 0,20,40,100] [--duration-s 20] [--json FILE]
    python benchmarks/bench_continuous.py --only-detect      # part 4 alone

Targets (issue): latency within 5 ms of the truth; prediction ratio <= 1.0; the blocked joint
detected within 1.5x the stop-and-go delay.
"""
from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

from pipeline.io import contracts as C
from pipeline.io import logs as L
from pipeline.io.benchmarks import write_benchmark
from pipeline.io.extracted import write_extracted
from pipeline.io.schemas import load_schema
from pipeline.learn.candidates import FitParams
from pipeline.learn.dataset import dataset_from_tables
from pipeline.perception.extraction import ExtractParams
from pipeline.stages.extract import extract
from pipeline.stages.fit import run_fit
from pipeline.stages.select import run_select
from pipeline.transforms import poses_from_tf

BIN = Path(sys.executable).parent
#: the camera of the rendered logs: 640x480, four times cheaper to render than sturm6's own 1280x960
CAMERA = ("--width", "640", "--height", "480")


def record(out: Path, *args: str) -> float:
    """``recorder record ... -o out``; returns the wall-clock seconds it took."""
    t0 = time.perf_counter()
    subprocess.run([str(BIN / "recorder"), "record", "--arm", "sturm6", *args, "-o", str(out), "--force"], check=True,
                   stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    return time.perf_counter() - t0


#: the topics a frame's stamp moves (everything stamped at a frame's arrival)
FRAME_TOPICS = (C.TOPIC_IMAGE, C.TOPIC_CAMERA_INFO, C.TOPIC_GROUND_TRUTH, C.TOPIC_EVENTS, C.TOPIC_OBSERVED)


def _shift_stamp(data: bytes, offset: int, delta_ns: int) -> bytes:
    """CDR `data` with the builtin_interfaces/Time at `offset` (after the 4-byte encapsulation) moved by `delta_ns`."""
    import struct

    sec, nsec = struct.unpack_from("<iI", data, 4 + offset)
    t = sec * 10**9 + nsec + delta_ns
    out = bytearray(data)
    struct.pack_into("<iI", out, 4 + offset, t // 10**9, t % 10**9)
    return bytes(out)


def _shift_tf(data: bytes, delta_ns: int) -> bytes:
    """A CDR TFMessage with every transform's header stamp moved by `delta_ns`."""
    import struct

    out = data
    (count,) = struct.unpack_from("<I", data, 4)
    pos = 4  # relative to the data after the encapsulation

    def align(p: int, n: int) -> int:
        return p + (-p) % n

    for _ in range(count):
        pos = align(pos, 4)
        out = _shift_stamp(out, pos, delta_ns)
        pos += 8
        (n,) = struct.unpack_from("<I", data, 4 + pos)
        pos += 4 + n  # header.frame_id
        pos = align(pos, 4)
        (n,) = struct.unpack_from("<I", data, 4 + pos)
        pos += 4 + n  # child_frame_id
        pos = align(pos, 8) + 7 * 8  # translation and rotation
    return out


def restamp(src: Path, dst: Path, delta_ns: int) -> None:
    """Copy a continuous log with its frames (and all else stamped at a frame's arrival) stamped
    `delta_ns` later: the log of the same recording with a camera latency `delta_ns` longer (the
    recorder renders the same frames whatever the latency; only their stamps move)."""
    from mcap.records import Attachment, Channel, Message, Metadata, Schema
    from mcap.stream_reader import StreamReader
    from mcap.writer import CompressionType, Writer

    with open(src, "rb") as f_in:
        records = list(StreamReader(f_in).records)
    schemas = {r.id: r for r in records if isinstance(r, Schema)}
    channels = {r.id: r for r in records if isinstance(r, Channel)}
    messages = []
    for r in records:
        if not isinstance(r, Message):
            continue
        ch = channels[r.channel_id]
        if ch.topic in FRAME_TOPICS:
            data = r.data
            if ch.topic in (C.TOPIC_IMAGE, C.TOPIC_CAMERA_INFO):
                data = _shift_stamp(data, 0, delta_ns)
            elif ch.topic in (C.TOPIC_GROUND_TRUTH, C.TOPIC_OBSERVED):
                data = _shift_tf(data, delta_ns)
            messages.append((r.log_time + delta_ns, r.channel_id, data, r.publish_time + delta_ns))
        else:
            messages.append((r.log_time, r.channel_id, r.data, r.publish_time))
    messages.sort(key=lambda m: m[0])  # stable: the order within a stamp is kept
    with open(dst, "wb") as f_out:
        writer = Writer(f_out, compression=CompressionType.ZSTD)
        writer.start(profile="ros2", library="bench_continuous restamp")
        for r in records:
            if isinstance(r, Attachment):
                writer.add_attachment(r.create_time, r.log_time, r.name, r.media_type, r.data)
            elif isinstance(r, Metadata):
                meta = dict(r.metadata)
                if "camera_latency_ms" in meta:
                    meta["camera_latency_ms"] = str(float(meta["camera_latency_ms"]) + delta_ns / 1e6)
                writer.add_metadata(r.name, meta)
        schema_ids = {i: writer.register_schema(s.name, s.encoding, s.data) for i, s in schemas.items()}
        channel_ids = {i: writer.register_channel(c.topic, c.message_encoding, schema_ids[c.schema_id])
                       for i, c in channels.items()}
        for log_time, channel, data, publish_time in messages:
            writer.add_message(channel_ids[channel], log_time, data, publish_time)
        writer.finish()


def truth_by_step(log: Path, steps: np.ndarray) -> list[dict[str, np.ndarray]]:
    """The ground-truth poses of the frames at `steps` (the log's frame numbers)."""
    truth = [poses_from_tf(m.message) for m in L.LogReader(log).messages([C.TOPIC_GROUND_TRUTH])]
    return [truth[int(s)] for s in steps]


def held_out_prediction(log: Path, work: Path, latency_ms: float | None) -> dict[str, Any]:
    """Fit on the first 80 % of the frames, predict the end-effector on the rest (median mm against
    the ground truth, and the camera's own error there)."""
    result = extract(log, ExtractParams(camera_latency_ms=latency_ms))
    ex = work / "ex"
    write_extracted(result, ex)
    ds = dataset_from_tables(result.observations, result.actions, result.summary.parts)
    first = int(0.8 * len(ds.steps))
    models = work / "models"
    run_fit(ex, models, FitParams(theta_auto=True, learn_steps=first))
    ee = run_select(models).end_effector
    assert ee is not None
    schema = load_schema(models)
    test = np.arange(first, len(ds.steps))
    truth = truth_by_step(log, np.asarray(ds.steps)[test])
    pred = schema.predict(ds.actions[test], [ee])[ee]
    k = ds.part_index(ee)
    e_pred = [np.linalg.norm(pred[j, :3, 3] - truth[j][ee][:3, 3]) for j in range(len(test))]
    e_obs = [np.linalg.norm(ds.poses[k, i, :3, 3] - truth[j][ee][:3, 3]) for j, i in enumerate(test) if ds.seen[k, i]]
    mp, mo = float(np.median(e_pred)) * 1e3, float(np.median(e_obs)) * 1e3
    return {"end_effector": ee, "first": first, "test": len(test), "pred_mm": mp, "obs_mm": mo, "ratio": mp / mo,
            "latency_s": result.summary.camera_latency_s}


def detect(log: Path, work: Path, test: str) -> dict[str, Any]:
    """``pipeline detect LOG --theta auto --test TEST``: per ground-truth event its delay and recovery, in
    frames (the log's steps) and in the steps the monitor replayed; the false detections."""
    import pyarrow.parquet as pq

    run = work / "run"
    t0 = time.perf_counter()
    subprocess.run([str(BIN / "pipeline"), "detect", str(log), "-o", str(run), "--theta", "auto", "--test", test, "--cache",
                    str(work / "cache"), "--force", "--no-report"], check=True, stdout=subprocess.DEVNULL,
                   stderr=subprocess.DEVNULL)
    seconds = time.perf_counter() - t0
    summary = json.loads((run / "summary.json").read_text())
    replayed = np.asarray(pq.read_table(run / "timeline.parquet", columns=["step"]).column("step").to_numpy())

    def in_replayed(start: int, end: int | None) -> int | None:
        """Replayed steps after `start` up to `end` (a stop-and-go log: ``end - start``)."""
        return None if end is None else int(np.sum((replayed > start) & (replayed <= end)))

    gt = summary["ground_truth"]
    events = [{"step": m["step"], "action": m.get("action"), "repeat": bool(m.get("repeat")),
               "detected": bool(m["detected"]), "delay_frames": m.get("delay"),
               "recovery_frames": m.get("recovery_time"),
               "delay": in_replayed(m["step"], m.get("detected_step")),
               "recovery": in_replayed(m["step"], m.get("recovered_step")) if m.get("recovered_step") is not None
               else (0 if not m["detected"] else None)} for m in gt["matched"]]
    return {"events": events, "false": gt["false_detections"], "frames": int(summary["provenance"]["params"].get(
        "frames", len(replayed))), "replayed": int(len(replayed)), "seconds": round(seconds, 1)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--latencies", default="0,20,40,100", help="camera latencies to record (ms)")
    ap.add_argument("--learn-latency", type=float, default=40.0, help="the log the schema is learned from (ms)")
    ap.add_argument("--duration-s", type=float, default=20.0)
    ap.add_argument("--exposure-ms", type=float, default=8.0)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--detect-noise-mm", type=float, default=5.0, help="fast-mode noise of the blocked-joint logs")
    ap.add_argument("--skip-detect", action="store_true")
    ap.add_argument("--only-detect", action="store_true", help="part 4 alone")
    ap.add_argument("--detect-fps", type=float, default=10.0, help="the continuous blocked-joint log's frame rate")
    ap.add_argument("--detect-duration-s", type=float, default=2600.0,
                    help="the continuous blocked-joint log's length: the scenario's 400 targets (about 6 s each)")
    ap.add_argument("--test", default="cusum", choices=["cusum", "window"], help="pipeline detect --test")
    ap.add_argument("--log", type=Path, default=None,
                    help="a continuous rendered log recorded with --learn-latency instead of recording one")
    ap.add_argument("--json", type=Path, default=None, help="Write the result (benchmark contract) here.")
    args = ap.parse_args()
    rows: list[list[Any]] = []
    figures: dict[str, Any] = {}
    notes: list[str] = []
    with tempfile.TemporaryDirectory() as tmp_s:
        tmp = Path(tmp_s)
        if not args.only_detect:
            parts_1_to_3(args, tmp, rows, figures, notes)
        if not args.skip_detect:
            part_4(args, tmp, rows, figures, notes)
    if not args.only_detect:
        notes.append("rendered logs: sturm6 at 640x480 (--width 640 --height 480), TinyRenderer; blur = the mean of two "
                     "renders across the exposure")
    if args.json:
        name, title = (("continuous_detect", "Continuous motion: a blocked joint while the arm never stops, against "
                        "stop-and-go") if args.only_detect else
                       ("continuous", "Continuous motion and a late camera: latency estimated from the data, "
                        "prediction and detection"))
        write_benchmark(args.json, name=name, title=title, script="benchmarks/bench_continuous.py",
                        columns=["case", "measured", "error / ratio", "target"], rows=rows, notes=notes,
                        figures=figures, argv=_without_log(sys.argv[1:]))


def parts_1_to_3(args: argparse.Namespace, tmp: Path, rows: list[list[Any]], figures: dict[str, Any],
                 notes: list[str]) -> None:
    print(f"1. latency estimated from rendered continuous sturm6 logs ({args.duration_s:g} s, 30 fps, exposure "
          f"{args.exposure_ms:g} ms, seed {args.seed}), pipeline extract with no hint  [target: within 5 ms]")
    logs: dict[float, Path] = {}
    base = tmp / f"moving-{args.learn_latency:g}.mcap"
    if args.log is not None:
        base, wall = args.log, float("nan")
    else:
        wall = record(base, *CAMERA, "--motion", "continuous", "--duration-s", str(args.duration_s), "--fps", "30",
                      "--camera-latency-ms", str(args.learn_latency), "--exposure-ms", str(args.exposure_ms),
                      "--seed", str(args.seed))
    figures["record_s"] = None if args.log is not None else round(wall, 1)
    for ms in (float(v) for v in args.latencies.split(",")):
        log = base
        if ms != args.learn_latency:  # the same frames, stamped later or earlier
            log = tmp / f"moving-{ms:g}.mcap"
            restamp(base, log, int(round((ms - args.learn_latency) * 1e6)))
        logs[ms] = log
        t0 = time.perf_counter()
        s = extract(log).summary
        dt = time.perf_counter() - t0
        est = s.camera_latency_s * 1e3
        e = s.error_vs_ground_truth
        assert e is not None
        seen = float(np.mean(list(s.detection_rate.values())))
        print(f"  true {ms:5.1f} ms  estimated {est:6.1f} ms  (error {est - ms:+.1f} ms; {s.steps} frames, parts "
              f"posed in {seen:.0%} of them, translation vs ground truth median {e.translation_mm.median:.1f} / "
              f"p95 {e.translation_mm.p95:.1f} mm; extracted in {dt:.0f} s)", flush=True)
        rows.append([f"latency {ms:g} ms", f"estimated {est:.1f} ms", f"{est - ms:+.1f} ms", "within 5 ms"])
        figures[f"latency_{ms:g}ms.estimated_ms"] = round(est, 2)
        figures[f"latency_{ms:g}ms.error_ms"] = round(est - ms, 2)
    recorded = "recorded beforehand (--log)" if args.log is not None else f"recorded in {wall:.0f} s"
    notes.append(f"one rendered recording ({args.learn_latency:g} ms latency, {recorded}); the "
                 "other latencies are the same frames restamped (the recorder renders the same frames whatever "
                 "the latency; only the stamps of frames, camera info and ground truth move)")

    print(f"2. schema fitted on the first 80 % of the {args.learn_latency:g} ms log, end-effector on the rest  "
          "[target: ratio <= 1.0]")
    learn_log = logs.get(args.learn_latency)
    if learn_log is not None:
        for label, given in (("latency estimated", None), ("paired at the stamp (previous release)", 0.0)):
            work = tmp / f"learn-{given}"
            work.mkdir()
            r = held_out_prediction(learn_log, work, given)
            print(f"  {label:40s} {r['end_effector']}: predicted {r['pred_mm']:.1f} mm, camera {r['obs_mm']:.1f} mm, "
                  f"ratio {r['ratio']:.2f} (fit on {r['first']} frames, {r['test']} held out)", flush=True)
            rows.append([f"prediction, {label}", f"{r['pred_mm']:.1f} / {r['obs_mm']:.1f} mm",
                         f"ratio {r['ratio']:.2f}", "ratio <= 1.0"])
            figures[f"prediction.{'estimated' if given is None else 'at_stamp'}.ratio"] = round(r["ratio"], 3)

    print("3. a stop-and-go rendered log (--motion teleport, 60 steps): latency and pairing")
    still = tmp / "still.mcap"
    record(still, *CAMERA, "--motion", "teleport", "--steps", "60", "--seed", str(args.seed))
    s_still = extract(still)
    commands = {m.log_time_ns: list(m.message.position) for m in L.LogReader(still).messages([C.TOPIC_COMMAND])}
    joints = s_still.summary.joints
    acts = s_still.actions
    same = all(commands[t] == [acts.column(j)[i].as_py() for j in joints]
               for i, t in enumerate(acts.column("t_ns").to_pylist()))
    lat = s_still.summary.camera_latency
    print(f"  latency {s_still.summary.camera_latency_s * 1e3:.1f} ms ({lat.method if lat else '-'}: "
          f"{lat.note if lat else ''}); every action is its frame's own command: {same}")
    rows.append(["stop-and-go log", f"latency {s_still.summary.camera_latency_s * 1e3:.1f} ms",
                 f"actions = the frames' commands: {same}", "0, unchanged"])
    figures["stop_and_go.latency_ms"] = s_still.summary.camera_latency_s * 1e3
    figures["stop_and_go.actions_unchanged"] = same



def part_4(args: argparse.Namespace, tmp: Path, rows: list[list[Any]], figures: dict[str, Any],
           notes: list[str]) -> None:
    print(f"4. blocked joint (blocked-joint scenario: 100 targets a block), fast mode {args.detect_noise_mm:g} mm / 2 "
          f"deg: continuous at {args.detect_fps:g} fps with a 40 ms latency against stop-and-go, the same scenario  "
          "[target: delay <= 1.5x]", flush=True)
    moving = tmp / "blocked-moving.mcap"
    noise = ["--observe", "synthetic", "--noise-mm", str(args.detect_noise_mm), "--noise-deg", "2"]
    wall_m = record(moving, "--scenario", "blocked-joint", "--motion", "continuous", "--duration-s",
                    str(args.detect_duration_s), "--fps", str(args.detect_fps), "--rate-hz", str(5 * args.detect_fps),
                    "--camera-latency-ms", "40", "--seed", str(args.seed), *noise)
    still = tmp / "blocked-still.mcap"
    wall_s = record(still, "--scenario", "blocked-joint", "--motion", "teleport", "--steps", "400", "--seed",
                    str(args.seed), *noise)
    result = {}
    for label, path in (("continuous", moving), ("stop-and-go", still)):
        work = tmp / f"detect-{label}"
        work.mkdir()
        result[label] = d = detect(path, work, args.test)
        for e in d["events"]:
            what = f"{e['action']}{' (repeat)' if e['repeat'] else ''} at {e['step']}"
            frames = (f" ({e['delay_frames']} / {e['recovery_frames']} frames)" if label == "continuous" else "")
            print(f"  {label:12s} {what:22s} detected {e['detected']}: delay {e['delay']}, recovery {e['recovery']} "
                  f"replayed steps{frames}", flush=True)
        print(f"  {label:12s} {d['replayed']} of {d['frames']} frames replayed, {d['false']} false detection(s), "
              f"detect took {d['seconds']:.0f} s", flush=True)
    figures["blocked.continuous"] = result["continuous"]
    figures["blocked.stop_and_go"] = result["stop-and-go"]
    # the scenario's events are 100 targets apart: the continuous log's frames per target of motion
    ev = result["continuous"]["events"]
    per_target = (ev[-1]["step"] - ev[0]["step"]) / (100.0 * (len(ev) - 1))
    figures["blocked.continuous.frames_per_target"] = round(per_target, 2)
    print(f"  continuous   {per_target:.1f} frames a target of motion (the scenario's events are 100 targets apart)")
    for k, name in enumerate(("fault", "repair", "repeat")):
        m, st = result["continuous"]["events"][k], result["stop-and-go"]["events"][k]
        # a stop-and-go step is one target of motion; a continuous log's delay in targets is its frames'
        targets = None if m["delay_frames"] is None else m["delay_frames"] / per_target
        ratio = None if targets is None or st["delay"] is None else targets / max(st["delay"], 1)
        recovered = None if m["recovery_frames"] is None else m["recovery_frames"] / per_target
        rows.append([f"blocked joint, {name}: continuous vs stop-and-go",
                     f"delay {'-' if targets is None else f'{targets:.2f}'} vs {st['delay']} targets of motion, "
                     f"recovery {'-' if recovered is None else f'{recovered:.2f}'} vs {st['recovery']} (continuous: "
                     f"{m['delay_frames']} / {m['recovery_frames']} frames, {m['delay']} / {m['recovery']} replayed "
                     "steps)", "-" if ratio is None else f"{ratio:.2f}x", "<= 1.5x"])
        figures[f"blocked.{name}.delay_ratio"] = ratio
        figures[f"blocked.{name}.continuous_delay_targets"] = None if targets is None else round(targets, 3)
    notes.append(f"blocked joint: pipeline detect --theta auto --test {args.test}; fast mode (ground truth + "
                 f"{args.detect_noise_mm:g} mm / 2 deg noise); the continuous log {args.detect_duration_s:g} s at "
                 f"{args.detect_fps:g} fps ({result['continuous']['frames']} frames, recorded in {wall_m:.0f} s), its "
                 f"frames stamped 40 ms late and replayed one each time the commands moved 5 % of a joint's span "
                 f"({result['continuous']['replayed']} replayed); the stop-and-go log 400 steps (recorded in "
                 f"{wall_s:.0f} s); delays and recoveries in targets of motion: a stop-and-go step is one, a "
                 f"continuous log passes one every {per_target:.1f} frames here (its events are 100 targets apart); "
                 "the ratio of delays is continuous / stop-and-go, the latter at least 1")


def _without_log(argv: list[str]) -> list[str]:
    """The arguments less ``--log PATH`` (a log recorded beforehand is recorded by the command itself)."""
    out = list(argv)
    if "--log" in out:
        k = out.index("--log")
        del out[k:k + 2]
    return [a for a in out if not a.startswith("--log=")]


if __name__ == "__main__":
    main()
