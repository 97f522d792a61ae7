"""`companion run` against the real ArduCopter and PX4 SITLs and the built-in stand-in, side by side.

For each vehicle, speed-up and seed: start the vehicle, fly one mission with the example config's defaults
(planner ``auto``) and a ground-station operator on the vehicle's second port (:mod:`companion.fieldtest`),
stop the vehicle; print one row per mission and a JSON file with everything.

    python benchmarks/real_autopilot.py --ardupilot ../shared/ardupilot/start-sitl --px4 ../shared/px4/start-sitl \\
        --seeds 0 1 2 --json docs/real-autopilot/runs.json

Columns: done, images fused, final/initial ROI trace, failed uploads, hover wait as a share of mission time,
whether ``--until-done`` exited by itself, uploads, ArduCopter's "Auto mission changed" per in-flight upload,
and the leg timing, means per leg in seconds: ``over_s`` = flown − planned (``leg_overhead_s``: the planning
model, the vehicle's profile from the limits it reported plus the correction learnt in flight before that leg)
and ``prof_s`` = flown − the profile alone (``leg_profile_overhead_s``). The vehicles run first at 10× / 4×, then
at 1×, then the built-in stand-in; ``--instance N`` picks the real SITLs' instance (default 0).
"""

from __future__ import annotations

import argparse
import json
import os
import re
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("OMP_NUM_THREADS", "1")

from companion.commands.dryrun import vehicle_home  # noqa: E402
from companion.fieldtest import FieldTest  # noqa: E402


