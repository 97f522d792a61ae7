"""Other systems and junk on the link: which autopilot is the vehicle, who may command, the vehicle-type gate, and
inputs dropped at the edge (real pymavlink messages, packed and parsed as they arrive)."""

from __future__ import annotations

import math
import socket
import time

import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from companion.vehicle import VehicleState
from tests.companion.sitl_helpers import mission, records

M = mavlink
ARDUPILOT = M.MAV_AUTOPILOT_ARDUPILOTMEGA
ARMED = M.MAV_MODE_FLAG_SAFETY_ARMED | M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED


def _parsed(system: int, name: str, *args, component: int = 1) -> mavlink.MAVLink_message:
    """``name`` encoded by ``system``/``component`` and parsed back, as the link hands it to the service."""
    encoder = mavlink.MAVLink(None, srcSystem=system, srcComponent=component)
    packed = getattr(encoder, f"{name}_encode")(*args).pack(encoder)
    return mavlink.MAVLink(None).decode(bytearray(packed))


def _heartbeat(system: int, mav_type: int = M.MAV_TYPE_QUADROTOR, base_mode: int = 0, custom_mode: int = 0):
    autopilot = M.MAV_AUTOPILOT_INVALID if mav_type == M.MAV_TYPE_GCS else ARDUPILOT
    return _parsed(system, "heartbeat", mav_type, autopilot, base_mode, custom_mode, 4)


def _position(system: int, boot_ms: int, lat: float = 47.3977, lon: float = 8.5456, rel_m: float = 10.0):
    return _parsed(system, "global_position_int", boot_ms, round(lat * 1e7), round(lon * 1e7), 500_000,
                   round(rel_m * 1e3), 0, 0, 0, 0)


def _bound(system: int = 1, **kwargs) -> VehicleState:
    v = VehicleState(**kwargs)
    for t in (0.0, 1.0, 2.0, 3.0):
        v.handle(_heartbeat(system), t)
    assert v.known and v.system_id == system
    v.handle(_position(system, 10_000), 1.0)
    return v


def test_the_only_autopilot_is_bound_once_it_was_the_only_one_for_the_heartbeat_timeout() -> None:
    v = VehicleState(bind_after_s=3.0)
    for t in (0.0, 1.0, 2.0, 2.9):
        v.handle(_heartbeat(1), t)
        assert not v.known  # another vehicle's first HEARTBEAT may still be on its way
    v.handle(_heartbeat(1), 3.0)
    assert v.known and v.system_id == 1 and v.pop_notices() == []


def test_two_autopilots_and_no_key_bind_neither_and_say_so() -> None:
    v = VehicleState()
    v.handle(_heartbeat(42), 0.0)
    v.handle(_heartbeat(1), 0.1)
    for t in range(1, 10):
        v.handle(_heartbeat(1), t)
        v.handle(_heartbeat(42), t)
    assert not v.known and v.system_id is None
    notices = v.pop_notices()
    assert [(n.kind, n.payload, n.text) for n in notices] == [
        ("vehicle_ambiguous", {"system_ids": [1, 42], "key": "link.vehicle_system_id"},
         "systems 1, 42: set link.vehicle_system_id")]  # once, not per HEARTBEAT


def test_vehicle_system_id_binds_that_vehicle_at_once_and_ignores_the_other() -> None:
    v = VehicleState(vehicle_system_id=1)
    for t in range(3):
        v.handle(_heartbeat(42, base_mode=ARMED, custom_mode=3), t)
    assert not v.known
    v.handle(_heartbeat(1, custom_mode=5), 3.0)
    assert v.known and v.system_id == 1 and v.custom_mode == 5 and not v.armed


