"""Paired differences between one planner and every other in a ``companion evaluate`` run.

For each repetition the metric is read at 33 / 67 / 100 % of the budget (the value after the last image taken by
then, as in ``summary.json``), and the difference ``planner − other`` is taken per repetition: mean ± standard
error over the repetitions, and how many repetitions ``planner`` wins (lower is better for every metric here).
Run: ``python benchmarks/paired_differences.py RUNS_CSV [--planner alphazero] [--budget-s 150]``.
"""

from __future__ import annotations

import argparse
import csv
import statistics
from collections import defaultdict

READOUTS = {"33": 1.0 / 3.0, "67": 2.0 / 3.0, "100": 1.0}
METRICS = ("roi_trace", "roi_rmse")


def value_at(steps: list[dict[str, float]], t_s: float, metric: str) -> float:
    """The metric after the last measurement at or before effective time ``t_s`` (steps sorted by time)."""
    value = steps[0][metric]
    for step in steps:
        if step["elapsed_s"] <= t_s + 1e-9:
            value = step[metric]
    return value


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("runs_csv")
    parser.add_argument("--planner", default="alphazero")
    parser.add_argument("--budget-s", type=float, default=150.0)
    args = parser.parse_args()
    missions: dict[tuple[str, int], list[dict[str, float]]] = defaultdict(list)
    with open(args.runs_csv, encoding="utf-8") as f:
        for row in csv.DictReader(f):
            missions[(row["planner"], int(row["repetition"]))].append(
                {k: float(row[k]) for k in ("elapsed_s", *METRICS)})
    planners = sorted({p for p, _ in missions})
    if args.planner not in planners:
        raise SystemExit(f"paired_differences: planner {args.planner!r} is not in {args.runs_csv}; "
                         f"it has {', '.join(planners)}")
    reps = sorted({r for p, r in missions if p == args.planner})
    print(f"{args.planner} − other, mean ± standard error over {len(reps)} paired repetitions "
          f"(negative: {args.planner} lower)")
    print(f"{'other':10} {'metric':9} {'at %':>4} {'mean':>9} {'± se':>7} {'wins':>6}")
    for other in (p for p in planners if p != args.planner):
        for metric in METRICS:
            for key, frac in READOUTS.items():
                t = args.budget_s * frac
                d = [value_at(missions[(args.planner, r)], t, metric) - value_at(missions[(other, r)], t, metric)
                     for r in reps]
                se = statistics.stdev(d) / len(d) ** 0.5 if len(d) > 1 else float("nan")
                wins = sum(x < 0 for x in d)
                print(f"{other:10} {metric:9} {key:>4} {statistics.mean(d):9.3f} {se:7.3f} {wins:>3}/{len(d)}")


if __name__ == "__main__":
    main()