def _builtin(flavour: str, speedup: float) -> tuple[subprocess.Popen[str], str]:
    proc = subprocess.Popen([sys.executable, "-m", "companion.cli", "sitl", "--flavour", flavour, "--endpoint",
                             "udpin:127.0.0.1:0", "--speedup", f"{speedup:g}", "--quiet"],
                            stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
    assert proc.stdout is not None
    found = re.search(r"SITL READY (\S+)", proc.stdout.readline())
    assert found is not None, "companion sitl did not start"
    return proc, found.group(1)


def one(kind: str, script: str | None, speedup: float, seed: int, work: Path,
        take_over_after_images: int | None = None, instance: int = 0) -> dict[str, Any]:
    from sitl.real import start

    proc = real = None
    if kind.startswith("builtin-"):
        proc, endpoint = _builtin(kind.removeprefix("builtin-"), speedup)
        connection = operator = endpoint
    else:
        assert script is not None
        real = start(kind, script, instance, work / "autopilot", speedup)
        connection, operator = real.connection, real.operator
    t0 = time.monotonic()
    try:
        home = vehicle_home(connection, 120.0)
        test = FieldTest(connection, operator, work / "mission", home, seed=seed)
        result = test.fly(timeout_s=150.0 * 3 / speedup + 240.0, take_over_after_images=take_over_after_images)
    finally:
        if proc is not None:
            proc.terminate()
            proc.wait(10)
        if real is not None:
            real.stop()
    if take_over_after_images is not None:
        from collections import Counter

        states = [(r["previous"], r["state"], r["reason"]) for r in result.log.of_kind("state")]
        return {"vehicle": kind, "speedup": speedup, "seed": seed, "took_over": result.took_over,
                "passive": [s for s in states if s[0] == "active"],
                "images_before": len(result.log.of_kind("measurement")),
                "sent_after_switch": dict(Counter(result.companion_messages_after_takeover())),
                "writes_or_commands_after_switch": result.sent_after_takeover()}
    s = result.summary
    log = result.log
    if not s:
        return {"vehicle": kind, "speedup": speedup, "seed": seed, "wall_s": round(time.monotonic() - t0, 1),
                "state": "no end", "images": len(log.of_kind("measurement")) if log else None,
                "trace_ratio": None, "upload_failures": None, "hover_share": None, "exited_by_itself": False,
                "uploads": None, "restarts_per_upload": None, "leg_overhead_s": None,
                "leg_profile_overhead_s": None,
                "states": [(r["previous"], r["state"], r["reason"]) for r in log.of_kind("state")] if log else []}
    start_s = log.of_kind("budget_start")[0]["budget_start_s"] if log and log.of_kind("budget_start") else None
    in_flight = [r for r in (log.of_kind("upload") if log else []) if r["ok"] and start_s is not None
                 and r["autopilot_time_s"] > start_s]
    mission_time = s.get("mission_time_s") or 0.0
    return {
        "vehicle": kind, "speedup": speedup, "seed": seed, "wall_s": round(time.monotonic() - t0, 1),
        "state": s.get("state"), "images": s.get("measurements"),
        "trace_ratio": (s["final_roi_trace"] / s["initial_roi_trace"]) if s.get("initial_roi_trace") else None,
        "final_roi_trace": s.get("final_roi_trace"), "initial_roi_trace": s.get("initial_roi_trace"),
        "final_roi_rmse": s.get("final_roi_rmse"),
        "upload_failures": s.get("upload_failures"), "uploads": s.get("uploads"),
        "in_flight_uploads": len(in_flight), "upload_retries": s.get("upload_retries"),
        "hover_wait_s": s.get("hover_wait_s"),
        "hover_share": (s["hover_wait_s"] / mission_time) if mission_time else None,
        "mission_time_s": mission_time, "exited_by_itself": not result.timed_out and result.returncode == 0,
        "landed": bool(log and log.of_kind("landed")), "mission_restarts": s.get("mission_restarts"),
        "restarts_per_upload": (s["mission_restarts"] / len(in_flight)) if in_flight else None,
        "leg_overhead_s": s.get("leg_overhead_s"), "leg_profile_overhead_s": s.get("leg_profile_overhead_s"),
        "legs_timed": s.get("legs_timed"), "replan_ms_p50": s.get("replan_ms_p50"),
        "flight_model": log.of_kind("flight_model")[0] if log and log.of_kind("flight_model") else None,
    }


def _fmt(v: Any, spec: str) -> str:
    return "-" if v is None else format(v, spec)


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--ardupilot", help="ArduCopter SITL start script")
    p.add_argument("--px4", help="PX4 SITL start script")
    p.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    p.add_argument("--only", nargs="*", help="vehicle@speedup pairs to run, e.g. ardupilot@10 builtin-px4@10")
    p.add_argument("--instance", type=int, default=0,
                   help="the real SITLs' instance number (ArduCopter TCP 5760+10N, PX4 UDP 14540+N; default 0)")
    p.add_argument("--json", help="write all rows here")
    p.add_argument("--keep", help="keep each mission's folder (config, mission log, .tlog) under this directory")
    p.add_argument("--takeover", action="store_true",
                   help="instead: a pilot takeover (LOITER) after 3 images on each vehicle; print what the companion "
                        "sent after the mode switch (from its .tlog)")
    args = p.parse_args()
    plan = [("ardupilot", 10.0), ("px4", 4.0), ("ardupilot", 1.0), ("px4", 1.0),
            ("builtin-ardupilot", 10.0), ("builtin-px4", 10.0)]
    if args.only:
        plan = [(k, s) for k, s in plan if f"{k}@{s:g}" in args.only]
    scripts = {"ardupilot": args.ardupilot, "px4": args.px4}
    rows: list[dict[str, Any]] = []
    if args.takeover:
        for kind, speedup in plan:
            if kind.startswith("builtin-") or scripts[kind]:
                with tempfile.TemporaryDirectory(prefix=f"takeover-{kind}-") as tmp:
                    row = one(kind, scripts.get(kind), speedup, args.seeds[0], Path(tmp), take_over_after_images=3,
                              instance=args.instance)
                rows.append(row)
                print(json.dumps(row), flush=True)
        if args.json:
            Path(args.json).write_text(json.dumps(rows, indent=1) + "\n")
        return 0
    header = (f"{'vehicle':<18} {'x':>3} {'seed':>4} {'state':<6} {'img':>4} {'trace%':>7} {'fail':>4} {'hover%':>6} "
              f"{'exit':>4} {'upl':>4} {'rst/up':>6} {'over_s':>7} {'prof_s':>7} {'wall':>6}")
    print(header, flush=True)
    for kind, speedup in plan:
        if not kind.startswith("builtin-") and not scripts[kind]:
            continue
        for seed in args.seeds:
            if args.keep:
                work = Path(args.keep) / f"{kind}-x{speedup:g}-seed{seed}"
                row = one(kind, scripts.get(kind), speedup, seed, work, instance=args.instance)
            else:
                with tempfile.TemporaryDirectory(prefix=f"bench-{kind}-") as tmp:
                    row = one(kind, scripts.get(kind), speedup, seed, Path(tmp), instance=args.instance)
            rows.append(row)
            print(f"{kind:<18} {speedup:>3g} {seed:>4} {str(row['state']):<6} {_fmt(row['images'], '4d')} "
                  f"{_fmt(row['trace_ratio'] and 100 * row['trace_ratio'], '7.1f')} "
                  f"{_fmt(row['upload_failures'], '4d')} "
                  f"{_fmt(row['hover_share'] and 100 * row['hover_share'], '6.1f')} "
                  f"{'yes' if row['exited_by_itself'] else 'NO':>4} {_fmt(row['uploads'], '4d')} "
                  f"{_fmt(row['restarts_per_upload'], '6.2f')} {_fmt(row['leg_overhead_s'], '+7.3f')} "
                  f"{_fmt(row['leg_profile_overhead_s'], '+7.3f')} {row['wall_s']:>6.0f}", flush=True)
            if args.json:
                Path(args.json).parent.mkdir(parents=True, exist_ok=True)
                Path(args.json).write_text(json.dumps(rows, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
