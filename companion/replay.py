"""A mission rebuilt from its log alone, its summary figures, and the field report (``companion replay``).

:func:`replay` fuses every logged measurement into the logged prior, in order, with the same Kalman update as
the service, and where a ``prior_refit`` record (:data:`REFIT_KIND`, ``problem.gp.fit``) follows measurement
``k`` it rebuilds the map under the refitted prior from measurements ``1 … k`` as the service did
(:func:`mapping.refitted_belief`; the logged values are applied, the fit is not run again): the map after
measurement ``k`` is bit for bit the live map after it (checked against every map checkpoint in the log;
:attr:`Replay.checkpoint_difference` is the largest relative difference found, 0.0 when exact). A torn last
record or a corrupt line is skipped (it is counted and reported as a warning), never fatal.

Metrics after each measurement follow the service: the ROI uncertainty ``Tr_ROI(P)`` over the ground truth's
ROI (``x ≥ μ_th``) when the log carries the ground truth (SITL and simulated sensing), else over the belief's
planning ROI; the ROI RMSE only with a ground truth. The time axis is the effective mission time the service
charged when it fused each image (``elapsed_s`` of the measurement record).

:func:`summary` gives the same keys as ``companion --sitl``'s summary, recomputed from the records (the counts
through :func:`companion.state.restore`, the resume logic of the service); a finished log's own ``end`` summary
is compared key by key (:attr:`Replay.summary_mismatch`).
"""

from __future__ import annotations

import math
import statistics
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from companion.missionlog import LOG_NAME, LogError, MissionLog, decode_array, read_log
from companion.state import restore
from mapping import Belief, MeasurementModel, Refit, evaluate_map, refitted_belief, roi_trace, update
from mapping.grid import FloatArray
from planning.config import ConfigError, from_mapping
from planning.problem import PlanningProblem, Position, ProblemConfig

SUMMARY_KEYS = ("planner", "flavour", "waypoints", "measurements", "budget_s", "mission_time_s", "hover_wait_s",
                "initial_roi_trace", "final_roi_trace", "final_roi_rmse", "replan_ms_p50", "replan_ms_p95",
                "uploads", "upload_retries", "upload_failures", "log_dir")
"""The keys of ``companion --sitl``'s summary (:data:`companion.commands.dryrun.SUMMARY_KEYS`)."""

REFIT_KIND = "prior_refit"
"""The record of a refit of the prior (its fields: :meth:`mapping.Refit.record`); written after the
``measurement`` record of image ``images`` and before any checkpoint of the refitted map."""


def mission_dirs(path: str | Path) -> list[Path]:
    """The mission directories at ``path``: a ``mission.log`` file, a mission directory, or a state directory
    (``--log-dir`` of ``companion --sitl``, ``log.state_dir`` of the service) holding ``missions/*/``, oldest
    first. :class:`LogError` (one line) when there is none."""
    p = Path(path)
    if p.is_file():
        return [p.parent]
    if (p / LOG_NAME).is_file():
        return [p]
    found = sorted(d for d in (p / "missions").glob("*") if (d / LOG_NAME).is_file()) if p.is_dir() else []
    if not found:
        what = "does not exist" if not p.exists() else f"holds no {LOG_NAME} (nor missions/*/{LOG_NAME})"
        raise LogError(f"mission log {p}: {what}")
    return found


def problem_of(log: MissionLog) -> ProblemConfig:
    """The planning problem the mission was flown with (header config and grid), starting where it started."""
    header = log.header
    try:
        raw = dict(header["config"]["problem"])
        g = header["grid"]
        grid = {"rows": int(g["rows"]), "cols": int(g["cols"]), "resolution_m": float(g["resolution_m"])}
        raw["gp"] = dict(header["gp"])
    except (KeyError, TypeError, ValueError):
        raise LogError(f"mission log {log.path}: its header lacks the config, grid or gp record") from None
    width, height = grid["cols"] * grid["resolution_m"], grid["rows"] * grid["resolution_m"]
    start = mission_start(log)
    if start is None or not (0.0 <= start[0] <= width and 0.0 <= start[1] <= height and start[2] > 0):
        start = (width / 2, height / 2, max(raw.get("altitudes_m", ProblemConfig().altitudes_m)))
    try:
        return from_mapping(ProblemConfig, {**raw, "grid": grid, "start_m": list(start)}, path="problem")
    except ConfigError as exc:
        raise LogError(f"mission log {log.path}: its problem config does not load here ({exc})") from None


