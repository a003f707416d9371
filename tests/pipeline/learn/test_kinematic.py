from __future__ import annotations

import io

import numpy as np
import pytest

from pipeline.errors import BodySchemaError
from pipeline.learn import kinematic as K
from pipeline.learn.gp import GPGrid
from pipeline.learn.kinematic import JointKind, KinematicInputError
from pipeline.transforms import geodesic_angle

from .chains import add_noise, axis_angle_error, line_distance, random_chain, random_transform

SIGMA_T = 0.001  # m, per axis
SIGMA_R = 0.002  # rad, per axis


def noisy_fit(kinds: tuple[str, ...], *, seed: int, n: int = 80, column_kinds: tuple[str, ...] | None = None,
              swap: bool = False, m: int = 3, scales: tuple[float, ...] | None = None, low: float = -1.5,
              high: float = 1.5) -> tuple[list, np.ndarray, K.KinematicFit]:
    """``m`` random chains of ``kinds`` (chain order), fitted from noisy samples; ``swap``: the
    commands' columns are given in the reverse of the chain order."""
    rng = np.random.default_rng(seed)
    chains = [random_chain(rng, kinds, scales=scales) for _ in range(m)]
    q = rng.uniform(low, high, (n, len(kinds)))
    z = np.stack([add_noise(c(q), rng, SIGMA_T, SIGMA_R) for c in chains])
    x = q[:, ::-1] if swap else q
    fit = K.fit_kinematic(x, z, kinds=column_kinds or (tuple(kinds[::-1]) if swap else kinds), sigma_t=SIGMA_T,
                          sigma_r=SIGMA_R)
    return chains, q, fit


@pytest.mark.parametrize(("kinds", "swap"), [
    (("revolute",), False), (("prismatic",), False), (("revolute", "revolute"), False),
    (("revolute", "revolute"), True), (("revolute", "prismatic"), False), (("prismatic", "revolute"), False),
    (("revolute", "prismatic"), True)])
def test_each_kind_recovers_its_axes_points_and_scales(kinds: tuple[str, ...], swap: bool) -> None:
    scales = tuple(1.2 if kd == "revolute" else 0.15 for kd in kinds)
    chains, q, fit = noisy_fit(kinds, seed=len(kinds) * 10 + swap, scales=scales, swap=swap)
    assert fit.usable.all() and fit.converged.all(), fit.reasons
    k = len(kinds)
    for i, chain in enumerate(chains):
        info = K.describe(fit, i)
        assert [j["action"] for j in info["joints"]] == ([k - 1 - p for p in range(k)] if swap else list(range(k)))
        for pos, joint in enumerate(info["joints"]):
            frame = chain.joint_frame(pos)
            assert joint["kind"] == kinds[pos]
            sign = np.sign(np.dot(joint["axis_in_a"], frame[:3, 2]))
            assert axis_angle_error(np.array(joint["axis_in_a"]), sign * frame[:3, 2]) < np.radians(0.5)
            assert joint["scale"] == pytest.approx(abs(chain.scales[pos]), rel=0.01)
            if kinds[pos] == "revolute":
                assert line_distance(frame[:3, 3], frame[:3, 2], np.array(joint["point_in_a"])) < 0.003
        # prediction at the training inputs matches the noise-free chain to within the noise
        x = q[:, ::-1] if swap else q
        pred = K.predict(fit, x, models=i)[0]
        truth = chain(q)
        assert np.median(np.linalg.norm(pred[:, :3, 3] - truth[:, :3, 3], axis=1)) < SIGMA_T
        assert np.median(geodesic_angle(pred[:, :3, :3], truth[:, :3, :3])) < SIGMA_R


@pytest.mark.parametrize("kinds", [("revolute",), ("prismatic",), ("revolute", "revolute"), ("prismatic", "revolute")])
def test_a_model_extrapolates_beyond_its_training_range(kinds: tuple[str, ...]) -> None:
    rng = np.random.default_rng(7)
    chain = random_chain(rng, kinds, scales=tuple(1.0 if kd == "revolute" else 0.2 for kd in kinds))
    q = rng.uniform(-1.5, 1.5, (120, len(kinds)))
    train = q[:, 0] < 0.5
    z = add_noise(chain(q), rng, SIGMA_T, SIGMA_R)[None]
    fit = K.fit_kinematic(q[train], z[:, train], kinds=kinds, sigma_t=SIGMA_T, sigma_r=SIGMA_R)
    errors = K.heldout_errors(fit, q[~train], chain(q[~train])[None])
    assert errors.n_samples[0] == (~train).sum() > 20
    # a joint model's error beyond the data stays at the level of the noise (a GP's does not)
    assert errors.median_translation[0] < 2 * SIGMA_T
    assert errors.median_rotation[0] < 2 * SIGMA_R


