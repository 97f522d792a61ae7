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
                     "--field", str(tmp_path / "half.npy"), "--no-progress")
    assert proc.returncode == 0, proc.stderr
    entry = json.loads((out / "summary.json").read_text())["planners"]["greedy"]
    # Same field in both repetitions; 50 of 100 cells in the ROI at the prior variance 1.82.
    assert entry["initial"]["roi_trace"]["mean"] == pytest.approx(50 * 1.82)
    assert entry["initial"]["roi_trace"]["std"] == pytest.approx(0.0)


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
