"""The evaluation harness: paired inputs, budget accounting, resampling and the summary."""

import itertools

import numpy as np
import pytest

from planning.evaluation import READOUTS, EvaluationSettings, compare, repetitions, runs_table
from planning.planner import make_planner
from planning.problem import PlanningProblem


def _fake_clock(step_s: float):  # noqa: ANN202 - a clock that advances by step_s per reading
    counter = itertools.count()
    return lambda: next(counter) * step_s


@pytest.fixture(scope="module")
def problem() -> PlanningProblem:
    return PlanningProblem.from_preset("ablation")


def test_paired_repetitions_give_every_planner_the_same_field_and_seeds(problem: PlanningProblem) -> None:
    settings = EvaluationSettings()
    a = list(repetitions(problem, 7, 3, settings))
    b = list(repetitions(problem, 7, 3, settings))
    for ra, rb in zip(a, b, strict=True):
        np.testing.assert_array_equal(ra.truth, rb.truth)
        assert ra.noise_seed.entropy == rb.noise_seed.entropy and ra.noise_seed.spawn_key == rb.noise_seed.spawn_key
    assert not np.array_equal(a[0].truth, a[1].truth)
    assert not np.array_equal(a[0].truth, next(repetitions(problem, 8, 1, settings)).truth)
    planners = [make_planner(n, problem) for n in ("random", "greedy")]
    comparison = compare(problem, planners, 7, 2, settings, _fake_clock(0.0))
    # Both planners start from the same prior metrics on the same field.
    for rep in range(2):
        first = [m.steps[0].metrics for m in comparison.missions if m.repetition == rep]
        assert first[0] == first[1]
        np.testing.assert_array_equal(comparison.fields[rep], a[rep].truth)


def test_same_seed_and_clock_reproduce_a_run_exactly(problem: PlanningProblem) -> None:
    run = [compare(problem, [make_planner("random", problem)], 3, 1, EvaluationSettings(), _fake_clock(0.01))
           for _ in range(2)]
    assert runs_table(run[0]) == runs_table(run[1])


def test_planning_time_is_charged_to_the_budget(problem: PlanningProblem) -> None:
    free = compare(problem, [make_planner("lawnmower", problem)], 1, 1, EvaluationSettings(), _fake_clock(0.0))
    # Each planner call reads the clock twice: 1.5 s charged per call.
    slow = compare(problem, [make_planner("lawnmower", problem)], 1, 1, EvaluationSettings(), _fake_clock(1.5))
    m_free, m_slow = free.missions[0], slow.missions[0]
    assert m_slow.waypoints < m_free.waypoints
    for s in m_slow.steps[1:]:
        assert s.planning_s == pytest.approx(1.5)
    last = m_slow.steps[-1]
    assert last.elapsed_s == pytest.approx(sum(s.planning_s + s.cost_s for s in m_slow.steps))
    assert last.elapsed_s <= problem.config.budget_s
    scaled = compare(problem, [make_planner("lawnmower", problem)], 1, 1,
                     EvaluationSettings(planning_time_scale=2.0), _fake_clock(0.75))
    assert [s.planning_s for s in scaled.missions[0].steps] == [s.planning_s for s in m_slow.steps]
    assert scaled.missions[0].planning_s[0] == pytest.approx(0.75)
    uncharged = compare(problem, [make_planner("lawnmower", problem)], 1, 1,
                        EvaluationSettings(charge_planning_time=False), _fake_clock(1.5))
    assert uncharged.missions[0].waypoints == m_free.waypoints


