"""``companion retrain`` at work: read mission logs, make worlds, fine-tune, compare, decide, report.

The numerics live in :mod:`planning.alphazero.logworlds`; this module reads the logs (checking that they are
mission logs of this format version and of one map geometry), runs self-play in worker processes or on Ray
(:mod:`planning.backends`), writes the
candidate model, flies the paired before/after comparison on the held-out worlds, keeps the new model only
when it is not worse (or when forced), and writes ``report.json`` and ``report.png``.
"""

from __future__ import annotations

import hashlib
import math
import os
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
from matplotlib.figure import Figure
from tqdm import tqdm

from companion.missionlog import VERSION, LogError, MissionLog, read_log
from companion.replay import mission_dirs, problem_of
from mapping import GPParams
from planning.alphazero.inference import onnx_available
from planning.alphazero.logworlds import (
    FinetuneConfig,
    LoggedMission,
    MissionWorlds,
    Renamed,
    WorldConfig,
    compare_on_worlds,
    final_values,
    fine_tune,
    holdout_starts,
    mission_worlds,
    site_worlds,
    verdict,
)
from planning.alphazero.model import Model, ModelGeometry, load_model, save_model
from planning.alphazero.onnxmodel import write_sidecar
from planning.alphazero.train import TrainConfig
from planning.backends import make_executor
from planning.config import to_mapping
from planning.evaluation import Comparison, EvaluationSettings, calibrated_prior
from planning.planner import make_planner
from planning.problem import FlightModel, PlanningProblem, ProblemConfig

BEFORE, AFTER = "before", "after"


class RetrainError(ValueError):
    """A one-line user error (bad log, wrong geometry, model that does not fit)."""


@dataclass(frozen=True)
class Mission:
    """One mission log as retraining uses it."""

    log: MissionLog
    data: LoggedMission
    problem: ProblemConfig
    """The problem it was flown with, its ``flight`` the one the companion costed legs with at its end
    (:func:`flown_flight`)."""
    flight_source: str = "configured"
    """Where ``problem.flight`` comes from: ``vehicle`` (the ``flight_model`` record), ``vehicle+legs`` (and
    the leg correction learnt in flight), ``configured`` (``problem.flight``), ``configured+legs``."""


def flown_flight(log: MissionLog, problem: ProblemConfig) -> tuple[FlightModel, str]:
    """What the companion costed legs with when the mission ended, as live (:attr:`FlightSource.planning`): the
    vehicle's profile from its own limits (the ``flight_model`` record; ``problem.flight`` when the log has none)
    plus the correction ``c0 + c1·d`` learnt from the legs flown (``leg`` records; not with
    ``mission.learn_leg_time: false``). Also which of them it is."""
    from companion.flightparams import planning_model, profile_of
    from companion.legtime import LegTimeModel

    profiles = [profile_of(r) for r in log.of_kind("flight_model")]
    profile = next((p for p in reversed(profiles) if p is not None), None)
    source = "vehicle" if profile is not None else "configured"
    learn = (log.header.get("config", {}).get("mission", {}) or {}).get("learn_leg_time", True) is not False
    legs = LegTimeModel()
    if learn:
        for leg in log.of_kind("leg"):  # as companion.state.restore rebuilds the live one
            legs.add_logged(leg)
    flight = planning_model(profile if profile is not None else problem.flight, legs)
    return flight, source + ("+legs" if legs.legs else "")


def _geometry(p: ProblemConfig) -> str:
    g = p.grid
    return f"a {g.rows}×{g.cols} grid of {g.resolution_m:g} m cells at altitudes {list(p.altitudes_m)} m"


