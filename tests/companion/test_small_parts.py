"""Clock map, systemd notifications over a real unix socket, the safety gate, and signing keys."""

import socket

import pytest

from companion.geo import MissionArea
from companion.link import _device_and_baud, load_signing_key
from companion.safety import flight_gate, preflight_gate
from companion.sdnotify import Notifier
from companion.timesync import ClockMap
from companion.vehicle import VehicleState
from mapping import GeoFrame, Grid


def test_clock_map_learns_offset_and_rate_of_a_sped_up_autopilot() -> None:
    clock = ClockMap()
    assert clock.remote_s(1.0) is None
    for k in range(6):
        sent = 100.0 + k
        clock.add_round_trip(sent, sent + 0.002, 5.0 + 10.0 * (sent + 0.001 - 100.0))
    assert clock.rate == pytest.approx(10.0, rel=1e-6)
    assert clock.remote_s(110.0) == pytest.approx(105.0, abs=1e-6)
    assert clock.local_s(105.0) == pytest.approx(110.0, abs=1e-6)
    clock.add_round_trip(200.0, 200.001, 0.5)  # rebooted autopilot: clock went backwards
    assert clock.rate == 1.0 and clock.remote_s(200.0005) == pytest.approx(0.5)


def test_notifier_sends_datagrams_to_notify_socket(tmp_path) -> None:
    path = str(tmp_path / "notify")
    server = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    server.bind(path)
    server.settimeout(2)
    n = Notifier({"NOTIFY_SOCKET": path, "WATCHDOG_USEC": "4000000"})
    assert n.enabled and n.watchdog_interval_s() == 2.0
    assert n.ready("flying")
    assert server.recv(256) == b"READY=1\nSTATUS=flying"
    assert n.watchdog()
    assert server.recv(256) == b"WATCHDOG=1"
    server.close()
    silent = Notifier({})
    assert not silent.enabled and not silent.ready("x") and silent.watchdog_interval_s() is None


class _Hb:
    """A HEARTBEAT-like message from the autopilot (sysid 1, comp 1)."""

    def __init__(self, custom_mode: int, armed: bool, autopilot: int = 3, status: int = 4) -> None:
        self.type, self.autopilot, self.custom_mode = 2, autopilot, custom_mode
        self.base_mode = 1 | (128 if armed else 0)
        self.system_status = status

    def get_type(self) -> str:
        return "HEARTBEAT"

    def get_srcSystem(self) -> int:
        return 1

    def get_srcComponent(self) -> int:
        return 1


def test_flight_gate_refuses_stale_heartbeat_other_mode_disarm_failsafe_and_bad_waypoints() -> None:
    area = MissionArea(Grid(10, 10, 4.0), GeoFrame(47.0, 8.0), 5.0, 30.0)
    v = VehicleState(bind_after_s=0.0)  # bound at its first HEARTBEAT: this test is about the gate
    v.handle(_Hb(3, True), 10.0)
    ok = dict(handed_mode="AUTO", requested_modes=(), heartbeat_timeout_s=3.0, link_open=True, area=area)
    assert flight_gate(v, 11.0, positions_m=[(5.0, 5.0, 8.0)], **ok) is None
    assert "heartbeat" in flight_gate(v, 13.5, **ok)
    assert "outside" in flight_gate(v, 11.0, positions_m=[(5.0, 5.0, 40.0)], **ok)
    assert "link" in flight_gate(v, 11.0, **{**ok, "link_open": False})
    v.handle(_Hb(5, True), 12.0)
    assert "LOITER" in flight_gate(v, 12.0, **ok)
    assert flight_gate(v, 12.0, **{**ok, "requested_modes": ("LOITER",)}) is None
    v.handle(_Hb(3, False), 13.0)
    assert "disarmed" in flight_gate(v, 13.0, **ok)
    v.handle(_Hb(3, True, status=6), 14.0)
    assert "failsafe" in flight_gate(v, 14.0, **ok)
    assert "armed" in preflight_gate(v, 14.0, heartbeat_timeout_s=3, link_open=True, positions_m=[], area=area,
                                     airborne_altitude_m=1.0)
    v.handle(_Hb(0, False), 15.0)
    assert preflight_gate(v, 15.0, heartbeat_timeout_s=3, link_open=True, positions_m=[], area=area,
                          airborne_altitude_m=1.0) is None


def test_signing_key_file_hex_or_passphrase(tmp_path) -> None:
    hexkey = tmp_path / "hex.key"
    hexkey.write_text("ab" * 32 + "\n")
    assert load_signing_key(hexkey) == bytes([0xAB] * 32)
    phrase = tmp_path / "phrase.key"
    phrase.write_text("correct horse battery staple")
    key = load_signing_key(phrase)
    assert len(key) == 32 and key != load_signing_key(hexkey)