def test_curves_are_step_functions_on_the_common_grid(problem: PlanningProblem) -> None:
    comparison = compare(problem, [make_planner("greedy", problem)], 2, 1, EvaluationSettings(time_points=301),
                         _fake_clock(0.0))
    mission = comparison.missions[0]
    t = comparison.times_s
    assert t[0] == 0.0 and t[-1] == problem.config.budget_s and len(t) == 301
    curve = mission.curve("roi_trace", t)
    assert curve[0] == mission.steps[0].metrics.roi_trace
    assert curve[-1] == mission.steps[-1].metrics.roi_trace
    second = mission.steps[1]
    just_before = mission.curve("roi_trace", np.array([second.elapsed_s - 1e-6, second.elapsed_s]))
    assert just_before.tolist() == [mission.steps[0].metrics.roi_trace, second.metrics.roi_trace]
    assert np.all(np.diff(curve) <= 1e-9)  # the ROI trace never grows under updates


def test_summary_schema_and_values(problem: PlanningProblem) -> None:
    names = ("random", "lawnmower")
    comparison = compare(problem, [make_planner(n, problem) for n in names], 4, 3, EvaluationSettings(),
                         _fake_clock(0.002))
    summary = comparison.summary()
    assert list(summary) == list(names)
    for name in names:
        entry = summary[name]
        for metric in ("roi_trace", "roi_rmse"):
            assert set(entry[metric]) == set(READOUTS) == {"33", "67", "100"}
            for key, frac in READOUTS.items():
                values = [m.curve(metric, np.array([frac * 150.0]))[0] for m in comparison.of(name)]
                assert entry[metric][key]["mean"] == pytest.approx(np.mean(values))
                assert entry[metric][key]["std"] == pytest.approx(np.std(values))
            assert set(entry["initial"][metric]) == {"mean", "std"}
        assert entry["replan_ms_p50"] == pytest.approx(2.0)
        assert entry["replan_ms_p95"] == pytest.approx(2.0)
        assert entry["waypoints"] == pytest.approx(np.mean([m.waypoints for m in comparison.of(name)]))
        assert entry["roi_trace"]["100"]["mean"] < entry["initial"]["roi_trace"]["mean"]
    header, rows = runs_table(comparison)
    assert len(rows) == sum(m.waypoints + 1 for m in comparison.missions)
    assert header[:3] == ["planner", "repetition", "measurement"]


def test_peak_memory_is_restarted_before_and_read_after_every_mission(problem: PlanningProblem) -> None:
    class Probe:
        def __init__(self) -> None:
            self.calls: list[str] = []

        def reset(self) -> None:
            self.calls.append("reset")

        def peak_mb(self) -> float:
            self.calls.append("read")
            return 100.0 + len(self.calls)

    probe = Probe()
    comparison = compare(problem, [make_planner(n, problem) for n in ("random", "lawnmower")], 4, 2,
                         EvaluationSettings(), _fake_clock(0.002), memory=probe)
    assert probe.calls == ["reset", "read"] * 4
    assert [m.peak_rss_mb for m in comparison.missions] == [102.0, 104.0, 106.0, 108.0]
    summary = comparison.summary()
    assert summary["random"]["peak_rss_mb"] == 106.0 and summary["lawnmower"]["peak_rss_mb"] == 108.0
    unmeasured = compare(problem, [make_planner("random", problem)], 4, 1, EvaluationSettings(), _fake_clock(0.002))
    assert unmeasured.summary()["random"]["peak_rss_mb"] is None


def test_the_cli_probe_reads_and_restarts_this_process_peak() -> None:
    import sys

    from companion.commands.evaluate import ProcessPeakMemory

    probe = ProcessPeakMemory.if_available()
    if probe is None:
        assert not sys.platform.startswith("linux"), "Linux has VmHWM and /proc/self/clear_refs"
        pytest.skip("no restartable peak RSS on this platform")
    probe.reset()
    before = probe.peak_mb()
    block = np.ones(40_000_000 // 8)  # 40 MB touched
    grown = probe.peak_mb()
    del block
    probe.reset()
    assert before is not None and grown is not None and grown >= before + 35.0
    assert probe.peak_mb() < grown - 30.0  # type: ignore[operator]
