"""Two short SITL missions over one raster field (shared by the replay and retrain tests), and a tiny model."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest

from mapping import Belief, Grid, gaussian_random_field

PRESET = "ablation"
BUDGET_S = 36.0
"""Short missions: about eight images each."""


@dataclass(frozen=True)
class Flown:
    """One SITL mission: its summary, the live map at the end, and its mission directory."""

    summary: dict
    belief: Belief
    directory: Path


def fly_mission(state_dir: Path, field: Path, seed: int, sensing: str = "simulated") -> Flown:
    from companion.commands.dryrun import build, fly

    sitl_config, config = build("ardupilot", PRESET, "greedy", 40.0, seed, str(field), sensing, state_dir,
                                overrides={"problem": {"budget_s": BUDGET_S}})
    summary, service = fly(sitl_config, config, timeout_s=60.0)
    assert summary["state"] == "done" and "error" not in summary, summary
    return Flown(summary, service.record.belief, Path(summary["log_dir"]))


@pytest.fixture(scope="session")
def field_file(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A raster (.npy) the size of the ablation map."""
    path = tmp_path_factory.mktemp("field") / "field.npy"
    np.save(path, gaussian_random_field(Grid(10, 10, 4.0), np.random.default_rng(11)))
    return path


@pytest.fixture(scope="session")
def missions(tmp_path_factory: pytest.TempPathFactory, field_file: Path) -> list[Flown]:
    """Two missions over the same field with different seeds (noise, planner)."""
    return [fly_mission(tmp_path_factory.mktemp(f"sitl{seed}"), field_file, seed) for seed in (1, 2)]


@pytest.fixture(scope="session")
def tiny_model_file(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """An untrained network small enough that the search, not convolutions, dominates."""
    from planning.alphazero.model import new_model, save_model
    from planning.alphazero.network import Architecture
    from planning.problem import PlanningProblem

    path = tmp_path_factory.mktemp("model") / "tiny.pt"
    architecture = Architecture(channels=8, blocks=2, pooling_every=1, pooled_channels=4, head_channels=4)
    save_model(new_model(PlanningProblem.from_preset(PRESET), architecture, seed=3), path)
    return path
