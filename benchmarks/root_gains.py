"""The greedy step inside the learned planner's root: every valid image's ROI trace reduction at once.

``greedy_prior`` (docs/alphazero.md) needs greedy's choice at every replan, i.e. :meth:`PredictedCovariance.gains`
over all valid lattice actions (≈ 37 at a map corner, ≈ 105 in the open with the benchmark's 11 m radius, at
either altitude). This script times it on 15 × 15 and 40 × 40 maps (cells of 2.5 m, the benchmark preset
otherwise, its prior covariance; ROI a fixed random two thirds of the cells), at a corner and in the middle of
the map, on the root belief and after two predicted images (the ``F`` term of a tree node), against

- ``one``: the same gains one image at a time (:meth:`PredictedCovariance.gain`, what the greedy planner does);
- ``actions``: :meth:`PredictedCovariance.action_gains` over the problem's shared image supports
  (:class:`~planning.prediction.ImageRows`, registered before the timing: what the learned planner's root uses);
- ``--ref REV``: ``gains`` of ``planning/prediction.py`` at git revision ``REV`` (the "before"), interleaved.

Every row checks that all versions agree to 1e-9 (relative). Medians of 40 interleaved calls; ratios are the
medians of the per-round ratios. Run: ``python benchmarks/root_gains.py [--ref REV]``.
"""

from __future__ import annotations

import argparse
import subprocess
import time
import types
from collections.abc import Callable
from dataclasses import replace
from pathlib import Path

import _common  # noqa: F401  (first: pins BLAS threads)
import numpy as np

from mapping.grid import Grid
from planning.prediction import ImageRows, PredictedCovariance
from planning.problem import PlanningProblem, preset

REPO = Path(__file__).resolve().parents[1]


def _reference(rev: str) -> type:
    source = subprocess.run(["git", "show", f"{rev}:planning/prediction.py"], cwd=REPO, check=True,
                            capture_output=True, text=True).stdout
    module = types.ModuleType("reference_prediction")
    exec(compile(source, f"{rev}:planning/prediction.py", "exec"), module.__dict__)
    return module.PredictedCovariance


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--ref", help="git revision whose PredictedCovariance.gains to time beside this one")
    parser.add_argument("--rounds", type=int, default=40)
    args = parser.parse_args()
    reference = _reference(args.ref) if args.ref else None
    print(f"{'map':>7} {'where':>8} {'state':>5} {'images':>6} {'this ms':>8} {'one ms':>7} {'one/this':>8}"
          f" {'actions ms':>10} {'this/actions':>12}"
          + (f" {'ref ms':>7} {'ref/this':>8}" if reference else ""))
    for cells in (15, 40):
        problem = PlanningProblem(replace(preset("benchmark"), grid=Grid(cells, cells, 2.5), budget_s=600.0))
        cov = problem.prior_belief().cov
        roi = np.random.default_rng(0).random(cells * cells) > 1 / 3
        positions = problem.lattice.positions
        for where, xy in (("corner", (2.0, 2.0)), ("middle", (cells * 1.25, cells * 1.25))):
            here = np.array([*xy, 14.0])
            actions = np.array([a for a in range(problem.lattice.size)
                                if np.linalg.norm(positions[a] - here) <= problem.config.radius_m])
            models = [problem.action_model(int(a)) for a in actions]
            images = ImageRows(problem.action_model, problem.lattice.size)
            images.rows(actions)
            for state in ("root", "F"):
                versions: dict[str, Callable[[], np.ndarray]] = {}
                this = PredictedCovariance(cov)
                ref = reference(cov) if reference else None
                if state == "F":
                    for model in (models[0], models[-1]):
                        this, _ = this.after(model, roi)
                        if ref is not None:
                            ref, _ = ref.after(model, roi)
                versions["this"] = lambda p=this, ms=models, r=roi: p.gains(ms, r)
                versions["one"] = lambda p=this, ms=models, r=roi: np.array([p.gain(m, r) for m in ms])
                versions["actions"] = lambda p=this, a=actions, r=roi, i=images: p.action_gains(i, a, r)
                if ref is not None:
                    versions["ref"] = lambda p=ref, ms=models, r=roi: p.gains(ms, r)
                expected = versions["one"]()
                for name, fn in versions.items():
                    np.testing.assert_allclose(fn(), expected, rtol=1e-9, err_msg=name)
                times: dict[str, list[float]] = {name: [] for name in versions}
                for _ in range(args.rounds):
                    for name, fn in versions.items():
                        t0 = time.perf_counter()
                        fn()
                        times[name].append(time.perf_counter() - t0)
                t = {name: np.array(v) for name, v in times.items()}
                line = (f"{cells:>3}×{cells:<3} {where:>8} {state:>5} {len(models):>6} "
                        f"{np.median(t['this']) * 1e3:>8.2f} {np.median(t['one']) * 1e3:>7.2f} "
                        f"{np.median(t['one'] / t['this']):>8.2f} {np.median(t['actions']) * 1e3:>10.2f} "
                        f"{np.median(t['this'] / t['actions']):>12.2f}")
                if reference:
                    line += f" {np.median(t['ref']) * 1e3:>7.2f} {np.median(t['ref'] / t['this']):>8.2f}"
                print(line, flush=True)


if __name__ == "__main__":
    main()
