import math

import numpy as np
import pytest

from mapping import GPParams, Grid, Observations, fit_hyperparameters, matern32, prior_covariance


def test_matern32_values():
    assert float(matern32(np.array(0.0), 1.82, 3.67)) == pytest.approx(1.82)
    s = math.sqrt(3.0)
    assert float(matern32(np.array(3.67), 1.82, 3.67)) == pytest.approx(1.82 * (1 + s) * math.exp(-s))
    d = np.linspace(0, 20, 50)
    assert np.all(np.diff(matern32(d, 1.0, 2.0)) < 0)


def test_prior_covariance_is_symmetric_positive_definite():
    g = Grid(15, 15, 2.5)
    k = prior_covariance(g, GPParams())
    assert k.shape == (225, 225)
    np.testing.assert_array_equal(k, k.T)
    np.testing.assert_allclose(np.diag(k), 1.82)
    assert np.linalg.eigvalsh(k).min() > 0
    # Neighbouring cells are 2.5 m apart.
    assert k[0, 1] == pytest.approx(float(matern32(np.array(2.5), 1.82, 3.67)))


@pytest.mark.parametrize("field", ["variance", "lengthscale_m"])
def test_bad_gp_params_rejected(field):
    with pytest.raises(ValueError, match=f"gp: {field}"):
        GPParams(**{field: 0.0})


def test_ml2_fit_recovers_known_hyperparameters_within_15_percent():
    rng = np.random.default_rng(3)
    g = Grid(20, 20, 2.0)
    truth = dict(variance=0.8, lengthscale_m=5.0, noise=0.01)
    k = prior_covariance(g, GPParams(variance=truth["variance"], lengthscale_m=truth["lengthscale_m"]))
    chol = np.linalg.cholesky(k + 1e-10 * np.eye(g.n_cells))
    datasets = []
    for _ in range(12):
        x = 0.5 + chol @ rng.standard_normal(g.n_cells)
        cells = np.sort(rng.choice(g.n_cells, size=150, replace=False))
        z = x[cells] + math.sqrt(truth["noise"]) * rng.standard_normal(len(cells))
        datasets.append(Observations(cells, np.eye(len(cells)), z))
    fit = fit_hyperparameters(g, datasets, rng=np.random.default_rng(0), restarts=1)
    assert fit.variance == pytest.approx(truth["variance"], rel=0.15)
    assert fit.lengthscale_m == pytest.approx(truth["lengthscale_m"], rel=0.15)
    assert fit.noise_variance == pytest.approx(truth["noise"], rel=0.15)
    assert fit.mean == pytest.approx(0.5, abs=0.3)
    assert fit.n_observations == 12 * 150


def test_ml2_fit_rejects_too_little_data():
    g = Grid(3, 3, 1.0)
    with pytest.raises(ValueError, match="at least 3 observations"):
        fit_hyperparameters(g, [Observations(np.array([0, 1]), np.eye(2), np.array([0.1, 0.2]))])
    with pytest.raises(ValueError, match="at least one dataset"):
        fit_hyperparameters(g, [])
