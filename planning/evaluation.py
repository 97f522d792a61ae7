"""Simulated missions and paired planner comparisons (DESIGN §10, paper §V-A). No MAVLink, no I/O.

A mission on a ground truth ``x`` (flat ``[N]``, values in [0, 1]):

1. the belief starts at the GP prior and the vehicle at the problem's start with the full budget ``B``;
   the metrics of the prior are recorded at effective time 0 (no image is taken at the start);
2. repeat: plan (the planner's wall-clock ``t_plan``, read from the injected ``clock``, times
   ``planning_time_scale``, is charged to the budget) → if the plan is empty, or its first waypoint costs more
   than what is left, the mission ends → fly there and measure (``c`` = flight + measurement time charged) →
   simulate the image through the sensor model ``z = H x + σ(h) ε`` → Kalman update → record the metrics of
   :func:`mapping.evaluate_map` over the evaluation ROI (ground truth ≥ μ_th).

So the effective mission time of measurement ``j`` is ``Σ_{i ≤ j} (t_plan,i + c_i) ≤ B``: planners never exceed
the budget, runtime included. Planning that would run past the budget is charged only up to ``B``.

Pairing: repetition ``r`` of a run with seed ``S`` draws its field, measurement noise and planner randomness
from ``SeedSequence([S, r])``; every planner gets the same three streams, so all planners fly the same field from
the same start with the same seeds, and a run is reproducible up to the wall-clock charged for planning
(inject a constant clock for exact reproducibility).

**Refit** (``problem.gp.fit`` set): after each image the mission's :class:`mapping.PriorRefit` is given it; when
a refit is due and succeeds, the belief becomes the refitted prior with every image so far fused again (as the
service does), before the metrics are recorded, and the planner is handed the refitted prior
(:func:`planning.planner.for_prior`: the learned planner rebuilds itself on it with ``follow_refit``, the
baselines read only the map). The fit's wall-clock is not charged to the budget (the service fuses images while
the vehicle flies); it is kept in :attr:`Mission.refits`.

**Calibrated prior** (:func:`calibrated_prior`): ML-II of ``σ², ℓ, μ₀`` on ``draws`` fields of the evaluation's
field source (random fields from their own seed stream, independent of the repetitions' fields, or the one
given raster), for every planner alike.

Curves are resampled on a common effective-time grid ``t_k = k B / (K − 1)`` as step functions (the map does
not change between images); read-outs are taken at 33 %, 67 % and 100 % of ``B``.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field, replace
from typing import Any, Protocol

import numpy as np

from mapping import FitResult, MapMetrics, PriorRefit, Refit, evaluate_map, fit_fields, gaussian_random_field, update
from mapping.grid import FloatArray
from planning.backends import Executor
from planning.config import check_fields, setting
from planning.planner import Planner, for_prior
from planning.problem import PlanningProblem, Position

Clock = Callable[[], float]
"""Returns seconds; only differences are used (``time.perf_counter`` in the CLI)."""


class PeakMemory(Protocol):
    """The process's peak resident memory, restartable (the CLI's: Linux ``VmHWM``, reset through
    ``/proc/self/clear_refs``); injected like the clock, so this module does no I/O."""

    def reset(self) -> None:
        """Start a new peak at the current resident size."""

    def peak_mb(self) -> float | None:
        """Peak resident MB since the last :meth:`reset` (``None``: not measurable here)."""

READOUTS: dict[str, float] = {"33": 1.0 / 3.0, "67": 2.0 / 3.0, "100": 1.0}
"""Read-out keys and their fractions of the budget."""

METRICS = ("roi_trace", "roi_rmse", "roi_wrmse", "roi_mll", "roi_wmll", "trace", "rmse")
"""Metrics recorded after every measurement (see :mod:`mapping.metrics`)."""


@dataclass(frozen=True)
class EvaluationSettings:
    """How missions are simulated and summarised (the ``evaluation:`` section of an evaluation config)."""

    field_alpha: float = setting(2.5, ge=0.0)
    """Spectral exponent of the random ground-truth fields."""
    measurement_noise: bool = True
    """Simulate sensor noise (``False``: noise-free images, the filter still assumes ``σ²(h)``)."""
    charge_planning_time: bool = True
    """Charge the planner's wall-clock to the budget (effective mission time)."""
    planning_time_scale: float = setting(1.0, ge=0.0)
    """Multiply the measured planning time by this before charging it: emulates a slower (> 1) onboard
    computer than the one running the evaluation. Reported runtimes stay the measured ones."""
    time_points: int = setting(151, ge=2)
    """Points of the common effective-time grid over ``[0, B]``."""
    max_measurements: int = setting(1000, ge=1)
    """Safety stop for a planner that never runs out of budget."""

    def __post_init__(self) -> None:
        check_fields(self)


