"""The onboard refit of the prior (``problem.gp.fit``) against the fixed prior, on fields of another length scale.

The configured prior is the calibrated one of ``companion evaluate`` (ML-II on ``--draws`` random fields,
:func:`planning.evaluation.calibrated_prior`). The ground truths are exact draws of a Matérn-3/2 GP with the
configured ``σ²`` and ``μ₀`` but ``s · ℓ`` for each ``s`` in ``--scales`` (0.5 and 2: the prior's length scale is
twice / half the truth's; 1: the prior is right). Each planner flies every field twice, with the prior fixed and
with the refit (the evaluation harness applies :class:`mapping.PriorRefit` after every image), with the same
noise and planner seeds: the pairs differ only by the refit. Planning time is not charged (a constant clock), so
load on the machine cannot change a decision; the refit's own wall-clock is reported, never charged.

Per scale and planner: final (100 % of the budget) ROI uncertainty, ROI RMSE and ROI mean log loss with the
prior fixed and refitted (mean ± standard error over the repetitions), the paired difference ``refit − fixed``
(mean ± standard error, and repetitions where the refit is lower), the length scale and variance the missions
ended with, and the median fit time.

Run: ``.venv/bin/python benchmarks/prior_refit.py [--planners greedy] [--repetitions 10] [--seed 11]
[--scales 0.5,1,2] [--budget-s 150] [--json OUT]``.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import platform
import statistics
import time
from typing import Any

import _common  # noqa: F401, I001  (first: pins BLAS threads, un-shadows the mapping package)
import numpy as np

from mapping import GPParams, RefitConfig, prior_covariance
from planning.evaluation import EvaluationSettings, calibrated_prior, compare
from planning.planner import make_planner
from planning.problem import GPConfig, PlanningProblem, preset

METRICS = ("roi_trace", "roi_rmse", "roi_mll")


def gp_fields(problem: PlanningProblem, params: GPParams, count: int, seed: int) -> np.ndarray:
    """``[count, rows, cols]`` exact draws of the GP prior ``params`` (no clipping, no normalisation)."""
    g = problem.grid
    chol = np.linalg.cholesky(prior_covariance(g, params) + 1e-10 * params.variance * np.eye(g.n_cells))
    rng = np.random.default_rng(seed)
    return np.array([params.mean + chol @ rng.standard_normal(g.n_cells) for _ in range(count)]).reshape(
        count, g.rows, g.cols)


def finals(comparison: Any, planner: str, metric: str) -> list[float]:
    budget = np.array([comparison.problem.config.budget_s])
    return [float(m.curve(metric, budget)[0]) for m in sorted(comparison.of(planner), key=lambda m: m.repetition)]


def mean_se(values: list[float]) -> tuple[float, float]:
    return statistics.mean(values), statistics.stdev(values) / len(values) ** 0.5 if len(values) > 1 else float("nan")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--planners", default="greedy")
    parser.add_argument("--repetitions", type=int, default=10)
    parser.add_argument("--seed", type=int, default=11)
    parser.add_argument("--scales", default="0.5,1,2")
    parser.add_argument("--budget-s", type=float, default=150.0)
    parser.add_argument("--draws", type=int, default=32, help="random fields the configured prior is fitted to")
    parser.add_argument("--json")
    args = parser.parse_args()
    scales = [float(s) for s in args.scales.split(",")]
    names = [n.strip() for n in args.planners.split(",") if n.strip()]
    settings = EvaluationSettings(charge_planning_time=False)
    base = dataclasses.replace(preset("benchmark"), budget_s=args.budget_s)
    t0 = time.perf_counter()
    fit = calibrated_prior(PlanningProblem(base), settings, args.seed, args.draws)
    configured = GPParams(fit.variance, fit.lengthscale_m, fit.mean)
    refit_config = RefitConfig()
    print(f"preset benchmark, budget {args.budget_s:g} s, {args.repetitions} paired repetitions, seed {args.seed}; "
          f"planning time not charged; {platform.machine()}")
    print(f"configured prior (calibrated, {args.draws} random fields): σ² {configured.variance:.4g}, "
          f"ℓ {configured.lengthscale_m:.4g} m, μ₀ {configured.mean:.4g}; refit {dataclasses.asdict(refit_config)}")
    rows: list[dict[str, Any]] = []
    for k, scale in enumerate(scales):
        truth = dataclasses.replace(configured, lengthscale_m=scale * configured.lengthscale_m)
        runs = {}
        for mode, gp in (("fixed", GPConfig(configured.variance, configured.lengthscale_m, configured.mean)),
                         ("refit", GPConfig(configured.variance, configured.lengthscale_m, configured.mean,
                                            refit_config))):
            problem = PlanningProblem(dataclasses.replace(base, gp=gp))
            fields = gp_fields(problem, truth, args.repetitions, args.seed * 1000 + k)
            planners = [make_planner(n, problem, None) for n in names]
            runs[mode] = compare(problem, planners, args.seed, args.repetitions, settings, lambda: 0.0, fields)
        for name in names:
            row: dict[str, Any] = {"scale": scale, "true_lengthscale_m": truth.lengthscale_m, "planner": name}
            for metric in METRICS:
                fixed, refit = finals(runs["fixed"], name, metric), finals(runs["refit"], name, metric)
                d = [b - a for a, b in zip(fixed, refit, strict=True)]
                row[metric] = {"fixed": mean_se(fixed), "refit": mean_se(refit), "difference": mean_se(d),
                               "refit_lower": sum(x < 0 for x in d)}
            missions = runs["refit"].of(name)
            ends = [m.refits[-1].prior for m in missions if m.refits]
            fits = [r.fit_s for m in missions for r in m.refits]
            row["refits_per_mission"] = sum(len(m.refits) for m in missions) / len(missions)
            row["final_lengthscale_m"] = mean_se([p.lengthscale_m for p in ends])
            row["final_variance"] = mean_se([p.variance for p in ends])
            row["images"] = {mode: statistics.mean(m.waypoints for m in runs[mode].of(name)) for mode in runs}
            row["fit_ms_p50"] = 1000.0 * statistics.median(fits) if fits else None
            rows.append(row)
            print(f"\ntrue ℓ = {scale:g} × configured = {truth.lengthscale_m:.3g} m, {name}: "
                  f"{row['refits_per_mission']:.1f} refits per mission ending at ℓ {row['final_lengthscale_m'][0]:.3g}"
                  f" ± {row['final_lengthscale_m'][1]:.2g} m, σ² {row['final_variance'][0]:.3g} ± "
                  f"{row['final_variance'][1]:.2g}; fit p50 {row['fit_ms_p50']:.0f} ms; images "
                  f"{row['images']['fixed']:.1f} / {row['images']['refit']:.1f}")
            print(f"  {'metric':9} {'fixed':>17} {'refit':>17} {'refit − fixed':>19} {'refit lower':>11}")
            for metric in METRICS:
                r = row[metric]
                print(f"  {metric:9} {r['fixed'][0]:9.4f} ± {r['fixed'][1]:5.4f} {r['refit'][0]:9.4f} ± "
                      f"{r['refit'][1]:5.4f} {r['difference'][0]:+11.4f} ± {r['difference'][1]:5.4f} "
                      f"{r['refit_lower']:>7}/{args.repetitions}")
    wall = time.perf_counter() - t0
    print(f"\nwall {wall:.0f} s")
    if args.json:
        with open(args.json, "w", encoding="utf-8") as f:
            json.dump({"configured": dataclasses.asdict(configured), "refit": dataclasses.asdict(refit_config),
                       "seed": args.seed, "repetitions": args.repetitions, "budget_s": args.budget_s,
                       "draws": args.draws, "rows": rows, "wall_s": round(wall, 1)}, f, indent=2)


if __name__ == "__main__":
    main()
