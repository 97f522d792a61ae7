"""Where one replanning step of the learned planner goes, and whether a change keeps its plans.

Each run is a fresh Python process (BLAS, OpenMP and ONNX Runtime on one thread) that flies two missions of the
benchmark preset (random fields of seed 1, ``--cells`` a side, the budget of ``planner_scale.py``; the planning
time is not charged, so the states do not depend on the machine's speed), records every plan, then replans
every recorded state ``--rounds`` times, with timers around

- ``network``: the evaluator (ONNX Runtime), and the number of its calls and items per replan;
- ``greedy step``: the root's greedy choice (``greedy_prior``: every valid image's gain);
- ``encode``: the input planes of a node; ``predict``: a child's predicted covariance (``PredictedCovariance.after``);
- ``rest``: everything else in ``plan()`` (selection, backup, node bookkeeping, the principal variation).

``--gp VARIANCE,LENGTHSCALE_M,MEAN`` flies and replans on that prior instead of the preset's (the paper's).

``--ref REV`` runs the same on git revision ``REV`` in a temporary worktree, alternating ``--pairs`` runs of
each (so a machine whose speed drifts slows both alike), checks that both give the same plans on every state,
and prints the median of the per-pair ratios of the replan p50. Run:
``python benchmarks/replan_breakdown.py [--ref REV] [--cells 15] [--pairs 6] [--rounds 2] [--gp V,L,M]``.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path
from typing import Any

import _common  # noqa: F401  (first: pins BLAS threads)

REPO = Path(__file__).resolve().parents[1]
BUDGETS = {15: 150.0, 25: 300.0, 40: 600.0}

# Runs in the child process against either code version; the timers wrap what exists in that version.
CHILD = r"""
import json, sys, time
from collections import defaultdict
from dataclasses import replace
import numpy as np
from mapping import update
from mapping.gp import GPParams
from mapping.grid import Grid
from planning.evaluation import EvaluationSettings, repetitions
from planning.planner import make_planner
from planning.problem import PlanningProblem, preset
import planning.prediction as prediction

args = json.loads(sys.argv[1])
base = preset("benchmark")
gp = GPParams(*args["gp"]) if args["gp"] else base.gp
problem = PlanningProblem(replace(base, grid=Grid(args["cells"], args["cells"], 2.5), budget_s=args["budget_s"], gp=gp))
planner = make_planner("alphazero", problem)
search = planner.search
rng = np.random.default_rng(0)
plans, states = [], []
for rep in repetitions(problem, 1, 2, EvaluationSettings()):
    truth, state = rep.truth.ravel(), problem.initial_state()
    while True:
        plan = planner.plan(state, rng)
        if not plan.waypoints_m:
            break
        plans.append(np.asarray(plan.waypoints_m).round(9).tolist())
        target = plan.waypoints_m[0]
        cost = float(problem.cost_s(state.position_m, np.asarray(target)))
        if cost > state.budget_s:
            break
        model = problem.measurement_model(target)
        states.append(state)
        state = state.advanced(update(state.belief, model, model.simulate(truth, rng)), target, cost)

spent, calls = defaultdict(float), defaultdict(int)
def timed(owner, name, label):
    inner = getattr(owner, name)
    def wrapper(*a, **k):
        t0 = time.perf_counter()
        try:
            return inner(*a, **k)
        finally:
            spent[label] += time.perf_counter() - t0
            calls[label] += 1
    setattr(owner, name, wrapper)
evaluator = search.evaluator
items = [0]
def counted(batch):
    items[0] += len(batch)
    return evaluator(batch)
search.evaluator = counted
timed(search, "evaluator", "network")
timed(search, "_greedy_slot", "greedy step")
timed(search.encoder, "encode", "encode")
after = prediction.PredictedCovariance.after
def predicted(self, *a, **k):
    t0 = time.perf_counter()
    try:
        return after(self, *a, **k)
    finally:
        spent["predict"] += time.perf_counter() - t0
prediction.PredictedCovariance.after = predicted
walls = []
for _ in range(args["rounds"]):
    for state in states:
        t0 = time.perf_counter()
        planner.plan(state, rng)
        walls.append(time.perf_counter() - t0)
