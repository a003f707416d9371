"""The dominance rule of `fit_candidates`: a valid candidate that a valid candidate of the same pair
with one more action beats clearly is not valid (it misses a joint)."""
from __future__ import annotations

import math

from pipeline.learn.candidates import _dominated


def _row(actions: tuple[str, ...], t_mm: float, r_deg: float, n_test: int = 16) -> dict[str, object]:
    return {"part_a": "a", "part_b": "b", "actions": actions, "valid": True, "n_test": n_test,
            "error_t": t_mm / 1e3, "error_r": math.radians(r_deg)}


def _judge(*rows: dict[str, object]) -> list[bool]:
    rows_ = list(rows)
    _dominated(rows_, 0.150, math.radians(45.0), 1.5, 4)  # type: ignore[arg-type]
    return [bool(r["valid"]) for r in rows_]


def test_a_joint_seen_in_rotation_alone_makes_the_simpler_model_invalid() -> None:
    # panda, seed 0, 100 steps at the paper's noise: link2 -> link4 on joint3 alone passed the
    # thresholds (124 mm / 41 deg) beside the right [joint3, joint4] (128 mm / 22.7 deg)
    assert _judge(_row(("j3",), 124, 41.0), _row(("j3", "j4"), 128, 22.7)) == [False, True]


def test_a_similar_or_slightly_better_model_with_one_more_action_leaves_the_simpler_one_valid() -> None:
    assert _judge(_row(("j3",), 124, 30.0), _row(("j3", "j4"), 120, 25.0)) == [True, True]
    # better in rotation, but clearly worse in translation: no verdict against the simpler model
    assert _judge(_row(("j3",), 100, 41.0), _row(("j3", "j4"), 140, 22.0)) == [True, True]


def test_the_sum_of_both_still_counts_and_rare_pairs_are_not_judged() -> None:
    assert _judge(_row(("j3",), 140, 40.0), _row(("j3", "j4"), 80, 20.0)) == [False, True]
    assert _judge(_row(("j3",), 124, 41.0, n_test=2), _row(("j3", "j4"), 128, 22.7, n_test=2)) == [True, True]
