"""Retraining from logged missions: training worlds, self-play fine-tuning, paired before/after comparison
(DESIGN §9). Pure computation: the mission logs are read by :mod:`companion.retrain`, which passes plain arrays.

**Hyperparameters.** All images of one mission form one dataset ``z = H x + ε`` (the images' rows of ``H``
stacked over the union of the cells they touch, :func:`mapping.image_observations`, which the onboard refit of
:mod:`mapping.refit` uses too); :func:`mapping.fit_hyperparameters`
maximises its marginal likelihood over the Matérn-3/2 variance ``σ²``, length scale ``ℓ`` and one noise
variance ``σ_n²`` (the constant mean profiled out).

**Worlds.** A mission's worlds are its logged posterior mean ``μ`` (the live map at the end) and perturbations
of it that stay consistent with what was measured::

    x_k = clip(μ + s · L ε_k, 0, 1),   ε_k ~ N(0, I),   L Lᵀ = P_fit

``P_fit`` is the posterior covariance of the mission's images under the *refitted* prior (``σ², ℓ, σ_n²``):
small where the vehicle looked, prior-sized (at the site's own variance and length scale) where it did not.
``s`` = ``perturbation_scale``. Training worlds are ``μ`` and ``worlds − 1`` perturbations; held-out worlds are
``holdout`` further perturbations from their own random stream, never trained on.

**Fine-tuning.** Iteration ``j`` plays ``episodes`` self-play episodes with the latest network: a share
``log_share`` (the mix ratio, rounded) over the training worlds in turn, the rest over fresh random fields as in
``companion train``; then trains with :func:`planning.alphazero.train.fit` on the replay window ``w(j)``. The
exploration schedules continue where the model's training stopped (iteration ``i₀ + j``, ``i₀`` = the model's
iterations done), and episode seeds ``(seed, i₀ + j, index)`` never repeat the model's own training episodes.

**Comparison.** Both networks fly every held-out world from the problem's start with the same noise and
planner seeds (:func:`compare_on_worlds`, the ``companion evaluate`` harness); :func:`verdict` pairs the final
ROI uncertainty (``Tr_ROI`` at 100 % of the budget) world by world.
"""

from __future__ import annotations

import copy
from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace
from typing import Any, ClassVar, Literal

import numpy as np
from numpy.typing import NDArray

from mapping import (
    Belief,
    FitResult,
    GPParams,
    Grid,
    MeasurementModel,
    fit_hyperparameters,
    image_observations,
    update,
)
from mapping.grid import FloatArray
from planning.alphazero.model import Model
from planning.alphazero.selfplay import EpisodeTask, generate_episodes, in_share, task_payload, weights_payload
from planning.alphazero.train import Samples, TrainConfig, fit, search_config, window_at
from planning.backends import Executor
from planning.config import check_fields, setting
from planning.evaluation import Clock, Comparison, EvaluationSettings, Repetition, fly_all
from planning.planner import Planner, for_prior
from planning.problem import Plan, PlanningProblem, PlanningState

observations = image_observations
"""All images of a mission as one dataset (the name retraining's callers know)."""

_SAMPLE_KEYS = ("features", "valid", "policy", "value")


@dataclass(frozen=True)
class LoggedMission:
    """What retraining takes from one mission log."""

    name: str
    """How reports call it (its log directory)."""
    models: tuple[MeasurementModel, ...]
    """``H``, ``R`` of every fused image, in order."""
    values: tuple[FloatArray, ...]
    """``z [m]`` of every fused image."""
    mean: FloatArray
    """``[N]`` the logged posterior mean at the end (the live map)."""


@dataclass(frozen=True)
class WorldConfig:
    """How worlds are made from each mission."""

    worlds: int = setting(8, ge=1)
    """Training worlds per mission: the posterior mean and ``worlds − 1`` perturbations."""
    holdout: int = setting(2, ge=1)
    """Held-out worlds per mission (perturbations never trained on), for the before/after comparison."""
    perturbation_scale: float = setting(1.0, ge=0.0)
    """``s``: perturbations are ``s`` posterior standard deviations (under the refitted prior)."""
    restarts: int = setting(2, ge=0)
    """Random restarts of the ML-II fit (besides the start at the logged prior)."""

    def __post_init__(self) -> None:
        check_fields(self)


