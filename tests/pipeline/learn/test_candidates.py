"""Candidate local models: the held-out statistic (pipeline.learn.candidates)."""
from __future__ import annotations

import numpy as np
import pytest


def test_the_robust_statistic_leaves_out_a_gross_error_of_few_samples() -> None:
    from pipeline.learn.candidates import MEAN_NORM_PER_RMS, TRIMMED_NORM_PER_RMS, summarise

    scale = MEAN_NORM_PER_RMS / TRIMMED_NORM_PER_RMS
    # nine held-out errors of 4 mm and one marker flip of 190 mm: the flip is the largest tenth, rounded
    errors = np.array([[0.004] * 8 + [0.19]])
    robust = summarise(errors, errors, errors, robust=True)
    assert robust.translation[0] == pytest.approx(0.004 * scale)
    plain = summarise(errors, errors, errors, robust=False)
    assert plain.translation[0] == pytest.approx((8 * 0.004 + 0.19) / 9)
    # four samples: nothing is left out
    few = np.array([[0.004] * 3 + [0.19]])
    assert summarise(few, few, few, robust=True).translation[0] == pytest.approx((3 * 0.004 + 0.19) / 4 * scale)


def test_no_chain_for_a_pair_of_two_weak_parts(tmp_path) -> None:  # type: ignore[no-untyped-def]
    # on noisy data every part can be weakly explained; a chain per pair would be 28 searches on
    # sturm6: only the observer's pairs get one, and the others reach the parts through them
    from pipeline.learn.candidates import FitParams, _long_chains
    from pipeline.learn.dataset import dataset_from_tables
    from pipeline.stages.extract import extract
    from tests.helpers import record_log

    log = tmp_path / "noisy.mcap"
    record_log(log, arm="sturm4", steps=60, seed=2, noise_mm=25.0, noise_deg=8.0, teleport=True)
    r = extract(log)
    ds = dataset_from_tables(r.observations, r.actions, r.summary.parts)
    n = len(ds.parts)
    pairs = np.array([(a, b) for a in range(n) for b in range(a + 1, n)], dtype=np.intp)
    chains = _long_chains(ds, pairs, np.arange(len(ds.steps)), ds.joints, FitParams(max_complexity=1),
                          set(ds.parts[1:]))
    owners = [int(k) for o in chains.values() for k in o]
    assert owners and all(0 in pairs[k] for k in owners)
