"""Monte Carlo tree search with progressive widening and a generalised cost-benefit rollout (paper §V-C).

Tree (explicit child objects; only the covariance evolves, in the low-rank form of :mod:`planning.prediction`):

- a node is a vehicle position with its remaining budget and predicted covariance; the edge into it carries
  the step reward ``r = ΔTr_ROI / (c + c₀)`` of :mod:`planning.problem`; children are valid lattice actions
  (within the radius and the node's remaining budget, seconds against seconds);
- **progressive widening** (Sunberg & Kochenderfer 2018): a node visited ``N`` times may have
  ``⌈k N^α⌉`` children. The next child is the untried action with the highest one-step reward, or with
  probability ``ε`` a uniformly random untried one;
- **selection** among existing children by UCT on min-max normalised action values,
  ``Q̃(s,a) + c √(ln N(s) / N(s,a))`` with ``Q(s,a) = r(s,a) + γ V(s')``, ``Q̃ ∈ [0, 1]`` per node;
- a new leaf is valued by a **generalised cost-benefit rollout** (Choudhury et al. 2020): until the horizon,
  sample ``n`` valid actions and take the one with the highest benefit-to-cost ratio ``ΔTr_ROI / (c + c₀)``;
  the rollout return is the discounted sum of those ratios;
- every simulation adds one visit to each node on its path and its return to their value sums (no node is
  counted twice); the depth of tree plus rollout is at most the horizon.

The plan is the most-visited child of the root, then the most-visited chain below it (ties: higher ``Q``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import ClassVar

import numpy as np

from planning.config import check_fields, setting
from planning.prediction import PredictedCovariance
from planning.problem import IntArray, Plan, PlanningProblem, PlanningState, Position


@dataclass(frozen=True)
class MctsConfig:
    simulations: int = setting(100, ge=1)
    """Simulations per replanning step."""
    horizon: int = setting(5, ge=1)
    """Maximum depth of tree plus rollout, in measurements."""
    radius_m: float | None = setting(None, gt=0.0)
    """Valid actions within this distance; ``null``: the problem's ``radius_m``."""
    c_uct: float = setting(1.0, ge=0.0)
    """Exploration constant ``c`` of UCT (values are normalised to [0, 1])."""
    widening_k: float = setting(4.0, gt=0.0)
    """``k`` of progressive widening."""
    widening_alpha: float = setting(0.5, ge=0.0, le=1.0)
    """``α`` of progressive widening."""
    expand_epsilon: float = setting(0.2, ge=0.0, le=1.0)
    """Probability of widening with a random untried action instead of the best by one-step reward."""
    rollout_candidates: int = setting(10, ge=1)
    """Actions sampled per rollout step; the best benefit-to-cost ratio among them is taken."""
    gamma: float = setting(1.0, ge=0.0, le=1.0)
    """Discount of future rewards (1: the return is eq. 1's information per cost, summed)."""

    def __post_init__(self) -> None:
        check_fields(self)


class _Node:
    __slots__ = ("position", "budget_s", "predicted", "reward", "visits", "value_sum", "children",
                 "untried", "untried_rewards")

    def __init__(self, position: Position, budget_s: float, predicted: PredictedCovariance, reward: float) -> None:
        self.position = position
        self.budget_s = budget_s
        self.predicted = predicted
        self.reward = reward
        """Reward of the edge into this node."""
        self.visits = 0
        self.value_sum = 0.0
        """Sum of the returns from this node (its own reward excluded)."""
        self.children: list[tuple[int, _Node]] = []
        self.untried: IntArray | None = None
        self.untried_rewards: np.ndarray | None = None

    def q(self, gamma: float) -> float:
        return self.reward + gamma * (self.value_sum / self.visits if self.visits else 0.0)


