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
