"""Exported models: the ONNX graph next to a model file, so the onboard planner runs without torch.

``companion train`` (and ``companion retrain``) write ``model.onnx`` beside ``model.pt``; the shipped default is
``models/default.onnx`` beside ``models/default.pt``. The graph carries, as ONNX metadata (key
``ipp_alphazero``), everything the planner needs besides the weights: the network configuration, the map
geometry, a summary of the provenance, and the SHA-256 of the ``.pt`` file it was exported from. The planner
(engine ``onnx``, the default) uses the graph only when that hash matches the ``.pt`` beside it: a model file
rewritten later (a new training iteration, a retrain) makes a stale graph ignored, and the planner exports the
``.pt`` in memory instead (which needs torch, as before). Missing graph: the same fallback.

Reading a graph needs only ONNX Runtime; writing one needs torch and the ``onnx`` package.
"""

from __future__ import annotations

import hashlib
import json
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

from planning.alphazero.inference import OnnxEvaluator
from planning.alphazero.spec import ModelGeometry, NetworkConfig, check_fits
from planning.config import from_mapping, to_mapping

if TYPE_CHECKING:
    from planning.alphazero.model import Model
    from planning.problem import PlanningProblem

METADATA_KEY = "ipp_alphazero"
FORMAT = "ipp-alphazero-onnx/1"
PROVENANCE_KEYS = ("command", "seed", "iterations_done", "wall_s", "preset")


@dataclass(frozen=True)
class ModelInfo:
    """A model's configuration, geometry and provenance without its weights (what the ONNX graph carries)."""

    config: NetworkConfig
    geometry: ModelGeometry
    provenance: dict[str, Any] = field(default_factory=dict)

    def check_fits(self, problem: PlanningProblem, source: str = "model") -> None:
        check_fits(self.config, self.geometry, problem, source)


def sidecar_path(model_path: str | os.PathLike[str]) -> Path:
    """``…/model.pt`` → ``…/model.onnx``."""
    return Path(model_path).with_suffix(".onnx")


def file_sha256(path: str | os.PathLike[str]) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def write_sidecar(model: Model, model_path: str | os.PathLike[str]) -> Path:
    """Export ``model`` (already saved at ``model_path``) to the ``.onnx`` beside it, atomically."""
    import numpy as np
    import onnx

    from planning.alphazero.inference import onnx_bytes

    cfg, g = model.config, model.geometry
    rows, cols = (g.rows, g.cols) if cfg.architecture.encoding == "spatial" else (g.rows * g.cols,) * 2
    example = np.zeros((1, cfg.in_channels, rows, cols), dtype=np.float32)
    graph = onnx.load_from_string(onnx_bytes(model.net, example))
    meta = {"format": FORMAT, "network": to_mapping(cfg), "geometry": to_mapping(g),
            "provenance": {k: model.provenance[k] for k in PROVENANCE_KEYS if k in model.provenance},
            "source_sha256": file_sha256(model_path)}
    entry = graph.metadata_props.add()
    entry.key, entry.value = METADATA_KEY, json.dumps(meta, sort_keys=True)
    target = sidecar_path(model_path)
    tmp = target.with_name(f".{target.name}.tmp{os.getpid()}")
    tmp.write_bytes(graph.SerializeToString())
    os.replace(tmp, target)
    return target


def read_sidecar(model_path: str | os.PathLike[str]) -> tuple[ModelInfo, OnnxEvaluator] | None:
    """The model information and a ready evaluator of the graph beside ``model_path``, or ``None`` when there
    is none, it cannot be read, or it was exported from another version of the ``.pt`` (module docstring)."""
    target = sidecar_path(model_path)
    if not target.is_file() or not Path(model_path).is_file():
        return None
    try:
        evaluator = OnnxEvaluator(target.read_bytes())
        meta = json.loads(evaluator.metadata[METADATA_KEY])
        if meta.get("format") != FORMAT or meta.get("source_sha256") != file_sha256(model_path):
            return None
        info = ModelInfo(from_mapping(NetworkConfig, meta["network"], path="network"),
                         from_mapping(ModelGeometry, meta["geometry"], path="geometry"), dict(meta["provenance"]))
    except Exception:  # noqa: BLE001 - an unreadable or foreign graph is ignored: the .pt is the source of truth
        return None
    return info, evaluator
