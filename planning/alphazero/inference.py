"""Running the network: one evaluator interface, three engines.

An evaluator maps a batch of input planes ``float32 [B, C, H, W]`` to ``(logits float32 [B, A], values float32
[B])`` in numpy; the search never sees torch. Engines (all single-threaded, eval mode):

- ``torch``: eager PyTorch under ``inference_mode``;
- ``torchscript``: the same module traced to TorchScript (fewer Python calls per forward);
- ``onnx``: the module exported to ONNX in memory and run by ONNX Runtime (its own kernels; measured fastest on
  this project's small inputs, see ``benchmarks/alphazero.py``). Both packages are dependencies of the
  project; asking for ``onnx`` where they are missing is a one-line error.

``auto`` picks ``onnx`` when ONNX Runtime and ``onnx`` are importable, else ``torch``.
"""

from __future__ import annotations

import importlib.util
import io
import warnings
from typing import TYPE_CHECKING, Literal, Protocol

import numpy as np
from numpy.typing import NDArray

if TYPE_CHECKING:
    import torch

    from planning.alphazero.network import PolicyValueNet

Engine = Literal["auto", "torch", "torchscript", "onnx"]
Batch = NDArray[np.float32]


class Evaluator(Protocol):
    """``features [B, C, H, W] → (logits [B, A], values [B])``."""

    def __call__(self, features: Batch) -> tuple[NDArray[np.float32], NDArray[np.float32]]: ...


def onnx_available() -> bool:
    """ONNX Runtime to run the graph and the ``onnx`` package that torch's exporter writes it with."""
    return all(importlib.util.find_spec(m) is not None for m in ("onnxruntime", "onnx"))


def resolve_engine(engine: Engine) -> Literal["torch", "torchscript", "onnx"]:
    """``auto`` → the fastest installed engine; an explicit ``onnx`` needs ONNX Runtime."""
    if engine == "auto":
        return "onnx" if onnx_available() else "torch"
    if engine == "onnx" and not onnx_available():
        raise RuntimeError("alphazero: engine 'onnx' needs the onnxruntime and onnx packages "
                           "(pip install onnxruntime onnx); use engine 'torch' instead")
    return engine


class TorchEvaluator:
    """Eager (or traced, ``script=True``) PyTorch on one thread."""

    def __init__(self, net: PolicyValueNet, example: Batch, script: bool = False) -> None:
        import torch

        torch.set_num_threads(1)
        net.eval()
        self._module: torch.nn.Module | torch.jit.ScriptModule = net
        if script:
            with torch.inference_mode(False), torch.no_grad():
                self._module = torch.jit.freeze(torch.jit.trace(net, torch.from_numpy(example)))

    def __call__(self, features: Batch) -> tuple[NDArray[np.float32], NDArray[np.float32]]:
        import torch

        with torch.inference_mode():
            logits, values = self._module(torch.from_numpy(features))
        return logits.numpy(), values.numpy()


def onnx_bytes(net: PolicyValueNet, example: Batch) -> bytes:
    """``net`` exported to an ONNX graph (input ``x``; outputs ``logits``, ``value``) with a dynamic batch axis,
    and for ``spatial`` networks dynamic map rows and columns too."""
    import torch

    net.eval()
    buffer = io.BytesIO()
    with torch.no_grad(), warnings.catch_warnings():
        # The TorchScript-based exporter needs no extra packages (the newer one needs onnxscript).
        warnings.simplefilter("ignore", DeprecationWarning)
        # ``spatial`` networks are fully convolutional: the map size stays dynamic, as in torch.
        spatial = net.config.architecture.encoding == "spatial"
        axes = {"x": {0: "batch", 2: "rows", 3: "cols"}, "logits": {0: "batch", 1: "actions"},
                "value": {0: "batch"}} if spatial else {"x": {0: "batch"}}
        torch.onnx.export(net, (torch.from_numpy(example[:1]),), buffer,  # type: ignore[arg-type]
                          input_names=["x"],
                          output_names=["logits", "value"], dynamic_axes=axes, dynamo=False)
    return buffer.getvalue()


class OnnxEvaluator:
    """An ONNX graph (:func:`onnx_bytes`, or an exported ``.onnx`` file's bytes) run by ONNX Runtime on one
    thread; it needs no torch."""

    def __init__(self, graph: bytes) -> None:
        import onnxruntime

        options = onnxruntime.SessionOptions()
        options.intra_op_num_threads = 1
        options.inter_op_num_threads = 1
        options.log_severity_level = 3
        self._session = onnxruntime.InferenceSession(graph, options, providers=["CPUExecutionProvider"])

    @property
    def metadata(self) -> dict[str, str]:
        """The graph's custom metadata (``metadata_props``)."""
        return dict(self._session.get_modelmeta().custom_metadata_map)

    def __call__(self, features: Batch) -> tuple[NDArray[np.float32], NDArray[np.float32]]:
        logits, values = self._session.run(None, {"x": features})
        return logits, values


def make_evaluator(net: PolicyValueNet, input_shape: tuple[int, ...], engine: Engine = "auto") -> Evaluator:
    """An evaluator of ``net`` for inputs of ``input_shape = (C, H, W)``."""
    example = np.zeros((1, *input_shape), dtype=np.float32)
    chosen = resolve_engine(engine)
    if chosen == "onnx":
        return OnnxEvaluator(onnx_bytes(net, example))
    return TorchEvaluator(net, example, script=chosen == "torchscript")
