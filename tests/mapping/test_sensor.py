import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from mapping import CameraModel, Grid, gaussian_random_field

CAM = CameraModel()


# Hand-computed: side = 2 h tan 30°, σ² = 0.05 (1 − e^(−0.2 h)); a camera over the centre of cell (7, 7) covers the
# cells whose centres lie within side/2; above 10 m the covered cells are grouped into 2×2 grid-aligned blocks.
@pytest.mark.parametrize(
    ("resolution_m", "altitude_m", "side_m", "noise_var", "cells_per_side", "measurements"),
    [
        (2.5, 8.0, 9.2376043, 0.0399052, 3, 9),  # ±4.62 m → offsets −1..1
        (2.5, 14.0, 16.1658075, 0.0469595, 7, 16),  # ±8.08 m → −3..3 = rows 4..10 → blocks 2,3,4,5
        (4.0, 8.0, 9.2376043, 0.0399052, 3, 9),  # ±4.62 m → −1..1
        (4.0, 14.0, 16.1658075, 0.0469595, 5, 9),  # ±8.08 m → −2..2 = rows 5..9 → blocks 2,3,4
    ],
)
def test_footprint_and_noise_table(resolution_m, altitude_m, side_m, noise_var, cells_per_side, measurements):
    g = Grid(15, 15, resolution_m)
    x = y = 7.5 * resolution_m
    assert CAM.footprint_side_m(altitude_m) == pytest.approx(side_m, abs=1e-6)
    assert CAM.noise_variance(altitude_m) == pytest.approx(noise_var, abs=1e-6)
    model = CAM.measurement_model(g, x, y, altitude_m)
    assert len(model.cells) == cells_per_side**2
    assert model.n_measurements == measurements
    assert model.noise_variance == pytest.approx(noise_var, abs=1e-6)
    np.testing.assert_allclose(model.h.sum(axis=1), 1.0)


def test_footprint_is_clipped_at_the_map_border():
    g = Grid(15, 15, 2.5)
    model = CAM.measurement_model(g, 0.5, 0.5, 8.0)  # corner: offsets 0..1 survive on each axis
    assert sorted(model.cells.tolist()) == [0, 1, 15, 16]
    assert CAM.measurement_model(g, -50.0, -50.0, 8.0).n_measurements == 0


def test_coarse_blocks_average_their_cells():
    g = Grid(15, 15, 2.5)
    model = CAM.measurement_model(g, 18.75, 18.75, 14.0)
    dense = model.dense(g.n_cells)
    # Interior block rows 6–7, cols 6–7 → flat 96, 97, 111, 112 with weight 1/4 each.
    row = [i for i in range(dense.shape[0]) if dense[i, 96] > 0][0]
    np.testing.assert_allclose(np.nonzero(dense[row])[0], [96, 97, 111, 112])
    np.testing.assert_allclose(dense[row, [96, 97, 111, 112]], 0.25)


@pytest.mark.parametrize("altitude_m", [8.0, 14.0])
def test_noise_free_simulation_equals_H_times_truth(altitude_m):
    g = Grid(15, 15, 2.5)
    truth = gaussian_random_field(g, np.random.default_rng(1)).ravel()
    for x, y in [(1.25, 1.25), (18.75, 18.75), (30.0, 7.0), (36.25, 36.25)]:
        model = CAM.measurement_model(g, x, y, altitude_m)
        z = model.simulate(truth, rng=None)
        np.testing.assert_allclose(z, model.dense(g.n_cells) @ truth, rtol=0, atol=1e-15)


@pytest.mark.parametrize("altitude_m", [8.0, 14.0])
def test_noisy_simulation_has_the_stated_variance(altitude_m):
    g = Grid(15, 15, 2.5)
    truth = gaussian_random_field(g, np.random.default_rng(2)).ravel()
    model = CAM.measurement_model(g, 18.75, 18.75, altitude_m)
    rng = np.random.default_rng(7)
    clean = model.simulate(truth, None)
    residuals = np.stack([model.simulate(truth, rng) - clean for _ in range(4000)])
    n = residuals.size
    var = residuals.var()
    # Sample variance of n Gaussian draws has relative standard deviation sqrt(2/n) ≈ 0.4 % here.
    assert var == pytest.approx(CAM.noise_variance(altitude_m), rel=5 * math.sqrt(2 / n))
    assert abs(residuals.mean()) < 5 * math.sqrt(CAM.noise_variance(altitude_m) / n)


@settings(max_examples=150, deadline=None)
@given(
    x=st.floats(-10, 50), y=st.floats(-10, 50), h=st.floats(1.0, 30.0), r=st.sampled_from([1.0, 2.5, 4.0])
)
def test_footprint_cells_lie_inside_the_footprint_and_the_grid(x, y, h, r):
    g = Grid(12, 9, r)
    model = CAM.measurement_model(g, x, y, h)
    half = CAM.footprint_side_m(h) / 2
    centres = g.centres_m[model.cells]
    assert np.all(np.abs(centres[:, 0] - x) <= half + 1e-6)
    assert np.all(np.abs(centres[:, 1] - y) <= half + 1e-6)
    assert np.all((model.cells >= 0) & (model.cells < g.n_cells))
    if model.n_measurements:
        np.testing.assert_allclose(model.h.sum(axis=1), 1.0)
        assert np.all((model.h > 0).sum(axis=0) == 1)  # every touched cell feeds exactly one measurement
    # Every cell whose centre is strictly inside is included.
    inside = np.all(np.abs(g.centres_m - [x, y]) < half - 1e-6, axis=1)
    assert set(np.nonzero(inside)[0]) <= set(model.cells.tolist())


@pytest.mark.parametrize("kwargs", [dict(fov_deg=0), dict(fov_deg=180), dict(noise_a=-1), dict(coarse_factor=0)])
def test_bad_camera_rejected(kwargs):
    with pytest.raises(ValueError, match="sensor: "):
        CameraModel(**kwargs)


def test_bad_altitude_rejected():
    with pytest.raises(ValueError, match="altitude must be a positive"):
        CAM.measurement_model(Grid(3, 3, 1.0), 1.0, 1.0, 0.0)