@pytest.mark.parametrize("kinds", [("revolute",), ("revolute", "prismatic")])
def test_a_robust_loss_ignores_gross_outliers_that_pull_a_linear_fit(kinds: tuple[str, ...]) -> None:
    rng = np.random.default_rng(11)
    chain = random_chain(rng, kinds, scales=tuple(1.0 if kd == "revolute" else 0.2 for kd in kinds))
    q = rng.uniform(-1.5, 1.5, (100, len(kinds)))
    z = add_noise(chain(q), rng, SIGMA_T, SIGMA_R)
    bad = rng.choice(len(q), 10, replace=False)  # 10 %: centimetres and tens of degrees
    z[bad] = add_noise(z[bad], rng, 0.03, np.radians(20))
    q_test = rng.uniform(-1.5, 1.5, (200, len(kinds)))
    truth = chain(q_test)[None]
    errors = {}
    for loss in ("soft_l1", "huber", "cauchy", "linear"):
        fit = K.fit_kinematic(q, z[None], kinds=kinds, sigma_t=SIGMA_T, sigma_r=SIGMA_R, loss=loss)
        errors[loss] = K.heldout_errors(fit, q_test, truth).translation[0]
    for loss in ("soft_l1", "huber", "cauchy"):
        assert errors[loss] < SIGMA_T, errors
    assert errors["linear"] > 3 * max(errors["soft_l1"], errors["huber"], errors["cauchy"]), errors


def test_degenerate_models_are_not_usable_and_predict_their_rigid_mean() -> None:
    rng = np.random.default_rng(3)
    chain = random_chain(rng, ("revolute",))
    q = rng.uniform(-1.0, 1.0, (40, 1))
    rigid_pose = add_noise(np.broadcast_to(chain.fixed[0], (40, 4, 4)), rng, SIGMA_T, SIGMA_R)
    z = np.stack([add_noise(chain(q), rng, SIGMA_T, SIGMA_R),  # a fine model
                  add_noise(chain(np.zeros_like(q)), rng, SIGMA_T, SIGMA_R),  # fitted with a constant action
                  rigid_pose,  # the action does not move the pair: the axis is undetermined
                  add_noise(chain(q), rng, SIGMA_T, SIGMA_R)])  # too few rows
    x = np.broadcast_to(q, (4, 40, 1)).copy()
    x[1] = 0.3
    mask = np.ones((4, 40), dtype=bool)
    mask[3, 2:] = False
    fit = K.fit_kinematic(x, z, mask=mask, kinds=("revolute",), sigma_t=SIGMA_T, sigma_r=SIGMA_R)
    assert fit.usable.tolist() == [True, False, False, False]
    assert "constant" in fit.reasons[1]
    assert "does not move" in fit.reasons[2] or "undetermined" in fit.reasons[2] or "degenerate" in fit.reasons[2]
    assert "rows" in fit.reasons[3]
    assert fit.reasons[0] == ""
    # a model that is not usable predicts the robust mean of its rows, whatever the command
    pred = K.predict(fit, np.array([[-3.0], [0.0], [3.0]]))
    for i in (1, 2):
        assert np.allclose(pred[i], pred[i, 0])
        assert np.linalg.norm(pred[i, 0, :3, 3] - z[i, :, :3, 3].mean(0)) < 3 * SIGMA_T
    for i in (1, 2, 3):
        desc = K.describe(fit, i)
        assert not desc["usable"] and desc["joints"][0]["scale"] == 0.0


def test_a_chain_with_a_joint_that_does_not_move_the_pair_is_degenerate() -> None:
    rng = np.random.default_rng(5)
    chain = random_chain(rng, ("revolute",))
    q = rng.uniform(-1.0, 1.0, (60, 2))
    z = add_noise(chain(q[:, :1]), rng, SIGMA_T, SIGMA_R)[None]  # only action 0 moves the pair
    fit = K.fit_kinematic(q, z, kinds=("revolute", "revolute"), sigma_t=SIGMA_T, sigma_r=SIGMA_R)
    assert not fit.usable[0]
    assert "column 1" in fit.reasons[0]
    assert np.allclose(K.predict(fit, q[:3])[0], K.predict(fit, q[:1])[0, 0])  # its rigid mean


