"""The MAVLink surface over real loopback sockets: identity, rates, commands, the mission protocol per flavour."""

from __future__ import annotations

import socket

import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from sitl import Sitl, SitlConfig
from sitl.flavours import px4_custom_mode
from tests.sitl.client import Client, M, survey

FLAVOURS = ["ardupilot", "px4"]


@pytest.mark.parametrize(("flavour", "autopilot", "boot_mode"),
                         [("ardupilot", 3, 0), ("px4", 12, px4_custom_mode(3, 0))])
def test_heartbeat_identity(make_sitl, flavour: str, autopilot: int, boot_mode: int) -> None:
    sim, client = make_sitl(flavour=flavour)
    hb = client.heartbeat
    assert (hb.type, hb.autopilot, hb.custom_mode) == (M.MAV_TYPE_QUADROTOR, autopilot, boot_mode)
    assert hb.get_srcSystem() == 1 and hb.get_srcComponent() == 1
    assert hb.base_mode & M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED and not hb.base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED
    assert hb.get_msgbuf()[0] == 0xFD  # MAVLink 2 framing


def test_fresh_ardupilot_streams_only_what_the_real_one_does(make_sitl) -> None:
    """The real ArduCopter to a client that asked for nothing: HEARTBEAT, STATUSTEXT, HOME_POSITION once its home
    is set, and its own TIMESYNC requests (../shared/ardupilot/README.md)."""
    _, client = make_sitl(flavour="ardupilot", speedup=10.0)
    got = client.collect_until(lambda got: any(m.get_type() == "HOME_POSITION" for m in got))
    got += client.collect(0.5)
    kinds = {m.get_type() for m in got}
    assert kinds <= {"HEARTBEAT", "STATUSTEXT", "HOME_POSITION", "TIMESYNC"}
    assert [m.get_type() for m in got].count("HOME_POSITION") == 1
    assert all(m.tc1 == 0 for m in got if m.get_type() == "TIMESYNC")


def test_fresh_px4_streams_its_defaults(make_sitl) -> None:
    _, client = make_sitl(flavour="px4")
    wanted = {"GLOBAL_POSITION_INT", "ATTITUDE", "SYS_STATUS", "EXTENDED_SYS_STATE"}
    kinds = {m.get_type() for m in client.collect_until(lambda got: wanted <= {m.get_type() for m in got})}
    assert wanted <= kinds


@pytest.mark.parametrize("flavour", FLAVOURS)
@pytest.mark.parametrize("rate_hz", [2.0, 10.0, 25.0])
def test_stream_rates_honoured(make_sitl, flavour: str, rate_hz: float) -> None:
    _, client = make_sitl(flavour=flavour)
    assert client.set_interval(M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, rate_hz) == M.MAV_RESULT_ACCEPTED
    client.collect(0.1)
    msgs = [m for m in client.collect(0.6) if m.get_type() == "GLOBAL_POSITION_INT"]
    span_s = (msgs[-1].time_boot_ms - msgs[0].time_boot_ms) / 1000.0
    assert (len(msgs) - 1) / span_s == pytest.approx(rate_hz, rel=0.06)
    assert client.set_interval(M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, 0 if flavour == "ardupilot" else -1) == 0
    client.collect(0.1)
    assert not [m for m in client.collect(0.3) if m.get_type() == "GLOBAL_POSITION_INT"]


def test_request_data_stream_on_ardupilot(make_sitl) -> None:
    _, client = make_sitl(flavour="ardupilot")
    client.mav.request_data_stream_send(1, 1, M.MAV_DATA_STREAM_POSITION, 4, 1)
    wanted = {"GLOBAL_POSITION_INT", "LOCAL_POSITION_NED"}
    kinds = [m.get_type() for m in client.collect_until(lambda got: wanted <= {m.get_type() for m in got})]
    kinds += [m.get_type() for m in client.collect(0.3)]
    assert "GLOBAL_POSITION_INT" in kinds and "LOCAL_POSITION_NED" in kinds and "ATTITUDE" not in kinds


