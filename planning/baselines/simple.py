"""Three planners without search: uniformly random, lawnmower coverage, and one-step greedy.

The greedy chain :func:`greedy_path` also seeds the CMA-ES planner.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import ClassVar

import numpy as np

from mapping.grid import FloatArray
from planning.config import check_fields, setting
from planning.prediction import PredictedCovariance
from planning.problem import Plan, PlanningProblem, PlanningState, Position, distances_m


def _radius(problem: PlanningProblem, radius_m: float | None) -> float:
    return problem.config.radius_m if radius_m is None else radius_m


def affordable_prefix(problem: PlanningProblem, origin_m: Position, path_m: FloatArray, budget_s: float) -> int:
    """How many leading points of ``path_m [n, 3]`` can be measured in turn within ``budget_s``."""
    if len(path_m) == 0:
        return 0
    pts = np.vstack([np.asarray(origin_m, dtype=np.float64)[None, :], path_m])
    spent = np.cumsum(problem.flight.cost_s(np.linalg.norm(np.diff(pts, axis=0), axis=1)))
    return int(np.searchsorted(spent, budget_s + 1e-9, side="right"))


@dataclass(frozen=True)
class RandomConfig:
    radius_m: float | None = setting(math.inf, gt=0.0)
    """Valid actions within this distance; ``.inf`` (default): the whole lattice within the budget, the paper's
    "uniform random sampling in A"; ``null``: the problem's ``radius_m``."""

    def __post_init__(self) -> None:
        check_fields(self)


class RandomPlanner:
    """A uniformly random lattice action among those within the budget (and the radius, when one is set)."""

    name: ClassVar[str] = "random"
    action_space: ClassVar[str] = "lattice"
    Config = RandomConfig

    def __init__(self, problem: PlanningProblem, config: RandomConfig) -> None:
        self.problem = problem
        self.config = config

    def plan(self, state: PlanningState, rng: np.random.Generator) -> Plan:
        actions = self.problem.valid_actions(state, _radius(self.problem, self.config.radius_m))
        if actions.size == 0:
            return Plan(())
        return Plan((self.problem.lattice.position(int(rng.choice(actions))),))


@dataclass(frozen=True)
class LawnmowerConfig:
    """The survey knobs of a ground-station coverage pattern."""

    altitude_m: float = setting(8.0, gt=0.0)
    """Flight altitude of the whole pattern, metres."""
    lane_spacing_m: float = setting(5.0, gt=0.0)
    """Distance between neighbouring lanes, metres."""
    point_spacing_m: float = setting(5.0, gt=0.0)
    """Distance between measurements along a lane, metres."""
    margin_m: float = setting(3.0, ge=0.0)
    """Keep measurements this far inside the map's edges, metres."""
    angle_deg: float = 0.0
    """Lane direction, degrees counter-clockwise from the map's x axis (east)."""

    def __post_init__(self) -> None:
        check_fields(self)


def lawnmower_path(problem: PlanningProblem, config: LawnmowerConfig) -> FloatArray:
    """``[n, 3]`` boustrophedon measurement positions inside the map shrunk by the margin.

    Lanes run along ``d = (cos θ, sin θ)`` at offsets ``k · lane_spacing`` along ``n = (−sin θ, cos θ)``,
    centred on the area; each lane is clipped to the inner rectangle and carries points every
    ``point_spacing`` centred on the clipped segment. Of the four ways to fly the pattern, the one starting
    nearest the problem's start position is chosen.
    """
    m = config.margin_m
    x0, y0, x1, y1 = m, m, problem.grid.width_m - m, problem.grid.height_m - m
    if x1 < x0 or y1 < y0:
        return np.empty((0, 3))
    t = math.radians(config.angle_deg)
    d = np.array([math.cos(t), math.sin(t)])
    n = np.array([-math.sin(t), math.cos(t)])
    corners = np.array([[x0, y0], [x1, y0], [x0, y1], [x1, y1]])
    v = corners @ n
    n_lanes = int(math.floor((v.max() - v.min()) / config.lane_spacing_m + 1e-9)) + 1
    offsets = (v.min() + v.max()) / 2 + (np.arange(n_lanes) - (n_lanes - 1) / 2) * config.lane_spacing_m
    lanes = []
    for k, off in enumerate(offsets):
        base = off * n
        # Slab clipping of base + u d against [x0, x1] × [y0, y1].
        lo, hi = -math.inf, math.inf
        for axis, (a, b) in enumerate(((x0, x1), (y0, y1))):
            if abs(d[axis]) < 1e-12:
                if not a - 1e-9 <= base[axis] <= b + 1e-9:
                    lo, hi = 1.0, 0.0
                continue
            u0, u1 = sorted(((a - base[axis]) / d[axis], (b - base[axis]) / d[axis]))
            lo, hi = max(lo, u0), min(hi, u1)
        if hi < lo - 1e-9:
            continue
        count = int(math.floor((hi - lo) / config.point_spacing_m + 1e-9)) + 1
        u = (lo + hi) / 2 + (np.arange(count) - (count - 1) / 2) * config.point_spacing_m
        lane = base[None, :] + u[:, None] * d[None, :]
        lanes.append(lane if k % 2 == 0 else lane[::-1])
    if not lanes:
        return np.empty((0, 3))
    xy = np.vstack(lanes)
    candidates = [xy, xy[::-1]]
    # Flying the lanes mirrored (each lane reversed) is the other pair of orderings.
    mirrored = np.vstack([lane[::-1] for lane in lanes])
    candidates += [mirrored, mirrored[::-1]]
    start = np.asarray(problem.config.start_m[:2])
    best = min(candidates, key=lambda c: float(np.linalg.norm(c[0] - start)))
    return np.column_stack([best, np.full(len(best), config.altitude_m)])


