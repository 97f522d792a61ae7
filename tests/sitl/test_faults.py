"""Every fault switch has a visible effect on a real link (DESIGN §8; the companion's reliability tests use them).

Windows are measured on the vehicle's clock (its ``time_boot_ms``, or :attr:`Sitl.time_s`) and waited for as
conditions with generous wall deadlines, so a busy machine (a lagging simulation, a late read) slows a test down
but does not fail it.
"""

from __future__ import annotations

import math
import time
from collections import Counter

import pytest

from sitl import FaultConfig
from tests.sitl.client import M, survey

GPI = M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT


def _positions(client, duration_s: float) -> list:  # type: ignore[no-untyped-def]
    return [m for m in client.collect(duration_s) if m.get_type() == "GLOBAL_POSITION_INT"]


def _positions_until(client, boot_ms: float, deadline_s: float = 30.0) -> list:  # type: ignore[no-untyped-def]
    """Every position read until one stamped ``boot_ms`` or later arrives (that one included)."""
    got = []
    end = time.monotonic() + deadline_s
    while time.monotonic() < end:
        m = client.wait("GLOBAL_POSITION_INT", end - time.monotonic())
        if m is None:
            break
        got.append(m)
        if m.time_boot_ms >= boot_ms:
            return got
    raise AssertionError(f"no position stamped {boot_ms:.0f} ms within {deadline_s:g} s; last {got[-1:]}")


def _run_for(sim, client, sim_s: float, deadline_s: float = 30.0) -> None:  # type: ignore[no-untyped-def]
    """Read the link until ``sim_s`` more simulated seconds have passed."""
    until = sim.time_s + sim_s
    end = time.monotonic() + deadline_s
    while sim.time_s < until:
        assert time.monotonic() < end, f"the simulation did not reach {until:.2f} s within {deadline_s:g} s"
        client.next(0.02)


def test_packet_loss_drops_the_stated_fraction(make_sitl) -> None:
    sim, client = make_sitl(speedup=10.0)
    assert client.set_interval(GPI, 20.0) == M.MAV_RESULT_ACCEPTED
    sim.faults.set_packet_loss(40.0)
    lossy_from_ms = (sim.time_s + 0.5) * 1e3  # what was sent before is on its way already
    msgs = [m for m in _positions_until(client, lossy_from_ms + 15_000) if m.time_boot_ms >= lossy_from_ms]
    expected = (msgs[-1].time_boot_ms - msgs[0].time_boot_ms) / 1000.0 * 20.0 + 1
    assert len(msgs) / expected == pytest.approx(0.6, abs=0.1)
    assert sim.faults.messages_dropped > 0


def test_latency_delays_both_directions(make_sitl) -> None:
    sim, client = make_sitl(speedup=5.0)

    def round_trip_s() -> float:
        """On the simulation's clock: a late read on a busy machine adds to it, a lagging simulation does not."""
        start = sim.time_s
        assert client.command(M.MAV_CMD_REQUEST_MESSAGE, M.MAVLINK_MSG_ID_AUTOPILOT_VERSION, timeout_s=10.0,
                              retries=1) == 0
        return sim.time_s - start

    plain = min(round_trip_s() for _ in range(3))
    sim.faults.set_latency(1.0)  # simulation seconds each way
    delayed = min(round_trip_s() for _ in range(3))
    # Never less than the two latencies (less one step each way); reads late by up to 0.1 s wall allowed.
    assert 2.0 - 0.05 <= delayed - plain <= 2.0 + 0.5, (plain, delayed)