@pytest.mark.parametrize("flavour", FLAVOURS)
def test_autopilot_version_timesync_and_unsupported_commands(make_sitl, flavour: str) -> None:
    sim, client = make_sitl(flavour=flavour)
    asked = len(client.log)  # (the answer may come before the ACK, while the client waits for that)
    assert client.command(M.MAV_CMD_REQUEST_MESSAGE, M.MAVLINK_MSG_ID_AUTOPILOT_VERSION) == 0
    version = client.wait("AUTOPILOT_VERSION", 10.0, since=asked)
    assert version is not None
    needed = (M.MAV_PROTOCOL_CAPABILITY_MISSION_INT | M.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
              | M.MAV_PROTOCOL_CAPABILITY_MAVLINK2)
    assert version.capabilities & needed == needed
    client.mav.timesync_send(0, 123456789)
    reply = client.wait("TIMESYNC", 10.0, lambda m: m.ts1 == 123456789)
    assert reply is not None and 0 < reply.tc1 <= sim.time_s * 1e9 + 1
    assert client.command(M.MAV_CMD_DO_FENCE_ENABLE, 1) == M.MAV_RESULT_UNSUPPORTED
    # Position ready (its one-shot "GPS" text may have gone out before this client was a peer, on a busy machine).
    assert client.wait("HEARTBEAT", 10.0, lambda m: sim.time_s > sim.config.gps_fix_delay_s) is not None
    asked = len(client.log)
    assert client.command(M.MAV_CMD_GET_HOME_POSITION) == M.MAV_RESULT_ACCEPTED
    home = client.wait("HOME_POSITION", 10.0, since=asked)
    assert home.latitude == round(sim.config.home[0] * 1e7)


@pytest.mark.parametrize("flavour", FLAVOURS)
def test_arming_needs_a_position_estimate(make_sitl, flavour: str) -> None:
    _, client = make_sitl(flavour=flavour, gps_fix_delay_s=30.0, speedup=5.0)
    refused = client.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1)
    assert refused in (M.MAV_RESULT_FAILED, M.MAV_RESULT_DENIED)
    assert client.wait("STATUSTEXT", 10.0, lambda m: "position" in m.text.lower(), since=0) is not None


@pytest.mark.parametrize("flavour", FLAVOURS)
def test_mission_round_trip(make_sitl, flavour: str) -> None:
    sim, client = make_sitl(flavour=flavour)
    items = survey(flavour, sim.config.home, [(5.0, 5.0, 8.0), (10.0, 5.0, 14.0)])
    assert client.upload(items) == M.MAV_MISSION_ACCEPTED
    requests = {m.get_type() for m in client.log if m.get_type().startswith("MISSION_REQUEST")}
    assert requests == ({"MISSION_REQUEST"} if flavour == "ardupilot" else {"MISSION_REQUEST_INT"})
    for as_int in (True, False):
        down = client.download(as_int=as_int)
        assert down is not None and len(down) == len(items)
        first = 0
        if flavour == "ardupilot":
            first = 1
            lat = down[0].x if as_int else round(down[0].x * 1e7)
            assert down[0].command == M.MAV_CMD_NAV_WAYPOINT and down[0].z == pytest.approx(sim.config.home[2])
            assert lat == pytest.approx(round(sim.config.home[0] * 1e7), abs=0 if as_int else 50)
        for got, sent in zip(down[first:], items[first:], strict=True):
            # The legacy float MISSION_ITEM carries degrees as float32 (≈ 4e-6° here): hence MISSION_ITEM_INT.
            positional = sent.command in (M.MAV_CMD_NAV_WAYPOINT, M.MAV_CMD_NAV_TAKEOFF)
            x = got.x if as_int else round(got.x * (1e7 if positional else 1))
            # Frames come back as each real firmware returns them (tests/fixtures/real_missions/).
            if flavour == "ardupilot":
                frame = M.MAV_FRAME_GLOBAL_RELATIVE_ALT if positional else M.MAV_FRAME_GLOBAL
            else:
                frame = sent.frame if as_int or not positional else M.MAV_FRAME_GLOBAL_RELATIVE_ALT
            assert (got.command, got.frame, got.z) == (sent.command, frame, pytest.approx(sent.z))
            assert x == pytest.approx(sent.x, abs=0 if as_int else 50)