def mission_start(log: MissionLog) -> Position | None:
    """Where planning started (``preflight``, else ``handover`` record), map frame."""
    for kind in ("preflight", "handover"):
        for r in log.of_kind(kind):
            if r.get("start_m") is not None:
                x, y, z = r["start_m"]
                return (float(x), float(y), float(z))
    return None


@dataclass(frozen=True)
class ReplayStep:
    """The map after one measurement (``index 0``: the prior, before the first image)."""

    index: int
    elapsed_s: float
    """Effective mission time charged when the image was fused."""
    pose_m: Position | None
    """Where the image was taken (``None`` for the prior)."""
    roi_trace: float
    roi_rmse: float | None
    """``None`` without a ground truth."""
    logged_roi_trace: float | None
    """What the service logged for this measurement (``None`` for the prior)."""


@dataclass
class Replay:
    """A mission rebuilt from its log."""

    log: MissionLog
    problem: PlanningProblem
    truth: FloatArray | None
    """``[N]`` ground truth when the log carries one."""
    prior: Belief
    final: Belief
    steps: list[ReplayStep]
    checkpoints: int
    """Map checkpoints compared with the rebuilt map."""
    checkpoint_difference: float
    """Largest ``max |Δ| / max |logged|`` over the checkpoints' means and covariances (0.0: bit for bit)."""
    warnings: list[str] = field(default_factory=list)
    refits: list[Refit] = field(default_factory=list)
    """The logged refits of the prior, in order (``problem.gp.fit``)."""

    @property
    def directory(self) -> Path:
        return self.log.path.parent


def roi_metrics(problem: PlanningProblem, truth: FloatArray | None, belief: Belief) -> tuple[float, float | None]:
    """``(Tr_ROI, RMSE_ROI or None)`` as the service computes them (see the module docstring)."""
    if truth is not None:
        m = evaluate_map(belief.mean, belief.variance, truth)
        return m.roi_trace, m.roi_rmse
    return roi_trace(belief.variance, problem.roi(belief)), None


def _relative_difference(a: FloatArray, b: FloatArray) -> float:
    scale = float(np.max(np.abs(b))) if b.size else 0.0
    diff = float(np.max(np.abs(a - b))) if a.size else 0.0
    return diff / scale if scale > 0 else diff


def replay(log: MissionLog) -> Replay:
    """Rebuild the mission in ``log`` (see the module docstring)."""
    problem = PlanningProblem(problem_of(log))
    truth = decode_array(log.header["truth"]).astype(np.float64).ravel() if "truth" in log.header else None
    if truth is not None and truth.size != problem.grid.n_cells:
        raise LogError(f"mission log {log.path}: its ground truth has {truth.size} cells, the grid "
                       f"{problem.grid.n_cells}")
    warnings = []
    if log.skipped:
        what = "a torn last record" if log.torn_tail and log.skipped == 1 else f"{log.skipped} unreadable line(s)"
        warnings.append(f"mission log {log.path}: skipped {what} (the mission was cut off or the file damaged)")
    prior = log.prior()
    trace0, rmse0 = roi_metrics(problem, truth, prior)
    steps = [ReplayStep(0, 0.0, None, trace0, rmse0, None)]
    checkpoints = {int(c["measurements"]): c for c in log.of_kind("checkpoint")}
    belief, worst, compared = prior, 0.0, 0
    refits = [Refit.from_record(r) for r in log.of_kind(REFIT_KIND)]
    refit_after = {r.images: r for r in refits if r.error is None}
    models: list[MeasurementModel] = []
    values: list[FloatArray] = []
    for k, (model, z, record) in enumerate(log.measurements(), start=1):
        belief = update(belief, model, z)
        models.append(model)
        values.append(z)
        if k in refit_after:
            belief = refitted_belief(problem.grid, refit_after[k].prior, models, values)
        trace, rmse = roi_metrics(problem, truth, belief)
        pose = record.get("pose_m")
        steps.append(ReplayStep(k, float(record.get("elapsed_s", math.nan)),
                                None if pose is None else (float(pose[0]), float(pose[1]), float(pose[2])),
                                trace, rmse, record.get("roi_trace")))
        if k in checkpoints:
            c = checkpoints[k]
            worst = max(worst, _relative_difference(belief.mean, decode_array(c["mean"])),
                        _relative_difference(belief.cov, decode_array(c["cov"])))
            compared += 1
    if worst > 1e-12:
        warnings.append(f"mission log {log.path}: the rebuilt map differs from the logged checkpoints by up to "
                        f"{worst:.2g} (relative); a measurement record may be missing")
    return Replay(log, problem, truth, prior, belief, steps, compared, worst, warnings, refits)