def test_duplication_delivers_messages_twice(make_sitl) -> None:
    sim, client = make_sitl(speedup=10.0, faults=FaultConfig(duplicate_pct=100.0))
    counts: Counter[int] = Counter()
    deadline = time.monotonic() + 30.0
    while len(counts) < 6 and time.monotonic() < deadline:  # 6 simulated seconds at least
        hb = client.wait("HEARTBEAT", deadline - time.monotonic())
        if hb is not None and hb.get_srcComponent() == 1:
            counts[hb.get_seq()] += 1
    # Every heartbeat twice (a pair may be cut by either end of the window).
    inner = [n for seq, n in counts.items() if seq not in (min(counts), max(counts))]
    assert len(inner) >= 2 and inner == [2] * len(inner)
    since = len(client.log)
    client.mav.command_long_send(1, 1, M.MAV_CMD_REQUEST_MESSAGE, 0, M.MAVLINK_MSG_ID_AUTOPILOT_VERSION,
                                 0, 0, 0, 0, 0, 0)
    assert client.wait("AUTOPILOT_VERSION", 10.0) is not None
    _run_for(sim, client, 2.0)  # any ACK still to come has come
    acks = [m for m in client.log[since:] if m.get_type() == "COMMAND_ACK"]
    assert len(acks) == 4  # the command arrived twice, each ACK went out twice
    assert sim.faults.messages_duplicated >= 2 * len(counts)