def test_once_bound_another_system_changes_nothing() -> None:
    v = _bound(1)
    v.handle(_parsed(1, "home_position", round(47.39 * 1e7), round(8.54 * 1e7), 488_000, 0, 0, 0,
                     [1, 0, 0, 0], 0, 0, 0), 1.0)
    before = (v.position, v.home, v.boot_time_s, v.custom_mode, v.armed, v.heartbeat_local_s)
    v.handle(_heartbeat(42, base_mode=ARMED, custom_mode=3), 2.0)
    assert [(n.kind, n.payload["system_id"]) for n in v.pop_notices()] == [("other_autopilot", 42)]
    for boot_ms in (5, 4_000_000_000, 123):  # random clocks: never a reboot, never a jump
        v.handle(_position(42, boot_ms, lat=10.0, lon=10.0), 2.0)
    v.handle(_parsed(42, "home_position", 0, 0, 0, 0, 0, 0, [1, 0, 0, 0], 0, 0, 0), 2.0)
    v.handle(_parsed(42, "system_time", 1_700_000_000_000_000, 1), 2.0)
    v.handle(_parsed(42, "mission_current", 7), 2.0)
    assert v.handle(_parsed(42, "camera_feedback", 0, 42, 0, 3, round(47.4e7), round(8.5e7), 500.0, 10.0, 0.0,
                            0.0, 90.0, 0.0, 0), 2.0) is None
    assert (v.position, v.home, v.boot_time_s, v.custom_mode, v.armed, v.heartbeat_local_s) == before
    assert v.reboots == 0 and v.mission_current is None and v.best_capture(3) is None
    assert v.dropped == {}  # foreign traffic is ignored, not counted as bad input from the vehicle


def test_commands_are_taken_from_ground_stations_only() -> None:
    v = _bound(1)
    v.handle(_heartbeat(42), 2.0)  # another vehicle
    v.handle(_heartbeat(255, M.MAV_TYPE_GCS), 2.0)
    user_1 = [_parsed(s, "command_long", 1, 191, M.MAV_CMD_USER_1, 0, 1, 0, 0, 0, 0, 0, 0, component=190)
              for s in (255, 42, 254)]
    assert [v.may_command(m) for m in user_1] == [True, False, False]
    named = _bound(1, gcs_system_ids=(254,))
    named.handle(_heartbeat(255, M.MAV_TYPE_GCS), 2.0)
    assert [named.may_command(m) for m in user_1] == [False, False, True]


@pytest.mark.parametrize(("mav_type", "name", "flown"), [
    (M.MAV_TYPE_QUADROTOR, "QUADROTOR", True), (M.MAV_TYPE_HEXAROTOR, "HEXAROTOR", True),
    (M.MAV_TYPE_OCTOROTOR, "OCTOROTOR", True), (M.MAV_TYPE_TRICOPTER, "TRICOPTER", True),
    (M.MAV_TYPE_COAXIAL, "COAXIAL", True), (M.MAV_TYPE_HELICOPTER, "HELICOPTER", True),
    (M.MAV_TYPE_FIXED_WING, "FIXED_WING", False), (M.MAV_TYPE_GROUND_ROVER, "GROUND_ROVER", False),
    (M.MAV_TYPE_VTOL_TILTROTOR, "VTOL_TILTROTOR", False),
])
def test_only_multicopters_are_flown(mav_type: int, name: str, flown: bool) -> None:
    v = VehicleState(bind_after_s=0.0)
    v.handle(_heartbeat(1, mav_type), 0.0)
    assert v.known and v.type_name == name and v.multicopter is flown


NAN, INF = math.nan, math.inf
GOOD_FEEDBACK = (0, 1, 0, 3, round(47.3977e7), round(8.5456e7), 500.0, 10.0, 0.0, 0.0, 90.0, 0.0, 0)


def _feedback(**changes):
    names = ("time_usec", "target_system", "cam_idx", "img_idx", "lat", "lng", "alt_msl", "alt_rel", "roll",
             "pitch", "yaw", "foc_len", "flags")
    values = dict(zip(names, GOOD_FEEDBACK, strict=True)) | changes
    return _parsed(1, "camera_feedback", *values.values())


