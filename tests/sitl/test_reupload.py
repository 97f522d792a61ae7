"""Replacing the mission in flight, per flavour (DESIGN §7): ArduPilot restarts the command at the current index,
PX4 swaps atomically and retargets to the item marked current."""

from __future__ import annotations

import dataclasses
import math

import pytest

from planning.problem import FlightModel
from tests.sitl.client import Client, M, rtl, survey, waypoint

A, B, C = (20.0, 0.0, 8.0), (20.0, 20.0, 8.0), (0.0, 20.0, 8.0)


def _start(make_sitl, flavour: str, points):  # type: ignore[no-untyped-def]
    sim, client = make_sitl(flavour=flavour, speedup=20.0)
    items = survey(flavour, sim.config.home, points)
    assert client.upload(items) == M.MAV_MISSION_ACCEPTED
    assert client.arm() == M.MAV_RESULT_ACCEPTED
    assert client.start_mission(flavour) == M.MAV_RESULT_ACCEPTED
    return sim, client, items


def _wait_current(client: Client, seq: int, timeout_s: float = 10.0) -> None:
    assert client.wait("MISSION_CURRENT", timeout_s, lambda m: m.seq == seq) is not None


def _capture_lats(sim) -> list[int]:  # type: ignore[no-untyped-def]
    return [round(c.lat_deg * 1e7) for c in sim.captures]


def test_ardupilot_restarts_the_command_at_the_current_index(make_sitl) -> None:
    sim, client, items = _start(make_sitl, "ardupilot", [A, B])
    _wait_current(client, 2)  # flying to A
    new = survey("ardupilot", sim.config.home, [C, B])
    mark = len(client.log)
    assert client.upload(new) == M.MAV_MISSION_ACCEPTED
    assert client.wait("STATUSTEXT", 2.0, lambda m: m.text == "Auto mission changed, restarted command", mark)
    assert client.wait("CAMERA_FEEDBACK", 20.0) is not None
    assert _capture_lats(sim)[0] == new[2].x  # the first image is taken at C, not at A
    assert sim.state().mode == "AUTO"


def test_ardupilot_restarts_after_every_write_in_auto_even_beyond_the_window(make_sitl) -> None:
    """As the real ArduCopter V4.8.0-dev does (docs/real-autopilot.md): a write anywhere restarts the current
    waypoint; a restart to the same target keeps the vehicle flying (no stop). (The real one restarts once per
    pass of its receive loop that wrote items, so once per item of an item-by-item upload; the stand-in once per
    pause in the writes: docs/sitl.md.)"""
    # Items: 0 home, 1 takeoff, 2 A, 3 cam, 4 B, 5 cam, 6 C, 7 cam, 8 D, 9 cam, 10 RTL; D (item 8) is four NAV
    # commands past B.
    d, d2 = (10.0, 10.0, 8.0), (5.0, 15.0, 8.0)
    sim, client, items = _start(make_sitl, "ardupilot", [A, B, C, d])
    _wait_current(client, 4)
    mark = len(client.log)
    assert client.upload(survey("ardupilot", sim.config.home, [A, B, C, d2])) == M.MAV_MISSION_ACCEPTED
    assert client.wait("MISSION_ITEM_REACHED", 20.0, lambda m: m.seq == 4, mark) is not None
    restarted = [m for m in client.log[mark:] if m.get_type() == "STATUSTEXT" and "mission changed" in m.text]
    assert len(restarted) >= 1
    # The leg A → B was not broken off: B was reached when the cost model says, counted from A.
    leg_s = (sim.captures[1].time_usec - sim.captures[0].time_usec) / 1e6
    assert leg_s == pytest.approx(float(FlightModel().flight_time_s(math.dist(A, B))), abs=0.05)


def test_ardupilot_shorter_mission_completes_and_hovers_until_set_current(make_sitl) -> None:
    sim, client, items = _start(make_sitl, "ardupilot", [A, B])
    _wait_current(client, 4)  # flying to B
    short = survey("ardupilot", sim.config.home, [C], capture=False, end_rtl=False)  # 3 items
    mark = len(client.log)
    assert client.upload(short) == M.MAV_MISSION_ACCEPTED
    assert client.wait("STATUSTEXT", 2.0, lambda m: m.text == "Auto mission changed but failed to restart command",
                       mark) is not None
    # The old target is still flown to; then the mission is complete and the vehicle hovers in AUTO.
    assert client.wait("MISSION_CURRENT", 20.0, lambda m: m.mission_state == M.MISSION_STATE_COMPLETE)
    state = sim.state()
    assert (state.mode, state.armed, state.rel_alt_m) == ("AUTO", True, pytest.approx(8.0))
    assert sim.true_position_m()[:2] == pytest.approx(B[:2], abs=0.02)  # degE7 rounding
    # The companion's way out (companion.hold.MissionRestarter): append a new tail (partial write),
    # DO_SET_MISSION_CURRENT to it, which on a finished mission only sets the index (NOT_STARTED: the vehicle
    # hovers on), then MAV_CMD_MISSION_START (0, 0). All measured on the real ArduCopter (session 26).
    tail = waypoint(sim.config.home, *C)
    client.mav.mission_write_partial_list_send(1, 1, 3, 3, 0)
    assert client.wait("MISSION_REQUEST", 2.0, lambda m: m.seq == 3) is not None
    client.send_item(3, tail)
    assert client.wait("MISSION_ACK", 2.0).type == M.MAV_MISSION_ACCEPTED
    assert sim.autopilot.mission.reported_state == M.MISSION_STATE_COMPLETE  # grown, but not going on
    assert client.command(M.MAV_CMD_DO_SET_MISSION_CURRENT, 3) == M.MAV_RESULT_ACCEPTED
    assert sim.autopilot.mission.reported_state == M.MISSION_STATE_NOT_STARTED
    set_s = sim.time_s
    while sim.time_s < set_s + 3.0:
        client.wait("HEARTBEAT", 1.0)
    assert sim.true_position_m()[:2] == pytest.approx(B[:2], abs=0.02)  # still hovering at B
    assert client.command(M.MAV_CMD_MISSION_START, 0, 0) == M.MAV_RESULT_ACCEPTED
    assert client.wait("MISSION_ITEM_REACHED", 20.0, lambda m: m.seq == 3) is not None
    assert sim.true_position_m()[:2] == pytest.approx(C[:2], abs=0.02)  # and hovers there: mission complete


