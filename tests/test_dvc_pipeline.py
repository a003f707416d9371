"""The DVC pipeline (dvc.yaml): it runs end to end on a fresh repository, a second run does nothing,
a changed parameter reruns only what depends on it, and every stage depends on the code it runs."""
from __future__ import annotations

import ast
import json
import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
import yaml

ROOT = Path(__file__).resolve().parents[1]
BIN = Path(sys.executable).parent
SCENARIO = "blocked-joint"

#: fast mode, one scenario, short: the blocked joint at step 100 of 200, learned from the first 100
TINY_PARAMS = {
    "scenarios": [SCENARIO],
    "record": {"arm": "sturm4", "steps": 200, "seed": 1, "observe": "synthetic", "noise-mm": 5.0, "noise-deg": 1.0,
               "dropout": 0.1, "motion": "teleport"},
    "extract": {},
    "fit": {"learn_steps": 100, "theta": "auto"},
    "select": {},
    "detect": {"d_test": 15, "theta": "auto"},
    "benchmarks": {"table1": {"run": False, "seeds": 1, "babble_seeds": 1, "mode": "synthetic"},
                   "fig15": {"run": False, "seeds": 1}, "table2": {"run": False, "runs": 1, "mode": "synthetic"}},
}


def dvc_stages() -> dict[str, dict]:
    """Stage name -> its definition (the `do` of a foreach stage)."""
    doc = yaml.safe_load((ROOT / "dvc.yaml").read_text())
    return {name: stage.get("do", stage) for name, stage in doc["stages"].items()}


def run(cmd: list[str], cwd: Path) -> subprocess.CompletedProcess[str]:
    env = dict(os.environ, PATH=f"{BIN}{os.pathsep}{os.environ.get('PATH', '')}", DVC_NO_ANALYTICS="1")
    return subprocess.run(cmd, cwd=cwd, env=env, capture_output=True, text=True, timeout=600)


def ran_stages(output: str) -> set[str]:
    return set(re.findall(r"Running stage '([^']+)'", output))


@pytest.fixture
def repo(tmp_path: Path) -> Path:
    """A fresh git + DVC repository holding the project's dvc.yaml and code, and the tiny params."""
    dvc = BIN / "dvc"
    if not dvc.exists():
        pytest.skip("dvc is not installed (pip install -e '.[workflow]')")
    for name in ("pipeline", "recorder", "benchmarks"):
        shutil.copytree(ROOT / name, tmp_path / name, ignore=shutil.ignore_patterns("__pycache__", "*.pyc"))
    (tmp_path / "tools").mkdir()
    for name in ("dvc.yaml", ".dvcignore", ".gitignore", "tools/record_scenarios.py"):
        shutil.copy(ROOT / name, tmp_path / name)
    (tmp_path / "params.yaml").write_text(yaml.safe_dump(TINY_PARAMS, sort_keys=False))
    for cmd in (["git", "init", "-q"], [str(dvc), "init", "-q"]):
        res = run(cmd, tmp_path)
        assert res.returncode == 0, res.stderr
    return tmp_path


@pytest.mark.slow
def test_repro_runs_everything_once_then_only_what_a_parameter_changes(repo: Path) -> None:
    dvc = str(BIN / "dvc")
    first = run([dvc, "repro"], repo)
    assert first.returncode == 0, first.stdout + first.stderr
    stages = {f"{name}@{SCENARIO}" if "foreach" in yaml.safe_load((ROOT / "dvc.yaml").read_text())["stages"][name]
              else name for name in dvc_stages()}
    assert ran_stages(first.stdout) == stages

    run_dir = repo / "reports" / SCENARIO
    metrics = json.loads((run_dir / "metrics.json").read_text())
    assert metrics["structure"] == {"found": True, "mismatched_pairs": 0}
    assert 0 < metrics["prediction"]["error_mm"] < 30  # about the observation noise (8 mm) on a 4-DOF arm
    assert metrics["detection"]["false_detections"] == 0
    assert 0 < metrics["detection"]["fault_100"]["delay"] <= 30
    for name in ("end_effector_error.csv", "models_held.csv"):
        lines = (run_dir / "plots" / name).read_text().splitlines()
        assert lines[0].startswith("step,") and len(lines) > 50
    # dvc plots show draws the curves as images: a page that needs nothing from the network
    page = run([dvc, "plots", "show", "-o", "plots-page"], repo)
    assert page.returncode == 0, page.stderr
    html = (repo / "plots-page" / "index.html").read_text()
    assert html.count("<img") == 2 and "<script" not in html and "://" not in html
    assert all(p.read_bytes().startswith(b"\x89PNG") for p in (repo / "plots-page" / "static").iterdir())
    skipped = json.loads((repo / "reports" / "benchmarks" / "table1.json").read_text())
    assert skipped["name"] == "table1" and skipped["rows"] == [] and "not run" in skipped["notes"][0]
    if "report" in dvc_stages():
        assert (run_dir / "report.html").is_file()
    shown = run([dvc, "metrics", "show", "--json"], repo)
    assert shown.returncode == 0, shown.stderr
    assert f"reports/{SCENARIO}/metrics.json" in shown.stdout

    second = run([dvc, "repro"], repo)
    assert second.returncode == 0, second.stderr
    assert ran_stages(second.stdout) == set() and "Data and pipelines are up to date" in second.stdout

    params = yaml.safe_load((repo / "params.yaml").read_text())
    params["detect"]["d_test"] = 12
    (repo / "params.yaml").write_text(yaml.safe_dump(params, sort_keys=False))
    third = run([dvc, "repro"], repo)
    assert third.returncode == 0, third.stderr
    downstream = {f"{s}@{SCENARIO}" for s in ("detect", "metrics", "report") if s in dvc_stages()}
    assert ran_stages(third.stdout) == downstream
    assert f"Stage 'fit@{SCENARIO}' didn't change" in third.stdout


