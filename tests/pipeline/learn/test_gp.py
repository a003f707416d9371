from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from pipeline.errors import BodySchemaError, ConfigError
from pipeline.learn.gp import (
    BatchFit,
    GPGrid,
    InsufficientDataError,
    evaluate,
    fit_batch,
    heldout_errors,
    loo_errors,
    loo_residuals,
    predict,
    predict_mean,
)
from pipeline.transforms import geodesic_angle, transform_from_vector, vector_from_transform

if TYPE_CHECKING:
    from sklearn.gaussian_process import GaussianProcessRegressor


def chain_targets(q: np.ndarray, *, noise: float, rng: np.random.Generator) -> np.ndarray:
    """Transform vectors ``(4, n, 12)`` of four kinds of part pairs for joint angles ``q (n, 2)``.

    0: moved by joint 0 only; 1: moved by both joints; 2: rigid (moved by neither); 3: moved by
    joint 0 turning twice as fast (a shorter length scale)."""
    axes = np.array([[0.0, 0.0, 1.0], [0.0, 1.0, 0.0]])
    lever = np.array([0.3, 0.1, 0.05])

    def turn(axis: np.ndarray, angle: np.ndarray) -> np.ndarray:
        out = np.tile(np.eye(4), (angle.size, 1, 1))
        out[:, :3, :3] = Rotation.from_rotvec(angle[:, None] * axis).as_matrix()
        out[:, :3, 3] = lever
        return out

    fixed = np.tile(np.eye(4), (q.shape[0], 1, 1))
    fixed[:, :3, :3] = Rotation.from_rotvec([0.3, -0.2, 0.5]).as_matrix()
    fixed[:, :3, 3] = [0.1, 0.2, 0.3]
    poses = [turn(axes[0], q[:, 0]), turn(axes[0], q[:, 0]) @ turn(axes[1], q[:, 1]), fixed,
             turn(axes[1], 2.0 * q[:, 0])]
    y = np.stack([vector_from_transform(p) for p in poses])
    return y + noise * rng.normal(size=y.shape)


def sklearn_model(fit: BatchFit, k: int, x: np.ndarray, y: np.ndarray) -> GaussianProcessRegressor:
    """scikit-learn's GP with model ``k``'s hyperparameters, fitted to its centred rows (scikit-learn is
    imported here: at the module's top it was 2.7 s of every test worker's collection)."""
    from sklearn.gaussian_process import GaussianProcessRegressor
    from sklearn.gaussian_process.kernels import RBF, WhiteKernel
    from sklearn.gaussian_process.kernels import ConstantKernel as Constant

    c, lam, length = fit.amplitude[k], fit.noise_ratio[k], fit.length_scale[k]
    kernel = Constant(c, "fixed") * RBF(length, "fixed") + WhiteKernel(c * lam, "fixed")
    gp = GaussianProcessRegressor(kernel=kernel, alpha=0.0, optimizer=None, normalize_y=False)
    rows = fit.mask[k]
    return gp.fit(x[rows], y[rows] - fit.target_mean[k])


@pytest.fixture
def data() -> dict[str, np.ndarray]:
    rng = np.random.default_rng(7)
    n, k = 60, 12
    q = rng.uniform(-1.5, 1.5, (n + k, 2))
    y = chain_targets(q, noise=0.01, rng=rng)
    mask = rng.random((4, n + k)) > 0.2
    mask[2] = mask[1]  # identical masks share their factorisation
    return {"x": q[:n], "y": y[:, :n], "mask": mask[:, :n], "x_test": q[n:], "y_test": y[:, n:],
            "mask_test": mask[:, n:]}


def test_tiny_noise_gp_interpolates_its_training_data() -> None:
    rng = np.random.default_rng(0)
    q = np.sort(rng.uniform(-1.5, 1.5, (25, 1)), axis=0)
    y = chain_targets(np.hstack([q, q]), noise=0.0, rng=rng)
    mask = np.ones((4, 25), dtype=bool)
    mask[1, ::3] = False
    fit = fit_batch(q, y, mask=mask, grid=GPGrid(length_scales=(0.7,), noise_ratios=(1e-9,)))
    mean, var = predict(fit, q)
    for k in range(4):
        rows = mask[k]
        assert np.max(np.abs(mean[k][rows] - y[k][rows])) < 1e-5
        assert np.all(var[k][rows] < 1e-6 * max(fit.amplitude[k], 1e-12) + 1e-12)


