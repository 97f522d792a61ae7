"""The vehicle's own flight limits: read over the link before the hand-over, planned with, logged and restored.

Against the built-in SITL over real loopback MAVLink: the stand-in flies S-curves under the jerk limit it reports
(WP_JERK / MPC_JERK_AUTO) and the acceleration of WP_ACC / MPC_ACC_HOR, which differ from the companion's
configured ``problem.flight`` here, so only a companion that read them costs its legs right.
"""

from __future__ import annotations

import struct
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from companion.commands.dryrun import build, fly
from companion.flightparams import LIMITS, ParamReader, param_value, planning_model, vehicle_profile
from companion.legtime import LegTimeModel
from companion.link import Link
from companion.missionlog import read_log
from companion.planner_host import PlannerHost
from companion.state import restore
from mapping import GPParams
from planning.problem import FlightModel, Plan, PlanningProblem, preset
from sitl import Sitl, SitlConfig
from tests.companion.sitl_helpers import records

VEHICLE = {"acceleration_m_s2": 1.5, "jerk_m_s3": 1.0}
"""What the stand-in flies (and reports); the companion is configured with the default 2 m/s² trapezoid."""


def _fly(tmp_path: Path, flavour: str, *, faults: tuple[str, ...] = (),
         mission: dict[str, Any] | None = None) -> tuple[dict[str, Any], Any]:
    sitl_config, config = build(flavour, "benchmark", "greedy", 10.0, 1, None, "simulated", tmp_path, list(faults),
                                {"problem": {"budget_s": 60.0}, "mission": mission or {}})
    assert config["problem"]["flight"]["jerk_m_s3"] is None and config["problem"]["flight"]["acceleration_m_s2"] == 2.0
    return fly(replace(sitl_config, **VEHICLE), config, timeout_s=90.0)


@pytest.mark.parametrize(("flavour", "names"), [
    ("ardupilot", ("WP_SPD", "WP_ACC", "WP_JERK")),
    pytest.param("px4", ("MPC_XY_CRUISE", "MPC_ACC_HOR", "MPC_JERK_AUTO"), marks=pytest.mark.slow),  # ~8 s
])
def test_the_vehicles_limits_are_read_and_the_legs_are_planned_with_them(tmp_path, flavour, names) -> None:
    summary, service = _fly(tmp_path, flavour)
    assert summary["state"] == "done" and summary["measurements"] >= 5, summary
    [model] = records(service, "flight_model")
    assert model["params"] == {names[0]: 2.0, names[1]: 1.5, names[2]: 1.0} and model["missing"] == []
    expected = FlightModel(acceleration_m_s2=1.5, max_speed_m_s=2.0, jerk_m_s3=1.0)
    assert FlightModel(**model["profile"]) == expected
    # logged before the first plan: the first mission was planned with it
    kinds = [r["kind"] for r in records(service)]
    assert kinds.index("flight_model") < kinds.index("preflight")
    legs = records(service, "leg")
    assert len(legs) >= 4
    for leg in legs:
        assert leg["model_s"] == pytest.approx(float(expected.cost_s(leg["distance_m"])), abs=1e-9)
        assert leg["flown_s"] == pytest.approx(leg["model_s"], abs=0.05)  # the stand-in flies that S-curve
    assert abs(summary["leg_profile_overhead_s"]) < 0.02 and abs(summary["leg_overhead_s"]) < 0.05, summary
    # A resumed mission plans with the same profile and correction.
    again = restore(read_log(service.log_dir))
    assert again.flight_profile == expected
    assert again.leg_model.coefficients() == pytest.approx(service.record.leg_model.coefficients())


def test_without_reading_them_the_legs_are_off_and_the_learnt_correction_takes_up_most_of_it(tmp_path) -> None:
    summary, service = _fly(tmp_path, "ardupilot", mission={"flight_model": "configured"})
    assert summary["state"] == "done" and not records(service, "flight_model")
    # S-curves under 1 m/s³ take ~1.8 s longer per leg than the configured trapezoid...
    assert summary["leg_profile_overhead_s"] > 1.0, summary
    # ...which the correction, planned with, learns within a few legs.
    assert abs(summary["leg_overhead_s"]) < 0.5 * summary["leg_profile_overhead_s"], summary
    planned = [r["planned_s"] - r["model_s"] for r in records(service, "leg")]
    assert planned[0] == 0.0 and planned[-1] > 1.0  # the planning model grew by what was learnt


