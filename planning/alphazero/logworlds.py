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
from dataclasses import dataclass
from typing import Any, ClassVar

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
from planning.alphazero.selfplay import EpisodeTask, generate_episodes, task_payload, weights_payload
from planning.alphazero.train import Samples, TrainConfig, fit, search_config, window_at
from planning.backends import Executor
from planning.config import check_fields, setting
from planning.evaluation import Clock, Comparison, EvaluationSettings, Repetition, fly_all
from planning.planner import Planner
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


def episode_truths(worlds: FloatArray, config: FinetuneConfig, iteration: int) -> list[FloatArray | None]:
    """Ground truths of iteration ``iteration``'s episodes: ``round(log_share · episodes)`` log worlds, taken in
    turn across iterations, then ``None`` (a random field) for the rest."""
    n_log = round(config.log_share * config.episodes) if len(worlds) else 0
    return [worlds[(iteration * n_log + j) % len(worlds)] if j < n_log else None for j in range(config.episodes)]


def fine_tune(model: Model, problem: PlanningProblem, worlds: FloatArray, recipe: TrainConfig,
              config: FinetuneConfig, executor: Executor, chunk: int = 1,
              progress: Callable[[dict[str, Any]], None] | None = None) -> tuple[Model, list[dict[str, Any]]]:
    """A fine-tuned copy of ``model`` (the original is left alone) and one metrics row per iteration.

    ``worlds [W, N]``: the training worlds of all missions; ``executor`` plays the episodes
    (:mod:`planning.backends`); ``chunk``: episodes per task payload.
    """
    tuned = Model(copy.deepcopy(model.net), model.geometry, dict(model.provenance))
    start = int(model.provenance.get("iterations_done", 0))
    window: list[Samples] = []
    rows = []
    for j in range(config.iterations):
        i = start + j
        truths = episode_truths(worlds, config, j)
        tasks = [task_payload(EpisodeTask(problem.config, tuned.config.architecture, search_config(recipe, i),
                                          recipe.episode, recipe.engine, recipe.seed, i,
                                          tuple(range(s, min(s + chunk, config.episodes))),
                                          tuple(truths[s:s + chunk])))
                 for s in range(0, config.episodes, chunk)]
        episodes = [e for part in executor.map(generate_episodes, tasks, weights_payload(tuned.net.state_dict()))
                    for e in part]
        newest = Samples(*(np.concatenate([e[k] for e in episodes]) for k in _SAMPLE_KEYS))
        window = [*window, newest][-window_at(recipe, j):]
        losses = fit(tuned.net, Samples.concat(window), recipe, np.random.default_rng([recipe.seed, i, 1]),
                     newest=len(newest))
        on_logs = [e for e, t in zip(episodes, truths, strict=True) if t is not None]
        rows.append({"iteration": i, "episodes": len(episodes), "log_episodes": len(on_logs),
                     "samples": len(newest), "window_samples": sum(len(s) for s in window),
                     "loss": losses.total, "loss_value": losses.value, "loss_policy": losses.policy,
                     "mean_final_roi_trace_logs": _mean([e["final_roi_trace"] for e in on_logs]),
                     "mean_final_roi_trace_random": _mean([e["final_roi_trace"] for e, t in
                                                           zip(episodes, truths, strict=True) if t is None])})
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


def compare_on_worlds(problem: PlanningProblem, planners: Sequence[Planner], worlds: FloatArray, seed: int,
                      settings: EvaluationSettings, clock: Clock,
                      progress: Callable[[Any], None] | None = None, executor: Executor | None = None) -> Comparison:
    """Every planner on every world ``[K, N]``; world ``r`` gets the noise and planner seeds of repetition
    ``r`` of ``companion evaluate`` with ``seed``. ``executor``: fly them there (:func:`fly_all`)."""
    result = Comparison(problem, settings, tuple(p.name for p in planners))
    g = problem.grid
    reps = []
    for r, world in enumerate(worlds):
        _, noise_seed, planner_seed = np.random.SeedSequence([seed, r]).spawn(3)
        truth = np.array(world, dtype=np.float64).reshape(g.rows, g.cols)
        truth.setflags(write=False)
        reps.append(Repetition(r, truth, noise_seed, planner_seed))
        result.fields.append(truth)
    for mission in fly_all(problem, planners, reps, settings, clock, executor):
        result.missions.append(mission)
        if progress is not None:
            progress(mission)
    return result


def final_values(comparison: Comparison, planner: str, metric: str = "roi_trace") -> NDArray[np.float64]:
    """``[K]`` ``metric`` at 100 % of the budget on each world, in world order."""
    budget = np.array([comparison.problem.config.budget_s])
    return np.array([m.curve(metric, budget)[0] for m in sorted(comparison.of(planner), key=lambda m: m.repetition)])


def verdict(comparison: Comparison, before: str, after: str) -> dict[str, Any]:
    """The paired read-out: per metric the means, the mean and std of ``after − before`` over the worlds, and
    how many worlds improved; ``not_worse``: the mean final ROI uncertainty did not grow."""
    out: dict[str, Any] = {}
    for metric in ("roi_trace", "roi_rmse"):
        b, a = final_values(comparison, before, metric), final_values(comparison, after, metric)
        d = a - b
        out[metric] = {"before": float(b.mean()), "after": float(a.mean()), "difference_mean": float(d.mean()),
                       "difference_std": float(d.std()), "worlds_better": int((d < 0).sum()),
                       "worlds_worse": int((d > 0).sum()), "worlds": int(d.size)}
    out["not_worse"] = bool(out["roi_trace"]["difference_mean"] <= 0.0)
    return out
