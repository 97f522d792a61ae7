"""The Gumbel root against the PUCT root of the learned planner: paired missions on the benchmark map.

Variants are ``alphazero`` planner settings under a label; the defaults are the mission settings with each root
(``puct``: 16 simulations, leaf batch 4; ``gumbel``: the same with ``root: gumbel``), and ``--variant
LABEL=JSON`` adds one (e.g. ``gumbel-m4='{"root": "gumbel", "gumbel_considered": 4}'``). All variants fly the
same missions (:func:`planning.evaluation.compare`: interleaved, same fields, noise and start; planning time
charged to the budget). Printed: per variant the replanning p50 / p95 (to check that the wall time per replan is
equal), the final ROI trace and ROI RMSE (mean ± std); then every variant minus the first at 33 / 67 / 100 % of
the budget, mean ± standard error over the repetitions and the repetitions it wins (lower is better), the form
of ``benchmarks/paired_differences.py`` (which gives the same table from the ``runs.csv`` written by ``--out``).

Run: ``python benchmarks/gumbel_root.py [--repetitions 10] [--seed 1] [--variant LABEL=JSON ...] [--out DIR]``.
"""

from __future__ import annotations

import argparse
import csv
import json
import statistics
import time
from pathlib import Path

import _common  # noqa: F401  (first: pins BLAS threads, un-shadows the packages)
import numpy as np

from planning.evaluation import READOUTS, EvaluationSettings, compare, runs_table
from planning.planner import make_planner
from planning.problem import PlanningProblem

DEFAULT_VARIANTS = {"puct": {}, "gumbel": {"root": "gumbel"}}


def _variant(text: str) -> tuple[str, dict[str, object]]:
    label, sep, settings = text.partition("=")
    try:
        value = json.loads(settings) if sep else None
    except json.JSONDecodeError:
        value = None
    if not label or not isinstance(value, dict):
        raise argparse.ArgumentTypeError(f"--variant takes LABEL=JSON-object, got {text!r}")
    return label, value


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repetitions", type=int, default=10, help="paired repetitions (default 10)")
    parser.add_argument("--seed", type=int, default=1, help="seed of the repetitions (default 1)")
    parser.add_argument("--variant", type=_variant, action="append", default=[],
                        help="LABEL=JSON alphazero settings (repeatable); the first variant is the reference")
    parser.add_argument("--only", action="store_true", help="only the --variant ones, not puct and gumbel")
    parser.add_argument("--out", type=Path, help="write runs.csv and summary.json here")
    args = parser.parse_args()
    if args.repetitions < 2:
        raise SystemExit(f"gumbel_root: --repetitions must be ≥ 2 for standard errors, got {args.repetitions}")
    variants = {} if args.only else dict(DEFAULT_VARIANTS)
    variants.update(dict(args.variant))
    problem = PlanningProblem.from_preset("benchmark")
    planners = []
    for label, settings in variants.items():
        planner = make_planner("alphazero", problem, settings)
        planner.name = label  # type: ignore[misc]  # missions are grouped by this name
        planners.append(planner)
    started = time.time()
    comparison = compare(problem, planners, args.seed, args.repetitions, EvaluationSettings(), time.perf_counter)
    summary = comparison.summary()
    budget = problem.config.budget_s
    print(f"benchmark map, {args.repetitions} paired repetitions, seed {args.seed}, "
          f"{time.time() - started:.0f} s wall")
    print(f"{'variant':<14} {'settings':<44} {'p50 ms':>7} {'p95 ms':>7} {'ROI Tr 100%':>14} {'RMSE 100%':>16}")
    for label, settings in variants.items():
        e = summary[label]
        tr, rm = e["roi_trace"]["100"], e["roi_rmse"]["100"]
        print(f"{label:<14} {json.dumps(settings):<44} {e['replan_ms_p50']:>7.1f} {e['replan_ms_p95']:>7.1f} "
              f"{tr['mean']:>7.2f} ± {tr['std']:<4.2f} {rm['mean']:>8.4f} ± {rm['std']:.4f}")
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