@dataclass(frozen=True)
class Step:
    """The mission after one measurement (``index 0``: the prior at the start)."""

    index: int
    elapsed_s: float
    """Effective mission time when this map was reached."""
    planning_s: float
    """Planning time charged for this step (0 for the prior)."""
    cost_s: float
    """Flight and measurement time charged for this step (0 for the prior)."""
    position_m: Position
    metrics: MapMetrics


@dataclass(frozen=True)
class Mission:
    """One planner's mission on one field."""

    planner: str
    repetition: int
    steps: tuple[Step, ...]
    planning_s: tuple[float, ...]
    """Wall-clock of every call to the planner, the final one (which ended the mission) included."""
    end_reason: str
    """``"plan empty"``, ``"budget"`` (first waypoint no longer affordable after planning) or ``"limit"``."""
    refits: tuple[Refit, ...] = ()
    """The prior refits of the mission (``problem.gp.fit``), in order."""
    peak_rss_mb: float | None = None
    """Peak resident memory of the whole process during this mission (:class:`PeakMemory`), MB; ``None``
    when not measured."""

    @property
    def waypoints(self) -> int:
        """Measurements taken."""
        return len(self.steps) - 1

    def curve(self, metric: str, times_s: FloatArray) -> FloatArray:
        """``metric`` as a step function of effective time sampled at ``times_s``."""
        elapsed = np.array([s.elapsed_s for s in self.steps])
        values = np.array([getattr(s.metrics, metric) for s in self.steps])
        idx = np.searchsorted(elapsed, np.asarray(times_s) + 1e-9, side="right") - 1
        return values[np.clip(idx, 0, None)]


@dataclass(frozen=True)
class Repetition:
    """The shared inputs of one repetition: its ground truth and the seeds every planner gets."""

    index: int
    truth: FloatArray
    """``(rows, cols)`` ground truth, read-only."""
    noise_seed: np.random.SeedSequence
    planner_seed: np.random.SeedSequence


def repetitions(problem: PlanningProblem, seed: int, count: int, settings: EvaluationSettings,
                field_values: FloatArray | None = None) -> Iterator[Repetition]:
    """The paired inputs of repetitions ``0 … count − 1``; given fields replace the random ones: one
    ``(rows, cols)`` for every repetition, or ``(count, rows, cols)``, one each."""
    given = None if field_values is None else np.asarray(field_values, dtype=np.float64)
    if given is not None and given.ndim == 3 and len(given) != count:
        raise ValueError(f"evaluation: {len(given)} fields given for {count} repetitions")
    for r in range(count):
        field_seed, noise_seed, planner_seed = np.random.SeedSequence([seed, r]).spawn(3)
        if given is None:
            truth = gaussian_random_field(problem.grid, np.random.default_rng(field_seed), settings.field_alpha)
        else:
            truth = np.array(given[r] if given.ndim == 3 else given)
        truth.setflags(write=False)
        yield Repetition(r, truth, noise_seed, planner_seed)


CALIBRATION_STREAM = 0xCA11B
"""First entropy word of the calibration fields' seeds, so they never coincide with a repetition's field."""


