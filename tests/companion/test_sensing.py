"""Sensing sources: frames projected back to cells reproduce the sensor model; simulated source is repeatable."""

import json
import math

import numpy as np
import pytest

from companion.sensing import FramesSource, SimulatedSource, project_frame
from mapping import CameraModel, GeoFrame, Grid, gaussian_random_field

GRID = Grid(15, 15, 2.5)
CAMERA = CameraModel()


def _render(truth: np.ndarray, pose, yaw_deg: float, rotation_deg: float, px: int = 96) -> np.ndarray:
    """A noise-free nadir frame, written independently of the projection under test (pixel → cell value)."""
    x, y, h = pose
    side = CAMERA.footprint_side_m(h)
    psi, theta = math.radians(yaw_deg), math.radians(rotation_deg)
    img = np.full((px, px), np.nan)
    for i in range(px):
        for j in range(px):
            u, v = ((j + 0.5) / px - 0.5) * side, (0.5 - (i + 0.5) / px) * side
            east = v * math.sin(psi) + u * math.cos(psi)
            north = v * math.cos(psi) - u * math.sin(psi)
            mx = x + math.cos(theta) * east + math.sin(theta) * north
            my = y - math.sin(theta) * east + math.cos(theta) * north
            c, r = int(mx // GRID.resolution_m), int(my // GRID.resolution_m)
            if 0 <= r < GRID.rows and 0 <= c < GRID.cols:
                img[i, j] = truth[r, c]
    return img


@pytest.mark.parametrize("altitude", [8.0, 14.0])
@pytest.mark.parametrize("rotation", [0.0, 30.0])
def test_frame_projection_reproduces_the_sensor_model(tmp_path, altitude, rotation) -> None:
    truth = gaussian_random_field(GRID, np.random.default_rng(3))
    frame = GeoFrame(47.0, 8.0, rotation)
    pose = (11.25, 8.75, altitude)
    img = _render(truth, pose, yaw_deg=-rotation % 360, rotation_deg=rotation)
    np.save(tmp_path / "IMG_00004.npy", img.astype(np.float32))
    lat, lon = frame.to_geodetic(pose[0], pose[1])
    (tmp_path / "IMG_00004.json").write_text(json.dumps({
        "image": "IMG_00004.npy", "image_index": 4, "lat_deg": lat, "lon_deg": lon, "alt_rel_m": altitude,
        "yaw_deg": -rotation % 360, "fov_deg": 60.0, "time_usec": 12_000_000}))
    source = FramesSource(tmp_path, GRID, frame, CAMERA)
    assert source.measure(5, pose, None) is None
    m = source.measure(4, pose, None, time_s=12.1)
    expected = CAMERA.measurement_model(GRID, *pose)
    assert np.array_equal(m.model.cells, expected.cells)
    np.testing.assert_allclose(m.z, expected.simulate(truth.ravel(), None), atol=2e-6)  # float32 pixels
    assert m.model.noise_variance == expected.noise_variance


def test_projection_ignores_nan_and_pixels_outside_the_map() -> None:
    img = np.ones((10, 10))
    img[:5] = np.nan
    cells, means = project_frame(img, GRID, 0.0, (1.0, 1.0, 8.0), 0.0, 60.0)
    assert np.all(means == 1.0) and cells.size > 0
    assert np.all(GRID.row_col(cells)[0] <= 1)  # only the southern half (image rows 5..9) had values


def test_simulated_source_is_repeatable_per_image_and_matches_the_model() -> None:
    src = SimulatedSource.from_settings(GRID, CAMERA, None, field_seed=2, noise_seed=7)
    a = src.measure(3, (10.0, 10.0, 8.0), None)
    b = src.measure(3, (10.0, 10.0, 8.0), None)
    c = src.measure(4, (10.0, 10.0, 8.0), None)
    assert np.array_equal(a.z, b.z) and not np.array_equal(a.z, c.z)
    resid = a.z - a.model.simulate(src.truth, None)
    assert np.abs(resid).max() < 6 * math.sqrt(a.model.noise_variance) and np.abs(resid).max() > 0
