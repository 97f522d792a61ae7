import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from mapping import GeoFrame, Grid


def test_index_order_and_centres():
    g = Grid(rows=3, cols=4, resolution_m=2.0)
    assert g.n_cells == 12 and g.shape == (3, 4)
    assert g.bounds_m == (0.0, 0.0, 8.0, 6.0)
    # row-major, rows northwards: cell (row=1, col=2) is flat index 6 with centre (5, 3).
    assert int(g.flat_index(1, 2)) == 6
    np.testing.assert_array_equal(g.centres_m[6], [5.0, 3.0])
    rows, cols = g.row_col(np.arange(12))
    np.testing.assert_array_equal(g.flat_index(rows, cols), np.arange(12))
    # A field array indexed [row, col] ravels into the same order as the centres.
    field = np.add.outer(np.arange(3) * 10, np.arange(4))
    assert field.ravel()[6] == 12
    assert g.cell_of(5.0, 3.0) == (1, 2)
    assert g.cell_of(8.0, 1.0) is None


def test_centres_are_read_only():
    g = Grid(2, 2, 1.0)
    with pytest.raises(ValueError):
        g.centres_m[0, 0] = 5.0


@pytest.mark.parametrize(
    "kwargs",
    [
        dict(rows=0, cols=3, resolution_m=1.0),
        dict(rows=2, cols=2.5, resolution_m=1.0),
        dict(rows=2, cols=2, resolution_m=-1.0),
        dict(rows=2, cols=2, resolution_m=math.nan),
    ],
)
def test_bad_grid_is_rejected_with_a_sentence(kwargs):
    with pytest.raises(ValueError, match="grid: "):
        Grid(**kwargs)


@settings(max_examples=200, deadline=None)
@given(
    lat=st.floats(-80, 80),
    lon=st.floats(-179, 179),
    rot=st.floats(-180, 180),
    x=st.floats(-1000, 1000),
    y=st.floats(-1000, 1000),
)
def test_geodetic_round_trip_below_a_millimetre_over_a_kilometre(lat, lon, rot, x, y):
    frame = GeoFrame(lat, lon, rot)
    back = frame.to_local(*frame.to_geodetic(x, y))
    assert math.hypot(back[0] - x, back[1] - y) < 1e-3


def test_geodetic_offsets_match_the_ellipsoid_radii():
    # First-order check against the meridian and prime-vertical radii of curvature (errors ~ (d/R)² ≈ 1e-8).
    lat0, lon0 = 50.87, 6.44
    a, f = 6378137.0, 1 / 298.257223563
    e2 = f * (2 - f)
    s = math.sin(math.radians(lat0))
    m_radius = a * (1 - e2) / (1 - e2 * s * s) ** 1.5
    n_radius = a / math.sqrt(1 - e2 * s * s)
    frame = GeoFrame(lat0, lon0)
    lat, lon = frame.to_geodetic(0.0, 1000.0)
    assert math.radians(lat - lat0) * m_radius == pytest.approx(1000.0, abs=0.01)
    assert lon == pytest.approx(lon0, abs=1e-12)
    lat, lon = frame.to_geodetic(1000.0, 0.0)
    assert math.radians(lon - lon0) * n_radius * math.cos(math.radians(lat0)) == pytest.approx(1000.0, abs=0.01)


def test_rotation_turns_the_map_x_axis_counter_clockwise_from_east():
    frame = GeoFrame(47.0, 8.0, rotation_deg=90.0)
    lat, lon = frame.to_geodetic(100.0, 0.0)
    assert lat > 47.0 and lon == pytest.approx(8.0, abs=1e-9)
    north = GeoFrame(47.0, 8.0).to_local(lat, lon)
    assert north[0] == pytest.approx(0.0, abs=1e-6) and north[1] == pytest.approx(100.0, abs=1e-4)


@pytest.mark.parametrize("args", [(91.0, 0.0), (0.0, 200.0), (math.nan, 0.0), (0.0, 0.0, math.inf)])
def test_bad_geo_origin_is_rejected(args):
    with pytest.raises(ValueError, match="geo: "):
        GeoFrame(*args)
