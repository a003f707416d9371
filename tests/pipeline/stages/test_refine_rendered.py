"""Whole-tree refinement on a rendered log: the refined schema predicts the held-out steps closer to
the ground truth than the pairwise fits it started from."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from pipeline.io import contracts as C
from pipeline.io.extracted import read_extracted
from pipeline.io.logs import open_log
from pipeline.io.schemas import load_schema
from pipeline.learn.candidates import FitParams
from pipeline.learn.dataset import split_steps
from pipeline.stages.extract import run_extract
from pipeline.stages.fit import run_fit
from pipeline.stages.select import SelectParams, run_select
from pipeline.transforms import poses_from_tf
from recorder.babble import ObserveMode
from tests.helpers import record_log


@pytest.mark.sim
def test_refinement_lowers_the_held_out_error_on_a_rendered_log(tmp_path: Path) -> None:
    log = tmp_path / "log.mcap"
    record_log(log, arm="sturm4", steps=120, seed=2, observe=ObserveMode.CAMERA, teleport=True)
    run_extract(log, tmp_path / "ex")
    run_fit(tmp_path / "ex", tmp_path / "m", FitParams(theta_auto=True, kinds="kinematic"))
    ds, _ = read_extracted(tmp_path / "ex")
    truth = [poses_from_tf(m.message) for m in open_log(log).messages([C.TOPIC_GROUND_TRUTH])]
    test = np.flatnonzero(split_steps(len(ds.steps), 5))

    def held_out_error(refine: bool) -> float:
        doc = run_select(tmp_path / "m", SelectParams(refine=refine))
        schema = load_schema(tmp_path / "m")
        parts = [p for p in schema.parts if p != schema.root]
        pred = schema.predict(ds.actions[test], parts)
        errors = [np.linalg.norm(pred[p][j, :3, 3] - truth[i][p][:3, 3]) for p in parts for j, i in enumerate(test)]
        if refine:
            assert doc.refinement is not None and doc.refinement.n_parameters > 0
            assert all(e.model.kind == "kinematic" and e.refined is not None for e in doc.edges)
        return float(np.median(errors))

    plain, refined = held_out_error(False), held_out_error(True)
    assert refined < plain, (refined, plain)
