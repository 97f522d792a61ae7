"""The evaluation harness with ``problem.gp.fit``: the same refit component as onboard, after every image, and the
calibrated prior of ``companion evaluate``."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from mapping import GPParams, RefitConfig, evaluate_map, refitted_belief
from planning.evaluation import EvaluationSettings, calibrated_prior, repetitions, run_mission
from planning.planner import make_planner
from planning.problem import GPConfig, PlanningProblem, preset

SETTINGS = EvaluationSettings(charge_planning_time=False)


def problem_with(fit: RefitConfig | None) -> PlanningProblem:
    return PlanningProblem(dataclasses.replace(preset("ablation"), budget_s=60.0, gp=GPConfig(0.05, 6.0, 0.5, fit)))


def test_refits_follow_the_schedule_and_each_map_is_the_refitted_prior_with_every_image() -> None:
    """Lawnmower flies the same path whatever the map, so the fixed and the refitted missions take the same
    images: identical up to the first refit, and after it the map is the refitted prior fused with them all."""
    fit = RefitConfig(after_images=4, every_images=3, restarts=0)
    fixed, refitted = problem_with(None), problem_with(fit)
    rep = next(repetitions(fixed, 5, 1, SETTINGS))
    a = run_mission(fixed, make_planner("lawnmower", fixed, None), rep, SETTINGS, lambda: 0.0)
    b = run_mission(refitted, make_planner("lawnmower", refitted, None), rep, SETTINGS, lambda: 0.0)
    assert a.refits == () and a.waypoints == b.waypoints >= 10
    assert [r.images for r in b.refits] == [n for n in range(1, b.waypoints + 1) if fit.due(n)]
    assert all(r.error is None for r in b.refits)
    for sa, sb in zip(a.steps[:4], b.steps[:4], strict=True):
        assert sa.metrics == sb.metrics
    assert b.steps[4].metrics.roi_rmse != a.steps[4].metrics.roi_rmse
    noise = np.random.default_rng(rep.noise_seed)
    models = [refitted.measurement_model(s.position_m) for s in b.steps[1:]]
    values = [m.simulate(rep.truth.ravel(), noise) for m in models]
    last = b.refits[-1]
    belief = refitted_belief(refitted.grid, last.prior, models[:last.images], values[:last.images])
    assert b.steps[last.images].metrics == evaluate_map(belief.mean, belief.cov, rep.truth.ravel())


class PriorProbe:
    """The lawnmower, rebuilt (and counted) each time the harness hands it a refitted prior."""

    name = "probe"
    action_space = "continuous"

    def __init__(self, problem: PlanningProblem, seen: list[GPParams]) -> None:
        self.problem, self.seen = problem, seen
        self.inner = make_planner("lawnmower", problem, None)

    def plan(self, state, rng):  # type: ignore[no-untyped-def]
        return self.inner.plan(state, rng)

    def with_prior(self, prior: GPParams) -> PriorProbe:
        self.seen.append(prior)
        return PriorProbe(self.problem.with_prior(prior), self.seen)


def test_after_each_refit_the_planner_plans_with_the_refitted_prior() -> None:
    fit = RefitConfig(after_images=4, every_images=3, restarts=0)
    problem = problem_with(fit)
    seen: list[GPParams] = []
    rep = next(repetitions(problem, 5, 1, SETTINGS))
    mission = run_mission(problem, PriorProbe(problem, seen), rep, SETTINGS, lambda: 0.0)
    assert len(mission.refits) >= 3 and mission.planner == "probe"
    assert seen == [r.prior for r in mission.refits if r.error is None]
    assert seen[-1] != problem.config.gp.params  # the refit moved σ², ℓ
    refitted = problem.with_prior(seen[-1])
    assert refitted.config.gp.params == seen[-1] and refitted.config.gp.fit == fit
    assert problem.with_prior(problem.config.gp.params) is problem


def test_given_fields_one_per_repetition() -> None:
    problem = problem_with(None)
    fields = np.random.default_rng(0).random((3, 10, 10))
    reps = list(repetitions(problem, 1, 3, SETTINGS, fields))
    assert [np.array_equal(r.truth, f) for r, f in zip(reps, fields, strict=True)] == [True] * 3
    with pytest.raises(ValueError, match="2 fields given for 3 repetitions"):
        list(repetitions(problem, 1, 3, SETTINGS, fields[:2]))


def test_calibrated_prior_fits_the_field_source_on_its_own_seed_stream() -> None:
    problem = problem_with(None)
    fit = calibrated_prior(problem, SETTINGS, 1, 8)
    assert fit.n_observations == 8 * 100 and 0.01 < fit.variance < 0.5 and fit.lengthscale_m > 4.0
    assert calibrated_prior(problem, SETTINGS, 1, 8) == fit  # seeded
    assert calibrated_prior(problem, SETTINGS, 2, 8) != fit
    raster = np.tile(np.linspace(0.0, 1.0, 10), (10, 1))
    ramp = calibrated_prior(problem, SETTINGS, 1, 8, raster)
    assert ramp.n_observations == 100 and ramp.params != GPParams()