@pytest.mark.parametrize(("kwargs", "match"), [
    ({"X": np.zeros((10, 2))}, r"X must be \(10, 1\)"),
    ({"Z": np.zeros((2, 10, 3, 4))}, r"Z must be \(m, n, 4, 4\)"),
    ({"mask": np.ones((3, 10), dtype=bool)}, r"mask must be \(2, 10\)"),
    ({"weights": -np.ones((2, 10))}, "weights must be finite and >= 0"),
    ({"kinds": ("hinge",)}, "unknown joint kind 'hinge'; expected one of revolute, prismatic"),
    ({"kinds": "revolute"}, r"write kinds=\('revolute',\)"),
    ({"loss": "l2"}, "unknown loss 'l2'"),
    ({"sigma_t": 0.0}, "sigma_t must be a finite positive number"),
    ({"X": np.full((10, 1), np.nan)}, "X has non-finite entries"),
    ({"Z": np.full((2, 10, 4, 4), np.nan)}, "Z has non-finite entries on the rows of models"),
])
def test_bad_arguments_raise_the_projects_error_with_a_message(kwargs: dict, match: str) -> None:
    args = {"X": np.zeros((10, 1)), "Z": np.tile(np.eye(4), (2, 10, 1, 1)), "kinds": ("revolute",),
            "sigma_t": SIGMA_T, "sigma_r": SIGMA_R}
    args.update(kwargs)
    with pytest.raises(KinematicInputError, match=match):
        K.fit_kinematic(args.pop("X"), args.pop("Z"), **args)
    assert issubclass(KinematicInputError, BodySchemaError)


def test_a_chain_of_five_joints_is_refused_with_a_message() -> None:
    with pytest.raises(KinematicInputError, match=r"chains of 5 joints are not supported \(at most 4\)"):
        K.fit_kinematic(np.random.default_rng(0).normal(size=(20, 5)), np.tile(np.eye(4), (1, 20, 1, 1)),
                        kinds=("revolute",) * 5, sigma_t=SIGMA_T, sigma_r=SIGMA_R)


@pytest.mark.parametrize("translation_only", [False, True])
@pytest.mark.parametrize("kinds", [("revolute",) * 3, ("revolute", "prismatic", "revolute"), ("revolute",) * 4])
def test_chains_of_three_and_four_joints_are_recovered(kinds: tuple[str, ...], translation_only: bool) -> None:
    """Random chains (unit scales, commands in radians), fitted from noisy samples: the held-out
    origin within the noise, and for 6D observations the rotation too."""
    rng = np.random.default_rng(len(kinds) + 10 * translation_only)
    chains = [random_chain(rng, kinds, scales=[1.0 if kd == "revolute" else 0.2 for kd in kinds]) for _ in range(4)]
    q = rng.uniform(-1.4, 1.4, (200, len(kinds)))
    z = np.stack([add_noise(c(q), rng, SIGMA_T, SIGMA_R) for c in chains])
    fit = K.fit_kinematic(q[:150], z[:, :150], kinds=kinds, sigma_t=SIGMA_T, sigma_r=SIGMA_R,
                          translation_only=translation_only)
    assert fit.usable.all(), fit.reasons
    pred, truth = K.predict(fit, q[150:]), np.stack([c(q[150:]) for c in chains])
    assert np.median(np.linalg.norm(pred[..., :3, 3] - truth[..., :3, 3], axis=-1), axis=1).max() < SIGMA_T
    if not translation_only:
        assert np.median(geodesic_angle(pred[..., :3, :3], truth[..., :3, :3]), axis=1).max() < SIGMA_R


def test_arrays_round_trip_through_npz_and_predict_identically() -> None:
    _, q, fit = noisy_fit(("revolute", "prismatic"), seed=21, m=2)
    buffer = io.BytesIO()
    np.savez(buffer, **K.to_arrays(fit))
    buffer.seek(0)
    with np.load(buffer, allow_pickle=False) as data:
        back = K.from_arrays(dict(data))
    assert back.kinds == fit.kinds and back.reasons == fit.reasons and back.loss is fit.loss
    x = np.random.default_rng(0).uniform(-3, 3, (30, 2))
    np.testing.assert_array_equal(K.predict(back, x), K.predict(fit, x))
    np.testing.assert_array_equal(K.translation_variance(back, x), K.translation_variance(fit, x))
    with pytest.raises(KinematicInputError, match="no arrays"):
        K.from_arrays({"home": np.zeros((1, 4, 4))})


