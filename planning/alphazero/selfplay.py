"""Self-play episodes (paper §IV-C, §IV-F) and the engine-agnostic worker function that generates them.

One episode: a new ground-truth field (spectral Gaussian random field), a GP prior whose variance and length
scale are each scaled by a factor drawn uniformly from ``[1 − q, 1 + q]`` (q = ``prior_perturbation``), a start
at a uniformly random lattice point with the full budget. Each step runs the training search (root noise,
forced playouts), records ``(planes, valid mask, policy target π)`` (π: the pruned visits, eq. 6 with τ = 1),
samples the action from the root visits ``N(s, a)^{1/τ}``, simulates the image through the sensor model, fuses
it with the Kalman filter and charges the flight cost. The episode ends when nothing valid is left or after
``max_steps``. With the Gumbel root (``SearchConfig.root = "gumbel"``) the target is the improved policy and
the action the search's own Gumbel-sampled pick (τ unused). Value targets are the simulated returns
``V(s_t) = Σ_{k ≥ t} r_k`` (γ = 1) of the network's reward (``Architecture.reward``).

:func:`generate_episodes` takes and returns plain data only (numbers, strings, lists, dicts, numpy arrays), so
any executor can run it (:mod:`planning.backends`: local worker processes or Ray tasks). Each episode's
randomness comes from ``numpy.random.default_rng([seed, iteration, index])``: the same episodes whatever the
number of workers or the order they run in.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, replace
from typing import Any, Literal

import numpy as np
import torch
from numpy.typing import NDArray

from mapping import Belief, GPParams, gaussian_random_field, roi_trace, update
from mapping.grid import Grid
from mapping.metrics import evaluation_roi
from planning.alphazero.features import encoder_for
from planning.alphazero.inference import Engine, make_evaluator
from planning.alphazero.model import network_config
from planning.alphazero.network import Architecture, PolicyValueNet
from planning.alphazero.search import SearchConfig, TreeSearch, step_reward
from planning.config import ConfigError, check_fields, from_mapping, setting, to_mapping
from planning.problem import IntArray, PlanningProblem, PlanningState, ProblemConfig


@dataclass(frozen=True)
class MissionMix:
    """The missions users fly, one drawn per episode instead of the preset's problem (``episode.mix``).

    ``rows`` and ``cols`` are uniform integers in ``cells`` (equal with probability ``square``); the budget is
    ``150 s · (√(rows · cols) / 15)^budget_exponent`` (the benchmark's 150 s on 15 × 15, about 300 s on 25 × 25 and
    600 s on 40 × 40 for 1.4) times a log-uniform factor in ``[1 / budget_spread, budget_spread]``, clipped to
    ``budget_s``; the configured prior's σ² is log-uniform in ``variance``, ℓ log-uniform in
    ``lengthscale_fraction`` times the map's mean side (the calibrated ℓ of random fields grows with the map),
    μ₀ uniform in ``mean``; the ground truth's spectral exponent uniform in ``field_alpha``; the start on the
    map's edge with probability ``edge_start`` (a lattice point over a border cell), else any lattice point.
    ``cells: [n, n]`` draws one map size only, which a whole-map network (no ``summary`` planes) can train on.
    """

    cells: tuple[int, int] = setting((10, 40), ge=1, min_len=2)
    square: float = setting(0.5, ge=0.0, le=1.0)
    budget_exponent: float = setting(1.4, ge=0.0)
    budget_spread: float = setting(1.5, ge=1.0)
    budget_s: tuple[float, float] = setting((150.0, 600.0), gt=0.0, min_len=2)
    variance: tuple[float, float] = setting((0.02, 2.0), gt=0.0, min_len=2)
    lengthscale_fraction: tuple[float, float] = setting((0.08, 0.8), gt=0.0, min_len=2)
    mean: tuple[float, float] = setting((0.4, 0.6), min_len=2)
    field_alpha: tuple[float, float] = setting((2.0, 3.5), ge=0.0, min_len=2)
    edge_start: float = setting(0.5, ge=0.0, le=1.0)

    def __post_init__(self) -> None:
        check_fields(self)
        for name in ("cells", "budget_s", "variance", "lengthscale_fraction", "mean", "field_alpha"):
            bounds = getattr(self, name)
            if len(bounds) != 2:
                raise ConfigError(f"mix.{name}", f"must be [low, high], got {list(bounds)}")
            lo, hi = bounds
            if lo > hi:
                raise ConfigError(f"mix.{name}", f"must be [low, high] with low ≤ high, got {[lo, hi]}")


def draw_mission(base: ProblemConfig, mix: MissionMix, rng: np.random.Generator) -> tuple[ProblemConfig, float]:
    """``(problem, field exponent)`` of one episode drawn from ``mix`` (see :class:`MissionMix`); the start is
    drawn by :func:`play_episode`."""
    lo, hi = mix.cells
    rows = int(rng.integers(lo, hi + 1))
    cols = rows if rng.random() < mix.square else int(rng.integers(lo, hi + 1))
    grid = Grid(rows, cols, base.grid.resolution_m)
    side = math.sqrt(rows * cols)
    spread = math.log(mix.budget_spread)
    budget = 150.0 * (side / 15.0) ** mix.budget_exponent * math.exp(rng.uniform(-spread, spread))
    budget = float(np.clip(budget, *mix.budget_s))

    def log_uniform(bounds: tuple[float, float]) -> float:
        return float(math.exp(rng.uniform(math.log(bounds[0]), math.log(bounds[1]))))

    mean_side_m = 0.5 * (grid.width_m + grid.height_m)
    gp = replace(base.gp, variance=log_uniform(mix.variance),
                 lengthscale_m=log_uniform(mix.lengthscale_fraction) * mean_side_m,
                 mean=float(rng.uniform(*mix.mean)), fit=None)
    alpha = float(rng.uniform(*mix.field_alpha))
    x, y, z = base.start_m
    start = (min(x, grid.width_m), min(y, grid.height_m), z)
    return replace(base, grid=grid, gp=gp, budget_s=budget, start_m=start), alpha


def edge_actions(problem: PlanningProblem) -> IntArray:
    """Lattice actions over a border cell of the map."""
    grid = problem.grid
    row, col = np.divmod(np.arange(grid.n_cells), grid.cols)
    border = (row == 0) | (row == grid.rows - 1) | (col == 0) | (col == grid.cols - 1)
    levels = len(problem.config.altitudes_m)
    return np.flatnonzero(np.tile(border, levels))


@dataclass(frozen=True)
class EpisodeConfig:
    """How training episodes are drawn and played."""

    prior_perturbation: float = setting(0.2, ge=0.0, lt=1.0)
    """``q``: GP variance and length scale each scaled by U(1 − q, 1 + q) per episode."""
    field_alpha: float = setting(2.5, ge=0.0)
    """Spectral exponent of the ground-truth random fields."""
    random_start: bool = True
    """Start at a random lattice point (else at the problem's start position)."""
    problem_start: float = setting(0.0, ge=0.0, le=1.0)
    """With ``random_start``: the share of episodes that start at the problem's start position all the same
    (retraining for a site whose missions start at one place)."""
    max_steps: int = setting(200, ge=1)
    """Steps after which an episode ends even with budget left."""
    temperature: float = setting(0.5, gt=0.0)
    """``τ``: actions are sampled from ``N(s, a)^{1/τ}`` (the policy target keeps τ = 1). Below 1 the played
    episodes, and so the value targets, stay closer to the mission-time argmax."""
    teacher: Literal["none", "greedy"] = "none"
    """``greedy``: the episode is a demonstration: each step plays the greedy planner's choice (the valid
    action of highest one-step reward, :meth:`PlanningProblem.action_rewards`) instead of a search's, and that
    choice is the policy target; the value targets are that trajectory's returns. Cheap (no search), and it
    moves a network towards a regime (prior, noise) its own few-simulation search explores slowly. At a root
    whose planning ROI is empty every reward is 0 and greedy's choice is arbitrary (its first valid action), so
    there the step is played as in any other episode (``empty_roi`` applies) instead of teaching the network an
    arbitrary move."""
    teacher_share: float = setting(0.0, ge=0.0, le=1.0)
    """Share ``s`` of an iteration's episodes played as ``teacher: greedy`` demonstrations: episode ``k`` is one
    when ``⌊(k + 1) s⌋ > ⌊k s⌋``, so they spread evenly over the episode indices (:func:`demonstration`)."""
    empty_roi: Literal["search", "policy"] = "search"
    """At a root whose planning ROI is empty (every reward 0: the prior mean is below the ROI threshold and no
    image has yet shown a value above it), ``search`` plays and targets the search as everywhere else;
    ``policy`` plays the network's own policy there and leaves the step out of the policy loss (an all-zero
    target). With nothing to gain the search can only rank actions by the budget they leave, and a Gumbel
    root's rescaled Q turns that into a strong push towards the cheapest move: a network fine-tuned that way
    learnt to hop in place (docs/logs.md)."""
    mix: MissionMix | None = None
    """Draw each episode's map, budget, prior, field and start from this distribution (a ``summary``
    network only); ``None``: every episode on the preset's problem."""

    def __post_init__(self) -> None:
        check_fields(self)


@dataclass(frozen=True)
class Episode:
    """One episode's training samples (``T`` steps) and summary."""

    features: NDArray[np.float16]
    """``[T, C, H, W]`` network inputs at each step's root."""
    valid: NDArray[np.bool_]
    """``[T, A]`` valid actions."""
    policy: NDArray[np.float32]
    """``[T, A]`` policy targets π (zero outside ``valid``)."""
    value: NDArray[np.float32]
    """``[T]`` simulated returns from each step."""
    actions: NDArray[np.int64]
    """``[T]`` lattice actions taken."""
    initial_roi_trace: float
    """``Tr`` over the ground-truth ROI of the prior."""
    final_roi_trace: float
    """``Tr`` over the ground-truth ROI at the end of the episode."""


def in_share(share: float, index: int) -> bool:
    """Whether item ``index`` is one of a share ``s`` spread evenly over the indices: ``⌊(k + 1) s⌋ > ⌊k s⌋``."""
    return math.floor((index + 1) * share + 1e-9) > math.floor(index * share + 1e-9)


def demonstration(config: EpisodeConfig, index: int) -> bool:
    """Whether episode ``index`` of an iteration is a greedy demonstration (``teacher`` or ``teacher_share``)."""
    return config.teacher == "greedy" or in_share(config.teacher_share, index)


def perturbed_prior(params: GPParams, q: float, rng: np.random.Generator) -> GPParams:
    """``params`` with variance and length scale scaled by independent U(1 − q, 1 + q) factors."""
    fv, fl = rng.uniform(1.0 - q, 1.0 + q, size=2) if q > 0 else (1.0, 1.0)
    return replace(params, variance=params.variance * float(fv), lengthscale_m=params.lengthscale_m * float(fl))


def episode_start(problem: PlanningProblem, config: EpisodeConfig,
                  rng: np.random.Generator) -> tuple[float, float, float]:
    """Where an episode starts: the problem's start (always without ``random_start``, else with probability
    ``problem_start``), a lattice point over the map's edge (probability ``mix.edge_start``) or any lattice
    point."""
    if not config.random_start or (config.problem_start > 0 and rng.random() < config.problem_start):
        return problem.config.start_m
    if config.mix is not None and rng.random() < config.mix.edge_start:
        edge = edge_actions(problem)
        return problem.lattice.position(int(edge[rng.integers(len(edge))]))
    return problem.lattice.position(int(rng.integers(problem.lattice.size)))


def play_episode(problem: PlanningProblem, search: TreeSearch, config: EpisodeConfig,
                 rng: np.random.Generator, truth: NDArray[np.float64] | None = None,
                 alpha: float | None = None) -> Episode:
    """One self-play episode (see the module docstring); ``search`` must be a training search.

    ``truth``: the ground truth ``[N]`` to fly over (e.g. a world made from a mission log) instead of a new
    random field (of spectral exponent ``alpha``, else ``config.field_alpha``). Policy targets and valid masks
    are in the network's output space (:attr:`FeatureEncoder.n_outputs`; the lattice's for a whole-map
    encoder)."""
    grid = problem.grid
    if truth is None:
        truth = gaussian_random_field(grid, rng, config.field_alpha if alpha is None else alpha).ravel()
    belief = Belief.prior(grid, perturbed_prior(problem.config.gp, config.prior_perturbation, rng))
    state = PlanningState(belief, episode_start(problem, config, rng), problem.config.budget_s)
    eval_roi = evaluation_roi(truth)
    initial = roi_trace(belief.cov, eval_roi)
    feats, valids, policies, rewards, actions = [], [], [], [], []
    for _ in range(config.max_steps):
        root = search.root(state)
        if root.terminal:
            break
        outputs = search.encoder.n_outputs
        policy = np.zeros(outputs, dtype=np.float32)
        valid = np.zeros(outputs, dtype=bool)
        valid[root.logit_index] = True
        roi = problem.roi(state.belief)
        empty = not roi.any()
        if config.teacher == "greedy" and not empty:
            slot = int(np.argmax(problem.action_rewards(state, root.actions)))
            policy[root.logit_index[slot]] = 1.0
        elif config.empty_roi == "policy" and empty:
            search.run(root, rng)  # evaluates the root: its prior is the network's policy
            slot = int(rng.choice(len(root.actions), p=root.prior / root.prior.sum()))
        else:
            result = search.run(root, rng)
            policy[root.logit_index] = result.target
            if search.config.root == "gumbel":
                slot = result.action_slot  # sampled already: Gumbel-top-k with sequential halving
            else:
                weights = result.visits ** (1.0 / config.temperature)
                slot = int(rng.choice(len(result.actions), p=weights / weights.sum()))
        a = int(root.actions[slot])
        feats.append(root.features.astype(np.float16))  # type: ignore[union-attr]
        valids.append(valid)
        policies.append(policy)
        actions.append(a)
        model = problem.action_model(a)
        gain = problem.gain(state.belief.cov, model, roi)
        cost = float(root.costs_s[slot])
        rewards.append(step_reward(problem, search.reward, gain, cost))
        belief = update(state.belief, model, model.simulate(truth, rng))
        state = state.advanced(belief, problem.lattice.position(a), cost)
    returns = np.cumsum(np.asarray(rewards, dtype=np.float64)[::-1])[::-1].astype(np.float32)
    n = search.encoder.n_outputs
    return Episode(
        features=np.stack(feats) if feats else np.zeros((0, *search.encoder.shape), dtype=np.float16),
        valid=np.stack(valids) if valids else np.zeros((0, n), dtype=bool),
        policy=np.stack(policies) if policies else np.zeros((0, n), dtype=np.float32),
        value=returns, actions=np.asarray(actions, dtype=np.int64),
        initial_roi_trace=initial, final_roi_trace=roi_trace(state.belief.cov, eval_roi))


@dataclass(frozen=True)
class EpisodeTask:
    """Everything a worker needs for a batch of episodes, as plain data (see :func:`task_payload`)."""

    problem: ProblemConfig
    architecture: Architecture
    search: SearchConfig
    episode: EpisodeConfig
    engine: Engine
    seed: int
    iteration: int
    indices: tuple[int, ...]
    truths: tuple[NDArray[np.float64] | None, ...] = ()
    """Ground truth ``[N]`` of each index (``None``: a random field); empty: all random."""


def weights_payload(state_dict: dict[str, torch.Tensor]) -> dict[str, Any]:
    """The network weights as plain data: the part of a payload that all tasks of one iteration share."""
    return {"weights": {k: v.detach().cpu().numpy() for k, v in state_dict.items()}}


def task_payload(task: EpisodeTask, state_dict: dict[str, torch.Tensor] | None = None) -> dict[str, Any]:
    """The plain-data form of a task, with the network weights it plays with when ``state_dict`` is given
    (else they come separately, :func:`weights_payload`)."""
    return {"problem": to_mapping(task.problem), "architecture": to_mapping(task.architecture),
            "search": to_mapping(task.search), "episode": to_mapping(task.episode), "engine": task.engine,
            "seed": task.seed, "iteration": task.iteration, "indices": list(task.indices),
            "truths": list(task.truths) or [None] * len(task.indices),
            **(weights_payload(state_dict) if state_dict is not None else {})}


_PROBLEMS: dict[str, PlanningProblem] = {}


def _problem(mapping: dict[str, Any]) -> PlanningProblem:
    """One :class:`PlanningProblem` per configuration per process: its measurement models stay cached."""
    key = json.dumps(mapping, sort_keys=True)
    if key not in _PROBLEMS:
        _PROBLEMS[key] = PlanningProblem(from_mapping(ProblemConfig, mapping, path="problem"))
    return _PROBLEMS[key]


def episode_dict(e: Episode) -> dict[str, Any]:
    return {"features": e.features, "valid": e.valid, "policy": e.policy, "value": e.value,
            "actions": e.actions, "initial_roi_trace": e.initial_roi_trace, "final_roi_trace": e.final_roi_trace}


def generate_episodes(payload: dict[str, Any]) -> list[dict[str, Any]]:
    """Worker entry point: play the task's episodes; plain data in (:func:`task_payload`), plain data out
    (one :func:`episode_dict` per index, in order)."""
    torch.set_num_threads(1)
    problem = _problem(payload["problem"])
    architecture = from_mapping(Architecture, payload["architecture"], path="architecture")
    search_config = from_mapping(SearchConfig, payload["search"], path="search")
    episode_config = from_mapping(EpisodeConfig, payload["episode"], path="episode")
    net = PolicyValueNet(network_config(problem, architecture))
    # A copy: arrays from a shared-memory object store (Ray) are read-only.
    net.load_state_dict({k: torch.from_numpy(np.array(v)) for k, v in payload["weights"].items()})
    encoder = encoder_for(problem, architecture)
    evaluator = make_evaluator(net, encoder.shape, payload["engine"])
    search = TreeSearch(problem, encoder, evaluator, search_config, architecture.reward)
    mix = episode_config.mix
    out = []
    truths = payload.get("truths") or [None] * len(payload["indices"])
    base_config = episode_config
    for index, truth in zip(payload["indices"], truths, strict=True):
        rng = np.random.default_rng([payload["seed"], payload["iteration"], index])
        episode_config = replace(base_config, teacher="greedy") if demonstration(base_config, index) else base_config
        world = None if truth is None else np.asarray(truth, dtype=np.float64)
        if mix is None or world is not None:
            out.append(episode_dict(play_episode(problem, search, episode_config, rng, world)))
            continue
        drawn, alpha = draw_mission(problem.config, mix, rng)
        episode_problem = _grid_problem(problem.config, drawn.grid).variant(drawn)
        episode_search = TreeSearch(episode_problem, encoder_for(episode_problem, architecture), evaluator,
                                    search_config, architecture.reward)
        out.append(episode_dict(play_episode(episode_problem, episode_search, episode_config, rng, alpha=alpha)))
    return out


def _grid_problem(base: ProblemConfig, grid: Grid) -> PlanningProblem:
    """One problem per map size per process, whose measurement models the episodes on that size share."""
    return _problem(to_mapping(replace(base, grid=grid)))