class LawnmowerPlanner:
    """A fixed coverage pattern, flown in order; the plan is the rest of the pattern that fits the budget.

    The planner keeps no memory: a vehicle on the pattern's point ``k`` continues with ``k + 1``; anywhere
    else it joins the pattern at its nearest point.
    """

    name: ClassVar[str] = "lawnmower"
    action_space: ClassVar[str] = "continuous"
    Config = LawnmowerConfig

    def __init__(self, problem: PlanningProblem, config: LawnmowerConfig) -> None:
        self.problem = problem
        self.config = config
        self.path_m = lawnmower_path(problem, config)
        self.path_m.setflags(write=False)

    def plan(self, state: PlanningState, rng: np.random.Generator) -> Plan:
        if len(self.path_m) == 0:
            return Plan(())
        d = distances_m(state.position_m, self.path_m)
        k = int(np.argmin(d))
        rest = self.path_m[k + 1:] if d[k] <= 1e-6 else self.path_m[k:]
        return Plan.of(rest[: affordable_prefix(self.problem, state.position_m, rest, state.budget_s)])


@dataclass(frozen=True)
class GreedyConfig:
    radius_m: float | None = setting(None, gt=0.0)
    """Valid actions within this distance; ``null``: the problem's ``radius_m``."""
    horizon: int = setting(1, ge=1)
    """Steps of the greedy chain returned as the plan (the first one is the one-step-lookahead choice)."""

    def __post_init__(self) -> None:
        check_fields(self)


def greedy_path(problem: PlanningProblem, state: PlanningState, horizon: int, radius_m: float) -> FloatArray:
    """``[≤ horizon, 3]``: repeatedly the valid lattice action of highest one-step reward.

    Between steps only the covariance evolves (the predicted measurement leaves the mean unchanged); the ROI
    is recomputed from the state's mean and the predicted variance. Stops early when nothing is reachable.
    """
    predicted = PredictedCovariance(state.belief.cov)
    mean = state.belief.mean
    position: Position = state.position_m
    budget = state.budget_s
    path: list[Position] = []
    for step in range(horizon):
        actions = np.flatnonzero(problem.valid_mask(position, budget, radius_m))
        if actions.size == 0:
            break
        roi = problem.roi_of(mean, predicted.variance)
        gains = np.array([predicted.gain(problem.action_model(int(a)), roi) for a in actions])
        costs = problem.cost_s(position, problem.lattice.positions[actions])
        best = int(np.argmax(problem.reward(gains, costs)))
        a = int(actions[best])
        if step + 1 < horizon:
            predicted, _ = predicted.after(problem.action_model(a), roi)
        budget -= float(costs[best])
        position = problem.lattice.position(a)
        path.append(position)
    return np.array(path, dtype=np.float64).reshape(-1, 3)


class GreedyPlanner:
    """One-step lookahead: the valid action with the highest reward (ROI trace reduction per unit cost)."""

    name: ClassVar[str] = "greedy"
    action_space: ClassVar[str] = "lattice"
    Config = GreedyConfig

    def __init__(self, problem: PlanningProblem, config: GreedyConfig) -> None:
        self.problem = problem
        self.config = config

    def plan(self, state: PlanningState, rng: np.random.Generator) -> Plan:
        return Plan.of(greedy_path(self.problem, state, self.config.horizon,
                                   _radius(self.problem, self.config.radius_m)))
