"""Small networks and problems shared by the learned-planner tests."""

from __future__ import annotations

from pathlib import Path

import pytest

from planning.alphazero.model import Model, new_model, save_model
from planning.alphazero.network import Architecture
from planning.problem import PlanningProblem

TINY = Architecture(channels=8, blocks=2, pooling_every=1, pooled_channels=4, head_channels=4)
"""A network small enough that tests spend their time in the search, not in convolutions."""


@pytest.fixture(scope="session")
def ablation() -> PlanningProblem:
    return PlanningProblem.from_preset("ablation")


@pytest.fixture(scope="session")
def benchmark() -> PlanningProblem:
    return PlanningProblem.from_preset("benchmark")


@pytest.fixture(scope="session")
def tiny_model(ablation: PlanningProblem) -> Model:
    return new_model(ablation, TINY, seed=3)


@pytest.fixture(scope="session")
def tiny_model_file(tiny_model: Model, tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("models") / "tiny.pt"
    save_model(tiny_model, path)
    return path
