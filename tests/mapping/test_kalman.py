import numpy as np
import pytest

from mapping import (
    Belief,
    CameraModel,
    GPParams,
    Grid,
    gaussian_random_field,
    predict_covariance,
    roi_trace,
    trace_reduction,
    update,
)

CAM = CameraModel()


def _random_poses(grid: Grid, rng: np.random.Generator, n: int) -> list[tuple[float, float, float]]:
    xs = rng.uniform(0, grid.width_m, n)
    ys = rng.uniform(0, grid.height_m, n)
    hs = rng.choice([8.0, 14.0], n)
    return list(zip(xs, ys, hs, strict=True))


def test_sequential_updates_equal_the_batch_gp_posterior():
    grid = Grid(10, 10, 4.0)
    params = GPParams()
    rng = np.random.default_rng(0)
    truth = gaussian_random_field(grid, rng).ravel()
    belief = Belief.prior(grid, params)
    prior_mean, prior_cov = belief.mean.copy(), belief.cov.copy()
    hs, zs, rs = [], [], []
    for pose in _random_poses(grid, rng, 12):
        model = CAM.measurement_model(grid, *pose)
        z = model.simulate(truth, rng)
        belief = update(belief, model, z)
        hs.append(model.dense(grid.n_cells))
        zs.append(z)
        rs.append(np.full(len(z), model.noise_variance))
    h, z, r = np.vstack(hs), np.concatenate(zs), np.concatenate(rs)
    s = h @ prior_cov @ h.T + np.diag(r)
    gain = np.linalg.solve(s, h @ prior_cov).T
    batch_mean = prior_mean + gain @ (z - h @ prior_mean)
    batch_cov = prior_cov - gain @ h @ prior_cov
    assert np.linalg.norm(belief.cov - batch_cov) / np.linalg.norm(batch_cov) <= 1e-8
    assert np.linalg.norm(belief.mean - batch_mean) / np.linalg.norm(batch_mean) <= 1e-8


def test_a_thousand_updates_keep_P_symmetric_psd_and_traces_non_increasing():
    grid = Grid(15, 15, 2.5)
    rng = np.random.default_rng(1)
    truth = gaussian_random_field(grid, rng).ravel()
    belief = Belief.prior(grid, GPParams())
    roi = truth >= 0.4
    trace, roi_tr = roi_trace(belief.cov), roi_trace(belief.cov, roi)
    for pose in _random_poses(grid, rng, 1000):
        model = CAM.measurement_model(grid, *pose)
        belief = update(belief, model, model.simulate(truth, rng))
        new_trace, new_roi = roi_trace(belief.cov), roi_trace(belief.cov, roi)
        assert new_trace <= trace + 1e-12
        assert new_roi <= roi_tr + 1e-12
        trace, roi_tr = new_trace, new_roi
    np.testing.assert_array_equal(belief.cov, belief.cov.T)
    eig = np.linalg.eigvalsh(belief.cov)
    assert eig.min() > 0, f"P lost positive definiteness: min eigenvalue {eig.min():.3e}"
    assert np.all(np.diag(belief.cov) > 0)
    # After 1000 images the map has learned the field.
    assert np.sqrt(np.mean((belief.mean - truth) ** 2)) < 0.05


def test_prediction_matches_update_and_ignores_z():
    grid = Grid(15, 15, 2.5)
    prior = Belief.prior(grid, GPParams())
    model = CAM.measurement_model(grid, 20.0, 12.0, 14.0)
    predicted = predict_covariance(prior.cov, model)
    for z in (np.zeros(model.n_measurements), np.ones(model.n_measurements) * 3.0):
        np.testing.assert_array_equal(update(prior, model, z).cov, predicted)
    mask = np.zeros(grid.n_cells, dtype=bool)
    mask[::3] = True
    assert trace_reduction(prior.cov, model, mask) == pytest.approx(
        roi_trace(prior.cov, mask) - roi_trace(predicted, mask), rel=1e-12
    )
    assert trace_reduction(prior.cov, model) == pytest.approx(np.trace(prior.cov) - np.trace(predicted), rel=1e-12)


def test_update_does_not_touch_the_input_and_returns_read_only_arrays():
    grid = Grid(6, 6, 2.0)
    prior = Belief.prior(grid, GPParams())
    mean0, cov0 = prior.mean.copy(), prior.cov.copy()
    model = CAM.measurement_model(grid, 6.0, 6.0, 8.0)
    post = update(prior, model, np.full(model.n_measurements, 0.9))
    np.testing.assert_array_equal(prior.mean, mean0)
    np.testing.assert_array_equal(prior.cov, cov0)
    for arr in (post.mean, post.cov, prior.mean, prior.cov):
        with pytest.raises(ValueError):
            arr[0] = 1.0
    assert post.mean[grid.n_cells // 2] > 0.5


def test_updates_by_pose_chain_and_predict_the_next_image():
    grid = Grid(8, 8, 2.5)
    before = Belief.prior(grid, GPParams())
    cov0 = before.cov.copy()
    model = CAM.measurement_model(grid, 10.0, 10.0, 8.0)
    after = update(before, model, np.full(model.n_measurements, 0.2))
    assert after is not before
    np.testing.assert_array_equal(before.cov, cov0)
    assert roi_trace(after.cov) < roi_trace(before.cov)
    again = update(after, model, np.full(model.n_measurements, 0.3))
    np.testing.assert_array_equal(predict_covariance(after.cov, model), again.cov)
    assert roi_trace(again.cov) < roi_trace(after.cov)


def test_bad_measurements_are_rejected():
    grid = Grid(4, 4, 2.0)
    prior = Belief.prior(grid, GPParams())
    model = CAM.measurement_model(grid, 4.0, 4.0, 8.0)
    with pytest.raises(ValueError, match="shape"):
        update(prior, model, np.zeros(model.n_measurements + 1))
    with pytest.raises(ValueError, match="NaN"):
        update(prior, model, np.full(model.n_measurements, np.nan))


def test_pose_outside_the_map_is_a_no_op():
    grid = Grid(4, 4, 2.0)
    prior = Belief.prior(grid, GPParams())
    model = CAM.measurement_model(grid, 100.0, 100.0, 8.0)
    assert update(prior, model, np.zeros(0)) is prior
    assert trace_reduction(prior.cov, model) == 0.0
