"""Every stage killed (SIGKILL) while it replaces an earlier run's outputs leaves the old set or the
new set, never a mix; the temporaries a killed run left are gone after the next run.

Each stage runs in a forked child (`tests.pipeline.io.kills`) that kills itself just before its
k-th call that changes the file system (every one of them for stages that make few, several spread
over the run for the others), and is also killed from outside at moments of its work. After each
kill the output must be one of the two complete sets; the next attempt replaces it with the other.
"""
from __future__ import annotations

import shutil
import time
from collections.abc import Sequence
from pathlib import Path

import pytest

from tests.helpers import record_log, run_main
from tests.pipeline.io.kills import clear_leftovers, describe, leftovers, run_forked, set_signature

ROOT = Path(__file__).resolve().parents[3]
MEASUREMENTS = ROOT / "tests" / "data" / "kinematic_calibration" / "measurements.yaml"
POSITIONER = ROOT / "benchmarks" / "data" / "positioner.urdf"


@pytest.fixture(scope="module")
def chain(tmp_path_factory: pytest.TempPathFactory, small_log: Path) -> dict[str, Path]:
    """Two short sturm4 logs through extract, fit, select and detect (a shared, read-only chain)."""
    d = tmp_path_factory.mktemp("kill-chain")
    out = {"sturm6": small_log}
    for name, seed in (("a", 3), ("b", 4)):
        log = d / f"{name}.mcap"
        record_log(log, arm="sturm4", steps=60, seed=seed, noise_mm=3.0, noise_deg=1.0, teleport=True)
        steps = [["extract", str(log), "-o", str(d / f"x{name}")], ["fit", str(d / f"x{name}"), "-o", str(d / f"f{name}")],
                 ["select", str(d / f"f{name}")],
                 ["detect", str(d / f"x{name}"), "-o", str(d / f"d{name}"), "--initial", str(d / f"f{name}"),
                  "--no-report"]]
        for argv in steps:
            r = run_main(argv)
            assert r.exit_code == 0, (argv, r.output)
        out.update({name: log, f"x{name}": d / f"x{name}", f"f{name}": d / f"f{name}", f"d{name}": d / f"d{name}"})
    out["dir"] = d
    return out


def _moments(n: int, most: int = 8) -> list[int]:
    """Which mutating calls to die before: all of them when few, else spread, always the last ones."""
    if n <= most:
        return list(range(1, n + 1))
    step = n / (most - 2)
    return sorted({1, *(int(k * step) for k in range(1, most - 2)), n - 1, n})


