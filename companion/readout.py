"""The mission's read-outs: the summary ``companion --sitl`` and ``companion run`` print and log at the end, and
the progress after each image."""

from __future__ import annotations

import statistics
from typing import TYPE_CHECKING, Any

from mapping import evaluate_map

if TYPE_CHECKING:
    from companion.service import Service


def progress(svc: Service) -> dict[str, Any]:
    """What the dry run's progress bar shows after each image."""
    r = svc.record
    return {"state": svc.state, "measurements": r.measurements, "waypoints": len(r.waypoints),
            "elapsed_s": svc.budget.elapsed_s(), "budget_s": svc.config.problem.budget_s,
            "roi_trace": svc.fusion.roi_trace(r.belief)}


def summary(svc: Service) -> dict[str, Any]:
    """The mission's figures (the keys ``companion --sitl`` prints)."""
    r = svc.record
    final = r.belief
    truth = svc.sensing.truth
    rmse = evaluate_map(final.mean, final.variance, truth).roi_rmse if truth is not None else None
    ms = sorted(r.replan_ms)
    mission_time = r.mission_time_s if r.mission_time_s is not None else svc.budget.elapsed_s()
    return {
        "planner": svc.planner_name,
        "flavour": svc.vehicle.profile.name if svc.vehicle.profile else None,
        "waypoints": len(r.waypoints),
        "measurements": r.measurements,
        "budget_s": svc.config.problem.budget_s,
        "mission_time_s": round(mission_time, 3),
        "hover_wait_s": round(r.hover_wait_s, 3),
        "initial_roi_trace": round(svc.fusion.roi_trace(svc.problem.prior_belief()), 4),
        "final_roi_trace": round(svc.fusion.roi_trace(final), 4),
        "final_roi_rmse": None if rmse is None else round(rmse, 4),
        "replan_ms_p50": round(statistics.median(ms), 2) if ms else None,
        "replan_ms_p95": round(ms[min(len(ms) - 1, -(-95 * len(ms) // 100) - 1)], 2) if ms else None,
        "uploads": r.uploads,
        "upload_retries": r.upload_retries,
        "upload_failures": r.upload_failures,
        "skipped_captures": r.skipped_captures,
        "recovered_images": r.recovered_images,
        "lost_images": r.lost_images,
        "mission_restarts": r.mission_restarts,
        "leg_overhead_s": round(r.leg_overhead_s, 3),
        "leg_profile_overhead_s": round(r.leg_profile_overhead_s, 3),
        "legs_timed": r.legs_timed,
        "dropped_inputs": dict(svc.vehicle.dropped),
        "state": svc.state,
        "log_dir": str(svc.log_dir),
    }
