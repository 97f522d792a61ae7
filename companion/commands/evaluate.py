"""``companion evaluate``: compare planners in paired simulated missions and write the results.

    companion evaluate --preset benchmark --planners random,lawnmower,greedy,cmaes,mcts \\
        --repetitions 10 --seed 1 --out DIR [--config FILE] [--field FILE] [--prior calibrated|paper|config]
        [--backend local|ray] [--address ADDR] [--workers N]

``--prior`` (the map's GP prior, the same for every planner): ``calibrated`` (default) fits σ², ℓ and the mean
by ML-II to the field source (``--prior-draws`` random fields from their own seed stream, or the ``--field``
raster; :func:`planning.evaluation.calibrated_prior`); ``paper`` is the paper's σ² 1.82, ℓ 3.67 m, mean 0.5;
``config`` keeps ``problem.gp`` of the preset and ``--config``. ``problem.gp.fit`` (the onboard refit) applies
with any of them.

Writes to ``DIR``: ``summary.json`` (per planner: ``roi_trace`` and ``roi_rmse`` at ``33``/``67``/``100`` %
of the budget as mean and std, initial values, ``replan_ms_p50``/``replan_ms_p95``, ``waypoints``, and the
run's settings), ``runs.csv`` (one row per planner, repetition and measurement), and the figures
``metrics.png``, ``runtime.png``, ``paths.png``.

``--config FILE`` (YAML) may hold three sections, each optional::

    problem:     {budget_s: 120, grid: {rows: 20}}   # changes to the preset (planning.problem.ProblemConfig)
    planners:    {mcts: {simulations: 50}}           # settings per planner (each planner's Config)
    evaluation:  {field_alpha: 2.5}                  # planning.evaluation.EvaluationSettings
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import platform
import sys
import time
from pathlib import Path
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from mapping.grid import FloatArray
    from planning.evaluation import EvaluationSettings
    from planning.problem import ProblemConfig

from companion.commands.train import add_backend_arguments, backend_problem

DEFAULT_PLANNERS = "random,lawnmower,greedy,cmaes,mcts"
_SECTIONS = ("problem", "planners", "evaluation")
PRIORS = ("calibrated", "paper", "config")
"""Accepted ``--prior`` values."""
PRIOR_DRAWS = 32
"""Random fields the calibrated prior is fitted to by default."""
_PRIOR_KEYS = ("variance", "lengthscale_m", "mean")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--preset", default="benchmark", help="problem preset: ablation or benchmark (default)")
    parser.add_argument("--planners", default=DEFAULT_PLANNERS,
                        help=f"comma-separated planner names (default {DEFAULT_PLANNERS})")
    parser.add_argument("--repetitions", type=int, default=10, help="paired repetitions (default 10)")
    parser.add_argument("--seed", type=int, default=1, help="seed of the repetitions (default 1)")
    parser.add_argument("--out", required=True, type=Path, help="directory for summary.json, runs.csv, PNGs")
    parser.add_argument("--config", type=Path, help="YAML with problem / planners / evaluation sections")
    parser.add_argument("--field", type=Path,
                        help="ground-truth raster (.npy, grayscale .png, GeoTIFF) instead of random fields")
    parser.add_argument("--prior", default="calibrated",
                        help="GP prior of the map: calibrated (ML-II fit to the field source, default), paper "
                             "(σ² 1.82, ℓ 3.67 m) or config (problem.gp as configured)")
    parser.add_argument("--prior-draws", type=int, default=PRIOR_DRAWS,
                        help=f"random fields the calibrated prior is fitted to (default {PRIOR_DRAWS})")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar on stderr")
    parser.add_argument("--workers", type=int,
                        help="missions flown at once (default 1, here, one after the other; more workers charge "
                             "planning times measured on a busier machine)")
    add_backend_arguments(parser)


def _fail(message: str) -> int:
    print(f"companion evaluate: {message}", file=sys.stderr)
    return 2


def _read_config(path: Path | None) -> dict[str, Any]:
    if path is None:
        return {}
    import yaml

    try:
        data = yaml.safe_load(path.read_text(encoding="utf-8"))
    except OSError as exc:
        raise ValueError(f"config file {path}: cannot be read ({exc.strerror})") from None
    except yaml.YAMLError as exc:
        raise ValueError(f"config file {path}: not valid YAML ({str(exc).splitlines()[0]})") from None
    if data is None:
        return {}
    if not isinstance(data, dict):
        raise ValueError(f"config file {path}: must be a mapping with keys {', '.join(_SECTIONS)}")
    unknown = sorted(set(data) - set(_SECTIONS))
    if unknown:
        raise ValueError(f"config: {unknown[0]} is not a known key; accepted: {', '.join(_SECTIONS)}")
    return data


def run(args: argparse.Namespace) -> int:
    from planning.backends import BackendError, make_executor
    from planning.config import ConfigError, from_mapping, replace_from_mapping, to_mapping
    from planning.evaluation import EvaluationSettings, compare, runs_table
    from planning.planner import make_planner
    from planning.problem import PlanningProblem, preset

    if args.repetitions < 1:
        return _fail(f"--repetitions must be ≥ 1, got {args.repetitions}")
    if (why := backend_problem(args)) is not None:
        return _fail(why)
    if args.prior not in PRIORS:
        return _fail(f"--prior must be one of {', '.join(PRIORS)}, got {args.prior!r}")
    if args.prior_draws < 1:
        return _fail(f"--prior-draws must be ≥ 1, got {args.prior_draws}")
    names = [n.strip() for n in args.planners.split(",") if n.strip()]
    if not names:
        return _fail("--planners needs at least one planner name")
    if len(set(names)) != len(names):
        return _fail(f"--planners names a planner twice: {args.planners}")
    try:
        data = _read_config(args.config)
        problem_config = replace_from_mapping(preset(args.preset), data.get("problem"), path="problem")
        settings = from_mapping(EvaluationSettings, data.get("evaluation"), path="evaluation")
        planner_settings = data.get("planners") or {}
        if not isinstance(planner_settings, dict):
            raise ConfigError("planners", f"must be a mapping of planner name to settings, got {planner_settings!r}")
        unused = sorted(set(planner_settings) - set(names))
        if unused:
            raise ConfigError(f"planners.{unused[0]}", f"configures a planner not in --planners ({args.planners})")
        field_values = None
        if args.field is not None:
            from mapping import load_raster

            field_values = load_raster(args.field, problem_config.grid)
        problem_config, prior = _prior(args, problem_config, (data.get("problem") or {}).get("gp"), settings,
                                       field_values)
        problem = PlanningProblem(problem_config)
        planners = [make_planner(n, problem, planner_settings.get(n)) for n in names]
    except ConfigError as exc:
        return _fail(str(exc).replace("config: planner.", "config: planners.", 1))
    except ValueError as exc:
        return _fail(str(exc))

    out: Path = args.out
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        return _fail(f"--out {out}: cannot create the directory ({exc.strerror})")

    from tqdm import tqdm

    started = time.time()
    with tqdm(total=args.repetitions * len(planners), desc="missions", unit="mission", file=sys.stderr,
              disable=args.no_progress, dynamic_ncols=True) as bar:
        def progress(mission: Any) -> None:
            bar.set_postfix_str(f"{mission.planner} rep {mission.repetition}: {mission.waypoints} images, "
                                f"ROI Tr {mission.steps[-1].metrics.roi_trace:.1f}")
            bar.update(1)

        # One local worker flies here, as before; anything else through planning.backends.
        executor = None
        if args.backend == "ray" or (args.workers or 1) > 1:
            try:
                executor = make_executor(args.backend, args.workers, args.address)
            except BackendError as exc:
                return _fail(str(exc))
        try:
            comparison = compare(problem, planners, args.seed, args.repetitions, settings, time.perf_counter,
                                 field_values, progress, executor,
                                 None if executor is not None else ProcessPeakMemory.if_available())
        finally:
            if executor is not None:
                executor.close()

    summary = {
        "planners": comparison.summary(),
        "settings": {
            "preset": args.preset,
            "planners": names,
            "repetitions": args.repetitions,
            "seed": args.seed,
            "field": str(args.field) if args.field is not None else "gaussian_random_field",
            "prior": prior,
            "config_file": str(args.config) if args.config is not None else None,
            "problem": to_mapping(problem_config),
            "planner_settings": {p.name: to_mapping(p.config) for p in planners},  # type: ignore[attr-defined]
            "evaluation": to_mapping(settings),
            "readouts": {"33": "1/3 of budget_s", "67": "2/3 of budget_s", "100": "budget_s"},
            "wall_clock_s": round(time.time() - started, 1),
            "backend": args.backend,
            "workers": executor.workers if executor is not None else 1,
            "python": platform.python_version(),
            "machine": platform.machine(),
        },
    }
    (out / "summary.json").write_text(json.dumps(_json_safe(summary), indent=2, allow_nan=False) + "\n",
                                      encoding="utf-8")
    header, rows = runs_table(comparison)
    with (out / "runs.csv").open("w", newline="", encoding="utf-8") as f:
        writer = csv.writer(f)
        writer.writerow(header)
        writer.writerows(rows)

    from planning.figures import metric_curves, path_figure, runtime_figure

    source = f"field {args.field.name}" if args.field is not None else "random fields"
    title = (f"{args.preset}: {problem.grid.rows}×{problem.grid.cols} cells at {problem.grid.resolution_m:g} m, "
             f"budget {problem.config.budget_s:g} s, {args.repetitions} paired repetition(s), {source}, "
             f"{prior['kind']} prior (σ² {prior['variance']:.3g}, ℓ {prior['lengthscale_m']:.3g} m), mean ± std")
    for name, fig in (("metrics.png", metric_curves(comparison, title)), ("runtime.png", runtime_figure(comparison)),
                      ("paths.png", path_figure(comparison, 0))):
        fig.savefig(out / name, dpi=130, bbox_inches="tight")
    fit = prior.get("fit")
    print(f"prior: {prior['kind']}, σ² {prior['variance']:.4g}, ℓ {prior['lengthscale_m']:.4g} m, mean "
          f"{prior['mean']:.4g}" + (f" (ML-II on {fit['draws']} field(s) × {fit['cells']} cells)" if fit else ""))
    _print_table(summary["planners"])
    print(f"wrote {out}/summary.json, runs.csv, metrics.png, runtime.png, paths.png")
    return 0


def _prior(args: argparse.Namespace, problem_config: ProblemConfig, configured_gp: Any,
           settings: EvaluationSettings, field_values: FloatArray | None) -> tuple[ProblemConfig, dict[str, Any]]:
    """The problem with the ``--prior`` chosen, and how the summary describes that prior."""
    import dataclasses

    from planning.evaluation import calibrated_prior
    from planning.problem import GPConfig, PlanningProblem

    gp = problem_config.gp
    if args.prior == "config":
        return problem_config, {"kind": "config", "variance": gp.variance, "lengthscale_m": gp.lengthscale_m,
                                "mean": gp.mean}
    clash = sorted(set(_PRIOR_KEYS) & set(configured_gp or {})) if isinstance(configured_gp, dict) else []
    if clash:
        raise ValueError(f"--prior {args.prior} replaces problem.gp.{clash[0]} of --config {args.config}; "
                         f"use --prior config to fly the configured prior")
    if args.prior == "paper":
        paper = GPConfig(fit=gp.fit)
        return dataclasses.replace(problem_config, gp=paper), {
            "kind": "paper", "variance": paper.variance, "lengthscale_m": paper.lengthscale_m, "mean": paper.mean}
    fit = calibrated_prior(PlanningProblem(problem_config), settings, args.seed, args.prior_draws, field_values)
    draws = 1 if field_values is not None else args.prior_draws
    calibrated = GPConfig(fit.variance, fit.lengthscale_m, fit.mean, gp.fit)
    return dataclasses.replace(problem_config, gp=calibrated), {
        "kind": "calibrated", "variance": fit.variance, "lengthscale_m": fit.lengthscale_m, "mean": fit.mean,
        "fit": {"method": "ML-II (type-II maximum likelihood), Matérn-3/2, exact cells, one mean",
                "source": str(args.field) if args.field is not None else "gaussian_random_field",
                "draws": draws, "cells": problem_config.grid.n_cells, "observations": fit.n_observations,
                "field_alpha": None if args.field is not None else settings.field_alpha,
                "seed": None if args.field is not None else args.seed,
                "log_marginal_likelihood": fit.log_marginal_likelihood}}


class ProcessPeakMemory:
    """This process's peak resident memory, Linux only: ``VmHWM`` of ``/proc/self/status``, restarted by
    writing 5 to ``/proc/self/clear_refs`` (:class:`planning.evaluation.PeakMemory`)."""

    @classmethod
    def if_available(cls) -> ProcessPeakMemory | None:
        probe = cls()
        try:
            probe.reset()
        except OSError:
            return None
        return probe if probe.peak_mb() is not None else None

    def reset(self) -> None:
        with open("/proc/self/clear_refs", "w", encoding="ascii") as f:
            f.write("5")

    def peak_mb(self) -> float | None:
        try:
            with open("/proc/self/status", encoding="ascii") as f:
                for line in f:
                    if line.startswith("VmHWM:"):
                        return int(line.split()[1]) / 1024.0
        except OSError:
            return None
        return None


def _json_safe(value: Any) -> Any:
    """Settings may hold ``inf`` (e.g. an unlimited radius); JSON has no infinity, so it is written as text."""
    if isinstance(value, float) and not math.isfinite(value):
        return str(value)
    if isinstance(value, dict):
        return {k: _json_safe(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_json_safe(v) for v in value]
    return value


def _print_table(planners: dict[str, Any]) -> None:
    def cell(entry: dict[str, Any]) -> str:
        return f"{entry['mean']:.3g} ± {entry['std']:.2g}"

    head = (f"{'planner':<10} {'ROI Tr 33%':>14} {'67%':>14} {'100%':>14} {'RMSE 100%':>16} {'p50 ms':>9} "
            f"{'wp':>6} {'peak MB':>8}")
    print(head)
    for name, e in planners.items():
        peak = f"{e['peak_rss_mb']:>8.0f}" if e.get("peak_rss_mb") is not None else f"{'-':>8}"
        print(f"{name:<10} {cell(e['roi_trace']['33']):>14} {cell(e['roi_trace']['67']):>14} "
              f"{cell(e['roi_trace']['100']):>14} {cell(e['roi_rmse']['100']):>16} "
              f"{e['replan_ms_p50']:>9.3g} {e['waypoints']:>6.1f} {peak}")
