"""The stand-in does what the real firmwares were seen to do (../shared/ardupilot/README.md, ../shared/px4/README.md,
docs/real-autopilot.md), scenario by scenario; tests/conformance/ flies the same missions against the real ones."""

from __future__ import annotations

import time

import pytest

from tests.sitl.client import M, survey

A, B = (15.0, 0.0, 8.0), (15.0, 15.0, 8.0)


def test_ardupilot_armed_in_auto_on_the_ground_waits_for_mission_start(make_sitl) -> None:
    sim, client = make_sitl(flavour="ardupilot", speedup=20.0)
    assert client.upload(survey("ardupilot", sim.config.home, [A])) == M.MAV_MISSION_ACCEPTED
    assert client.arm() == M.MAV_RESULT_ACCEPTED
    mark = len(client.log)
    assert client.set_mode("ardupilot", "AUTO") == M.MAV_RESULT_ACCEPTED
    assert client.wait("STATUSTEXT", 2.0, lambda m: m.text == "Mission: 1 Takeoff", mark) is not None
    client.collect(0.25)  # 5 simulated seconds
    assert sim.state().rel_alt_m == pytest.approx(0.0, abs=0.01)  # no RC throttle: it sits there
    assert client.command(M.MAV_CMD_MISSION_START, 0, 0) == M.MAV_RESULT_ACCEPTED
    assert client.wait("MISSION_ITEM_REACHED", 10.0, lambda m: m.seq == 1) is not None  # the take-off
    assert sim.state().rel_alt_m > 7.0


def test_ardupilot_disarms_when_left_armed_on_the_ground(make_sitl) -> None:
    sim, client = make_sitl(flavour="ardupilot", speedup=20.0)
    assert client.upload(survey("ardupilot", sim.config.home, [A])) == M.MAV_MISSION_ACCEPTED
    assert client.arm() == M.MAV_RESULT_ACCEPTED
    assert client.set_mode("ardupilot", "AUTO") == M.MAV_RESULT_ACCEPTED
    assert client.wait("STATUSTEXT", 2.0, lambda m: m.text == "Disarming motors") is not None  # DISARM_DELAY 10 s
    assert not sim.state().armed


def test_px4_ignores_the_same_mission_uploaded_again(make_sitl) -> None:
    sim, client = make_sitl(flavour="px4", speedup=20.0)
    items = survey("px4", sim.config.home, [A, B])
    assert client.upload(items) == M.MAV_MISSION_ACCEPTED
    assert client.arm() == M.MAV_RESULT_ACCEPTED and client.start_mission("px4") == M.MAV_RESULT_ACCEPTED
    assert client.wait("MISSION_CURRENT", 10.0, lambda m: m.seq == 1) is not None
    client.collect(0.1)
    before = sim.state()
    assert client.upload(items) == M.MAV_MISSION_ACCEPTED
    client.collect(0.05)
    after = sim.state()
    # Not re-flown from a stop: the vehicle keeps its speed towards A.
    speed = [sum(v * v for v in s.velocity_ned_m_s) ** 0.5 for s in (before, after)]
    assert speed[1] >= min(speed[0], 1.9) - 0.05, speed


def test_px4_tells_its_components_about_rtl_and_touchdown(make_sitl) -> None:
    sim, client = make_sitl(flavour="px4", speedup=20.0)
    assert client.upload(survey("px4", sim.config.home, [A])) == M.MAV_MISSION_ACCEPTED
    assert client.arm() == M.MAV_RESULT_ACCEPTED and client.start_mission("px4") == M.MAV_RESULT_ACCEPTED
    assert client.wait("STATUSTEXT", 30.0, lambda m: m.text == "Landing detected") is not None

    def to_all() -> list[tuple[int, int]]:
        return [(m.command, m.target_component) for m in client.of_type("COMMAND_LONG")]

    # The touchdown command goes out 4 times, 0.5 s of simulated time apart: wait for them (a fixed 0.2 s wall
    # missed three under a CPU hog, in the suite-under-load record), then a little longer for a fifth.
    deadline = time.monotonic() + 10.0
    while to_all().count((0, 0)) < 4 and time.monotonic() < deadline:
        client.next(0.1)
    client.collect(0.2)
    assert to_all().count((M.MAV_CMD_NAV_RETURN_TO_LAUNCH, 0)) == 4
    assert to_all().count((M.MAV_CMD_DO_TRIGGER_CONTROL, 0)) == 4
    assert to_all().count((0, 0)) == 4  # at touchdown
    assert not client.of_type("MISSION_ITEM_REACHED") or all(
        m.seq != len(survey("px4", sim.config.home, [A])) - 1 for m in client.of_type("MISSION_ITEM_REACHED"))


def test_px4_with_trig_mode_0_takes_no_images(make_sitl) -> None:
    sim, client = make_sitl(flavour="px4", speedup=20.0)
    client.mav.param_set_send(1, 1, b"TRIG_MODE", 0.0, M.MAV_PARAM_TYPE_REAL32)
    assert client.wait("PARAM_VALUE", 2.0, lambda m: m.param_id == "TRIG_MODE").param_value == 0.0
    assert client.upload(survey("px4", sim.config.home, [A])) == M.MAV_MISSION_ACCEPTED
    assert client.arm() == M.MAV_RESULT_ACCEPTED and client.start_mission("px4") == M.MAV_RESULT_ACCEPTED
    assert client.wait("STATUSTEXT", 30.0, lambda m: m.text == "Landing detected") is not None
    assert not client.of_type("CAMERA_TRIGGER") and not client.of_type("CAMERA_IMAGE_CAPTURED")
    assert sim.captures == []
    forwarded = [m for m in client.of_type("COMMAND_LONG") if m.command == M.MAV_CMD_DO_DIGICAM_CONTROL]
    assert forwarded and all(m.target_component == 0 for m in forwarded)
