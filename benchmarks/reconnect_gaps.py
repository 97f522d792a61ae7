"""How long a companion stays passive after a reconnect, on a lossy link (stand-in ArduPilot, 10×).

Each mission: 20 % loss each way, a 120 s budget and a 60 s hold (as the test
``test_packet_loss_20_percent_mission_still_flown``), and one link drop at a random point: after 1–6 images,
for 3, 6, 12 or 25 s of the vehicle's time, in half the missions only while an upload is in flight (drawn from
``--tag``). Prints each mission's end, then the seconds (vehicle time) from "passive: vehicle state learnt"
after each resync to the next state, and the missions that ran past their budget.

Run: ``OPENBLAS_NUM_THREADS=1 .venv/bin/python benchmarks/reconnect_gaps.py --missions 15 --tag f`` (two tags at
once, f and g, gave the figures in docs/companion.md, "Reconnects on a lossy link (session 26)").
"""

from __future__ import annotations

import argparse
import random
import statistics
import sys
import tempfile
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def _drop_once(images: int, drop_s: float, in_upload: bool) -> Any:
    """A mission's ``during``: the link dropped once, after ``images`` images (while an upload is in flight)."""
    done = {"dropped": False}

    def during(service: Any, sim: Any, operator: Any) -> None:
        busy = service.protocol.transfer is not None
        if not done["dropped"] and service.state == "active" and service.record.measurements >= images \
                and (busy or not in_upload):
            sim.faults.drop_link(drop_s)
            done["dropped"] = True

    return during


def main() -> None:
    from companion.commands.dryrun import build, fly
    from companion.missionlog import read_log

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--missions", type=int, default=15)
    ap.add_argument("--tag", default="f", help="seeds the drop points (missions use seeds 1..N)")
    args = ap.parse_args()
    rng = random.Random(args.tag)
    gaps: list[float] = []
    over: list[float] = []
    ends: dict[str, int] = {}
    for i in range(args.missions):
        tmp = Path(tempfile.mkdtemp(prefix=f"reconnect-{args.tag}-"))
        images, drop_s, in_upload = rng.randint(1, 6), rng.choice([3.0, 6.0, 12.0, 25.0]), rng.random() < 0.5
        during = _drop_once(images, drop_s, in_upload)

        sitl_config, config = build("ardupilot", "benchmark", "greedy", 10.0, 1 + i, None, "simulated", tmp,
                                    ["loss=20"], {"problem": {"budget_s": 120.0}, "mission": {"hold_s": 60.0}})
        summary, service = fly(sitl_config, config, timeout_s=150.0, during=during)
        log = read_log(service.log_dir)
        states = log.of_kind("state")
        for k, (a, b) in enumerate(zip(states, states[1:], strict=False)):
            if k > 1 and a["state"] == "passive" and a["previous"] == "syncing":
                gaps.append(round(b["autopilot_time_s"] - a["autopilot_time_s"], 1))
        if summary["mission_time_s"] > summary["budget_s"] + 1.0:
            over.append(summary["mission_time_s"])
        ends[summary["state"]] = ends.get(summary["state"], 0) + 1
        print(f"mission {i} (seed {1 + i}; drop {drop_s:g} s after image {images}"
              f"{', in an upload' if in_upload else ''}): {summary['state']}, {summary['measurements']} images, "
              f"{summary['mission_time_s']:.1f} of {summary['budget_s']:g} s; states "
              f"{[s['state'] for s in states]}", flush=True)
    print(f"\n{args.missions} missions: {ends}; passive after a resync ({len(gaps)} reconnects), seconds of the "
          f"vehicle's time: {sorted(gaps)}; median {statistics.median(gaps) if gaps else float('nan'):.1f}; "
          f"missions past their budget: {over}")


if __name__ == "__main__":
    main()