@pytest.mark.parametrize(("msg", "reason"), [
    (_position(1, 11_000, lat=91.0), "GLOBAL_POSITION_INT.lat out of range"),
    (_position(1, 11_000, lon=-180.5), "GLOBAL_POSITION_INT.lon out of range"),
    (_position(1, 11_000, rel_m=2e6), "GLOBAL_POSITION_INT.relative_alt out of range"),
    (_position(1, 4_000_000_000), "GLOBAL_POSITION_INT.time_boot_ms ahead of the vehicle's clock"),
    (_feedback(alt_rel=NAN), "CAMERA_FEEDBACK.alt_rel not finite"),
    (_feedback(alt_rel=1e30), "CAMERA_FEEDBACK.alt_rel out of range"),
    (_feedback(yaw=INF), "CAMERA_FEEDBACK.yaw not finite"),
    (_feedback(lat=round(95e7)), "CAMERA_FEEDBACK.lat out of range"),
    (_feedback(time_usec=10**12), "CAMERA_FEEDBACK.time_usec ahead of the vehicle's clock"),
    (_parsed(1, "camera_image_captured", 11_000, 0, 0, round(-91e7), 0, 0, 0, [1, 0, 0, 0], 4, 1, b""),
     "CAMERA_IMAGE_CAPTURED.lat out of range"),
    (_parsed(1, "camera_trigger", 10**12, 4), "CAMERA_TRIGGER.time_usec ahead of the vehicle's clock"),
    (_parsed(1, "home_position", round(47.39e7), round(8.54e7), round(3e8), 0, 0, 0, [1, 0, 0, 0], 0, 0, 0),
     "HOME_POSITION.altitude out of range"),
    (_parsed(1, "system_time", 2**63, 11_000), "SYSTEM_TIME.time_unix_usec out of range"),
    (_parsed(1, "timesync", 9 * 10**18, 5), "TIMESYNC.tc1 ahead of the vehicle's clock"),
])
def test_junk_from_the_vehicle_is_dropped_and_counted(msg, reason: str) -> None:
    v = _bound(1)
    v.pop_notices()
    before = (v.position, v.home, v.boot_time_s, v._unix_minus_boot_us)
    assert v.handle(msg, 1.5) is None and v.rejected
    assert v.dropped == {reason: 1}
    assert (v.position, v.home, v.boot_time_s, v._unix_minus_boot_us) == before and v.best_capture(3) is None
    assert [(n.kind, n.payload) for n in v.pop_notices()] == [("input_dropped", {"reason": reason,
                                                                                 "dropped": {reason: 1}})]
    v.handle(msg, 1.6)
    assert v.dropped == {reason: 2} and v.pop_notices() == []  # logged once per reason, counted every time
    v.handle(_position(1, 12_000, lat=47.3978), 1.7)  # the next good message goes through
    assert not v.rejected and v.position.lat_deg == pytest.approx(47.3978) and v.boot_time_s == 12.0


def test_after_an_outage_the_vehicles_clock_is_followed_though_its_heartbeats_come_first() -> None:
    """A 10× simulator behind a link that was down 5 s: its clock moved 50 s on. Its HEARTBEATs (10 a second,
    no time in them) arrive between the timed messages; they must not keep the clock check's allowance at zero."""
    v = _bound(1)  # clock read: 10 s at local 1.0
    v.pop_notices()
    boot_ms, local = 60_000, 6.0
    for _ in range(20):
        v.handle(_heartbeat(1), local)
        v.handle(_position(1, boot_ms, lat=47.3979), local + 0.001)
        boot_ms, local = boot_ms + 1_000, local + 0.1
    assert v.dropped == {} and v.boot_time_s == pytest.approx(79.0) and v.position.lat_deg == pytest.approx(47.3979)
    # A time far ahead of a clock read a moment ago is still junk.
    v.handle(_heartbeat(1), local)
    v.handle(_position(1, boot_ms + 600_000), local + 0.01)
    assert v.rejected and v.dropped == {"GLOBAL_POSITION_INT.time_boot_ms ahead of the vehicle's clock": 1}