def read_missions(paths: Sequence[str | Path]) -> tuple[list[Mission], list[str]]:
    """Every mission under ``paths`` (see :func:`companion.replay.mission_dirs`), all of one map geometry;
    also warnings (skipped lines, problem settings that differ from the first log's)."""
    missions: list[Mission] = []
    warnings: list[str] = []
    for path in paths:
        for directory in mission_dirs(path):
            log = read_log(directory)
            version = log.header.get("version")
            if version != VERSION:
                raise LogError(f"mission log {log.path}: format version {version!r} is not the one this reader "
                               f"knows ({VERSION})")
            problem = problem_of(log)
            flight, flight_source = flown_flight(log, problem)
            problem = replace(problem, flight=flight)
            measured = list(log.measurements())
            if len(measured) < 2:
                raise LogError(f"mission log {log.path}: {len(measured)} measurement(s), retraining needs ≥ 2")
            if log.skipped:
                warnings.append(f"mission log {log.path}: skipped {log.skipped} torn or corrupt line(s)")
            if missions:
                first = missions[0]
                if (problem.grid, problem.altitudes_m) != (first.problem.grid, first.problem.altitudes_m):
                    raise RetrainError(f"mission log {log.path} maps {_geometry(problem)}, but mission log "
                                       f"{first.log.path} maps {_geometry(first.problem)}; retrain on logs of one "
                                       f"map geometry at a time")
                ours = _comparable(problem)
                theirs = _comparable(first.problem)
                # Every mission learns its own leg correction: a flight that differs is reported, not warned of.
                differ = sorted(k for k in ours if ours[k] != theirs.get(k) and k != "flight")
                if differ:
                    warnings.append(f"mission log {log.path}: {', '.join(differ)} differ(s) from mission log "
                                    f"{first.log.path}; retraining uses the first log's problem")
            missions.append(Mission(log, LoggedMission(str(directory), tuple(m for m, _, _ in measured),
                                                       tuple(z for _, z, _ in measured),
                                                       log.rebuild_belief().mean), problem, flight_source))
    return missions, warnings


def _comparable(problem: ProblemConfig) -> dict[str, Any]:
    return {k: v for k, v in to_mapping(problem).items() if k != "start_m"}


def model_in(path: str | Path | None, problem: PlanningProblem) -> tuple[Model, Path]:
    """The model to start from (the shipped default when ``path`` is ``None``), checked against the problem."""
    from planning.alphazero.model import DEFAULT_MODEL, ModelMismatch

    target = Path(path) if path else DEFAULT_MODEL
    if path is None and not target.is_file():
        raise RetrainError(f"no --model given and the shipped default model {target} does not exist; pass "
                           f"--model FILE (a model.pt of companion train)")
    try:
        model = load_model(target)
        model.check_fits(problem, source=f"model file {target}")
    except ModelMismatch as exc:
        raise RetrainError(str(exc).removeprefix("alphazero: ")) from None
    return model, target


def evaluation_settings(missions: Sequence[Mission], simulations: int | None) -> dict[str, Any]:
    """The learned planner's mission-time settings: those the first log flew with, when it flew alphazero."""
    header = missions[0].log.header
    planner = header.get("config", {}).get("planner", {})
    settings = dict(planner.get("settings") or {}) if header.get("planner") == "alphazero" else {}
    settings.pop("model", None)
    if simulations is not None:
        settings["simulations"] = simulations
    return settings


@dataclass
class Outcome:
    """What a retraining run produced."""

    report: dict[str, Any]
    comparison: Comparison
    worlds: list[MissionWorlds] = field(default_factory=list)


def empty_roi_hint(problem: ProblemConfig, mean: float, variance: float) -> str | None:
    """A warning when the site's fitted prior puts no cell in the planning ROI ``μ + β σ² ≥ μ_th`` before the
    first image: every action's reward is then 0 at the start of a mission and the search has nothing to rank
    (docs/logs.md, "Site 2"); the smallest ``roi_beta`` that makes the unmeasured map count, else ``None``."""
    threshold, beta = problem.roi_threshold, problem.roi_beta
    if mean + beta * variance >= threshold or variance <= 0.0:
        return None
    need = (threshold - mean) / variance
    return (f"the site's fitted mean {mean:.3g} + roi_beta {beta:g} × σ² {variance:.3g} lies below roi_threshold "
            f"{threshold:g}: no cell is in the planning ROI when a mission starts; problem.roi_beta ≥ "
            f"{math.ceil(need * 100) / 100:g} makes the unmeasured map count")