def test_px4_retargets_at_once_to_the_item_marked_current(make_sitl) -> None:
    sim, client, items = _start(make_sitl, "px4", [A, B])
    _wait_current(client, 1)  # flying to A
    new = list(survey("px4", sim.config.home, [A, C]))
    new[3] = type(new[3])(**{**new[3].__dict__, "current": 1})  # the waypoint at C
    assert client.upload(new) == M.MAV_MISSION_ACCEPTED
    _wait_current(client, 3, timeout_s=1.0)
    assert client.wait("CAMERA_TRIGGER", 20.0) is not None
    assert _capture_lats(sim)[0] == new[3].x  # A was skipped
    assert 1 not in sim.reached


def test_px4_keeps_its_index_when_nothing_is_marked(make_sitl) -> None:
    sim, client, items = _start(make_sitl, "px4", [A, B])
    _wait_current(client, 1)
    new = survey("px4", sim.config.home, [A, C])  # same item at index 1, new tail
    assert client.upload(new) == M.MAV_MISSION_ACCEPTED
    # PX4 reports only the latest item reached: a waypoint and its camera item come in one step as the camera's.
    assert client.wait("MISSION_ITEM_REACHED", 20.0, lambda m: m.seq == 4) is not None
    assert _capture_lats(sim)[:2] == [new[1].x, new[3].x]
    assert sim.reached[:3] == [0, 2, 4]


@pytest.mark.parametrize("flavour", ["ardupilot", "px4"])
def test_do_set_mission_current_jumps(make_sitl, flavour: str) -> None:
    sim, client, items = _start(make_sitl, flavour, [A, B, C])
    first_wp = 2 if flavour == "ardupilot" else 1
    _wait_current(client, first_wp)
    target = first_wp + 4  # the waypoint at C
    assert client.command(M.MAV_CMD_DO_SET_MISSION_CURRENT, target) == M.MAV_RESULT_ACCEPTED
    reported = target if flavour == "ardupilot" else target + 1  # PX4: its camera item, reached in the same step
    assert client.wait("MISSION_ITEM_REACHED", 20.0, lambda m: m.seq == reported) is not None
    assert _capture_lats(sim)[0] == items[target].x  # the first image is taken at C
    assert client.command(M.MAV_CMD_DO_SET_MISSION_CURRENT, len(items) + 3) == M.MAV_RESULT_FAILED


@pytest.mark.parametrize("flavour", ["ardupilot", "px4"])
def test_set_current_to_the_hold_being_flown_restarts_it_on_ardupilot_only(make_sitl, flavour: str) -> None:
    """Measured on the real firmwares (companion/hold.py): DO_SET_MISSION_CURRENT to the NAV_LOITER_TIME the
    vehicle flies restarts its timer on ArduCopter; PX4 answers UNSUPPORTED and leaves the hold on time."""
    sim, client = make_sitl(flavour=flavour, speedup=20.0)
    items = survey(flavour, sim.config.home, [A], end_rtl=False)
    hold = dataclasses.replace(waypoint(sim.config.home, *A), command=M.MAV_CMD_NAV_LOITER_TIME,
                               params=(10.0, 0.0, 0.0, 0.0))
    items += [hold, rtl()]
    seq = len(items) - 2
    assert client.upload(items) == M.MAV_MISSION_ACCEPTED
    assert client.arm() == M.MAV_RESULT_ACCEPTED
    assert client.start_mission(flavour) == M.MAV_RESULT_ACCEPTED
    _wait_current(client, seq, timeout_s=20.0)
    arrived_s = sim.time_s
    while sim.time_s < arrived_s + 6.0:
        client.wait("HEARTBEAT", 1.0)
    expected = {"ardupilot": M.MAV_RESULT_ACCEPTED, "px4": M.MAV_RESULT_UNSUPPORTED}[flavour]
    assert client.command(M.MAV_CMD_DO_SET_MISSION_CURRENT, seq) == expected
    sent_s = sim.time_s
    _wait_current(client, seq + 1, timeout_s=5.0)
    left_s = sim.time_s
    if flavour == "ardupilot":
        assert left_s - sent_s == pytest.approx(10.0, abs=0.5)  # a fresh 10 s from the command
    else:
        assert left_s - arrived_s == pytest.approx(10.0, abs=0.5)  # the hold as uploaded