def test_a_good_camera_feedback_still_makes_a_capture() -> None:
    v = _bound(1)
    capture = v.handle(_feedback(time_usec=9_000_000), 1.5)
    assert capture is not None and capture.image_index == 3 and capture.relative_alt_m == 10.0
    assert capture.time_s == 9.0 and v.dropped == {}


class _Intruder:
    """System 42 on the companion's own socket: a second vehicle's HEARTBEATs, and junk that claims to be it."""

    def __init__(self, junk: bool) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.mav = mavlink.MAVLink(None, srcSystem=42, srcComponent=1)
        self.junk = junk
        self.next_s = 0.0
        self.sent = 0

    def __call__(self, service, _sim, _operator) -> None:
        now = time.monotonic()
        if now < self.next_s or not service.link.is_open:
            return
        self.next_s = now + 0.02
        port = service.link._conn.port.getsockname()[1]
        msgs = [self.mav.heartbeat_encode(M.MAV_TYPE_QUADROTOR, ARDUPILOT, ARMED, 3, 4)]
        if self.junk:
            n = self.sent
            msgs += [self.mav.global_position_int_encode((n * 7919) % 2**32, 10**9, 10**9, 0, 0, 0, 0, 0, 0),
                     self.mav.command_long_encode(0, 0, M.MAV_CMD_USER_1, 0, 1, 0, 0, 0, 0, 0, 0),
                     self.mav.camera_feedback_encode(0, 0, 0, n, 0, 0, NAN, 1e30, 0, 0, 0, 0, 0),
                     self.mav.mission_ack_encode(0, 0, M.MAV_MISSION_ERROR),
                     self.mav.mission_request_int_encode(0, 0, n % 50, 0)]
        for m in msgs:
            self.sock.sendto(m.pack(self.mav), ("127.0.0.1", port))
        self.sent += 1

    def close(self) -> None:
        self.sock.close()


@pytest.mark.slow  # ~13 s: two vehicles' traffic for a whole mission; CI runs it in its slow step
def test_a_second_vehicle_and_its_junk_do_not_change_the_named_vehicles_mission(tmp_path) -> None:
    baseline, _ = mission(tmp_path / "baseline", "ardupilot", sensing="simulated")
    intruder = _Intruder(junk=True)
    try:
        summary, service = mission(tmp_path / "intruded", "ardupilot", sensing="simulated", during=intruder,
                                   overrides={"link": {"vehicle_system_id": 1}})
    finally:
        intruder.close()
    assert intruder.sent > 50
    assert summary["state"] == "done" and summary["upload_failures"] == 0
    assert summary["measurements"] >= 0.9 * baseline["measurements"] > 0
    assert [r["system_id"] for r in records(service, "vehicle")] == [1]
    assert [r["system_id"] for r in records(service, "other_autopilot")] == [42]
    assert not records(service, "autopilot_reboot") and not records(service, "handover_request")
    assert not records(service, "vehicle_ambiguous")


def test_two_vehicles_and_no_key_the_companion_waits_and_says_why(tmp_path) -> None:
    intruder = _Intruder(junk=False)
    passes = {"since_both": 0}

    def during(service, sim, operator) -> None:
        intruder(service, sim, operator)
        if len(service.vehicle.candidates) > 1 and not service.announcer.pending:
            passes["since_both"] += 1  # both heard and the announcement sent: keep waiting a while

    def both_heard_a_while() -> bool:
        return passes["since_both"] >= 300

    try:
        summary, service = mission(tmp_path, "ardupilot", sensing="simulated", during=during,
                                   stop=both_heard_a_while)
    finally:
        intruder.close()
    assert summary["state"] == "connecting" and summary["error"] == "stopped"
    assert not service.vehicle.known and sorted(service.vehicle.candidates) == [1, 42]
    assert [r["system_ids"] for r in records(service, "vehicle_ambiguous")] == [[1, 42]]
    assert not records(service, "vehicle") and not records(service, "upload")
    from pymavlink import mavutil

    tlog = mavutil.mavlink_connection(str(service.log_dir / "traffic.tlog"))
    notes = []
    while (m := tlog.recv_match(type="STATUSTEXT")) is not None:
        notes.append(m.text)
    assert "IPP: systems 1, 42: set link.vehicle_system_id" in notes


