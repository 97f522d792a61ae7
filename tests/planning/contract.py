"""The planner contract, reusable: every planner must pass :func:`check_planner_contract`.

A new planner joins the suite by adding its name (and, if it is slow, small settings) to
``tests/planning/test_planner_contract.py``.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np

from mapping import update
from planning.evaluation import EvaluationSettings, repetitions, run_mission
from planning.planner import Planner, make_planner
from planning.problem import Plan, PlanningProblem, PlanningState


def _states(problem: PlanningProblem, rng: np.random.Generator) -> list[PlanningState]:
    """The start, a mid-mission state with data fused and a low budget, and a state on a lattice point."""
    start = problem.initial_state()
    truth = rng.uniform(0.0, 1.0, problem.grid.n_cells)
    belief = start.belief
    for a in (5, problem.lattice.size // 2, problem.lattice.size - 7):
        model = problem.action_model(a)
        belief = update(belief, model, model.simulate(truth, rng))
    mid = start.advanced(belief, problem.lattice.position(problem.grid.n_cells // 2), 120.0)
    lattice = PlanningState(belief, problem.lattice.position(problem.lattice.size - 1), 40.0, 110.0)
    return [start, mid, lattice]


def _assert_plan_valid(problem: PlanningProblem, planner: Planner, state: PlanningState, plan: Plan) -> None:
    assert isinstance(plan, Plan)
    assert not plan.done, f"{planner.name}: empty plan with {state.budget_s} s left"
    position, budget = state.position_m, state.budget_s
    for k, wp in enumerate(plan.waypoints_m):
        assert problem.in_bounds(wp), f"{planner.name}: waypoint {wp} out of bounds"
        if planner.action_space == "lattice":
            a = problem.lattice.index_of(wp)
            assert a is not None, f"{planner.name}: waypoint {wp} is not a lattice point"
            if k == 0:
                assert problem.valid_mask(position, budget, _radius(problem, planner))[a], (
                    f"{planner.name}: first waypoint {wp} is not a valid next action from {position}"
                )
        cost = float(problem.cost_s(position, np.asarray(wp)))
        assert cost <= budget + 1e-9, f"{planner.name}: waypoint {k} costs {cost} s with {budget} s left"
        position, budget = wp, budget - cost


def _radius(problem: PlanningProblem, planner: Planner) -> float:
    r = getattr(getattr(planner, "config", None), "radius_m", None)
    return problem.config.radius_m if r is None else float(r)


def _snapshot(state: PlanningState) -> tuple[Any, ...]:
    return (state.belief.mean.copy(), state.belief.cov.copy(), state.position_m, state.budget_s, state.elapsed_s,
            len(state.history))


def check_planner_contract(name: str, settings: Mapping[str, Any] | None = None, preset: str = "ablation") -> None:
    """Every rule of the planner interface (:mod:`planning.planner`) for planner ``name``."""
    problem = PlanningProblem.from_preset(preset)
    planner = make_planner(name, problem, settings)
    assert planner.name == name
    assert planner.action_space in ("lattice", "continuous")
    for i, state in enumerate(_states(problem, np.random.default_rng(11))):
        before = _snapshot(state)
        plan = planner.plan(state, np.random.default_rng(i))
        _assert_plan_valid(problem, planner, state, plan)
        # Does not mutate what it was given; the arrays stay read-only.
        after = _snapshot(state)
        np.testing.assert_array_equal(before[0], after[0])
        np.testing.assert_array_equal(before[1], after[1])
        assert before[2:] == after[2:]
        assert not state.belief.cov.flags.writeable and not state.belief.mean.flags.writeable
        # Deterministic under a seed, also for a fresh instance.
        again = make_planner(name, problem, settings).plan(state, np.random.default_rng(i))
        assert again == plan, f"{planner.name}: same state and seed gave {again} and {plan}"
    # Exhausted budget: nothing is reachable, the plan is empty.
    start = problem.initial_state()
    for budget in (0.0, 1e-3, -5.0):
        exhausted = PlanningState(start.belief, start.position_m, budget, 150.0 - budget)
        assert planner.plan(exhausted, np.random.default_rng(0)).done, f"{name}: plan with {budget} s left"


def check_mission_within_budget(name: str, settings: Mapping[str, Any] | None = None, budget_s: float = 30.0,
                                preset: str = "ablation") -> None:
    """A whole simulated mission, planning wall-clock charged, never spends more than the budget."""
    import time

    from planning.config import replace_from_mapping
    from planning.problem import preset as get_preset

    problem = PlanningProblem(replace_from_mapping(get_preset(preset), {"budget_s": budget_s}))
    planner = make_planner(name, problem, settings)
    rep = next(repetitions(problem, 5, 1, EvaluationSettings()))
    mission = run_mission(problem, planner, rep, EvaluationSettings(), time.perf_counter)
    spent = sum(s.planning_s + s.cost_s for s in mission.steps) + mission.planning_s[-1]
    assert mission.waypoints >= 1
    assert mission.steps[-1].elapsed_s <= budget_s + 1e-9
    assert spent <= budget_s + 1e-9, f"{name}: spent {spent} s of {budget_s} s"
    elapsed = [s.elapsed_s for s in mission.steps]
    assert elapsed == sorted(elapsed)
    assert isinstance(mission.steps[-1].metrics.roi_trace, float)
