"""``companion retrain``: ML-II from logged images, worlds from logs, the mix, the decision, errors, a smoke run."""

from __future__ import annotations

import hashlib
import json
import math
import os
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from companion.cli import main
from companion.missionlog import MissionLogWriter, read_log
from companion.retrain import decide, empty_roi_hint, read_missions
from mapping import CameraModel, GPParams, Grid, fit_hyperparameters, load_raster, prior_covariance
from planning.alphazero.logworlds import (
    FinetuneConfig,
    WorldConfig,
    episode_truths,
    holdout_starts,
    mission_worlds,
    observations,
    prior_fields,
    site_worlds,
)
from planning.alphazero.model import load_model
from tests.logs.conftest import Flown

REPO = Path(__file__).resolve().parents[2]


def write_log(directory: Path, grid: Grid, truth: np.ndarray, poses: list[tuple[float, float, float]],
              rng: np.random.Generator, version: int | None = None) -> Path:
    """A mission log as the service writes it (header, one ``measurement`` record per image, ``end``)."""
    header = {"config": {"problem": {}}, "planner": "greedy",
              "grid": {"rows": grid.rows, "cols": grid.cols, "resolution_m": grid.resolution_m},
              "gp": {"variance": 1.82, "lengthscale_m": 3.67, "mean": 0.5}}
    if version is not None:
        header["version"] = version
    camera = CameraModel()
    with MissionLogWriter(directory, header, fsync=False) as w:
        for pose in poses:
            m = camera.measurement_model(grid, *pose)
            w.append("measurement", {"pose_m": list(pose), "cells": m.cells, "h": m.h, "z": m.simulate(truth, rng),
                                     "noise_variance": m.noise_variance, "altitude_m": m.altitude_m})
        w.append("end", {"reason": "test"})
    return directory


def test_ml2_fit_on_logged_images_recovers_known_hyperparameters_within_15_percent(tmp_path: Path) -> None:
    """Six missions over six GP draws (σ² 0.5, ℓ 4 m), each a 4 × 4 survey at 8 m and four images between its
    lines (cells seen twice tell noise from signal), through the camera model and the mission log; the images of
    each log form one dataset of the joint ML-II fit."""
    rng = np.random.default_rng(5)
    grid = Grid(15, 15, 2.5)
    variance, lengthscale_m = 0.5, 4.0
    chol = np.linalg.cholesky(prior_covariance(grid, GPParams(variance, lengthscale_m)) + 1e-10 * np.eye(225))
    poses = [(x, y, 8.0) for y in (5.0, 15.0, 25.0, 33.75) for x in (5.0, 15.0, 25.0, 33.75)]
    poses += [(10.0, 10.0, 8.0), (20.0, 20.0, 8.0), (30.0, 30.0, 8.0), (10.0, 30.0, 8.0)]
    for k in range(6):
        write_log(tmp_path / f"m{k}", grid, 0.5 + chol @ rng.standard_normal(225), poses, rng)
    missions, warnings = read_missions([tmp_path / f"m{k}" for k in range(6)])
    assert len(missions) == 6 and warnings == []
    data = [observations(m.data.models, m.data.values) for m in missions]
    assert all(d.h.shape == (len(d.z), 225) and len(d.z) == 289 for d in data)
    fit = fit_hyperparameters(grid, data, rng=np.random.default_rng(0), restarts=1)
    assert fit.variance == pytest.approx(variance, rel=0.15)
    assert fit.lengthscale_m == pytest.approx(lengthscale_m, rel=0.15)
    assert fit.noise_variance == pytest.approx(CameraModel().noise_variance(8.0), rel=0.15)
    assert fit.mean == pytest.approx(0.5, abs=0.15)


def test_observations_stack_images_over_the_union_of_their_cells() -> None:
    grid = Grid(10, 10, 4.0)
    camera = CameraModel()
    a, b = camera.measurement_model(grid, 6, 6, 8), camera.measurement_model(grid, 14, 6, 14)
    truth = np.random.default_rng(0).random(100)
    obs = observations([a, b], [a.simulate(truth, None), b.simulate(truth, None)])
    assert np.array_equal(obs.cells, np.union1d(a.cells, b.cells))
    dense = np.zeros((len(obs.z), 100))
    dense[:, obs.cells] = obs.h
    np.testing.assert_allclose(dense @ truth, obs.z, rtol=0, atol=1e-12)