class MctsPlanner:
    """MCTS with progressive widening and a generalised cost-benefit rollout; see the module docstring."""

    name: ClassVar[str] = "mcts"
    action_space: ClassVar[str] = "lattice"
    Config = MctsConfig

    def __init__(self, problem: PlanningProblem, config: MctsConfig) -> None:
        self.problem = problem
        self.config = config
        self.radius_m = problem.config.radius_m if config.radius_m is None else config.radius_m

    def plan(self, state: PlanningState, rng: np.random.Generator) -> Plan:
        root = _Node(state.position_m, state.budget_s, PredictedCovariance(state.belief.cov), 0.0)
        mean = state.belief.mean
        for _ in range(self.config.simulations):
            self._simulate(root, mean, self.config.horizon, rng, root=True)
        path: list[Position] = []
        node = root
        while node.children:
            _, node = max(node.children, key=lambda c: (c[1].visits, c[1].q(self.config.gamma)))
            path.append(node.position)
        return Plan(tuple(path))

    def _valid(self, position: Position, budget_s: float) -> IntArray:
        return np.flatnonzero(self.problem.valid_mask(position, budget_s, self.radius_m))

    def _step(self, node: _Node, action: int, roi: np.ndarray) -> _Node:
        problem = self.problem
        target = problem.lattice.position(action)
        cost = float(problem.cost_s(node.position, problem.lattice.positions[action]))
        predicted, gain = node.predicted.after(problem.action_model(action), roi)
        return _Node(target, node.budget_s - cost, predicted, float(problem.reward(gain, cost)))

    def _simulate(self, node: _Node, mean: np.ndarray, depth: int, rng: np.random.Generator,
                  root: bool = False) -> float:
        """One simulation from ``node`` with ``depth`` measurements left; returns the return from ``node``."""
        if depth == 0:
            return 0.0
        cfg = self.config
        if node.visits == 0 and not root:
            value = self._rollout(node, mean, depth, rng)
            node.visits = 1
            node.value_sum = value
            return value
        roi = self.problem.roi_of(mean, node.predicted.variance)
        if node.untried is None:
            self._rank_untried(node, roi)
        assert node.untried is not None
        limit = math.ceil(cfg.widening_k * max(node.visits, 1) ** cfg.widening_alpha)
        if len(node.children) < limit and node.untried.size:
            child = self._widen(node, roi, rng)
        elif node.children:
            child = self._select(node)
        else:
            node.visits += 1
            return 0.0
        value = child.reward + cfg.gamma * self._simulate(child, mean, depth - 1, rng)
        node.visits += 1
        node.value_sum += value
        return value

    def _rank_untried(self, node: _Node, roi: np.ndarray) -> None:
        actions = self._valid(node.position, node.budget_s)
        problem = self.problem
        gains = np.array([node.predicted.gain(problem.action_model(int(a)), roi) for a in actions])
        rewards = problem.reward(gains, problem.cost_s(node.position, problem.lattice.positions[actions]))
        order = np.argsort(-rewards, kind="stable")
        node.untried, node.untried_rewards = actions[order], rewards[order]

    def _widen(self, node: _Node, roi: np.ndarray, rng: np.random.Generator) -> _Node:
        assert node.untried is not None and node.untried_rewards is not None
        i = int(rng.integers(node.untried.size)) if rng.random() < self.config.expand_epsilon else 0
        action = int(node.untried[i])
        node.untried = np.delete(node.untried, i)
        node.untried_rewards = np.delete(node.untried_rewards, i)
        child = self._step(node, action, roi)
        node.children.append((action, child))
        return child

    def _select(self, node: _Node) -> _Node:
        gamma, c = self.config.gamma, self.config.c_uct
        q = np.array([child.q(gamma) for _, child in node.children])
        span = q.max() - q.min()
        q_norm = (q - q.min()) / span if span > 0 else np.full_like(q, 0.5)
        visits = np.array([child.visits for _, child in node.children], dtype=np.float64)
        score = q_norm + c * np.sqrt(math.log(max(node.visits, 1)) / np.maximum(visits, 1.0))
        score[visits == 0] = np.inf
        return node.children[int(np.argmax(score))][1]

    def _rollout(self, node: _Node, mean: np.ndarray, depth: int, rng: np.random.Generator) -> float:
        problem, cfg = self.problem, self.config
        position, budget, predicted = node.position, node.budget_s, node.predicted
        total, discount = 0.0, 1.0
        for d in range(depth):
            actions = self._valid(position, budget)
            if actions.size == 0:
                break
            if actions.size > cfg.rollout_candidates:
                actions = rng.choice(actions, cfg.rollout_candidates, replace=False)
            roi = problem.roi_of(mean, predicted.variance)
            models = [problem.action_model(int(a)) for a in actions]
            gains = np.array([predicted.gain(m, roi) for m in models])
            costs = problem.cost_s(position, problem.lattice.positions[actions])
            ratios = problem.reward(gains, costs)
            best = int(np.argmax(ratios))
            total += discount * float(ratios[best])
            discount *= cfg.gamma
            if d + 1 < depth:
                predicted, _ = predicted.after(models[best], roi)
            budget -= float(costs[best])
            position = problem.lattice.position(int(actions[best]))
        return total
