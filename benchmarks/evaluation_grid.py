"""The evaluation grid of issue 13: map sizes × field sources, every planner, paired, on the calibrated prior.

Each cell (``S × S`` cells of 2.5 m with its budget: 15 → 150 s, 25 → 300 s, 40 → 600 s; a source: ``random``
fields, or a raster file given with ``--rasters DIR`` as ``DIR/NAME.npy``, see ``benchmarks/real_rasters.py``) is
one ``companion evaluate`` run (calibrated prior, the planners' wall-clock charged, ``--repetitions`` paired
repetitions of ``--seed``). The learned planner runs once per model: ``--model`` as ``alphazero`` and, with
``--shipped``, the shipped model as ``shipped``, in a second run of the same seed (the same fields, noise and
prior, so it pairs with the first). Results of every cell go under ``--out`` (one folder per cell and model);
a cell already there is read, not flown again, so an interrupted grid continues where it stopped.

Printed per cell: each planner's final ROI trace and ROI RMSE at 67 % and 100 % of the budget (mean ± std), then
the paired differences ``alphazero − other`` (mean ± standard error, wins out of repetitions: lower is better),
as ``benchmarks/paired_differences.py`` computes them. ``--json FILE`` writes all of it.

Run: ``python benchmarks/evaluation_grid.py --out DIR [--sizes 15,25,40] [--sources random,jacksboro_dem]
[--rasters DIR] [--planners random,lawnmower,greedy] [--model FILE] [--shipped] [--repetitions 10] [--seed 1]
[--workers 2]``.
"""

from __future__ import annotations  # noqa: I001  (value_at before _common, which drops this folder)

import argparse
import csv
import json
import math
import os
import statistics
import subprocess
import sys
from collections import defaultdict
from pathlib import Path
from typing import Any

from paired_differences import value_at  # standard library only
import _common  # noqa: F401  (pins BLAS threads before numpy, un-shadows the packages)

REPO = Path(__file__).resolve().parents[1]
BUDGETS = {10: 150.0, 15: 150.0, 20: 225.0, 25: 300.0, 30: 400.0, 40: 600.0}
READOUTS = {"67": 2.0 / 3.0, "100": 1.0}
METRICS = ("roi_trace", "roi_rmse")