n = len(walls)
parts = {k: v / n * 1e3 for k, v in spent.items()}
parts["rest"] = sum(walls) / n * 1e3 - sum(parts.values())
print(json.dumps({"plans": plans, "p50_ms": float(np.median(walls) * 1e3), "mean_ms": float(np.mean(walls) * 1e3),
                  "parts_ms": parts, "network_calls": calls["network"] / n, "network_items": items[0] / n,
                  "states": len(states)}))
"""


def run(tree: Path, cells: int, rounds: int, gp: list[float] | None = None) -> dict[str, Any]:
    env = {**os.environ, "PYTHONPATH": str(tree), "OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1",
           "MKL_NUM_THREADS": "1"}
    payload = json.dumps({"cells": cells, "budget_s": BUDGETS[cells], "rounds": rounds, "gp": gp})
    done = subprocess.run([sys.executable, "-c", CHILD, payload], env=env, cwd=tree, capture_output=True, text=True,
                          check=False)
    if done.returncode != 0:
        raise SystemExit(f"replan_breakdown: the run in {tree} failed:\n{done.stderr[-2000:]}")
    return json.loads(done.stdout.strip().splitlines()[-1])


def describe(label: str, runs: list[dict[str, Any]]) -> None:
    p50 = [float(r["p50_ms"]) for r in runs]
    parts = {k: statistics.median(float(r["parts_ms"][k]) for r in runs) for k in runs[0]["parts_ms"]}
    text = ", ".join(f"{k} {v:.2f}" for k, v in sorted(parts.items(), key=lambda kv: -kv[1]))
    print(f"{label}: replan p50 {statistics.median(p50):.2f} ms (runs: {' / '.join(f'{x:.1f}' for x in p50)}); "
          f"per replan, ms (medians over runs): {text}; network {runs[0]['network_calls']:.2f} calls, "
          f"{runs[0]['network_items']:.2f} items; {runs[0]['states']} states")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--ref", help="git revision to compare with (its plans must be this tree's)")
    parser.add_argument("--cells", type=int, default=15, choices=sorted(BUDGETS))
    parser.add_argument("--pairs", type=int, default=6, help="runs of each version (default 6)")
    parser.add_argument("--rounds", type=int, default=2, help="replans of every state per run (default 2)")
    parser.add_argument("--gp", metavar="VARIANCE,LENGTHSCALE_M,MEAN",
                        help="the prior instead of the preset's (the paper's 1.82, 3.67, 0.5), e.g. the calibrated "
                             "prior of the grid's random fields: 0.1524,19.01,0.5222")
    args = parser.parse_args()
    gp = None
    if args.gp:
        try:
            gp = [float(x) for x in args.gp.split(",")]
        except ValueError:
            gp = []
        if len(gp) != 3 or gp[0] <= 0 or gp[1] <= 0:
            parser.error(f"--gp {args.gp!r}: give three numbers VARIANCE,LENGTHSCALE_M,MEAN with a positive "
                         "variance and length scale")
    with tempfile.TemporaryDirectory() as scratch:
        ref_tree = None
        if args.ref:
            ref_tree = Path(scratch) / "ref"
            subprocess.run(["git", "-C", str(REPO), "worktree", "add", "--detach", "-q", str(ref_tree), args.ref],
                           check=True)
        try:
            this, ref = [], []
            for _ in range(args.pairs):
                if ref_tree is not None:
                    ref.append(run(ref_tree, args.cells, args.rounds, gp))
                this.append(run(REPO, args.cells, args.rounds, gp))
        finally:
            if ref_tree is not None:
                subprocess.run(["git", "-C", str(REPO), "worktree", "remove", "--force", str(ref_tree)], check=False)
    prior = f"prior σ² {gp[0]:g}, ℓ {gp[1]:g} m, mean {gp[2]:g}" if gp else "the preset's prior"
    print(f"{args.cells}×{args.cells} cells, budget {BUDGETS[args.cells]:g} s, {prior}; load average at the end "
          f"{os.getloadavg()[0]:.1f}")
    describe("this", this)
    if ref:
        describe(f"ref {args.ref}", ref)
        same = all(r["plans"] == this[0]["plans"] for r in this + ref)
        ratios = [float(t["p50_ms"]) / float(r["p50_ms"]) for t, r in zip(this, ref, strict=True)]
        print(f"plans on every state the same in both: {'yes' if same else 'NO'}; replan p50 this/ref: median "
              f"{statistics.median(ratios):.3f} (pairs: {' '.join(f'{x:.2f}' for x in ratios)})")


if __name__ == "__main__":
    main()