def test_a_limit_the_vehicle_does_not_have_keeps_the_configured_value_with_one_warning(tmp_path) -> None:
    summary, service = _fly(tmp_path, "ardupilot", faults=("unknown-param=WP_ACC",))
    assert summary["state"] == "done", summary
    [model] = records(service, "flight_model")
    assert model["missing"] == ["WP_ACC"] and "WP_ACC" not in model["params"]
    assert FlightModel(**model["profile"]) == FlightModel(acceleration_m_s2=2.0, jerk_m_s3=1.0)  # configured a
    from pymavlink import mavutil

    tlog = mavutil.mavlink_connection(str(service.log_dir / "traffic.tlog"))
    warnings = []
    while (m := tlog.recv_match(type="STATUSTEXT")) is not None:
        if m.get_srcComponent() == 191 and "not read" in m.text:
            warnings.append(m.text)
    assert warnings == ["IPP: WP_ACC not read: configured value"]
    # its reads were resent, then given up (the name was asked for 1 + command_retries times)
    sent = 0
    tlog = mavutil.mavlink_connection(str(service.log_dir / "traffic.tlog"))
    while (m := tlog.recv_match(type="PARAM_REQUEST_READ")) is not None:
        sent += m.param_id == "WP_ACC"
    assert sent == 1 + service.config.link.command_retries


def test_the_reader_resends_until_answered_and_gives_up_on_unknown_names() -> None:
    with Sitl(SitlConfig(flavour="px4", endpoint="udpin:127.0.0.1:0", speedup=1.0, jerk_m_s3=4.0,
                         acceleration_m_s2=3.0)) as sim:
        link = Link(sim.endpoint, system_id=255)
        try:
            link.poll(0.05)  # opens it
            link.heartbeat()
            clock = 0.0
            reader = ParamReader(link.mav, link.send, (1, 1), ["MPC_JERK_AUTO", "MPC_ACC_HOR", "NO_SUCH_PARAM"],
                                 timeout_s=0.3, retries=2, bytewise=True)
            import time

            start = time.monotonic()
            reader.start(0.0)
            while not reader.done and time.monotonic() - start < 10.0:
                for msg in link.poll(0.02):
                    reader.handle(msg)
                clock = time.monotonic() - start
                reader.poll(clock)
            assert reader.done
            assert reader.values == {"MPC_JERK_AUTO": 4.0, "MPC_ACC_HOR": 3.0}
            assert reader.sends == 3 and clock >= 3 * 0.3  # the first send and two resends
        finally:
            link.close()


def test_vehicle_profile_units_fallback_names_and_speed() -> None:
    configured = FlightModel(measurement_time_s=0.5)
    # ArduCopter before 4.8: WPNAV_* in cm/s and cm/s²
    old = {"WPNAV_SPEED": 500.0, "WPNAV_ACCEL": 250.0, "WPNAV_JERK": 1.0}
    profile, used, missing = vehicle_profile(configured, "ardupilot", old, set_speed=True)
    assert profile == FlightModel(acceleration_m_s2=2.5, jerk_m_s3=1.0, measurement_time_s=0.5) and not missing
    assert used == old
    # without set_speed the vehicle cruises at its own speed
    profile, _, _ = vehicle_profile(configured, "ardupilot", old, set_speed=False)
    assert profile.max_speed_m_s == 5.0
    # the 4.8 names win over the old ones; a jerk of 0 is no limit
    profile, _, _ = vehicle_profile(configured, "ardupilot", {**old, "WP_ACC": 3.0, "WP_JERK": 0.0, "WP_SPD": 2},
                                    set_speed=True)
    assert profile.acceleration_m_s2 == 3.0 and profile.jerk_m_s3 is None
    profile, _, missing = vehicle_profile(configured, "px4", {"MPC_ACC_HOR": 3.0}, set_speed=True)
    assert missing == ["MPC_XY_CRUISE", "MPC_JERK_AUTO"] and profile == replace(configured, acceleration_m_s2=3.0)
    assert {limit.field for limit in LIMITS["px4"]} == {"max_speed_m_s", "acceleration_m_s2", "jerk_m_s3"}