def load(path: str | Path) -> Replay:
    """Read and rebuild one mission (``path`` as in :func:`mission_dirs`; the newest mission of a state dir)."""
    return replay(read_log(mission_dirs(path)[-1]))


def percentile_ms(ms: list[float], q: float) -> float | None:
    """The service's read-out: the sample at rank ``ceil(q · n)`` (q = 0.5 as the median)."""
    if not ms:
        return None
    s = sorted(ms)
    if q == 0.5:
        return round(statistics.median(s), 2)
    return round(s[min(len(s) - 1, math.ceil(q * len(s)) - 1)], 2)


def summary(rebuilt: Replay) -> dict[str, Any]:
    """The mission's figures under :data:`SUMMARY_KEYS` (and ``skipped_captures``, ``state``)."""
    log = rebuilt.log
    record = restore(log)
    vehicles = log.of_kind("vehicle")
    states = log.of_kind("state")
    if record.mission_time_s is not None:
        mission_time = float(record.mission_time_s)
    else:  # cut off before the end: the budget clock up to the last record written
        times = [r["autopilot_time_s"] for r in log.records if r.get("autopilot_time_s") is not None]
        start = record.budget_start_s
        mission_time = max(0.0, times[-1] - start) if times and start is not None else 0.0
    initial, final = rebuilt.steps[0], rebuilt.steps[-1]
    return {
        "planner": log.header.get("planner"),
        "flavour": vehicles[-1].get("autopilot") if vehicles else None,
        "waypoints": len(record.waypoints),
        "measurements": record.measurements,
        "budget_s": rebuilt.problem.config.budget_s,
        "mission_time_s": round(mission_time, 3),
        "hover_wait_s": round(record.hover_wait_s, 3),
        "initial_roi_trace": round(initial.roi_trace, 4),
        "final_roi_trace": round(final.roi_trace, 4),
        "final_roi_rmse": None if final.roi_rmse is None else round(final.roi_rmse, 4),
        "replan_ms_p50": percentile_ms(record.replan_ms, 0.5),
        "replan_ms_p95": percentile_ms(record.replan_ms, 0.95),
        "uploads": record.uploads,
        "upload_retries": record.upload_retries,
        "upload_failures": record.upload_failures,
        "log_dir": str(rebuilt.directory),
        "skipped_captures": record.skipped_captures,
        "recovered_images": record.recovered_images,
        "lost_images": record.lost_images,
        "state": "done" if log.finished else (states[-1]["state"] if states else "connecting"),
    }


def summary_mismatch(rebuilt: Replay, recomputed: dict[str, Any]) -> dict[str, Any]:
    """Keys whose recomputed value differs from the log's own ``end`` summary: ``{key: [logged, replayed]}``
    (empty when they agree or the log has no ``end`` record; ``log_dir`` is not compared, logs move)."""
    ends = rebuilt.log.of_kind("end")
    if not ends:
        return {}
    logged = ends[-1].get("summary", {})
    return {k: [logged.get(k), recomputed.get(k)] for k in SUMMARY_KEYS
            if k != "log_dir" and k in logged and logged.get(k) != recomputed.get(k)}