def test_select_and_describe_reproduce_the_models_predictions() -> None:
    _, _, fit = noisy_fit(("revolute", "revolute"), seed=4, swap=True, m=2)
    x = np.random.default_rng(1).uniform(-2, 2, (15, 2))
    for i in range(2):
        one = K.select(fit, i)
        assert one.n_models == 1
        np.testing.assert_allclose(K.predict(one, x)[0], K.predict(fit, x, models=i)[0], atol=1e-12)
        info = K.describe(fit, i)
        fixed = [np.array(f) for f in info["fixed"]]
        out = np.broadcast_to(fixed[0], (len(x), 4, 4)).copy()
        for joint, after in zip(info["joints"], fixed[1:]):
            alpha = joint["scale"] * x[:, joint["action"]]
            turn = np.tile(np.eye(4), (len(x), 1, 1))
            turn[:, 0, 0] = turn[:, 1, 1] = np.cos(alpha)
            turn[:, 0, 1], turn[:, 1, 0] = -np.sin(alpha), np.sin(alpha)
            out = out @ turn @ after
        np.testing.assert_allclose(out, K.predict(fit, x, models=i)[0], atol=1e-9)
        assert info["joints"][0]["scale"] > 0


def test_translation_variance_shrinks_with_data_and_grows_outside_it() -> None:
    rng = np.random.default_rng(8)
    chain = random_chain(rng, ("revolute",))
    inside = np.linspace(-0.5, 0.5, 5)[:, None]
    outside = np.array([[2.5], [3.0]])
    var = {}
    for n in (15, 150):
        q = rng.uniform(-0.8, 0.8, (n, 1))
        fit = K.fit_kinematic(q, add_noise(chain(q), rng, SIGMA_T, SIGMA_R)[None], kinds=("revolute",),
                              sigma_t=SIGMA_T, sigma_r=SIGMA_R)
        var[n] = (K.translation_variance(fit, inside)[0], K.translation_variance(fit, outside)[0])
        noisy = K.translation_variance(fit, inside, include_noise=True)[0]
        assert np.all(noisy > var[n][0])
    assert np.all(var[150][0] < var[15][0] / 3)
    assert var[150][1].min() > 2 * var[150][0].max()
    assert np.sqrt(var[150][0].max()) < SIGMA_T  # a standard error, not the noise


def test_heldout_errors_report_means_medians_and_counts() -> None:
    chains, _, fit = noisy_fit(("revolute",), seed=9, m=2)
    q = np.linspace(-1, 1, 9)[:, None]
    truth = np.stack([c(q) for c in chains])
    mask = np.ones((2, 9), dtype=bool)
    mask[1, 4:] = False
    err = K.heldout_errors(fit, q, truth, mask=mask)
    assert isinstance(err, K.HeldOutErrors) and err.n_samples.tolist() == [9, 4]
    assert np.all(err.translation < SIGMA_T) and np.all(err.median_rotation < SIGMA_R)
    assert err.is_valid(max_translation=0.01, max_rotation=0.01).all()


def test_a_warm_start_converges_at_once_on_one_more_sample() -> None:
    rng = np.random.default_rng(12)
    chain = random_chain(rng, ("revolute",))
    q = rng.uniform(-1, 1, (21, 1))
    z = add_noise(chain(q), rng, SIGMA_T, SIGMA_R)[None]
    first = K.fit_kinematic(q[:20], z[:, :20], kinds=("revolute",), sigma_t=SIGMA_T, sigma_r=SIGMA_R)
    cold = K.fit_kinematic(q, z, kinds=("revolute",), sigma_t=SIGMA_T, sigma_r=SIGMA_R)
    warm = K.fit_kinematic(q, z, kinds=("revolute",), sigma_t=SIGMA_T, sigma_r=SIGMA_R, init=first)
    assert warm.usable[0] and warm.iterations[0] <= 2
    np.testing.assert_allclose(K.predict(warm, q), K.predict(cold, q), atol=1e-4)


@pytest.mark.parametrize("side", ["a", "b"])
def test_a_model_moved_rigidly_at_one_end_is_re_anchored_from_a_few_rows(side: str) -> None:
    rng = np.random.default_rng(5)
    chain = random_chain(rng, ("revolute", "revolute"))
    q = rng.uniform(-1.5, 1.5, (60, 2))
    fit = K.fit_kinematic(q, add_noise(chain(q), rng, SIGMA_T, SIGMA_R)[None], kinds=("revolute", "revolute"),
                          sigma_t=SIGMA_T, sigma_r=SIGMA_R)
    moved = random_transform(rng, reach=0.2)

    def truth(x: np.ndarray) -> np.ndarray:
        return moved @ chain(x) if side == "a" else chain(x) @ moved

    q_new, q_test = rng.uniform(-1.5, 1.5, (3, 2)), rng.uniform(-1.5, 1.5, (40, 2))
    z_new = add_noise(truth(q_new), rng, SIGMA_T, SIGMA_R)
    # one gross outlier among the new rows must not move the anchor
    z_new = np.concatenate([z_new, (truth(q_new[:1]) @ random_transform(rng, reach=0.5))])
    re = K.reanchor(fit, np.vstack([q_new, q_new[:1]]), z_new, side=side)
    pred, want = K.predict(re, q_test)[0], truth(q_test)
    assert np.max(np.linalg.norm(pred[:, :3, 3] - want[:, :3, 3], axis=1)) < 10 * SIGMA_T
    assert np.max(geodesic_angle(pred[:, :3, :3], want[:, :3, :3])) < 10 * SIGMA_R
    old = K.predict(fit, q_test)[0]
    assert np.median(np.linalg.norm(old[:, :3, 3] - want[:, :3, 3], axis=1)) > 100 * SIGMA_T
    with pytest.raises(KinematicInputError, match="side must be"):
        K.reanchor(fit, q_new, z_new[:3], side="c")
    with pytest.raises(KinematicInputError, match="rows"):
        K.reanchor(fit, q_new, z_new, side=side)