def calibrated_prior(problem: PlanningProblem, settings: EvaluationSettings, seed: int, draws: int,
                     field_values: FloatArray | None = None) -> FitResult:
    """ML-II fit of the prior (``σ², ℓ, μ₀``) to the evaluation's field source: ``draws`` random fields from
    ``SeedSequence([CALIBRATION_STREAM, seed])`` (α = ``settings.field_alpha``), or the given raster."""
    if field_values is not None:
        fields = np.asarray(field_values, dtype=np.float64)[None]
    else:
        if draws < 1:
            raise ValueError(f"evaluation: the calibration needs ≥ 1 field draw, got {draws}")
        rng = np.random.default_rng(np.random.SeedSequence([CALIBRATION_STREAM, seed]))
        fields = np.array([gaussian_random_field(problem.grid, rng, settings.field_alpha) for _ in range(draws)])
    return fit_fields(problem.grid, fields, rng=np.random.default_rng(seed))


def run_mission(problem: PlanningProblem, planner: Planner, repetition: Repetition, settings: EvaluationSettings,
                clock: Clock) -> Mission:
    """Fly one mission (see the module docstring)."""
    truth = repetition.truth.ravel()
    plan_rng = np.random.default_rng(repetition.planner_seed)
    noise_rng = np.random.default_rng(repetition.noise_seed) if settings.measurement_noise else None
    state = problem.initial_state()
    gp = problem.config.gp
    fit = getattr(gp, "fit", None)  # a plain GPParams (no refit) is accepted too
    refit = PriorRefit(problem.grid, fit, gp.params) if fit is not None else None
    refits: list[Refit] = []
    budget = problem.config.budget_s
    steps = [Step(0, 0.0, 0.0, 0.0, state.position_m, evaluate_map(state.belief.mean, state.belief.cov, truth))]
    planning: list[float] = []
    name = planner.name
    end = "limit"
    while len(steps) <= settings.max_measurements:
        t0 = clock()
        plan = planner.plan(state, plan_rng)
        dt = max(0.0, clock() - t0)
        planning.append(dt)
        charged = min(dt * settings.planning_time_scale, state.budget_s) if settings.charge_planning_time else 0.0
        state = state.charged(charged)
        if plan.done:
            end = "plan empty"
            break
        target = plan.waypoints_m[0]
        _check_target(problem, planner, target)
        cost = float(problem.cost_s(state.position_m, np.asarray(target)))
        if cost > state.budget_s + 1e-9:
            end = "budget"
            break
        model = problem.measurement_model(target)
        z = model.simulate(truth, noise_rng)
        belief = update(state.belief, model, z)
        if refit is not None and (outcome := refit.add(model, z)) is not None:
            refits.append(outcome)
            if outcome.error is None:
                belief = refit.belief()
                planner = for_prior(planner, outcome.prior)  # it plans on the refitted map's prior
        state = state.advanced(belief, target, cost)
        steps.append(Step(len(steps), min(state.elapsed_s, budget), charged, cost, target,
                          evaluate_map(belief.mean, belief.cov, truth)))
    return Mission(name, repetition.index, tuple(steps), tuple(planning), end, tuple(refits))


def _check_target(problem: PlanningProblem, planner: Planner, target: Position) -> None:
    """A planner that breaks the contract stops the evaluation: its numbers would mean nothing."""
    if not problem.in_bounds(target):
        raise RuntimeError(f"planner {planner.name}: waypoint {target} is outside the map or altitude range")
    if getattr(planner, "action_space", "continuous") == "lattice" and problem.lattice.index_of(target) is None:
        raise RuntimeError(f"planner {planner.name}: waypoint {target} is not a lattice point")


