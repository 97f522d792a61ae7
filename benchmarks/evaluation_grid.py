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
as ``benchmarks/paired_differences.py`` computes them; at the end, per cell and read-out, whether each learned row
is lower than every baseline (✓), else which baseline is lowest (✗): once by the planners' means, once by the
paired differences over the repetitions both flew (with the largest positive one). The two differ only where a
slow planner flew fewer repetitions. ``--json FILE`` writes all of it.

``--slow cmaes,mcts`` flies those planners in a separate run of ``--slow-repetitions`` (the first repetitions of
the same seed: repetition ``r``'s field, noise and start depend only on ``(seed, r)``), for the sizes where they
take hours; their rows say how many repetitions they have and their paired differences use those.
``--alphazero JSON`` adds settings of the learned planner (e.g. ``{"greedy_prior": 0.3, "greedy_prior_rule":
"fixed"}``); the shipped row keeps the shipped settings, or takes ``--shipped-alphazero JSON`` (e.g.
``{"greedy_prior": 0, "greedy_prior_rule": "fixed"}``: the network alone).

Run: ``python benchmarks/evaluation_grid.py --out DIR [--sizes 15,25,40] [--sources random,jacksboro_dem]
[--rasters DIR] [--planners random,lawnmower,greedy] [--slow cmaes,mcts --slow-repetitions 3] [--model FILE]
[--alphazero JSON] [--shipped [--shipped-alphazero JSON]] [--repetitions 10] [--seed 1] [--workers 2]``.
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
LEARNED = ("alphazero", "shipped")


def _evaluate(out: Path, size: int, source: str, rasters: Path | None, planners: str, model: str,
              repetitions: int, seed: int, workers: int, alphazero: dict[str, Any] | None = None) -> Path:
    """Run one ``companion evaluate`` into ``out`` unless it is there already; returns its ``runs.csv``."""
    runs = out / "runs.csv"
    if runs.is_file():
        return runs
    out.mkdir(parents=True, exist_ok=True)
    config = out / "eval.yaml"
    settings: dict[str, Any] = {"problem": {"grid": {"rows": size, "cols": size, "resolution_m": 2.5},
                                            "budget_s": BUDGETS[size]}}
    if "alphazero" in planners.split(","):
        settings["planners"] = {"alphazero": {"model": model, **(alphazero or {})}}
    config.write_text(json.dumps(settings) + "\n", encoding="utf-8")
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
    """Each planner's read-outs over its own repetitions, and for each learned row (``alphazero``, ``shipped``)
    ``learned − other`` over the repetitions both flew (a slow planner may have flown fewer: ``--slow``)."""
    planners = sorted({p for p, _ in missions})
    reps_of = {p: sorted(r for q, r in missions if q == p) for p in planners}
    table: dict[str, Any] = {}
    for p in planners:
        table[p] = {"n": len(reps_of[p])}
        for metric in METRICS:
            for key, frac in READOUTS.items():
                values = [value_at(missions[(p, r)], frac * budget_s, metric) for r in reps_of[p]]
                table[p][f"{metric}_{key}"] = {"mean": statistics.fmean(values),
                                               "std": statistics.stdev(values) if len(values) > 1 else 0.0}
    paired = {who: {other: _paired(missions, reps_of, who, other, budget_s) for other in planners if other != who}
              for who in LEARNED if who in planners}
    return {"planners": table, "alphazero_minus": paired.get("alphazero", {}),
            "shipped_minus": paired.get("shipped", {}), "repetitions": max(len(r) for r in reps_of.values())}


def _paired(missions: dict[tuple[str, int], list[dict[str, float]]], reps_of: dict[str, list[int]], who: str,
            other: str, budget_s: float) -> dict[str, Any]:
    """``who − other`` per read-out over the repetitions both flew: mean ± standard error, wins, n."""
    both = sorted(set(reps_of[who]) & set(reps_of[other]))
    out: dict[str, Any] = {}
    for metric in METRICS:
        for key, frac in READOUTS.items():
            d = [value_at(missions[(who, r)], frac * budget_s, metric)
                 - value_at(missions[(other, r)], frac * budget_s, metric) for r in both]
            se = statistics.stdev(d) / math.sqrt(len(d)) if len(d) > 1 else 0.0
            out[f"{metric}_{key}"] = {"mean": statistics.fmean(d), "se": se, "wins": sum(x < 0 for x in d),
                                      "n": len(d)}
    return out


def _print(name: str, cell: dict[str, Any]) -> None:
    cols = [f"{m}_{k}" for m in METRICS for k in READOUTS]
    print(f"\n### {name} ({cell['repetitions']} paired repetitions)\n")
    print("| planner | " + " | ".join(c.replace("roi_", "ROI ").replace("_", " ") + " %" for c in cols) + " |")
    print("|---|" + "---|" * len(cols))
    best = {c: min(cell["planners"], key=lambda p, c=c: cell["planners"][p][c]["mean"]) for c in cols}
    for p, row in cell["planners"].items():
        cells = []
        n, total = row.get("n", cell["repetitions"]), cell["repetitions"]
        label = p if n == total else f"{p} ({n} of {total} reps)"
        for c in cols:
            text = f"{row[c]['mean']:.4g} ± {row[c]['std']:.2g}"
            cells.append(f"**{text}**" if best[c] == p else text)
        print(f"| {label} | " + " | ".join(cells) + " |")
    if cell["alphazero_minus"]:
        print("\n| alphazero − | " + " | ".join(c.replace("roi_", "ROI ").replace("_", " ") + " %" for c in cols)
              + " |")
        print("|---|" + "---|" * len(cols))
        for other, row in cell["alphazero_minus"].items():
            print(f"| {other} | " + " | ".join(f"{row[c]['mean']:+.3g} ± {row[c]['se']:.2g} ({row[c]['wins']}/"
                                                f"{row[c]['n']})" for c in cols) + " |")


def _per_size(text: str) -> dict[int, int]:
    """``N`` → ``{0: N}`` (every size); ``15:10,25:3`` → ``{15: 10, 25: 3}``."""
    try:
        if ":" not in text:
            return {0: int(text)}
        return {int(k): int(v) for k, v in (part.split(":") for part in text.split(","))}
    except ValueError:
        raise SystemExit(f"--slow-repetitions: expected N or SIZE:N,... (e.g. 15:10,25:3,40:1), got {text!r}") from None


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
    parser.add_argument("--slow", default="", help="planners flown in a separate run with --slow-repetitions "
                                                     "(the first repetitions of the same seed), e.g. cmaes,mcts")
    parser.add_argument("--slow-repetitions", default="3",
                        help="repetitions of the --slow planners: N, or per size as 15:10,25:3,40:1")
    parser.add_argument("--alphazero", default="{}", help="JSON settings of the learned planner besides the model")
    parser.add_argument("--shipped-alphazero", default="{}", help="JSON settings of the shipped row (--shipped)")
    parser.add_argument("--seed", type=int, default=1)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--json", type=Path)
    args = parser.parse_args()
    model = str(Path(args.model).resolve()) if args.model else ""
    slow_reps = _per_size(args.slow_repetitions)
    alphazero = _settings("--alphazero", args.alphazero)
    shipped = _settings("--shipped-alphazero", args.shipped_alphazero)
    result: dict[str, Any] = {"command": " ".join(sys.argv), "cells": {}}
    sizes = [int(s) for s in args.sizes.split(",")]
    missing = [s for s in sizes if s not in slow_reps] if args.slow and 0 not in slow_reps else []
    if missing:
        raise SystemExit(f"--slow-repetitions: no entry for size {missing[0]} in {args.slow_repetitions!r} "
                         f"(add {missing[0]}:N, or give one N for every size)")
    for size in sizes:
        if size not in BUDGETS:
            raise SystemExit(f"--sizes: {size} is not one of {sorted(BUDGETS)}")
        for source in args.sources.split(","):
            name = f"{size}x{size}, {BUDGETS[size]:g} s, {source}"
            print(f"cell {name}", flush=True)
            base = args.out / f"{size}_{source}"
            missions = _missions(_evaluate(base / "main", size, source, args.rasters,
                                           f"{args.planners},alphazero", model, args.repetitions, args.seed,
                                           args.workers, alphazero), {})
            if args.slow:
                missions.update(_missions(_evaluate(base / "slow", size, source, args.rasters, args.slow, model,
                                                    slow_reps.get(size, slow_reps.get(0)), args.seed,
                                                    args.workers), {}))
            if args.shipped:
                missions.update(_missions(_evaluate(base / "shipped", size, source, args.rasters, "alphazero", "",
                                                    args.repetitions, args.seed, args.workers, shipped),
                                          {"alphazero": "shipped"}))
            cell = _cell(missions, BUDGETS[size])
            with open(base / "main" / "summary.json", encoding="utf-8") as f:
                summary = json.load(f)
            cell["prior"] = summary["settings"]["prior"]
            cell["replan_ms_p50"] = {p: s.get("replan_ms_p50") for p, s in summary["planners"].items()}
            for part, rename in (("slow", {}), ("shipped", {"alphazero": "shipped"})):
                if (base / part / "summary.json").is_file() and (args.slow if part == "slow" else args.shipped):
                    with open(base / part / "summary.json", encoding="utf-8") as f:
                        planners = json.load(f)["planners"]
                    cell["replan_ms_p50"].update({rename.get(p, p): s.get("replan_ms_p50")
                                                  for p, s in planners.items()})
            result["cells"][name] = cell
            _print(name, cell)
            prior = cell["prior"]
            print(f"\nprior: σ² {prior.get('variance'):.3g}, ℓ {prior.get('lengthscale_m'):.3g} m; replan p50 ms: "
                  + ", ".join(f"{p} {v:.3g}" for p, v in cell["replan_ms_p50"].items() if v is not None), flush=True)
    _print_lowest(result["cells"])
    if args.json:
        args.json.write_text(json.dumps(result, indent=1) + "\n", encoding="utf-8")


def _settings(option: str, text: str) -> dict[str, Any]:
    try:
        settings = json.loads(text)
    except json.JSONDecodeError:
        settings = None
    if not isinstance(settings, dict):
        raise SystemExit(f"{option}: expected a JSON object of planner settings, got {text!r}")
    return settings


def _print_lowest(cells: dict[str, Any]) -> None:
    """Per cell and read-out: is each learned planner (``alphazero``, ``shipped``) the lowest against the
    baselines (the other learned row left out), and who is. Two judgements: by the planners' means over their
    own repetitions, and by the paired differences (``learned − baseline`` below 0 over the repetitions both
    flew), which differ only where a slow planner flew fewer repetitions (``--slow``)."""
    cols = [f"{m}_{k}" for m in METRICS for k in READOUTS]
    header = "| cell | " + " | ".join(c.replace("roi_", "ROI ").replace("_", " ") + " %" for c in cols) + " |"
    for paired in (False, True):
        print("\n### Lowest of the learned planner and the baselines, per read-out"
              + (", by the paired differences\n" if paired else ", by the means\n"))
        print(header)
        print("|---|" + "---|" * len(cols))
        for name, cell in cells.items():
            table = cell["planners"]
            baselines = [p for p in table if p not in LEARNED]
            learned = [p for p in LEARNED if p in table]
            parts = []
            for c in cols:
                beaten = {who: [b for b in baselines
                                if (cell[f"{who}_minus"][b][c]["mean"] if paired
                                    else table[who][c]["mean"] - table[b][c]["mean"]) >= 0]
                          for who in learned}
                marks = [f"{who} ✓" for who in learned if not beaten[who]]
                if marks:
                    parts.append(", ".join(marks))
                elif paired and learned:
                    row = cell[f"{learned[0]}_minus"]
                    worst = max(beaten[learned[0]], key=lambda b, c=c, row=row: row[b][c]["mean"])
                    parts.append(f"{worst} ✗ ({row[worst][c]['mean']:+.3g} ± {row[worst][c]['se']:.2g}, "
                                 f"n {row[worst][c]['n']})")
                else:
                    parts.append(f"{min(baselines, key=lambda b, c=c: table[b][c]['mean'])} ✗")
            print(f"| {name} | " + " | ".join(parts) + " |")


if __name__ == "__main__":
    main()