def test_serial_connection_strings_are_split_for_pymavlink() -> None:
    assert _device_and_baud("/dev/ttyAMA0:921600") == ("/dev/ttyAMA0", 921600)
    assert _device_and_baud("/dev/ttyUSB0,57600") == ("/dev/ttyUSB0", 57600)
    assert _device_and_baud("udpin:0.0.0.0:14550") == ("udpin:0.0.0.0:14550", 115200)
    assert _device_and_baud("tcp:127.0.0.1:5760")[0] == "tcp:127.0.0.1:5760"


def test_tcp_link_notices_the_peer_closing_and_reconnects() -> None:
    from pymavlink.dialects.v20 import ardupilotmega as mavlink

    from companion.link import Link

    server = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    server.bind(("127.0.0.1", 0))
    server.listen(2)
    server.settimeout(2)
    link = Link(f"tcp:127.0.0.1:{server.getsockname()[1]}", reconnect_interval_s=0.05)
    try:
        link.poll(0.0)
        first, _ = server.accept()
        first.close()  # the autopilot end goes away (e.g. a router restart)
        for _ in range(100):
            link.poll(0.02)
            if link.opens == 2:
                break
        assert link.opens == 2 and "closed" in (link.last_error or "")
        second, _ = server.accept()
        encoder = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
        second.sendall(encoder.heartbeat_encode(2, 3, 0, 0, 4).pack(encoder) + b"\x00garbage\xfd\x01")
        got = []
        for _ in range(50):
            got += link.poll(0.02)
            if got:
                break
        assert [m.get_type() for m in got] == ["HEARTBEAT"]
        second.close()
    finally:
        link.close()
        server.close()


def test_a_cancelled_upload_tells_the_vehicle_and_then_sends_nothing() -> None:
    from pymavlink.dialects.v20 import common as mavlink

    from companion.geo import MissionItem
    from companion.mission import MissionUpload, Outcome

    sent: list = []
    mav = mavlink.MAVLink(None, srcSystem=255, srcComponent=191)
    item = MissionItem(16, 6, 0.0, 0.0, 0.0, 0.0, 473900000, 85400000, 14.0, 1)
    upload = MissionUpload(mav, lambda m: sent.append(m) or True, (1, 1), [item, item, item], timeout_s=0.5)
    upload.start(0.0)
    assert [m.get_type() for m in sent] == ["MISSION_COUNT"]
    upload.cancel(0.1, "pilot took over (mode LOITER)")
    ack = sent[-1]
    assert ack.get_type() == "MISSION_ACK" and ack.type == mavlink.MAV_MISSION_OPERATION_CANCELLED
    assert (ack.target_system, ack.target_component) == (1, 1)
    assert upload.outcome is Outcome.FAILED and upload.stats.cancelled
    assert upload.stats.error == "cancelled: pilot took over (mode LOITER)"
    count = len(sent)
    upload.poll(5.0)  # timeouts no longer resend
    request = mav.mission_request_int_encode(255, 191, 0, 0)
    request._header.srcSystem, request._header.srcComponent = 1, 1
    upload.handle(request, 5.1)  # nor do late requests get answers
    assert len(sent) == count


def test_a_re_request_during_the_ack_check_is_served_not_ignored() -> None:
    """No final ACK in time → the upload checks by download; but when the *last item* was what got lost, the
    vehicle is still receiving and asks for it again. That request is served (and the check dropped), where
    before the vehicle's request was ignored and the check's MISSION_REQUEST_LIST ran into a live upload."""
    from pymavlink.dialects.v20 import common as mavlink

    from companion.geo import MissionItem
    from companion.mission import MissionUpload, Outcome

    sent: list = []
    mav = mavlink.MAVLink(None, srcSystem=255, srcComponent=191)
    item = MissionItem(16, 6, 0.0, 0.0, 0.0, 0.0, 473900000, 85400000, 14.0, 1)
    upload = MissionUpload(mav, lambda m: sent.append(m) or True, (1, 1), [item, item], timeout_s=0.5)

    def from_vehicle(msg):
        msg._header.srcSystem, msg._header.srcComponent = 1, 1
        return msg

    upload.start(0.0)
    for seq in (0, 1):
        upload.handle(from_vehicle(mav.mission_request_int_encode(255, 191, seq, 0)), 0.1 + seq / 10)
    assert [m.get_type() for m in sent] == ["MISSION_COUNT", "MISSION_ITEM_INT", "MISSION_ITEM_INT"]
    upload.poll(0.8)  # no ACK: the check by download starts
    assert sent[-1].get_type() == "MISSION_REQUEST_LIST"
    upload.handle(from_vehicle(mav.mission_request_int_encode(255, 191, 1, 0)), 0.9)  # it never got item 1
    assert sent[-1].get_type() == "MISSION_ITEM_INT" and sent[-1].seq == 1
    upload.handle(from_vehicle(mav.mission_ack_encode(255, 191, mavlink.MAV_MISSION_ACCEPTED, 0)), 1.0)
    assert upload.outcome is Outcome.DONE and not upload.stats.verified_by_download