@dataclass
class Comparison:
    """All missions of a paired comparison, in the order they were flown."""

    problem: PlanningProblem
    settings: EvaluationSettings
    planners: tuple[str, ...]
    missions: list[Mission] = field(default_factory=list)
    fields: list[FloatArray] = field(default_factory=list)
    """Ground truth of each repetition."""

    def of(self, planner: str) -> list[Mission]:
        return [m for m in self.missions if m.planner == planner]

    @property
    def times_s(self) -> FloatArray:
        """``[K]`` the common effective-time grid over ``[0, B]``."""
        return np.linspace(0.0, self.problem.config.budget_s, self.settings.time_points)

    def curves(self, planner: str, metric: str) -> FloatArray:
        """``[repetitions, K]`` of ``metric`` on the common grid."""
        return np.array([m.curve(metric, self.times_s) for m in self.of(planner)])

    def summary(self) -> dict[str, Any]:
        """Per planner: read-outs (mean, std over repetitions), initial values, runtime percentiles, waypoints."""
        budget = self.problem.config.budget_s
        out: dict[str, Any] = {}
        for name in self.planners:
            missions = self.of(name)
            entry: dict[str, Any] = {"repetitions": len(missions)}
            for metric in METRICS:
                at = {key: np.array([m.curve(metric, np.array([frac * budget]))[0] for m in missions])
                      for key, frac in READOUTS.items()}
                entry[metric] = {key: _mean_std(v) for key, v in at.items()}
            entry["initial"] = {metric: _mean_std(np.array([getattr(m.steps[0].metrics, metric)
                                                            for m in missions])) for metric in METRICS}
            runtimes_ms = np.array([t for m in missions for t in m.planning_s]) * 1000.0
            entry["replan_ms_p50"] = _finite(np.percentile(runtimes_ms, 50)) if runtimes_ms.size else None
            entry["replan_ms_p95"] = _finite(np.percentile(runtimes_ms, 95)) if runtimes_ms.size else None
            entry["replan_calls"] = int(runtimes_ms.size)
            waypoints = np.array([m.waypoints for m in missions], dtype=np.float64)
            entry["waypoints"] = _finite(waypoints.mean()) if waypoints.size else None
            entry["waypoints_std"] = _finite(waypoints.std()) if waypoints.size else None
            entry["planning_share"] = _finite(np.mean([sum(s.planning_s for s in m.steps) / budget
                                                       for m in missions])) if missions else None
            entry["end_reasons"] = {r: sum(m.end_reason == r for m in missions)
                                    for r in sorted({m.end_reason for m in missions})}
            if any(m.refits for m in missions):
                entry["refits"] = _refit_summary(missions)
            peaks = [m.peak_rss_mb for m in missions if m.peak_rss_mb is not None]
            entry["peak_rss_mb"] = max(peaks) if peaks else None
            out[name] = entry
        return out


def _refit_summary(missions: Sequence[Mission]) -> dict[str, Any]:
    """Refits per mission, failures, the prior each mission ended with (mean, std) and the fits' wall-clock."""
    refits = [r for m in missions for r in m.refits]
    final = [m.refits[-1].prior for m in missions if m.refits]
    return {"per_mission": len(refits) / len(missions), "failed": sum(r.error is not None for r in refits),
            "at_bounds": sum(bool(r.at_bounds) for r in refits),
            "final_variance": _mean_std(np.array([p.variance for p in final])),
            "final_lengthscale_m": _mean_std(np.array([p.lengthscale_m for p in final])),
            "fit_ms_p50": _finite(np.percentile([r.fit_s * 1000.0 for r in refits], 50))}


def _finite(x: float | np.floating) -> float | None:
    x = float(x)
    return x if math.isfinite(x) else None


def _mean_std(values: FloatArray) -> dict[str, float | None]:
    if values.size == 0:
        return {"mean": None, "std": None}
    return {"mean": _finite(np.mean(values)), "std": _finite(np.std(values))}