def test_fixed_hyperparameters_agree_with_sklearn(data: dict[str, np.ndarray]) -> None:
    x, y, mask = data["x"], data["y"], data["mask"]
    fit = fit_batch(x, y, mask=mask)
    mean, var = predict(fit, data["x_test"], include_noise=True)
    latent_mean, latent_var = predict(fit, data["x_test"])
    y_test = np.where(data["mask_test"][..., None], data["y_test"], np.nan)  # unobserved: never read
    ours = evaluate(fit, data["x_test"], y_test, mask=data["mask_test"])
    reference = np.empty_like(mean)
    for k in range(fit.n_models):
        gp = sklearn_model(fit, k, x, y[k])
        sk_mean, sk_std = gp.predict(data["x_test"], return_std=True)
        reference[k] = sk_mean + fit.target_mean[k]
        np.testing.assert_allclose(mean[k], reference[k], atol=1e-8)
        np.testing.assert_allclose(var[k], sk_std[:, 0] ** 2, rtol=1e-6, atol=1e-12)
        np.testing.assert_allclose(fit.log_marginal_likelihood[k], gp.log_marginal_likelihood_value_, rtol=1e-8)
    np.testing.assert_array_equal(latent_mean, mean)
    np.testing.assert_allclose(predict_mean(fit, data["x_test"], models=[2, 0]), mean[[2, 0]], atol=1e-12)
    np.testing.assert_allclose(var - latent_var, np.broadcast_to(fit.noise_variance[:, None], var.shape), rtol=1e-9)
    theirs = heldout_errors(reference, y_test, mask=data["mask_test"])
    for name in ("translation", "rotation", "eq6"):
        np.testing.assert_allclose(getattr(ours, name), getattr(theirs, name), atol=1e-6, rtol=0)
    assert np.all(ours.n_samples == data["mask_test"].sum(axis=1))


def test_grid_log_marginal_likelihood_matches_sklearn_at_every_point(data: dict[str, np.ndarray]) -> None:
    from sklearn.gaussian_process import GaussianProcessRegressor
    from sklearn.gaussian_process.kernels import RBF, WhiteKernel
    from sklearn.gaussian_process.kernels import ConstantKernel as Constant

    x, y, mask = data["x"], data["y"], data["mask"]
    grid = GPGrid(length_scales=(0.3, 1.0, 4.0), noise_ratios=(1e-5, 1e-2, 1.0))
    fit = fit_batch(x, y, mask=mask, grid=grid)
    k = 1
    rows = mask[k]
    yc = y[k][rows] - fit.target_mean[k]
    for a, length in enumerate(grid.length_scales):
        for j, lam in enumerate(grid.noise_ratios):
            corr = RBF(length)(x[rows]) + lam * np.eye(rows.sum())
            c = np.sum(yc * np.linalg.solve(corr, yc)) / yc.size  # the amplitude in closed form
            gp = GaussianProcessRegressor(Constant(c) * RBF(length) + WhiteKernel(c * lam), alpha=0.0,
                                          optimizer=None).fit(x[rows], yc)
            np.testing.assert_allclose(fit.lml_grid[k, a, j], gp.log_marginal_likelihood_value_, rtol=1e-7)


def test_threads_do_not_change_the_result(data: dict[str, np.ndarray]) -> None:
    one = fit_batch(data["x"], data["y"], mask=data["mask"])
    two = fit_batch(data["x"], data["y"], mask=data["mask"], n_threads=2)
    np.testing.assert_array_equal(one.lml_grid, two.lml_grid)
    np.testing.assert_array_equal(one.weights, two.weights)


def test_closed_form_loo_residuals_match_refits(data: dict[str, np.ndarray]) -> None:
    x, y, mask = data["x"], data["y"], data["mask"]
    fit = fit_batch(x, y, mask=mask)
    loo = loo_residuals(fit)
    assert np.all(np.isnan(loo[~mask]))
    for k in (0, 1):
        rows = np.flatnonzero(mask[k])
        gp = sklearn_model(fit, k, x, y[k])
        for i in rows[:10]:
            keep = np.setdiff1d(rows, [i])
            refit = type(gp)(kernel=gp.kernel, alpha=0.0, optimizer=None).fit(
                x[keep], y[k][keep] - fit.target_mean[k])
            brute = y[k][i] - fit.target_mean[k] - refit.predict(x[i:i + 1])[0]
            np.testing.assert_allclose(loo[k, i], brute, atol=1e-9)
    errors = loo_errors(fit, y)
    assert np.all(errors.n_samples == mask.sum(axis=1))
    assert np.all(errors.translation > 0)