def retrain(paths: Sequence[str | Path], out: Path, *, model_path: str | Path | None, recipe: TrainConfig,
            finetune: FinetuneConfig, world_config: WorldConfig, eval_simulations: int | None, force: bool,
            log: Callable[[str], None] = print, backend: str = "local", address: str | None = None,
            workers: int | None = None, progress_bar: bool = False) -> Outcome:
    """The whole run (see the module docstring); ``log`` receives one line per stage. ``backend``,
    ``address``, ``workers``: where the self-play episodes and the comparison's missions run
    (:func:`planning.backends.make_executor`; ``workers`` defaults to ``recipe.workers`` on this machine);
    ``progress_bar``: a bar of the self-play episodes on stderr."""
    t0 = time.perf_counter()
    missions, warnings = read_missions(paths)
    base = missions[0]
    problem = PlanningProblem(base.problem)
    model, source = model_in(model_path, problem)
    grid = problem.grid
    logged_prior = base.problem.gp
    worlds = []
    for k, m in enumerate(missions):
        try:
            w = mission_worlds(grid, m.data, m.problem.gp, world_config, recipe.seed, k)
        except ValueError as exc:
            raise RetrainError(f"mission log {m.log.path}: the ML-II fit failed ({exc})") from None
        f = w.fitted
        log(f"{m.data.name}: {len(m.data.models)} images, ML-II fit σ² {f.variance:.3g}, ℓ {f.lengthscale_m:.3g} m, "
            f"noise {f.noise_variance:.3g}, mean {f.mean:.3g} (logged prior σ² {m.problem.gp.variance:g}, "
            f"ℓ {m.problem.gp.lengthscale_m:g} m)")
        fl = m.problem.flight
        log(f"{m.data.name}: legs costed as flown ({m.flight_source}): v {fl.max_speed_m_s:g} m/s, a "
            f"{fl.acceleration_m_s2:g} m/s², jerk {fl.jerk_m_s3 if fl.jerk_m_s3 is not None else 'none'}, "
            f"overhead {fl.overhead_s:+.3f} s {fl.overhead_s_per_m:+.4f} s/m"
            + (" (training uses the first log's)" if k else ""))
        worlds.append(w)
    try:
        site = site_worlds(grid, [m.data for m in missions], logged_prior, world_config, recipe.seed,
                           world_config.worlds * len(missions), world_config.holdout * len(missions))
    except ValueError as exc:
        raise RetrainError(f"the ML-II fit of all {len(missions)} logs together failed ({exc})") from None
    f = site.fitted
    camera = float(np.mean([x.noise_variance for m in missions for x in m.data.models]))
    log(f"site (all {len(missions)} logs, {f.n_observations} values): ML-II fit σ² {f.variance:.3g}, "
        f"ℓ {f.lengthscale_m:.3g} m, noise {f.noise_variance:.3g} (the camera model's: {camera:.3g}), "
        f"mean {f.mean:.3g}")
    if (hint := empty_roi_hint(base.problem, f.mean, f.variance)) is not None:
        warnings.append(hint)
        log(f"warning: {hint}")
    site_prior = _with_prior(base.problem, f.params)
    if finetune.prior == "logged":  # the missions' prior and each mission's own worlds
        train_problem = eval_problem = problem
        train_worlds = np.vstack([w.train for w in worlds])
        holdout = np.vstack([w.holdout for w in worlds])
    else:
        eval_problem = problem.variant(site_prior)
        train_worlds, holdout = site.train, site.holdout
        if finetune.prior == "site":
            train_problem = eval_problem
        else:  # the control: nothing from the logs but the map geometry
            generic = calibrated_prior(problem, EvaluationSettings(), recipe.seed, GENERIC_DRAWS)
            train_problem = problem.variant(_with_prior(base.problem, generic.params))
            train_worlds = train_worlds[:0]
            log(f"control: fine-tuning on the generic prior (ML-II on {GENERIC_DRAWS} random fields: σ² "
                f"{generic.variance:.3g}, ℓ {generic.lengthscale_m:.3g} m, mean {generic.mean:.3g}) and its fields, "
                f"no log worlds")
    training_prior = train_problem.config.gp
    starts = holdout_starts(eval_problem, len(holdout), recipe.seed)

    if workers is None and not (backend == "ray" and address is not None):
        workers = recipe.workers
    executor = make_executor(backend, workers, address)
    chunk = max(1, math.ceil(finetune.episodes / (4 * executor.workers)))
    finished = False
    bar = tqdm(total=finetune.iterations * finetune.episodes, desc="self-play", unit="episode", file=sys.stderr,
               disable=not progress_bar, dynamic_ncols=True)
    say = bar.write if progress_bar else log
    try:
        tuned, rows = fine_tune(model, train_problem, train_worlds, recipe, finetune, executor, chunk,
                                progress=lambda r: say(
                                    f"iteration {r['iteration']}: {r['episodes']} episodes ({r['log_episodes']} on "
                                    f"log worlds), loss {r['loss']:.3f} (value {r['loss_value']:.3f}, policy "
                                    f"{r['loss_policy']:.3f}); final ROI uncertainty {_mean_text(r)}"),
                                on_episodes=bar.update)
        finished = True
    finally:
        bar.close()
        if not finished or backend == "local":
            executor.close(abort=not finished)
    tuned_s = time.perf_counter() - t0
    done = int(model.provenance.get("iterations_done", 0)) + finetune.iterations
    tuned = Model(tuned.net, ModelGeometry.of(problem), {
        **model.provenance, "iterations_done": done,
        "retrained": [*model.provenance.get("retrained", []), {
            "from": str(source), "from_sha256": _sha256(source),
            "logs": [{"log": m.data.name, "sha256": _sha256(m.log.path)} for m in missions],
            "iterations": finetune.iterations, "episodes": finetune.episodes, "log_share": finetune.log_share,
            "prior": to_mapping(training_prior.params), "site_fit": _fit_mapping(site.fitted),
            "recipe": {"finetune": to_mapping(finetune), "worlds": to_mapping(world_config),
                       "train": {k: v for k, v in to_mapping(recipe).items() if k != "workers"}},
            "wall_s": round(tuned_s, 1)}]})
    out.mkdir(parents=True, exist_ok=True)
    candidate = out / f".candidate-{os.getpid()}.pt"
    save_model(tuned, candidate)
    try:
        settings = evaluation_settings(missions, eval_simulations)
        planners = [Renamed(make_planner("alphazero", eval_problem, {**settings, "model": str(path)}), name)
                    for name, path in ((BEFORE, source), (AFTER, candidate))]
        eval_settings = EvaluationSettings(charge_planning_time=False)
        log(f"comparing before/after on {len(holdout)} held-out world(s), half of them from other start points")
        # On the local backend the comparison flies here, one mission at a time, as before; on Ray as tasks.
        comparison = compare_on_worlds(eval_problem, planners, holdout, recipe.seed, eval_settings,
                                       time.perf_counter, executor=executor if backend == "ray" else None,
                                       starts=starts)
        paired = verdict(comparison, BEFORE, AFTER)
        target = out / "model.pt"
        write, decision = decide(paired["not_worse"], force)
        if write:
            os.replace(candidate, target)
            if onnx_available():
                write_sidecar(tuned, target)  # the graph the onboard planner runs without torch
    finally:
        executor.close()
        candidate.unlink(missing_ok=True)
    report = _report(missions, worlds, logged_prior, source, target if write else None, decision, recipe,
                     finetune, world_config, rows, comparison, paired, settings, eval_settings, warnings,
                     time.perf_counter() - t0)
    report["site"] = {"fit": _fit_mapping(site.fitted), "camera_noise_variance": camera,
                      "train_worlds": len(train_worlds),
                      "holdout_worlds": len(holdout), "holdout_starts": [list(s) for s in starts]}
    report["prior_used_for_training"] = to_mapping(training_prior.params)
    report["prior_used_for_planning"] = to_mapping(eval_problem.config.gp.params)
    report["fine_tuning_wall_s"] = round(tuned_s, 1)
    if finetune.prior != "logged":
        for row in report["evaluation"]["per_world"]:
            row["mission"] = "site"  # drawn around the posterior of all logs together
            row["start_m"] = list(starts[row["world"]])
    return Outcome(report, comparison, worlds)


