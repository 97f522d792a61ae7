"""Schedules, replay draws, symmetry augmentation, deterministic episodes, and the real CLI in a subprocess."""

from __future__ import annotations

import csv
import dataclasses
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from mapping import Belief
from planning.alphazero.features import FeatureEncoder
from planning.alphazero.model import load_model, new_model
from planning.alphazero.onnxmodel import read_sidecar
from planning.alphazero.search import SearchConfig
from planning.alphazero.selfplay import EpisodeConfig, EpisodeTask, generate_episodes, task_payload
from planning.alphazero.train import (
    Samples,
    TrainConfig,
    _batches,
    _symmetry,
    c1_at,
    delta_at,
    fit,
    window_at,
)
from planning.problem import PlanningProblem, PlanningState
from tests.alphazero.conftest import TINY


def test_exploration_schedules_and_window_follow_the_paper() -> None:
    cfg = TrainConfig()
    np.testing.assert_allclose([c1_at(cfg, i) for i in range(8)], [15, 12, 9.6, 7.68, 6.144, 4.9152, 4, 4])
    np.testing.assert_allclose([delta_at(cfg, i) for i in range(8)],
                               [1.0, 0.8, 0.64, 0.512, 0.4096, 0.32768, 0.3, 0.3])
    assert [window_at(cfg, i) for i in (0, 1, 2, 3, 4, 17, 18, 40)] == [1, 1, 2, 2, 3, 9, 10, 10]
    fixed = TrainConfig(window_start=10)
    assert {window_at(fixed, i) for i in range(30)} == {10}


def test_each_iteration_draws_epochs_times_the_newest_samples() -> None:
    cfg = TrainConfig(epochs=3, batch_size=96)
    rng = np.random.default_rng(0)
    batches = _batches(100, 40, cfg, rng)
    assert [len(b) for b in batches] == [96, 24]
    drawn = np.concatenate(batches)
    assert drawn.max() < 100
    counts = np.bincount(drawn, minlength=100)
    assert counts.max() <= 2 and counts.sum() == 120  # 120 draws over 100 samples: nobody drawn thrice
    assert _batches(5, 5, TrainConfig(epochs=1, batch_size=4), rng)[-1].size == 4  # a batch of one is dropped


def _permuted_state(problem: PlanningProblem, state: PlanningState, k: int) -> PlanningState:
    """``state`` seen through symmetry ``k`` of the square map."""
    rows, cols = problem.grid.shape
    where = _symmetry(torch.arange(rows * cols).view(rows, cols), k).reshape(-1).numpy()  # new cell j ← where[j]
    belief = Belief.of(state.belief.mean[where], state.belief.cov[np.ix_(where, where)])
    cell = problem.grid.n_cells
    a = problem.lattice.index_of(state.position_m)
    assert a is not None
    level, old_cell = divmod(a, cell)
    new = level * cell + int(np.flatnonzero(where == old_cell)[0])
    return PlanningState(belief, problem.lattice.position(new), state.budget_s)


@pytest.mark.parametrize("k", range(1, 8))
def test_spatial_planes_are_equivariant_under_the_augmentation_symmetries(ablation: PlanningProblem,
                                                                           k: int) -> None:
    rng = np.random.default_rng(k)
    mean = rng.uniform(0.2, 0.8, ablation.grid.n_cells)
    state = PlanningState(Belief.of(mean, ablation.prior_belief().cov), ablation.lattice.position(23), 77.0)
    encoder = FeatureEncoder(ablation, "spatial")
    planes = torch.from_numpy(encoder.encode_state(state))
    moved = torch.from_numpy(encoder.encode_state(_permuted_state(ablation, state, k)))
    torch.testing.assert_close(_symmetry(planes, k), moved, rtol=1e-5, atol=1e-5)


def test_fit_lowers_the_loss_on_repeated_data(ablation: PlanningProblem) -> None:
    model = new_model(ablation, TINY, seed=0)
    rng = np.random.default_rng(0)
    encoder = FeatureEncoder(ablation, "spatial")
    x = np.stack([encoder.encode_state(ablation.initial_state())] * 64).astype(np.float16)
    x[:, 1] = rng.uniform(0, 1, (64, *x.shape[2:]))  # vary the mean plane
    valid = np.zeros((64, ablation.lattice.size), dtype=bool)
    valid[:, :20] = True
    policy = np.zeros_like(valid, dtype=np.float32)
    policy[np.arange(64), rng.integers(0, 20, 64)] = 1.0
    samples = Samples(x, valid, policy, rng.uniform(5, 30, 64).astype(np.float32))
    cfg = TrainConfig(batch_size=16, epochs=3, augment=False, learning_rate=0.05)
    losses = [fit(model.net, samples, cfg, np.random.default_rng(i), newest=64).total for i in range(4)]
    assert losses[-1] < losses[0]
    assert not model.net.training


