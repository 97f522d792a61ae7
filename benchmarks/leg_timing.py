"""Leg timing of flown missions, from their mission logs: how far the flown legs were from each flight model.

    python benchmarks/leg_timing.py DIR [DIR ...]

Each DIR is a mission directory (``<state_dir>/missions/<id>``) or a folder above some (as
``benchmarks/real_autopilot.py --keep`` leaves them). One row per mission, means over its timed legs in seconds:

- ``planned``: flown − the planning model before that leg (the vehicle's profile plus the correction learnt from
  the legs before it; the summary's ``leg_overhead_s``), also without the first leg, its standard deviation per
  leg and the share of legs more than 0.5 s off;
- ``profile``: flown − the vehicle's profile alone (``leg_profile_overhead_s``);
- ``configured``: flown − ``problem.flight`` as configured (the 2 m/s, 2 m/s² trapezoid of the example config),
  what session 4 reported as ``leg_overhead_s``.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from companion.missionlog import LOG_NAME, read_log  # noqa: E402
from planning.config import from_mapping  # noqa: E402
from planning.problem import FlightModel  # noqa: E402


def missions(paths: list[str]) -> list[tuple[str, Path]]:
    """``(label, mission directory)``: the label is the folder given when it holds one mission."""
    found: list[tuple[str, Path]] = []
    for p in map(Path, paths):
        below = [p] if (p / LOG_NAME).is_file() else sorted(q.parent for q in p.glob(f"**/{LOG_NAME}"))
        found += [(p.name if len(below) == 1 else f"{p.name}/{q.name}", q) for q in below]
    return found


def row(directory: Path) -> dict[str, float | int | str] | None:
    log = read_log(directory)
    legs = log.of_kind("leg")
    if not legs or "planned_s" not in legs[0]:
        return None
    configured = from_mapping(FlightModel, log.header["config"]["problem"].get("flight"))
    d = np.array([r["distance_m"] for r in legs])
    flown = np.array([r["flown_s"] for r in legs])
    planned = flown - np.array([r["planned_s"] for r in legs])
    return {"mission": str(directory), "legs": len(legs), "planned": float(planned.mean()),
            "planned_after_first": float(planned[1:].mean()) if len(legs) > 1 else float("nan"),
            "planned_sd": float(planned.std()), "off_0_5": float(np.mean(np.abs(planned) > 0.5)),
            "profile": float((flown - np.array([r["model_s"] for r in legs])).mean()),
            "configured": float((flown - configured.cost_s(d)).mean()), "mean_distance_m": float(d.mean())}


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("dirs", nargs="+", help="mission directories, or folders above them")
    args = p.parse_args()
    print(f"{'mission':<40} {'legs':>4} {'planned':>8} {'w/o 1st':>8} {'sd':>5} {'>0.5s':>6} {'profile':>8} "
          f"{'config':>8} {'d_m':>5}")
    for label, directory in missions(args.dirs):
        r = row(directory)
        if r is None:
            continue
        name = label if len(label) <= 40 else "…" + label[-39:]
        print(f"{name:<40} {r['legs']:>4} {r['planned']:+8.3f} {r['planned_after_first']:+8.3f} "
              f"{r['planned_sd']:5.2f} {100 * float(r['off_0_5']):5.0f}% {r['profile']:+8.3f} "
              f"{r['configured']:+8.3f} {r['mean_distance_m']:5.1f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
