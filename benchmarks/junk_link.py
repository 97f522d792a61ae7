"""Whole dry-run missions with junk and a second vehicle on the link (issue 12), paired with the same seed clean.

For every seed three missions fly (``companion --sitl`` in-process: greedy planner, simulated sensing, speed-up
10, ArduPilot flavour unless told): ``clean``; ``junk``, with :mod:`sitl.junk` sending its whole mix (random
bytes, bad-CRC and truncated frames, and from system 42 MISSION_ACK errors, MISSION_REQUEST_INT, MISSION_COUNT
65535, CAMERA_FEEDBACK with NaN / 1e30, COMMAND_LONG USER_1 and DO_SET_MODE, STATUSTEXT junk, random
GLOBAL_POSITION_INT) at ``--rate`` datagrams per wall second to the companion's socket; and ``vehicle42``, the
same junk plus system 42's HEARTBEAT (quadrotor, ArduPilot) at 1 Hz of simulated time from the start, with
``link.vehicle_system_id: 1``. It prints one JSON line per mission (images, images / clean, NaN in the mission
log, failed uploads, upload retries, ``waypoint_missed`` events, ``dropped_inputs`` per reason, datagrams sent)
and then the medians and extremes per variant.

Run: ``.venv/bin/python benchmarks/junk_link.py [--missions 5] [--first-seed 300] [--budget 80] [--rate 100]
[--process] [--flavour ardupilot] [--json OUT]``.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import tempfile
import time
from collections import Counter
from pathlib import Path
from typing import Any

# As benchmarks/lossy_link.py: threads pinned, this directory off sys.path, the repository on it (the planner's
# worker process re-runs this file on start-up, so the heavy imports wait inside the functions).
for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ[_var] = "1"
_here = Path(__file__).resolve().parent
sys.path[:] = [p for p in sys.path if Path(p or ".").resolve() != _here]
sys.path.insert(0, str(_here.parent))

SPEEDUP = 10.0
VARIANTS = ("clean", "junk", "vehicle42")


def one(variant: str, flavour: str, budget_s: float, seed: int, rate_hz: float, process: bool) -> dict[str, Any]:
    from companion.missionlog import read_log
    from tests.companion.sitl_helpers import JunkOnLink, junk_mission, mission, non_finite_in_log

    with tempfile.TemporaryDirectory() as tmp:
        kwargs: dict[str, Any] = {"sensing": "simulated", "seed": seed, "budget_s": budget_s, "speedup": SPEEDUP,
                                  "timeout_s": 3 * budget_s / SPEEDUP + 90.0}
        t0 = time.monotonic()
        junk = None
        if variant == "clean":
            summary, service = mission(Path(tmp), flavour, **kwargs)
        else:
            heartbeat_hz = SPEEDUP if variant == "vehicle42" else 0.0  # 1 Hz of simulated time
            junk = JunkOnLink(rate_hz, seed, heartbeat_hz=heartbeat_hz, process=process)
            overrides = {"link": {"vehicle_system_id": 1}} if variant == "vehicle42" else None
            summary, service = junk_mission(Path(tmp), flavour, junk, overrides=overrides, **kwargs)
        log = read_log(service.log_dir)
        events = Counter(r["kind"] for r in log.records)
        return {"seed": seed, "variant": variant, "state": summary["state"], "images": summary["measurements"],
                "nan_in_log": non_finite_in_log(service.log_dir), "upload_failures": summary["upload_failures"],
                "upload_retries": summary["upload_retries"], "waypoint_missed": events["waypoint_missed"],
                "handover_requests": events["handover_request"], "hover_wait_s": round(summary["hover_wait_s"], 1),
                "dropped_inputs": summary["dropped_inputs"], "bad_packets": service.link.bad_packets,
                "sent": sum(junk.counts.values()) if junk is not None else 0,
                "wall_s": round(time.monotonic() - t0, 1)}


def _spread(values: list[float]) -> str:
    return f"median {statistics.median(values):6.2f}   min {min(values):6.2f}   max {max(values):6.2f}"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--missions", type=int, default=5, help="seeds, each flown in every variant (default 5)")
    ap.add_argument("--first-seed", type=int, default=300)
    ap.add_argument("--budget", type=float, default=80.0, help="mission budget, seconds (default 80)")
    ap.add_argument("--rate", type=float, default=100.0, help="junk datagrams per wall second (default 100)")
    ap.add_argument("--process", action="store_true",
                    help="the junk comes from its own process (default: a thread of this one)")
    ap.add_argument("--flavour", choices=("ardupilot", "px4"), default="ardupilot")
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args()
    if args.missions < 1:
        ap.error(f"--missions must be ≥ 1, got {args.missions}")
    runs: list[dict[str, Any]] = []
    for seed in range(args.first_seed, args.first_seed + args.missions):
        clean_images = None
        for variant in VARIANTS:
            run = one(variant, args.flavour, args.budget, seed, args.rate, args.process)
            if variant == "clean":
                clean_images = run["images"]
            run["ratio"] = round(run["images"] / clean_images, 3) if clean_images else None
            runs.append(run)
            print(json.dumps(run), flush=True)
    print(f"{args.flavour}, budget {args.budget:g} s, speed-up {SPEEDUP:g}, junk {args.rate:g} datagrams/s "
          f"({'own process' if args.process else 'thread'}), seeds {args.first_seed}..."
          f"{args.first_seed + args.missions - 1}")
    figures: dict[str, Any] = {}
    for variant in VARIANTS:
        mine = [r for r in runs if r["variant"] == variant]
        dropped: Counter[str] = Counter()
        for r in mine:
            dropped.update(r["dropped_inputs"])
        f = {"done": sum(r["state"] == "done" for r in mine), "missions": len(mine),
             "nan_in_log": sum(r["nan_in_log"] for r in mine),
             "upload_failures": sum(r["upload_failures"] for r in mine),
             "dropped_inputs": dict(dropped)}
        print(f"  {variant}: {f['done']}/{f['missions']} done, NaN in the logs {f['nan_in_log']}, "
              f"failed uploads {f['upload_failures']}")
        for key in ("images", "ratio", "upload_retries", "waypoint_missed", "hover_wait_s"):
            values = [float(r[key]) for r in mine if r[key] is not None]
            if values:
                f[key] = {"median": statistics.median(values), "min": min(values), "max": max(values)}
                print(f"    {key:16s} {_spread(values)}")
        for reason, n in sorted(dropped.items()):
            print(f"    dropped: {reason}: {n}")
        figures[variant] = f
    if args.json is not None:
        args.json.write_text(json.dumps({"figures": figures, "runs": runs}, indent=1) + "\n")


if __name__ == "__main__":
    main()