def test_worlds_are_the_logged_mean_and_perturbations_tied_to_the_measurements(missions: list[Flown]) -> None:
    (mission,), _ = read_missions([missions[0].directory])
    grid = mission.problem.grid
    worlds = mission_worlds(grid, mission.data, mission.problem.gp, WorldConfig(worlds=40, holdout=3), 7, 0)
    assert worlds.train.shape == (40, grid.n_cells) and worlds.holdout.shape == (3, grid.n_cells)
    np.testing.assert_array_equal(worlds.train[0], np.clip(missions[0].belief.mean, 0.0, 1.0))
    assert worlds.train.min() >= 0.0 and worlds.train.max() <= 1.0
    assert not np.isclose(worlds.holdout[:, None, :], worlds.train[None, 1:, :]).all(axis=2).any()
    seen = np.unique(np.concatenate([m.cells for m in mission.data.models]))
    unseen = np.setdiff1d(np.arange(grid.n_cells), seen)
    assert unseen.size > 0
    spread = np.abs(worlds.train[1:] - worlds.train[0]).mean(axis=0)
    assert spread[unseen].mean() > 1.5 * spread[seen].mean()  # perturbed most where nobody looked
    again = mission_worlds(grid, mission.data, mission.problem.gp, WorldConfig(worlds=40, holdout=3), 7, 0)
    np.testing.assert_array_equal(again.holdout, worlds.holdout)
    assert 0.0 < worlds.fitted.variance and 0.0 < worlds.fitted.lengthscale_m


def test_site_worlds_fit_all_logs_together_and_keep_what_any_of_them_measured(missions: list[Flown],
                                                                              field_file: Path) -> None:
    read, _ = read_missions([m.directory for m in missions])
    grid = read[0].problem.grid
    site = site_worlds(grid, [m.data for m in read], read[0].problem.gp, WorldConfig(), 7, 30, 4)
    assert site.train.shape == (30, grid.n_cells) and site.holdout.shape == (4, grid.n_cells)
    assert site.fitted.n_observations == sum(int(sum(x.n_measurements for x in m.data.models)) for m in read)
    np.testing.assert_array_equal(site.train[0], site.mean)
    seen = np.unique(np.concatenate([x.cells for m in read for x in m.data.models]))
    unseen = np.setdiff1d(np.arange(grid.n_cells), seen)
    assert seen.size >= max(np.unique(np.concatenate([x.cells for x in m.data.models])).size for m in read)
    spread = np.abs(site.train[1:] - site.mean).mean(axis=0)
    if unseen.size:
        assert spread[unseen].mean() > 1.5 * spread[seen].mean()
    truth = load_raster(field_file, grid).ravel()  # the SITL's ground truth (north-up file, south-first map)
    site_error = np.sqrt(np.mean((site.mean[seen] - truth[seen]) ** 2))
    prior_error = np.sqrt(np.mean((site.fitted.mean - truth[seen]) ** 2))
    assert site_error < 0.7 * prior_error  # what the missions measured is in the worlds
    again = site_worlds(grid, [m.data for m in read], read[0].problem.gp, WorldConfig(), 7, 30, 4)
    np.testing.assert_array_equal(again.holdout, site.holdout)
    assert not np.isclose(site.holdout[:, None, :], site.train[None, 1:, :]).all(axis=2).any()


def test_prior_fields_have_the_prior_s_mean_variance_and_correlation() -> None:
    grid = Grid(15, 15, 2.5)
    prior = GPParams(0.02, 6.0, 0.5)  # small enough that clipping to [0, 1] hardly happens
    fields = prior_fields(grid, prior, 400, np.random.default_rng(3))
    assert fields.shape == (400, grid.n_cells) and fields.min() >= 0.0 and fields.max() <= 1.0
    assert abs(fields.mean() - 0.5) < 0.02
    assert fields.var(axis=0).mean() == pytest.approx(0.02, rel=0.1)
    cov = prior_covariance(grid, prior)
    empirical = np.cov(fields.T)
    assert np.abs(empirical - cov).max() < 0.3 * prior.variance


