"""The onboard refit of the prior (mapping/refit.py) and the ML-II likelihood it maximises."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import scipy.stats

from mapping import (
    CameraModel,
    GPParams,
    Grid,
    MeasurementModel,
    PriorRefit,
    Refit,
    RefitConfig,
    fit_hyperparameters,
    image_observations,
    prior_covariance,
    refitted_belief,
    update,
)

GRID = Grid(15, 15, 2.5)
CAMERA = CameraModel()
SURVEY = [(x, y, 8.0) for y in (4.0, 12.0, 20.0, 28.0, 35.0) for x in (4.0, 12.0, 20.0, 28.0, 35.0)]
"""25 images at 8 m, 9 cells each: every cell of the 15 × 15 map seen about once."""


def draw(params: GPParams, seed: int, grid: Grid = GRID) -> np.ndarray:
    """One exact draw ``[N]`` of the GP prior."""
    chol = np.linalg.cholesky(prior_covariance(grid, params) + 1e-10 * np.eye(grid.n_cells))
    return params.mean + chol @ np.random.default_rng(seed).standard_normal(grid.n_cells)


def images(truth: np.ndarray, poses: list[tuple[float, float, float]], seed: int,
           grid: Grid = GRID) -> list[tuple[MeasurementModel, np.ndarray]]:
    rng = np.random.default_rng(seed)
    models = [CAMERA.measurement_model(grid, *p) for p in poses]
    return [(m, m.simulate(truth, rng)) for m in models]


def dense_log_likelihood(grid: Grid, taken: list[tuple[MeasurementModel, np.ndarray]], params: GPParams,
                         noise: float | None) -> float:
    """``log N(z | μ₀ H1, H K Hᵀ + R)`` written out densely over the whole grid (``noise None``: the cameras')."""
    h = np.vstack([m.dense(grid.n_cells) for m, _ in taken])
    z = np.concatenate([v for _, v in taken])
    r = np.concatenate([np.full(m.n_measurements, m.noise_variance if noise is None else noise) for m, _ in taken])
    s = h @ prior_covariance(grid, params) @ h.T + np.diag(r)
    return float(scipy.stats.multivariate_normal(params.mean * h.sum(axis=1), s).logpdf(z))


@pytest.mark.parametrize(("poses", "known"), [
    (SURVEY[:3], True),  # fewer values (27) than cells touched: p = m
    ([*SURVEY[:6], *SURVEY[:6], (10.0, 10.0, 14.0), (20.0, 20.0, 14.0)], True),  # more values than cells: p = k
    (SURVEY[:6], False),  # one noise variance fitted
])
def test_reported_likelihood_is_the_dense_gaussian_at_the_optimum(poses, known) -> None:
    """The information form (QR of the whitened H, Woodbury, Sylvester) equals the m × m Gaussian."""
    truth = draw(GPParams(0.05, 5.0, 0.5), 1)
    taken = images(truth, poses, 2)
    data = image_observations([m for m, _ in taken], [z for _, z in taken], known_noise=known)
    fit = fit_hyperparameters(GRID, [data], initial=(0.05, 5.0, 0.04), restarts=0)
    params = GPParams(fit.variance, fit.lengthscale_m, fit.mean)
    dense = dense_log_likelihood(GRID, taken, params, None if known else fit.noise_variance)
    assert fit.log_marginal_likelihood == pytest.approx(dense, rel=1e-9, abs=1e-8)
    if known:
        assert fit.noise_variance == pytest.approx(np.mean(data.noise_variance))


def test_the_gls_mean_maximises_the_likelihood_over_the_mean() -> None:
    taken = images(draw(GPParams(0.05, 5.0, 0.3), 3), SURVEY[:10], 4)
    data = image_observations([m for m, _ in taken], [z for _, z in taken], known_noise=True)
    free = fit_hyperparameters(GRID, [data], restarts=0)
    for shifted in (free.mean - 0.05, free.mean + 0.05):
        pinned = fit_hyperparameters(GRID, [data], mean=shifted, initial=(free.variance, free.lengthscale_m, 0.0),
                                     restarts=0)
        assert pinned.mean == shifted
        assert pinned.log_marginal_likelihood < free.log_marginal_likelihood


def test_image_observations_carry_each_images_noise() -> None:
    low, high = CAMERA.measurement_model(GRID, 10, 10, 8), CAMERA.measurement_model(GRID, 20, 20, 14)
    obs = image_observations([low, high], [np.zeros(low.n_measurements), np.zeros(high.n_measurements)],
                             known_noise=True)
    assert obs.noise_variance is not None
    np.testing.assert_array_equal(obs.noise_variance[:low.n_measurements], low.noise_variance)
    np.testing.assert_array_equal(obs.noise_variance[low.n_measurements:], high.noise_variance)
    assert image_observations([low], [np.zeros(low.n_measurements)]).noise_variance is None


def test_refit_tells_short_from_long_length_scales() -> None:
    """Fields drawn at ℓ = 3 m and 12 m, a prior configured at 6 m: the refit moves ℓ towards each truth."""
    configured = GPParams(0.05, 6.0, 0.5)
    fitted = {}
    for ell in (3.0, 12.0):
        refit = PriorRefit(GRID, RefitConfig(after_images=25), configured,
                           images(draw(GPParams(0.05, ell, 0.5), 1), SURVEY, 5))
        out = refit.refit()
        assert out.error is None and out.previous == configured and refit.prior == out.prior
        assert out.prior.mean == configured.mean  # only σ² and ℓ are refitted
        fitted[ell] = out.prior
    assert fitted[3.0].lengthscale_m == pytest.approx(3.0, rel=0.2)
    assert fitted[12.0].lengthscale_m > 1.3 * configured.lengthscale_m
    assert fitted[3.0].variance == pytest.approx(0.05, rel=0.5)


def test_refit_stays_within_its_bounds_and_says_when_it_hits_one() -> None:
    config = RefitConfig(after_images=25, variance_bounds=(0.01, 0.02), lengthscale_bounds_m=(4.0, 5.0),
                         restarts=0)
    refit = PriorRefit(GRID, config, GPParams(1.82, 3.67, 0.5), images(draw(GPParams(0.05, 12.0, 0.5), 1), SURVEY, 5))
    out = refit.refit()
    assert 0.01 <= out.prior.variance <= 0.02 and 4.0 <= out.prior.lengthscale_m <= 5.0
    assert out.at_bounds == ("variance", "lengthscale_m")
    assert RefitConfig().lengthscale_range_m(GRID) == (2.5, 75.0)


def test_refits_follow_the_schedule_and_rebuild_the_map_from_every_image() -> None:
    config = RefitConfig(after_images=3, every_images=2, restarts=0)
    assert [n for n in range(1, 10) if config.due(n)] == [3, 5, 7, 9]
    assert [n for n in range(1, 10) if RefitConfig(after_images=4, every_images=0).due(n)] == [4]
    prior = GPParams(0.05, 5.0, 0.5)
    refit = PriorRefit(GRID, config, prior)
    belief = refitted_belief(GRID, prior, [], [])
    outcomes = []
    for model, z in images(draw(prior, 6), SURVEY[:5], 7):
        belief = update(belief, model, z)
        outcome = refit.add(model, z)
        outcomes.append(outcome)
        if outcome is not None:
            belief = refit.belief()
    assert [o is not None for o in outcomes] == [False, False, True, False, True]
    assert [o.images for o in outcomes if o is not None] == [3, 5]
    assert outcomes[4].previous == outcomes[2].prior  # each refit starts from the last one
    taken = images(draw(prior, 6), SURVEY[:5], 7)
    again = refitted_belief(GRID, refit.prior, [m for m, _ in taken], [z for _, z in taken])
    np.testing.assert_array_equal(again.mean, belief.mean)
    np.testing.assert_array_equal(again.cov, belief.cov)


def test_rebuilding_under_the_same_prior_is_the_live_map_bit_for_bit() -> None:
    prior = GPParams(0.05, 5.0, 0.5)
    taken = images(draw(prior, 8), SURVEY[:6], 9)
    live = refitted_belief(GRID, prior, [], [])
    for model, z in taken:
        live = update(live, model, z)
    rebuilt = PriorRefit(GRID, RefitConfig(), prior, taken).belief()
    np.testing.assert_array_equal(rebuilt.mean, live.mean)
    np.testing.assert_array_equal(rebuilt.cov, live.cov)


def test_a_fit_that_cannot_run_keeps_the_prior_and_says_why() -> None:
    one_value = MeasurementModel(np.array([0], dtype=np.intp), np.ones((1, 1)), 0.04, 8.0)
    prior = GPParams(0.05, 5.0, 0.5)
    refit = PriorRefit(GRID, RefitConfig(after_images=2), prior)
    assert refit.add(one_value, np.array([0.3])) is None
    out = refit.add(one_value, np.array([0.4]))
    assert out is not None and out.prior == prior and refit.prior == prior
    assert out.error is not None and "at least 3 observations" in out.error


def test_refit_record_round_trips_through_json() -> None:
    refit = PriorRefit(GRID, RefitConfig(after_images=6, restarts=0), GPParams(0.05, 5.0, 0.5),
                       images(draw(GPParams(0.05, 5.0, 0.5), 2), SURVEY[:6], 3))
    out = refit.refit()
    back = Refit.from_record(json.loads(json.dumps(out.record())))
    assert back.prior == out.prior and back.previous == out.previous and back.images == 6
    assert back.log_marginal_likelihood == out.log_marginal_likelihood and back.error is None


@pytest.mark.parametrize(("kwargs", "message"), [
    ({"after_images": 1}, "after_images must be an integer ≥ 2, got 1"),
    ({"every_images": -1}, "every_images must be an integer ≥ 0, got -1"),
    ({"variance_bounds": (0.5, 0.1)}, "variance_bounds must be [low, high] with 0 < low < high, got [0.5, 0.1]"),
    ({"lengthscale_bounds_m": (0.0, 10.0)}, "lengthscale_bounds_m must be [low, high]"),
    ({"restarts": -2}, "restarts must be an integer ≥ 0, got -2"),
])
def test_bad_refit_settings_are_one_line_errors(kwargs, message) -> None:
    with pytest.raises(ValueError) as info:
        RefitConfig(**kwargs)
    assert message in str(info.value) and "\n" not in str(info.value)


def test_refit_config_under_problem_gp_fit() -> None:
    from planning.config import ConfigError, from_mapping
    from planning.problem import ProblemConfig

    config = from_mapping(ProblemConfig, {"gp": {"variance": 0.05, "fit": {"after_images": 4}}}, path="problem")
    assert config.gp.fit == RefitConfig(after_images=4) and config.gp.params == GPParams(0.05, 3.67, 0.5)
    assert from_mapping(ProblemConfig, {}).gp.fit is None
    for fit, message in (({"after_image": 4}, "config: problem.gp.fit.after_image is not a known key; accepted: "
                                              "after_images, every_images"),
                         ({"after_images": 1}, "config: problem.gp.fit is invalid: gp fit: after_images must be"),
                         (True, "config: problem.gp.fit must be a mapping or null, got True")):
        with pytest.raises(ConfigError) as info:
            from_mapping(ProblemConfig, {"gp": {"fit": fit}}, path="problem")
        assert str(info.value).startswith(message), str(info.value)


def test_noise_variance_is_a_variance() -> None:
    """σ²(h) of the camera goes in as a variance (DESIGN §12: the reference used it as a standard deviation)."""
    model = CAMERA.measurement_model(GRID, 10, 10, 8)
    obs = image_observations([model], [np.zeros(model.n_measurements)], known_noise=True)
    assert obs.noise_variance is not None
    assert obs.noise_variance[0] == pytest.approx(0.05 * (1 - math.exp(-0.2 * 8)))