def test_rigid_loo_re_estimates_the_mean() -> None:
    rng = np.random.default_rng(3)
    y = rng.normal(size=(1, 9, 12))
    fit = fit_batch(np.zeros((9, 0)), y)
    brute = [y[0, i] - np.delete(y[0], i, axis=0).mean(axis=0) for i in range(9)]
    np.testing.assert_allclose(loo_residuals(fit)[0], brute, atol=1e-12)


def test_marginal_likelihood_picks_sensible_length_scales() -> None:
    rng = np.random.default_rng(1)
    q = rng.uniform(-1.5, 1.5, (80, 2))
    y = chain_targets(q, noise=0.005, rng=rng)
    one = fit_batch(q[:, :1], y)  # joint 0 only
    both = fit_batch(q, y)  # joints 0 and 1
    # the pair moved by joint 0 alone: the smaller subset explains it better
    assert one.log_marginal_likelihood[0] > both.log_marginal_likelihood[0]
    # the pair moved by both joints needs both
    assert both.log_marginal_likelihood[1] > one.log_marginal_likelihood[1]
    # a sinusoid in the joint angle: a length scale near a radian; twice the speed, a shorter one
    assert 0.5 <= one.length_scale[0] <= 4.0
    assert one.length_scale[3] < one.length_scale[0]
    # targets that do not depend on the input: the longest length scale, as much noise as allowed
    assert one.length_scale[2] >= 8.0
    assert one.noise_ratio[2] == max(one.grid.noise_ratios)
    # and the noise variance is found: 0.005^2 per component
    assert 0.3 < np.sqrt(one.noise_variance[0]) / 0.005 < 3.0


def test_masks_give_the_same_result_as_fitting_the_masked_rows_alone() -> None:
    rng = np.random.default_rng(2)
    n = 70
    q = rng.uniform(-1.5, 1.5, (n, 2))
    y = chain_targets(q, noise=0.01, rng=rng)
    y = np.concatenate([y, y[:2]])  # six models
    mask = rng.random((6, n)) > 0.15
    mask[3] = mask[0]  # shared masks
    mask[4] = rng.random(n) > 0.7  # drops most rows: its own factorisation
    mask[5] = True
    y_missing = np.where(mask[..., None], y, np.nan)  # values off the mask are never read
    x_new = rng.uniform(-1.5, 1.5, (9, 2))
    for cols in ([0], [0, 1]):  # low-rank and Schur-complement routes
        fit = fit_batch(q[:, cols], y_missing, mask=mask)
        mean, var = predict(fit, x_new[:, cols])
        loo = loo_residuals(fit)
        for k in range(6):
            rows = mask[k]
            alone = fit_batch(q[rows][:, cols], y[k][rows][None])
            # equal to round-off (1e-7: the factorisations' order differs between BLAS kernels, 1.3e-8 seen
            # on one CPU); at noise ratios below 1e-6 (the grid reaches 1e-8 for sub-millimetre data)
            # R + lambda I is ill-conditioned and the masked routes agree to 1e-6
            tiny = np.asarray(fit.grid.noise_ratios) < 1e-6
            np.testing.assert_allclose(fit.lml_grid[k][:, ~tiny], alone.lml_grid[0][:, ~tiny], rtol=1e-7)
            np.testing.assert_allclose(fit.lml_grid[k][:, tiny], alone.lml_grid[0][:, tiny], rtol=1e-6)
            assert fit.length_scale[k] == alone.length_scale[0]
            assert fit.noise_ratio[k] == alone.noise_ratio[0]
            mean_alone, var_alone = predict(alone, x_new[:, cols])
            np.testing.assert_allclose(mean[k], mean_alone[0], atol=1e-9)
            np.testing.assert_allclose(var[k], var_alone[0], rtol=1e-7, atol=1e-14)
            np.testing.assert_allclose(loo[k][rows], loo_residuals(alone)[0], atol=1e-9)