def test_held_out_missions_start_at_the_mission_start_and_on_the_edge() -> None:
    from planning.problem import PlanningProblem

    problem = PlanningProblem.from_preset("benchmark")
    starts = holdout_starts(problem, 6, 1)
    assert starts[0::2] == [problem.config.start_m] * 3
    g = problem.grid
    for x, y, z in starts[1::2]:
        col, row = int(x // g.resolution_m), int(y // g.resolution_m)
        assert row in (0, g.rows - 1) or col in (0, g.cols - 1)
        assert z in problem.config.altitudes_m
    assert len(set(starts[1::2])) > 1 and holdout_starts(problem, 6, 1) == starts


def test_episode_start_honours_the_share_of_mission_starts() -> None:
    from planning.alphazero.selfplay import EpisodeConfig, episode_start
    from planning.problem import PlanningProblem

    problem = PlanningProblem.from_preset("benchmark")
    rng = np.random.default_rng(0)
    starts = [episode_start(problem, EpisodeConfig(problem_start=0.5), rng) for _ in range(400)]
    share = np.mean([s == problem.config.start_m for s in starts])
    assert 0.42 < share < 0.58
    assert all(episode_start(problem, EpisodeConfig(random_start=False), rng) == problem.config.start_m
               for _ in range(5))
    assert not any(episode_start(problem, EpisodeConfig(), rng) == problem.config.start_m for _ in range(50))


def test_episode_mix_takes_log_worlds_in_turn_and_random_fields_for_the_rest() -> None:
    worlds = np.arange(3 * 4, dtype=np.float64).reshape(3, 4)
    config = FinetuneConfig(episodes=8, log_share=0.25)
    first, second = episode_truths(worlds, config, 0), episode_truths(worlds, config, 1)
    assert [t is None for t in first] == [False, False] + [True] * 6
    assert [float(t[0]) for t in first[:2] + second[:2] if t is not None] == [0.0, 4.0, 8.0, 0.0]
    assert all(t is None for t in episode_truths(worlds, FinetuneConfig(episodes=4, log_share=0.0), 0))


def training_search(problem, model_file: Path, **settings):  # type: ignore[no-untyped-def]
    """A training search of the tiny model on ``problem``."""
    from planning.alphazero.features import FeatureEncoder
    from planning.alphazero.inference import make_evaluator
    from planning.alphazero.search import SearchConfig, TreeSearch

    model = load_model(model_file)
    encoder = FeatureEncoder(problem, model.config.architecture.encoding)
    return TreeSearch(problem, encoder, make_evaluator(model.net, encoder.shape, "torch"),
                      SearchConfig(training=True, **settings))


def test_self_play_flies_the_given_world(tiny_model_file: Path) -> None:
    from planning.alphazero.selfplay import EpisodeConfig, play_episode
    from planning.problem import PlanningProblem

    problem = PlanningProblem.from_preset("ablation")
    search = training_search(problem, tiny_model_file, simulations=2)
    config = EpisodeConfig(max_steps=2, prior_perturbation=0.0)
    low = play_episode(problem, search, config, np.random.default_rng(0), np.full(100, 0.1))
    high = play_episode(problem, search, config, np.random.default_rng(0), np.full(100, 0.9))
    assert low.initial_roi_trace == 0.0  # nothing reaches the ROI threshold in that world
    assert high.initial_roi_trace == pytest.approx(100 * 1.82)


def test_decision_keeps_a_worse_model_only_when_forced() -> None:
    assert decide(True, False) == (True, "written")
    write, why = decide(False, False)
    assert not write and "worse" in why and "--force" in why
    assert decide(False, True)[0] is True


def _fail(argv: list[str], capsys: pytest.CaptureFixture[str]) -> str:
    assert main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and err.startswith("companion retrain: ")
    return err


def test_retraining_costs_legs_as_the_mission_flew_them_not_as_configured(missions: list[Flown],
                                                                          tmp_path: Path) -> None:
    """The problem retraining plans with has the flight model the companion had at the mission's end: the
    vehicle's profile from its own limits (``flight_model``) plus the leg correction fitted to the ``leg``
    records, as the live planner costed legs; a log with neither keeps the configured ``problem.flight``."""
    from companion.flightparams import profile_of
    from companion.legtime import LegTimeModel
    from planning.problem import FlightModel

    [mission], _ = read_missions([missions[0].directory])
    log = read_log(missions[0].directory)
    [record] = log.of_kind("flight_model")
    profile = profile_of(record)
    assert profile is not None
    legs = LegTimeModel()
    for leg in log.of_kind("leg"):
        legs.add(leg["distance_m"], leg["flown_s"] - leg["model_s"])
    assert legs.legs >= 3
    c0, c1 = legs.coefficients()
    flight = mission.problem.flight
    assert mission.flight_source == "vehicle+legs"
    assert (flight.max_speed_m_s, flight.acceleration_m_s2, flight.jerk_m_s3) == \
        (profile.max_speed_m_s, profile.acceleration_m_s2, profile.jerk_m_s3)
    assert flight.overhead_s == pytest.approx(profile.overhead_s + c0, abs=1e-12)
    assert flight.overhead_s_per_m == pytest.approx(profile.overhead_s_per_m + c1, abs=1e-12)
    assert flight != FlightModel()  # the configured default: not what the mission flew
    rng = np.random.default_rng(0)
    poses = [(3.0, 3.0, 8.0), (6.0, 7.0, 8.0), (4.0, 9.0, 8.0)]
    bare = write_log(tmp_path / "bare", Grid(10, 10, 4.0), rng.random(100), poses, rng)
    [plain], _ = read_missions([bare])
    assert plain.flight_source == "configured" and plain.problem.flight == FlightModel()


def test_wrong_geometry_and_version_are_one_line_errors_naming_the_log(
        missions: list[Flown], tiny_model_file: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    rng = np.random.default_rng(0)
    small = Grid(6, 5, 2.0)
    poses = [(3.0, 3.0, 8.0), (6.0, 7.0, 8.0), (4.0, 9.0, 8.0)]
    other = write_log(tmp_path / "other-map", small, rng.random(30), poses, rng)
    base = ["retrain", "--model", str(tiny_model_file), "--out", str(tmp_path / "out"), "--logs"]
    err = _fail([*base, str(missions[0].directory), str(other)], capsys)
    assert str(other) in err and "6×5 grid of 2 m cells" in err and "one map geometry" in err
    newer = write_log(tmp_path / "newer", small, rng.random(30), poses, rng, version=99)
    err = _fail([*base, str(newer)], capsys)
    assert str(newer) in err and "version 99" in err
    older = write_log(tmp_path / "older", small, rng.random(30), poses, rng, version=0)
    err = _fail([*base, str(older)], capsys)
    assert str(older) in err and "format version 0" in err
    err = _fail([*base, str(tmp_path / "nowhere")], capsys)
    assert "does not exist" in err
    assert "--mix must be ≤ 1" in _fail([*base, str(older), "--mix", "1.5"], capsys)
    lattice = tmp_path / "lattice.yaml"
    lattice.write_text("altitudes_m: [10.0, 14.0]\n")  # a `companion train` key: the logs fix the lattice here
    assert "train.altitudes_m is [10.0, 14.0], but retraining plays each logged mission on its own lattice" \
        in _fail([*base, str(missions[0].directory), "--config", str(lattice)], capsys)
    assert not (tmp_path / "out" / "model.pt").exists()


@pytest.mark.slow  # ~12 s: a whole `companion retrain` process; CI runs it in its slow step
def test_retrain_smoke_run_in_a_subprocess(missions: list[Flown], tiny_model_file: Path, tmp_path: Path) -> None:
    config = tmp_path / "tiny.yaml"
    config.write_text("simulations: 3\nbatch_size: 16\nepisode: {max_steps: 5}\n")
    out = tmp_path / "retrained"
    env = {**os.environ, "OPENBLAS_NUM_THREADS": "1", "OMP_NUM_THREADS": "1"}
    cmd = [sys.executable, "-m", "companion.cli", "retrain", "--logs", *(str(m.directory) for m in missions),
           "--model", str(tiny_model_file), "--out", str(out), "--iterations", "1", "--episodes", "4",
           "--worlds", "3", "--holdout", "1", "--mix", "0.5", "--eval-simulations", "3", "--workers", "1",
           "--config", str(config), "--force"]
    done = subprocess.run(cmd, cwd=REPO, env=env, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    assert "final ROI uncertainty" in done.stdout and "ML-II fit" in done.stderr
    model = load_model(out / "model.pt")
    assert model.provenance["iterations_done"] == 1
    retrained = model.provenance["retrained"][-1]
    assert [entry["log"] for entry in retrained["logs"]] == [str(m.directory) for m in missions]
    for entry, m in zip(retrained["logs"], missions, strict=True):
        assert entry["sha256"] == hashlib.sha256((m.directory / "mission.log").read_bytes()).hexdigest()
    assert retrained["recipe"]["finetune"]["prior"] == "site" and "workers" not in retrained["recipe"]["train"]
    assert retrained["wall_s"] > 0 and retrained["prior"]["variance"] == pytest.approx(
        json.loads((out / "report.json").read_text())["site"]["fit"]["variance"])
    report = json.loads((out / "report.json").read_text())
    assert [m["log"] for m in report["missions"]] == [str(m.directory) for m in missions]
    for m, flown in zip(report["missions"], missions, strict=True):
        assert m["images"] == flown.summary["measurements"]
        assert all(math.isfinite(m["fit"][k]) and m["fit"][k] > 0 for k in ("variance", "lengthscale_m"))
    evaluation = report["evaluation"]
    assert evaluation["worlds"] == 2 and len(evaluation["per_world"]) == 2
    paired = evaluation["paired"]["roi_trace"]
    assert paired["difference_mean"] == pytest.approx(paired["after"] - paired["before"])
    assert set(evaluation["summary"]) == {"before", "after"}
    assert report["finetune"]["iterations_log"][0]["log_episodes"] == 2
    assert report["model_out"] == str(out / "model.pt") and report["decision"].startswith("written")
    assert (out / "report.png").stat().st_size > 20_000
    assert not list(out.glob(".candidate-*"))
    assert read_log(missions[0].directory).finished  # the logs are read, never written


def test_the_control_fine_tunes_on_the_generic_prior_without_log_worlds(missions: list[Flown], tiny_model_file: Path,
                                                                        tmp_path: Path) -> None:
    config = tmp_path / "tiny.yaml"
    config.write_text("simulations: 3\nbatch_size: 16\nepisode: {max_steps: 5}\n")
    out = tmp_path / "control"
    assert main(["retrain", "--logs", *(str(m.directory) for m in missions), "--model", str(tiny_model_file),
                 "--out", str(out), "--iterations", "1", "--episodes", "4", "--worlds", "3", "--holdout", "1",
                 "--prior", "generic", "--eval-simulations", "3", "--workers", "1", "--config", str(config),
                 "--force", "--quiet"]) == 0
    report = json.loads((out / "report.json").read_text())
    assert report["finetune"]["iterations_log"][0]["log_episodes"] == 0
    assert report["finetune"]["prior"] == "generic" and report["finetune"]["random_worlds"] == "generic"
    trained, site = report["prior_used_for_training"], report["site"]["fit"]
    assert trained["variance"] != pytest.approx(site["variance"], rel=0.01)
    assert report["prior_used_for_planning"]["variance"] == pytest.approx(site["variance"])  # judged on the site
    assert report["evaluation"]["worlds"] == 2


def test_a_demonstration_plays_greedy_and_targets_its_choice(tiny_model_file: Path) -> None:
    from planning.alphazero.selfplay import EpisodeConfig, play_episode
    from planning.baselines.simple import greedy_path
    from planning.problem import PlanningProblem, PlanningState

    problem = PlanningProblem.from_preset("ablation")
    search = training_search(problem, tiny_model_file, simulations=2)
    config = EpisodeConfig(max_steps=3, prior_perturbation=0.0, random_start=False, teacher="greedy")
    truth = gaussian_random_field_flat(problem)
    episode = play_episode(problem, search, config, np.random.default_rng(0), truth)
    first = greedy_path(problem, PlanningState(problem.prior_belief(), problem.config.start_m,
                                               problem.config.budget_s), 1, problem.config.radius_m)[0]
    np.testing.assert_allclose(problem.lattice.position(int(episode.actions[0])), first)
    for step, action in enumerate(episode.actions):
        assert episode.policy[step].sum() == pytest.approx(1.0) and episode.policy[step][action] == 1.0
        assert episode.valid[step][action]
    assert np.all(np.diff(episode.value) < 0)  # returns to go shrink as the images are taken
    wide = training_search(problem, tiny_model_file, simulations=24, forced_playouts=False)
    self_play = play_episode(problem, wide, EpisodeConfig(max_steps=3, prior_perturbation=0.0,
                                                          random_start=False), np.random.default_rng(0), truth)
    assert (self_play.policy > 0).sum() > len(self_play.policy)  # a search's target spreads over actions


def test_a_demonstration_does_not_imitate_greedy_where_the_planning_roi_is_empty(tiny_model_file: Path) -> None:
    from dataclasses import replace

    from planning.alphazero.selfplay import EpisodeConfig, play_episode
    from planning.problem import PlanningProblem, preset

    # μ + β P_ii stays below the threshold everywhere: every reward is 0, greedy's choice would be action 0.
    problem = PlanningProblem(replace(preset("ablation"), roi_threshold=50.0))
    search = training_search(problem, tiny_model_file, simulations=2)
    truth = gaussian_random_field_flat(problem)
    for empty_roi, loss in (("policy", 0.0), ("search", 1.0)):
        config = EpisodeConfig(max_steps=3, prior_perturbation=0.0, random_start=False, teacher="greedy",
                               empty_roi=empty_roi)
        episode = play_episode(problem, search, config, np.random.default_rng(0), truth)
        assert len(episode.actions) == 3 and not np.any(episode.actions == 0)
        np.testing.assert_allclose(episode.policy.sum(axis=1), loss)  # no target, or the search's
        assert np.all(episode.policy[:, 0] == 0)  # never greedy's arbitrary first action


def gaussian_random_field_flat(problem) -> np.ndarray:  # type: ignore[no-untyped-def]
    from mapping import gaussian_random_field

    return gaussian_random_field(problem.grid, np.random.default_rng(5)).ravel()


def test_demonstrations_spread_evenly_over_the_episodes() -> None:
    from planning.alphazero.logworlds import episode_groups, teacher_flags

    flags = teacher_flags(FinetuneConfig(episodes=12, teacher_share=0.25))
    assert sum(flags) == 3 and flags[:4].count(True) == 1 and flags[4:8].count(True) == 1
    assert not any(teacher_flags(FinetuneConfig(episodes=12)))
    groups = episode_groups(FinetuneConfig(episodes=12, teacher_share=0.25), 2)
    assert sorted(k for _, ks in groups for k in ks) == list(range(12))
    assert all(len(ks) <= 2 and all(flags[k] == taught for k in ks) for taught, ks in groups)


def test_retraining_recipe_defaults_to_the_gumbel_root_and_a_wide_prior_unless_the_config_says(
        tmp_path: Path) -> None:
    import argparse

    from companion.commands.retrain import _recipe

    plain = _recipe(argparse.Namespace(config=None, workers=None, seed=None))
    assert plain.root == "gumbel" and plain.episode.prior_perturbation == 0.5
    assert plain.episode.empty_roi == "policy"
    config = tmp_path / "recipe.yaml"
    config.write_text("root: puct\nepisode: {max_steps: 7}\n")
    mine = _recipe(argparse.Namespace(config=config, workers=1, seed=4))
    assert mine.root == "puct" and mine.episode.max_steps == 7 and mine.episode.prior_perturbation == 0.5
    assert (mine.workers, mine.seed) == (1, 4)


def test_roots_with_an_empty_roi_play_the_network_policy_and_are_not_policy_targets(tiny_model_file: Path) -> None:
    import dataclasses

    from planning.alphazero.selfplay import EpisodeConfig, play_episode
    from planning.problem import PlanningProblem

    base = PlanningProblem.from_preset("ablation").config
    problem = PlanningProblem(dataclasses.replace(base, gp=dataclasses.replace(base.gp, mean=0.2)))
    assert not problem.roi(problem.prior_belief()).any()  # the prior mean is below the ROI threshold 0.4
    search = training_search(problem, tiny_model_file, simulations=4, root="gumbel")
    low = np.full(problem.grid.n_cells, 0.1)  # nothing ever shows a value above the threshold
    for mode, targeted in (("policy", False), ("search", True)):
        episode = play_episode(problem, search, EpisodeConfig(max_steps=3, prior_perturbation=0.0,
                                                              empty_roi=mode), np.random.default_rng(1), low)
        assert len(episode.actions) == 3 and episode.valid.any(axis=1).all()
        assert bool(episode.policy.sum(axis=1).all()) is targeted


def test_a_site_whose_mean_lies_below_the_roi_threshold_is_warned_about_with_the_beta_that_fixes_it() -> None:
    from planning.problem import PlanningProblem

    # Jacksboro DEM's logs (docs/logs.md, "Site 2"): mean 0.377, σ² 0.0525 under μ_th 0.4
    problem = PlanningProblem.from_preset("benchmark").config
    hint = empty_roi_hint(problem, 0.377, 0.0525)
    assert hint is not None and "0.377" in hint and "roi_threshold 0.4" in hint
    assert "problem.roi_beta ≥ 0.44" in hint  # (0.4 − 0.377) / 0.0525 = 0.438, rounded up
    assert empty_roi_hint(replace(problem, roi_beta=0.44), 0.377, 0.0525) is None
    assert empty_roi_hint(problem, 0.507, 0.0369) is None  # topobathy: mean above the threshold
