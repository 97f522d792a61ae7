"""The mission's state, and how a restarted service gets it back from the mission log.

:class:`MissionRecord` is everything the service must not lose: the map, the committed waypoints, which were
measured, when the budget clock started (autopilot time), whether planning has ended, and the running totals of
the summary. Every change to it is logged first, so :func:`restore` can rebuild it from the log alone: the map
from the newest checkpoint plus the later measurements (bit for bit), the rest by replaying the records in order.

A mission is resumable when its log has no ``end`` record and was written for the same map and planning problem
(:func:`find_resumable`). Mission logs live in ``<state_dir>/missions/<UTC time>-<4 hex>/``.
"""

from __future__ import annotations

import hashlib
import json
import os
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from companion.flightparams import profile_of
from companion.legtime import LegTimeModel
from companion.missionlog import LOG_NAME, LogError, MissionLog, encode_array, read_log
from mapping import Belief
from planning.problem import FlightModel, Position

if TYPE_CHECKING:
    from companion.config import CompanionConfig


@dataclass
class MissionRecord:
    """The state of one mission (see the module docstring)."""

    belief: Belief
    waypoints: list[Position] = field(default_factory=list)
    """Committed measurement positions in flight order, map frame."""
    start_m: Position | None = None
    """Where planning started."""
    takeoff_m: Position | None = None
    next_waypoint: int = 0
    """First waypoint neither measured nor given up."""
    measurements: int = 0
    uploaded_waypoints: int = 0
    """Waypoints the vehicle holds after the last successful upload."""
    budget_start_s: float | None = None
    """Autopilot time (s since boot) when the budget clock started."""
    planning_done: bool = False
    mission_time_s: float | None = None
    finished: bool = False
    waiting_since_s: float | None = None
    """Autopilot time since which the vehicle has had no queued waypoint left (hover wait running)."""
    hover_wait_s: float = 0.0
    leg_overhead_s: float = 0.0
    """Mean of (flown − planned) time of the legs flown between consecutive waypoints, where a leg is planned with
    the planning model when it is flown: the vehicle's profile plus the correction learnt from the legs before it
    (:mod:`companion.flightparams`); what the planner and the budget cost legs with. Seconds."""
    leg_profile_overhead_s: float = 0.0
    """Mean of (flown − the vehicle's profile alone) time of those legs: what the correction had to learn, seconds."""
    legs_timed: int = 0
    leg_model: LegTimeModel = field(default_factory=LegTimeModel)
    """The correction learnt in flight: flown − profile ≈ c0 + c1·d."""
    flight_profile: FlightModel | None = None
    """The vehicle's flight profile from its own limits (``flight_model`` record); ``None`` until read."""
    leg_distance_sum_m: float = 0.0
    replan_ms: list[float] = field(default_factory=list)
    uploads: int = 0
    upload_retries: int = 0
    upload_failures: int = 0
    items_sent: int = 0
    skipped_captures: int = 0
    recovered_images: int = 0
    """Images whose camera event was never heard, fused from their geotagged frames (:mod:`companion.fusion`)."""
    lost_images: int = 0
    """Gaps in the image indices that no frame filled (``image_lost`` records)."""
    gate_refusals: int = 0
    mission_restarts: int = 0
    """ArduCopter's "Auto mission changed, restarted command" STATUSTEXTs (its current waypoint restarted because
    the mission was written in AUTO) since the budget clock started."""

    @classmethod
    def fresh(cls, prior: Belief) -> MissionRecord:
        return cls(prior)


MISSION_RESTART_TEXT = "Auto mission changed"
"""How ArduCopter's STATUSTEXT begins when a write in AUTO made it restart (or fail to restart) its current
command (``ModeAuto::run``)."""


def belief_digest(belief: Belief) -> str:
    """SHA-256 of the map's exact bytes (mean, then covariance): equal digests mean the same map bit for bit."""
    h = hashlib.sha256()
    h.update(np.ascontiguousarray(belief.mean).tobytes())
    h.update(np.ascontiguousarray(belief.cov).tobytes())
    return h.hexdigest()


def _pos(v: Any) -> Position | None:
    return None if v is None else (float(v[0]), float(v[1]), float(v[2]))


def is_replan(rec: dict[str, Any]) -> bool:
    """A ``plan`` record of a planner's answer (a waypoint, or "done", with its latency), not the end of planning
    that the budget's end or a planner failure logs (``planning_ms`` 0, no latency): only answers are the
    mission's replanning times, live (``MissionRecord.replan_ms``) as in a replay."""
    return rec.get("chosen_m") is not None or "latency_ms" in rec


