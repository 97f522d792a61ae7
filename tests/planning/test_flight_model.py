"""The flight model's maths: the jerk-limited profile, the leg overhead, and max_distance_m as the inverse."""

import math

import numpy as np
import pytest

from planning.config import ConfigError, from_mapping
from planning.problem import FlightModel


def _simulated_rest_to_rest_s(d: float, a: float, v: float, j: float, dt: float = 1e-4) -> float:
    """Time-optimal rest-to-rest move under |speed| ≤ v, |accel| ≤ a, |jerk| ≤ j, by brute force: search the
    peak speed u whose symmetric accelerate-then-brake profile, integrated step by step with constant-jerk
    pieces, covers exactly ``d`` (or cruise at v). Independent of the closed form under test."""

    def ramp(u: float) -> tuple[float, float]:  # duration and distance of accelerating 0 → u, integrated
        t_j = min(a / j, math.sqrt(u / j))  # jerk-up time
        t_a = max(0.0, u / (j * t_j) - t_j)  # constant-acceleration time
        pieces = [(t_j, j), (t_a, 0.0), (t_j, -j)]
        acc = vel = pos = 0.0
        total = 0.0
        for dur, jerk in pieces:
            n = max(1, round(dur / dt))
            h = dur / n
            for _ in range(n):
                pos += vel * h + acc * h * h / 2 + jerk * h ** 3 / 6
                vel += acc * h + jerk * h * h / 2
                acc += jerk * h
            total += dur
        return total, pos

    t_v, s_v = ramp(v)
    if 2 * s_v <= d:
        return 2 * t_v + (d - 2 * s_v) / v
    lo, hi = 0.0, v
    for _ in range(60):
        mid = (lo + hi) / 2
        if 2 * ramp(mid)[1] <= d:
            lo = mid
        else:
            hi = mid
    return 2 * ramp(lo)[0]


def test_defaults_are_the_trapezoid_exactly() -> None:
    f = FlightModel()
    d = np.linspace(0.0, 30.0, 301)
    d_acc = np.minimum(d / 2.0, 2.0 * 2.0 / (2.0 * 2.0))
    trapezoid = (d - 2.0 * d_acc) / 2.0 + 2.0 * np.sqrt(2.0 * d_acc / 2.0)
    assert np.array_equal(f.flight_time_s(d), trapezoid)  # bit for bit
    assert np.array_equal(f.profile_s(d), trapezoid)
    assert not f.has_overhead and f.jerk_m_s3 is None


@pytest.mark.parametrize(("a", "v", "j"), [(2.5, 2.0, 1.0), (3.0, 2.0, 4.0), (1.0, 5.0, 2.0), (2.0, 2.0, 50.0)])
@pytest.mark.parametrize("d", [0.3, 1.0, 2.5, 5.0, 7.5, 10.6, 25.0])
def test_jerk_limited_profile_matches_a_brute_force_integration(a: float, v: float, j: float, d: float) -> None:
    f = FlightModel(acceleration_m_s2=a, max_speed_m_s=v, jerk_m_s3=j)
    assert float(f.flight_time_s(d)) == pytest.approx(_simulated_rest_to_rest_s(d, a, v, j), abs=2e-3)


def test_jerk_limited_profile_hand_computed_values() -> None:
    # ArduCopter 4.8 defaults at 2 m/s: WP_ACC 2.5, WP_JERK 1. The acceleration never reaches 2.5 m/s² (a²/j =
    # 6.25 m/s > 2 m/s): accelerating to 2 m/s takes 2√(2/1) = 2.83 s over 2.83 m.
    f = FlightModel(acceleration_m_s2=2.5, max_speed_m_s=2.0, jerk_m_s3=1.0)
    assert float(f.flight_time_s(10.0)) == pytest.approx(10.0 / 2.0 + 2.0 * math.sqrt(2.0), abs=1e-12)
    assert float(f.flight_time_s(2.5)) == pytest.approx(4.0 * (2.5 / 2.0) ** (1 / 3), abs=1e-12)  # 4.31 s
    # and a case where the acceleration saturates: a = 1, j = 2, v = 5: a²/j = 0.5 < u.
    g = FlightModel(acceleration_m_s2=1.0, max_speed_m_s=5.0, jerk_m_s3=2.0)
    assert float(g.flight_time_s(40.0)) == pytest.approx(40.0 / 5.0 + 5.0 + 0.5, abs=1e-12)


