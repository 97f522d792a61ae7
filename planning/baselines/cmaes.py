"""CMA-ES informative path planner (Popović et al. 2020; paper §V-C; DESIGN §4).

Each replanning step optimises a ``H``-waypoint path ``ψ = (ψ_1 … ψ_H)`` in continuous space, the ``3H``
coordinates boxed to the map and the altitude range:

1. start from the greedy chain over the whole lattice (:func:`planning.baselines.simple.greedy_path`);
2. run CMA-ES (the ``cma`` package) for a fixed number of generations of ``λ`` offspring, initial
   coordinate-wise step sizes ``σ = (σ_x, σ_y, σ_z)``, maximising the path's information rate

       J(ψ) = Σ_{i ≤ k} [Tr_ROI(P_{i−1}) − Tr_ROI(P_i)] / Σ_{i ≤ k} (c(ψ_{i−1}, ψ_i) + c₀)

   where ``k`` is the longest prefix of ``ψ`` that fits the remaining budget, ``P_i`` the covariance predicted
   after the first ``i`` measurements, and ``c₀`` the problem's reward offset (so that ``J`` of one step is the
   reward of :mod:`planning.problem`); ``J = 0`` when even ``ψ_1`` does not fit;
3. keep the better of the optimised and the greedy path and return its affordable prefix; the vehicle flies
   its first waypoint.

Cost per step: ``(generations · λ + 1)`` evaluations of ``J``, each ``H − 1`` covariance predictions
(O(N² m)) and one trace reduction (O(N m k)), plus the greedy start (``H · A`` trace reductions).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import ClassVar

import cma
import numpy as np

from mapping.grid import FloatArray
from planning.baselines.simple import affordable_prefix, greedy_path
from planning.config import check_fields, setting
from planning.prediction import PredictedCovariance
from planning.problem import Plan, PlanningProblem, PlanningState


@dataclass(frozen=True)
class CmaesConfig:
    generations: int = setting(45, ge=1)
    """CMA-ES iterations per replanning step."""
    population: int = setting(12, ge=2)
    """Offspring per iteration (``λ``)."""
    step_sizes_m: tuple[float, float, float] = setting((4.0, 4.0, 3.0), gt=0.0)
    """Initial coordinate-wise standard deviations ``(σ_x, σ_y, σ_z)`` in metres."""
    horizon: int = setting(5, ge=1)
    """Waypoints per optimised path."""
    init_radius_m: float = setting(math.inf, gt=0.0)
    """Radius of the greedy initial chain; ``.inf``: the whole lattice within the budget."""

    def __post_init__(self) -> None:
        check_fields(self)


class CmaesPlanner:
    """Greedy initial path refined by CMA-ES in continuous space; see the module docstring."""

    name: ClassVar[str] = "cmaes"
    action_space: ClassVar[str] = "continuous"
    Config = CmaesConfig

    def __init__(self, problem: PlanningProblem, config: CmaesConfig) -> None:
        self.problem = problem
        self.config = config

    def path_value(self, state: PlanningState, path_m: FloatArray) -> float:
        """``J(ψ)`` of a path ``[H, 3]`` from ``state`` (see the module docstring)."""
        problem = self.problem
        mean = state.belief.mean
        predicted = PredictedCovariance(state.belief.cov)
        steps = np.linalg.norm(np.diff(np.vstack([np.asarray(state.position_m)[None, :], path_m]), axis=0), axis=1)
        costs = problem.flight.cost_s(steps)
        k = int(np.searchsorted(np.cumsum(costs), state.budget_s + 1e-9, side="right"))
        roi = problem.roi_of(mean, state.belief.variance)
        roi_varies = problem.config.roi_beta != 0.0
        total_gain = 0.0
        for i in range(k):
            model = problem.measurement_model(path_m[i])
            if i + 1 < k:
                predicted, gain = predicted.after(model, roi)
                if roi_varies:
                    roi = problem.roi_of(mean, predicted.variance)
            else:
                gain = predicted.gain(model, roi)
            total_gain += gain
        total_cost = float(costs[:k].sum()) + k * problem.config.reward_cost_offset_s
        return total_gain / total_cost if k > 0 and total_cost > 0 else 0.0

    def plan(self, state: PlanningState, rng: np.random.Generator) -> Plan:
        cfg, problem = self.config, self.problem
        init = greedy_path(problem, state, cfg.horizon, cfg.init_radius_m)
        if len(init) == 0:
            return Plan(())
        h = len(init)
        lo, hi = problem.bounds_m
        lower, upper = np.tile(lo, h), np.tile(hi, h)
        stds = np.tile(np.minimum(np.asarray(cfg.step_sizes_m), (hi - lo) / 2.0), h)
        es = cma.CMAEvolutionStrategy(
            init.ravel(), 1.0,
            {
                "bounds": [lower.tolist(), upper.tolist()],
                "popsize": cfg.population,
                "CMA_stds": stds.tolist(),
                # The generator passed in is the only source of randomness: no global seeding, no files.
                "randn": lambda lam, n: rng.standard_normal((lam, n)),
                "seed": math.nan,
                "verbose": -9,
                "verb_log": 0,
                "verb_disp": 0,
                "maxiter": cfg.generations,
            },
        )
        best_path, best_value = init, self.path_value(state, init)
        for _ in range(cfg.generations):
            offspring = es.ask()
            values = []
            for x in offspring:
                path = np.clip(np.asarray(x), lower, upper).reshape(h, 3)
                value = self.path_value(state, path)
                values.append(-value)
                if value > best_value:
                    best_path, best_value = path, value
            es.tell(offspring, values)
        n = affordable_prefix(problem, state.position_m, best_path, state.budget_s)
        return Plan.of(best_path[:n])