@pytest.mark.parametrize("answer", ["same", "differs", "denied"])
def test_a_lost_final_ack_of_a_partial_write_is_checked_by_reading_the_range_back(answer) -> None:
    """ArduPilot serves MISSION_REQUEST_INT without a list when it is not receiving, and DENIES it while it is:
    so a partial write whose final ACK is lost is checked by reading its range back, not the whole mission."""
    from pymavlink.dialects.v20 import common as mavlink

    from companion.geo import MissionItem
    from companion.mission import MissionUpload, Outcome

    sent: list = []
    mav = mavlink.MAVLink(None, srcSystem=255, srcComponent=191)
    items = [MissionItem(16, 6, 0.0, 0.0, 0.0, 0.0, 473900000 + i, 85400000, 14.0, 1) for i in range(4)]
    upload = MissionUpload(mav, lambda m: sent.append(m) or True, (1, 1), items, partial=(2, 3), timeout_s=0.5)

    def from_vehicle(msg):
        msg._header.srcSystem, msg._header.srcComponent = 1, 1
        return msg

    def item_msg(seq: int, it: MissionItem):
        return from_vehicle(mav.mission_item_int_encode(255, 191, seq, it.frame, it.command, 0, it.autocontinue,
                                                        it.param1, it.param2, it.param3, it.param4, it.x, it.y,
                                                        it.z, 0))

    upload.start(0.0)
    assert sent[-1].get_type() == "MISSION_WRITE_PARTIAL_LIST"
    for seq in (2, 3):
        upload.handle(from_vehicle(mav.mission_request_int_encode(255, 191, seq, 0)), 0.1 * seq)
    upload.poll(1.0)  # no final ACK
    assert sent[-1].get_type() == "MISSION_REQUEST_INT" and sent[-1].seq == 2  # the range, no REQUEST_LIST
    if answer == "denied":
        upload.handle(from_vehicle(mav.mission_ack_encode(255, 191, mavlink.MAV_MISSION_DENIED, 0)), 1.1)
        assert sent[-1].get_type() == "MISSION_ITEM_INT" and sent[-1].seq == 3  # still receiving: item 3 again
        upload.handle(from_vehicle(mav.mission_ack_encode(255, 191, mavlink.MAV_MISSION_ACCEPTED, 0)), 1.2)
        assert upload.outcome is Outcome.DONE and not upload.stats.verified_by_download
        return
    upload.handle(item_msg(2, items[2]), 1.1)
    assert sent[-1].get_type() == "MISSION_REQUEST_INT" and sent[-1].seq == 3
    upload.handle(item_msg(3, items[3] if answer == "same" else items[0]), 1.2)
    if answer == "same":
        assert upload.outcome is Outcome.DONE and upload.stats.verified_by_download
        assert not [m for m in sent if m.get_type() == "MISSION_REQUEST_LIST"]
    else:
        assert upload.outcome is Outcome.RUNNING and upload.stats.restarts == 1
        assert sent[-1].get_type() == "MISSION_WRITE_PARTIAL_LIST"  # written again


def test_a_reopened_connection_resends_what_was_in_flight_at_once() -> None:
    """A TCP cut shorter than the heartbeat timeout: the link reopens, and the upload and the command in flight
    on the old connection are sent again on the next poll, not after their timeouts (a burst cut by the relay
    used to wait its whole 1.5 s first)."""
    from types import SimpleNamespace

    from pymavlink.dialects.v20 import common as mavlink

    from companion.config import LinkConfig
    from companion.geo import MissionItem
    from companion.mission import MissionUpload
    from companion.protocol import ProtocolRunner

    sent: list = []
    mav = mavlink.MAVLink(None, srcSystem=255, srcComponent=191)
    link = SimpleNamespace(mav=mav, send=lambda m: sent.append(m) or True, opens=1, is_open=True)
    now = [0.0]
    runner = ProtocolRunner(link, LinkConfig(), lambda: (1, 1), lambda: now[0], lambda *a, **k: None,
                            lambda c: None)
    item = MissionItem(16, 6, 0.0, 0.0, 0.0, 0.0, 473900000, 85400000, 14.0, 1)
    runner.start_transfer(MissionUpload(mav, link.send, (1, 1), [item, item], timeout_s=1.5), lambda t: None)
    runner.queue_command(511, (33.0, 1e5))
    runner.poll(0.0)
    assert [m.get_type() for m in sent] == ["MISSION_COUNT", "COMMAND_LONG"]
    now[0] = 0.5
    runner.poll(0.5)  # the same connection, before the timeouts: nothing is resent
    assert len(sent) == 2
    link.opens = 2  # the connection was reopened
    now[0] = 0.6
    runner.poll(0.6)
    assert [m.get_type() for m in sent[2:]] == ["MISSION_COUNT", "COMMAND_LONG"]
    runner.poll(0.7)  # once only
    assert len(sent) == 4
