"""A companion killed mid-mission (SIGKILL: a crash, a power cut of the companion computer) and started again,
on every vehicle: the built-in stand-in and the real ArduCopter and PX4 SITLs.

The vehicle flies on while the companion is dead; the restarted companion finds its unfinished mission in its
log, rebuilds the map, learns the vehicle's state again and carries the same mission on to its end (one mission
log, the budget already spent kept spent). On ArduCopter's TCP port the CAMERA_FEEDBACK of the last image taken
while it was dead comes on its new connection (a deferred message, docs/real-autopilot.md) and is fused; the
others are counted lost (simulated sensing has no frames to recover them from).
"""

from __future__ import annotations

from pathlib import Path

import pytest

from companion.fieldtest import FieldTest
from tests.conformance.conftest import Vehicle

pytestmark = [pytest.mark.real_autopilot, pytest.mark.builtin_tcp]  # ArduPilot on TCP, as the real one

KILL_AFTER_IMAGES = 4
DEAD_S = 2.0
"""Wall seconds between the kill and the restart (the restart itself takes a few more: imports, the planner
worker)."""
BUDGET_S = 300.0


def test_a_companion_killed_mid_mission_resumes_it_from_its_log(vehicle: Vehicle, tmp_path: Path) -> None:
    # The hold covers the dead time and the restart (20 wall seconds), so the vehicle waits at its last waypoint
    # instead of beginning its end action, as a hold sized for the field would.
    hold_s = max(10.0, 20.0 * vehicle.speedup)
    test = FieldTest(vehicle.connection, vehicle.operator, tmp_path / "mission", vehicle.home, seed=0,
                     overrides={"problem": {"budget_s": BUDGET_S}, "mission": {"hold_s": hold_s}})
    result = test.fly(timeout_s=BUDGET_S * 3 / vehicle.speedup + 180.0, kill_after_images=KILL_AFTER_IMAGES,
                      dead_s=DEAD_S)
    assert result.killed_at is not None, "the mission never reached the kill"
    s, log = result.summary, result.log
    assert not result.timed_out and result.returncode == 0, (result.operator_log, result.stderr[-2000:])
    assert len(list((test.state_dir / "missions").iterdir())) == 1  # the same mission, not a new one
    [resume] = log.of_kind("resume")
    before = [m for m in log.of_kind("measurement") if m["seq"] < resume["seq"]]
    after = [m for m in log.of_kind("measurement") if m["seq"] > resume["seq"]]
    assert resume["measurements"] == len(before) >= KILL_AFTER_IMAGES  # nothing fused was lost
    assert resume["budget_start_s"] == log.of_kind("budget_start")[0]["budget_start_s"]  # spent stays spent
    assert len(after) >= 5, (len(before), len(after))
    assert s["state"] == "done" and s["upload_failures"] == 0, s
    assert log.of_kind("landed"), "the companion exited before the vehicle landed"
    # The budget counts the dead time; the end is begun within a loop pass of it running out.
    assert s["mission_time_s"] <= BUDGET_S + 1.0 + 0.5 * vehicle.speedup, s
    assert all(abs(leg["overhead_s"]) < 10.0 for leg in log.of_kind("leg")), log.of_kind("leg")
    back = next(r for r in log.records if r["kind"] == "state" and r["state"] == "active"
                and r["seq"] > resume["seq"])
    # Images taken while it was dead: their camera events were sent to nobody (ArduCopter keeps the last one for
    # the next connection), so every index between the last one before the kill and the first one after is
    # either fused or counted lost.
    last_before = max(m["image_index"] for m in before)
    late = [m for m in after if m["capture_time_s"] is not None and m["capture_time_s"] < back["autopilot_time_s"]]
    indices = sorted(m["image_index"] for m in log.of_kind("measurement"))
    assert indices == sorted(set(indices)), indices  # none fused twice
    lost = [r["image_index"] for r in log.of_kind("image_lost")]
    assert sorted(set(range(last_before + 1, min(m["image_index"] for m in after))) - set(indices)) == sorted(lost)
    if vehicle.flavour == "ardupilot" and vehicle.connection.startswith("tcp") and lost:
        # On a TCP port: the deferred CAMERA_FEEDBACK (on UDP it was sent, to a port nobody read).
        assert late and late[0]["image_index"] == max(lost) + 1, (late, lost)
    print(f"\nkill -9 [{vehicle.name}]: images {len(before)} before the kill, {len(after)} after the resume "
          f"({s['measurements']} in all); dead {DEAD_S:g} s, active again "
          f"{back['wall_time_s'] - result.killed_at:.2f} s after the kill; images taken while dead: lost {lost}, "
          f"heard on the new connection {[m['image_index'] for m in late]}; uploads {s['uploads']}, failures "
          f"{s['upload_failures']}; hover {s['hover_wait_s']:.1f} s; mission time {s['mission_time_s']:.1f} of "
          f"{BUDGET_S:g} s; state {s['state']}; ROI trace {s['initial_roi_trace']:.1f} -> "
          f"{s['final_roi_trace']:.1f}")