class _AsPlane:
    """pymavlink's module as the SITL's telemetry sees it, but with the quadrotor HEARTBEAT type of a plane."""

    MAV_TYPE_QUADROTOR = M.MAV_TYPE_FIXED_WING

    def __getattr__(self, name: str):
        return getattr(mavlink, name)


def test_a_plane_is_watched_never_commanded(tmp_path, monkeypatch) -> None:
    monkeypatch.setattr("sitl.telemetry.M", _AsPlane())
    passes = {"passive": 0}

    def during(service, _sim, _operator) -> None:
        if service.state == "passive":
            passes["passive"] += 1

    summary, service = mission(tmp_path, "ardupilot", sensing="simulated", during=during,
                               stop=lambda: passes["passive"] >= 300)
    assert summary["state"] == "passive" and summary["error"] == "stopped"
    assert [r["type"] for r in records(service, "vehicle")] == ["FIXED_WING"]
    assert [r["type"] for r in records(service, "vehicle_type_refused")] == ["FIXED_WING"]
    assert not records(service, "preflight") and not records(service, "upload") and not records(service, "plan")
    assert {r["command"] for r in records(service, "command")} <= {511, 512}  # telemetry rates and HOME only


def test_after_an_outage_positions_alone_do_not_bring_the_link_back() -> None:
    """A 5.5 s outage ends with the last HEARTBEAT 5.5 s old: not lost by either limit once positions flow again,
    but not found either until a HEARTBEAT heard after the loss (it would lapse at 6 s, mid-resync)."""
    v = _bound()
    for t in (4.0, 5.0):
        v.handle(_heartbeat(1), t)
        v.handle(_position(1, round(t * 1000)), t + 0.1)
    assert v.link_found(5.2, 3.0) and not v.link_lost(5.2, 3.0)
    assert v.link_lost(8.2, 3.0)  # 3.1 s of silence
    v.handle(_position(1, 10_600), 10.6)  # the outage ends between two HEARTBEATs
    assert not v.link_lost(10.6, 3.0) and not v.link_found(10.6, 3.0)
    assert v.link_lost(11.1, 3.0)  # no HEARTBEAT for 6.1 s
    v.handle(_heartbeat(1), 11.2)
    assert v.link_found(11.2, 3.0) and not v.link_lost(11.2, 3.0)
    v.handle(_heartbeat(1), 12.0)
    assert not v.link_found(15.1, 3.0) and v.link_lost(15.1, 3.0)  # 3.1 s after the last message


def test_a_camera_event_heard_before_binding_outlasts_the_system_times_of_the_binding_wait() -> None:
    # ArduCopter's deferred CAMERA_FEEDBACK is the first message on a new TCP connection; the vehicle is bound
    # only after heartbeat_timeout_s of HEARTBEATs, each with a SYSTEM_TIME (ten a second from a SITL at 10×).
    # Kept in one queue of 32, the SYSTEM_TIMEs of a 3.2 s wait pushed the camera event out (a CI resume test).
    v = VehicleState(bind_after_s=3.0)
    feedback = _parsed(1, "camera_feedback", 1_700_000_000_000_000, 1, 0, 7, 473977000, 85456000, 510.0, 10.0,
                       0.0, 0.0, 0.0, 0.0, 0)
    v.handle(feedback, 0.0)
    for i in range(40):
        t = i * 0.1
        v.handle(_heartbeat(1), t)
        v.handle(_parsed(1, "system_time", 1_700_000_000_000_000 + i * 100_000, 50_000 + i * 100), t)
    assert v.known and v.system_id == 1
    early = v.pop_early()
    assert [m.get_type() for m in early] == ["SYSTEM_TIME", "CAMERA_FEEDBACK"]
    assert early[0].time_boot_ms == 50_000 + 29 * 100  # the latest one before the binding (at i = 30)
    assert early[1].img_idx == 7 and v.pop_early() == []