@pytest.mark.parametrize("flavour", FLAVOURS)
def test_vehicle_re_requests_a_missing_item_then_gives_up(make_sitl, flavour: str) -> None:
    sim, client = make_sitl(flavour=flavour, speedup=10.0)
    client.mav.mission_count_send(1, 1, 3, 0)
    kind = "MISSION_REQUEST" if flavour == "ardupilot" else "MISSION_REQUEST_INT"
    first = client.wait(kind, 1.0)
    again = client.wait(kind, 1.0, lambda m: m.seq == 0)
    assert first is not None and again is not None
    assert (again.get_header().seq - first.get_header().seq) % 256 > 0
    if flavour == "ardupilot":
        cancelled = client.wait("MISSION_ACK", 2.0)
        assert cancelled is not None and cancelled.type == M.MAV_MISSION_OPERATION_CANCELLED
    else:
        assert client.wait("STATUSTEXT", 2.0, lambda m: "timed out" in m.text) is not None
        assert client.wait("MISSION_ACK", 1.0) is None  # PX4 gives the upload up without a MISSION_ACK


@pytest.mark.parametrize(("flavour", "continues"), [("ardupilot", True), ("px4", False)])
def test_invalid_sequence(make_sitl, flavour: str, continues: bool) -> None:
    sim, client = make_sitl(flavour=flavour)
    items = survey(flavour, sim.config.home, [(5.0, 5.0, 8.0)])
    client.mav.mission_count_send(1, 1, len(items), 0)
    client.wait(("MISSION_REQUEST", "MISSION_REQUEST_INT"), 2.0)
    client.send_item(0, items[0])
    client.wait(("MISSION_REQUEST", "MISSION_REQUEST_INT"), 2.0, lambda m: m.seq == 1)
    client.send_item(2, items[2])  # out of order
    ack = client.wait("MISSION_ACK", 2.0)
    assert ack is not None and ack.type == M.MAV_MISSION_INVALID_SEQUENCE
    for seq in range(1, len(items)):
        client.send_item(seq, items[seq])
    final = client.wait("MISSION_ACK", 1.0)
    if continues:
        assert final is not None and final.type == M.MAV_MISSION_ACCEPTED
        assert len(client.download()) == len(items)
    else:
        assert final is None  # the transfer was aborted; stray items are ignored
        assert client.download() is not None and len(sim.autopilot.store) == 0


def test_partial_write_on_ardupilot_and_not_on_px4(make_sitl) -> None:
    sim, client = make_sitl(flavour="ardupilot")
    items = survey("ardupilot", sim.config.home, [(5.0, 5.0, 8.0), (10.0, 5.0, 8.0)])
    assert client.upload(items) == M.MAV_MISSION_ACCEPTED
    replacement = survey("ardupilot", sim.config.home, [(1.0, 2.0, 9.0)], capture=False, end_rtl=False)[2]
    client.mav.mission_write_partial_list_send(1, 1, 4, 4, 0)
    request = client.wait("MISSION_REQUEST", 2.0)
    assert request is not None and request.seq == 4
    client.send_item(4, replacement)
    assert client.wait("MISSION_ACK", 2.0).type == M.MAV_MISSION_ACCEPTED
    down = client.download()
    assert down[4].x == replacement.x and down[4].z == pytest.approx(9.0)
    assert [d.x for d in down[:4]] == [round(sim.config.home[0] * 1e7)] + [it.x for it in items[1:4]]
    client.mav.mission_write_partial_list_send(1, 1, 3, 99, 0)
    assert client.wait("MISSION_ACK", 2.0).type == M.MAV_MISSION_ERROR

    sim_px4, px4 = Sitl(SitlConfig(flavour="px4", speedup=50)), None
    try:
        px4 = Client(sim_px4.start())
        px4.mav.mission_write_partial_list_send(1, 1, 0, 0, 0)
        assert px4.wait("MISSION_ACK", 2.0).type == M.MAV_MISSION_UNSUPPORTED
    finally:
        if px4 is not None:
            px4.close()
        sim_px4.stop()


