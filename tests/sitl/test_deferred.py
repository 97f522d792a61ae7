"""ArduPilot's deferred messages on a TCP port whose client went away (docs/real-autopilot.md, measured on the
real ArduCopter): the latest CAMERA_FEEDBACK and MISSION_ITEM_REACHED wait for the next client, the ones
before them are gone; PX4's UDP link and the stand-in's PX4 keep nothing."""

from __future__ import annotations

import time

import pytest

from tests.sitl.client import Client, M, survey

POINTS = [(5.0, 5.0, 8.0), (10.0, 5.0, 8.0), (15.0, 5.0, 8.0), (15.0, 10.0, 8.0)]


@pytest.mark.parametrize("flavour", ["ardupilot", "px4"])
def test_the_next_client_gets_the_last_camera_feedback_and_item_reached_of_its_absence(make_sitl,
                                                                                     flavour: str) -> None:
    sim, first = make_sitl(flavour=flavour, endpoint="tcpin:127.0.0.1:0", speedup=20.0)
    items = survey(flavour, sim.config.home, POINTS)
    assert first.upload(items) == M.MAV_MISSION_ACCEPTED
    assert first.arm() == M.MAV_RESULT_ACCEPTED
    assert first.start_mission(flavour) == M.MAV_RESULT_ACCEPTED
    camera = "CAMERA_FEEDBACK" if flavour == "ardupilot" else "CAMERA_IMAGE_CAPTURED"
    assert first.wait(camera, 20.0) is not None
    first.close()  # the companion's link is gone while the vehicle flies on and takes its other images
    deadline = time.monotonic() + 60.0
    while time.monotonic() < deadline and (len(sim.autopilot.captures) < len(POINTS) or sim.state().armed):
        time.sleep(0.05)
    assert len(sim.autopilot.captures) == len(POINTS) and not sim.state().armed, "the mission did not end"
    second = Client(sim.open())  # its constructor reads up to the first HEARTBEAT
    second.collect(0.3)
    got = second.log
    feedback = [m for m in got if m.get_type() == camera]
    reached = [m.seq for m in got if m.get_type() == "MISSION_ITEM_REACHED"]
    second.close()
    if flavour == "px4":
        assert feedback == [] and reached == []
        return
    assert [m.img_idx for m in feedback] == [len(POINTS)]  # the last image only; 2 and 3 were never sent
    assert reached == [len(items) - 1]  # the RTL item, the last reached