def _task(problem: PlanningProblem, indices: tuple[int, ...]) -> EpisodeTask:
    return EpisodeTask(problem.config, TINY, SearchConfig(simulations=4, batch_size=2, training=True, c1=15.0),
                       EpisodeConfig(max_steps=4), "torch", seed=9, iteration=2, indices=indices)


def test_episodes_are_deterministic_and_independent_of_how_work_is_split(ablation: PlanningProblem) -> None:
    net = new_model(ablation, TINY, seed=1).net
    together = generate_episodes(task_payload(_task(ablation, (0, 1)), net.state_dict()))
    apart = [e for i in (1, 0) for e in generate_episodes(task_payload(_task(ablation, (i,)), net.state_dict()))]
    apart = apart[::-1]
    for a, b in zip(together, apart, strict=True):
        for key in ("features", "valid", "policy", "value", "actions"):
            np.testing.assert_array_equal(a[key], b[key])
    assert not np.array_equal(together[0]["actions"], together[1]["actions"])
    e = together[0]
    assert e["features"].shape == (4, 19, 10, 10) and e["policy"].shape == (4, 200)
    np.testing.assert_allclose(e["policy"].sum(axis=1), 1.0, rtol=1e-5)
    assert np.all(e["policy"][~e["valid"]] == 0)
    assert np.all(np.diff(e["value"]) <= 1e-6) and e["value"][-1] > 0  # returns-to-go of positive rewards
    assert e["final_roi_trace"] < e["initial_roi_trace"]


TINY_YAML = """\
episodes: 3
simulations: 3
leaf_batch: 2
workers: 1
engine: torch
network: {channels: 8, blocks: 2, pooled_channels: 4, head_channels: 4}
episode: {max_steps: 4}
"""


def _companion(*args: str) -> subprocess.CompletedProcess[str]:
    env = {**os.environ, "OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1"}
    return subprocess.run([sys.executable, "-m", "companion.cli", *args], capture_output=True, text=True,
                          env=env, timeout=240, cwd=Path(__file__).resolve().parents[2])


def _two_iterations(tmp_path: Path) -> Path:
    """A tiny two-iteration run by the real CLI; returns its folder."""
    config = tmp_path / "tiny.yaml"
    config.write_text(TINY_YAML)
    out = tmp_path / "run"
    first = _companion("train", "--preset", "ablation", "--iterations", "2", "--out", str(out), "--config",
                       str(config), "--no-progress")
    assert first.returncode == 0, first.stderr
    return out


