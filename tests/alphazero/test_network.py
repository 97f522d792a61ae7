"""Network shapes for both presets and both encodings, the positive value head, masking, model files."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from planning.alphazero.features import FeatureEncoder, in_channels
from planning.alphazero.inference import make_evaluator
from planning.alphazero.model import ModelMismatch, load_model, new_model, save_model
from planning.alphazero.network import Architecture, masked_log_softmax
from planning.problem import PlanningProblem
from tests.alphazero.conftest import TINY


@pytest.mark.parametrize("preset", ["ablation", "benchmark"])
@pytest.mark.parametrize("encoding", ["spatial", "covariance"])
def test_network_shapes_for_both_presets_and_encodings(preset: str, encoding: str) -> None:
    problem = PlanningProblem.from_preset(preset)
    arch = Architecture(encoding=encoding, channels=8, blocks=2, pooled_channels=4, head_channels=4,  # type: ignore[arg-type]
                        downsample=2 if encoding == "covariance" else 0)
    model = new_model(problem, arch, seed=0)
    encoder = FeatureEncoder(problem, encoding)  # type: ignore[arg-type]
    n = problem.grid.n_cells
    expected_plane = (problem.grid.rows, problem.grid.cols) if encoding == "spatial" else (n, n)
    assert encoder.shape == (in_channels(encoding, 2), *expected_plane)  # type: ignore[arg-type]
    assert encoder.shape[0] == (19 if encoding == "spatial" else 17)
    x = np.stack([encoder.encode_state(problem.initial_state())] * 3)
    with torch.inference_mode():
        logits, value = model.net(torch.from_numpy(x))
    assert logits.shape == (3, problem.lattice.size) == (3, 2 * n)
    assert value.shape == (3,)
    assert torch.all(value > 0)


def test_spatial_network_runs_on_any_map_size(ablation: PlanningProblem, benchmark: PlanningProblem) -> None:
    model = new_model(ablation, TINY, seed=0)
    for problem in (ablation, benchmark):
        x = FeatureEncoder(problem, "spatial").encode_state(problem.initial_state())[None]
        with torch.inference_mode():
            logits, _ = model.net(torch.from_numpy(x))
        assert logits.shape == (1, problem.lattice.size)
        model.check_fits(problem)


def test_value_head_is_positive_and_can_represent_small_returns(ablation: PlanningProblem) -> None:
    model = new_model(ablation, TINY, seed=0)
    with torch.no_grad():
        model.net.value_out.bias.fill_(-12.0)
        model.net.value_out.weight.zero_()
    x = torch.from_numpy(FeatureEncoder(ablation, "spatial").encode_state(ablation.initial_state())[None])
    with torch.inference_mode():
        _, v = model.net(x)
    # SiLU-then-softplus could not go below softplus(−0.278) ≈ 0.56 per unit scale; this head reaches ~1e-4.
    assert 0.0 < float(v[0]) < 1e-3


def test_masked_log_softmax_puts_all_mass_on_valid_actions() -> None:
    logits = torch.tensor([[5.0, 1.0, 0.0, 3.0], [0.0, 0.0, 9.0, 0.0]])
    valid = torch.tensor([[False, True, True, False], [True, True, False, True]])
    p = masked_log_softmax(logits, valid).exp()
    np.testing.assert_allclose(p.sum(dim=1).numpy(), [1.0, 1.0], rtol=1e-6)
    assert float(p[~valid].max()) == 0.0
    np.testing.assert_allclose(p[0, 1:3].numpy(), np.exp([1.0, 0.0]) / np.exp([1.0, 0.0]).sum(), rtol=1e-6)
    target = torch.tensor([[0.0, 0.5, 0.5, 0.0]])
    assert torch.isfinite(-(target * masked_log_softmax(logits[:1], valid[:1])).sum())


def test_model_file_round_trip(ablation: PlanningProblem, tmp_path: Path) -> None:
    model = new_model(ablation, TINY, seed=5)
    path = tmp_path / "m.pt"
    save_model(model, path)
    loaded = load_model(path)
    assert loaded.config == model.config and loaded.geometry == model.geometry
    x = torch.from_numpy(FeatureEncoder(ablation, "spatial").encode_state(ablation.initial_state())[None])
    model.net.eval()
    with torch.inference_mode():
        for a, b in zip(model.net(x), loaded.net(x), strict=True):
            torch.testing.assert_close(a, b, rtol=0, atol=0)
    assert not list(tmp_path.glob(".*tmp*")), "the temporary file of the atomic write is left behind"


def test_engines_agree(ablation: PlanningProblem) -> None:
    model = new_model(ablation, TINY, seed=1)
    encoder = FeatureEncoder(ablation, "spatial")
    x = np.stack([encoder.encode_state(ablation.initial_state())] * 2)
    ref_logits, ref_values = make_evaluator(model.net, encoder.shape, "torch")(x)
    for engine in ("torchscript", "onnx"):
        logits, values = make_evaluator(model.net, encoder.shape, engine)(x)  # type: ignore[arg-type]
        np.testing.assert_allclose(logits, ref_logits, rtol=1e-4, atol=1e-5)
        np.testing.assert_allclose(values, ref_values, rtol=1e-4, atol=1e-5)


def test_model_mismatch_messages(ablation: PlanningProblem, benchmark: PlanningProblem, tmp_path: Path) -> None:
    cov_model = new_model(benchmark, Architecture(encoding="covariance", channels=8, blocks=1, pooled_channels=4,
                                                  head_channels=4, downsample=1), seed=0)
    with pytest.raises(ModelMismatch, match=r"'covariance' encoding for a 15×15 grid \(450 actions\); this map is "
                                            r"10×10 \(200 actions\)"):
        cov_model.check_fits(ablation)
    bad = tmp_path / "not_a_model.pt"
    torch.save({"hello": 1}, bad)
    with pytest.raises(ModelMismatch, match="is not a model file") as info:
        load_model(bad)
    assert "\n" not in str(info.value)
    with pytest.raises(ModelMismatch, match="does not exist"):
        load_model(tmp_path / "missing.pt")
    garbage = tmp_path / "garbage.pt"
    garbage.write_bytes(b"not a torch file")
    with pytest.raises(ModelMismatch, match="cannot read model file"):
        load_model(garbage)


def test_value_is_proportional_to_the_remaining_budget_fraction(ablation: PlanningProblem) -> None:
    model = new_model(ablation, TINY, seed=0)
    encoder = FeatureEncoder(ablation, "spatial")
    state = ablation.initial_state()
    x = torch.from_numpy(np.stack([encoder.encode_state(state), encoder.encode_state(state.charged(90.0))]))
    channel = model.config.budget_channel
    np.testing.assert_allclose(x[:, channel].numpy(), [[[1.0]], [[0.4]]] * np.ones((2, 10, 10)), rtol=1e-6)
    with torch.inference_mode():
        _, v = model.net(x)
        model.net.budget_channel = -1
        _, rate = model.net(x)
    torch.testing.assert_close(v, rate * torch.tensor([1.0, 0.4]), rtol=1e-5, atol=0)
