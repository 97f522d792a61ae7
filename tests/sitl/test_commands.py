"""Modes and commands per flavour: takeoff, land, RTL, SET_MODE, MISSION_SET_CURRENT, refusals, IMAGE_START_CAPTURE."""

from __future__ import annotations

import pytest

from tests.sitl.client import Item, M, survey


def _climbed(sim, client, alt_m: float) -> bool:  # type: ignore[no-untyped-def]
    for _ in range(200):  # 10 s of wall time at most: a condition, not a window
        client.collect(0.05)
        if abs(sim.true_position_m()[2] - alt_m) < 1e-9 and sim.autopilot.segment.t_end_s <= sim.time_s:
            return True
    return False


def test_ardupilot_guided_takeoff_land_and_rtl(make_sitl) -> None:
    sim, client = make_sitl(flavour="ardupilot", speedup=20.0)
    assert client.arm() == M.MAV_RESULT_ACCEPTED
    assert client.command(M.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 6.0) == M.MAV_RESULT_FAILED  # STABILIZE
    assert client.set_mode("ardupilot", "GUIDED") == M.MAV_RESULT_ACCEPTED
    assert client.command(M.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 6.0) == M.MAV_RESULT_ACCEPTED
    assert _climbed(sim, client, 6.0)
    assert client.command(M.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 9.0) == M.MAV_RESULT_FAILED  # flying
    assert client.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 0) == M.MAV_RESULT_FAILED  # not in the air
    assert client.set_interval(M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, 10.0) == M.MAV_RESULT_ACCEPTED
    mark = len(client.log)
    assert client.command(M.MAV_CMD_NAV_RETURN_TO_LAUNCH) == M.MAV_RESULT_ACCEPTED
    assert client.wait("HEARTBEAT", 2.0, lambda m: m.custom_mode == 6) is not None
    assert client.wait("STATUSTEXT", 20.0, lambda m: m.text == "Land complete", mark) is not None
    heights = [m.relative_alt / 1000 for m in client.log[mark:] if m.get_type() == "GLOBAL_POSITION_INT"]
    assert max(heights) == pytest.approx(15.0, abs=0.05)  # climbed to RTL_ALT before coming down
    assert not sim.state().armed and sim.true_position_m() == pytest.approx((0.0, 0.0, 0.0))
    assert client.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1) == M.MAV_RESULT_FAILED  # RTL: not an arming mode
    assert client.set_mode("ardupilot", "GUIDED") == 0 and client.arm() == 0
    assert client.command(M.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 4.0) == M.MAV_RESULT_ACCEPTED
    assert _climbed(sim, client, 4.0)
    assert client.command(M.MAV_CMD_NAV_LAND) == M.MAV_RESULT_ACCEPTED
    assert client.wait("STATUSTEXT", 20.0, lambda m: m.text == "Land complete") is not None
    state = sim.state()
    assert (state.mode, state.armed, state.landed_state) == ("LAND", False, M.MAV_LANDED_STATE_ON_GROUND)


def test_px4_takeoff_switches_to_loiter_at_the_takeoff_altitude(make_sitl) -> None:
    sim, client = make_sitl(flavour="px4", speedup=20.0)
    assert client.command(M.MAV_CMD_NAV_TAKEOFF, *[float("nan")] * 7) == M.MAV_RESULT_DENIED  # disarmed
    assert client.arm() == M.MAV_RESULT_ACCEPTED
    amsl = sim.config.home[2] + 7.0
    assert client.command(M.MAV_CMD_NAV_TAKEOFF, *[float("nan")] * 6, amsl) == M.MAV_RESULT_ACCEPTED
    assert client.wait("HEARTBEAT", 2.0, lambda m: m.custom_mode == (4 << 16) | (2 << 24)) is not None
    assert client.wait("HEARTBEAT", 5.0, lambda m: m.custom_mode == (4 << 16) | (3 << 24)) is not None
    assert sim.true_position_m()[2] == pytest.approx(7.0)


def test_ardupilot_refusals_in_auto(make_sitl) -> None:
    sim, client = make_sitl(flavour="ardupilot")
    assert client.set_mode("ardupilot", "AUTO") == M.MAV_RESULT_FAILED  # no mission
    no_takeoff = [Item(M.MAV_CMD_NAV_WAYPOINT, frame=M.MAV_FRAME_GLOBAL),
                  *survey("ardupilot", sim.config.home, [(5.0, 5.0, 8.0)])[2:]]
    assert client.upload(no_takeoff) == M.MAV_MISSION_ACCEPTED
    assert client.set_mode("ardupilot", "AUTO") == M.MAV_RESULT_ACCEPTED  # disarmed: allowed
    assert client.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1) == M.MAV_RESULT_FAILED  # AUTO: not an arming mode
    assert client.set_mode("ardupilot", "LOITER") == M.MAV_RESULT_ACCEPTED
    assert client.arm() == M.MAV_RESULT_ACCEPTED
    mark = len(client.log)
    assert client.set_mode("ardupilot", "AUTO") == M.MAV_RESULT_FAILED
    assert client.wait("STATUSTEXT", 1.0, lambda m: m.text == "Auto: Missing Takeoff Cmd", mark) is not None


@pytest.mark.parametrize("flavour", ["ardupilot", "px4"])
def test_set_mode_message_and_mission_set_current(make_sitl, flavour: str) -> None:
    sim, client = make_sitl(flavour=flavour)
    items = survey(flavour, sim.config.home, [(5.0, 5.0, 8.0), (10.0, 5.0, 8.0)])
    assert client.upload(items) == M.MAV_MISSION_ACCEPTED
    mission_mode = sim.flavour.mode(sim.flavour.mission_mode).custom_mode
    client.mav.set_mode_send(1, M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, mission_mode)
    ack = client.wait("COMMAND_ACK", 2.0, lambda m: m.command == M.MAVLINK_MSG_ID_SET_MODE)
    assert ack is not None and ack.result == M.MAV_RESULT_ACCEPTED
    assert client.wait("HEARTBEAT", 2.0, lambda m: m.custom_mode == mission_mode) is not None
    client.mav.mission_set_current_send(1, 1, 4)
    current = client.wait("MISSION_CURRENT", 2.0, lambda m: m.seq == 4)
    assert current is not None and current.mission_state == M.MISSION_STATE_PAUSED


def test_image_start_capture_item_fires_the_px4_camera(make_sitl, tmp_path) -> None:
    sim, client = make_sitl(flavour="px4", speedup=20.0, frames_dir=str(tmp_path))
    items = survey("px4", sim.config.home, [(4.0, 3.0, 8.0)], capture=False)
    items.insert(2, Item(M.MAV_CMD_IMAGE_START_CAPTURE, frame=M.MAV_FRAME_MISSION, params=(0, 0, 1, 0)))
    assert client.upload(items) == M.MAV_MISSION_ACCEPTED
    assert client.arm() == 0 and client.set_mode("px4", "AUTO_MISSION") == 0
    captured = client.wait("CAMERA_IMAGE_CAPTURED", 10.0)
    assert captured is not None and captured.file_url.endswith("IMG_00000.npy")
    assert (tmp_path / "IMG_00000.json").exists()