def _mean_text(row: dict[str, Any]) -> str:
    parts = [f"{row[key]:.3g} {name}" for key, name in (("mean_final_roi_trace_logs", "on log worlds"),
                                                       ("mean_final_roi_trace_random", "on the others"))
             if row.get(key) is not None]
    return ", ".join(parts) or "-"


GENERIC_DRAWS = 32
"""Random fields the control's generic prior is fitted to (``companion evaluate``'s default)."""


def _with_prior(problem: ProblemConfig, prior: GPParams) -> ProblemConfig:
    """``problem`` with the map prior ``prior`` (no onboard refit)."""
    return replace(problem, gp=replace(problem.gp, variance=prior.variance, lengthscale_m=prior.lengthscale_m,
                                       mean=prior.mean, fit=None))


def _fit_mapping(f: Any) -> dict[str, Any]:
    return {"variance": f.variance, "lengthscale_m": f.lengthscale_m, "noise_variance": f.noise_variance,
            "mean": f.mean, "log_marginal_likelihood": f.log_marginal_likelihood,
            "n_observations": f.n_observations}


def _sha256(path: Path) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def decide(not_worse: bool, force: bool) -> tuple[bool, str]:
    """Whether to write the fine-tuned model, and the decision as the report states it."""
    if not_worse:
        return True, "written"
    if force:
        return True, "written although worse (--force)"
    return False, "not written: the fine-tuned model is worse on the held-out worlds (use --force to keep it)"


