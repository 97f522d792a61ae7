"""A mission whose prior was refitted (``problem.gp.fit``) replays from its log to the same map, bit for bit."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from companion.missionlog import MissionLogWriter, read_log
from companion.replay import REFIT_KIND, replay
from mapping import Belief, CameraModel, GPParams, Grid, PriorRefit, RefitConfig, gaussian_random_field, update

GRID = Grid(10, 10, 4.0)
PRIOR = GPParams(0.05, 6.0, 0.5)


def fly_and_log(directory: Path, config: RefitConfig, checkpoint_every: int = 4) -> tuple[Belief, list]:
    """Images fused as the service fuses them, with the refit and the records the service is to write: the
    ``measurement``, then (when one is due) the ``prior_refit`` and a checkpoint of the rebuilt map."""
    camera = CameraModel()
    rng = np.random.default_rng(3)
    truth = gaussian_random_field(GRID, rng).ravel()
    poses = [(x, y, 8.0 if (i % 3) else 14.0) for i, (x, y) in
             enumerate((x, y) for y in (6.0, 18.0, 30.0) for x in (6.0, 18.0, 30.0))]
    header = {"config": {"problem": {"gp": {**PRIOR.__dict__, "fit": None}}}, "planner": "greedy",
              "grid": {"rows": GRID.rows, "cols": GRID.cols, "resolution_m": GRID.resolution_m},
              "gp": {"variance": PRIOR.variance, "lengthscale_m": PRIOR.lengthscale_m, "mean": PRIOR.mean}}
    belief = Belief.prior(GRID, PRIOR)
    refit = PriorRefit(GRID, config, PRIOR)
    refits = []
    with MissionLogWriter(directory, header, fsync=False) as log:
        for k, pose in enumerate(poses, start=1):
            model = camera.measurement_model(GRID, *pose)
            z = model.simulate(truth, rng)
            belief = update(belief, model, z)
            log.append("measurement", {"pose_m": list(pose), "cells": model.cells, "h": model.h, "z": z,
                                       "noise_variance": model.noise_variance, "altitude_m": model.altitude_m,
                                       "elapsed_s": 10.0 * k})
            outcome = refit.add(model, z)
            if outcome is not None:
                refits.append(outcome)
                log.append(REFIT_KIND, outcome.record())
                if outcome.error is None:
                    belief = refit.belief()
                    log.append("checkpoint", {"measurements": k, "mean": belief.mean, "cov": belief.cov})
            elif k % checkpoint_every == 0:
                log.append("checkpoint", {"measurements": k, "mean": belief.mean, "cov": belief.cov})
        log.append("end", {"reason": "test"})
    return belief, refits


def test_replay_applies_the_logged_refits_and_matches_every_checkpoint(tmp_path: Path) -> None:
    live, refits = fly_and_log(tmp_path / "m", RefitConfig(after_images=4, every_images=3, restarts=0))
    assert [r.images for r in refits] == [4, 7] and all(r.error is None for r in refits)
    assert refits[-1].prior != PRIOR
    log = read_log(tmp_path / "m")
    rebuilt = replay(log)
    assert rebuilt.checkpoints == 3 and rebuilt.checkpoint_difference == 0.0 and rebuilt.warnings == []
    np.testing.assert_array_equal(rebuilt.final.mean, live.mean)
    np.testing.assert_array_equal(rebuilt.final.cov, live.cov)
    assert [r.prior for r in rebuilt.refits] == [r.prior for r in refits]
    # Resume and retraining start from the newest checkpoint: the one after the last refit holds its prior.
    resumed = log.rebuild_belief()
    np.testing.assert_array_equal(resumed.mean, live.mean)
    np.testing.assert_array_equal(resumed.cov, live.cov)


def test_without_refits_the_replay_is_the_plain_kalman_sequence(tmp_path: Path) -> None:
    """A schedule that never comes due leaves no record; the replay is the map of the fixed prior."""
    live, refits = fly_and_log(tmp_path / "m", RefitConfig(after_images=50))
    assert refits == []
    rebuilt = replay(read_log(tmp_path / "m"))
    assert rebuilt.refits == [] and rebuilt.checkpoint_difference == 0.0
    np.testing.assert_array_equal(rebuilt.final.cov, live.cov)