def test_weights_and_masks_ignore_what_they_exclude() -> None:
    rng = np.random.default_rng(2)
    chain = random_chain(rng, ("prismatic",), scales=(0.2,))
    q = rng.uniform(-1, 1, (60, 1))
    z = add_noise(chain(q), rng, SIGMA_T, SIGMA_R)
    z_bad = z.copy()
    z_bad[:10, :3, 3] += 0.5  # half a metre off: masked out, or weighted zero
    z_bad[10:12] = np.nan  # unseen rows may be NaN
    mask = np.ones((1, 60), dtype=bool)
    mask[0, 10:12] = False
    weights = np.ones((1, 60))
    weights[0, :10] = 0.0
    by_weight = K.fit_kinematic(q, z_bad[None], mask=mask, weights=weights, kinds=("prismatic",), sigma_t=SIGMA_T,
                                sigma_r=SIGMA_R, loss="linear")
    mask2 = mask.copy()
    mask2[0, :10] = False
    by_mask = K.fit_kinematic(q, z_bad[None], mask=mask2, kinds=("prismatic",), sigma_t=SIGMA_T, sigma_r=SIGMA_R,
                              loss="linear")
    assert by_weight.n_rows[0] == by_mask.n_rows[0] == 48
    np.testing.assert_allclose(K.predict(by_weight, q), K.predict(by_mask, q), atol=1e-9)


def test_bic_and_the_joint_kind_decision_prefer_the_true_kind() -> None:
    rng = np.random.default_rng(14)
    q = rng.uniform(-1, 1, (60, 1))
    for true_kind in ("revolute", "prismatic"):
        chains = [random_chain(rng, (true_kind,), scales=(1.0 if true_kind == "revolute" else 0.2,))
                  for _ in range(3)]
        z = np.stack([add_noise(c(q), rng, SIGMA_T, SIGMA_R) for c in chains])
        fits = {kd: K.fit_kinematic(q, z, kinds=(kd,), sigma_t=SIGMA_T, sigma_r=SIGMA_R) for kd in JointKind}
        assert K.decide_joint_kind(fits[JointKind.REVOLUTE], fits[JointKind.PRISMATIC]).value == true_kind
        other = JointKind.PRISMATIC if true_kind == "revolute" else JointKind.REVOLUTE
        assert np.all(K.bic(fits[JointKind(true_kind)]) < K.bic(fits[other]))