@dataclass(frozen=True)
class FinetuneConfig:
    """The fine-tuning schedule (the rest of the recipe is a :class:`TrainConfig`)."""

    iterations: int = setting(4, ge=1)
    """Self-play + training iterations."""
    episodes: int = setting(16, ge=1)
    """Self-play episodes per iteration."""
    log_share: float = setting(0.5, ge=0.0, le=1.0)
    """Mix ratio: share of each iteration's episodes flown over log worlds (the rest over random fields)."""
    prior: Literal["site", "logged", "generic"] = "site"
    """The map prior of the fine-tuning episodes and of the held-out comparison: ``site``, the ML-II fit to the
    images of all the logs together (:func:`site_worlds`); ``logged``, the prior the missions flew with;
    ``generic``, the calibrated prior of the random-field generator (the control: nothing from the logs)."""
    random_worlds: Literal["prior", "generic"] = "prior"
    """The episodes not on log worlds fly over draws from the fine-tuning prior (``prior``: Matérn-3/2 fields
    with the site's σ², ℓ and mean) or over the random-field generator's fields (``generic``)."""
    mission_start: float = setting(0.5, ge=0.0, le=1.0)
    """Share of the episodes that start where the missions started (the problem's start); the rest start at a
    random lattice point."""
    teacher_share: float = setting(0.0, ge=0.0, le=1.0)
    """Share of the episodes that are greedy demonstrations (``EpisodeConfig.teacher``), spread evenly over the
    log worlds and the others; the rest are self-play."""

    def __post_init__(self) -> None:
        check_fields(self)


def fit_mission(grid: Grid, mission: LoggedMission, prior: GPParams, restarts: int,
                rng: np.random.Generator) -> FitResult:
    """ML-II fit of ``(σ², ℓ, σ_n²)`` and the mean on the mission's images, starting from the logged prior."""
    noise = float(np.mean([m.noise_variance for m in mission.models]))
    return fit_hyperparameters(grid, [image_observations(mission.models, mission.values)],
                               initial=(prior.variance, prior.lengthscale_m, noise), rng=rng, restarts=restarts)


def perturbation_factor(grid: Grid, mission: LoggedMission, fitted: FitResult) -> FloatArray:
    """``L [N, N]`` with ``L Lᵀ = P_fit``: the posterior covariance of the mission's images under the refitted
    prior and noise (negative round-off eigenvalues clipped to 0)."""
    belief = Belief.prior(grid, GPParams(fitted.variance, fitted.lengthscale_m, fitted.mean))
    for m in mission.models:
        model = MeasurementModel(m.cells, m.h, fitted.noise_variance, m.altitude_m)
        belief = update(belief, model, np.zeros(model.n_measurements))  # only P is used
    eigenvalues, vectors = np.linalg.eigh(belief.cov)
    return vectors * np.sqrt(np.clip(eigenvalues, 0.0, None))[None, :]


def perturbed_worlds(mean: FloatArray, factor: FloatArray, count: int, scale: float,
                     rng: np.random.Generator) -> FloatArray:
    """``[count, N]`` worlds ``clip(μ + s L ε, 0, 1)``."""
    eps = rng.standard_normal((count, factor.shape[1]))
    return np.clip(np.asarray(mean)[None, :] + scale * eps @ factor.T, 0.0, 1.0)


@dataclass(frozen=True)
class MissionWorlds:
    """One mission's fit and worlds."""

    fitted: FitResult
    train: FloatArray
    """``[worlds, N]``: row 0 is the posterior mean (clipped to [0, 1])."""
    holdout: FloatArray
    """``[holdout, N]``."""


def mission_worlds(grid: Grid, mission: LoggedMission, prior: GPParams, config: WorldConfig,
                   seed: int, index: int) -> MissionWorlds:
    """Fit, training and held-out worlds of mission number ``index`` (streams from ``(seed, index)``)."""
    fit_seq, train_seq, holdout_seq = np.random.SeedSequence([seed, index]).spawn(3)
    fitted = fit_mission(grid, mission, prior, config.restarts, np.random.default_rng(fit_seq))
    factor = perturbation_factor(grid, mission, fitted)
    mean = np.clip(np.asarray(mission.mean, dtype=np.float64), 0.0, 1.0)
    perturbed = perturbed_worlds(mean, factor, config.worlds - 1, config.perturbation_scale,
                                 np.random.default_rng(train_seq))
    return MissionWorlds(fitted, np.vstack([mean[None, :], perturbed]),
                         perturbed_worlds(mean, factor, config.holdout, config.perturbation_scale,
                                          np.random.default_rng(holdout_seq)))