def compare(problem: PlanningProblem, planners: Sequence[Planner], seed: int, count: int,
            settings: EvaluationSettings, clock: Clock, field_values: FloatArray | None = None,
            progress: Callable[[Mission], None] | None = None, executor: Executor | None = None,
            memory: PeakMemory | None = None) -> Comparison:
    """Fly every planner on every repetition (interleaved, so load changes hit all planners alike); with an
    ``executor``, in its workers (:func:`fly_all`).

    ``memory`` (here only, not with an executor): the peak is restarted before each mission and read after it
    (``Mission.peak_rss_mb``); it is the whole process's, so it includes what every planner holds (models,
    caches) besides the one flying."""
    result = Comparison(problem, settings, tuple(p.name for p in planners))
    reps = list(repetitions(problem, seed, count, settings, field_values))
    result.fields.extend(rep.truth for rep in reps)
    if executor is not None:
        missions: Iterator[Mission] = fly_all(problem, planners, reps, settings, clock, executor)
    else:
        def measured() -> Iterator[Mission]:
            for rep in reps:
                for planner in planners:
                    if memory is not None:
                        memory.reset()
                    mission = run_mission(problem, planner, rep, settings, clock)
                    yield mission if memory is None else replace(mission, peak_rss_mb=memory.peak_mb())
        missions = measured()
    for mission in missions:
        result.missions.append(mission)
        if progress is not None:
            progress(mission)
    return result


def fly_all(problem: PlanningProblem, planners: Sequence[Planner], reps: Sequence[Repetition],
            settings: EvaluationSettings, clock: Clock, executor: Executor | None = None) -> Iterator[Mission]:
    """Every planner on every repetition, in that order: here with ``clock``, or as :func:`fly_mission` payloads
    on ``executor`` (:mod:`planning.backends`), where each worker rebuilds the planner from its ``config``
    (``make_planner(kind, problem, config)``, ``kind`` defaulting to ``name``) and times it with its own
    ``time.perf_counter``. Each mission's seeds are in its repetition, so only the planning time charged to
    the budget depends on where it ran."""
    if executor is None:
        return (run_mission(problem, p, rep, settings, clock) for rep in reps for p in planners)
    from planning.config import to_mapping

    payloads = [{"problem": to_mapping(problem.config), "kind": getattr(p, "kind", p.name), "name": p.name,
                 "config": p.config, "repetition": rep, "settings": settings}  # type: ignore[attr-defined]
                for rep in reps for p in planners]
    return executor.map(fly_mission, payloads)


_PLANNERS: dict[str, tuple[PlanningProblem, Planner]] = {}


def fly_mission(payload: dict[str, Any]) -> Mission:
    """Worker entry point of :func:`fly_all`: one mission; the problem and planner are built once per process."""
    import dataclasses
    import json
    import time

    from planning.config import from_mapping, to_mapping
    from planning.planner import make_planner
    from planning.problem import ProblemConfig

    key = json.dumps([payload["problem"], payload["kind"], to_mapping(payload["config"])], sort_keys=True,
                     default=str)
    if key not in _PLANNERS:
        problem = PlanningProblem(from_mapping(ProblemConfig, payload["problem"], path="problem"))
        _PLANNERS[key] = problem, make_planner(payload["kind"], problem, payload["config"])
    problem, planner = _PLANNERS[key]
    mission = run_mission(problem, planner, payload["repetition"], payload["settings"], time.perf_counter)
    return dataclasses.replace(mission, planner=payload["name"])


def runs_table(comparison: Comparison) -> tuple[list[str], list[list[Any]]]:
    """Header and rows of ``runs.csv``: one row per (planner, repetition, measurement)."""
    header = ["planner", "repetition", "measurement", "elapsed_s", "planning_s", "cost_s", "x_m", "y_m", "z_m",
              *METRICS, "roi_cells"]
    rows = []
    for m in comparison.missions:
        for s in m.steps:
            rows.append([m.planner, m.repetition, s.index, round(s.elapsed_s, 6), round(s.planning_s, 6),
                         round(s.cost_s, 6), *(round(v, 4) for v in s.position_m),
                         *(float(getattr(s.metrics, k)) for k in METRICS), s.metrics.roi_cells])
    return header, rows
