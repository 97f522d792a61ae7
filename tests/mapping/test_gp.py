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


def test_fit_fields_recovers_the_prior_of_exact_draws() -> None:
    """Twenty exact draws of a known prior, every cell observed without noise: σ², ℓ and μ₀ come back."""
    from mapping import fit_fields

    g = Grid(12, 12, 2.5)
    truth = GPParams(variance=0.06, lengthscale_m=6.0, mean=0.4)
    chol = np.linalg.cholesky(prior_covariance(g, truth) + 1e-10 * np.eye(g.n_cells))
    rng = np.random.default_rng(4)
    fields = np.array([truth.mean + chol @ rng.standard_normal(g.n_cells) for _ in range(20)]).reshape(20, 12, 12)
    fit = fit_fields(g, fields, rng=np.random.default_rng(0))
    assert fit.variance == pytest.approx(truth.variance, rel=0.25)
    assert fit.lengthscale_m == pytest.approx(truth.lengthscale_m, rel=0.15)
    assert fit.mean == pytest.approx(truth.mean, abs=0.1)
    assert fit.n_observations == 20 * g.n_cells and fit.params == GPParams(fit.variance, fit.lengthscale_m, fit.mean)
    with pytest.raises(ValueError, match="fields have 143 cells, the grid 144"):
        fit_fields(g, fields.reshape(20, -1)[:, :143])


def test_fit_rejects_mixed_noise_and_bad_bounds() -> None:
    g = Grid(3, 3, 1.0)
    cells = np.arange(4)
    known = Observations(cells, np.eye(4), np.array([0.1, 0.2, 0.3, 0.4]), np.full(4, 0.01))
    unknown = Observations(cells, np.eye(4), np.array([0.1, 0.2, 0.3, 0.4]))
    with pytest.raises(ValueError, match="either every dataset gives its noise variances or none does"):
        fit_hyperparameters(g, [known, unknown])
    with pytest.raises(ValueError, match=r"variance_bounds must be 0 < low ≤ high, got \[1.0, 0.5\]"):
        fit_hyperparameters(g, [known], variance_bounds=(1.0, 0.5))
