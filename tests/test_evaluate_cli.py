"""``companion evaluate`` end to end, in a subprocess, on real files."""

import csv
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest


def _evaluate(*args: str) -> subprocess.CompletedProcess[str]:
    env = {**os.environ, "OPENBLAS_NUM_THREADS": "1", "OMP_NUM_THREADS": "1"}
    return subprocess.run([sys.executable, "-m", "companion.cli", "evaluate", *args], capture_output=True,
                          text=True, timeout=180, env=env)


def test_tiny_evaluation_writes_summary_runs_and_figures(tmp_path: Path) -> None:
    config = tmp_path / "eval.yaml"
    config.write_text("problem:\n  budget_s: 40\nplanners:\n  mcts: {simulations: 5}\n  cmaes: {generations: 2}\n")
    out = tmp_path / "out"
    proc = _evaluate("--preset", "ablation", "--planners", "random,lawnmower,cmaes,mcts", "--repetitions", "2",
                     "--seed", "3", "--out", str(out), "--config", str(config))
    assert proc.returncode == 0, proc.stderr
    assert "missions" in proc.stderr  # the progress bar goes to stderr
    summary = json.loads((out / "summary.json").read_text())
    assert list(summary["planners"]) == ["random", "lawnmower", "cmaes", "mcts"]
    for entry in summary["planners"].values():
        for metric in ("roi_trace", "roi_rmse"):
            assert set(entry[metric]) == {"33", "67", "100"}
            assert set(entry[metric]["100"]) == {"mean", "std"}
            assert entry[metric]["100"]["mean"] > 0
        assert entry["initial"]["roi_trace"]["mean"] > entry["roi_trace"]["100"]["mean"]
        assert entry["replan_ms_p50"] <= entry["replan_ms_p95"]
        assert entry["waypoints"] >= 1
    settings = summary["settings"]
    assert settings["problem"]["budget_s"] == 40.0 and settings["repetitions"] == 2 and settings["seed"] == 3
    assert settings["planner_settings"]["mcts"]["simulations"] == 5
    with (out / "runs.csv").open() as f:
        rows = list(csv.DictReader(f))
    assert {r["planner"] for r in rows} == {"random", "lawnmower", "cmaes", "mcts"}
    assert max(float(r["elapsed_s"]) for r in rows) <= 40.0
    for name in ("metrics.png", "runtime.png", "paths.png"):
        assert (out / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_field_file_replaces_the_random_fields(tmp_path: Path) -> None:
    field = np.zeros((40, 40))
    field[20:, :] = 1.0  # the north half is the region of interest
    np.save(tmp_path / "half.npy", field)
    out = tmp_path / "out"
    proc = _evaluate("--preset", "ablation", "--planners", "greedy", "--repetitions", "2", "--out", str(out),
                     "--field", str(tmp_path / "half.npy"), "--no-progress", "--prior", "paper")
    assert proc.returncode == 0, proc.stderr
    summary = json.loads((out / "summary.json").read_text())
    entry = summary["planners"]["greedy"]
    # Same field in both repetitions; 50 of 100 cells in the ROI at the paper's prior variance 1.82.
    assert entry["initial"]["roi_trace"]["mean"] == pytest.approx(50 * 1.82)
    assert entry["initial"]["roi_trace"]["std"] == pytest.approx(0.0)
    assert summary["settings"]["prior"] == {"kind": "paper", "variance": 1.82, "lengthscale_m": 3.67, "mean": 0.5}


def test_calibrated_prior_is_the_default_fitted_to_the_field_source(tmp_path: Path) -> None:
    """Random fields: the fit's inputs are recorded and every planner starts from the fitted prior; a raster:
    the prior is fitted to that raster (one draw)."""
    config = tmp_path / "short.yaml"
    config.write_text("problem:\n  budget_s: 20\n")
    out = tmp_path / "random"
    proc = _evaluate("--preset", "ablation", "--planners", "greedy,lawnmower", "--repetitions", "1", "--out",
                     str(out), "--prior-draws", "6", "--config", str(config), "--no-progress")
    assert proc.returncode == 0, proc.stderr
    summary = json.loads((out / "summary.json").read_text())
    prior = summary["settings"]["prior"]
    assert prior["kind"] == "calibrated"
    assert prior["fit"]["draws"] == 6 and prior["fit"]["cells"] == 100 and prior["fit"]["observations"] == 600
    assert 0.01 < prior["variance"] < 0.5 and 2.0 < prior["lengthscale_m"] < 100.0  # fields live in [0, 1]
    assert summary["settings"]["problem"]["gp"]["variance"] == prior["variance"]
    assert f"prior: calibrated, σ² {prior['variance']:.4g}" in proc.stdout
    with (out / "runs.csv").open() as f:
        start = [r for r in csv.DictReader(f) if r["measurement"] == "0"]
    assert len(start) == 2  # both planners start from the same prior: Tr_ROI = σ² · ROI cells
    for row in start:
        assert float(row["roi_trace"]) == pytest.approx(prior["variance"] * float(row["roi_cells"]))

    field = np.zeros((40, 40))
    field[:, 20:] = 1.0
    np.save(tmp_path / "half.npy", field)
    proc = _evaluate("--preset", "ablation", "--planners", "greedy", "--repetitions", "1", "--out",
                     str(tmp_path / "raster"), "--field", str(tmp_path / "half.npy"), "--config", str(config),
                     "--no-progress")
    assert proc.returncode == 0, proc.stderr
    prior = json.loads((tmp_path / "raster" / "summary.json").read_text())["settings"]["prior"]
    assert prior["fit"]["draws"] == 1 and prior["fit"]["source"].endswith("half.npy")
    assert prior["mean"] == pytest.approx(0.5, abs=0.3)


def test_onboard_refit_runs_in_the_harness_with_the_configured_prior(tmp_path: Path) -> None:
    config = tmp_path / "refit.yaml"
    config.write_text("problem:\n  budget_s: 40\n  gp: {variance: 0.05, lengthscale_m: 6, fit: {after_images: 4, "
                      "every_images: 0, restarts: 0}}\n")
    out = tmp_path / "out"
    proc = _evaluate("--preset", "ablation", "--planners", "lawnmower", "--repetitions", "1", "--out", str(out),
                     "--config", str(config), "--prior", "config", "--no-progress")
    assert proc.returncode == 0, proc.stderr
    summary = json.loads((out / "summary.json").read_text())
    assert summary["settings"]["prior"] == {"kind": "config", "variance": 0.05, "lengthscale_m": 6.0, "mean": 0.5}
    refits = summary["planners"]["lawnmower"]["refits"]
    assert refits["per_mission"] == 1 and refits["failed"] == 0
    assert refits["final_variance"]["mean"] != 0.05


@pytest.mark.parametrize(("args", "message"), [
    (("--prior", "fitted"), "companion evaluate: --prior must be one of calibrated, paper, config, got 'fitted'"),
    (("--prior-draws", "0"), "companion evaluate: --prior-draws must be ≥ 1, got 0"),
    (("--prior", "paper", "--config", "{gp}"), "companion evaluate: --prior paper replaces problem.gp.variance of "
                                               "--config"),
])
def test_bad_prior_choices_exit_2_with_one_line(tmp_path: Path, args: tuple[str, ...], message: str) -> None:
    gp = tmp_path / "gp.yaml"
    gp.write_text("problem:\n  gp: {variance: 0.05}\n")
    proc = _evaluate("--planners", "greedy", "--out", str(tmp_path / "o"), *(a.replace("{gp}", str(gp)) for a in args))
    assert proc.returncode == 2
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(message), proc.stderr


@pytest.mark.parametrize(
    ("config", "message"),
    [
        ("planners:\n  mcts: {simulations: 0}\n", "config: planners.mcts.simulations must be ≥ 1, got 0"),
        ("problem:\n  budget: 10\n", "config: problem.budget is not a known key"),
        ("evaluation:\n  time_points: 1\n", "config: evaluation.time_points must be ≥ 2, got 1"),
        ("planers: {}\n", "config: planers is not a known key; accepted: problem, planners, evaluation"),
    ],
)
def test_bad_configs_exit_2_with_one_line(tmp_path: Path, config: str, message: str) -> None:
    path = tmp_path / "bad.yaml"
    path.write_text(config)
    proc = _evaluate("--planners", "mcts", "--out", str(tmp_path / "o"), "--config", str(path))
    assert proc.returncode == 2
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and message in lines[0], proc.stderr


def test_unknown_planner_is_named(tmp_path: Path) -> None:
    proc = _evaluate("--planners", "random,nope", "--out", str(tmp_path / "o"))
    assert proc.returncode == 2 and "got 'nope'" in proc.stderr
