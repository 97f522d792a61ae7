"""Print the ablation table (docs/ablation.md) from the runs ``docs/ablation/run.sh`` left in OUT.

For each variant: ROI trace at 33 / 67 / 100 % and ROI RMSE at 100 % of the budget, the mean over the 10
evaluation repetitions for each training seed and, with two seeds, the mean of the two; then the training wall
time per seed. Run: ``python docs/ablation/table.py [OUT]`` (default ``runs/ablation``; the copies of the
results this page was made from: ``python docs/ablation/table.py docs/ablation/results``).
"""

from __future__ import annotations

import csv
import json
import sys
from pathlib import Path

VARIANTS = {
    "full": "full method (spatial input)",
    "fixed-window": "without the growing window (w = 10 throughout)",
    "fixed-exploration": "without the schedules (c1 = 4, δ = 0.3 throughout)",
    "no-forced-playouts": "without forced playouts / policy-target pruning",
    "no-global-pooling": "without global pooling",
    "covariance-input": "`covariance` input (the paper's) instead of `spatial`",
    "ratio-reward": "eq. 5 reward per step (`ratio`) instead of `gain`",
}


def metrics(run: Path, planner: str = "alphazero") -> list[float] | None:
    summary = run / "evaluation" / "summary.json"  # a run directory, or a copy in docs/ablation/results
    if planner != "alphazero" or not summary.is_file():
        summary = run / "summary.json"
    if not summary.is_file():
        return None
    entry = json.loads(summary.read_text())["planners"][planner]
    return [entry["roi_trace"][k]["mean"] for k in ("33", "67", "100")] + [entry["roi_rmse"]["100"]["mean"]]


def wall_s(run: Path) -> float:
    csv_file = run / "metrics.csv" if (run / "metrics.csv").is_file() else run / "training-metrics.csv"
    with open(csv_file, encoding="utf-8") as f:
        return float(list(csv.DictReader(f))[-1]["wall_s"])


def main() -> None:
    out = Path(sys.argv[1] if len(sys.argv) > 1 else "runs/ablation")
    print("| variant | ROI Tr 33 % | ROI Tr 67 % | ROI Tr 100 % (seed 0 / seed 1) | ROI RMSE 100 % | training wall s |")
    print("|---|---|---|---|---|---|")
    for name, label in VARIANTS.items():
        runs = [r for r in (out / name, out / f"{name}-seed1") if metrics(r) is not None]
        if not runs:
            continue
        rows = [metrics(r) or [] for r in runs]
        mean = [sum(col) / len(col) for col in zip(*rows, strict=True)]
        per_seed = " / ".join(f"{r[2]:.2f}" for r in rows)
        walls = " / ".join(f"{wall_s(r):.0f}" for r in runs)
        print(f"| {label} | {mean[0]:.1f} | {mean[1]:.2f} | **{mean[2]:.2f}** ({per_seed}) | {mean[3]:.3f} "
              f"| {walls} |")
    for planner in ("greedy", "cmaes"):
        row = metrics(out / "baselines", planner)
        if row is not None:
            print(f"| *{planner} (reference, not trained)* | {row[0]:.1f} | {row[1]:.2f} | {row[2]:.2f} "
                  f"| {row[3]:.3f} | — |")


if __name__ == "__main__":
    main()
