"""The exported ONNX graph beside a model file: used only when it matches, same outputs, no torch onboard."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np

from planning.alphazero.features import FeatureEncoder
from planning.alphazero.inference import make_evaluator
from planning.alphazero.model import DEFAULT_MODEL, Model, load_model, new_model, save_model
from planning.alphazero.onnxmodel import read_sidecar, sidecar_path, write_sidecar
from planning.planner import make_planner
from planning.problem import PlanningProblem
from tests.alphazero.conftest import TINY


def test_the_shipped_graph_matches_the_shipped_model(benchmark: PlanningProblem) -> None:
    found = read_sidecar(DEFAULT_MODEL)
    assert found is not None, f"{sidecar_path(DEFAULT_MODEL)} is missing or was exported from another default.pt"
    info, _ = found
    model = load_model()
    assert info.config == model.config and info.geometry == model.geometry
    assert info.provenance["command"] == model.provenance["command"]


def test_the_graph_gives_the_networks_outputs(ablation: PlanningProblem, tiny_model: Model, tmp_path: Path) -> None:
    path = tmp_path / "m.pt"
    save_model(tiny_model, path)
    write_sidecar(tiny_model, path)
    encoder = FeatureEncoder(ablation, "spatial")
    x = np.stack([encoder.encode_state(ablation.initial_state())] * 3)
    from_file = make_planner("alphazero", ablation, {"model": str(path), "simulations": 4})
    assert from_file.torch_free  # type: ignore[attr-defined]
    logits_file, values_file = from_file.search.evaluator(x)  # type: ignore[attr-defined]
    logits, values = make_evaluator(tiny_model.net, encoder.shape, "torch")(x)
    np.testing.assert_allclose(logits_file, logits, rtol=1e-4, atol=1e-4)
    np.testing.assert_allclose(values_file, values, rtol=1e-4, atol=1e-5)


def test_a_stale_or_missing_graph_is_ignored(ablation: PlanningProblem, tmp_path: Path) -> None:
    path = tmp_path / "m.pt"
    first = new_model(ablation, TINY, seed=1)
    save_model(first, path)
    write_sidecar(first, path)
    save_model(new_model(ablation, TINY, seed=2), path)  # retrained: the graph beside it is now stale
    assert read_sidecar(path) is None
    planner = make_planner("alphazero", ablation, {"model": str(path), "simulations": 4})
    assert not planner.torch_free  # type: ignore[attr-defined]
    sidecar_path(path).write_bytes(b"not an onnx graph")
    assert read_sidecar(path) is None
    sidecar_path(path).unlink()
    assert read_sidecar(path) is None


def test_the_onboard_planner_never_imports_torch() -> None:
    code = ("import sys, numpy as np\n"
            "from planning.planner import make_planner\n"
            "from planning.problem import PlanningProblem\n"
            "p = PlanningProblem.from_preset('benchmark')\n"
            "plan = make_planner('alphazero', p, {}).plan(p.initial_state(), np.random.default_rng(0))\n"
            "assert len(plan.waypoints_m) >= 1\n"
            "print('torch' in sys.modules)\n")
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120,
                            cwd=Path(__file__).resolve().parents[2])
    assert result.returncode == 0, result.stderr
    assert result.stdout.strip() == "False"