@dataclass(frozen=True)
class SiteWorlds:
    """All missions of one site together: the joint fit and the worlds made from every image."""

    fitted: FitResult
    """ML-II fit of ``σ², ℓ, σ_n², μ₀`` to every mission's images at once (one dataset per mission)."""
    mean: FloatArray
    """``[N]`` the posterior mean of all images under the fitted prior and noise (clipped to [0, 1])."""
    train: FloatArray
    """``[worlds, N]``: row 0 is ``mean``, the rest perturbations ``μ + s L ε`` (``L Lᵀ`` = the joint posterior
    covariance)."""
    holdout: FloatArray
    """``[holdout, N]`` further perturbations from their own stream."""


def site_worlds(grid: Grid, missions: Sequence[LoggedMission], prior: GPParams, config: WorldConfig,
                seed: int, train: int, holdout: int) -> SiteWorlds:
    """The site's prior and worlds: the images of all ``missions`` (logs of one map) fitted together, fused
    together under that fit, and ``train`` / ``holdout`` worlds drawn around the joint posterior (streams from
    ``(seed, "site")``). Where any mission looked, the worlds keep what it measured; elsewhere they vary at the
    site's own variance and length scale."""
    fit_seq, train_seq, holdout_seq = np.random.SeedSequence([seed, 0x517E]).spawn(3)
    noise = float(np.mean([m.noise_variance for mission in missions for m in mission.models]))
    fitted = fit_hyperparameters(grid, [image_observations(m.models, m.values) for m in missions],
                                 initial=(prior.variance, prior.lengthscale_m, noise),
                                 rng=np.random.default_rng(fit_seq), restarts=config.restarts)
    belief = Belief.prior(grid, fitted.params)
    for mission in missions:
        for m, z in zip(mission.models, mission.values, strict=True):
            belief = update(belief, MeasurementModel(m.cells, m.h, fitted.noise_variance, m.altitude_m), z)
    eigenvalues, vectors = np.linalg.eigh(belief.cov)
    factor = vectors * np.sqrt(np.clip(eigenvalues, 0.0, None))[None, :]
    mean = np.clip(belief.mean, 0.0, 1.0)
    perturbed = perturbed_worlds(mean, factor, train - 1, config.perturbation_scale,
                                 np.random.default_rng(train_seq))
    return SiteWorlds(fitted, mean, np.vstack([mean[None, :], perturbed]),
                      perturbed_worlds(mean, factor, holdout, config.perturbation_scale,
                                       np.random.default_rng(holdout_seq)))


def prior_fields(grid: Grid, prior: GPParams, count: int, rng: np.random.Generator) -> FloatArray:
    """``[count, N]`` draws of the Matérn-3/2 prior, clipped to [0, 1] (the fields a site's prior expects)."""
    cov = Belief.prior(grid, prior).cov
    eigenvalues, vectors = np.linalg.eigh(cov)
    factor = vectors * np.sqrt(np.clip(eigenvalues, 0.0, None))[None, :]
    return perturbed_worlds(np.full(grid.n_cells, prior.mean), factor, count, 1.0, rng)


def episode_truths(worlds: FloatArray, config: FinetuneConfig, iteration: int) -> list[FloatArray | None]:
    """Ground truths of iteration ``iteration``'s episodes: ``round(log_share · episodes)`` log worlds, taken in
    turn across iterations, then ``None`` (a random field) for the rest."""
    n_log = round(config.log_share * config.episodes) if len(worlds) else 0
    return [worlds[(iteration * n_log + j) % len(worlds)] if j < n_log else None for j in range(config.episodes)]


def teacher_flags(config: FinetuneConfig) -> list[bool]:
    """Which of an iteration's episodes are greedy demonstrations: ``⌊(k + 1) s⌋ > ⌊k s⌋`` for share ``s``, so
    they spread evenly over the episode indices (log worlds first, then the others)."""
    return [in_share(config.teacher_share, k) for k in range(config.episodes)]


