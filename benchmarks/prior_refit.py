"""The onboard refit of the prior (``problem.gp.fit``) against the fixed prior, on fields of another length scale.

The configured prior is the calibrated one of ``companion evaluate`` (ML-II on ``--draws`` random fields,
:func:`planning.evaluation.calibrated_prior`). The ground truths are exact draws of a Matérn-3/2 GP with the
configured ``σ²`` and ``μ₀`` but ``s · ℓ`` for each ``s`` in ``--scales`` (0.5 and 2: the prior's length scale is
twice / half the truth's), min-max normalised to [0, 1] like every field of the product (an affine map per field:
the length scale stays, the ROI ``x ≥ 0.4`` is never empty); and, as the control where the prior is right, the
random fields it was calibrated on (``s = field``, fresh draws). Each planner flies every field twice, with the
prior fixed and with the refit (the evaluation harness applies :class:`mapping.PriorRefit` after every image),
with the same noise and planner seeds: the pairs differ only by the refit. Planning time is not charged (a
constant clock), so load on the machine cannot change a decision; the refit's own wall-clock is reported, never
charged.

Per scale and planner: final (100 % of the budget) ROI uncertainty, ROI RMSE, ROI mean log loss and whole-map
RMSE with the prior fixed and refitted (mean ± standard error over the repetitions), the paired difference
``refit − fixed`` (mean ± standard error, median, and repetitions where the refit is lower), the length scale
and variance the missions ended with, and the median fit time; the JSON has every repetition's values.

Run: ``.venv/bin/python benchmarks/prior_refit.py [--planners greedy] [--settings JSON] [--repetitions 10]
[--seed 11] [--scales 0.5,field,2] [--budget-s 150] [--json OUT]``.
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

from mapping import GPParams, RefitConfig, gaussian_random_field, normalise, prior_covariance
from planning.evaluation import CALIBRATION_STREAM, EvaluationSettings, calibrated_prior, compare
from planning.planner import make_planner
from planning.problem import GPConfig, PlanningProblem, preset

METRICS = ("roi_trace", "roi_rmse", "roi_mll", "rmse")


def gp_fields(problem: PlanningProblem, params: GPParams, count: int, seed: int) -> np.ndarray:
    """``[count, rows, cols]`` exact draws of the GP prior ``params``, each min-max normalised to [0, 1]."""
    g = problem.grid
    chol = np.linalg.cholesky(prior_covariance(g, params) + 1e-10 * params.variance * np.eye(g.n_cells))
    rng = np.random.default_rng(seed)
    return np.array([normalise(params.mean + chol @ rng.standard_normal(g.n_cells)).reshape(g.rows, g.cols)
                     for _ in range(count)])


def source_fields(problem: PlanningProblem, settings: EvaluationSettings, count: int, seed: int) -> np.ndarray:
    """``[count, rows, cols]`` fresh random fields of the calibration's source (not the ones it was fitted to)."""
    rng = np.random.default_rng(np.random.SeedSequence([CALIBRATION_STREAM, seed, 1]))
    return np.array([gaussian_random_field(problem.grid, rng, settings.field_alpha) for _ in range(count)])


def finals(comparison: Any, planner: str, metric: str) -> list[float]:
    budget = np.array([comparison.problem.config.budget_s])
    return [float(m.curve(metric, budget)[0]) for m in sorted(comparison.of(planner), key=lambda m: m.repetition)]