def test_fit_subsets_finds_kinds_movers_and_chains_of_a_serial_arm() -> None:
    rng = np.random.default_rng(17)
    kinds = ("revolute", "prismatic", "revolute")
    links = [random_chain(rng, (kd,), scales=(1.0 if kd == "revolute" else 0.2,)) for kd in kinds]
    q = rng.uniform(-1.2, 1.2, (90, 3))
    # parts 0..3 on the links of a serial arm; pairs (0,1) (0,2) (1,2) (1,3) (2,3)
    link_pose = [np.tile(np.eye(4), (len(q), 1, 1))]
    for j, link in enumerate(links):
        link_pose.append(link_pose[-1] @ link(q[:, [j]]))
    pairs = [(0, 1), (0, 2), (1, 2), (1, 3), (2, 3)]
    z = np.stack([add_noise(np.linalg.inv(link_pose[a]) @ link_pose[b], rng, SIGMA_T, SIGMA_R) for a, b in pairs])
    subsets = [(), (0,), (1,), (2,), (0, 1), (1, 2), (0, 2)]
    out = K.fit_subsets(q, z, subsets=subsets, sigma_t=SIGMA_T, sigma_r=SIGMA_R)
    assert {j: kd.value for j, kd in out.kinds.items()} == dict(enumerate(kinds))
    expected_moves = np.array([[a <= j < b for a, b in pairs] for j in range(3)])
    assert np.all(out.moves[expected_moves])  # no joint that moves a pair is missed
    for i, (a, b) in enumerate(pairs):
        if b == a + 1:  # a pair one joint moves alone is explained by it: no other joint moves it
            assert out.moves[:, i].tolist() == expected_moves[:, i].tolist()
    # the true model of each pair is usable and explains it to within the noise
    true_subset = {pair: tuple(range(pair[0], pair[1])) for pair in pairs}
    for i, pair in enumerate(pairs):
        fit = out.fits[true_subset[pair]]
        assert fit.usable[i], fit.reasons[i]
        assert fit.residual_sigma_t[i] < 1.5 * SIGMA_T
    # a chain whose joint does not move the pair is not fitted
    assert not out.fits[(1, 2)].usable[0] and "does not move" in out.fits[(1, 2)].reasons[0]
    # the pair (0, 3) behind all three joints: a chain of three; (0, 1) is moved by the first alone
    z3 = np.concatenate([z, add_noise(np.linalg.inv(link_pose[0]) @ link_pose[3], rng, SIGMA_T, SIGMA_R)[None]])
    three = K.fit_subsets(q, z3, subsets=[(0, 1, 2)], sigma_t=SIGMA_T, sigma_r=SIGMA_R).fits[(0, 1, 2)]
    assert three.usable[5] and three.residual_sigma_t[5] < 1.5 * SIGMA_T, three.reasons
    assert not three.usable[0] and "does not move" in three.reasons[0]
    with pytest.raises(KinematicInputError, match="at most 4"):
        K.fit_subsets(np.hstack([q, q]), z, subsets=[(0, 1, 2, 3, 4)], sigma_t=SIGMA_T, sigma_r=SIGMA_R)


def test_a_gp_correction_interpolates_systematic_errors_and_extrapolates_like_the_joint() -> None:
    rng = np.random.default_rng(23)
    chain = random_chain(rng, ("revolute",))
    q = np.linspace(-1.5, 1.5, 61)[:, None]
    wobble = 0.002 * np.sin(3 * q[:, 0])  # a periodic error no ideal joint explains (2 mm)
    z = chain(q)
    z[:, :3, 3] += wobble[:, None] * np.array([1.0, 0.0, 0.0])
    z = add_noise(z, rng, 1e-4, 2e-4)
    train = np.arange(61) % 3 != 0
    fit = K.fit_kinematic(q[train], z[None, train], kinds=("revolute",), sigma_t=1e-4, sigma_r=2e-4)
    corrected = K.fit_correction(fit, q[train], z[None, train],
                                 grid=GPGrid(noise_ratios=(1e-8, 1e-6, 1e-4, 1e-2)))
    held = ~train

    def error(pred: np.ndarray, truth: np.ndarray) -> float:
        return float(np.median(np.linalg.norm(pred[:, :3, 3] - truth[:, :3, 3], axis=1)))

    plain = error(K.predict(fit, q[held])[0], z[held])
    better = error(K.predict_corrected(corrected, q[held])[0], z[held])
    assert better < plain / 3
    far = np.array([[4.0], [5.0]])
    np.testing.assert_allclose(K.predict_corrected(corrected, far)[0, :, :3, 3], K.predict(fit, far)[0, :, :3, 3],
                               atol=0.003)


# ---------------------------------------------------------------------------------------------
# the optimiser's internals


def random_state(kinds: tuple[str, ...], m: int, n: int, *, seed: int) -> tuple[K._State, np.ndarray, np.ndarray]:
    """Arbitrary parameters of ``m`` chains of ``kinds``, their revolute flags and displacements ``(m, n, k)``."""
    from scipy.spatial.transform import Rotation

    rng = np.random.default_rng(seed)
    k = len(kinds)
    revolute = np.array([kd == "revolute" for kd in kinds], dtype=bool)[None].repeat(m, 0)
    state = K._State(Rotation.random(m, random_state=rng).as_matrix(), rng.normal(size=(m, 3)),
                     Rotation.random(m * k, random_state=rng).as_matrix().reshape(m, k, 3, 3),
                     rng.normal(size=(m, k, 3)), rng.normal(size=(m, k)))
    return state, revolute, rng.normal(size=(m, n, k))


@pytest.mark.parametrize("kinds", [(), ("revolute",), ("prismatic",), ("revolute", "prismatic"),
                                   ("prismatic", "revolute"), ("revolute", "revolute")])
