"""``companion sitl`` in a subprocess, and same-seed determinism of a scripted run."""

from __future__ import annotations

import json
import socket
import subprocess
import sys

import numpy as np
import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from sitl import FaultConfig, Sitl, SitlConfig
from tests.sitl.client import Client, M, survey


def test_cli_serves_a_vehicle_and_exits_after_its_duration(tmp_path) -> None:
    field = tmp_path / "field.npy"
    np.save(field, np.linspace(0.0, 1.0, 100).reshape(10, 10))
    proc = subprocess.Popen(
        [sys.executable, "-m", "companion.cli", "sitl", "--flavour", "px4", "--endpoint", "udpin:127.0.0.1:0",
         "--speedup", "20", "--duration", "40", "--seed", "4", "--field", str(field), "--grid", "10x10",
         "--resolution", "4", "--fault", "loss=1"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        assert proc.stdout is not None
        ready = proc.stdout.readline().split()
        assert ready[:2] == ["SITL", "READY"] and ready[2].startswith("udpout:127.0.0.1:")
        client = Client(ready[2])
        assert client.heartbeat.autopilot == M.MAV_AUTOPILOT_PX4
        assert client.command(M.MAV_CMD_NAV_TAKEOFF, timeout_s=3.0) in (M.MAV_RESULT_DENIED, M.MAV_RESULT_FAILED)
        client.close()
        _, err = proc.communicate(timeout=20)
    finally:
        proc.kill()
    assert proc.returncode == 0
    assert "received COMMAND_LONG" in err and "command : 22" in err  # every command logged at info


@pytest.mark.parametrize(("args", "message"), [
    (["--grid", "3y3"], "--grid must look like ROWSxCOLS"),
    (["--home", "47,8"], "--home must be 3 comma-separated numbers"),
    (["--fault", "warp=9"], "unknown fault 'warp'"),
    (["--endpoint", "serial:/dev/x"], "is not one of udpin"),
])
def test_cli_rejects_bad_arguments_in_one_line(args: list[str], message: str) -> None:
    result = subprocess.run([sys.executable, "-m", "companion.cli", "sitl", *args], capture_output=True, text=True,
                            timeout=30)
    assert result.returncode == 2
    assert message in result.stderr and len(result.stderr.strip().splitlines()) == 1


def _scripted_run(seed: int, tmp_path) -> tuple[list[bytes], list[dict], np.ndarray]:  # type: ignore[type-arg]
    """Drive a SITL step by step with a fixed message sequence; return what it sent and wrote."""
    listener = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    listener.bind(("127.0.0.1", 0))
    listener.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
    sim = Sitl(SitlConfig(flavour="ardupilot", endpoint=f"udpout:127.0.0.1:{listener.getsockname()[1]}",
                          seed=seed, frames_dir=str(tmp_path), epoch_unix_s=1.7e9, gps_fix_delay_s=0.5,
                          faults=FaultConfig(packet_loss_pct=10.0)))
    gcs = mavlink.MAVLink(None, srcSystem=255, srcComponent=190)
    items = survey("ardupilot", sim.config.home, [(5.0, 5.0, 8.0), (12.0, 9.0, 14.0)])
    sim.advance(1.0)
    for _ in range(3):
        sim.receive(gcs.set_mode_encode(1, M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 4))
        sim.receive(gcs.command_long_encode(1, 1, M.MAV_CMD_SET_MESSAGE_INTERVAL, 0, 33, 2e5, 0, 0, 0, 0, 0))
        sim.receive(gcs.command_long_encode(1, 1, M.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0))
        sim.receive(gcs.command_long_encode(1, 1, M.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 0, 8))
    sim.advance(5.0)
    sim.receive(gcs.mission_count_encode(1, 1, len(items), 0))
    for seq, it in enumerate(items):
        sim.advance(0.1)
        sim.receive(gcs.mission_item_int_encode(1, 1, seq, it.frame, it.command, 0, 1, *it.params, it.x, it.y, it.z,
                                                0))
    sim.receive(gcs.set_mode_encode(1, M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 3))
    sim.advance(40.0)
    sim.stop()
    listener.setblocking(False)
    sent: list[bytes] = []
    while True:
        try:
            sent.append(listener.recv(65535))
        except BlockingIOError:
            break
    listener.close()
    metas = [json.loads(p.read_text()) for p in sorted(tmp_path.glob("IMG_*.json"))]
    frames = np.stack([np.load(tmp_path / m["image"]) for m in metas]) if metas else np.zeros(0)
    return sent, metas, frames


def test_same_seed_same_run(tmp_path) -> None:
    a = _scripted_run(7, tmp_path / "a")
    b = _scripted_run(7, tmp_path / "b")
    c = _scripted_run(8, tmp_path / "c")
    assert len(a[1]) >= 2 and len(a[0]) > 200
    assert a[0] == b[0]  # every byte sent, in order
    assert a[1] == b[1] and np.array_equal(a[2], b[2], equal_nan=True)
    assert a[0] != c[0] and not np.array_equal(a[2], c[2], equal_nan=True)


def _boot_s(client: Client, settle_s: float) -> float:
    """The vehicle's boot clock from the newest time-stamped message heard within ``settle_s``."""
    stamped = [m for m in client.collect(settle_s) if hasattr(m, "time_boot_ms")]
    assert stamped, "no time-stamped telemetry"
    return stamped[-1].time_boot_ms / 1e3


def test_a_stalled_stand_in_pauses_its_world_instead_of_flying_the_missed_time() -> None:
    """A ``companion sitl`` process that the machine does not run for 1.5 s (SIGSTOP, as a starved CI machine
    does) resumes where it stopped, as the real SITLs' lock-stepped physics do. Caught up in one burst, the vehicle
    at 10x would fly 15 s in an instant while no client could steer it (a dry run lost half its images so)."""
    import os
    import signal
    import time

    speedup, stall_s = 10.0, 1.5
    proc = subprocess.Popen([sys.executable, "-m", "companion.cli", "sitl", "--flavour", "px4", "--endpoint",
                             "udpin:127.0.0.1:0", "--speedup", f"{speedup:g}", "--quiet"],
                            stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
    try:
        assert proc.stdout is not None
        client = Client(proc.stdout.readline().split()[2])
        before_s = _boot_s(client, 0.3)
        wall0 = time.monotonic()
        os.kill(proc.pid, signal.SIGSTOP)
        time.sleep(stall_s)
        os.kill(proc.pid, signal.SIGCONT)
        after_s = _boot_s(client, 0.5)
        wall_s = time.monotonic() - wall0
        client.close()
    finally:
        proc.kill()
        proc.wait(5)
    flown_s = after_s - before_s
    # Paused: the wall time less the stall, at the speed-up, plus at most the 0.25 s the pacing still catches up
    # (2.5 s) and the reads' own spread. Caught up, it would be the whole wall time at the speed-up (≥ 20 s).
    assert flown_s <= (wall_s - stall_s) * speedup + 4.0, (flown_s, wall_s)
    assert flown_s >= 1.0, (flown_s, wall_s)  # and it did go on
