"""Junk and a second vehicle on the link (issue 12): the parser keeps datagrams apart, the junk generator makes
what it says, and whole dry-run missions under 100 datagrams/s of junk fly as they do without it."""

from __future__ import annotations

import socket
import time
from collections import Counter
from pathlib import Path
from typing import Any

import pytest
from pymavlink import mavutil
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from companion.link import Link
from companion.missionlog import MissionLogWriter
from sitl.junk import KINDS, Junk
from tests.companion.sitl_helpers import JunkOnLink, junk_mission, mission, non_finite_in_log, records

SEED = 3
BUDGET_S = 40.0
RATE_HZ = 100.0
"""Junk datagrams per wall second (the issue's rate; the dry run's speed-up is 10)."""


def _bound_link(vehicle: socket.socket) -> tuple[Link, tuple[str, int]]:
    """A companion link (UDP client of ``vehicle``) whose socket is bound, and where to send to it."""
    link = Link(f"udpout:127.0.0.1:{vehicle.getsockname()[1]}")
    link.poll(0.0)
    link.heartbeat()  # a UDP client's port is chosen at its first send
    address = link.local_address
    assert address is not None
    return link, ("127.0.0.1", address[1])


def _poll_until(link: Link, want: int, deadline_s: float = 10.0) -> list[Any]:
    got: list[Any] = []
    end = time.monotonic() + deadline_s
    while len(got) < want and time.monotonic() < end:
        got += link.poll(0.1)
    return got


def test_a_truncated_datagram_does_not_swallow_the_next_one() -> None:
    vehicle, junk = socket.socket(socket.AF_INET, socket.SOCK_DGRAM), socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    vehicle.bind(("127.0.0.1", 0))
    link, address = _bound_link(vehicle)
    encoder = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    good = bytes(encoder.mission_item_reached_encode(4).pack(encoder))
    try:
        for cut in (1, 3, 10, len(good) - 1):  # the magic byte only, part of the header, into the payload, no CRC
            junk.sendto(good[:cut], address)
            vehicle.sendto(good, address)
        got = _poll_until(link, 4)
    finally:
        link.close()
        vehicle.close()
        junk.close()
    assert [(m.get_type(), m.seq) for m in got] == [("MISSION_ITEM_REACHED", 4)] * 4
    assert link.bad_packets == 4


def test_junk_is_seeded_and_each_kind_is_what_it_says() -> None:
    a, b = Junk(7), Junk(7)
    assert [a.next() for _ in range(300)] == [b.next() for _ in range(300)]
    assert set(a.counts) == set(KINDS) and sum(a.counts.values()) == 300
    parsed: dict[str, Counter[tuple[str, int]]] = {}
    for kind in KINDS:
        junk = Junk(1, kinds=[kind])
        seen: Counter[tuple[str, int]] = Counter()
        for _ in range(50):
            parser = mavlink.MAVLink(None)
            parser.robust_parsing = True
            seen.update((m.get_type(), m.get_srcSystem()) for m in parser.parse_buffer(junk.next()) or []
                        if m.get_type() != "BAD_DATA" and not isinstance(m, mavlink.MAVLink_unknown))
        parsed[kind] = seen
    for kind in ("bad_crc", "truncated"):
        assert not parsed[kind], (kind, parsed[kind])  # never a valid message, from the vehicle or anyone
    foreign = {"mission_ack_error": "MISSION_ACK", "mission_request_int": "MISSION_REQUEST_INT",
               "mission_count_65535": "MISSION_COUNT", "camera_feedback_bad": "CAMERA_FEEDBACK",
               "command_user_1": "COMMAND_LONG", "command_do_set_mode": "COMMAND_LONG",
               "statustext": "STATUSTEXT", "global_position_int": "GLOBAL_POSITION_INT"}
    for kind, name in foreign.items():
        assert parsed[kind] == Counter({(name, 42): 50}), kind
    with pytest.raises(ValueError, match="kinds must be a non-empty subset"):
        Junk(0, kinds=["noise"])


def test_the_log_scan_finds_a_nan(tmp_path: Path) -> None:
    with MissionLogWriter(tmp_path, {"config": {}}, fsync=False) as log:
        log.append("leg", {"index": 1, "flown_s": 2.5})
    assert non_finite_in_log(tmp_path) == 0
    with MissionLogWriter(tmp_path, fsync=False) as log:
        log.append("leg", {"index": 2, "flown_s": float("nan")})  # written as null
    assert non_finite_in_log(tmp_path) == 1


@pytest.fixture(scope="module")
def clean(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    """The mission of :data:`SEED` without junk: what the others are compared with."""
    summary, _ = mission(tmp_path_factory.mktemp("clean"), "ardupilot", sensing="simulated", seed=SEED,
                         budget_s=BUDGET_S)
    assert summary["state"] == "done", summary
    return summary


def test_junk_at_100_per_second_costs_no_images_no_uploads_and_puts_no_nan_in_the_log(tmp_path, clean) -> None:
    junk = JunkOnLink(RATE_HZ, seed=SEED)
    summary, service = junk_mission(tmp_path, "ardupilot", junk, sensing="simulated", seed=SEED,
                                    budget_s=BUDGET_S)
    assert summary["state"] == "done", summary
    assert set(junk.counts) == set(KINDS) and sum(junk.counts.values()) >= 5 * RATE_HZ  # it ran all along
    assert service.link.bad_packets >= junk.counts["random_bytes"] // 2  # and reached the companion
    assert summary["dropped_inputs"].get("MAV_CMD_USER_1 not from a ground station", 0) > 0
    assert summary["measurements"] >= 0.9 * clean["measurements"], (summary, clean)
    assert summary["upload_failures"] == 0
    assert non_finite_in_log(service.log_dir) == 0
    assert not records(service, "handover_request")
    assert not records(service, "other_autopilot")  # no HEARTBEAT in the mix: nothing else looks like a vehicle


@pytest.mark.slow  # a third mission; CI runs it in its own step
def test_a_second_vehicle_heartbeating_from_the_start_changes_nothing_for_vehicle_1(tmp_path, clean) -> None:
    # System 42's HEARTBEAT at 1 Hz of simulated time (10 Hz wall), and its telemetry, from the first pass on.
    junk = JunkOnLink(20.0, seed=SEED, heartbeat_hz=10.0,
                      kinds=["global_position_int", "statustext", "mission_request_int"])
    summary, service = junk_mission(tmp_path, "ardupilot", junk, sensing="simulated", seed=SEED,
                                    budget_s=BUDGET_S, overrides={"link": {"vehicle_system_id": 1}})
    assert summary["state"] == "done", summary
    assert junk.counts["heartbeat"] >= 20
    assert summary["measurements"] >= 0.9 * clean["measurements"], (summary, clean)
    assert summary["upload_failures"] == 0
    assert [r["system_id"] for r in records(service, "vehicle")] == [1]
    assert [(r["system_id"], r["vehicle_system_id"]) for r in records(service, "other_autopilot")] == [(42, 1)]
    tlog = mavutil.mavlink_connection(str(service.log_dir / "traffic.tlog"))
    targets: Counter[int] = Counter()
    while (m := tlog.recv_match(type=["MISSION_COUNT", "MISSION_ITEM_INT", "COMMAND_LONG"])) is not None:
        if m.get_srcComponent() == 191:
            targets[m.target_system] += 1
    assert set(targets) == {1}, targets  # nothing the companion sent went to system 42