@pytest.mark.parametrize(("flavour", "refused"), [("ardupilot", True), ("px4", False)])
def test_clear_all_while_flying_the_mission(make_sitl, flavour: str, refused: bool) -> None:
    sim, client = make_sitl(flavour=flavour, speedup=10.0)
    items = survey(flavour, sim.config.home, [(20.0, 20.0, 8.0)])
    assert client.upload(items) == M.MAV_MISSION_ACCEPTED
    assert client.arm() == 0 and client.start_mission(flavour) == 0
    client.collect(0.3)
    client.mav.mission_clear_all_send(1, 1, 0)
    ack = client.wait("MISSION_ACK", 2.0)
    assert ack.type == (M.MAV_MISSION_ERROR if refused else M.MAV_MISSION_ACCEPTED)
    assert sim.autopilot.store.has_mission == refused


def test_params_change_the_flight_model(make_sitl) -> None:
    sim, client = make_sitl(flavour="ardupilot")
    client.mav.param_request_read_send(1, 1, b"WP_SPD", -1)
    value = client.wait("PARAM_VALUE", 2.0)
    assert value.param_id == "WP_SPD" and value.param_value == pytest.approx(2.0)
    client.mav.param_set_send(1, 1, b"WP_SPD", 3.5, M.MAV_PARAM_TYPE_REAL32)
    echoed = client.wait("PARAM_VALUE", 2.0)
    assert echoed.param_value == pytest.approx(3.5) and sim.autopilot.settings.speed_m_s == pytest.approx(3.5)
    client.mav.param_request_list_send(1, 1)
    wanted = {"WP_SPD", "WP_ACC", "RTL_ALT_M", "DISARM_DELAY"}
    got = client.collect_until(lambda got: wanted <= {m.param_id for m in got if m.get_type() == "PARAM_VALUE"})
    names = {m.param_id for m in got if m.get_type() == "PARAM_VALUE"}
    assert wanted <= names


def test_garbage_bytes_do_not_stop_the_vehicle(make_sitl) -> None:
    sim, client = make_sitl(flavour="px4")
    host, port = client.conn.destination_addr if hasattr(client.conn, "destination_addr") else (None, None)
    assert host is not None
    junk = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        for payload in (b"\xfd\x09garbage", bytes(range(256)), b"\xfe" * 40, b""):
            junk.sendto(payload, (host, port))
        # A well-framed COMMAND_LONG with NaN in every parameter.
        client.mav.command_long_send(1, 1, M.MAV_CMD_DO_SET_MODE, 0, *[float("nan")] * 7)
        assert client.wait("COMMAND_ACK", 2.0) is not None
        assert client.command(M.MAV_CMD_REQUEST_MESSAGE, M.MAVLINK_MSG_ID_AUTOPILOT_VERSION) == 0
    finally:
        junk.close()


def test_tcp_server_endpoint() -> None:
    sim = Sitl(SitlConfig(endpoint="tcpin:127.0.0.1:0", speedup=20))
    endpoint = sim.start()
    assert endpoint.startswith("tcp:127.0.0.1:")
    client = Client(endpoint)
    try:
        assert client.heartbeat.autopilot == M.MAV_AUTOPILOT_ARDUPILOTMEGA
        assert client.command(M.MAV_CMD_REQUEST_MESSAGE, M.MAVLINK_MSG_ID_AUTOPILOT_VERSION) == 0
    finally:
        client.close()
        sim.stop()


def test_udpout_endpoint_sends_to_a_listening_client() -> None:
    probe = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    probe.bind(("127.0.0.1", 0))
    port = probe.getsockname()[1]
    probe.close()
    sim = Sitl(SitlConfig(endpoint=f"udpout:127.0.0.1:{port}", speedup=20))
    endpoint = sim.start()
    assert endpoint == f"udpin:127.0.0.1:{port}"
    client = Client(endpoint)
    try:
        assert client.heartbeat.autopilot == M.MAV_AUTOPILOT_ARDUPILOTMEGA
        assert client.command(M.MAV_CMD_REQUEST_MESSAGE, M.MAVLINK_MSG_ID_AUTOPILOT_VERSION) == 0
    finally:
        client.close()
        sim.stop()


