from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pytest

from pipeline.learn import kinematic as K
from pipeline.learn.kinematic import KinematicInputError
from pipeline.learn.refine import FixedEdge, ParametricEdge, TreeEdge, predict_tree, refine_tree
from pipeline.transforms import geodesic_angle, invert

from .chains import add_noise, joint_motion, random_transform

KINDS = ("revolute", "revolute", "prismatic", "revolute")
SCALES = (1.0, 1.0, 0.1, 1.0)
# per-part noise: the camera (exact), a base, then the links; some parts are seen much better
SIGMA_T = np.array([1e-9, 0.002, 0.006, 0.001, 0.005, 0.003])
SIGMA_R = np.array([1e-9, 0.004, 0.012, 0.002, 0.010, 0.006])


@dataclass(frozen=True)
class Arm:
    base: np.ndarray
    offsets: tuple[np.ndarray, ...]

    def __call__(self, q: np.ndarray) -> np.ndarray:
        """``cam_from_part (6, n, 4, 4)``: camera, base, then one part per link of a serial arm."""
        n = len(q)
        out = np.zeros((len(KINDS) + 2, n, 4, 4))
        out[0] = np.eye(4)
        out[1] = self.base
        current = np.broadcast_to(self.base, (n, 4, 4))
        for j, kind in enumerate(KINDS):
            current = current @ self.offsets[j] @ joint_motion(kind, SCALES[j] * q[:, j])
            out[j + 2] = current
        return out