def test_the_analytic_jacobian_matches_finite_differences(kinds: tuple[str, ...]) -> None:
    m, n = 2, 6
    state, revolute, theta = random_state(kinds, m, n, seed=1)
    fwd = K._forward(state, revolute, theta)
    rot_obs = fwd.pose[..., :3]  # the rotation residual's derivative is exact at zero residual
    trans_obs = np.random.default_rng(4).normal(size=(m, n, 3))

    def residual(st: K._State) -> np.ndarray:
        """(translation difference, log(R_pred R_obs^T)) per sample, as the Jacobian defines them."""
        pose = K._forward(st, revolute, theta).pose
        return np.concatenate([pose[..., 3] - trans_obs, K._log_relative(pose[..., :3], rot_obs)[0]], axis=-1)

    jac = K._jacobian(fwd, revolute, theta)
    numeric = np.zeros_like(jac)
    for slot in range(jac.shape[-1]):
        step = np.zeros((m, jac.shape[-1]))
        step[:, slot] = 1e-6
        numeric[..., slot] = (residual(K._retract(state, step)) - residual(K._retract(state, -step))) / 2e-6
    numeric[..., K._inactive_slots(revolute)[0]] = 0.0
    np.testing.assert_allclose(jac, numeric, atol=1e-7)


@pytest.mark.parametrize("translation_only", [False, True])
@pytest.mark.parametrize("kinds", [("revolute",), ("revolute", "prismatic"), ("revolute", "revolute")])
def test_the_moment_normal_equations_equal_the_per_sample_jacobians(kinds: tuple[str, ...],
                                                                    translation_only: bool) -> None:
    m, n = 3, 25
    state, revolute, theta = random_state(kinds, m, n, seed=2)
    rng = np.random.default_rng(3)
    obj = K._Objective(0.002, 0.01, K.RobustLoss.LINEAR, 2.0)
    fwd = K._forward(state, revolute, theta)
    target = np.swapaxes(fwd.pose.reshape(m, n, 12) * np.tile(K._output_whitening(obj), 3), 1, 2).copy()
    weight = rng.random((m, n))
    data = K._Data(np.ascontiguousarray(np.swapaxes(theta, 1, 2)), revolute, target, weight,
                   np.full(m, translation_only))
    hess, _, _ = K._normal_equations(state, data, obj, K._evaluate(state, data, obj))
    jac = K._jacobian(fwd, revolute, theta) * np.array([1 / 0.002] * 3 + [1 / 0.01] * 3)[:, None]
    if translation_only:  # the origin's residual only, and the home rotation is no parameter
        jac = jac[:, :, :3]
        inactive = K._inactive_slots(revolute, np.full(m, True))
        jac = np.where(inactive[:, None, None, :], 0.0, jac)
    direct = np.einsum("mn,mnrp,mnrq->mpq", weight, jac, jac)
    np.testing.assert_allclose(hess, direct, rtol=1e-9, atol=1e-9 * np.abs(direct).max())


@pytest.mark.parametrize(("kinds", "scales"), [
    ((), ()), (("revolute",), (1.3,)), (("prismatic",), (0.15,)), (("revolute", "revolute"), (1.0, 1.0)),
    (("revolute", "prismatic"), (1.0, 0.15)), (("prismatic", "revolute"), (0.15, 1.0))])
def test_translation_only_models_predict_the_origin_from_positions_alone(kinds: tuple[str, ...],
                                                                         scales: tuple[float, ...]) -> None:
    """Part b's orientation unobserved (NaN rotations): the models fit its origin; the held-out origin
    error is at the noise and the predicted rotation is the identity."""
    rng = np.random.default_rng(41 + len(kinds))
    chains = [random_chain(rng, kinds, scales=scales) for _ in range(4)]
    q = rng.uniform(-1.4, 1.4, (100, len(kinds)))
    z = np.stack([add_noise(c(q), rng, SIGMA_T, SIGMA_R) for c in chains])
    z[:, :, :3, :3] = np.nan
    train, test = np.arange(80), np.arange(80, 100)
    fit = K.fit_kinematic(q[train], z[:, train], kinds=kinds, sigma_t=SIGMA_T, sigma_r=SIGMA_R, translation_only=True)
    assert fit.usable.all(), fit.reasons
    assert fit.position_only.all() and fit.n_models == 4
    pred = K.predict(fit, q[test])
    truth = np.stack([c(q[test]) for c in chains])
    error = np.linalg.norm(pred[..., :3, 3] - truth[..., :3, 3], axis=-1)
    assert np.median(error) < 2.5 * SIGMA_T, np.median(error, axis=1)
    np.testing.assert_array_equal(pred[..., :3, :3], np.broadcast_to(np.eye(3), pred[..., :3, :3].shape))
    # the flag survives storage and selection
    buf = io.BytesIO()
    np.savez(buf, **K.to_arrays(fit))
    buf.seek(0)
    back = K.from_arrays(dict(np.load(buf)))
    assert back.position_only.all() and K.select(back, [1, 2]).position_only.all()
    np.testing.assert_allclose(K.predict(back, q[test], models=1), pred[1:2])


