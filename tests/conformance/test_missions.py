"""The same scenarios on every vehicle: the built-in stand-in and the real ArduCopter and PX4 SITLs.

Each test runs ``companion run --config C --until-done`` as its own process against the vehicle, with the example
config's defaults (planner ``auto``), and a ground-station operator on the vehicle's second port that starts the
mission as QGroundControl does (see :mod:`companion.fieldtest`).
"""

from __future__ import annotations

from pathlib import Path

import pytest

from companion.fieldtest import FieldTest
from tests.conformance.conftest import Vehicle

pytestmark = pytest.mark.real_autopilot


def _timeout_s(vehicle: Vehicle) -> float:
    return 150.0 * 3 / vehicle.speedup + 120.0


def test_a_whole_mission_is_flown_replanned_in_flight_and_ends_with_rtl(vehicle: Vehicle, tmp_path: Path) -> None:
    test = FieldTest(vehicle.connection, vehicle.operator, tmp_path / "mission", vehicle.home, seed=0)
    result = test.fly(timeout_s=_timeout_s(vehicle))
    s = result.summary
    assert not result.timed_out and result.returncode == 0, (result.operator_log, result.stderr[-2000:])
    assert s["state"] == "done" and s["flavour"] == vehicle.flavour
    assert s["measurements"] >= 20
    assert s["final_roi_trace"] <= 0.15 * s["initial_roi_trace"]
    assert s["upload_failures"] == 0
    # Nothing is lost on a clean link: the vehicle's image indices run without gaps (a gap would be counted as a
    # lost image, so this checks that the companion reads each firmware's index as it counts).
    assert s["lost_images"] == 0 and s["recovered_images"] == 0, s
    assert s["hover_wait_s"] <= 0.05 * s["mission_time_s"]
    log = result.log
    # In-flight re-upload: the waypoints flown include ones that were uploaded after the budget clock started.
    start = log.of_kind("budget_start")[0]["budget_start_s"]
    first_in_flight = next(r for r in log.of_kind("upload") if r["ok"] and r["autopilot_time_s"] > start)
    measured = {r["index"] for r in log.of_kind("measurement")}
    assert max(measured) >= first_in_flight["waypoints"] - 1
    assert len([r for r in log.of_kind("upload") if r["ok"] and r["autopilot_time_s"] > start]) >= 10
    # RTL at budget end, and --until-done exited only once the vehicle was down and disarmed.
    assert log.of_kind("end_action")[0]["action"] == "RTL"
    assert log.of_kind("landed"), "the companion exited before the vehicle landed"
    # The vehicle's own limits were read before the hand-over and planned with: flown legs within ±0.3 s of the
    # planning model (profile + the correction learnt in flight), on average.
    [model] = log.of_kind("flight_model")
    assert model["missing"] == [], model
    assert abs(s["leg_overhead_s"]) <= 0.3, (s["leg_overhead_s"], s["leg_profile_overhead_s"])
    if vehicle.flavour == "ardupilot":
        # One "Auto mission changed, restarted command" per in-flight upload at most (ArduCopter restarts its
        # waypoint once per write it sees in AUTO; the uploads are single bursts).
        ups = [r for r in log.of_kind("upload") if r["ok"]]
        assert all(u["steps"] == 1 for u in ups)  # each upload one transfer
        if vehicle.name.startswith("builtin-"):
            # The stand-in decides per 20 ms simulation step that received items (2 ms of wall time at 10×): a
            # burst whose datagrams a loaded machine delivers more than a step apart counts twice there (seen in
            # CI: 37, then 42 restarts for 33 uploads, every upload one transfer). Real firmware: one each.
            assert s["mission_restarts"] <= s["uploads"] + s["uploads"] // 2
        else:
            assert s["mission_restarts"] <= s["uploads"]


def test_a_pilot_takeover_makes_the_companion_passive_and_silent(vehicle: Vehicle, tmp_path: Path) -> None:
    test = FieldTest(vehicle.connection, vehicle.operator, tmp_path / "takeover", vehicle.home, seed=1)
    result = test.fly(timeout_s=_timeout_s(vehicle), take_over_after_images=3)
    assert result.took_over, (result.operator_log, result.stderr[-2000:])
    states = [(r["previous"], r["state"], r["reason"]) for r in result.log.of_kind("state")]
    assert any(p == "active" and s == "passive" and "pilot took over" in why for p, s, why in states), states
    assert result.sent_after_takeover() == []


def test_a_dry_run_flies_against_the_vehicle_with_the_built_in_operator(vehicle: Vehicle, tmp_path: Path) -> None:
    """``companion --sitl --connect URL --operator URL``: the dry-run mission against a vehicle the user runs."""
    import json
    import subprocess
    import sys

    out = tmp_path / "summary.json"
    done = subprocess.run([sys.executable, "-m", "companion.cli", "--sitl", "--connect", vehicle.connection,
                           "--operator", vehicle.operator, "--speedup", f"{vehicle.speedup:g}", "--seed", "2",
                           "--quiet", "--log-dir", str(tmp_path / "logs"), "--summary-json", str(out)],
                          capture_output=True, text=True, timeout=_timeout_s(vehicle))
    assert done.returncode == 0, done.stderr[-2000:]
    s = json.loads(out.read_text())
    assert s["state"] == "done" and s["flavour"] == vehicle.flavour and s["upload_failures"] == 0
    # On a shortfall, the states and losses say why (CI once saw 18 images where 34 is usual, with no log kept).
    from companion.missionlog import read_log

    log = read_log(Path(s["log_dir"]))
    why = [(r["kind"], round(r["autopilot_time_s"] or 0.0, 2), r.get("state") or r.get("image_index") or r.get("index"),
            r.get("reason", "")) for r in log.records
           if r["kind"] in ("state", "capture_ignored", "capture_skipped", "waypoint_missed", "hover")]
    assert s["measurements"] >= 20 and s["final_roi_trace"] <= 0.15 * s["initial_roi_trace"], (s, why)
