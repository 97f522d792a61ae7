"""Kinematics: trapezoidal rest-to-rest legs equal the planner's cost model; braking; closed-form positions."""

from __future__ import annotations

import numpy as np
import pytest

from planning.problem import FlightModel
from sitl.vehicle import brake, hover, leg, leg_time_s


@pytest.mark.parametrize("distance_m", [0.3, 1.0, 2.0, 5.0, 11.0, 40.0])
@pytest.mark.parametrize(("speed", "accel"), [(2.0, 2.0), (5.0, 1.5), (1.0, 3.0)])
def test_leg_time_equals_planner_cost(distance_m: float, speed: float, accel: float) -> None:
    expected = float(FlightModel(acceleration_m_s2=accel, max_speed_m_s=speed).flight_time_s(distance_m))
    segment = leg(np.zeros(3), np.array([distance_m * 0.6, distance_m * 0.8, 0.0]), 0.0, speed, accel)
    assert segment.duration_s == pytest.approx(expected, rel=1e-12)
    assert leg_time_s(distance_m, speed, accel) == pytest.approx(expected, rel=1e-12)


def test_hand_computed_leg_times() -> None:
    # DESIGN §3 defaults: 1 m → 1.414 s, 5 m → 3.5 s, 11 m → 6.5 s.
    assert [round(leg_time_s(d, 2.0, 2.0), 3) for d in (1.0, 5.0, 11.0)] == [1.414, 3.5, 6.5]


def test_leg_profile_is_continuous_and_bounded() -> None:
    start, end = np.array([1.0, 2.0, 8.0]), np.array([7.0, -3.0, 14.0])
    segment = leg(start, end, 10.0, 2.0, 2.0)
    times = np.linspace(10.0, segment.t_end_s, 2001)
    positions = np.array([segment.position_m(t) for t in times])
    speeds = np.array([np.linalg.norm(segment.velocity_m_s(t)) for t in times])
    assert np.allclose(positions[0], start) and np.allclose(positions[-1], end)
    assert speeds.max() <= 2.0 + 1e-9 and speeds[0] == 0.0 and speeds[-1] == 0.0
    steps = np.linalg.norm(np.diff(positions, axis=0), axis=1)
    assert steps.max() <= 2.0 * (times[1] - times[0]) + 1e-9  # no jumps
    # Straight line: every point on the segment between start and end.
    along = (positions - start) @ (end - start) / np.linalg.norm(end - start) ** 2
    assert np.allclose(start + along[:, None] * (end - start), positions, atol=1e-9)


def test_brake_stops_within_v_squared_over_2a() -> None:
    segment = leg(np.zeros(3), np.array([20.0, 0.0, 0.0]), 0.0, 2.0, 2.0)
    stop = brake(segment, 3.0, 2.0)  # cruising at 2 m/s after the 1 s ramp
    assert stop.duration_s == pytest.approx(1.0)
    assert stop.end_m[0] - segment.position_m(3.0)[0] == pytest.approx(1.0)
    assert np.allclose(stop.velocity_m_s(stop.t_end_s), 0.0)
    resting = brake(hover(np.ones(3), 0.0), 1.0, 2.0)
    assert resting.duration_s == 0.0 and np.allclose(resting.end_m, 1.0)


@pytest.mark.parametrize("distance_m", [0.3, 1.0, 2.5, 5.0, 10.6, 40.0])
@pytest.mark.parametrize(("speed", "accel", "jerk"), [(2.0, 2.5, 1.0), (2.0, 3.0, 4.0), (5.0, 1.0, 2.0)])
def test_s_curve_leg_time_equals_the_jerk_limited_flight_model(distance_m: float, speed: float, accel: float,
                                                               jerk: float) -> None:
    expected = float(FlightModel(acceleration_m_s2=accel, max_speed_m_s=speed, jerk_m_s3=jerk)
                     .flight_time_s(distance_m))
    start, end = np.array([1.0, 2.0, 8.0]), np.array([1.0, 2.0, 8.0]) + distance_m * np.array([0.6, 0.0, 0.8])
    segment = leg(start, end, 5.0, speed, accel, jerk)
    assert segment.duration_s == pytest.approx(expected, rel=1e-9)
    times = np.linspace(5.0, segment.t_end_s, 4001)
    positions = np.array([segment.position_m(t) for t in times])
    speeds = np.array([np.linalg.norm(segment.velocity_m_s(t)) for t in times])
    accels = np.array([np.linalg.norm(segment.acceleration_m_s2(t)) for t in times])
    assert np.allclose(positions[0], start) and np.allclose(positions[-1], end, atol=1e-9)
    assert speeds.max() <= speed + 1e-9 and speeds[-1] == 0.0 and accels.max() <= accel + 1e-9
    jerks = np.abs(np.diff(accels)) / (times[1] - times[0])
    assert jerks.max() <= jerk * 1.001  # the acceleration ramps at ±j, never jumps
    assert np.all(np.diff((positions - start) @ (end - start)) >= -1e-12)  # forward only