def test_a_large_jerk_limit_tends_to_the_trapezoid() -> None:
    d = np.linspace(0.01, 20.0, 200)
    steep = FlightModel(jerk_m_s3=1e7).flight_time_s(d)
    np.testing.assert_allclose(steep, FlightModel().flight_time_s(d), atol=1e-3)
    assert np.all(steep >= FlightModel().flight_time_s(d) - 1e-12)  # a jerk limit never makes a leg faster


@pytest.mark.parametrize("model", [
    FlightModel(),
    FlightModel(acceleration_m_s2=1.5, max_speed_m_s=3.0),
    FlightModel(acceleration_m_s2=2.5, max_speed_m_s=2.0, jerk_m_s3=1.0),
    FlightModel(acceleration_m_s2=3.0, max_speed_m_s=2.0, jerk_m_s3=4.0),
    FlightModel(acceleration_m_s2=1.0, max_speed_m_s=5.0, jerk_m_s3=2.0),
    FlightModel(jerk_m_s3=1.0, overhead_s=0.7, overhead_s_per_m=-0.1),
    FlightModel(jerk_m_s3=4.0, overhead_s=-1.5, overhead_s_per_m=0.05),  # the half-profile floor is active
    FlightModel(overhead_s=0.3, overhead_s_per_m=-0.45),
])
def test_max_distance_is_the_inverse_of_the_flight_time(model: FlightModel) -> None:
    d = np.linspace(0.0, 40.0, 401)
    t = model.flight_time_s(d)
    assert np.all(np.diff(t[1:]) > 0), "t(d) must increase with d"
    back = np.array([model.max_distance_m(float(x)) for x in t])
    np.testing.assert_allclose(back[1:], d[1:], atol=1e-8)
    assert model.max_distance_m(0.0) == 0.0 and model.max_distance_m(-1.0) == 0.0
    # and the other way round, at times between the legs' times
    for x in np.linspace(0.05, float(t[-1]), 97):
        assert float(model.flight_time_s(model.max_distance_m(float(x)))) == pytest.approx(x, abs=1e-8) \
            or float(model.flight_time_s(1e-12)) > x  # below the shortest leg's time (a positive c0)


def test_cost_is_the_flight_time_plus_the_measurement_time() -> None:
    f = FlightModel(jerk_m_s3=1.0, overhead_s=0.4, overhead_s_per_m=0.02, measurement_time_s=0.5)
    d = np.array([[1.0, 5.0], [11.0, 0.0]])
    np.testing.assert_allclose(f.cost_s(d), f.flight_time_s(d) + 0.5)
    assert float(f.flight_time_s(0.0)) == 0.0  # no leg, no overhead


def test_leg_overhead_is_affine_above_the_floor() -> None:
    base = FlightModel(jerk_m_s3=1.0)
    f = base.with_overhead(0.5, -0.05)
    d = np.array([1.0, 4.0, 9.0])
    np.testing.assert_allclose(f.flight_time_s(d), base.flight_time_s(d) + 0.5 - 0.05 * d)
    low = base.with_overhead(-10.0, 0.0)
    np.testing.assert_allclose(low.flight_time_s(d), base.flight_time_s(d) / 2)
    assert base.with_overhead(0.0, -5.0).overhead_s_per_m == pytest.approx(-0.25)  # raised to −0.5/v


@pytest.mark.parametrize(("mapping", "message"), [
    ({"jerk_m_s3": 0.0}, "config: jerk_m_s3 must be > 0, got 0"),
    ({"overhead_s_per_m": -0.5}, "config: overhead_s_per_m must be > −1/max_speed_m_s = -0.5 s/m"),
    ({"overhead_s": float("inf")}, "config: overhead_s must be a finite number, got inf"),
    ({"jerk_m_s3": "fast"}, "config: jerk_m_s3 must be a number or null"),
])
def test_bad_values_get_a_one_line_error(mapping: dict[str, object], message: str) -> None:
    with pytest.raises(ConfigError) as err:
        from_mapping(FlightModel, mapping)
    assert str(err.value).startswith(message), str(err.value)
    assert "\n" not in str(err.value)


def test_a_null_jerk_from_a_mapping_is_the_trapezoid() -> None:
    assert from_mapping(FlightModel, {"jerk_m_s3": None}) == FlightModel()
