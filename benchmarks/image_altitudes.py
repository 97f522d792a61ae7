"""Where each planner took its images: counts by altitude and the mean flight cost per image, from runs.csv files.

``companion evaluate --out DIR`` writes ``DIR/runs.csv`` (one row per image: planner, repetition, position,
cost). This reads one or more of them and prints, per file and planner, the images at each altitude (all
repetitions together, the start position excluded), the share taken at full resolution (at or below the camera's
``coarse_altitude_m``, 10 m by default; above it an image averages 2 × 2 blocks of cells) and the mean cost (s)
of the flight to each image. Continuous altitudes (CMA-ES) are counted in those two bins only.

Run: ``python benchmarks/image_altitudes.py DIR/runs.csv [...]``.
"""

from __future__ import annotations

import argparse
import csv
from collections import Counter, defaultdict
from pathlib import Path

import _common  # noqa: F401  (first: un-shadows the packages)

from mapping.sensor import CameraModel


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("runs", type=Path, nargs="+", help="runs.csv of companion evaluate")
    args = parser.parse_args()
    fine = CameraModel().coarse_altitude_m
    for path in args.runs:
        altitudes: dict[str, Counter[float]] = defaultdict(Counter)
        costs: dict[str, list[float]] = defaultdict(list)
        with open(path, newline="", encoding="utf-8") as f:
            for row in csv.DictReader(f):
                if row["measurement"] == "0":  # the start position, not an image the planner chose
                    continue
                altitudes[row["planner"]][round(float(row["z_m"]), 2)] += 1
                costs[row["planner"]].append(float(row["cost_s"]))
        print(path)
        for planner, counts in altitudes.items():
            total = sum(counts.values())
            full = sum(n for h, n in counts.items() if h <= fine)
            by = (", ".join(f"{h:g} m: {n}" for h, n in sorted(counts.items())) if len(counts) <= 4
                  else f"{len(counts)} altitudes")
            print(f"  {planner:10s} {total:4d} images ({by}); full resolution (≤ {fine:g} m) {full / total:.0%}; "
                  f"mean cost per image {sum(costs[planner]) / total:.2f} s")

if __name__ == "__main__":
    main()
