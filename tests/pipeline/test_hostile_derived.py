"""The downstream stages on damaged or hostile derived files (issue 14, item 3): every table and
document a stage reads, broken in the ways files break (wrong types, NaN, missing columns, wrong
keys, another version, not the format at all), gives one line and exit code 1, never a traceback."""
from __future__ import annotations

import json
import shutil
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from pipeline.io.files import file_digest
from tests.helpers import record_log, run_main


@pytest.fixture(scope="module")
def run(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """A whole small pipeline run: log, extraction, candidates and schema, a detect run with its
    report and a monitor state."""
    root = tmp_path_factory.mktemp("derived")
    log = root / "babble.mcap"
    record_log(log, arm="sturm2", steps=60, seed=4, noise_mm=5.0, noise_deg=2.0, dropout=0.1, teleport=True)
    ex, models, runs, state = root / "extracted", root / "models", root / "run", root / "state"
    for args in (["extract", str(log), "-o", str(ex)], ["fit", str(ex), "-o", str(models)], ["select", str(models)],
                 ["detect", str(ex), "--initial", str(models), "-o", str(runs)],
                 ["detect", str(ex), "--learn-steps", "20", "-o", str(root / "run2"), "--state", str(state),
                  "--no-report"],
                 ["metrics", str(runs), "--log", str(log), "--model", str(models), "--extracted", str(ex)]):
        out = run_main(args)
        assert out.exit_code == 0, (args, out.stderr)
    return {"log": log, "extracted": ex, "models": models, "run": runs, "state": state, "root": root}


def _one_line_error(args: list[str], *expected: str) -> str:
    out = run_main(args)
    assert out.exit_code == 1, (args, out.stdout, out.stderr)
    assert out.stderr.startswith("pipeline: error: ") and out.stderr.count("\n") == 1, out.stderr
    assert "Traceback" not in out.stderr
    for text in expected:
        assert text in out.stderr, out.stderr
    return out.stderr


def _copy(run: dict[str, Path], what: str, tmp_path: Path) -> Path:
    dst = tmp_path / what
    shutil.copytree(run[what], dst)
    return dst


def _reseal(extracted: Path) -> None:
    """Record the tables' new digests in summary.json: a hostile set that belongs together."""
    summary = json.loads((extracted / "summary.json").read_text())
    summary["tables"] = {n: file_digest(extracted / n) for n in summary["tables"]}
    (extracted / "summary.json").write_text(json.dumps(summary))


def _edit_table(path: Path, change: Callable[[pa.Table], pa.Table]) -> None:
    pq.write_table(change(pq.read_table(path)), path)


def _set_column(name: str, values: Callable[[pa.Table], Any]) -> Callable[[pa.Table], pa.Table]:
    def change(t: pa.Table) -> pa.Table:
        return t.set_column(t.schema.get_field_index(name), name, pa.array(values(t)))
    return change


OBSERVATION_DAMAGE = {
    "tx as strings": (_set_column("tx", lambda t: [str(v) for v in t.column("tx").to_pylist()]),
                      "column tx is string, expected double"),
    "no qw column": (lambda t: t.drop(["qw"]), "lacks column(s) qw"),
    "NaN pose": (_set_column("tx", lambda t: [np.nan] + t.column("tx").to_pylist()[1:]), "is not finite"),
    "pose 1e308 m away": (_set_column("tz", lambda t: [1e308] + t.column("tz").to_pylist()[1:]),
                          "m from the camera"),
    "zero quaternion": (lambda t: _set_column("qw", lambda t: [0.0] + t.column("qw").to_pylist()[1:])(
        _set_column("qx", lambda t: [0.0] + t.column("qx").to_pylist()[1:])(
            _set_column("qy", lambda t: [0.0] + t.column("qy").to_pylist()[1:])(
                _set_column("qz", lambda t: [0.0] + t.column("qz").to_pylist()[1:])(t)))), "zero or non-unit quaternion"),
    "unknown step": (_set_column("step", lambda t: [10_000] + t.column("step").to_pylist()[1:]),
                     "has no row in the actions table"),
}


@pytest.mark.parametrize("damage", list(OBSERVATION_DAMAGE))
def test_observations_table(run: dict[str, Path], tmp_path: Path, damage: str) -> None:
    change, message = OBSERVATION_DAMAGE[damage]
    ex = _copy(run, "extracted", tmp_path)
    _edit_table(ex / "observations.parquet", change)
    first = _one_line_error(["fit", str(ex), "-o", str(tmp_path / "m")])
    assert "do(es) not belong to its summary.json" in first or message in first  # a type is checked first
    _reseal(ex)
    _one_line_error(["fit", str(ex), "-o", str(tmp_path / "m")], message)
    _one_line_error(["detect", str(ex), "--initial", str(run["models"]), "-o", str(tmp_path / "r"), "--no-report"],
                    message)


ACTION_DAMAGE = {
    "NaN action": (lambda t: _set_column(t.column_names[2], lambda t: [np.nan] + t.column(2).to_pylist()[1:])(t),
                   "is not finite"),
    "action as strings": (lambda t: _set_column(t.column_names[2], lambda t: [str(v) for v in t.column(2).to_pylist()])(t),
                          "is string, expected double"),
    "repeated step": (_set_column("step", lambda t: [0, 0] + t.column("step").to_pylist()[2:]), "repeated steps"),
    "no joint column": (lambda t: t.select(["step", "t_ns"]), "has no joint columns"),
    "no t_ns": (lambda t: t.drop(["t_ns"]), "lacks column(s) t_ns"),
}


@pytest.mark.parametrize("damage", list(ACTION_DAMAGE))
def test_actions_table(run: dict[str, Path], tmp_path: Path, damage: str) -> None:
    change, message = ACTION_DAMAGE[damage]
    ex = _copy(run, "extracted", tmp_path)
    _edit_table(ex / "actions.parquet", change)
    _reseal(ex)
    _one_line_error(["fit", str(ex), "-o", str(tmp_path / "m")], message)


@pytest.mark.parametrize("content,message", [
    (b"[]", "is not a extraction summary"), (b"{}", "no key 'provenance'"), (b"\x00\xff\x89PNG", "not a UTF-8 text"),
    (b'{"format": "bodyschema.extract", "format_version": 9}', "format_version is 9"),
    (b"{\"provenance\": ", "is not valid JSON"),
])
def test_extraction_summary(run: dict[str, Path], tmp_path: Path, content: bytes, message: str) -> None:
    """Was: a summary.json that is [] gave AttributeError."""
    ex = _copy(run, "extracted", tmp_path)
    (ex / "summary.json").write_bytes(content)
    _one_line_error(["fit", str(ex), "-o", str(tmp_path / "m")], message)
    _one_line_error(["detect", str(ex), "--initial", str(run["models"]), "-o", str(tmp_path / "r")], message)


def _fit_json(change: Callable[[dict[str, Any]], Any]) -> Callable[[Path], None]:
    def edit(models: Path) -> None:
        doc = json.loads((models / "fit.json").read_text())
        (models / "fit.json").write_text(json.dumps(change(doc)))
    return edit


def _candidates(change: Callable[[pa.Table], pa.Table], *, reseal: bool = True) -> Callable[[Path], None]:
    """A change of candidates.parquet; `reseal`: its new digest recorded in fit.json (a hostile set
    that belongs together, so that what is checked is the table's content)."""
    def edit(models: Path) -> None:
        _edit_table(models / "candidates.parquet", change)
        if reseal:
            from pipeline.io.schemas import content_digest

            doc = json.loads((models / "fit.json").read_text())
            doc["files"]["candidates.parquet"] = content_digest(models / "candidates.parquet")
            (models / "fit.json").write_text(json.dumps(doc))
    return edit


MODEL_DAMAGE: dict[str, tuple[Callable[[Path], None], str]] = {
    "fit.json cut": (lambda m: (m / "fit.json").write_text((m / "fit.json").read_text()[:100]), "is not valid JSON"),
    "fit.json without parts": (_fit_json(lambda d: {k: v for k, v in d.items() if k != "parts"}), "no key 'parts'"),
    "fit.json zero threshold": (_fit_json(lambda d: {**d, "theta_r_rad": 0.0}), "theta_r_rad"),
    "fit.json a list": (_fit_json(lambda d: [d]), "is not a fit summary"),
    "fit.json another version": (_fit_json(lambda d: {**d, "format_version": 3}), "format_version is 3"),
    "candidates: errors as strings": (_candidates(_set_column("error_t", lambda t: ["x"] * t.num_rows)),
                                      "column error_t is string, expected double"),
    "candidates: no valid column": (_candidates(lambda t: t.drop(["valid"])), "lacks column(s) valid"),
    "candidates: a model outside": (_candidates(_set_column("model_file", lambda t: ["../../x.npz"] * t.num_rows)),
                                    "must be a relative path inside the directory"),
    "candidates: NaN but valid": (_candidates(_set_column("error_t", lambda t: [np.nan] * t.num_rows)),
                                  "is valid but its errors are not finite"),
    "candidates: an index past its batch": (_candidates(_set_column("model_index", lambda t: pa.array(
        [10_000] * t.num_rows, pa.int32()))), "model 10000 of models/"),
    "models: not a zip": (lambda m: [p.write_bytes(b"PK\x03\x04junk") for p in (m / "models").glob("*.npz")],
                          "is not a model file written by `pipeline fit`"),
    "candidates from another fit": (_candidates(lambda t: t.slice(1), reseal=False),
                                    "candidates.parquet changed since `pipeline fit` wrote its fit.json"),
}


@pytest.mark.parametrize("damage", list(MODEL_DAMAGE))
def test_fit_directory(run: dict[str, Path], tmp_path: Path, damage: str) -> None:
    """Was: a malformed fit.json gave a traceback."""
    change, message = MODEL_DAMAGE[damage]
    models = _copy(run, "models", tmp_path)
    change(models)
    _one_line_error(["select", str(models)], message)


def _schema(change: Callable[[dict[str, Any]], Any]) -> Callable[[Path], None]:
    def edit(models: Path) -> None:
        doc = json.loads((models / "schema.json").read_text())
        (models / "schema.json").write_text(json.dumps(change(doc)))
    return edit


def _first_learned_edge(doc: dict[str, Any], **model: Any) -> dict[str, Any]:
    edges = [dict(e) for e in doc["edges"]]
    k = next(i for i, e in enumerate(edges) if e["model"].get("file"))
    edges[k] = {**edges[k], "model": {**edges[k]["model"], **model}}
    return {**doc, "edges": edges}


SCHEMA_DAMAGE: dict[str, tuple[Callable[[Path], None], str]] = {
    "model file outside": (_schema(lambda d: _first_learned_edge(d, file="../../../etc/x.npz")),
                           "must be a relative path inside the directory"),
    "absolute model file": (_schema(lambda d: _first_learned_edge(d, file="/etc/passwd")),
                            "must be a relative path inside the directory"),
    "negative index": (_schema(lambda d: _first_learned_edge(d, index=-1)), "greater than or equal to 0"),
    "an unknown key": (_schema(lambda d: {**d, "colour": "red"}), "colour"),
    "edges as a dict": (_schema(lambda d: {**d, "edges": {"a": 1}}), "edges"),
    "an edge from nowhere": (_schema(lambda d: {**d, "edges": [{**d["edges"][-1], "parent": "nowhere"}]}),
                             "does not hang from the root"),
    "a cycle": (_schema(lambda d: {**d, "edges": [{**d["edges"][-1], "parent": d["edges"][-1]["child"]}]}),
                "do not form a tree"),
}


@pytest.mark.parametrize("damage", list(SCHEMA_DAMAGE))
def test_schema_directory(run: dict[str, Path], tmp_path: Path, damage: str) -> None:
    change, message = SCHEMA_DAMAGE[damage]
    models = _copy(run, "models", tmp_path)
    change(models)
    _one_line_error(["detect", str(run["extracted"]), "--initial", str(models), "-o", str(tmp_path / "r")], message)
    _one_line_error(["control", str(models), "--target", "0.1", "0.1", "1.0"], message)


def test_schema_model_file_symlinked_outside_is_refused_and_nothing_is_read(run: dict[str, Path],
                                                                            tmp_path: Path) -> None:
    models = _copy(run, "models", tmp_path)
    # every model file (the candidates' and the refined ones) is a link to a valid file outside
    for k, path in enumerate(sorted(models.rglob("*.npz"))):
        outside = tmp_path / f"outside_{k}.npz"
        shutil.move(str(path), outside)
        path.symlink_to(outside)
    # the file outside is a valid model: had it been read, the command would have succeeded
    _one_line_error(["control", str(models), "--target", "0.1", "0.1", "1.0"], "lies outside the directory")
    _one_line_error(["select", str(models)], "lies outside the directory")


@pytest.mark.parametrize("change,message", [
    (lambda s: (s / "monitor.json").write_text(json.dumps({**json.loads((s / "monitor.json").read_text()),
                                                           "format_version": 7})), "format_version is 7"),
    (lambda s: (s / "monitor.json").write_text(json.dumps({"format": "bodyschema.schema"})), "is not a monitor state"),
    (lambda s: (s / "monitor.npz").write_bytes(b"not an npz"), "is not the array file of a monitor state"),
    (lambda s: (s / "monitor.npz").unlink(), "has no monitor.npz"),
])
def test_monitor_state(run: dict[str, Path], tmp_path: Path, change, message: str) -> None:  # type: ignore[no-untyped-def]
    state = _copy(run, "state", tmp_path)
    change(state)
    _one_line_error(["detect", str(run["extracted"]), "--state", str(state), "-o", str(tmp_path / "r")], message)


RUN_DAMAGE: dict[str, tuple[Callable[[Path], None], str]] = {
    "summary.json a list": (lambda r: (r / "summary.json").write_text("[]"), "is not a detect run summary"),
    "events.json wrong key": (lambda r: (r / "events.json").write_text(json.dumps(
        {**json.loads((r / "events.json").read_text()), "evnts": []})), "evnts"),
    "trees.json cut": (lambda r: (r / "trees.json").write_text((r / "trees.json").read_text()[:50]), "not valid JSON"),
    "timeline wrong type": (lambda r: _edit_table(r / "timeline.parquet", _set_column(
        "tree_valid", lambda t: ["yes"] * t.num_rows)), "column tree_valid is string, expected bool"),
    "timeline not parquet": (lambda r: (r / "timeline.parquet").write_bytes(b"PAR1junkPAR1"),
                             "is not a readable Parquet table"),
}


@pytest.mark.parametrize("damage", list(RUN_DAMAGE))
def test_detect_run_directory(run: dict[str, Path], tmp_path: Path, damage: str) -> None:
    change, message = RUN_DAMAGE[damage]
    runs = _copy(run, "run", tmp_path)
    change(runs)
    _one_line_error(["report", str(runs), "-o", str(tmp_path / "report.html")], message)
    if damage.startswith(("events", "timeline")):  # what metrics reads
        _one_line_error(["metrics", str(runs), "--log", str(run["log"]), "--model", str(run["models"]),
                         "--extracted", str(run["extracted"]), "-o", str(tmp_path / "metrics.json")], message)
    assert not (tmp_path / "report.html").exists() and not (tmp_path / "metrics.json").exists()


def test_metrics_with_a_log_of_another_arm(run: dict[str, Path], tmp_path: Path) -> None:
    """Was: a log/model mismatch in metrics gave KeyError."""
    other = tmp_path / "other.mcap"
    record_log(other, arm="sturm4", steps=12, seed=1, teleport=True)
    _one_line_error(["metrics", str(run["run"]), "--log", str(other), "--model", str(run["models"]), "--extracted",
                     str(run["extracted"]), "-o", str(tmp_path / "m.json")], str(other))


def test_analytic_with_a_urdf_attachment_that_is_not_xml(run: dict[str, Path], tmp_path: Path) -> None:
    """Was: a URDF attachment that is not XML gave ParseError in analytic."""
    from pipeline.io import contracts as C
    from tests.pipeline.io.surgery import rewrite_log

    bad = tmp_path / "bad-urdf.mcap"
    rewrite_log(run["log"], bad, lambda topic, msg, t: msg, attachments={C.ATTACHMENT_URDF: b"<robot><link"})
    _one_line_error(["analytic", str(bad), "-o", str(tmp_path / "a")], "robot.urdf")


@pytest.mark.parametrize("content,message", [
    (b"extract:\n  settle_ms: abc\n", "extract.settle_ms"), (b"\x89PNG\r\n\x1a\n\x00\xff", "is not a text (YAML) file"),
    (b"detect:\n  d_test: ten\n", "detect.d_test"), (b"fit:\n  min_samples: abc\n", "min_samples: expected an integer"),
    (b"fit:\n  theta_t: .nan\n", "not finite"), (b"detect:\n  speculate: 3\n", "speculate"),
])
def test_parameter_values_of_the_wrong_type(run: dict[str, Path], tmp_path: Path, content: bytes,
                                            message: str) -> None:
    """Was: TypeError/ValueError/UnicodeDecodeError for `settle_ms: abc`, `d_test: ten`, a binary file."""
    params = tmp_path / "params.yaml"
    params.write_bytes(content)
    stage = content.split(b":")[0].decode(errors="replace")
    args = {"extract": ["extract", str(run["log"]), "-o", str(tmp_path / "x")],
            "detect": ["detect", str(run["extracted"]), "--initial", str(run["models"]), "-o", str(tmp_path / "r")],
            "fit": ["fit", str(run["extracted"]), "-o", str(tmp_path / "m")]}.get(stage, ["extract", str(run["log"]),
                                                                                         "-o", str(tmp_path / "x")])
    _one_line_error([*args, "--params", str(params)], message)


def test_nan_options_are_usage_errors(run: dict[str, Path], tmp_path: Path) -> None:
    for args in (["fit", str(run["extracted"]), "-o", str(tmp_path / "m"), "--theta-t", "nan"],
                 ["extract", str(run["log"]), "-o", str(tmp_path / "x"), "--settle-ms", "inf"],
                 ["detect", str(run["extracted"]), "-o", str(tmp_path / "r"), "--trim", "nan"]):
        out = run_main(args)
        assert out.exit_code == 2 and "is not finite" in out.stderr, out.stderr
