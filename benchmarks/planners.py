"""Replanning time per planner at a preset (default: benchmark), one core, BLAS/OMP threads pinned to 1.

    .venv/bin/python benchmarks/planners.py [--preset benchmark] [--planners ...] [--states 8] [--repeats 3]
                                            [--profile] [--json PATH]

States: the mission states a greedy planner passes through on one random field (every few measurements from
the start to the end of the budget), so every planner is timed on the same realistic beliefs, positions and
remaining budgets. Each (planner, state) is planned ``--repeats`` times with a fresh seed; the table reports the
median, p95 and min over all of them. ``--profile`` adds, for the search planners, where the time goes
(cProfile, grouped by what the code is doing), and a micro-benchmark of one 5-step path evaluation with the
low-rank prediction of :mod:`planning.prediction` against chaining :func:`mapping.predict_covariance`.
"""

from __future__ import annotations

import argparse
import cProfile
import json
import os
import platform
import pstats
import time
from typing import Any

import _common  # noqa: F401, I001  (first: pins BLAS threads, un-shadows the mapping package)
import numpy as np
from _common import median_ms

from mapping import gaussian_random_field, predict_covariance, trace_reduction, update
from planning.planner import make_planner
from planning.prediction import PredictedCovariance
from planning.problem import PlanningProblem, PlanningState

# Groups of project functions; library time (numpy, LAPACK, builtins) goes to the project function calling it.
_GROUPS = {
    "covariance prediction + trace reduction (planning/prediction.py, mapping/kalman.py)": (
        "planning/prediction.py:", "mapping/kalman.py:"),
    "measurement models H, R (sensor, footprint cache)": (
        "mapping/sensor.py:", "problem.py:measurement_model", "problem.py:action_model"),
    "CMA-ES internals (cma package: sampling, adaptation, bound handling)": ("site-packages/cma/",),
    "valid actions, flight costs, rewards, ROI": (
        "problem.py:", "mapping/metrics.py:"),
    "search loop itself (tree, objective bookkeeping)": (
        "baselines/mcts.py:", "baselines/cmaes.py:", "baselines/simple.py:"),
}
_OTHER = "other"


def mission_states(problem: PlanningProblem, count: int, seed: int) -> list[PlanningState]:
    """``count`` states along a greedy mission on one random field (noise-free planning time)."""
    rng = np.random.default_rng(seed)
    truth = gaussian_random_field(problem.grid, rng).ravel()
    greedy = make_planner("greedy", problem)
    state = problem.initial_state()
    trajectory = [state]
    while True:
        plan = greedy.plan(state, rng)
        if plan.done:
            break
        target = plan.waypoints_m[0]
        model = problem.measurement_model(target)
        belief = update(state.belief, model, model.simulate(truth, rng))
        state = state.advanced(belief, target, float(problem.cost_s(state.position_m, np.asarray(target))))
        trajectory.append(state)
    picks = np.unique(np.linspace(0, len(trajectory) - 2, count).round().astype(int))
    return [trajectory[i] for i in picks]


def time_planner(problem: PlanningProblem, name: str, states: list[PlanningState], repeats: int) -> dict[str, Any]:
    planner = make_planner(name, problem)
    planner.plan(states[0], np.random.default_rng(0))  # warm caches and imports, not timed
    times = []
    for i, state in enumerate(states):
        for r in range(repeats):
            rng = np.random.default_rng(1000 * i + r)
            t0 = time.perf_counter()
            planner.plan(state, rng)
            times.append(time.perf_counter() - t0)
    ms = np.array(times) * 1000.0
    return {"planner": name, "calls": len(ms), "median_ms": float(np.median(ms)),
            "p95_ms": float(np.percentile(ms, 95)), "min_ms": float(ms.min())}


