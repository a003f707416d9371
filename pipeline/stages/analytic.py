"""Stage `analytic`: the engineered body schema of a simulated log (`pipeline.learn.analytic`), for
comparison with learned schemas and as ``pipeline detect --initial``."""
from __future__ import annotations

from pathlib import Path

from pipeline.io import contracts as C
from pipeline.io.files import file_digest, write_document
from pipeline.io.logs import open_log
from pipeline.io.schemas import SCHEMA_FILE
from pipeline.learn.analytic import analytic_document
from pipeline.learn.schema import BodySchema


def run_analytic(log: Path, out_dir: Path) -> C.SchemaDoc:
    log = Path(log)
    doc = analytic_document(open_log(log).header())
    schema = BodySchema.from_document(doc)  # check it builds
    doc = doc.model_copy(update={
        "end_effector": schema.end_effector,
        "provenance": C.Provenance(stage="analytic", input=str(log), input_sha256=file_digest(log),
                                   params={"note": "engineered model from the log's URDF, fiducial placement and "
                                                   "camera pose"})})
    write_document(Path(out_dir) / SCHEMA_FILE, doc)
    return doc