def restore(log: MissionLog) -> MissionRecord:
    """The record as it was when the log's last valid record was written."""
    r = MissionRecord(log.rebuild_belief())
    for rec in log.records:
        kind = rec["kind"]
        if kind == "preflight":
            r.start_m, r.takeoff_m = _pos(rec.get("start_m")), _pos(rec.get("takeoff_m"))
        elif kind == "handover" and r.start_m is None:
            r.start_m = _pos(rec.get("start_m"))
        elif kind == "plan":
            if is_replan(rec):
                r.replan_ms.append(float(rec["planning_ms"]))
            if rec.get("chosen_m") is None:
                r.planning_done = True
            else:
                r.waypoints.append(_pos(rec["chosen_m"]))  # type: ignore[arg-type]
        elif kind == "measurement":
            r.measurements += 1
            r.recovered_images += bool(rec.get("recovered"))
            r.leg_overhead_s = float(rec.get("leg_overhead_s", r.leg_overhead_s))
            r.leg_profile_overhead_s = float(rec.get("leg_profile_overhead_s", r.leg_profile_overhead_s))
            r.legs_timed = int(rec.get("legs_timed", r.legs_timed))
            r.next_waypoint = max(r.next_waypoint, int(rec["index"]) + 1)
        elif kind == "leg":
            r.leg_model.add_logged(rec)
            r.leg_distance_sum_m += float(rec["distance_m"])
        elif kind == "flight_model":
            r.flight_profile = profile_of(rec)
        elif kind == "waypoint_missed":
            r.next_waypoint = max(r.next_waypoint, int(rec["index"]) + 1)
        elif kind == "capture_skipped":
            r.skipped_captures += 1
        elif kind == "image_lost":
            r.lost_images += 1
        elif kind == "gate_refused":
            r.gate_refusals += 1
        elif kind == "autopilot_statustext" and r.budget_start_s is not None \
                and str(rec.get("text", "")).startswith(MISSION_RESTART_TEXT):
            r.mission_restarts += 1
        elif kind == "budget_start":
            r.budget_start_s = float(rec["budget_start_s"])
        elif kind == "upload":
            r.uploads += 1
            r.upload_retries += int(rec["resends"]) + int(rec["restarts"])
            r.items_sent += int(rec["items_sent"])
            if rec["ok"]:
                r.uploaded_waypoints = int(rec["waypoints"])
            else:
                r.upload_failures += 1
        elif kind == "hover_start":
            r.waiting_since_s = float(rec["since_s"])
        elif kind == "hover":
            r.hover_wait_s += float(rec["wait_s"])
            r.waiting_since_s = None
        elif kind == "hover_unseen":
            r.hover_wait_s += float(rec["wait_s"])
        elif kind == "end_action":
            r.mission_time_s = rec.get("mission_time_s")
        elif kind == "end":
            r.finished = True
    return r


@dataclass(frozen=True)
class Resumable:
    directory: Path
    record: MissionRecord


def _normalised(x: Any) -> Any:
    return json.loads(json.dumps(x))


def find_resumable(state_dir: Path, config_mapping: dict[str, Any], planner: str) -> Resumable | None:
    """The newest unfinished mission in ``state_dir`` logged for the same area, problem and planner."""
    root = state_dir / "missions"
    if not root.is_dir():
        return None
    want = _normalised({"area": config_mapping["area"], "problem": config_mapping["problem"]})
    for directory in sorted((d for d in root.iterdir() if (d / LOG_NAME).is_file()), reverse=True):
        try:
            log = read_log(directory)
        except LogError:
            continue
        header_config = log.header.get("config", {})
        same = _normalised({"area": header_config.get("area"), "problem": header_config.get("problem")}) == want
        if log.finished or not same or log.header.get("planner") != planner:
            continue
        return Resumable(directory, restore(log))
    return None


def mission_header(config: CompanionConfig, truth: Any | None, extra: dict[str, Any]) -> dict[str, Any]:
    """The header of a new mission log: the config, the planner, the grid and GP prior, the true field when the
    sensing source knows it (simulated missions), and ``extra``."""
    c = config
    header: dict[str, Any] = {
        "config": c.as_mapping(), "planner": c.planner.name,
        "grid": {"rows": c.area.rows, "cols": c.area.cols, "resolution_m": c.area.resolution_m},
        "gp": {"variance": c.problem.gp.variance, "lengthscale_m": c.problem.gp.lengthscale_m,
               "mean": c.problem.gp.mean},
        **extra,
    }
    if truth is not None:
        header["truth"] = encode_array(np.asarray(truth))
    return header


def new_mission_dir(state_dir: Path) -> Path:
    """A fresh, empty mission directory under ``state_dir/missions``."""
    root = state_dir / "missions"
    root.mkdir(parents=True, exist_ok=True)
    while True:
        name = time.strftime("%Y%m%dT%H%M%SZ", time.gmtime()) + "-" + os.urandom(2).hex()
        path = root / name
        try:
            path.mkdir()
        except FileExistsError:
            continue
        return path
