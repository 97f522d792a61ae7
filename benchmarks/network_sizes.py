"""What a smaller network would cost per evaluation: the shipped model's graph against untrained networks of
other sizes, all exported the way the planner runs them (ONNX Runtime, one thread, batch 1, the shipped
model's 19 input planes on a 15 × 15 map).

The untrained networks have random weights: this measures time only, not what a trained one of that size
would plan. Sizes are rounds of seven alternating blocks of 200 calls; the figure is the median of the
blocks' medians, and the ratio is to the shipped model's in the same run. Run:
``python benchmarks/network_sizes.py [--cells 15]``.
"""

from __future__ import annotations

import argparse
import time
from dataclasses import replace

import _common  # noqa: F401  (first: pins BLAS threads)

VARIANTS: dict[str, dict[str, int]] = {
    "shipped (32 ch, 6 blocks, heads 16)": {},
    "32 ch, 4 blocks": {"blocks": 4},
    "24 ch, 6 blocks": {"channels": 24},
    "24 ch, 4 blocks": {"channels": 24, "blocks": 4},
    "16 ch, 6 blocks": {"channels": 16},
    "32 ch, 6 blocks, heads 8": {"head_channels": 8},
    "24 ch, 4 blocks, heads 8": {"channels": 24, "blocks": 4, "head_channels": 8},
}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--cells", type=int, default=15, help="map cells a side (default 15)")
    args = parser.parse_args()
    if args.cells < 3:
        parser.error(f"--cells {args.cells}: give at least 3")

    import numpy as np
    import onnxruntime as ort
    import torch

    from planning.alphazero.inference import onnx_bytes
    from planning.alphazero.model import DEFAULT_MODEL, load_model
    from planning.alphazero.network import PolicyValueNet, count_macs, parameter_count

    torch.set_num_threads(1)
    shipped = load_model(DEFAULT_MODEL)
    cfg = shipped.config
    x = np.random.default_rng(0).random((1, cfg.in_channels, args.cells, args.cells), dtype=np.float32)
    sessions = {}
    for name, change in VARIANTS.items():
        net = shipped.net if not change else PolicyValueNet(
            replace(cfg, architecture=replace(cfg.architecture, **change))).eval()
        options = ort.SessionOptions()
        options.intra_op_num_threads = options.inter_op_num_threads = 1
        session = ort.InferenceSession(onnx_bytes(net, x), options, providers=["CPUExecutionProvider"])
        sessions[name] = (session, count_macs(net, torch.from_numpy(x)), parameter_count(net))
    blocks: dict[str, list[float]] = {name: [] for name in sessions}
    for _ in range(7):
        for name, (session, _, _) in sessions.items():
            for _ in range(20):
                session.run(None, {"x": x})
            times = []
            for _ in range(200):
                t0 = time.perf_counter()
                session.run(None, {"x": x})
                times.append(time.perf_counter() - t0)
            blocks[name].append(float(np.median(times)) * 1e3)
    base = float(np.median(blocks[next(iter(blocks))]))
    print(f"{args.cells}×{args.cells} map, {cfg.in_channels} input planes, batch 1, ONNX Runtime one thread")
    for name, (_, macs, params) in sessions.items():
        ms = float(np.median(blocks[name]))
        print(f"{name:36s} {macs / 1e6:6.1f} M MACs {params:7d} parameters  {ms:.3f} ms  ({ms / base:.2f}×)")


if __name__ == "__main__":
    main()