def observed_arm(seed: int, n: int = 300) -> tuple[Arm, np.ndarray, np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    arm = Arm(random_transform(rng, 0.8), tuple(random_transform(rng, 0.25) for _ in KINDS))
    q = rng.uniform(-1.4, 1.4, (n, len(KINDS)))
    truth = arm(q)
    obs = truth.copy()
    for p in range(1, len(KINDS) + 2):
        obs[p] = add_noise(truth[p], rng, SIGMA_T[p], SIGMA_R[p])
    seen = rng.random(obs.shape[:2]) > 0.15
    seen[0] = True
    obs[~seen] = np.nan  # an unseen part's pose is not known
    return arm, q, obs, seen


def pairwise_tree(q: np.ndarray, obs: np.ndarray, seen: np.ndarray, *, invert_edge: int | None = None
                  ) -> list[TreeEdge]:
    """The tree of local models fitted pairwise (``Z_a->b = Y_a^-1 Y_b``), as the structure search gives it."""
    edges = []
    links = [(0, 1, ())] + [(j + 1, j + 2, (j,)) for j in range(len(KINDS))]
    for e, (a, b, cols) in enumerate(links):
        inverted = e == invert_edge
        first, second = (b, a) if inverted else (a, b)
        mask = seen[a] & seen[b]
        z = invert(np.where(mask[:, None, None], obs[first], np.eye(4))) @ np.where(mask[:, None, None], obs[second],
                                                                                  np.eye(4))
        fit = K.fit_kinematic(q[:, list(cols)], z[None], mask=mask[None], kinds=tuple(KINDS[c] for c in cols),
                              sigma_t=float(np.hypot(SIGMA_T[a], SIGMA_T[b])),
                              sigma_r=float(np.hypot(SIGMA_R[a], SIGMA_R[b])))
        assert fit.usable[0], fit.reasons
        edges.append(TreeEdge(a, b, cols, ParametricEdge(fit, 0, inverted)))
    return edges


def ground_truth_error(edges: list[TreeEdge], arm: Arm, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per part (1..), median translation (m) and rotation (rad) error against the true poses."""
    pred = predict_tree(edges, q, len(KINDS) + 2)
    truth = arm(q)
    trans = np.median(np.linalg.norm(pred[1:, :, :3, 3] - truth[1:, :, :3, 3], axis=-1), axis=1)
    rot = np.median(geodesic_angle(pred[1:, :, :3, :3], truth[1:, :, :3, :3]), axis=1)
    return trans, rot


def test_refinement_lowers_the_error_against_ground_truth() -> None:
    arm, q, obs, seen = observed_arm(seed=1)
    edges = pairwise_tree(q, obs, seen)
    result = refine_tree(edges, q, obs, seen=seen, sigma_t=SIGMA_T, sigma_r=SIGMA_R)
    # the revolute scales the pairwise fits found within 3 standard errors of 1 are unit and not refined
    from pipeline.learn.refine import UNIT_SCALE_SIGMAS

    unit = 0
    for edge in edges[1:]:
        fit = edge.model.fit  # type: ignore[union-attr]
        sd = np.sqrt(fit.covariance[0, K.HOME_SLOTS + 4, K.HOME_SLOTS + 4])
        unit += int(fit.kinds[0] is K.JointKind.REVOLUTE and abs(abs(fit.scales[0, 0]) - 1) <= UNIT_SCALE_SIGMAS * sd)
    assert unit >= 1
    assert result.report.converged and result.report.n_parameters == 6 + 11 + 11 + 9 + 11 - unit
    q_test = np.random.default_rng(2).uniform(-1.4, 1.4, (200, len(KINDS)))
    before_t, before_r = ground_truth_error(edges, arm, q_test)
    after_t, after_r = ground_truth_error(list(result.edges), arm, q_test)
    # every link part behind a noisy neighbour gains; none gets worse beyond round-off
    assert np.all(after_t <= before_t * 1.05) and np.all(after_r <= before_r * 1.05)
    assert after_t.mean() < 0.7 * before_t.mean() and after_r.mean() < 0.7 * before_r.mean()
    # against the observations the tree's cost went down; the report holds per-part statistics
    report = result.report
    assert report.cost_after < report.cost_before
    assert np.isnan(report.before.translation_median[0]) and report.after.n_observations[0] == 0
    assert np.all(report.after.n_observations[1:] == seen[1:].sum(1))
    assert report.after.overall_translation_mean <= report.before.overall_translation_mean * 1.01


def test_an_edge_used_inverted_is_refined_to_the_same_tree() -> None:
    arm, q, obs, seen = observed_arm(seed=3, n=200)
    plain = refine_tree(pairwise_tree(q, obs, seen), q, obs, seen=seen, sigma_t=SIGMA_T, sigma_r=SIGMA_R)
    flipped = refine_tree(pairwise_tree(q, obs, seen, invert_edge=3), q, obs, seen=seen, sigma_t=SIGMA_T,
                          sigma_r=SIGMA_R)
    assert isinstance(flipped.edges[3].model, ParametricEdge) and flipped.edges[3].model.inverted
    q_test = np.random.default_rng(4).uniform(-1.4, 1.4, (50, len(KINDS)))
    a = predict_tree(list(plain.edges), q_test, len(KINDS) + 2)
    b = predict_tree(list(flipped.edges), q_test, len(KINDS) + 2)
    # the same optimum, reached from two parameterisations of edge 3
    assert np.max(np.linalg.norm(a[1:, :, :3, 3] - b[1:, :, :3, 3], axis=-1)) < 2e-4


def test_a_fixed_edge_is_kept_and_used_for_the_parts_below_it() -> None:
    arm, q, obs, seen = observed_arm(seed=5, n=200)
    edges = pairwise_tree(q, obs, seen)
    base = arm.base
    edges[0] = TreeEdge(0, 1, (), FixedEdge(lambda x: np.broadcast_to(base, (len(x), 4, 4)).copy()))
    result = refine_tree(edges, q, obs, seen=seen, sigma_t=SIGMA_T, sigma_r=SIGMA_R)
    assert result.edges[0] is edges[0]
    refined = result.edges[1].model
    assert isinstance(refined, ParametricEdge) and refined.fit.n_models == 1 and refined.index == 0
    assert refined.fit.covariance.shape == (1, 11, 11) and np.all(np.diagonal(refined.fit.covariance[0]) >= 0)


def test_bad_trees_and_arrays_raise_the_projects_error() -> None:
    _, q, obs, seen = observed_arm(seed=6, n=40)
    edges = pairwise_tree(q, obs, seen)
    with pytest.raises(KinematicInputError, match="breadth-first order"):
        refine_tree(edges[1:], q, obs, seen=seen, sigma_t=SIGMA_T, sigma_r=SIGMA_R)
    with pytest.raises(KinematicInputError, match="already has a parent"):
        refine_tree(edges + [edges[2]], q, obs, seen=seen, sigma_t=SIGMA_T, sigma_r=SIGMA_R)
    with pytest.raises(KinematicInputError, match=r"seen must be \(6, 40\)"):
        refine_tree(edges, q, obs, seen=seen[:, :10], sigma_t=SIGMA_T, sigma_r=SIGMA_R)
    with pytest.raises(KinematicInputError, match="non-finite entries where seen"):
        refine_tree(edges, q, obs, seen=np.ones_like(seen), sigma_t=SIGMA_T, sigma_r=SIGMA_R)
    with pytest.raises(KinematicInputError, match="sigma_t must be a positive number or 6"):
        refine_tree(edges, q, obs, seen=seen, sigma_t=SIGMA_T[:3], sigma_r=SIGMA_R)
