"""Shared set-up for the benchmark scripts: import this first.

- pins BLAS/OpenMP to one thread (before numpy is imported anywhere);
- drops this directory from ``sys.path``: ``python benchmarks/mapping.py`` would otherwise shadow the ``mapping``
  package with the script itself (likewise ``sitl.py``, ``companion.py``);
- :func:`median_ms`, the one timing loop all scripts use.
"""

from __future__ import annotations

import os
import sys
import time
from collections.abc import Callable

for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ[_var] = "1"

_here = os.path.dirname(os.path.abspath(__file__))
sys.path[:] = [p for p in sys.path if os.path.abspath(p or ".") != _here]


def median_ms(fn: Callable[[], object], min_time_s: float = 0.4, min_repeats: int = 15,
              max_repeats: int = 5000) -> float:
    """Median wall time of ``fn()`` in milliseconds, after one warm-up call."""
    import statistics

    fn()
    times: list[float] = []
    start = time.perf_counter()
    while len(times) < max_repeats and (len(times) < min_repeats or time.perf_counter() - start < min_time_s):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times) * 1e3


def variant_arg(text: str) -> tuple[str, dict[str, object]]:
    """``argparse`` type of a ``--variant LABEL=JSON`` option: ``(label, settings)``."""
    import argparse
    import json

    label, sep, settings = text.partition("=")
    try:
        value = json.loads(settings) if sep else None
    except json.JSONDecodeError:
        value = None
    if not label or not isinstance(value, dict):
        raise argparse.ArgumentTypeError(f"--variant takes LABEL=JSON-object, got {text!r}")
    return label, value
