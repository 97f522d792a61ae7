"""Arm → AUTO → a whole mission over real MAVLink: reached items, camera messages, frames, both flavours."""

from __future__ import annotations

import json

import numpy as np
import pytest

from tests.sitl.client import M, survey

POINTS = [(5.0, 5.0, 8.0), (10.0, 5.0, 8.0), (10.0, 12.0, 14.0)]


def _fly(make_sitl, flavour: str, tmp_path, **config):  # type: ignore[no-untyped-def]
    sim, client = make_sitl(flavour=flavour, frames_dir=str(tmp_path / "frames"), **config)
    items = survey(flavour, sim.config.home, POINTS)
    assert client.upload(items) == M.MAV_MISSION_ACCEPTED
    assert client.arm() == M.MAV_RESULT_ACCEPTED
    assert client.set_mode(flavour, sim.flavour.mission_mode) == M.MAV_RESULT_ACCEPTED
    landed = client.wait("STATUSTEXT", 30.0, lambda m: m.text in ("Land complete", "Landing detected"))
    assert landed is not None, "the mission did not end with a landing"
    client.collect(0.3)
    return sim, client, items


@pytest.mark.parametrize("flavour", ["ardupilot", "px4"])
def test_mission_flown_to_completion(make_sitl, flavour: str, tmp_path) -> None:
    sim, client, items = _fly(make_sitl, flavour, tmp_path)
    first = 1 if flavour == "ardupilot" else 0
    reached = [m.seq for m in client.of_type("MISSION_ITEM_REACHED")]
    assert reached == list(range(first, len(items)))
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