def test_rigid_model_is_the_chordal_mean() -> None:
    rng = np.random.default_rng(4)
    true = Rotation.from_rotvec([0.4, -1.1, 2.0])
    n = 300
    noisy = (true * Rotation.from_rotvec(rng.normal(0.0, 0.05, (n, 3)))).as_matrix()
    transforms = np.tile(np.eye(4), (n, 1, 1))
    transforms[:, :3, :3] = noisy
    transforms[:, :3, 3] = [0.2, 0.0, -0.1] + 0.01 * rng.normal(size=(n, 3))
    fit = fit_batch(np.zeros((n, 0)), vector_from_transform(transforms)[None])
    assert fit.is_rigid
    mean, var = predict(fit, np.zeros((3, 0)))
    assert mean.shape == (1, 3, 12) and var.shape == (1, 3)
    rigid = transform_from_vector(mean[0, 0])
    assert geodesic_angle(rigid[:3, :3], true.as_matrix()) < 0.01
    assert np.linalg.det(rigid[:3, :3]) == pytest.approx(1.0)
    np.testing.assert_allclose(rigid[:3, 3], [0.2, 0.0, -0.1], atol=0.003)


def test_predictions_become_proper_rotations(data: dict[str, np.ndarray]) -> None:
    fit = fit_batch(data["x"], data["y"], mask=data["mask"])
    mean, _ = predict(fit, data["x_test"], models=[1])
    transforms = transform_from_vector(mean[0])
    rot = transforms[:, :3, :3]
    np.testing.assert_allclose(rot @ np.swapaxes(rot, 1, 2), np.tile(np.eye(3), (len(rot), 1, 1)), atol=1e-12)
    np.testing.assert_allclose(np.linalg.det(rot), 1.0, atol=1e-12)
    np.testing.assert_allclose(transforms[:, 3], np.tile([0.0, 0.0, 0.0, 1.0], (len(rot), 1)))


def test_heldout_errors_of_known_offsets() -> None:
    observed = np.tile(np.eye(4), (1, 2, 1, 1))
    predicted = observed.copy()
    predicted[0, 0, :3, :3] = Rotation.from_rotvec([0.0, 0.0, 0.1]).as_matrix()
    predicted[0, 1, :3, 3] = [0.03, 0.04, 0.0]
    errors = heldout_errors(vector_from_transform(predicted), vector_from_transform(observed))
    np.testing.assert_allclose(errors.translation, [0.025])
    np.testing.assert_allclose(errors.rotation, [0.05])
    eq6_first = np.sqrt(2 * np.sin(0.1) ** 2 + 2 * (1 - np.cos(0.1)) ** 2) / 12
    np.testing.assert_allclose(errors.eq6, [(eq6_first + 0.05 / 12) / 2])
    assert errors.is_valid(max_translation=0.03, max_rotation=0.06).tolist() == [True]
    assert errors.is_valid(max_translation=0.02, max_rotation=0.06).tolist() == [False]
    masked = heldout_errors(vector_from_transform(predicted), vector_from_transform(observed),
                            mask=[[True, False]])
    np.testing.assert_allclose([masked.translation[0], masked.rotation[0]], [0.0, 0.1])


def test_geodesic_angle_is_accurate_for_small_angles() -> None:
    for angle in (1e-9, 1e-5, 0.3, 3.0):
        rot = Rotation.from_rotvec([angle, 0.0, 0.0]).as_matrix()
        assert geodesic_angle(np.eye(3), rot) == pytest.approx(angle, rel=1e-7)


def test_errors_name_the_problem() -> None:
    x = np.zeros((5, 1))
    y = np.zeros((2, 5, 12))
    mask = np.ones((2, 5), dtype=bool)
    mask[1, 1:] = False
    with pytest.raises(InsufficientDataError, match=r"model 1 \(1 rows\).*seen together less than twice"):
        fit_batch(x, y, mask=mask)
    assert issubclass(InsufficientDataError, BodySchemaError)
    with pytest.raises(ConfigError, match="GPGrid.noise_ratios must be finite and > 0"):
        GPGrid(noise_ratios=(1e-3, -1.0))
    with pytest.raises(ValueError, match=r"Y must be \(m, 5, 12\)"):
        fit_batch(x, np.zeros((2, 4, 12)))
    with pytest.raises(ValueError, match="mask those rows out"):
        fit_batch(x, np.full((2, 5, 12), np.nan))
    fit = fit_batch(x + np.arange(5)[:, None], np.random.default_rng(0).normal(size=(2, 5, 12)))
    with pytest.raises(ValueError, match=r"X_new must be \(k, 1\)"):
        predict(fit, np.zeros((3, 2)))