def _evaluate(out: Path, size: int, source: str, rasters: Path | None, planners: str, model: str,
              repetitions: int, seed: int, workers: int) -> Path:
    """Run one ``companion evaluate`` into ``out`` unless it is there already; returns its ``runs.csv``."""
    runs = out / "runs.csv"
    if runs.is_file():
        return runs
    out.mkdir(parents=True, exist_ok=True)
    config = out / "eval.yaml"
    config.write_text(json.dumps({"problem": {"grid": {"rows": size, "cols": size, "resolution_m": 2.5},
                                              "budget_s": BUDGETS[size]},
                                  "planners": {"alphazero": {"model": model}}}) + "\n", encoding="utf-8")
    cmd = [sys.executable, "-m", "companion.cli", "evaluate", "--preset", "benchmark", "--planners", planners,
           "--repetitions", str(repetitions), "--seed", str(seed), "--out", str(out), "--config", str(config),
           "--no-progress", "--workers", str(workers)]
    if source != "random":
        if rasters is None:
            raise SystemExit(f"source {source!r} needs --rasters DIR (benchmarks/real_rasters.py writes them)")
        cmd += ["--field", str(rasters / f"{source}.npy")]
    env = {**os.environ, "OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
    print(f"  $ {' '.join(cmd[1:])}", flush=True)
    subprocess.run(cmd, check=True, cwd=REPO, env=env, stdout=subprocess.DEVNULL)
    return runs


def _missions(runs: Path, rename: dict[str, str]) -> dict[tuple[str, int], list[dict[str, float]]]:
    missions: dict[tuple[str, int], list[dict[str, float]]] = defaultdict(list)
    with open(runs, encoding="utf-8") as f:
        for row in csv.DictReader(f):
            name = rename.get(row["planner"], row["planner"])
            missions[(name, int(row["repetition"]))].append({k: float(row[k]) for k in ("elapsed_s", *METRICS)})
    for steps in missions.values():
        steps.sort(key=lambda s: s["elapsed_s"])
    return missions


def _cell(missions: dict[tuple[str, int], list[dict[str, float]]], budget_s: float) -> dict[str, Any]:
    planners = sorted({p for p, _ in missions})
    reps = sorted({r for _, r in missions})
    table: dict[str, Any] = {}
    for p in planners:
        table[p] = {}
        for metric in METRICS:
            for key, frac in READOUTS.items():
                values = [value_at(missions[(p, r)], frac * budget_s, metric) for r in reps]
                table[p][f"{metric}_{key}"] = {"mean": statistics.fmean(values),
                                               "std": statistics.stdev(values) if len(values) > 1 else 0.0}
    diffs: dict[str, Any] = {}
    if "alphazero" in planners:
        for other in (p for p in planners if p != "alphazero"):
            diffs[other] = {}
            for metric in METRICS:
                for key, frac in READOUTS.items():
                    d = [value_at(missions[("alphazero", r)], frac * budget_s, metric)
                         - value_at(missions[(other, r)], frac * budget_s, metric) for r in reps]
                    se = statistics.stdev(d) / math.sqrt(len(d)) if len(d) > 1 else 0.0
                    diffs[other][f"{metric}_{key}"] = {"mean": statistics.fmean(d), "se": se,
                                                       "wins": sum(x < 0 for x in d), "n": len(d)}
    return {"planners": table, "alphazero_minus": diffs, "repetitions": len(reps)}


def _print(name: str, cell: dict[str, Any]) -> None:
    cols = [f"{m}_{k}" for m in METRICS for k in READOUTS]
    print(f"\n### {name} ({cell['repetitions']} paired repetitions)\n")
    print("| planner | " + " | ".join(c.replace("roi_", "ROI ").replace("_", " ") + " %" for c in cols) + " |")
    print("|---|" + "---|" * len(cols))
    best = {c: min(cell["planners"], key=lambda p, c=c: cell["planners"][p][c]["mean"]) for c in cols}
    for p, row in cell["planners"].items():
        cells = []
        for c in cols:
            text = f"{row[c]['mean']:.4g} ± {row[c]['std']:.2g}"
            cells.append(f"**{text}**" if best[c] == p else text)
        print(f"| {p} | " + " | ".join(cells) + " |")
    if cell["alphazero_minus"]:
        print("\n| alphazero − | " + " | ".join(c.replace("roi_", "ROI ").replace("_", " ") + " %" for c in cols)
              + " |")
        print("|---|" + "---|" * len(cols))
        for other, row in cell["alphazero_minus"].items():
            print(f"| {other} | " + " | ".join(f"{row[c]['mean']:+.3g} ± {row[c]['se']:.2g} ({row[c]['wins']}/"
                                                f"{row[c]['n']})" for c in cols) + " |")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("--sizes", default="15,25,40")
    parser.add_argument("--sources", default="random")
    parser.add_argument("--rasters", type=Path)
    parser.add_argument("--planners", default="random,lawnmower,greedy")
    parser.add_argument("--model", default="", help="the learned planner's model file (default: the shipped one)")
    parser.add_argument("--shipped", action="store_true", help="also fly the shipped model, as 'shipped'")
    parser.add_argument("--repetitions", type=int, default=10)
    parser.add_argument("--seed", type=int, default=1)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--json", type=Path)
    args = parser.parse_args()
    model = str(Path(args.model).resolve()) if args.model else ""
    result: dict[str, Any] = {"command": " ".join(sys.argv), "cells": {}}
    for size in (int(s) for s in args.sizes.split(",")):
        if size not in BUDGETS:
            raise SystemExit(f"--sizes: {size} is not one of {sorted(BUDGETS)}")
        for source in args.sources.split(","):
            name = f"{size}x{size}, {BUDGETS[size]:g} s, {source}"
            print(f"cell {name}", flush=True)
            base = args.out / f"{size}_{source}"
            missions = _missions(_evaluate(base / "main", size, source, args.rasters,
                                           f"{args.planners},alphazero", model, args.repetitions, args.seed,
                                           args.workers), {})
            if args.shipped:
                missions.update(_missions(_evaluate(base / "shipped", size, source, args.rasters, "alphazero", "",
                                                    args.repetitions, args.seed, args.workers),
                                          {"alphazero": "shipped"}))
            cell = _cell(missions, BUDGETS[size])
            with open(base / "main" / "summary.json", encoding="utf-8") as f:
                summary = json.load(f)
            cell["prior"] = summary["settings"]["prior"]
            cell["replan_ms_p50"] = {p: s.get("replan_ms_p50") for p, s in summary["planners"].items()}
            result["cells"][name] = cell
            _print(name, cell)
            prior = cell["prior"]
            print(f"\nprior: σ² {prior.get('variance'):.3g}, ℓ {prior.get('lengthscale_m'):.3g} m; replan p50 ms: "
                  + ", ".join(f"{p} {v:.3g}" for p, v in cell["replan_ms_p50"].items() if v is not None), flush=True)
    if args.json:
        args.json.write_text(json.dumps(result, indent=1) + "\n", encoding="utf-8")


if __name__ == "__main__":
    main()