def mean_se(values: list[float]) -> tuple[float, float]:
    return statistics.mean(values), statistics.stdev(values) / len(values) ** 0.5 if len(values) > 1 else float("nan")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--planners", default="greedy")
    parser.add_argument("--settings", default="{}",
                        help='JSON: planner name → its settings, e.g. \'{"alphazero": {"follow_refit": true}}\'')
    parser.add_argument("--repetitions", type=int, default=10)
    parser.add_argument("--seed", type=int, default=11)
    parser.add_argument("--scales", default="0.5,field,2",
                        help="true length scale over the configured one, per case; 'field': the calibration's source")
    parser.add_argument("--budget-s", type=float, default=150.0)
    parser.add_argument("--draws", type=int, default=32, help="random fields the configured prior is fitted to")
    parser.add_argument("--json")
    args = parser.parse_args()
    scales = [s.strip() for s in args.scales.split(",") if s.strip()]
    names = [n.strip() for n in args.planners.split(",") if n.strip()]
    settings_of = json.loads(args.settings)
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
        problems = {mode: PlanningProblem(dataclasses.replace(base, gp=GPConfig(
            configured.variance, configured.lengthscale_m, configured.mean, fit))) for mode, fit in
            (("fixed", None), ("refit", refit_config))}
        if scale == "field":
            fields = source_fields(problems["fixed"], settings, args.repetitions, args.seed)
            label = "the calibration's own random fields (the prior fits)"
        else:
            truth = dataclasses.replace(configured, lengthscale_m=float(scale) * configured.lengthscale_m)
            fields = gp_fields(problems["fixed"], truth, args.repetitions, args.seed * 1000 + k)
            label = f"true ℓ = {scale} × configured = {truth.lengthscale_m:.3g} m"
        runs = {mode: compare(p, [make_planner(n, p, settings_of.get(n)) for n in names], args.seed,
                              args.repetitions, settings, lambda: 0.0, fields) for mode, p in problems.items()}
        for name in names:
            row: dict[str, Any] = {"scale": scale, "planner": name,
                                   "field_variance": float(np.mean([f.var() for f in fields]))}
            for metric in METRICS:
                fixed, refit = finals(runs["fixed"], name, metric), finals(runs["refit"], name, metric)
                d = [b - a for a, b in zip(fixed, refit, strict=True)]
                row[metric] = {"fixed": mean_se(fixed), "refit": mean_se(refit), "difference": mean_se(d),
                               "difference_median": statistics.median(d), "refit_lower": sum(x < 0 for x in d),
                               "per_repetition": {"fixed": fixed, "refit": refit}}
            missions = runs["refit"].of(name)
            ends = [m.refits[-1].prior for m in missions if m.refits]
            fits = [r.fit_s for m in missions for r in m.refits]
            row["refits_per_mission"] = sum(len(m.refits) for m in missions) / len(missions)
            row["final_lengthscale_m"] = mean_se([p.lengthscale_m for p in ends])
            row["final_variance"] = mean_se([p.variance for p in ends])
            row["images"] = {mode: statistics.mean(m.waypoints for m in runs[mode].of(name)) for mode in runs}
            row["fit_ms_p50"] = 1000.0 * statistics.median(fits) if fits else None
            rows.append(row)
            print(f"\n{label}, {name}: field variance {row['field_variance']:.3g}; {row['refits_per_mission']:.1f} "
                  f"refits per mission ending at ℓ {row['final_lengthscale_m'][0]:.3g} ± "
                  f"{row['final_lengthscale_m'][1]:.2g} m, σ² {row['final_variance'][0]:.3g} ± "
                  f"{row['final_variance'][1]:.2g}; fit p50 {row['fit_ms_p50']:.0f} ms; images "
                  f"{row['images']['fixed']:.1f} / {row['images']['refit']:.1f}")
            print(f"  {'metric':9} {'fixed':>17} {'refit':>17} {'refit − fixed':>19} {'median':>8} {'refit lower':>11}")
            for metric in METRICS:
                r = row[metric]
                print(f"  {metric:9} {r['fixed'][0]:9.4f} ± {r['fixed'][1]:5.4f} {r['refit'][0]:9.4f} ± "
                      f"{r['refit'][1]:5.4f} {r['difference'][0]:+11.4f} ± {r['difference'][1]:5.4f} "
                      f"{r['difference_median']:+8.4f} {r['refit_lower']:>7}/{args.repetitions}")
    wall = time.perf_counter() - t0
    print(f"\nwall {wall:.0f} s")
    if args.json:
        with open(args.json, "w", encoding="utf-8") as f:
            json.dump({"configured": dataclasses.asdict(configured), "refit": dataclasses.asdict(refit_config),
                       "seed": args.seed, "repetitions": args.repetitions, "budget_s": args.budget_s,
                       "draws": args.draws, "settings": settings_of, "rows": rows, "wall_s": round(wall, 1)},
                      f, indent=2)


if __name__ == "__main__":
    main()
