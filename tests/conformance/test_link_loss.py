"""Link loss and TCP reconnect mid-mission, on the built-in ArduPilot stand-in and the real ArduCopter SITL.

The companion reaches the vehicle through a loopback TCP relay (:class:`tests.conformance.relay.TcpRelay`); the
operator has its own link (the vehicle's second port). Once a few images are fused the relay cuts both sockets and
refuses connections for ``REFUSE_S`` seconds, then accepts again. The companion must notice the loss, reconnect,
learn the vehicle's mission again by download (not assume it), take the mission back and fly it to the end.
"""

from __future__ import annotations

import os
import re
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from companion.commands.dryrun import vehicle_home
from companion.fieldtest import FieldTest
from tests.conformance.conftest import SPEEDUP, Vehicle, _builtin
from tests.conformance.relay import TcpRelay

pytestmark = pytest.mark.real_autopilot

REFUSE_S = 4.0
"""Wall seconds the relay refuses the companion: longer than ``link.heartbeat_timeout_s`` (3 s), so the
companion counts the link as lost, not just slow."""
CUT_AFTER_IMAGES = 4


@pytest.fixture(params=("builtin-ardupilot", "ardupilot"))
def tcp_vehicle(request: pytest.FixtureRequest, tmp_path: Path) -> Iterator[Vehicle]:
    """An ArduPilot vehicle whose companion port is TCP (the stand-in as a TCP server, or the real SITL)."""
    name: str = request.param
    if name.startswith("builtin-"):
        proc, endpoint = _builtin("ardupilot", tmp_path, "tcpin:127.0.0.1:0")
        try:
            yield Vehicle(name, "ardupilot", endpoint, endpoint, SPEEDUP[name], vehicle_home(endpoint, 30.0))
        finally:
            proc.terminate()
            proc.wait(10)
        return
    script = os.environ.get("ARDUPILOT_SITL")
    if not script:
        pytest.skip("ARDUPILOT_SITL is not set: no real ardupilot SITL to fly against "
                    "(set it to its start-sitl script)")
    if not Path(script).is_file():
        pytest.skip(f"ARDUPILOT_SITL={script} is not a file")
    from sitl.real import start

    instance = int(os.environ.get("REAL_SITL_INSTANCE", "0"))
    real = start("ardupilot", script, instance, tmp_path / "autopilot", SPEEDUP[name])
    try:
        yield Vehicle(name, "ardupilot", real.connection, real.operator, SPEEDUP[name],
                      vehicle_home(real.connection, 90.0))
    finally:
        real.stop()


def _upstream(connection: str) -> tuple[str, int]:
    found = re.fullmatch(r"tcp:([^:]+):(\d+)", connection)
    assert found, connection
    return found.group(1), int(found.group(2))


def _tlog_after(tlog: Path, wall_s: float) -> list[Any]:
    """Messages in the .tlog stamped at or after ``wall_s`` (Unix seconds)."""
    from pymavlink import mavutil

    out = []
    reader = mavutil.mavlink_connection(str(tlog))
    while (m := reader.recv_match()) is not None:
        if getattr(m, "_timestamp", 0.0) >= wall_s:
            out.append(m)
    return out


def test_the_link_is_cut_mid_mission_and_the_companion_reconnects_and_carries_on(
        tcp_vehicle: Vehicle, tmp_path: Path) -> None:
    vehicle = tcp_vehicle
    relay = TcpRelay(_upstream(vehicle.connection))
    test = FieldTest(relay.connection, vehicle.operator, tmp_path / "mission", vehicle.home, seed=3)
    cut: dict[str, Any] = {}

    def during(log: Any) -> None:
        if cut or len(log.of_kind("measurement")) < CUT_AFTER_IMAGES:
            return
        if not any(r["state"] == "active" for r in log.of_kind("state")):
            return
        cut.update(at=time.monotonic(), wall=time.time(), images=len(log.of_kind("measurement")))
        relay.sever(REFUSE_S)

    try:
        result = test.fly(timeout_s=150.0 * 3 / vehicle.speedup + 120.0 + REFUSE_S, during=during)
    finally:
        relay.close()
    assert cut, "the mission never reached the cut"
    s, log = result.summary, result.log
    assert not result.timed_out and result.returncode == 0, (result.operator_log, result.stderr[-2000:])
    assert s["state"] == "done"

    # The cut, seen by the companion: active → connecting (link lost) → syncing → passive → active again.
    records = log.records
    lost = next(r for r in records if r["kind"] == "state" and r["state"] == "connecting"
                and r["previous"] == "active")
    assert "link lost" in lost["reason"], lost
    after_lost = [r for r in records if r["seq"] > lost["seq"]]
    found = next(r for r in after_lost if r["kind"] == "state" and r["state"] == "syncing")
    # It learnt the vehicle's mission again by download before flying on, and the download showed its own mission.
    synced = next(r for r in after_lost if r["kind"] == "synced")
    assert synced["seq"] > found["seq"] and synced["companion_mission"] is True, synced
    back = next(r for r in after_lost if r["kind"] == "state" and r["state"] == "active")
    assert back["seq"] > synced["seq"]
    # The relay accepted a second connection (the companion's TCP reconnect).
    accepted = relay.times("accepted")
    assert len(accepted) >= 2 and accepted[-1] >= cut["at"] + REFUSE_S, relay.events
    reconnect_s = accepted[-1] - cut["at"]
    # The mission carried on: images fused after the companion was active again.
    before = [r for r in records if r["kind"] == "measurement" and r["seq"] < lost["seq"]]
    after = [r for r in records if r["kind"] == "measurement" and r["seq"] > back["seq"]]
    assert len(after) >= 3, (len(before), len(after))
    # No failed uploads; one in flight at the cut is cancelled, not failed.
    assert s["upload_failures"] == 0, s
    ups = log.of_kind("upload")
    ups_after = [u for u in ups if u["seq"] > back["seq"] and u["ok"]]
    assert ups_after, "no upload after the reconnect"
    assert log.of_kind("landed"), "the companion exited before the vehicle landed"
    # From the .tlog: after the cut the companion asked for the vehicle's mission list (it re-checked), and the
    # vehicle's MISSION_CURRENT was heard again.
    assert result.tlog is not None
    later = _tlog_after(result.tlog, cut["wall"])
    sent = [m.get_type() for m in later if m.get_srcComponent() == 191]
    heard = [m for m in later if m.get_srcComponent() == 1]
    assert "MISSION_REQUEST_LIST" in sent
    assert any(m.get_type() == "MISSION_CURRENT" for m in heard)
    print(f"\nlink loss [{vehicle.name}]: images {len(before)} before the cut, {len(after)} after the reconnect "
          f"({s['measurements']} in all); relay refused {REFUSE_S:g} s, companion reconnected "
          f"{reconnect_s:.2f} s after the cut; link lost logged {lost['wall_time_s'] - cut['wall']:.2f} s after "
          f"the cut, active again {back['wall_time_s'] - cut['wall']:.2f} s after; uploads {s['uploads']} "
          f"({len(ups_after)} after the reconnect), failures {s['upload_failures']}; synced "
          f"{synced['items']} items, companion_mission={synced['companion_mission']}; state {s['state']}; "
          f"ROI trace {s['initial_roi_trace']:.1f} -> {s['final_roi_trace']:.1f}; relay {relay.events}")
