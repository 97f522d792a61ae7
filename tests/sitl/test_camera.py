"""Frames through the sensor model: pixel values, orientation, and the per-unit noise variance σ²(h)."""

from __future__ import annotations

import numpy as np
import pytest

from mapping import CameraModel, GeoFrame, Grid
from sitl.camera import Camera

GRID = Grid(15, 15, 2.5)


def _camera(noise_a: float = 0.05, rotation_deg: float = 0.0, seed: int = 0, px: int = 90) -> Camera:
    truth = np.arange(GRID.n_cells, dtype=np.float64).reshape(GRID.shape) / GRID.n_cells
    return Camera(GRID, GeoFrame(47.0, 8.0, rotation_deg), truth, CameraModel(noise_a=noise_a), px, px, None,
                  np.random.default_rng(seed))


def _cell_means(cam: Camera, image: np.ndarray, x: float, y: float, h: float) -> dict[tuple[int, int], float]:
    """What a projection does: average the pixels that fall in each cell (pixel centres → ground)."""
    side = cam.model.footprint_side_m(h)
    n = image.shape[0]
    offsets = ((np.arange(n) + 0.5) / n - 0.5) * side
    gx = x + offsets[None, :].repeat(n, 0)
    gy = y - offsets[:, None].repeat(n, 1)
    rows, cols = np.floor(gy / GRID.resolution_m).astype(int), np.floor(gx / GRID.resolution_m).astype(int)
    out: dict[tuple[int, int], list[float]] = {}
    for r, c, v in zip(rows.ravel(), cols.ravel(), image.ravel(), strict=True):
        if 0 <= r < GRID.rows and 0 <= c < GRID.cols:
            out.setdefault((r, c), []).append(float(v))
    return {k: float(np.mean(v)) for k, v in out.items()}


@pytest.mark.parametrize("altitude_m", [8.0, 14.0])
def test_noise_free_pixels_hold_the_truth_of_their_cell_north_up(altitude_m: float) -> None:
    cam = _camera(noise_a=1e-300)
    x, y = 11.0, 13.0
    image, _, _ = cam.render(x, y, altitude_m)
    means = _cell_means(cam, image, x, y, altitude_m)
    for (r, c), value in means.items():
        assert value == pytest.approx(cam.truth[r, c], abs=1e-6)
    # Row 0 is north: the top-left pixel sees the north-west corner of the footprint.
    half = cam.model.footprint_side_m(altitude_m) / 2
    r0, c0 = int((y + half * 0.999) // 2.5), int((x - half * 0.999) // 2.5)
    assert image[0, 0] == pytest.approx(cam.truth[r0, c0], abs=1e-6)


def test_pixels_outside_the_map_are_nan() -> None:
    image, _, _ = _camera().render(0.0, 0.0, 8.0)
    assert np.isnan(image[-1, 0]) and np.isfinite(image[0, -1])


@pytest.mark.parametrize(("altitude_m", "unit"), [(8.0, 1), (14.0, 2)])
def test_unit_average_has_variance_sigma2(altitude_m: float, unit: int) -> None:
    cam = _camera(seed=1, px=48)
    x, y = 18.75, 18.75
    sigma2 = cam.model.noise_variance(altitude_m)
    errors: dict[tuple[int, int], list[float]] = {}
    for _ in range(400):
        image, variance, f = cam.render(x, y, altitude_m)
        assert variance == pytest.approx(sigma2) and f == unit
        for (r, c), value in _cell_means(cam, image, x, y, altitude_m).items():
            errors.setdefault((r, c), []).append(value - cam.truth[r, c])
    samples = np.array([e for e in errors.values() if len(e) == 400])
    assert samples.var(axis=1).mean() == pytest.approx(sigma2, rel=0.1)
    assert abs(samples.mean()) < 4 * np.sqrt(sigma2 / samples.size)
    if unit == 2:
        # The cells of one 2×2 block share their noise draw (one measurement per block).
        e00, e01 = np.array(errors[(6, 6)]), np.array(errors[(6, 7)])
        assert np.allclose(e00, e01)
    else:
        assert not np.allclose(errors[(6, 6)], errors[(6, 7)])


def test_rotated_map_keeps_image_aligned_with_grid() -> None:
    cam = _camera(noise_a=1e-300, rotation_deg=30.0)
    assert cam.yaw_deg == pytest.approx(330.0)
    x, y = 18.75, 18.75
    image, _, _ = cam.render(x, y, 8.0)
    for (r, c), value in _cell_means(cam, image, x, y, 8.0).items():
        assert value == pytest.approx(cam.truth[r, c], abs=1e-6)