def test_link_drop_silences_the_link_for_its_duration(make_sitl) -> None:
    sim, client = make_sitl(speedup=10.0)
    assert client.set_interval(GPI, 10.0) == M.MAV_RESULT_ACCEPTED
    before = _positions_until(client, 0)[-1:]
    dropped_at_ms = sim.time_s * 1e3
    sim.faults.drop_link(4.0)
    msgs = before + _positions_until(client, dropped_at_ms + 6000)
    gaps_ms = [b.time_boot_ms - a.time_boot_ms for a, b in zip(msgs, msgs[1:], strict=False)]
    assert max(gaps_ms) == pytest.approx(4000, abs=150)
    assert sorted(gaps_ms)[len(gaps_ms) // 2] == pytest.approx(100, abs=5)


@pytest.mark.parametrize(("flavour", "pilot_mode"), [("ardupilot", 5), ("px4", 3 << 16)])
def test_pilot_mode_change_stops_the_mission(make_sitl, flavour: str, pilot_mode: int) -> None:
    sim, client = make_sitl(flavour=flavour, speedup=20.0)
    items = survey(flavour, sim.config.home, [(40.0, 0.0, 8.0)])
    assert client.upload(items) == M.MAV_MISSION_ACCEPTED
    assert client.arm() == 0 and client.start_mission(flavour) == 0
    wp = 2 if flavour == "ardupilot" else 1
    assert client.wait("MISSION_CURRENT", 10.0, lambda m: m.seq == wp) is not None
    deadline = time.monotonic() + 30.0
    while sim.true_position_m()[0] < 2.0:  # on its way, far from the waypoint 40 m east
        assert time.monotonic() < deadline
        client.next(0.01)
    sim.faults.pilot_mode_change()
    assert client.wait("HEARTBEAT", 10.0, lambda m: m.custom_mode == pilot_mode) is not None
    _run_for(sim, client, 4.0)  # stopped
    here = sim.true_position_m()
    _run_for(sim, client, 10.0)
    assert sim.true_position_m() == pytest.approx(here, abs=1e-9)  # holding, not flying on
    assert 2.0 < here[0] < 39.0 and wp not in sim.reached


def test_scheduled_mode_change_from_config(make_sitl) -> None:
    sim, client = make_sitl(flavour="px4", speedup=20.0, faults=FaultConfig.parse(["mode-change=3"]))
    client.set_mode("px4", "AUTO_LOITER")
    hb = client.wait("HEARTBEAT", 30.0, lambda m: m.custom_mode == 3 << 16)
    assert hb is not None and sim.time_s >= 3.0


def test_rejected_upload_then_accepted(make_sitl) -> None:
    sim, client = make_sitl(faults=FaultConfig(reject_uploads=1))
    items = survey("ardupilot", sim.config.home, [(5.0, 5.0, 8.0)])
    assert client.upload(items) == M.MAV_MISSION_ERROR
    assert not sim.autopilot.store.has_mission
    assert client.upload(items) == M.MAV_MISSION_ACCEPTED
    assert len(sim.autopilot.store) == len(items)


@pytest.mark.parametrize("flavour", ["ardupilot", "px4"])
def test_lost_final_ack_but_mission_stored(make_sitl, flavour: str) -> None:
    sim, client = make_sitl(flavour=flavour)
    sim.faults.lose_final_ack()
    items = survey(flavour, sim.config.home, [(5.0, 5.0, 8.0), (9.0, 1.0, 14.0)])
    stored = sim.autopilot.server.uploads_completed + 1
    # No ACK comes: the upload is over once the vehicle has stored it (a generous deadline, not a fixed wait).
    assert client.upload(items, timeout_s=30.0, stop=lambda: sim.autopilot.server.uploads_completed >= stored) is None
    down = client.download(timeout_s=30.0)
    assert down is not None and [d.x for d in down[1:]] == [it.x for it in items[1:]]
    assert client.upload(items, timeout_s=30.0) == M.MAV_MISSION_ACCEPTED  # only one ACK was swallowed


def test_gps_glitch_moves_the_reported_position_only(make_sitl) -> None:
    sim, client = make_sitl(speedup=10.0)
    assert client.set_interval(GPI, 10.0) == M.MAV_RESULT_ACCEPTED
    before = _positions_until(client, (max(sim.time_s, sim.config.gps_fix_delay_s) + 0.5) * 1e3)[-1]
    assert before.lat != 0  # a position fix
    glitch_ms = sim.time_s * 1e3
    sim.faults.gps_glitch(north_m=30.0, east_m=-10.0, duration_s=30.0)  # 3 s wall: time for the photo
    glitched = _positions_until(client, glitch_ms + 500)[-1]
    assert client.command(M.MAV_CMD_DO_DIGICAM_CONTROL, 0, 0, 0, 0, 1, timeout_s=10.0) == 0
    north_m = (glitched.lat - before.lat) * 1e-7 * math.pi / 180 * 6_367_000
    east_m = (glitched.lon - before.lon) * 1e-7 * math.pi / 180 * 6_389_000 * math.cos(math.radians(47.4))
    assert (north_m, east_m) == (pytest.approx(30.0, abs=0.3), pytest.approx(-10.0, abs=0.3))
    assert sim.true_position_m() == (0.0, 0.0, 0.0)
    assert round(sim.captures[0].lat_deg * 1e7) == pytest.approx(glitched.lat, abs=2)
    assert sim.time_s * 1e3 < glitch_ms + 30_000, "the photo came after the glitch; the test proves nothing"
    after = _positions_until(client, glitch_ms + 31_000, deadline_s=60.0)[-1]
    assert (after.lat, after.lon) == (before.lat, before.lon)


def test_fault_specs_parse_and_reject_nonsense() -> None:
    config = FaultConfig.parse(["loss=20", "latency=0.3", "duplicate=5", "drop=30:5", "mode-change=40",
                                "reject-upload", "lose-final-ack=2", "gps-glitch=50:10:20:-5", "unknown-param=WP_JERK"])
    assert (config.packet_loss_pct, config.latency_s, config.duplicate_pct) == (20.0, 0.3, 5.0)
    assert config.link_drops == ((30.0, 5.0),) and config.mode_changes_s == (40.0,)
    assert (config.reject_uploads, config.lose_final_acks) == (1, 2)
    assert config.gps_glitches[0].north_m == 20.0 and config.gps_glitches[0].east_m == -5.0
    assert config.unknown_params == ("WP_JERK",)
    for bad in ("loss=150", "drop=5", "warp=9", "latency=-1", "unknown-param="):
        with pytest.raises(ValueError, match="fault"):
            FaultConfig.parse([bad])
