"""Kalman map speed: covariance-only prediction and full update against the dense rank-m floor.

For each grid size and altitude, with one BLAS thread, the median over repeats of
- ``predict``: :func:`mapping.predict_covariance` (P⁺ as a new array, no measurement),
- ``update``: :func:`mapping.update` (mean and covariance),
- ``reward``: :func:`mapping.trace_reduction` (ROI trace reduction, P⁺ never formed),
- ``floor``: a single dense rank-m update ``P − Wᵀ W`` of the same N and m into a new array, timed in the same run
  (``syrk`` for ``Wᵀ W``, then one in-place subtraction: the cheapest dense form we know),
and the ratio predict / floor. Run: ``python benchmarks/mapping.py [--json FILE]``.
"""

from __future__ import annotations

import argparse
import json
import platform

import _common  # noqa: F401, I001  (first: pins BLAS threads, un-shadows the mapping package)
import numpy as np
from _common import median_ms

from mapping import Belief, CameraModel, GPParams, Grid, predict_covariance, trace_reduction, update

SIZES = [(10, 4.0), (15, 2.5), (30, 2.5), (50, 2.5)]
ALTITUDES = [8.0, 14.0]


def dense_rank_m_update(cov: np.ndarray, wt: np.ndarray) -> np.ndarray:
    """The floor: ``P − W Wᵀ`` for ``wt = W [N, m]`` into one new array."""
    out = wt @ wt.T
    np.subtract(cov, out, out=out)
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--json", help="also write the rows as JSON to this file")
    args = parser.parse_args()
    camera = CameraModel()
    rng = np.random.default_rng(0)
    rows = []
    for g, r in SIZES:
        grid = Grid(g, g, r)
        prior = Belief.prior(grid, GPParams())
        mask = np.ones(grid.n_cells, dtype=bool)
        for alt in ALTITUDES:
            model = camera.measurement_model(grid, grid.width_m / 2, grid.height_m / 2, alt)
            m = model.n_measurements
            z = model.simulate(np.full(grid.n_cells, 0.5), rng)
            w = rng.standard_normal((m, grid.n_cells)) * 0.01
            wt = w.T
            cov = prior.cov
            row = {
                "grid": f"{g}x{g}",
                "N": grid.n_cells,
                "altitude_m": alt,
                "m": m,
                "k": len(model.cells),
                "predict_ms": median_ms(lambda: predict_covariance(cov, model)),  # noqa: B023
                "update_ms": median_ms(lambda: update(prior, model, z)),  # noqa: B023
                "reward_ms": median_ms(lambda: trace_reduction(cov, model, mask)),  # noqa: B023
                "floor_ms": median_ms(lambda: dense_rank_m_update(cov, wt)),  # noqa: B023
            }
            row["predict_over_floor"] = row["predict_ms"] / row["floor_ms"]
            rows.append(row)
    header = f"{'grid':>6} {'N':>5} {'alt':>4} {'m':>3} {'k':>3} {'predict ms':>11} {'update ms':>10} " \
             f"{'reward ms':>10} {'floor ms':>9} {'pred/floor':>10}"
    print(f"# mapping benchmark, one BLAS thread, {platform.processor() or platform.machine()}, numpy {np.__version__}")
    print(header)
    for r_ in rows:
        print(f"{r_['grid']:>6} {r_['N']:>5} {r_['altitude_m']:>4.0f} {r_['m']:>3} {r_['k']:>3} "
              f"{r_['predict_ms']:>11.4f} {r_['update_ms']:>10.4f} {r_['reward_ms']:>10.4f} "
              f"{r_['floor_ms']:>9.4f} {r_['predict_over_floor']:>10.2f}")
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(rows, fh, indent=2)


if __name__ == "__main__":
    main()
