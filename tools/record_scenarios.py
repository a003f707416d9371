"""Record one log per scenario of params.yaml at the same time (the DVC pipeline's record stage).

    python tools/record_scenarios.py --params params.yaml -o datasets/logs -- RECORDER-OPTIONS...

runs ``recorder record RECORDER-OPTIONS --scenario S --force -o DIR/S.mcap`` for every scenario S of
the params file's ``scenarios`` list, as many at a time as there are cores (each recording is one
single-threaded process), prints what each said when it ends, and exits 1 if any failed (2 for a
usage error). The logs are the same as those recorded one after another.
"""
from __future__ import annotations

import argparse
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import yaml


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                 epilog="example: python tools/record_scenarios.py --params params.yaml "
                                        "-o datasets/logs -- --arm sturm6 --steps 400")
    ap.add_argument("--params", type=Path, required=True, help="params.yaml with a `scenarios` list")
    ap.add_argument("-o", "--out-dir", type=Path, required=True, help="directory for the logs (SCENARIO.mcap)")
    ap.add_argument("--jobs", type=int, default=os.cpu_count() or 1, help="recordings at a time (default: cores)")
    ap.add_argument("options", nargs=argparse.REMAINDER, help="after --: options for `recorder record`")
    args = ap.parse_args(argv)
    options = args.options[1:] if args.options[:1] == ["--"] else args.options
    try:
        scenarios = yaml.safe_load(args.params.read_text())["scenarios"]
    except (OSError, yaml.YAMLError, KeyError, TypeError) as exc:
        ap.error(f"{args.params}: cannot read its `scenarios` list ({exc})")
    if not isinstance(scenarios, list) or not scenarios or not all(isinstance(s, str) for s in scenarios):
        ap.error(f"{args.params}: `scenarios` must be a non-empty list of scenario names")
    if args.jobs < 1:
        ap.error(f"--jobs must be at least 1, got {args.jobs}")
    recorder = shutil.which("recorder") or str(Path(sys.executable).parent / "recorder")
    args.out_dir.mkdir(parents=True, exist_ok=True)
    queue = list(scenarios)
    running: dict[str, tuple[subprocess.Popen[str], float]] = {}
    failed = []
    while queue or running:
        while queue and len(running) < args.jobs:
            s = queue.pop(0)
            cmd = [recorder, "record", *options, "--scenario", s, "--force", "-o", str(args.out_dir / f"{s}.mcap")]
            running[s] = (subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True),
                          time.perf_counter())
        time.sleep(0.05)
        for s, (proc, t0) in list(running.items()):
            if proc.poll() is None:
                continue
            del running[s]
            out = proc.stdout.read() if proc.stdout else ""
            for line in out.splitlines():
                print(f"[{s}] {line}", file=sys.stderr)
            print(f"[{s}] {'done' if proc.returncode == 0 else f'failed (exit {proc.returncode})'} "
                  f"in {time.perf_counter() - t0:.1f} s", file=sys.stderr)
            if proc.returncode != 0:
                failed.append(s)
    if failed:
        print(f"record_scenarios: {len(failed)} of {len(scenarios)} recording(s) failed: {', '.join(failed)}",
              file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
