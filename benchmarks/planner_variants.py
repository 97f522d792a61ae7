"""Paired missions of planner variants: the Gumbel root against the PUCT root, map windows, any settings.

A variant is a label and planner settings (JSON; ``"planner"`` names the planner, default ``alphazero``). The
defaults are the learned planner's mission settings with each root (``puct``: 16 simulations, leaf batch 4;
``gumbel``: the same with ``root: gumbel``); ``--variant LABEL=JSON`` adds one (e.g.
``gumbel-m4='{"root": "gumbel", "gumbel_considered": 4}'``, ``greedy='{"planner": "greedy"}'``), ``--only``
drops the defaults. All variants fly the same missions (:func:`planning.evaluation.compare`: interleaved, same
fields, noise and start; planning time charged to the budget unless ``--no-charge``) on the benchmark preset,
or on ``--cells`` × ``--cells`` cells of 2.5 m with ``--budget-s``. Printed: per variant the replanning p50 /
p95 (to check that the wall time per replan is equal), the final ROI trace and ROI RMSE (mean ± std); then
every variant minus the first at 33 / 67 / 100 % of the budget, mean ± standard error over the repetitions and
the repetitions it wins (lower is better), the form of ``benchmarks/paired_differences.py`` (which gives the
same table from the ``runs.csv`` written by ``--out``).

Run: ``python benchmarks/planner_variants.py [--repetitions 10] [--seed 1] [--variant LABEL=JSON ...] [--only]
[--cells 40 --budget-s 600] [--no-charge] [--out DIR]``.
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import statistics
import time
from dataclasses import replace
from pathlib import Path

import _common  # first: pins BLAS threads, un-shadows the packages
import numpy as np

from mapping import Grid
from planning.evaluation import READOUTS, EvaluationSettings, compare, runs_table
from planning.planner import make_planner
from planning.problem import PlanningProblem, preset

DEFAULT_VARIANTS = {"puct": {}, "gumbel": {"root": "gumbel"}}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repetitions", type=int, default=10, help="paired repetitions (default 10)")
    parser.add_argument("--seed", type=int, default=1, help="seed of the repetitions (default 1)")
    parser.add_argument("--variant", type=_common.variant_arg, action="append", default=[],
                        help="LABEL=JSON alphazero settings (repeatable); the first variant is the reference")
    parser.add_argument("--only", action="store_true", help="only the --variant ones, not puct and gumbel")
    parser.add_argument("--cells", type=int, help="a square map of this many 2.5 m cells a side (default: 15)")
    parser.add_argument("--budget-s", type=float, help="mission budget, s (default: the preset's 150)")
    parser.add_argument("--no-charge", action="store_true", help="do not charge planning time to the budget")
    parser.add_argument("--out", type=Path, help="write runs.csv and summary.json here")
    args = parser.parse_args()
    if args.repetitions < 2:
        raise SystemExit(f"planner_variants: --repetitions must be ≥ 2 for standard errors, got {args.repetitions}")
    variants = {} if args.only else dict(DEFAULT_VARIANTS)
    variants.update(dict(args.variant))
    if not variants:
        raise SystemExit("planner_variants: --only needs at least one --variant")
    config = preset("benchmark")
    if args.cells is not None:
        config = replace(config, grid=Grid(args.cells, args.cells, 2.5))
    if args.budget_s is not None:
        config = replace(config, budget_s=args.budget_s)
    problem = PlanningProblem(config)
    planners = []
    for label, settings in variants.items():
        settings = dict(settings)
        planner = make_planner(str(settings.pop("planner", "alphazero")), problem, settings)
        planner.name = label  # type: ignore[misc]  # missions are grouped by this name
        planners.append(planner)
    started = time.time()
    evaluation = EvaluationSettings(charge_planning_time=not args.no_charge)
    comparison = compare(problem, planners, args.seed, args.repetitions, evaluation, time.perf_counter)
    summary = comparison.summary()
    budget = problem.config.budget_s
    grid = problem.grid
    print(f"{grid.rows}×{grid.cols} cells, budget {config.budget_s:g} s, {args.repetitions} paired repetitions, "
          f"seed {args.seed}, planning time {'not ' if args.no_charge else ''}charged, "
          f"{time.time() - started:.0f} s wall, load average {os.getloadavg()[0]:.1f}")
    print(f"{'variant':<14} {'settings':<44} {'p50 ms':>7} {'p95 ms':>7} {'ROI Tr 100%':>15} {'RMSE 100%':>16} "
          f" {'images':>6}")
    for label, settings in variants.items():
        e = summary[label]
        tr, rm = e["roi_trace"]["100"], e["roi_rmse"]["100"]
        print(f"{label:<14} {json.dumps(settings):<44} {e['replan_ms_p50']:>7.1f} {e['replan_ms_p95']:>7.1f} "
              f"{tr['mean']:>7.2f} ± {tr['std']:<5.2f} {rm['mean']:>8.4f} ± {rm['std']:.4f} {e['waypoints']:>6.1f}")
    reference = next(iter(variants))
    print(f"\nvariant − {reference}, mean ± standard error over {args.repetitions} paired repetitions "
          "(negative: the variant lower)")
    print(f"{'variant':<14} {'metric':9} {'at %':>4} {'mean':>9} {'± se':>7} {'wins':>6}")
    for label in list(variants)[1:]:
        for metric in ("roi_trace", "roi_rmse"):
            for key, frac in READOUTS.items():
                t = np.array([frac * budget])
                d = [float(m.curve(metric, t)[0] - r.curve(metric, t)[0])
                     for m, r in zip(comparison.of(label), comparison.of(reference), strict=True)]
                se = statistics.stdev(d) / len(d) ** 0.5
                print(f"{label:<14} {metric:9} {key:>4} {statistics.mean(d):9.3f} {se:7.3f} "
                      f"{sum(x < 0 for x in d):>3}/{len(d)}")
    if args.out:
        args.out.mkdir(parents=True, exist_ok=True)
        header, rows = runs_table(comparison)
        with open(args.out / "runs.csv", "w", newline="", encoding="utf-8") as f:
            writer = csv.writer(f)
            writer.writerow(header)
            writer.writerows(rows)
        (args.out / "summary.json").write_text(json.dumps({"variants": variants, "summary": summary}, indent=1),
                                               encoding="utf-8")


if __name__ == "__main__":
    main()