def episode_groups(config: FinetuneConfig, chunk: int) -> list[tuple[bool, list[int]]]:
    """``(demonstration?, episode indices)`` of each task: runs of one kind, at most ``chunk`` long."""
    groups: list[tuple[bool, list[int]]] = []
    for k, taught in enumerate(teacher_flags(config)):
        if groups and groups[-1][0] == taught and len(groups[-1][1]) < chunk:
            groups[-1][1].append(k)
        else:
            groups.append((taught, [k]))
    return groups


def fine_tune(model: Model, problem: PlanningProblem, worlds: FloatArray, recipe: TrainConfig,
              config: FinetuneConfig, executor: Executor, chunk: int = 1,
              progress: Callable[[dict[str, Any]], None] | None = None,
              on_episodes: Callable[[int], None] | None = None) -> tuple[Model, list[dict[str, Any]]]:
    """A fine-tuned copy of ``model`` (the original is left alone) and one metrics row per iteration.

    ``worlds [W, N]``: the training worlds of all missions; ``executor`` plays the episodes
    (:mod:`planning.backends`); ``chunk``: episodes per task payload; ``on_episodes(k)``: ``k`` more episodes
    played (a progress bar). The episodes fly ``problem`` (its prior is the fine-tuning prior); those not on
    log worlds fly draws of that prior (``random_worlds: prior``) or the random-field generator's fields.
    """
    tuned = Model(copy.deepcopy(model.net), model.geometry, dict(model.provenance))
    start = int(model.provenance.get("iterations_done", 0))
    episode_config = replace(recipe.episode, random_start=True, problem_start=config.mission_start)
    window: list[Samples] = []
    rows = []
    for j in range(config.iterations):
        i = start + j
        truths = episode_truths(worlds, config, j)
        on_log = [t is not None for t in truths]
        if config.random_worlds == "prior":
            rest = [k for k, t in enumerate(truths) if t is None]
            drawn = prior_fields(problem.grid, problem.config.gp.params, len(rest),
                                 np.random.default_rng([recipe.seed, i, 2]))
            for k, world in zip(rest, drawn, strict=True):
                truths[k] = world
        tasks = []
        for taught, indices in episode_groups(config, chunk):
            played = replace(episode_config, teacher="greedy") if taught else episode_config
            tasks.append(task_payload(EpisodeTask(problem.config, tuned.config.architecture,
                                                  search_config(recipe, i), played, recipe.engine, recipe.seed, i,
                                                  tuple(indices), tuple(truths[k] for k in indices))))
        episodes = []
        for part in executor.map(generate_episodes, tasks, weights_payload(tuned.net.state_dict())):
            episodes.extend(part)
            if on_episodes is not None:
                on_episodes(len(part))
        newest = Samples(*(np.concatenate([e[k] for e in episodes]) for k in _SAMPLE_KEYS))
        window = [*window, newest][-window_at(recipe, j):]
        losses = fit(tuned.net, Samples.concat(window), recipe, np.random.default_rng([recipe.seed, i, 1]),
                     newest=len(newest))
        on_logs = [e for e, log in zip(episodes, on_log, strict=True) if log]
        rows.append({"iteration": i, "episodes": len(episodes), "log_episodes": len(on_logs),
                     "demonstrations": sum(teacher_flags(config)),
                     "samples": len(newest), "window_samples": sum(len(s) for s in window),
                     "loss": losses.total, "loss_value": losses.value, "loss_policy": losses.policy,
                     "mean_final_roi_trace_logs": _mean([e["final_roi_trace"] for e in on_logs]),
                     "mean_final_roi_trace_random": _mean([e["final_roi_trace"] for e, log in
                                                           zip(episodes, on_log, strict=True) if not log])})
        if progress is not None:
            progress(rows[-1])
    return tuned, rows


def _mean(values: list[float]) -> float | None:
    return float(np.mean(values)) if values else None


class Renamed:
    """A planner under another name, so two versions of one planner can be compared side by side."""

    name: ClassVar[str] = ""
    action_space: ClassVar[str] = "lattice"

    def __init__(self, planner: Planner, name: str) -> None:
        self.planner = planner
        self.name = name  # type: ignore[misc]
        self.action_space = planner.action_space  # type: ignore[misc]
        self.kind = planner.name
        """The registered planner (so a worker can rebuild it: :func:`planning.evaluation.fly_all`)."""
        self.config = getattr(planner, "config", None)

    def plan(self, state: PlanningState, rng: np.random.Generator) -> Plan:
        return self.planner.plan(state, rng)

    def with_prior(self, prior: GPParams) -> Renamed:
        """The wrapped planner for the refitted ``prior`` (:func:`planning.planner.for_prior`), same name."""
        inner = for_prior(self.planner, prior)
        return self if inner is self.planner else Renamed(inner, self.name)