def _report(missions: Sequence[Mission], worlds: Sequence[MissionWorlds], logged_prior: GPParams, source: Path,
            target: Path | None, decision: str, recipe: TrainConfig, finetune: FinetuneConfig,
            world_config: WorldConfig, rows: list[dict[str, Any]], comparison: Comparison, paired: dict[str, Any],
            planner_settings: dict[str, Any], eval_settings: EvaluationSettings, warnings: list[str],
            wall_s: float) -> dict[str, Any]:
    before = final_values(comparison, BEFORE)
    after = final_values(comparison, AFTER)
    owners = [m.data.name for m, w in zip(missions, worlds, strict=True) for _ in range(len(w.holdout))]
    return {
        "missions": [{
            "log": m.data.name, "planner": m.log.header.get("planner"), "images": len(m.data.models),
            "finished": m.log.finished, "logged_prior": to_mapping(m.problem.gp),
            "fit": {"variance": w.fitted.variance, "lengthscale_m": w.fitted.lengthscale_m,
                    "noise_variance": w.fitted.noise_variance, "mean": w.fitted.mean,
                    "log_marginal_likelihood": w.fitted.log_marginal_likelihood,
                    "n_observations": w.fitted.n_observations},
            "train_worlds": len(w.train), "holdout_worlds": len(w.holdout),
            "flight": to_mapping(m.problem.flight), "flight_source": m.flight_source}
            for m, w in zip(missions, worlds, strict=True)],
        "flight_used": {"flight": to_mapping(missions[0].problem.flight), "from": missions[0].data.name,
                        "source": missions[0].flight_source},
        "prior_used_for_planning": to_mapping(logged_prior),
        "model_in": str(source), "model_out": None if target is None else str(target), "decision": decision,
        "finetune": {**to_mapping(finetune), "worlds": to_mapping(world_config), "iterations_log": rows},
        "train_config": to_mapping(recipe),
        "evaluation": {
            "worlds": len(before), "seed": recipe.seed, "planner": "alphazero", "planner_settings": planner_settings,
            "settings": to_mapping(eval_settings), "readout": "roi_trace and roi_rmse at 100 % of budget_s",
            "paired": paired, "summary": comparison.summary(),
            "per_world": [{"world": r, "mission": owners[r], "before_roi_trace": float(b), "after_roi_trace": float(a)}
                          for r, (b, a) in enumerate(zip(before, after, strict=True))],
        },
        "warnings": warnings,
        "wall_s": round(wall_s, 1),
    }