def test_param_values_px4_packs_integers_bytewise() -> None:
    class Msg:
        def __init__(self, value: float, param_type: int) -> None:
            self.param_value, self.param_type = value, param_type

    packed = struct.unpack("<f", (7).to_bytes(4, "little", signed=True))[0]
    assert param_value(Msg(packed, 6), bytewise=True) == 7.0  # INT32
    assert param_value(Msg(7.0, 6), bytewise=False) == 7.0  # ArduPilot casts
    assert param_value(Msg(2.5, 9), bytewise=True) == 2.5  # REAL32


def test_the_planning_model_is_the_profile_plus_the_learnt_correction() -> None:
    profile = FlightModel(jerk_m_s3=1.0, overhead_s=0.2)
    assert planning_model(profile, None) == profile and planning_model(profile, LegTimeModel()) == profile
    legs = LegTimeModel()
    for d, extra in [(2.5, 0.9), (5.0, 0.7), (10.0, 0.3), (7.5, 0.5)]:
        legs.add(d, extra)
    c0, c1 = legs.coefficients()
    model = planning_model(profile, legs)
    assert model.overhead_s == pytest.approx(0.2 + c0) and model.overhead_s_per_m == pytest.approx(c1)
    d = np.array([2.0, 6.0])
    np.testing.assert_allclose(model.flight_time_s(d), profile.profile_s(d) + 0.2 + c0 + c1 * d)


class PriorProbe:
    """A planner whose one waypoint says which prior it was built on (``σ², ℓ, μ₀``)."""

    name = "prior-probe"
    action_space = "continuous"

    class Config:
        pass

    def __init__(self, problem: PlanningProblem, config: object = None) -> None:
        self.problem = problem
        gp = problem.config.gp
        self.waypoint = (gp.variance, gp.lengthscale_m, gp.mean)

    def plan(self, state: object, rng: object) -> Plan:
        return Plan((self.waypoint,))

    def with_prior(self, prior: GPParams) -> PriorProbe:
        return PriorProbe(self.problem.with_prior(prior))


def test_the_planner_worker_plans_with_the_prior_it_is_sent(monkeypatch: pytest.MonkeyPatch) -> None:
    """After an onboard refit the service sends the refitted prior with each request; the worker hands it to
    the planner (``with_prior``), and ``None`` is the configured prior again, also after a new flight model."""
    import planning.planner

    monkeypatch.setitem(planning.planner._REGISTRY, "prior-probe", f"{__name__}:PriorProbe")  # this test only
    problem = preset("benchmark")
    host = PlannerHost("prior-probe", problem, PriorProbe.Config(), "thread")
    try:
        import time

        deadline = time.monotonic() + 30.0
        while not host.poll_ready():
            assert time.monotonic() < deadline
            time.sleep(0.01)
        state = PlanningProblem(problem).initial_state()
        refitted = GPParams(0.03, 5.0, 0.45)
        answers = []
        slow = FlightModel(max_speed_m_s=1.0)
        for flight, prior in ((None, None), (None, refitted), (None, refitted), (slow, refitted),
                              (slow, problem.gp.params), (None, None)):
            host.submit(state, [0], flight, prior)
            while (answer := host.poll()) is None:
                assert time.monotonic() < deadline
                time.sleep(0.01)
            answers.append(answer.plan.waypoints_m[0])
        configured, new = (problem.gp.variance, problem.gp.lengthscale_m, problem.gp.mean), (0.03, 5.0, 0.45)
        assert answers == [configured, new, new, new, configured, configured]
    finally:
        host.close()


def test_the_planner_worker_plans_with_the_flight_model_it_is_sent() -> None:
    problem = preset("benchmark")
    host = PlannerHost("greedy", problem, None, "thread")
    try:
        import time

        deadline = time.monotonic() + 30.0
        while not host.poll_ready():
            assert time.monotonic() < deadline
            time.sleep(0.01)
        state = replace(PlanningProblem(problem).initial_state(), budget_s=5.0)
        # 5 s buy the nearest lattice point (1.06 m, 1.46 s at 2 m/s) but nothing at 0.05 m/s
        slow = FlightModel(max_speed_m_s=0.05)
        answers = []
        for flight in (None, slow, None):
            host.submit(state, [0], flight)
            while (answer := host.poll()) is None:
                assert time.monotonic() < deadline
                time.sleep(0.01)
            answers.append(answer.plan)
        assert not answers[0].done and answers[1].done
        assert answers[2] == answers[0]  # None: the problem's own model again
    finally:
        host.close()