@pytest.mark.parametrize("stage, args", [
    ("extract", ["missing.mcap"]),
    ("fit", ["missing", "-o", "models"]),
    ("select", ["missing"]),
    ("detect", ["missing.mcap"]),
])
@pytest.mark.slow
def test_unknown_key_in_a_params_block_is_a_one_line_error(tmp_path: Path, stage: str, args: list[str]) -> None:
    (tmp_path / "params.yaml").write_text(f"{stage}:\n  no_such_key: 1\n")
    res = run([str(BIN / "pipeline"), stage, *args, "--params", "params.yaml"], tmp_path)
    assert res.returncode == 1
    assert res.stderr.count("\n") == 1 and "Traceback" not in res.stderr
    assert re.match(rf"pipeline: error: params.yaml: unknown key {stage}\.no_such_key \(known: ", res.stderr)


def module_file(name: str) -> Path | None:
    """The file of a project module (``pipeline.io.logs`` -> pipeline/io/logs.py or its package's __init__)."""
    parts = name.split(".")
    for candidate in (Path(*parts).with_suffix(".py"), Path(*parts) / "__init__.py"):
        if (ROOT / candidate).is_file():
            return candidate
    return None


def module_imports(path: Path) -> set[Path]:
    """The project modules `path` imports at module level (not in functions, not for type checking),
    with the __init__ of every package on the way."""
    tree = ast.parse((ROOT / path).read_text())
    package = ".".join(path.parent.parts)
    names: set[str] = set()
    for node in tree.body:
        if isinstance(node, ast.ImportFrom):
            if node.level:
                base = ".".join(package.split(".")[: len(package.split(".")) - node.level + 1])
                module = f"{base}.{node.module}" if node.module else base
            else:
                module = node.module or ""
            if module.split(".")[0] not in ("pipeline", "recorder"):
                continue
            names.add(module)
            names.update(f"{module}.{a.name}" for a in node.names)  # `from pkg import module`
        elif isinstance(node, ast.Import):
            names.update(a.name for a in node.names if a.name.split(".")[0] in ("pipeline", "recorder"))
    out: set[Path] = set()
    for name in names:
        parts = name.split(".")
        for k in range(1, len(parts) + 1):
            f = module_file(".".join(parts[:k]))
            if f is not None:
                out.add(f)
    return out


def import_closure(module: Path) -> set[Path]:
    seen: set[Path] = set()
    todo = [module]
    while todo:
        m = todo.pop()
        if m not in seen:
            seen.add(m)
            todo.extend(module_imports(m))
    return seen


#: the modules each stage runs (its command's implementation: the stage and its CLI command)
STAGE_MODULES = {"record": ["recorder/cli.py"], "extract": ["pipeline/cli/extract.py", "pipeline/stages/extract.py"],
                 "fit": ["pipeline/cli/fit.py", "pipeline/stages/fit.py"],
                 "select": ["pipeline/cli/fit.py", "pipeline/stages/select.py"],
                 "detect": ["pipeline/cli/detect.py", "pipeline/stages/detect.py"],
                 "metrics": ["pipeline/cli/report.py", "pipeline/stages/metrics.py"],
                 "report": ["pipeline/cli/report.py", "pipeline/stages/report.py"],
                 "table1": ["benchmarks/table1_detect.py"], "fig15": ["benchmarks/fig15_prediction.py"],
                 "table2": ["benchmarks/table2_control.py"]}


@pytest.mark.slow
def test_every_stage_depends_on_the_code_it_runs() -> None:
    for name, stage in dvc_stages().items():
        deps = [d for d in stage["deps"] if d.split("/")[0] in ("pipeline", "recorder", "benchmarks")]  # the code
        for d in deps:
            assert (ROOT / d).exists(), f"dvc.yaml: stage {name} depends on {d}, which does not exist"
        needed = set().union(*(import_closure(Path(m)) for m in STAGE_MODULES[name]))
        if stage["cmd"].startswith("pipeline "):
            needed |= import_closure(Path("pipeline/cli/main.py"))
        missing = sorted(str(m) for m in needed
                         if not any(m == Path(d) or Path(d) in m.parents for d in deps))
        assert not missing, (f"dvc.yaml: stage {name} runs {', '.join(missing)} but does not depend on it; "
                             "add it to the stage's deps")
