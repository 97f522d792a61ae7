"""Leg timing against the planner's cost model (planning.problem.FlightModel), within 2 %, at speed-up 1 and 20.

Two clocks are checked: the vehicle's own (capture timestamps, exact), and its pace against the wall clock a
client sees: the vehicle's clock, read from every position message as it arrives, runs ``speedup`` times the
client's, within 2 %. A busy machine delays a read but never hastens one, so the pace is taken from the earliest
arrivals at the start and at the end of the flight (not from single camera messages, whose arrival jitter alone is
a few per cent of a leg at speed-up 20).
"""

from __future__ import annotations

import math

import pytest

from mapping import GeoFrame
from planning.problem import FlightModel
from tests.sitl.client import Item, M, digicam, takeoff, waypoint

LEGS = {
    1.0: [(3.0, 0.0, 2.0), (3.0, 2.0, 4.0)],                 # 3 m level, then 2.8 m climbing
    20.0: [(20.0, 0.0, 2.0), (20.0, 15.0, 22.0)],            # 20 m level, then 25 m climbing
}


@pytest.mark.parametrize("speedup", [1.0, 20.0])
def test_leg_times_match_the_planner_cost_model(make_sitl, speedup: float) -> None:
    sim, client = make_sitl(flavour="ardupilot", speedup=speedup, gps_fix_delay_s=0.1)
    points = LEGS[speedup]
    home = sim.config.home
    items = [Item(M.MAV_CMD_NAV_WAYPOINT, frame=M.MAV_FRAME_GLOBAL), takeoff(2.0), digicam()]
    for p in points:
        items += [waypoint(home, *p), digicam()]
    assert client.upload(items) == M.MAV_MISSION_ACCEPTED
    assert client.set_interval(M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, 10.0) == M.MAV_RESULT_ACCEPTED
    assert client.arm() == M.MAV_RESULT_ACCEPTED
    assert client.start_mission("ardupilot") == M.MAV_RESULT_ACCEPTED
    start = len(client.log)
    for _ in range(len(points) + 1):
        assert client.wait("CAMERA_FEEDBACK", 30.0 / speedup + 15.0) is not None
    model = FlightModel()
    frame = GeoFrame(home[0], home[1])
    # Where the waypoints really are once rounded to degE7 (≈ 1 cm).
    targets = [(*frame.to_local(it.x * 1e-7, it.y * 1e-7), it.z) for it in items[3::2]]
    starts = [(0.0, 0.0, 2.0), *targets[:-1]]
    expected = [float(model.flight_time_s(math.dist(a, b))) for a, b in zip(starts, targets, strict=True)]
    captures = sim.captures
    vehicle = [(b.time_usec - a.time_usec) / 1e6 for a, b in zip(captures, captures[1:], strict=False)]
    assert vehicle == pytest.approx(expected, rel=1e-5)  # boot-clock µs resolution
    # offset = wall − vehicle / speedup: constant at the right pace, plus each read's delay.
    offsets = [(t - m.time_boot_ms / 1e3 / speedup, t) for m, t in zip(client.log[start:], client.arrivals_s[start:],
                                                                        strict=True)
               if m.get_type() == "GLOBAL_POSITION_INT"]
    third = len(offsets) // 3
    assert third >= 10, len(offsets)
    first, last = min(offsets[:third]), min(offsets[-third:])
    span_s = offsets[-1][1] - offsets[0][1]
    assert abs(last[0] - first[0]) <= 0.02 * span_s, (first, last, span_s)
