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


def _revolute_dataset(n: int, sigma_t: float, sigma_r: float, seed: int = 0):  # type: ignore[no-untyped-def]
    """camera -> link about a revolute joint (z) 0.3 m from its axis, the link seen with Gaussian noise."""
    from pipeline.learn.dataset import Dataset
    from pipeline.transforms import matrix_from_rotvec

    rng = np.random.default_rng(seed)
    q = rng.uniform(-2.0, 2.0, n)
    base = matrix_from_rotvec([0.2, -0.1, 0.3], [0.1, 0.0, 1.0])
    poses = np.full((2, n, 4, 4), np.nan)
    poses[0] = np.eye(4)
    for k in range(n):
        link = base @ matrix_from_rotvec([0.0, 0.0, q[k]]) @ matrix_from_rotvec([0.0, 0.0, 0.0], [0.3, 0.0, 0.0])
        noise = matrix_from_rotvec(rng.normal(0.0, sigma_r, 3), rng.normal(0.0, sigma_t, 3))
        poses[1, k] = link @ noise
    return Dataset(np.arange(n, dtype=np.int64), ("j",), q[:, None], ("camera_optical", "link"), poses,
                   np.ones((2, n), dtype=bool))


@pytest.mark.parametrize("kind", ["kinematic", "gp"])
def test_cross_validation_measures_the_noise_from_every_step(kind: str) -> None:
    # the monitor's noise model comes from these errors: every step held out once, the mean error of a
    # 3D Gaussian error is 0.921 of its 3D RMS (the kinematic model is the right one; the GP nearly)
    from pipeline.learn.candidates import (
        MEAN_NORM_PER_RMS,
        CandidateKind,
        ChosenModel,
        FitParams,
        cross_validated_errors,
    )

    sigma_t, sigma_r = 0.02, np.radians(5.0)
    ds = _revolute_dataset(300, sigma_t, sigma_r)
    model = ChosenModel("camera_optical", "link", ("j",), CandidateKind(kind))
    (errors,) = cross_validated_errors(ds, FitParams(), [model], folds=5, sigma=(sigma_t, sigma_r))
    assert errors is not None and int(errors.n_samples[0]) == 300
    assert errors.translation[0] / MEAN_NORM_PER_RMS == pytest.approx(np.sqrt(3) * sigma_t, rel=0.12)
    assert errors.rotation[0] / MEAN_NORM_PER_RMS == pytest.approx(np.sqrt(3) * sigma_r, rel=0.12)
    # a rigid model of the moving link is no measure of the noise, but it is what it is: far off
    (rigid,) = cross_validated_errors(ds, FitParams(), [ChosenModel("camera_optical", "link", (), CandidateKind.KINEMATIC)],
                                      folds=5, sigma=(sigma_t, sigma_r))
    assert rigid is not None and rigid.translation[0] > 5 * errors.translation[0]


def test_cross_validation_skips_what_it_cannot_refit() -> None:
    from pipeline.learn.candidates import CandidateKind, ChosenModel, FitParams, cross_validated_errors

    ds = _revolute_dataset(40, 0.01, 0.02)
    models = [ChosenModel("camera_optical", "link", ("other",), CandidateKind.KINEMATIC),
              ChosenModel("camera_optical", "tool", ("j",), CandidateKind.KINEMATIC)]
    assert cross_validated_errors(ds, FitParams(), models, folds=5, sigma=(0.01, 0.02)) == [None, None]


def _noisy_arm_dataset(n: int, sigma_t: float, sigma_r: float, seed: int = 0):  # type: ignore[no-untyped-def]
    """camera -> base (static) -> upper (joint a about z) -> fore (joint b about y, 0.3 m out) -> hand
    (joint c about y, 0.25 m out), three excited joints, every part seen with Gaussian noise."""
    from pipeline.learn.dataset import Dataset
    from pipeline.transforms import matrix_from_rotvec

    rng = np.random.default_rng(seed)
    q = rng.uniform(-1.5, 1.5, (n, 3))
    base = matrix_from_rotvec([0.3, -0.2, 0.1], [0.05, -0.1, 1.2])
    poses = np.full((5, n, 4, 4), np.nan)
    poses[0] = np.eye(4)
    for k in range(n):
        upper = base @ matrix_from_rotvec([0.0, 0.0, q[k, 0]], [0.0, 0.0, 0.1])
        fore = upper @ matrix_from_rotvec([0.0, 0.0, 0.0], [0.0, 0.0, 0.3]) @ matrix_from_rotvec([0.0, q[k, 1], 0.0])
        hand = fore @ matrix_from_rotvec([0.0, 0.0, 0.0], [0.25, 0.0, 0.0]) @ matrix_from_rotvec([0.0, q[k, 2], 0.0])
        for i, m in enumerate((base, upper, fore, hand), start=1):
            poses[i, k] = m @ matrix_from_rotvec(rng.normal(0.0, sigma_r, 3), rng.normal(0.0, sigma_t, 3))
    return Dataset(np.arange(n, dtype=np.int64), ("a", "b", "c"), q, ("camera_optical", "base", "upper", "fore", "hand"),
                   poses, np.ones((5, n), dtype=bool))


def test_at_the_papers_noise_a_pair_explained_within_the_noise_is_not_weak() -> None:
    # at 44 mm noise a static base spreads over 44 mm and a short limb over little more: by the spread
    # alone every part looked weakly explained, and chains of every joint were searched for all of them
    from pipeline.learn.candidates import FitParams, fit_candidates

    ds = _noisy_arm_dataset(100, 0.0254, np.radians(8.66))
    cs = fit_candidates(ds, FitParams(max_complexity=1))
    assert cs.sigma_estimate is not None and cs.sigma_estimate["weak_left_out"] == []
    assert not [s for s in cs.kinematic if len(s) > 1], "no chain longer than the candidates' actions"