def test_every_udp_client_gets_the_traffic(make_sitl) -> None:
    """A companion and a GCS on one UDP port (as in ``companion --sitl``) both see the vehicle."""
    sim, companion = make_sitl(flavour="px4")
    gcs = Client(sim.endpoint, system_id=254, component_id=190)
    try:
        assert gcs.command(M.MAV_CMD_REQUEST_MESSAGE, M.MAVLINK_MSG_ID_AUTOPILOT_VERSION) == 0
        assert companion.wait("AUTOPILOT_VERSION", 2.0) is not None  # broadcast to every peer
        assert gcs.wait("HEARTBEAT", 2.0) is not None and companion.wait("HEARTBEAT", 2.0) is not None
    finally:
        gcs.close()


def test_signing_accepts_only_signed_messages() -> None:
    key = bytes(range(32))
    sim = Sitl(SitlConfig(speedup=20, signing_key=key, gps_fix_delay_s=0.0))
    signed = Client(sim.start(), signing_key=key)
    unsigned = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        assert signed.heartbeat.get_signed()
        assert signed.command(M.MAV_CMD_REQUEST_MESSAGE, M.MAVLINK_MSG_ID_AUTOPILOT_VERSION) == 0
        gcs = mavlink.MAVLink(None, srcSystem=254, srcComponent=190)
        arm = gcs.command_long_encode(1, 1, M.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0).pack(gcs)
        unsigned.sendto(arm, ("127.0.0.1", int(sim.endpoint.rsplit(":", 1)[1])))
        signed.collect(0.3)
        assert not sim.state().armed  # the unsigned command was dropped, not refused
        assert not [m for m in signed.log if m.get_type() == "COMMAND_ACK" and m.command == 400]
    finally:
        unsigned.close()
        signed.close()
        sim.stop()


def test_legacy_float_mission_items_are_accepted(make_sitl) -> None:
    sim, client = make_sitl(flavour="ardupilot")
    items = survey("ardupilot", sim.config.home, [(5.0, 5.0, 8.0)])
    assert client.upload(items, as_float=True) == M.MAV_MISSION_ACCEPTED
    down = client.download()
    assert down[2].x == pytest.approx(items[2].x, abs=50) and down[3].x == 1  # DO_DIGICAM param5 stays 1


def test_udp_peers_that_fall_silent_are_no_longer_sent_to() -> None:
    """A client that went away (or restarted on another source port) stops getting traffic after
    ``peer_timeout_s`` without a message from it; one that keeps sending stays."""
    import time

    from sitl.link import Link

    link = Link("udpin:127.0.0.1:0", peer_timeout_s=1.0)
    gcs = mavlink.MAVLink(None, srcSystem=255, srcComponent=190)
    beat = gcs.heartbeat_encode(M.MAV_TYPE_GCS, M.MAV_AUTOPILOT_INVALID, 0, 0, 0).pack(gcs)
    alive, gone = (socket.socket(socket.AF_INET, socket.SOCK_DGRAM) for _ in range(2))
    try:
        for s in (alive, gone):
            s.sendto(beat, ("127.0.0.1", link.port))
        heard: list[mavlink.MAVLink_message] = []
        deadline = time.monotonic() + 10.0
        while len(heard) < 2 and time.monotonic() < deadline:
            heard += link.poll(0.1)
        assert [m.get_type() for m in heard] == ["HEARTBEAT", "HEARTBEAT"]
        ports = sorted(s.getsockname()[1] for s in (alive, gone))
        assert sorted(p[1] for p in link.peers) == ports
        deadline = time.monotonic() + 10.0  # generous: the silent one goes after 1 s
        while len(link.peers) > 1 and time.monotonic() < deadline:  # only `alive` keeps talking
            alive.sendto(beat, ("127.0.0.1", link.port))
            link.poll(0.05)
            link.send(beat)  # (peers are pruned when sending)
        assert [p[1] for p in link.peers] == [alive.getsockname()[1]]
        for s in (alive, gone):  # what came before `gone` was dropped
            s.settimeout(0.0)
            while True:
                try:
                    s.recv(1024)
                except BlockingIOError:
                    break
        link.send(beat)
        alive.settimeout(5.0)
        assert alive.recv(1024) == beat
        with pytest.raises(BlockingIOError):  # (loopback delivers at once: its copy would be there by now)
            gone.recv(1024)
    finally:
        alive.close()
        gone.close()
        link.close()
