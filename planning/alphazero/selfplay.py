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
from dataclasses import dataclass, replace
from typing import Any

import numpy as np
import torch
from numpy.typing import NDArray

from mapping import Belief, GPParams, gaussian_random_field, roi_trace, update
from mapping.metrics import evaluation_roi
from planning.alphazero.features import FeatureEncoder
from planning.alphazero.inference import Engine, make_evaluator
from planning.alphazero.model import network_config
from planning.alphazero.network import Architecture, PolicyValueNet
from planning.alphazero.search import SearchConfig, TreeSearch, step_reward
from planning.config import check_fields, from_mapping, setting, to_mapping
from planning.problem import PlanningProblem, PlanningState, ProblemConfig


@dataclass(frozen=True)
class EpisodeConfig:
    """How training episodes are drawn and played."""

    prior_perturbation: float = setting(0.2, ge=0.0, lt=1.0)
    """``q``: GP variance and length scale each scaled by U(1 − q, 1 + q) per episode."""
    field_alpha: float = setting(2.5, ge=0.0)
    """Spectral exponent of the ground-truth random fields."""
    random_start: bool = True
    """Start at a random lattice point (else at the problem's start position)."""
    max_steps: int = setting(200, ge=1)
    """Steps after which an episode ends even with budget left."""
    temperature: float = setting(0.5, gt=0.0)
    """``τ``: actions are sampled from ``N(s, a)^{1/τ}`` (the policy target keeps τ = 1). Below 1 the played
    episodes, and so the value targets, stay closer to the mission-time argmax."""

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


def perturbed_prior(params: GPParams, q: float, rng: np.random.Generator) -> GPParams:
    """``params`` with variance and length scale scaled by independent U(1 − q, 1 + q) factors."""
    fv, fl = rng.uniform(1.0 - q, 1.0 + q, size=2) if q > 0 else (1.0, 1.0)
    return replace(params, variance=params.variance * float(fv), lengthscale_m=params.lengthscale_m * float(fl))


def play_episode(problem: PlanningProblem, search: TreeSearch, config: EpisodeConfig,
                 rng: np.random.Generator, truth: NDArray[np.float64] | None = None) -> Episode:
    """One self-play episode (see the module docstring); ``search`` must be a training search.

    ``truth``: the ground truth ``[N]`` to fly over (e.g. a world made from a mission log) instead of a new
    random field."""
    grid = problem.grid
    if truth is None:
        truth = gaussian_random_field(grid, rng, config.field_alpha).ravel()
    belief = Belief.prior(grid, perturbed_prior(problem.config.gp, config.prior_perturbation, rng))
    if config.random_start:
        start = problem.lattice.position(int(rng.integers(problem.lattice.size)))
    else:
        start = problem.config.start_m
    state = PlanningState(belief, start, problem.config.budget_s)
    eval_roi = evaluation_roi(truth)
    initial = roi_trace(belief.cov, eval_roi)
    feats, valids, policies, rewards, actions = [], [], [], [], []
    for _ in range(config.max_steps):
        root = search.root(state)
        if root.terminal:
            break
        result = search.run(root, rng)
        policy = np.zeros(problem.lattice.size, dtype=np.float32)
        policy[result.actions] = result.target
        valid = np.zeros(problem.lattice.size, dtype=bool)
        valid[result.actions] = True
        if search.config.root == "gumbel":
            slot = result.action_slot  # sampled already: Gumbel-top-k with sequential halving
        else:
            weights = result.visits ** (1.0 / config.temperature)
            slot = int(rng.choice(len(result.actions), p=weights / weights.sum()))
        a = int(result.actions[slot])
        feats.append(root.features.astype(np.float16))  # type: ignore[union-attr]
        valids.append(valid)
        policies.append(policy)
        actions.append(a)
        model = problem.action_model(a)
        roi = problem.roi(state.belief)
        gain = problem.gain(state.belief.cov, model, roi)
        cost = float(root.costs_s[slot])
        rewards.append(step_reward(problem, search.reward, gain, cost))
        belief = update(state.belief, model, model.simulate(truth, rng))
        state = state.advanced(belief, problem.lattice.position(a), cost)
    returns = np.cumsum(np.asarray(rewards, dtype=np.float64)[::-1])[::-1].astype(np.float32)
    n = problem.lattice.size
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
    encoder = FeatureEncoder(problem, architecture.encoding)
    search = TreeSearch(problem, encoder, make_evaluator(net, encoder.shape, payload["engine"]), search_config,
                        architecture.reward)
    out = []
    truths = payload.get("truths") or [None] * len(payload["indices"])
    for index, truth in zip(payload["indices"], truths, strict=True):
        rng = np.random.default_rng([payload["seed"], payload["iteration"], index])
        world = None if truth is None else np.asarray(truth, dtype=np.float64)
        out.append(episode_dict(play_episode(problem, search, episode_config, rng, world)))
    return out
