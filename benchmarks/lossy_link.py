"""Whole dry-run missions on a lossy link: how many images, how much hover, and whether every mission ends.

Each mission is ``companion --sitl`` in-process (greedy planner, simulated sensing, speed-up 10 by default) with
the SITL's ``loss=PCT`` fault (each message, either way, dropped with that probability), one SITL seed per mission. It
prints one line per mission and then the medians and extremes, so a change to the link handling is measured on
the same seeds before and after.

Run: ``.venv/bin/python benchmarks/lossy_link.py [--loss 20] [--budget 80] [--missions 30] [--first-seed 200]
[--flavour ardupilot] [--speedup 10] [--hold S] [--json OUT]``.

The companion's timeouts (``link.mission_timeout_s``, 1.5 s per unanswered request) are wall-clock seconds, so at
speed-up N each lost message costs N times as much vehicle time as in flight: at 10× one lost item is 15 s of the
mission, longer than the default 10 s hold. ``--speedup 1`` measures what a real flight on that link gets.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

# As benchmarks/_common.py does (threads pinned, this directory off sys.path), but inline: the planner's worker
# process re-runs this file on start-up with the parent's sys.path, where ``import _common`` would not resolve.
for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ[_var] = "1"
_here = Path(__file__).resolve().parent
sys.path[:] = [p for p in sys.path if Path(p or ".").resolve() != _here]
sys.path.insert(0, str(_here.parent))

from companion.commands.dryrun import build, fly  # noqa: E402
from companion.missionlog import read_log  # noqa: E402


def one(flavour: str, loss: float, budget_s: float, seed: int, speedup: float = 10.0,
        hold_s: float | None = None) -> dict[str, object]:
    with tempfile.TemporaryDirectory() as tmp:
        overrides: dict[str, object] = {"problem": {"budget_s": budget_s}}
        if hold_s is not None:
            overrides["mission"] = {"hold_s": hold_s}
        sitl_config, config = build(flavour, "benchmark", "greedy", speedup, seed, None, "simulated", Path(tmp),
                                    [f"loss={loss:g}"], overrides)
        t0 = time.monotonic()
        summary, service = fly(sitl_config, config, timeout_s=3 * budget_s / speedup + 60.0)
        log = read_log(service.log_dir)
        ends = [e for e in log.of_kind("state") if e.get("state") == "ending"]
        return {"seed": seed, "state": summary["state"], "measurements": summary["measurements"],
                "hover_wait_s": round(float(summary["hover_wait_s"]), 1),
                "mission_time_s": round(float(summary["mission_time_s"]), 1),
                "upload_failures": summary["upload_failures"], "upload_retries": summary["upload_retries"],
                "uploads": len(log.of_kind("upload")),
                "verified_by_download": sum(bool(u["verified_by_download"]) for u in log.of_kind("upload")),
                "captures_ignored": len(log.of_kind("capture_ignored")),
                "final_roi_trace": round(float(summary["final_roi_trace"]), 2),
                "end": str(ends[-1].get("reason", "")) if ends else "",
                "wall_s": round(time.monotonic() - t0, 1)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--loss", type=float, default=20.0, help="percent of messages dropped each way (default 20)")
    ap.add_argument("--budget", type=float, default=80.0, help="mission budget, seconds (default 80)")
    ap.add_argument("--missions", type=int, default=30)
    ap.add_argument("--first-seed", type=int, default=200)
    ap.add_argument("--flavour", choices=("ardupilot", "px4"), default="ardupilot")
    ap.add_argument("--speedup", type=float, default=10.0, help="simulation speed-up (default 10)")
    ap.add_argument("--hold", type=float, default=None, help="mission.hold_s (default: the config's, 10 s)")
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args()
    runs = []
    for seed in range(args.first_seed, args.first_seed + args.missions):
        runs.append(one(args.flavour, args.loss, args.budget, seed, args.speedup, args.hold))
        print(json.dumps(runs[-1]), flush=True)
    done = sum(r["state"] == "done" for r in runs)
    by_itself = sum("by itself" in str(r["end"]) for r in runs)
    figures: dict[str, object] = {"flavour": args.flavour, "loss_pct": args.loss, "budget_s": args.budget,
                                  "speedup": args.speedup, "hold_s": args.hold, "missions": len(runs), "done": done,
                                  "ended_by_the_vehicle": by_itself}
    for key in ("measurements", "hover_wait_s", "mission_time_s", "uploads", "verified_by_download",
                "captures_ignored", "upload_failures"):
        values = [float(r[key]) for r in runs]  # type: ignore[arg-type]
        figures[key] = {"median": statistics.median(values), "min": min(values), "max": max(values)}
    hold = "default" if args.hold is None else f"{args.hold:g} s"
    print(f"{args.flavour}, loss {args.loss:g} % each way, budget {args.budget:g} s, speed-up {args.speedup:g}, "
          f"hold {hold}: {done}/{len(runs)} missions done, {by_itself} ended by the vehicle's own end action (its "
          f"hold ran out)")
    for key in list(figures)[8:]:
        f = figures[key]
        assert isinstance(f, dict)
        print(f"  {key:22s} median {f['median']:7.1f}   min {f['min']:7.1f}   max {f['max']:7.1f}")
    if args.json is not None:
        args.json.write_text(json.dumps({"figures": figures, "runs": runs}, indent=1) + "\n")


if __name__ == "__main__":
    main()