def report_figure(outcome: Outcome) -> Figure:
    """Curves before/after (mean ± std over the held-out worlds), the paired finals, the ML-II fits."""
    comparison, report = outcome.comparison, outcome.report
    paired = report["evaluation"]["paired"]["roi_trace"]
    fig = Figure(figsize=(11.5, 8.4), layout="constrained")
    axes = fig.subplots(2, 2)
    t = comparison.times_s
    colours = {BEFORE: "#7f7f7f", AFTER: "#d62728"}
    for ax, metric, ylabel in ((axes[0, 0], "roi_trace", "ROI uncertainty  Tr(P) over the true ROI"),
                               (axes[0, 1], "roi_rmse", "ROI RMSE")):
        for name in (BEFORE, AFTER):
            curves = comparison.curves(name, metric)
            mean, std = curves.mean(axis=0), curves.std(axis=0)
            ax.plot(t, mean, color=colours[name], lw=2.0, drawstyle="steps-post", label=f"{name} fine-tuning")
            ax.fill_between(t, mean - std, mean + std, color=colours[name], alpha=0.15, lw=0, step="post")
        ax.set_xlim(0.0, comparison.problem.config.budget_s)
        ax.set_ylim(bottom=0.0)
        ax.set_xlabel("mission time [s]")
        ax.set_ylabel(ylabel)
        ax.grid(alpha=0.3)
    axes[0, 0].legend(frameon=False, loc="upper right")
    ax = axes[1, 0]
    before, after = final_values(comparison, BEFORE), final_values(comparison, AFTER)
    for r, (yb, ya) in enumerate(zip(before, after, strict=True)):
        ax.plot([0, 1], [yb, ya], "-o", color="#2ca02c" if ya <= yb else "#d62728", alpha=0.8)
        ax.annotate(str(r), (1.0, float(ya)), textcoords="offset points", xytext=(6, 0), va="center", fontsize=8)
    ax.set_xticks([0, 1], [BEFORE, AFTER])
    ax.set_xlim(-0.3, 1.3)
    ax.set_ylabel("final ROI uncertainty (100 % of budget)")
    ax.set_title(f"per world: mean {paired['before']:.1f} → {paired['after']:.1f}  "
                 f"(Δ {paired['difference_mean']:+.2f} ± {paired['difference_std']:.2f})", fontsize=10)
    ax.grid(alpha=0.3)
    ax = axes[1, 1]
    ax.axis("off")
    prior = report["prior_used_for_planning"]
    lines = ["ML-II fit per mission", "  σ²       l [m]   noise    images"]
    for m in report["missions"]:
        f = m["fit"]
        lines.append(f"  {f['variance']:<8.3g} {f['lengthscale_m']:<7.3g} {f['noise_variance']:<8.3g} "
                     f"{m['images']:<4d} {Path(m['log']).name}")
    lines += [f"  prior in the logs: σ² {prior['variance']:g}, l {prior['lengthscale_m']:g} m", "",
              f"{report['finetune']['iterations']} iteration(s) × {report['finetune']['episodes']} episodes, "
              f"{report['finetune']['log_share']:.0%} on log worlds", "", "decision:"]
    lines += [f"  {report['decision'][k:k + 48]}" for k in range(0, len(report["decision"]), 48)]
    ax.text(0.0, 1.0, "\n".join(lines), va="top", ha="left", family="monospace", fontsize=10,
            transform=ax.transAxes)
    fig.suptitle(f"Retraining from {len(report['missions'])} mission log(s): {paired['worlds']} held-out "
                 f"world(s), mean ± std")
    return fig
