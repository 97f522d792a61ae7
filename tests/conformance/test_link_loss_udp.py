"""Link loss mid-mission on a UDP companion link, on the built-in PX4 stand-in and the real PX4 SITL.

PX4's onboard link is UDP: there is no connection to lose, so a cut is silence. The companion listens on the
relay's port (:class:`tests.conformance.relay.UdpRelay`); the relay stands where a companion would (for the real
PX4 it binds 14540+N, the port the onboard link streams to). Once a few images are fused, the relay lets the
companion's next in-flight upload start (its MISSION_COUNT reaches the vehicle, its items do not), then drops
every datagram both ways for ``SILENT_S`` wall seconds. The operator has its own link (PX4's GCS link on 14550,
or the stand-in's endpoint), so the vehicle is never without a ground station. The companion must count the
link as lost after its heartbeat timeout, learn the vehicle's mission again by download once it hears it, take
the mission back and fly it to the end. The image whose camera event fell into the silence is counted as lost
(simulated source) or, with a geotagging camera beside the companion (:mod:`tests.conformance.camera`) and the
``frames`` source, fused from its frame.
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
from tests.conformance.camera import GeotaggingCamera, check_recovered
from tests.conformance.conftest import SPEEDUP, Vehicle, _builtin
from tests.conformance.relay import UdpRelay
from tests.conformance.test_link_loss import _tlog_after, loss_and_return

pytestmark = pytest.mark.real_autopilot

SILENT_S = 4.0
"""Wall seconds the relay drops everything: longer than ``link.heartbeat_timeout_s`` (3 s), so the companion
counts the link as lost, not just slow."""
CUT_AFTER_IMAGES = 4


@pytest.fixture(params=("builtin-px4", "px4"))
def udp_vehicle(request: pytest.FixtureRequest, tmp_path: Path) -> Iterator[tuple[Vehicle, UdpRelay]]:
    """A PX4 vehicle whose companion link is UDP, and the relay the companion reaches it through."""
    name: str = request.param
    if name.startswith("builtin-"):
        proc, endpoint = _builtin("px4", tmp_path)
        found = re.fullmatch(r"udpout:([^:]+):(\d+)", endpoint)
        assert found, endpoint
        relay = UdpRelay(server=(found.group(1), int(found.group(2))))
        try:
            yield (Vehicle(name, "px4", relay.connection, endpoint, SPEEDUP[name], vehicle_home(endpoint, 30.0)),
                   relay)
        finally:
            relay.close()
            proc.terminate()
            proc.wait(10)
        return
    script = os.environ.get("PX4_SITL")
    if not script:
        pytest.skip("PX4_SITL is not set: no real px4 SITL to fly against (set it to its start-sitl script)")
    if not Path(script).is_file():
        pytest.skip(f"PX4_SITL={script} is not a file")
    from sitl.real import start

    instance = int(os.environ.get("REAL_SITL_INSTANCE", "0"))
    real = start("px4", script, instance, tmp_path / "autopilot", SPEEDUP[name])
    # The relay takes the port the onboard link streams to, before anything else sends PX4 a datagram from
    # elsewhere (PX4 keeps the first sender as its partner).
    relay = UdpRelay(listen_port=14540 + instance)
    try:
        time.sleep(1.0)
        yield (Vehicle(name, "px4", relay.connection, real.operator, SPEEDUP[name],
                       vehicle_home(relay.connection, 90.0)), relay)
    finally:
        relay.close()
        real.stop()


def _field_test(vehicle: Vehicle, tmp_path: Path, overrides: dict[str, Any] | None = None) -> FieldTest:
    # The end hold covers the silence in the vehicle's time, as the default 10 s does a 4 s outage at 1×: at 10×
    # the 4 wall seconds are 40 s of flight, and the stand-in flew the whole queue it held and began its RTL.
    hold_s = max(10.0, (SILENT_S + 1.0) * vehicle.speedup + 10.0)
    return FieldTest(vehicle.connection, vehicle.operator, tmp_path / "mission", vehicle.home, seed=3,
                     overrides={"mission": {"hold_s": hold_s}, **(overrides or {})})


def _fly_silenced(vehicle: Vehicle, relay: UdpRelay, test: FieldTest) -> tuple[Any, float]:
    """The mission, silenced at the first upload after ``CUT_AFTER_IMAGES`` images; also when the silence began
    (Unix seconds)."""
    result = test.fly(timeout_s=150.0 * 3 / vehicle.speedup + 120.0 + SILENT_S,
                      during=relay.cut_after(CUT_AFTER_IMAGES, SILENT_S))
    assert relay.armed, "the mission never reached the cut"
    assert relay.times("upload started: cutting"), relay.events
    assert relay.times("severed") and relay.times("restored"), relay.events
    cut_wall = relay.severed_wall_s
    assert cut_wall is not None
    assert not result.timed_out and result.returncode == 0, (result.operator_log, result.stderr[-2000:])
    assert result.summary["state"] == "done", result.summary
    assert result.tlog is not None
    return result, cut_wall


def _gaps(tlog: Path) -> list[int]:
    """Image indices missing from the CAMERA_IMAGE_CAPTURED the companion heard."""
    indices = sorted({int(m.image_index) for m in _tlog_after(tlog, 0.0) if m.get_type() == "CAMERA_IMAGE_CAPTURED"})
    return sorted(set(range(indices[0], indices[-1] + 1)) - set(indices)) if indices else []


def test_the_udp_link_goes_silent_mid_mission_and_the_companion_takes_the_mission_back(
        udp_vehicle: tuple[Vehicle, UdpRelay], tmp_path: Path) -> None:
    vehicle, relay = udp_vehicle
    result, cut_wall = _fly_silenced(vehicle, relay, _field_test(vehicle, tmp_path))
    s, log = result.summary, result.log
    records = log.records
    lost, after_lost, found, synced, back = loss_and_return(records)
    # Lost after the heartbeat timeout (3 s) of silence, not before the silence began.
    assert lost["wall_time_s"] >= cut_wall, (lost["wall_time_s"], cut_wall)
    before = [r for r in records if r["kind"] == "measurement" and r["seq"] < lost["seq"]]
    after = [r for r in records if r["kind"] == "measurement" and r["seq"] > back["seq"]]
    assert len(after) >= 3, (len(before), len(after))
    assert s["upload_failures"] == 0, s
    ups_after = [u for u in log.of_kind("upload") if u["seq"] > back["seq"] and u["ok"]]
    assert ups_after, "no upload after the link came back"
    assert log.of_kind("landed"), "the companion exited before the vehicle landed"
    assert relay.dropped > 0

    # From the .tlog: after the silence the companion asked for the vehicle's mission and was answered, and
    # heard MISSION_CURRENT again; what the vehicle said about the cut upload is printed.
    later = _tlog_after(result.tlog, cut_wall)
    sent = [m.get_type() for m in later if m.get_srcComponent() == 191]
    heard = [m for m in later if m.get_srcComponent() == 1]
    assert "MISSION_REQUEST_LIST" in sent
    assert any(m.get_type() == "MISSION_COUNT" for m in heard)
    assert any(m.get_type() == "MISSION_CURRENT" for m in heard)
    acks = [int(m.type) for m in heard if m.get_type() == "MISSION_ACK"]
    # Images whose camera event fell into the silence are counted as lost (this test's source is simulated: no
    # frames to recover them from), one per gap in the indices heard.
    gaps = _gaps(result.tlog)
    assert s["lost_images"] == len(gaps), (s["lost_images"], gaps)
    assert [r["image_index"] for r in log.of_kind("image_lost")] == gaps
    texts = [r["text"] for r in after_lost if r["kind"] == "autopilot_statustext"]
    print(f"\nUDP silence [{vehicle.name}]: images {len(before)} before the cut, {len(after)} after the companion "
          f"was active again ({s['measurements']} in all); relay silent {SILENT_S:g} s, dropped {relay.dropped} "
          f"datagrams; link lost logged {lost['wall_time_s'] - cut_wall:.2f} s after the silence began, syncing "
          f"{found['wall_time_s'] - cut_wall:.2f} s, active again {back['wall_time_s'] - cut_wall:.2f} s; synced "
          f"{synced['items']} items, companion_mission={synced['companion_mission']}; MISSION_ACK types from the "
          f"vehicle after the cut {acks}; vehicle texts {texts}; uploads {s['uploads']} ({len(ups_after)} after), "
          f"failures {s['upload_failures']}; images lost {gaps}; state {s['state']}; ROI trace "
          f"{s['initial_roi_trace']:.1f} -> {s['final_roi_trace']:.1f}; relay {[e for _, e in relay.events]}")


def test_an_image_taken_in_the_silence_is_fused_from_the_cameras_geotagged_frame(
        udp_vehicle: tuple[Vehicle, UdpRelay], tmp_path: Path) -> None:
    """A camera with its own trigger line goes on writing geotagged frames while the companion's link is silent
    (:class:`tests.conformance.camera.GeotaggingCamera`); the companion, on the ``frames`` source, fuses the image
    whose CAMERA_IMAGE_CAPTURED fell into the silence from its frame, at the waypoint it was taken at."""
    vehicle, relay = udp_vehicle
    frames = tmp_path / "frames"
    frames.mkdir()
    test = _field_test(vehicle, tmp_path, {"sensing": {"source": "frames", "frames_dir": str(frames)}})
    camera = GeotaggingCamera.for_area(frames, test.config()["area"], seed=3)
    relay.tap = camera.tap
    result, _ = _fly_silenced(vehicle, relay, test)
    s, log = result.summary, result.log
    gaps = _gaps(result.tlog)
    at = check_recovered(log, s, gaps, camera)
    print(f"\nimage recovered [{vehicle.name}]: indices {gaps} fell into the silence, fused from the camera's frames "
          f"at waypoints {at}; {s['measurements']} images fused, "
          f"{len(camera.written)} frames written; recovered {s['recovered_images']}, lost {s['lost_images']}; "
          f"state {s['state']}; ROI trace {s['initial_roi_trace']:.1f} -> {s['final_roi_trace']:.1f}")
