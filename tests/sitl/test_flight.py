"""Arm → AUTO → a whole mission over real MAVLink: reached items, camera messages, frames, both flavours."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from mapping import CameraModel, GeoFrame, Grid
from tests.sitl.client import M, survey

POINTS = [(5.0, 5.0, 8.0), (10.0, 5.0, 8.0), (10.0, 12.0, 14.0)]


def _fly(make_sitl, flavour: str, tmp_path, **config):  # type: ignore[no-untyped-def]
    sim, client = make_sitl(flavour=flavour, frames_dir=str(tmp_path / "frames"), **config)
    items = survey(flavour, sim.config.home, POINTS)
    assert client.upload(items) == M.MAV_MISSION_ACCEPTED
    assert client.arm() == M.MAV_RESULT_ACCEPTED
    assert client.start_mission(flavour) == M.MAV_RESULT_ACCEPTED
    landed = client.wait("STATUSTEXT", 30.0, lambda m: m.text in ("Land complete", "Landing detected"))
    assert landed is not None, "the mission did not end with a landing"
    client.collect(0.3)
    return sim, client, items


@pytest.mark.parametrize("flavour", ["ardupilot", "px4"])
def test_mission_flown_to_completion(make_sitl, flavour: str, tmp_path) -> None:
    sim, client, items = _fly(make_sitl, flavour, tmp_path)
    reached = [m.seq for m in client.of_type("MISSION_ITEM_REACHED")]
    if flavour == "ardupilot":
        # NAV items only, each once: home 0, takeoff 1, 3 × (waypoint, camera), RTL 8.
        assert reached == [i for i in range(1, len(items)) if items[i].command != M.MAV_CMD_DO_DIGICAM_CONTROL]
    else:
        # The latest item only, repeated: a waypoint and its camera item in one step are the camera's; no RTL.
        assert list(dict.fromkeys(reached)) == [0, 2, 4, 6]
        assert reached.count(2) == 10
    assert not sim.state().armed
    # Home again, on the ground.
    assert np.allclose(sim.true_position_m(), (0.0, 0.0, 0.0), atol=1e-6)


@pytest.mark.parametrize("flavour", ["ardupilot", "px4"])
def test_camera_messages_and_frames_at_waypoints(make_sitl, flavour: str, tmp_path) -> None:
    sim, client, items = _fly(make_sitl, flavour, tmp_path)
    if flavour == "ardupilot":
        feedback = client.of_type("CAMERA_FEEDBACK")
        assert [m.img_idx for m in feedback] == [1, 2, 3]
        alts = [m.alt_rel for m in feedback]
        lats = [m.lat for m in feedback]
    else:
        assert [m.seq for m in client.of_type("CAMERA_TRIGGER")] == [0, 1, 2]
        captured = client.of_type("CAMERA_IMAGE_CAPTURED")
        assert [m.image_index for m in captured] == [0, 1, 2]
        alts = [m.relative_alt / 1000 for m in captured]
        lats = [m.lat for m in captured]
    assert alts == pytest.approx([p[2] for p in POINTS], abs=1e-3)
    wp = [it for it in items if it.command == M.MAV_CMD_NAV_WAYPOINT and it.z > 0]
    assert lats == [it.x for it in wp]
    frames = sorted((tmp_path / "frames").glob("IMG_*.json"))
    assert [f.name for f in frames] == ["IMG_00000.json", "IMG_00001.json", "IMG_00002.json"]
    meta = json.loads(frames[2].read_text())
    image = np.load(tmp_path / "frames" / meta["image"])
    assert image.shape == (meta["height_px"], meta["width_px"]) and image.dtype == np.float32
    assert meta["alt_rel_m"] == pytest.approx(14.0)
    assert meta["noise"]["variance"] == pytest.approx(0.05 * (1 - np.exp(-0.2 * 14.0)))


def test_frames_can_be_projected_from_their_metadata_alone(make_sitl, tmp_path) -> None:
    """The frames contract: with lat/lon/alt, yaw and FoV from the JSON, every pixel lands on its truth cell."""
    sim, client, _ = _fly(make_sitl, "px4", tmp_path, camera=CameraModel(noise_a=1e-300), map_rotation_deg=20.0,
                          map_origin=(47.39770, 8.54550))
    metas = [json.loads(p.read_text()) for p in sorted((tmp_path / "frames").glob("IMG_*.json"))]
    assert len(metas) == 3
    for meta in metas:
        g = meta["grid"]
        grid = Grid(g["rows"], g["cols"], g["resolution_m"])
        frame = GeoFrame(g["origin_lat_deg"], g["origin_lon_deg"], g["rotation_deg"])
        image = np.load(tmp_path / "frames" / meta["image"])
        h, w = image.shape
        side = 2 * meta["alt_rel_m"] * math.tan(math.radians(meta["fov_deg"]) / 2)
        assert side == pytest.approx(meta["footprint_side_m"])
        centre_e, centre_n = GeoFrame(sim.config.home[0], sim.config.home[1]).to_local(meta["lat_deg"],
                                                                                        meta["lon_deg"])
        yaw = math.radians(meta["yaw_deg"])
        up, right = np.array([math.sin(yaw), math.cos(yaw)]), np.array([math.cos(yaw), -math.sin(yaw)])
        checked = 0
        for i in range(0, h, 7):
            for j in range(0, w, 7):
                u, v = ((j + 0.5) / w - 0.5) * side, (0.5 - (i + 0.5) / h) * side
                e, n = np.array([centre_e, centre_n]) + u * right + v * up
                x, y = frame.to_local(*GeoFrame(sim.config.home[0], sim.config.home[1]).to_geodetic(e, n))
                cell = grid.cell_of(x, y)
                if cell is None:
                    assert np.isnan(image[i, j])
                    continue
                # Pixels within 1 mm of a cell edge may fall either way after the geodetic round trips.
                if min(x % grid.resolution_m, y % grid.resolution_m, -x % grid.resolution_m,
                       -y % grid.resolution_m) < 1e-3:
                    continue
                assert image[i, j] == pytest.approx(sim.truth[cell], abs=1e-6)
                checked += 1
        assert checked > 20
