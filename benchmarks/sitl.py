"""SITL stand-in: real-time factor and CPU use, with all telemetry streaming and a survey mission in flight.

For each speed-up, a fresh ``companion sitl`` process (the stand-in as users run it) is started on a free
loopback port. A pymavlink client asks for every streamable message at typical rates, uploads a long
lawnmower survey with a camera trigger at each waypoint (frames written to a temporary directory), arms and
switches to AUTO, then measures over a window of wall time:

- real-time factor = simulation time elapsed (TIMESYNC ``tc1`` at both ends of the window) / wall time;
- CPU = the process's user + system CPU time over the window (``/proc/<pid>/stat``) / wall time, in % of
  one core;
- telemetry messages received per wall second.

Run: ``.venv/bin/python benchmarks/sitl.py [--speedups 1,20,100] [--repeats 3] [--window 10] [--json OUT]``.
Medians over the repeats are printed as a table and as JSON (Linux only: it reads ``/proc``).
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

os.environ["MAVLINK20"] = "1"
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from pymavlink import mavutil  # noqa: E402
from pymavlink.dialects.v20 import ardupilotmega as mavlink  # noqa: E402

from mapping import GeoFrame  # noqa: E402

M = mavlink
HOME = (47.397742, 8.545594, 488.0)
RATES_HZ = {
    M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: 10, M.MAVLINK_MSG_ID_LOCAL_POSITION_NED: 10, M.MAVLINK_MSG_ID_ATTITUDE: 20,
    M.MAVLINK_MSG_ID_SYS_STATUS: 2, M.MAVLINK_MSG_ID_GPS_RAW_INT: 5, M.MAVLINK_MSG_ID_VFR_HUD: 5,
    M.MAVLINK_MSG_ID_BATTERY_STATUS: 1, M.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: 1, M.MAVLINK_MSG_ID_HOME_POSITION: 1,
    M.MAVLINK_MSG_ID_MISSION_CURRENT: 1, M.MAVLINK_MSG_ID_SYSTEM_TIME: 1,
}


def _cpu_s(pid: int) -> float:
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


class _Client:
    def __init__(self, endpoint: str) -> None:
        self.conn = mavutil.mavlink_connection(endpoint, source_system=255, source_component=190,
                                               dialect="ardupilotmega")
        self.received = 0
        self.conn.mav.heartbeat_send(M.MAV_TYPE_GCS, M.MAV_AUTOPILOT_INVALID, 0, 0, 0)

    def wait(self, kind: str, timeout_s: float, cond=None):  # type: ignore[no-untyped-def]
        deadline = time.monotonic() + timeout_s
        while (left := deadline - time.monotonic()) > 0:
            msg = self.conn.recv_match(blocking=True, timeout=min(left, 0.2))
            if msg is None:
                continue
            self.received += 1
            if msg.get_type() == kind and (cond is None or cond(msg)):
                return msg
        raise TimeoutError(f"no {kind} within {timeout_s} s")

    def command(self, command: int, *params: float) -> int:
        p = [*params, *[0.0] * (7 - len(params))]
        self.conn.mav.command_long_send(1, 1, command, 0, *p)
        return int(self.wait("COMMAND_ACK", 3.0, lambda m: m.command == command).result)

    def sim_time_s(self) -> tuple[float, float]:
        """(wall time, simulation time) from one TIMESYNC exchange (midpoint of the round trip)."""
        stamp = time.monotonic_ns()
        sent = time.monotonic()
        self.conn.mav.timesync_send(0, stamp)
        reply = self.wait("TIMESYNC", 3.0, lambda m: m.ts1 == stamp and m.tc1 != 0)
        return (sent + time.monotonic()) / 2.0, reply.tc1 * 1e-9

    def drain(self, duration_s: float) -> None:
        deadline = time.monotonic() + duration_s
        while (left := deadline - time.monotonic()) > 0:
            if self.conn.recv_match(blocking=True, timeout=min(left, 0.2)) is not None:
                self.received += 1


def _survey_items() -> list[tuple[int, int, int, int, int, float]]:
    """(seq-independent) items: home placeholder, takeoff, 300 lawnmower waypoints each with a trigger."""
    frame = GeoFrame(HOME[0], HOME[1])
    items = [(M.MAV_FRAME_GLOBAL, M.MAV_CMD_NAV_WAYPOINT, 0, 0, 0, 0.0),
             (M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, M.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 8.0)]
    columns = [1.25 + 2.5 * i for i in range(15)]
    while len(items) < 600:
        for k, x in enumerate(columns):
            for y in ((1.25, 36.25) if k % 2 == 0 else (36.25, 1.25)):
                lat, lon = frame.to_geodetic(x, y)
                items.append((M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, M.MAV_CMD_NAV_WAYPOINT, 0, round(lat * 1e7),
                              round(lon * 1e7), 8.0))
                items.append((M.MAV_FRAME_MISSION, M.MAV_CMD_DO_DIGICAM_CONTROL, 0, 1, 0, 0.0))
    return items[:600]


def run_once(speedup: float, window_s: float) -> dict[str, float]:
    with tempfile.TemporaryDirectory() as frames:
        proc = subprocess.Popen(
            [sys.executable, "-m", "companion.cli", "sitl", "--endpoint", "udpin:127.0.0.1:0", "--speedup",
             str(speedup), "--gps-delay", "0.5", "--frames-dir", frames, "--quiet"],
            stdout=subprocess.PIPE, text=True, env={**os.environ, "OPENBLAS_NUM_THREADS": "1"})
        try:
            assert proc.stdout is not None
            ready = proc.stdout.readline().split()
            client = _Client(ready[2])
            client.wait("HEARTBEAT", 5.0)
            # Upload first: at 100× the vehicle's 8 s (simulated) upload timeout is 80 ms of wall time, too
            # short for a Python client that also parses thousands of telemetry messages a second.
            items = _survey_items()
            client.conn.mav.mission_count_send(1, 1, len(items), 0)
            while True:
                req = client.wait("MISSION_REQUEST", 5.0)
                frame, command, _, x, y, z = items[req.seq]
                client.conn.mav.mission_item_int_send(1, 1, req.seq, frame, command, 0, 1, 0, 0, 0, 0, x, y, z, 0)
                if req.seq == len(items) - 1:
                    break
            client.wait("MISSION_ACK", 5.0)
            for msg_id, hz in RATES_HZ.items():
                client.command(M.MAV_CMD_SET_MESSAGE_INTERVAL, msg_id, 1e6 / hz)
            while client.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1) != 0:
                time.sleep(0.05)
            assert client.command(M.MAV_CMD_DO_SET_MODE, 1, 3) == 0
            client.drain(1.0)
            wall0, sim0 = client.sim_time_s()
            cpu0, received0 = _cpu_s(proc.pid), client.received
            client.drain(window_s)
            cpu1, received1 = _cpu_s(proc.pid), client.received
            wall1, sim1 = client.sim_time_s()
            images = len(list(Path(frames).glob("IMG_*.json")))
        finally:
            proc.terminate()
            proc.wait(timeout=10)
    wall = wall1 - wall0
    return {"speedup": speedup, "rtf": (sim1 - sim0) / wall, "cpu_pct": 100.0 * (cpu1 - cpu0) / wall,
            "msgs_per_s": (received1 - received0) / wall, "frames": images}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--speedups", default="1,20,100")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--window", type=float, default=10.0, help="wall seconds measured per run")
    parser.add_argument("--json", default=None, help="also write the results here")
    args = parser.parse_args()
    results = []
    for speedup in (float(s) for s in args.speedups.split(",")):
        runs = [run_once(speedup, args.window) for _ in range(args.repeats)]
        results.append({key: statistics.median(r[key] for r in runs) for key in runs[0]}
                       | {"rtf_runs": [round(r["rtf"], 2) for r in runs],
                          "cpu_pct_runs": [round(r["cpu_pct"], 1) for r in runs]})
    print(f"{'speed-up':>8} | {'real-time factor':>16} | {'CPU % of a core':>15} | {'msgs/s':>7} | runs (rtf; cpu %)")
    print("-" * 90)
    for r in results:
        print(f"{r['speedup']:>8g} | {r['rtf']:>16.2f} | {r['cpu_pct']:>15.1f} | {r['msgs_per_s']:>7.0f} | "
              f"{r['rtf_runs']}; {r['cpu_pct_runs']}")
    print(json.dumps({"window_s": args.window, "repeats": args.repeats, "results": results}))
    if args.json:
        Path(args.json).write_text(json.dumps(results, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