def profile_planner(problem: PlanningProblem, name: str, states: list[PlanningState]) -> dict[str, float]:
    """Share of the planning time per group of :data:`_GROUPS`."""
    planner = make_planner(name, problem)
    planner.plan(states[0], np.random.default_rng(0))
    prof = cProfile.Profile()
    prof.enable()
    for i, state in enumerate(states):
        planner.plan(state, np.random.default_rng(i))
    prof.disable()
    raw = pstats.Stats(prof).stats  # type: ignore[attr-defined]

    def group_of(key: tuple[str, int, str]) -> str | None:
        name = f"{key[0]}:{key[2]}"
        return next((g for g, pats in _GROUPS.items() if any(p in name for p in pats)), None)

    def attribute(key: tuple[str, int, str], seconds: float, depth: int, totals: dict[str, float]) -> None:
        group = group_of(key)
        callers = raw[key][4]
        if group is not None or depth > 8 or not callers:
            totals[group or _OTHER] += seconds
            return
        weight = sum(c[3] for c in callers.values()) or float(len(callers))
        for caller, c in callers.items():
            share = (c[3] / weight) if weight else 1.0 / len(callers)
            attribute(caller, seconds * share, depth + 1, totals)

    totals: dict[str, float] = {g: 0.0 for g in (*_GROUPS, _OTHER)}
    for key, (_cc, _nc, tottime, _ct, _callers) in raw.items():
        attribute(key, tottime, 0, totals)
    whole = sum(totals.values())
    return {g: t / whole for g, t in totals.items()}


def path_evaluation_micro(problem: PlanningProblem, state: PlanningState) -> dict[str, float]:
    """One 5-step path evaluation (4 predictions + 1 trace reduction), low-rank vs dense, in ms."""
    actions = problem.valid_actions(state)[:: max(1, len(problem.valid_actions(state)) // 5)][:5]
    models = [problem.action_model(int(a)) for a in actions]
    roi = problem.roi(state.belief)
    def low_rank() -> None:
        pc = PredictedCovariance(state.belief.cov)
        for m in models[:-1]:
            pc, _ = pc.after(m, roi)
        pc.gain(models[-1], roi)

    def dense() -> None:
        cov = state.belief.cov
        for m in models[:-1]:
            cov = predict_covariance(cov, m)
        trace_reduction(cov, models[-1], roi)

    return {"low_rank_ms": median_ms(low_rank), "dense_ms": median_ms(dense)}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--preset", default="benchmark")
    parser.add_argument("--planners", default="random,lawnmower,greedy,cmaes,mcts")
    parser.add_argument("--states", type=int, default=8, help="mission states timed per planner")
    parser.add_argument("--repeats", type=int, default=3, help="seeds per state")
    parser.add_argument("--seed", type=int, default=1)
    parser.add_argument("--profile", action="store_true", help="where the time goes, for cmaes and mcts")
    parser.add_argument("--json", help="also write the results to this JSON file")
    args = parser.parse_args()

    problem = PlanningProblem.from_preset(args.preset)
    states = mission_states(problem, args.states, args.seed)
    names = [n.strip() for n in args.planners.split(",") if n.strip()]
    rows = [time_planner(problem, n, states, args.repeats) for n in names]
    print(f"preset {args.preset}: {problem.grid.rows}×{problem.grid.cols} cells, {problem.lattice.size} actions; "
          f"{len(states)} mission states × {args.repeats} seeds; BLAS threads "
          f"{os.environ.get('OPENBLAS_NUM_THREADS')}; {platform.processor() or platform.machine()}")
    print(f"{'planner':<10} {'calls':>6} {'median ms':>10} {'p95 ms':>10} {'min ms':>10}")
    for r in rows:
        print(f"{r['planner']:<10} {r['calls']:>6} {r['median_ms']:>10.2f} {r['p95_ms']:>10.2f} {r['min_ms']:>10.2f}")
    result: dict[str, Any] = {"preset": args.preset, "states": len(states), "repeats": args.repeats, "rows": rows}
    if args.profile:
        result["profile"] = {}
        for name in (n for n in ("cmaes", "mcts") if n in names):
            shares = profile_planner(problem, name, states)
            result["profile"][name] = shares
            print(f"\nwhere {name}'s time goes (cProfile, own time):")
            for group, share in sorted(shares.items(), key=lambda kv: -kv[1]):
                print(f"  {share * 100:5.1f} %  {group}")
        micro = path_evaluation_micro(problem, states[len(states) // 2])
        result["path_evaluation"] = micro
        print(f"\none 5-step path evaluation: low-rank {micro['low_rank_ms']:.3f} ms, "
              f"dense predict_covariance chain {micro['dense_ms']:.3f} ms")
    if args.json:
        with open(args.json, "w", encoding="utf-8") as f:
            json.dump(result, f, indent=2)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