def test_fit_subsets_mixes_oriented_and_translation_only_pairs() -> None:
    rng = np.random.default_rng(5)
    link = random_chain(rng, ("revolute",), scales=(1.0,))
    q = rng.uniform(-1.2, 1.2, (90, 2))
    z = np.stack([add_noise(link(q[:, [0]]), rng, SIGMA_T, SIGMA_R) for _ in range(2)])
    z[1, :, :3, :3] = np.nan  # the same joint, the second pair seen as positions only
    out = K.fit_subsets(q, z, subsets=[(), (0,), (1,), (0, 1)], sigma_t=SIGMA_T, sigma_r=SIGMA_R,
                        translation_only=[False, True])
    assert out.kinds[0] is JointKind.REVOLUTE
    assert out.moves[0].all() and not out.moves[1].any()
    fit = out.fits[(0,)]
    assert fit.usable.all() and fit.position_only.tolist() == [False, True]
    assert (fit.residual_sigma_t < 1.5 * SIGMA_T).all()


def test_two_parallel_axes_are_fitted_as_parallel() -> None:
    """An elbow and a wrist pitch (UR5, SO-100): the common normal's direction is undetermined; the
    two-joint start of the summed angle about one axis finds them (it diverged to 368 mm at 10 mm noise)."""
    from scipy.spatial.transform import Rotation as R

    rng = np.random.default_rng(0)
    q = rng.uniform(-2, 2, (100, 2))
    pose = np.tile(np.eye(4), (100, 1, 1))
    for i, point in enumerate(((0.0, 0.0, 0.4), (0.39, 0.0, 0.4))):
        turn = np.tile(np.eye(4), (100, 1, 1))
        turn[:, :3, :3] = R.from_rotvec(np.array([0.0, 1.0, 0.0]) * q[:, i, None]).as_matrix()
        turn[:, :3, 3] = np.array(point) - turn[:, :3, :3] @ np.array(point)
        pose = pose @ turn
    home = np.eye(4)
    home[:3, 3] = (0.48, 0.1, 0.45)
    exact = pose @ home
    obs = exact.copy()
    obs[:, :3, 3] += rng.normal(0, 0.01, (100, 3))
    obs[:, :3, :3] = obs[:, :3, :3] @ R.from_rotvec(rng.normal(0, 0.02, (100, 3))).as_matrix()
    fit = K.fit_kinematic(q, obs[None], kinds=["revolute"] * 2, sigma_t=0.01, sigma_r=0.02)
    assert fit.usable[0]
    pred = K.predict(fit, q)[0]
    assert np.median(np.linalg.norm(pred[:, :3, 3] - exact[:, :3, 3], axis=1)) < 0.006
    axes = fit.joint_frames[0, :, :3, 2]
    assert abs(axes[0] @ axes[1]) > 0.999


@pytest.mark.parametrize(("kinds", "swap", "translation_only"), [
    ((), False, False), (("revolute",), False, False), (("prismatic", "revolute"), True, False),
    (("revolute", "revolute", "revolute"), False, True)])
def test_a_single_model_predicts_one_command_exactly_as_the_batch_call(kinds: tuple[str, ...], swap: bool,
                                                                      translation_only: bool) -> None:
    """`SingleModel` (the monitor's per-step path) gives the same numbers, bit for bit, as `predict`
    and `translation_variance`, and asks for the same input."""
    rng = np.random.default_rng(7)
    chain = random_chain(rng, kinds, scales=[1.0 if kd == "revolute" else 0.2 for kd in kinds])
    q = rng.uniform(-1.2, 1.2, (60, len(kinds)))
    x = q[:, ::-1] if swap else q
    fit = K.fit_kinematic(x, add_noise(chain(q), rng, SIGMA_T, SIGMA_R)[None],
                          kinds=tuple(kinds[::-1]) if swap else kinds, sigma_t=SIGMA_T, sigma_r=SIGMA_R,
                          translation_only=translation_only)
    single = K.SingleModel(fit)
    for command in rng.uniform(-2.0, 2.0, (6, len(kinds))):
        for _ in range(2):  # the second call is the remembered forward pass
            assert np.array_equal(single.predict(command), K.predict(fit, command[None])[0, 0])
            assert single.translation_variance(command) == K.translation_variance(fit, command[None])[0, 0]
    if kinds:
        with pytest.raises(KinematicInputError, match="non-finite"):
            single.predict(np.full(len(kinds), np.nan))