def compare_on_worlds(problem: PlanningProblem, planners: Sequence[Planner], worlds: FloatArray, seed: int,
                      settings: EvaluationSettings, clock: Clock,
                      progress: Callable[[Any], None] | None = None, executor: Executor | None = None,
                      starts: Sequence[tuple[float, float, float]] | None = None) -> Comparison:
    """Every planner on every world ``[K, N]``; world ``r`` gets the noise and planner seeds of repetition
    ``r`` of ``companion evaluate`` with ``seed``, and starts at ``starts[r]`` (default: the problem's start).
    ``executor``: fly them there (:func:`fly_all`)."""
    result = Comparison(problem, settings, tuple(p.name for p in planners))
    g = problem.grid
    groups: dict[tuple[float, float, float], list[Repetition]] = {}
    for r, world in enumerate(worlds):
        _, noise_seed, planner_seed = np.random.SeedSequence([seed, r]).spawn(3)
        truth = np.array(world, dtype=np.float64).reshape(g.rows, g.cols)
        truth.setflags(write=False)
        start = problem.config.start_m if starts is None else tuple(float(v) for v in starts[r])
        groups.setdefault(start, []).append(Repetition(r, truth, noise_seed, planner_seed))  # type: ignore[arg-type]
        result.fields.append(truth)
    for start, reps in groups.items():
        flown = problem if start == problem.config.start_m else problem.variant(replace(problem.config,
                                                                                        start_m=start))
        for mission in fly_all(flown, planners, reps, settings, clock, executor):
            result.missions.append(mission)
            if progress is not None:
                progress(mission)
    return result


def holdout_starts(problem: PlanningProblem, count: int, seed: int) -> list[tuple[float, float, float]]:
    """Start points of ``count`` held-out missions: every other one at the problem's start (where the site's
    missions start), the others at lattice points over the map's edge drawn from ``(seed, "starts")``."""
    from planning.alphazero.selfplay import edge_actions

    rng = np.random.default_rng([seed, 0x57A7])
    edge = edge_actions(problem)
    out = []
    for k in range(count):
        if k % 2 == 0:
            out.append(tuple(float(v) for v in problem.config.start_m))
        else:
            out.append(tuple(float(v) for v in problem.lattice.position(int(edge[rng.integers(len(edge))]))))
    return out  # type: ignore[return-value]


def final_values(comparison: Comparison, planner: str, metric: str = "roi_trace") -> NDArray[np.float64]:
    """``[K]`` ``metric`` at 100 % of the budget on each world, in world order."""
    budget = np.array([comparison.problem.config.budget_s])
    return np.array([m.curve(metric, budget)[0] for m in sorted(comparison.of(planner), key=lambda m: m.repetition)])


def verdict(comparison: Comparison, before: str, after: str) -> dict[str, Any]:
    """The paired read-out: per metric the means, the mean, std and standard error of ``after − before`` over
    the worlds, the ratio of the means, and how many worlds improved; ``not_worse``: the mean final ROI
    uncertainty did not grow and the mean final ROI RMSE did not grow by more than one standard error."""
    out: dict[str, Any] = {}
    for metric in ("roi_trace", "roi_rmse"):
        b, a = final_values(comparison, before, metric), final_values(comparison, after, metric)
        d = a - b
        se = float(d.std(ddof=1) / np.sqrt(d.size)) if d.size > 1 else float("nan")
        out[metric] = {"before": float(b.mean()), "after": float(a.mean()), "difference_mean": float(d.mean()),
                       "difference_std": float(d.std()), "difference_se": se,
                       "ratio": float(a.mean() / b.mean()) if b.mean() > 0 else float("nan"),
                       "worlds_better": int((d < 0).sum()),
                       "worlds_worse": int((d > 0).sum()), "worlds": int(d.size)}
    rmse = out["roi_rmse"]
    out["not_worse"] = bool(out["roi_trace"]["difference_mean"] <= 0.0
                            and not rmse["difference_mean"] > (rmse["difference_se"] if rmse["worlds"] > 1 else 0.0))
    return out