@pytest.mark.slow  # ~25 s: two iterations in a subprocess, then a third on resume (CI's slow step runs it)
def test_two_iteration_training_run_and_resume_in_a_subprocess(tmp_path: Path) -> None:
    out = _two_iterations(tmp_path)
    for name in ("run.yaml", "model.pt", "model.onnx", "metrics.csv", "metrics.json", "curves.png",
                 "checkpoints/iter_0000.pt", "checkpoints/iter_0001.pt", "episodes/iter_0001.npz"):
        assert (out / name).is_file(), name
    with open(out / "metrics.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    assert [r["iteration"] for r in rows] == ["0", "1"]
    assert [float(r["c1"]) for r in rows] == [15.0, 12.0]
    assert all(float(r["loss"]) > 0 and int(r["episodes"]) == 3 for r in rows)
    model = load_model(out / "model.pt")
    assert model.provenance["iterations_done"] == 2
    exported = read_sidecar(out / "model.pt")  # the graph matches the model file it was written with
    assert exported is not None and exported[0].provenance["iterations_done"] == 2
    # A second start without --resume refuses to overwrite; --resume adds the third iteration only.
    again = _companion("train", "--preset", "ablation", "--iterations", "2", "--out", str(out))
    assert again.returncode == 2 and "--resume" in again.stderr and "Traceback" not in again.stderr
    resumed = _companion("train", "--preset", "ablation", "--iterations", "3", "--out", str(out), "--resume",
                         "--no-progress")
    assert resumed.returncode == 0, resumed.stderr
    with open(out / "metrics.csv", newline="") as f:
        after = list(csv.DictReader(f))
    assert [r["iteration"] for r in after] == ["0", "1", "2"]
    assert after[:2] == rows
    assert float(after[2]["window"]) == 2  # w(2) = ⌊1 + 2/2⌋: the replay window reads iteration 1 back


@pytest.mark.slow  # ~20 s (CI's slow step runs it)
def test_a_run_resumes_from_its_checkpoint_without_the_episode_files(tmp_path: Path) -> None:
    """What a session carries of a long run (run.yaml, the checkpoints; not the episodes) is enough to go on."""
    import shutil

    out = _two_iterations(tmp_path)
    shutil.rmtree(out / "episodes")
    resumed = _companion("train", "--preset", "ablation", "--iterations", "3", "--out", str(out), "--resume",
                         "--no-progress")
    assert resumed.returncode == 0, resumed.stderr
    assert "1 of the replay window's episode files are not in" in resumed.stderr
    assert "iter_0001.npz" in resumed.stderr
    assert load_model(out / "model.pt").provenance["iterations_done"] == 3


def test_bad_training_config_is_a_one_line_error(tmp_path: Path) -> None:
    config = tmp_path / "bad.yaml"
    config.write_text("simulations: 0\n")
    result = _companion("train", "--iterations", "1", "--out", str(tmp_path / "r"), "--config", str(config))
    assert result.returncode == 2
    assert result.stderr.strip() == "companion train: config: train.simulations must be ≥ 1, got 0"


def test_a_run_trains_on_the_lattice_its_config_names(tmp_path: Path) -> None:
    """``altitudes_m`` replaces the preset's lattice (8 / 14 m): the model's geometry is that of the problem its
    episodes were played on, and its provenance holds the recipe."""
    import argparse

    from companion.commands.train import run as train_run
    from planning.alphazero.planner import AlphaZeroPlanner
    from planning.problem import preset

    config = tmp_path / "tiny.yaml"
    config.write_text(TINY_YAML.replace("episodes: 3", "episodes: 1") + "altitudes_m: [10.0, 14.0]\n")
    args = argparse.Namespace(preset="ablation", iterations=1, out=tmp_path / "r", resume=False, config=config,
                              workers=None, seed=None, no_progress=True, backend="local", address=None)
    assert train_run(args) == 0
    model = load_model(tmp_path / "r" / "model.pt")
    assert model.geometry.altitudes_m == (10.0, 14.0)
    assert model.provenance["train"]["altitudes_m"] == [10.0, 14.0]
    # It plans on a problem with that lattice (and any other of two levels, as every spatial model does).
    problem = PlanningProblem(preset("ablation")).variant(
        dataclasses.replace(preset("ablation"), altitudes_m=(10.0, 14.0)))
    planner = AlphaZeroPlanner(problem, AlphaZeroPlanner.Config(model=str(tmp_path / "r" / "model.pt"),
                                                                simulations=2))
    plan = planner.plan(problem.initial_state(), np.random.default_rng(0))
    assert plan.waypoints_m[0][2] in (10.0, 14.0)


def test_a_lattice_the_problem_refuses_stops_training_before_it_starts(tmp_path: Path) -> None:
    config = tmp_path / "bad.yaml"
    config.write_text("altitudes_m: [10.0, 10.0]\n")
    result = _companion("train", "--iterations", "1", "--out", str(tmp_path / "r"), "--config", str(config))
    assert result.returncode == 2, result.stderr
    assert result.stderr.strip() == "companion train: config: train.altitudes_m must be distinct, got [10.0, 10.0]"
    assert not (tmp_path / "r" / "run.yaml").exists()


def test_same_seed_same_trained_weights(tmp_path: Path) -> None:
    import argparse

    from companion.commands.train import run as train_run

    config = tmp_path / "tiny.yaml"
    config.write_text(TINY_YAML.replace("episodes: 3", "episodes: 2"))
    weights = []
    for name in ("a", "b"):
        args = argparse.Namespace(preset="ablation", iterations=1, out=tmp_path / name, resume=False,
                                  config=config, workers=None, seed=None, no_progress=True, backend="local",
                                  address=None)
        assert train_run(args) == 0
        weights.append(load_model(tmp_path / name / "model.pt").net.state_dict())
    for key, value in weights[0].items():
        torch.testing.assert_close(value, weights[1][key], rtol=0, atol=0)
    # No wall-clock figure and no output path in the model file: the same arguments, the same bytes.
    assert (tmp_path / "a" / "model.pt").read_bytes() == (tmp_path / "b" / "model.pt").read_bytes()
    assert json.loads((tmp_path / "a" / "timing" / "iter_0000.json").read_text())["backend"] == "local"


def test_backend_ray_without_ray_installed_is_a_one_line_error(tmp_path: Path) -> None:
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    code = ("import sys; sys.modules['ray'] = None; from companion.cli import main; "
            f"sys.exit(main(['train', '--iterations', '1', '--out', {str(tmp_path / 'r')!r}, '--backend', 'ray']))")
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=120,
                            cwd=Path(__file__).resolve().parents[2])
    assert result.returncode == 2
    assert result.stderr.strip() == ("companion train: --backend ray needs Ray, which is not installed; install the "
                                     "extra: pip install -e '.[ray]'")
    assert not (tmp_path / "r").exists()  # refused before any work
    local = _companion("train", "--iterations", "1", "--out", str(tmp_path / "r"), "--address", "auto")
    assert local.returncode == 2 and local.stderr.strip() == "companion train: --address auto needs --backend ray"
