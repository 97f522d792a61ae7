"""Issue 16's experiment: does retraining from a site's mission logs pay off on that site?

For a site given as a raster (``--site FILE``, e.g. one of ``benchmarks/real_rasters.py``):

1. three ``companion --sitl --field SITE --seed S`` missions (S = 1, 2, 3) with the shipped planner, logged under
   ``OUT/state``;
2. ``companion retrain --logs OUT/state --out OUT/retrained`` with the recipe given after ``--`` (timed: the
   issue's ≤ 30 min on 2 CPUs);
3. the control, ``--control``: the same recipe with ``--prior generic`` (the random-field generator's calibrated
   prior and fields, nothing from the logs) into ``OUT/control``;
4. ``companion evaluate --field SITE`` (calibrated prior, the default) on the same ``--repetitions`` paired
   repetitions with the shipped model (and greedy, for reference), the retrained one and the control's;
5. the paired differences: final ROI uncertainty and RMSE at 67 % and 100 % of the budget, mean ± standard error
   of ``model − shipped``, the ratio of the means and the wins.

With ``--config C`` (a companion config, e.g. one that sets ``problem.roi_beta`` for a site whose values lie
mostly below the ROI threshold) the missions are flown with ``companion --sitl --config C`` (home at the map's
centre) and every evaluation gets C's ``problem`` section; retraining reads the problem from the logs.

Steps whose output exists are not redone (delete the folder to redo one). Run:
``python benchmarks/site_retrain.py --site SITE --out OUT [--config C] [--repetitions 10] [--control]
[-- RETRAIN ARGS]``.
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import statistics
import subprocess
import sys
import time
from collections import defaultdict
from pathlib import Path

from paired_differences import value_at  # the same read-out as benchmarks/paired_differences.py

ENV = {**os.environ, "OPENBLAS_NUM_THREADS": "1", "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
METRICS = ("roi_trace", "roi_rmse")
READOUTS = {"67": 2.0 / 3.0, "100": 1.0}


def companion(*args: str) -> None:
    cmd = [sys.executable, "-m", "companion.cli", *args]
    print("$ companion " + " ".join(args), flush=True)
    subprocess.run(cmd, env=ENV, check=True)


def missions(runs_csv: Path, planner: str) -> dict[int, list[dict[str, float]]]:
    out: dict[int, list[dict[str, float]]] = defaultdict(list)
    with runs_csv.open(encoding="utf-8") as f:
        for row in csv.DictReader(f):
            if row["planner"] == planner:
                out[int(row["repetition"])].append({k: float(row[k]) for k in ("elapsed_s", *METRICS)})
    return out


def evaluate(site: Path, out: Path, repetitions: int, seed: int, planners: str, model: Path | None,
             problem: dict | None = None) -> Path:
    if not (out / "runs.csv").exists():
        args = ["evaluate", "--field", str(site), "--planners", planners, "--repetitions", str(repetitions),
                "--seed", str(seed), "--out", str(out), "--no-progress"]
        sections: dict = {"problem": problem} if problem else {}
        if model is not None:
            sections["planners"] = {"alphazero": {"model": str(model)}}
        if sections:
            config = out.with_suffix(".yaml")
            config.write_text(json.dumps(sections) + "\n")
            args += ["--config", str(config)]
        companion(*args)
    return out / "runs.csv"


def compare(name: str, runs: Path, shipped: dict[int, list[dict[str, float]]], budget_s: float) -> dict:
    mine = missions(runs, "alphazero")
    reps = sorted(set(mine) & set(shipped))
    result: dict = {"repetitions": len(reps)}
    for metric in METRICS:
        for key, frac in READOUTS.items():
            t = budget_s * frac
            a = [value_at(mine[r], t, metric) for r in reps]
            b = [value_at(shipped[r], t, metric) for r in reps]
            d = [x - y for x, y in zip(a, b, strict=True)]
            result[f"{metric}@{key}"] = {
                "model": statistics.mean(a), "shipped": statistics.mean(b), "difference": statistics.mean(d),
                "se": statistics.stdev(d) / len(d) ** 0.5, "ratio": statistics.mean(a) / statistics.mean(b),
                "wins": sum(x < 0 for x in d)}
    print(f"\n{name} − shipped, {len(reps)} paired repetitions (negative: {name} lower)")
    print(f"{'read-out':14} {'shipped':>9} {name:>10} {'difference ± se':>20} {'ratio':>7} {'wins':>6}")
    for key, row in result.items():
        if key == "repetitions":
            continue
        print(f"{key:14} {row['shipped']:9.4f} {row['model']:10.4f} {row['difference']:+11.4f} ± {row['se']:.4f}"
              f" {row['ratio']:7.3f} {row['wins']:>3}/{len(reps)}")
    return result


def main() -> None:
    argv = sys.argv[1:]
    recipe = argv[argv.index("--") + 1:] if "--" in argv else []
    argv = argv[:argv.index("--")] if "--" in argv else argv
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--site", type=Path, required=True)
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("--repetitions", type=int, default=10)
    parser.add_argument("--seed", type=int, default=1, help="seed of the evaluation's repetitions")
    parser.add_argument("--missions", type=int, default=3)
    parser.add_argument("--control", action="store_true", help="also the control (--prior generic)")
    parser.add_argument("--config", type=Path, help="companion config the missions fly (its problem section also "
                                                      "goes to every evaluation)")
    args = parser.parse_args(argv)
    problem = None
    if args.config is not None:
        import yaml
        problem = {k: v for k, v in (yaml.safe_load(args.config.read_text())["problem"] or {}).items()
                   if k not in ("gp", "grid", "start_m")}  # the calibrated prior and the preset's grid and start
    out: Path = args.out
    state = out / "state"
    if not (state / "missions").is_dir() or len(list((state / "missions").iterdir())) < args.missions:
        for seed in range(1, args.missions + 1):
            flags = ["--config", str(args.config)] if args.config is not None else []
            companion("--sitl", *flags, "--field", str(args.site), "--seed", str(seed), "--log-dir", str(state),
                      "--quiet")
    figures: dict = {"site": str(args.site), "recipe": recipe, "config": str(args.config) if args.config else None,
                     "problem": problem, "retrain_wall_s": {}}
    variants = [("retrained", [])] + ([("control", ["--prior", "generic"])] if args.control else [])
    for name, extra in variants:
        report = out / name / "report.json"
        if not report.exists():
            t0 = time.perf_counter()
            companion("retrain", "--logs", str(state), "--out", str(out / name), "--force", *recipe, *extra)
            print(f"{name}: companion retrain took {time.perf_counter() - t0:.0f} s", flush=True)
        figures["retrain_wall_s"][name] = json.loads(report.read_text())["wall_s"]
    shipped_runs = evaluate(args.site, out / "eval-shipped", args.repetitions, args.seed, "alphazero,greedy", None,
                            problem)
    budget_s = json.loads((out / "eval-shipped" / "summary.json").read_text())["settings"]["problem"]["budget_s"]
    shipped = missions(shipped_runs, "alphazero")
    greedy_runs = missions(shipped_runs, "greedy")
    for name, _ in variants:
        runs = evaluate(args.site, out / f"eval-{name}", args.repetitions, args.seed, "alphazero",
                        out / name / "model.pt", problem)
        figures[name] = compare(name, runs, shipped, budget_s)
        figures[name]["wall_s"] = figures["retrain_wall_s"][name]
    reps = sorted(greedy_runs)
    figures["greedy_final_roi_trace"] = statistics.mean(value_at(greedy_runs[r], budget_s, "roi_trace") for r in reps)
    print(f"\ngreedy (reference): final ROI uncertainty {figures['greedy_final_roi_trace']:.4f}")
    for name in figures["retrain_wall_s"]:
        print(f"{name}: retrain wall {figures['retrain_wall_s'][name]:.0f} s")
    (out / "figures.json").write_text(json.dumps(figures, indent=1) + "\n")
    print(f"wrote {out / 'figures.json'}")


if __name__ == "__main__":
    main()