def kill_sweep(target: Path, runs: dict[str, Sequence[str]], *, timed: Sequence[float] = (0.3, 0.7),
               most: int = 8) -> set[str]:
    """Kill the runs of `runs` (two ways to make `target`'s set) at several moments, each replacing the
    other's set; assert each leaves one whole set. Returns which outcomes were seen."""
    names = list(runs)
    sets: dict[str, dict[str, str]] = {}
    calls: dict[str, int] = {}
    seconds: dict[str, float] = {}
    for name in (names[0], names[1], names[0]):  # each in full, replacing the other: its set, calls, duration
        t0 = time.monotonic()
        code, n = run_forked(runs[name])
        seconds[name] = time.monotonic() - t0
        assert code == 0, (name, code)
        sig = set_signature(target)
        assert sig is not None
        sets[name], calls[name] = sig, n
    assert sets[names[0]] != sets[names[1]], "the two runs must make different sets"
    current = names[0]
    seen: set[str] = set()
    plan: list[tuple[str, tuple[str, float]]] = [(other, ("call", k)) for other in names
                                                 for k in _moments(calls[other], most)]
    plan += [(other, ("time", f)) for other in names for f in timed]
    for other, (how, when) in plan:
        if other == current:  # replace the other set: make it first
            run_forked(runs[names[0] if other == names[1] else names[1]])
            current = describe(set_signature(target), sets)
            assert current in sets, current
        clear_leftovers(target)  # the calls counted from a clean start (a run first removes what kills left)
        if how == "call":
            code, _ = run_forked(runs[other], kill_at=int(when))
        else:
            code, _ = run_forked(runs[other], kill_after_s=float(when) * seconds[other])
        now = describe(set_signature(target), sets)
        assert now in sets, f"{' '.join(runs[other])} killed at {how} {when}: {now}"
        seen.add("killed" if code == -9 else "finished")
        seen.add("old" if now != other else "new")  # new: killed after its commit, or it had finished
        current = now
    last = names[0] if current == names[1] else names[1]
    run_forked(runs[current], kill_at=calls[current] // 2)  # leaves its temporaries
    assert run_forked(runs[last])[0] == 0  # a run after the kills: its set, and it removes what they left
    assert describe(set_signature(target), sets) == last
    assert leftovers(target) == [], leftovers(target)
    return seen


@pytest.mark.slow
def test_fit_killed(chain: dict[str, Path], tmp_path: Path) -> None:
    target = tmp_path / "fit"
    seen = kill_sweep(target, {x: ["fit", str(chain[x]), "-o", str(target), "--force"] for x in ("xa", "xb")})
    assert {"killed", "old", "new"} <= seen


@pytest.mark.slow
def test_select_killed(chain: dict[str, Path], tmp_path: Path) -> None:
    target = tmp_path / "fit"
    shutil.copytree(chain["fa"], target)
    seen = kill_sweep(target, {"hand": ["select", str(target)], "forearm": ["select", str(target), "--end-effector", "forearm"]})
    assert {"killed", "old", "new"} <= seen


@pytest.mark.slow
def test_detect_killed(chain: dict[str, Path], tmp_path: Path) -> None:
    target = tmp_path / "run"
    seen = kill_sweep(target, {x: ["detect", str(chain[x]), "-o", str(target), "--initial", str(chain["fa"]),
                                   "--no-report", "--force", "--annotations"] for x in ("xa", "xb")})
    assert {"killed", "old", "new"} <= seen


@pytest.mark.slow
def test_metrics_killed(chain: dict[str, Path], tmp_path: Path) -> None:
    target = tmp_path / "run"
    shutil.copytree(chain["da"], target)
    seen = kill_sweep(target, {f: ["metrics", str(target), "--log", str(chain["a"]), "--model", str(chain[f]),
                                   "--extracted", str(chain["xa"])] for f in ("fa", "fb")})
    assert {"killed", "old", "new"} <= seen


@pytest.mark.slow
def test_calibrate_killed(tmp_path: Path) -> None:
    target = tmp_path / "cal"
    base = ["calibrate", str(MEASUREMENTS), "--urdf", str(POSITIONER), "--part", "table=target", "-o", str(target),
            "--folds", "0", "--force"]
    seen = kill_sweep(target, {"soft_l1": base, "linear": [*base, "--loss", "linear"]}, most=6)
    assert {"killed", "old", "new"} <= seen


@pytest.mark.slow
def test_report_killed(chain: dict[str, Path], tmp_path: Path) -> None:
    target = tmp_path / "report.html"
    # one file renamed into place is the whole commit: nothing changes after it, so the new set is
    # seen only from a run that finished (the kill at twice its duration comes too late)
    seen = kill_sweep(target, {d: ["report", str(chain[d]), "-o", str(target)] for d in ("da", "db")},
                      timed=(0.5, 2.0), most=4)
    assert {"killed", "old", "new"} <= seen


@pytest.mark.slow
def test_analytic_killed(chain: dict[str, Path], tmp_path: Path) -> None:
    target = tmp_path / "analytic"
    seen = kill_sweep(target, {x: ["analytic", str(chain[x]), "-o", str(target)] for x in ("a", "sturm6")},
                      timed=(0.5, 2.0))  # one file: see test_report_killed
    assert {"killed", "old", "new"} <= seen


@pytest.mark.slow
def test_export_urdf_killed(chain: dict[str, Path], tmp_path: Path) -> None:
    target = tmp_path / "arm.urdf"
    seen = kill_sweep(target, {f: ["export-urdf", str(chain[f]), "-o", str(target), "--force"]
                               for f in ("fa", "fb")}, timed=(0.5, 2.0))  # one file: see test_report_killed
    assert {"killed", "old", "new"} <= seen


def test_an_update_carries_the_other_files_and_replaces_its_own(tmp_path: Path) -> None:
    """`replaced_directory(update=...)`: the entries it does not name are carried over (as links, the
    same files), those it names are the caller's to write, and a failure leaves the old set."""
    from pipeline.io.files import replaced_directory

    target = tmp_path / "set"
    (target / "models").mkdir(parents=True)
    (target / "models" / "m.npz").write_bytes(b"model")
    (target / "fit.json").write_text("fit")
    (target / "schema.json").write_text("old schema")
    with replaced_directory(target, update=("schema.json",)) as tmp:
        assert sorted(p.name for p in tmp.iterdir()) == ["fit.json", "models"]
        (tmp / "schema.json").write_text("new schema")
    assert (target / "schema.json").read_text() == "new schema" and (target / "models" / "m.npz").read_bytes() == b"model"
    with pytest.raises(RuntimeError), replaced_directory(target, update=("schema.json",)) as tmp:
        (tmp / "schema.json").write_text("half")
        raise RuntimeError("killed")
    assert (target / "schema.json").read_text() == "new schema"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["set"]


@pytest.mark.slow
def test_a_mixed_fit_or_schema_set_is_refused_in_one_line(chain: dict[str, Path], tmp_path: Path) -> None:
    """Sets mixed by other means (an older version's killed run, a partial copy): fit.json and
    schema.json record their files' content, and select, detect --initial and load_schema refuse a
    set whose files are missing or changed, naming them."""
    fa, fb = tmp_path / "fa", tmp_path / "fb"
    shutil.copytree(chain["fa"], fa)
    shutil.copytree(chain["fb"], fb)
    shutil.copy2(fb / "candidates.parquet", fa / "candidates.parquet")  # new candidates beside old fit.json
    r = run_main(["select", str(fa)])
    assert r.exit_code == 1 and "candidates.parquet changed" in r.output and len(r.output.splitlines()) == 1, r.output
    shutil.copytree(chain["fa"], tmp_path / "fa2")
    model = next((tmp_path / "fa2" / "models").glob("*.npz"))
    model.unlink()
    r = run_main(["detect", str(chain["xa"]), "-o", str(tmp_path / "run"), "--initial", str(tmp_path / "fa2"),
                  "--no-report"])
    if (tmp_path / "fa2" / "schema.json").read_text().count(model.name):
        assert r.exit_code == 1 and f"missing models/{model.name}" in r.output, r.output
    r = run_main(["select", str(tmp_path / "fa2")])
    assert r.exit_code == 1 and f"missing models/{model.name}" in r.output, r.output
