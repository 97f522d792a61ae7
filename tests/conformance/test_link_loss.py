"""Link loss and TCP reconnect mid-mission, on the built-in ArduPilot stand-in and the real ArduCopter SITL.

The companion reaches the vehicle through a loopback TCP relay (:class:`tests.conformance.relay.TcpRelay`); the
operator has its own link (the vehicle's second port). Once a few images are fused, the relay lets the companion's
next in-flight upload start (its MISSION_COUNT or MISSION_WRITE_PARTIAL_LIST reaches the vehicle, its items do
not), cuts both sockets and refuses connections for ``REFUSE_S`` seconds, then accepts again. The companion must
notice the loss, reconnect, learn the vehicle's mission again by download (not assume it), take the mission back
and fly it to the end.

What the real ArduCopter does here (V4.8.0-dev SITL at 10×): it keeps waiting for the cut upload's items and
answers every MISSION_REQUEST_LIST with MISSION_ACK DENIED until, 8 s of its time after the cut, it sends "Mission
upload timeout" and gives the upload up; then the download works. It accepts the new TCP connection on its
SERIAL0 port at once and goes on flying the mission it holds meanwhile.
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
from companion.mav import MAV_CMD_NAV_LOITER_TIME, MAV_CMD_NAV_RETURN_TO_LAUNCH
from tests.conformance.camera import GeotaggingCamera, check_recovered
from tests.conformance.conftest import SPEEDUP, Vehicle, _builtin
from tests.conformance.relay import TcpRelay

pytestmark = pytest.mark.real_autopilot

REFUSE_S = 4.0
"""Wall seconds the relay refuses the companion: longer than ``link.heartbeat_timeout_s`` (3 s), so the
companion counts the link as lost, not just slow."""
CUT_AFTER_IMAGES = 4
HOLD_WALL_S = 10.0
"""The missions' end hold in wall seconds, where the vehicle is to wait out the outage: at 10× the default
10 s hold is 1 s of wall time, so the 4 s cut would let it begin its RTL item, and by default
(``mission.resume_after_end_action`` off) that ends the mission. Scaled with the speedup, the hold covers the
outage as the default covers a 4 s outage in the field. The last test here flies the default hold."""


def _long_hold(vehicle: Vehicle) -> dict[str, Any]:
    return {"mission": {"hold_s": max(10.0, HOLD_WALL_S * vehicle.speedup)}}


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


def _set_current_outcomes(msgs: list[Any]) -> list[tuple[int, int | None, int | None]]:
    """For each DO_SET_MISSION_CURRENT the companion sent: (target item, COMMAND_ACK result, the vehicle's next
    MISSION_CURRENT.seq after that ACK)."""
    out = []
    for i, m in enumerate(msgs):
        if m.get_type() != "COMMAND_LONG" or m.command != 224 or m.get_srcComponent() != 191 or m.confirmation:
            continue
        result = current = None
        for later in msgs[i + 1:]:
            kind = later.get_type()
            if result is None and kind == "COMMAND_ACK" and later.command == 224:
                result = int(later.result)
            elif result is not None and kind == "MISSION_CURRENT":
                current = int(later.seq)
                break
        out.append((int(m.param1), result, current))
    return out


def loss_and_return(records: list[dict[str, Any]]) -> tuple[dict[str, Any], list[dict[str, Any]], dict[str, Any],
                                                             dict[str, Any], dict[str, Any]]:
    """The companion's side of a link loss in its log: active → connecting ("link lost") → syncing → synced →
    active ("handed over in AUTO"). Returns those records (and every record after the loss)."""
    lost = next(r for r in records if r["kind"] == "state" and r["state"] == "connecting"
                and r["previous"] == "active")
    assert "link lost" in lost["reason"], lost
    after_lost = [r for r in records if r["seq"] > lost["seq"]]
    found = next(r for r in after_lost if r["kind"] == "state" and r["state"] == "syncing")
    # It asked for the vehicle's mission again after the reconnect (the vehicle may refuse while it still waits
    # for the cut upload), and took the mission back only on a download that showed its own mission ("handed
    # over in AUTO" follows only that).
    synced = next(r for r in after_lost if r["kind"] == "synced")
    assert synced["seq"] > found["seq"]
    back = next(r for r in after_lost if r["kind"] == "state" and r["state"] == "active")
    assert back["seq"] > synced["seq"] and back["reason"] == "handed over in AUTO", back
    return lost, after_lost, found, synced, back


def _fly_with_a_cut(vehicle: Vehicle, tmp_path: Path, refuse_s: float, overrides: dict[str, Any] | None = None,
                    frames: Path | None = None) -> tuple[Any, TcpRelay, dict[str, Any]]:
    """The mission through the relay, cut at the first upload after ``CUT_AFTER_IMAGES`` images. With
    ``frames``, a geotagging camera taps the operator's link (never cut) and writes its frames there
    (``cut["camera"]``)."""
    relay = TcpRelay(_upstream(vehicle.connection))
    operator_relay = TcpRelay(_upstream(vehicle.operator)) if frames is not None else None
    test = FieldTest(relay.connection, operator_relay.connection if operator_relay else vehicle.operator,
                     tmp_path / "mission", vehicle.home, seed=3, overrides=overrides or {})
    camera = None
    if operator_relay is not None and frames is not None:
        camera = GeotaggingCamera.for_area(frames, test.config()["area"], seed=3)
        operator_relay.tap = camera.tap
    try:
        result = test.fly(timeout_s=150.0 * 3 / vehicle.speedup + 120.0 + refuse_s,
                          during=relay.cut_after(CUT_AFTER_IMAGES, refuse_s))
    finally:
        relay.close()
        if operator_relay is not None:
            operator_relay.close()
    assert relay.armed, "the mission never reached the cut"
    cut: dict[str, Any] = dict(relay.armed, camera=camera)
    assert relay.times("upload started: cutting"), relay.events
    cut["at"], cut["wall"] = relay.times("severed")[0], relay.severed_wall_s
    s = result.summary
    assert not result.timed_out and result.returncode == 0, (result.operator_log, result.stderr[-2000:])
    assert s["state"] == "done"
    # The relay accepted a second connection (the companion's TCP reconnect) once it listened again.
    accepted = relay.times("accepted")
    assert len(accepted) >= 2 and accepted[-1] >= cut["at"] + refuse_s, relay.events
    cut["reconnect_s"] = accepted[-1] - cut["at"]
    cut["reconnect_wall"] = cut["wall"] + cut["reconnect_s"]
    return result, relay, cut


def test_the_link_is_cut_mid_mission_and_the_companion_reconnects_and_carries_on(
        tcp_vehicle: Vehicle, tmp_path: Path) -> None:
    vehicle = tcp_vehicle
    result, relay, cut = _fly_with_a_cut(vehicle, tmp_path, REFUSE_S, _long_hold(vehicle))
    s, log = result.summary, result.log

    # The cut, seen by the companion: active → connecting (link lost) → syncing → passive → active again.
    records = log.records
    lost, after_lost, found, synced, back = loss_and_return(records)
    # Refused downloads are asked again a few times a second, not in a loop (it was ~150 a second).
    failed_checks = [r for r in after_lost if r["kind"] == "handover_check_failed" and r["seq"] < back["seq"]]
    refused_s = (back["wall_time_s"] - found["wall_time_s"])
    assert len(failed_checks) <= 10 * refused_s + 3, (len(failed_checks), refused_s)
    reconnect_s = cut["reconnect_s"]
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
    # The vehicle's wait at its last queued waypoint during the outage is hover, not flight: the legs after it
    # are costed as they fly, and the mission goes on to the end of its budget (before the hover was subtracted
    # from the leg it fell in, the real ArduCopter ended at 103 of 150 s, every leg costed at ~29 s).
    unseen = log.of_kind("hover_unseen")
    assert all(abs(leg["overhead_s"]) < 10.0 for leg in log.of_kind("leg")), log.of_kind("leg")
    assert s["mission_time_s"] >= 0.8 * s["budget_s"], s
    # From the .tlog: after the cut the companion asked for the vehicle's mission list (it re-checked), and the
    # vehicle's MISSION_CURRENT was heard again.
    assert result.tlog is not None
    later = _tlog_after(result.tlog, cut["wall"])
    sent = [m.get_type() for m in later if m.get_srcComponent() == 191]
    heard = [m for m in later if m.get_srcComponent() == 1]
    assert "MISSION_REQUEST_LIST" in sent
    assert any(m.get_type() == "MISSION_COUNT" for m in heard)  # a download answered
    assert any(m.get_type() == "MISSION_CURRENT" for m in heard)
    denied = sum(1 for m in heard if m.get_type() == "MISSION_ACK" and m.type == 14)  # MAV_MISSION_DENIED
    texts = [r["text"] for r in after_lost if r["kind"] == "autopilot_statustext"]
    set_current = [u["set_current"] for u in ups_after if u["set_current"] is not None]
    # The vehicle flew past the end of what it held while the link was down: the companion's first upload after
    # the reconnect points it at the first new item with DO_SET_MISSION_CURRENT, and the vehicle goes there.
    jumps = _set_current_outcomes(later)
    if set_current:
        assert jumps, "set_current planned but no DO_SET_MISSION_CURRENT in the .tlog"
    for target, ack, current in jumps:
        assert ack == 0 and current == target, jumps
    print(f"\nlink loss [{vehicle.name}]: images {len(before)} before the cut, {len(after)} after the reconnect "
          f"({s['measurements']} in all); relay refused {REFUSE_S:g} s, companion reconnected "
          f"{reconnect_s:.2f} s after the cut; link lost logged {lost['wall_time_s'] - cut['wall']:.2f} s after "
          f"the cut, active again {back['wall_time_s'] - cut['wall']:.2f} s after; uploads {s['uploads']} "
          f"({len(ups_after)} after the reconnect), failures {s['upload_failures']}; synced "
          f"{synced['items']} items, companion_mission={synced['companion_mission']}; downloads refused (DENIED) "
          f"{denied}, failed hand-over checks {len(failed_checks)} over {refused_s:.2f} s; upload timeout text "
          f"{[t for t in texts if 'timeout' in t.lower() or 'timed out' in t.lower()]}; set_current after "
          f"reconnect {set_current}, DO_SET_MISSION_CURRENT (target, ack, next MISSION_CURRENT) {jumps}; "
          f"hover {s['hover_wait_s']:.1f} s (found after the reconnect {sum(h['wait_s'] for h in unseen):.1f} s), "
          f"mission time {s['mission_time_s']:.1f} of {s['budget_s']:g} s; state {s['state']}; "
          f"ROI trace {s['initial_roi_trace']:.1f} -> {s['final_roi_trace']:.1f}; relay {relay.events}")


SHORT_REFUSE_S = 0.5
"""A cut shorter than the heartbeat timeout: the companion's TCP reconnect (``link.reconnect_interval_s``, 1 s)
comes back before the link counts as lost."""
SHORT_HOLD_WALL_S = 3.0
"""The mission's end hold in wall seconds for the short cut. At 1× the default 10 s hold covers the ~1 s
reconnect ten times over; at 10× it is 1 s of wall time, no longer than the reconnect, so a cut that fell just
before the vehicle reached the end of what it held let it start its RTL (seen once in CI: 5 images, then the end
action). Scaled with the speedup, the hold covers the gap as it does in the field."""


def test_a_short_cut_is_reconnected_and_the_cut_upload_completed(tcp_vehicle: Vehicle, tmp_path: Path) -> None:
    vehicle = tcp_vehicle
    hold_s = max(10.0, SHORT_HOLD_WALL_S * vehicle.speedup)
    result, relay, cut = _fly_with_a_cut(vehicle, tmp_path, SHORT_REFUSE_S, {"mission": {"hold_s": hold_s}})
    s, log = result.summary, result.log
    records = log.records
    states = [(r["previous"], r["state"], r["reason"]) for r in log.of_kind("state")]
    lost = [st for st in states if st[1] == "connecting" and st[0] != "connecting"]
    after = [r for r in records if r["kind"] == "measurement" and r["wall_time_s"] > cut["reconnect_wall"]]
    before = [r for r in records if r["kind"] == "measurement" and r["wall_time_s"] < cut["wall"]]
    assert len(after) >= 3, (len(before), len(after))
    assert s["upload_failures"] == 0, s
    assert log.of_kind("landed"), "the companion exited before the vehicle landed"
    ups = log.of_kind("upload")
    first_after = next(u for u in ups if u["wall_time_s"] > cut["wall"])
    assert first_after["ok"], first_after
    bursts_off = log.of_kind("bursts_off")
    # The burst cut by the relay fell back to item by item (one restart per item sent, that upload only); the
    # reopened connection turns bursts on again, so ArduCopter restarts its waypoint once per upload as before
    # the cut, not once per item for the rest of the flight (seen on the real one before the fix: 123 restarts
    # for 25 uploads).
    if s["mission_restarts"] is not None:
        allowed = s["uploads"] + (s["uploads"] // 2 if vehicle.name.startswith("builtin-") else 0) \
            + first_after["items_sent"]
        assert s["mission_restarts"] <= allowed, (s["mission_restarts"], s["uploads"])
    assert result.tlog is not None
    later = _tlog_after(result.tlog, cut["wall"])
    jumps = _set_current_outcomes(later)
    for target, ack, current in jumps:
        assert ack == 0 and current == target, jumps
    print(f"\nshort cut [{vehicle.name}]: images {len(before)} before the cut, {len(after)} after the reconnect "
          f"({s['measurements']} in all); relay refused {SHORT_REFUSE_S:g} s, companion reconnected "
          f"{cut['reconnect_s']:.2f} s after the cut; link-lost states {lost}; first upload after the cut "
          f"ok={first_after['ok']} resends={first_after['resends']} restarts={first_after['restarts']} "
          f"steps={first_after['steps']} {first_after['duration_ms']:.0f} ms; bursts_off {len(bursts_off)}, "
          f"bursts_on {len(log.of_kind('bursts_on'))}; "
          f"uploads {s['uploads']}, failures {s['upload_failures']}, retries {s['upload_retries']}, "
          f"mission restarts {s['mission_restarts']}; DO_SET_MISSION_CURRENT {jumps}; state {s['state']}; "
          f"ROI trace {s['initial_roi_trace']:.1f} -> {s['final_roi_trace']:.1f}")


def test_images_taken_while_the_link_is_down_are_fused_from_the_cameras_frames(tcp_vehicle: Vehicle,
                                                                              tmp_path: Path) -> None:
    """The 4 s cut with a geotagging camera beside the companion (:mod:`tests.conformance.camera`, on the
    operator's link, which ArduCopter's CAMERA_FEEDBACK reaches too) and the ``frames`` source: the images
    whose CAMERA_FEEDBACK the companion missed during the outage are fused from their frames.

    The real ArduCopter sends the last CAMERA_FEEDBACK it could not send on the companion's channel once a
    client is connected again (one pending message per channel, not a queue): with one image taken in the
    outage nothing is missed (seen once: only index 7 in the outage, heard after the reconnect). Four
    waypoints are kept queued, so the vehicle takes three or more images while the companion is cut off and
    all but the last are missed."""
    vehicle = tcp_vehicle
    frames = tmp_path / "frames"
    frames.mkdir()
    result, relay, cut = _fly_with_a_cut(vehicle, tmp_path, REFUSE_S,
                                         {"sensing": {"source": "frames", "frames_dir": str(frames)},
                                          "planner": {"queue_depth": 4}, **_long_hold(vehicle)}, frames)
    s, log = result.summary, result.log
    camera = cut["camera"]
    assert result.tlog is not None
    heard = sorted({int(m.img_idx) for m in _tlog_after(result.tlog, 0.0) if m.get_type() == "CAMERA_FEEDBACK"})
    gaps = sorted(set(range(heard[0], heard[-1] + 1)) - set(heard))
    at = check_recovered(log, s, gaps, camera)
    # The last image of the outage: its CAMERA_FEEDBACK came on the new connection (ArduCopter's deferred
    # message), before the companion was active again, and was fused as heard.
    lost, _, found, _, _ = loss_and_return(log.records)
    late = [m for m in log.of_kind("measurement") if m["seq"] > lost["seq"] and m["message"] == "CAMERA_FEEDBACK"
            and m["capture_time_s"] < found["autopilot_time_s"]]
    assert [m["image_index"] for m in late] == [gaps[-1] + 1], (late, gaps)
    print(f"\nimages recovered [{vehicle.name}]: indices {gaps} fell into the {REFUSE_S:g} s outage, fused from the "
          f"camera's frames at waypoints {at}; image {late[0]['image_index']} (captured "
          f"{found['autopilot_time_s'] - late[0]['capture_time_s']:.1f} s before the reconnect) heard on the new "
          f"connection; {s['measurements']} images fused, "
          f"{len(camera.written)} frames written; recovered {s['recovered_images']}, lost {s['lost_images']}; "
          f"state {s['state']}; ROI trace {s['initial_roi_trace']:.1f} -> {s['final_roi_trace']:.1f}")


def test_a_vehicle_that_began_its_rtl_item_in_the_outage_is_left_to_fly_home(tcp_vehicle: Vehicle,
                                                                            tmp_path: Path) -> None:
    """The 4 s cut with the default 10 s hold: at 10× the vehicle flies what it holds, waits out its hold and
    begins its RTL item, which ArduCopter flies in AUTO (seen on the real one in session 22: at the reconnect it
    was at item 18, over home, descending through 5.8 m). With ``mission.resume_after_end_action`` off (the
    default) that is the mission's end: after the reconnect the companion sends no upload, no
    DO_SET_MISSION_CURRENT and no mode command, and the vehicle lands in AUTO from its RTL item."""
    from companion.ending import FLYING_ITS_END_ITEM

    vehicle = tcp_vehicle
    result, relay, cut = _fly_with_a_cut(vehicle, tmp_path, REFUSE_S)
    s, log = result.summary, result.log
    records = log.records
    lost = next(r for r in records if r["kind"] == "state" and r["state"] == "connecting"
                and r["previous"] == "active")
    after_lost = [r for r in records if r["seq"] > lost["seq"]]
    states = [(r["previous"], r["state"], r["reason"]) for r in after_lost if r["kind"] == "state"]
    assert [st[:2] for st in states[:3]] == [("connecting", "syncing"), ("syncing", "ending"),
                                             ("ending", "done")], states
    assert states[1][2] == "the vehicle began the end action by itself while the link was lost", states
    assert log.of_kind("end")[-1]["reason"] == FLYING_ITS_END_ITEM
    assert log.of_kind("landed"), "the companion exited before the vehicle landed"
    assert not [r for r in after_lost if r["kind"] in ("upload", "plan")]
    # The last image of the outage, whose CAMERA_FEEDBACK ArduCopter sends on the new connection (deferred), is
    # held through the resync and fused before the mission is finished.
    fused_after = [r["image_index"] for r in after_lost if r["kind"] == "measurement"]
    assert len(fused_after) == 1, fused_after
    assert result.tlog is not None
    later = _tlog_after(result.tlog, cut["wall"])
    steering = [m for m in later if m.get_srcComponent() == 191 and m.get_type() == "COMMAND_LONG"
                and m.command in (176, 224)]  # DO_SET_MODE, DO_SET_MISSION_CURRENT
    assert not steering, steering
    # The vehicle never left AUTO (ArduCopter custom mode 3) while armed after the cut: it flew its RTL item.
    modes = {int(m.custom_mode) for m in later if m.get_type() == "HEARTBEAT" and m.get_srcComponent() == 1
             and m.base_mode & 128}
    assert modes == {3}, modes
    current = [int(m.seq) for m in later if m.get_type() == "MISSION_CURRENT" and m.get_srcComponent() == 1]
    print(f"\nRTL item in the outage [{vehicle.name}]: states after the loss {[st[:2] for st in states]}; "
          f"ending: {states[1][2]!r}; end: {log.of_kind('end')[-1]['reason']!r}; images {s['measurements']} "
          f"({fused_after} fused after the loss), "
          f"mission time {s['mission_time_s']:.1f} of {s['budget_s']:g} s; MISSION_CURRENT after the cut "
          f"{sorted(set(current))}; armed modes after the cut {sorted(modes)}; steering commands after the cut "
          f"{len(steering)}; landed {bool(log.of_kind('landed'))}")


BLOCK_VEHICLE_S = 60.0
"""How long (the vehicle's time) no upload lands: several legs to the hold, then six of the default 10 s holds."""


def test_a_live_companion_keeps_the_vehicle_at_its_hold_while_no_upload_lands(tcp_vehicle: Vehicle,
                                                                          tmp_path: Path) -> None:
    """The link stays up but drops every upload message for 60 s of the vehicle's time (a link slow and lossy
    enough that no upload lands), with the default 10 s hold. The vehicle flies what it holds and waits at its
    hold; the companion restarts the hold every 2.5 s of the vehicle's time with DO_SET_MISSION_CURRENT to the
    hold item (ArduCopter restarts a NAV_LOITER_TIME it flies on that command), so the vehicle does not begin
    its RTL item while its companion is there. Once uploads land again the mission goes on to its budget."""
    vehicle = tcp_vehicle
    relay = TcpRelay(_upstream(vehicle.connection))
    test = FieldTest(relay.connection, vehicle.operator, tmp_path / "mission", vehicle.home, seed=3,
                     overrides={"problem": {"budget_s": 150.0}})
    block: dict[str, Any] = {}

    def during(log: Any) -> None:
        if block or len(log.of_kind("measurement")) < 3:
            return
        if any(r["state"] == "active" for r in log.of_kind("state")):
            block.update(wall=time.time(), images=len(log.of_kind("measurement")))
            relay.block_uploads(BLOCK_VEHICLE_S / vehicle.speedup)

    try:
        result = test.fly(timeout_s=150.0 * 3 / vehicle.speedup + 120.0, during=during)
    finally:
        relay.close()
    s, log = result.summary, result.log
    assert block, "the mission never reached the block"
    assert not result.timed_out and result.returncode == 0, (result.operator_log, result.stderr[-2000:])
    assert s["state"] == "done", s
    assert relay.blocked_messages > 0, relay.events
    end_wall = block["wall"] + BLOCK_VEHICLE_S / vehicle.speedup
    restarts = log.of_kind("hold_restarted")
    during_block = [r for r in restarts if block["wall"] <= r["wall_time_s"] <= end_wall + 1.0]
    assert len(during_block) >= 2, restarts
    assert result.tlog is not None
    later = _tlog_after(result.tlog, block["wall"])
    jumps = [j for j in _set_current_outcomes(later) if j[0] in {r["item"] for r in restarts}]
    # Each restart accepted, and the vehicle still at the hold after it (its next MISSION_CURRENT).
    assert jumps and all(ack == 0 and current == target for target, ack, current in jumps), jumps
    ending = next(r for r in log.of_kind("state") if r["state"] == "ending")
    assert "by itself" not in ending["reason"], ending
    after = [r for r in log.of_kind("measurement") if r["wall_time_s"] > end_wall]
    assert len(after) >= 3, (block, len(after))
    longest = max(r["wait_s"] for r in log.of_kind("hover"))
    assert longest > 10.0, log.of_kind("hover")  # longer than the hold: without the restarts it would have ended
    assert log.of_kind("landed"), "the companion exited before the vehicle landed"
    print(f"\nuploads blocked [{vehicle.name}]: {BLOCK_VEHICLE_S:g} s of the vehicle's time from image "
          f"{block['images']}, {relay.blocked_messages} upload messages dropped; hold restarts {len(restarts)} "
          f"(waited {[round(r['waited_s'], 1) for r in restarts]} s), DO_SET_MISSION_CURRENT (target, ack, next "
          f"MISSION_CURRENT) {jumps}; longest hover {longest:.1f} s; images {s['measurements']} ({len(after)} "
          f"after the block); ending {ending['reason']!r}; mission time {s['mission_time_s']:.1f} of "
          f"{s['budget_s']:g} s; upload failures {s['upload_failures']}")


def test_a_mission_half_written_by_a_cut_upload_is_taken_back_and_completed(tcp_vehicle: Vehicle,
                                                                          tmp_path: Path) -> None:
    """ArduCopter writes an upload's items as they arrive (``benchmarks/cut_upload_probe.py``). The link is cut
    as the first item past the end of what the vehicle holds arrives in an upload that grows the mission, and
    stays cut longer than the vehicle's 8 s upload timeout: the vehicle gives the upload up with the new
    mission's first items and no hold or end action after them. After the reconnect the companion must see its
    own mission in that, hand over, and complete it (it refused it until session 26, and stayed passive while
    the vehicle hovered at the end of what it had)."""
    vehicle = tcp_vehicle
    relay = TcpRelay(_upstream(vehicle.connection))
    test = FieldTest(relay.connection, vehicle.operator, tmp_path / "mission", vehicle.home, seed=3,
                     overrides=_long_hold(vehicle))
    armed: dict[str, Any] = {}
    refuse_s = max(REFUSE_S, 12.0 / vehicle.speedup + 1.0)

    def during(log: Any) -> None:
        if armed or len(log.of_kind("measurement")) < CUT_AFTER_IMAGES:
            return
        ups = [u for u in log.of_kind("upload") if u["ok"]]
        if ups and any(r["state"] == "active" for r in log.of_kind("state")):
            armed.update(items=len(ups[-1]["items"]), uploads=len(ups))
            relay.sever_at_next_upload(refuse_s, through_seq=len(ups[-1]["items"]))

    try:
        result = test.fly(timeout_s=150.0 * 3 / vehicle.speedup + 120.0 + refuse_s, during=during)
    finally:
        relay.close()
    s, log = result.summary, result.log
    assert armed and relay.times("severed"), (armed, relay.events)
    assert not result.timed_out and result.returncode == 0, (result.operator_log, result.stderr[-2000:])
    cut_wall = relay.severed_wall_s
    assert cut_wall is not None
    states = [(r["previous"], r["state"], r["reason"]) for r in log.of_kind("state")]
    assert s["state"] == "done", (s, states)
    lost, after_lost, found, synced, back = loss_and_return(log.records)
    assert log.of_kind("handover_refused") == []
    # What the vehicle held after the cut, from the resync's download in the .tlog: the new mission's first
    # items, the last of them not the end action (the mission half-written).
    assert result.tlog is not None
    later = _tlog_after(result.tlog, cut_wall)
    count = next(m for m in later if m.get_type() == "MISSION_COUNT" and m.get_srcComponent() == 1)
    held = {m.seq: m.command for m in later if m.get_type() == "MISSION_ITEM_INT" and m.get_srcComponent() == 1
            and m.seq < count.count}
    assert count.count == armed["items"] and held.get(count.count - 1) not in (None, MAV_CMD_NAV_RETURN_TO_LAUNCH,
                                                                              MAV_CMD_NAV_LOITER_TIME), held
    ups_after = [u for u in log.of_kind("upload") if u["seq"] > back["seq"]]
    assert ups_after and ups_after[0]["ok"], ups_after[:1]
    images_after = [r for r in log.of_kind("measurement") if r["seq"] > back["seq"]]
    # The vehicle had flown what it held to its end (mission COMPLETE, hovering); the grown mission was set
    # going again (DO_SET_MISSION_CURRENT, MAV_CMD_MISSION_START: companion.hold.MissionRestarter).
    restarts = log.of_kind("mission_restarted")
    assert len(images_after) >= 3, (len(images_after), restarts, s)
    assert s["upload_failures"] == 0, s
    print(f"\nhalf-written mission [{vehicle.name}]: cut at item {armed['items']} of upload {armed['uploads'] + 1}; "
          f"the vehicle then held {count.count} items, the last {held.get(count.count - 1)}; states after the "
          f"cut {[st[1] for st in states if st]}; back {back['reason']!r}; first upload after it ok, "
          f"{ups_after[0]['items_sent']} items sent; mission restarts (at, to) "
          f"{[(r['current'], r['target']) for r in restarts]}; images {s['measurements']} ({len(images_after)} after); "
          f"state {s['state']}")
