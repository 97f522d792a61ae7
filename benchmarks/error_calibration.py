"""Are a planner's map errors as large as its map says? Squared ROI error against ROI variance at mission end.

For each planner in one or more ``runs.csv`` files of ``companion evaluate`` (a grid cell's ``main`` and ``slow``
runs, say), the last row of every mission gives the ROI RMSE, the ROI trace and the number of ROI cells. Under
a prior that fits the field, the mean squared error over the evaluation ROI equals the mean posterior variance
there in expectation (ratio 1). A ratio above 1 says the map is overconfident where that planner measured;
below 1, that its errors are smaller than its variances.

Printed per planner: missions, mean squared ROI error, mean ROI variance (``roi_trace / roi_cells``), their
ratio, and the mean ROI log loss (``roi_mll``).

Run: ``python benchmarks/error_calibration.py GRID/15_topobathy/main/runs.csv GRID/15_topobathy/slow/runs.csv``.
"""

from __future__ import annotations

import argparse
import csv
import statistics
from collections import defaultdict
from pathlib import Path


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("runs", type=Path, nargs="+", help="runs.csv files of companion evaluate")
    args = parser.parse_args()
    last: dict[tuple[str, str, int], dict[str, str]] = {}
    for path in args.runs:
        if not path.is_file():
            raise SystemExit(f"error_calibration: {path} is not a file (expected a runs.csv of companion evaluate)")
        with open(path, encoding="utf-8") as f:
            for row in csv.DictReader(f):
                key = (str(path), row["planner"], int(row["repetition"]))
                if key not in last or float(row["elapsed_s"]) >= float(last[key]["elapsed_s"]):
                    last[key] = row
    per: dict[str, list[tuple[float, float, float]]] = defaultdict(list)
    for (_, planner, _), row in last.items():
        cells = float(row["roi_cells"])
        if cells <= 0:
            continue
        per[planner].append((float(row["roi_rmse"]) ** 2, float(row["roi_trace"]) / cells, float(row["roi_mll"])))
    print(f"{'planner':12s} {'missions':>8s} {'ROI MSE':>10s} {'ROI var':>10s} {'MSE/var':>8s} {'ROI mll':>8s}")
    for planner, rows in sorted(per.items()):
        mse = statistics.fmean(r[0] for r in rows)
        var = statistics.fmean(r[1] for r in rows)
        mll = statistics.fmean(r[2] for r in rows)
        print(f"{planner:12s} {len(rows):8d} {mse:10.5f} {var:10.5f} {mse / var:8.2f} {mll:8.3f}")


if __name__ == "__main__":
    main()
