"""The service as a process: start-up to its first HEARTBEAT, and resident memory over a whole mission.

- **start-up**: ``companion run --config`` is started with its link pointed at a UDP socket of this script
  (``udpout:``); the time from ``Popen`` to the first HEARTBEAT of type 18 (onboard controller) from component
  191 arriving there. Median and max over ``--repeats`` starts (cold interpreter each time, warm disk cache).
- **memory**: the same service flies a whole mission against the SITL stand-in (run in this script, speed-up
  ``--speedup``), handed over by the scripted operator; the resident set size (``VmRSS``) of the service process
  and of its planner worker is sampled every 50 ms. Peak of each and peak of their sum.

Run: ``python benchmarks/companion.py [--planner auto] [--repeats 5] [--speedup 10] [--json FILE]``.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import socket
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import _common  # noqa: F401, I001  (first: pins BLAS threads, un-shadows the packages)
import yaml
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from companion.commands.dryrun import build
from companion.missionlog import read_log
from companion.operator import Operator
from sitl import Sitl

COMMAND = [sys.executable, "-m", "companion.cli", "run"]


def _rss_mb(pid: int) -> float:
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
    except OSError:
        pass
    return 0.0


def _children(pid: int) -> list[int]:
    try:
        return [int(p) for p in Path(f"/proc/{pid}/task/{pid}/children").read_text().split()]
    except OSError:
        return []


def _config(tmp: Path, connection: str, planner: str, speedup: float) -> Path:
    _, config = build("ardupilot", "benchmark", planner, speedup, 0, None, "simulated", tmp, [], {})
    config["link"]["connection"] = connection
    config["log"]["state_dir"] = str(tmp / "state")
    path = tmp / "companion.yaml"
    path.write_text(yaml.safe_dump(config))
    return path


def startup_s(planner: str, repeats: int) -> list[float]:
    times = []
    for _ in range(repeats):
        with tempfile.TemporaryDirectory() as d:
            sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            sock.bind(("127.0.0.1", 0))
            sock.settimeout(0.05)
            path = _config(Path(d), f"udpout:127.0.0.1:{sock.getsockname()[1]}", planner, 1.0)
            parser = mavlink.MAVLink(None)
            t0 = time.perf_counter()
            proc = subprocess.Popen([*COMMAND, "--config", str(path)], stdout=subprocess.DEVNULL,
                                    stderr=subprocess.DEVNULL)
            elapsed = None
            while elapsed is None and time.perf_counter() - t0 < 30:
                try:
                    data = sock.recv(4096)
                except TimeoutError:
                    continue
                for m in parser.parse_buffer(data) or []:
                    if m.get_type() == "HEARTBEAT" and m.type == 18 and m.get_srcComponent() == 191:
                        elapsed = time.perf_counter() - t0
            proc.terminate()
            proc.wait(timeout=10)
            sock.close()
            times.append(elapsed if elapsed is not None else float("inf"))
    return times


def mission_memory(planner: str, speedup: float) -> dict[str, float]:
    with tempfile.TemporaryDirectory() as d:
        tmp = Path(d)
        sitl_config, _ = build("ardupilot", "benchmark", planner, speedup, 0, None, "simulated", tmp, [], {})
        sim = Sitl(sitl_config)
        endpoint = sim.start()
        path = _config(tmp, endpoint, planner, speedup)
        proc = subprocess.Popen([*COMMAND, "--config", str(path), "--until-done"], stdout=subprocess.DEVNULL,
                                stderr=subprocess.DEVNULL)
        operator = Operator(endpoint)
        peak = {"service_mb": 0.0, "planner_mb": 0.0, "total_mb": 0.0}
        started = False
        state = tmp / "state" / "missions"
        next_sample = 0.0
        deadline = time.monotonic() + 3 * 150 / speedup + 60
        try:
            while proc.poll() is None and time.monotonic() < deadline:
                operator.step(0.01)
                if time.monotonic() >= next_sample:
                    next_sample = time.monotonic() + 0.05
                    main = _rss_mb(proc.pid)
                    workers = sum(_rss_mb(c) for c in _children(proc.pid))
                    peak["service_mb"] = max(peak["service_mb"], main)
                    peak["planner_mb"] = max(peak["planner_mb"], workers)
                    peak["total_mb"] = max(peak["total_mb"], main + workers)
                if not started and state.is_dir():
                    logs = sorted(state.iterdir())
                    try:
                        if logs and any(u["ok"] for u in read_log(logs[-1]).of_kind("upload")):
                            operator.start_mission()
                            started = True
                    except ValueError:
                        pass
        finally:
            if proc.poll() is None:
                proc.terminate()
            proc.wait(timeout=20)
            operator.close()
            sim.stop()
        logs = sorted(state.iterdir())
        end = read_log(logs[-1]).of_kind("end")
        peak["mission_state"] = end[-1]["summary"]["state"] if end else "unfinished"  # type: ignore[assignment]
        peak["measurements"] = end[-1]["summary"]["measurements"] if end else 0
        return peak


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--planner", default="auto")
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--speedup", type=float, default=10.0)
    parser.add_argument("--json")
    args = parser.parse_args()
    starts = startup_s(args.planner, args.repeats)
    memory = mission_memory(args.planner, args.speedup)
    result = {
        "machine": f"{platform.processor() or platform.machine()}, {os.cpu_count()} CPUs, load "
                   f"{os.getloadavg()[0]:.1f}",
        "planner": args.planner,
        "startup_to_first_heartbeat_s": {"median": statistics.median(starts), "max": max(starts),
                                         "runs": starts},
        "memory": memory,
    }
    print(f"{'measure':<34}{'value':>12}   target")
    print(f"{'start-up to first HEARTBEAT (med)':<34}{result['startup_to_first_heartbeat_s']['median']:>10.2f} s"
          f"   ≤ 3 s")
    print(f"{'start-up to first HEARTBEAT (max)':<34}{max(starts):>10.2f} s")
    print(f"{'RSS service process (peak)':<34}{memory['service_mb']:>9.0f} MB")
    print(f"{'RSS planner worker (peak)':<34}{memory['planner_mb']:>9.0f} MB")
    print(f"{'RSS service + worker (peak)':<34}{memory['total_mb']:>9.0f} MB   ≤ 400 MB")
    print(f"mission: {memory['mission_state']}, {memory['measurements']} measurements; {result['machine']}")
    if args.json:
        Path(args.json).write_text(json.dumps(result, indent=2) + "\n")
    print(json.dumps(result))


if __name__ == "__main__":
    main()
