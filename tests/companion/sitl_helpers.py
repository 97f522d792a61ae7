"""Shared helpers: fly a companion mission against the in-process SITL over loopback, and check its log."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from companion.commands.dryrun import build, fly
from companion.geo import MAV_CMD_NAV_RETURN_TO_LAUNCH, MAV_CMD_NAV_WAYPOINT, MissionItem
from companion.missionlog import read_log
from companion.service import Service


def mission(tmp_path: Path, flavour: str, *, faults: tuple[str, ...] = (), budget_s: float = 40.0,
            speedup: float = 10.0, sensing: str = "frames", seed: int = 1, planner: str = "greedy",
            during: Any = None, stop: Any = None, overrides: dict[str, Any] | None = None,
            timeout_s: float = 60.0, notifier: Any = None,
            until_landed: bool = False) -> tuple[dict[str, Any], Service]:
    """One dry-run mission (greedy planner, short budget) and the service that flew it."""
    merged: dict[str, Any] = {"problem": {"budget_s": budget_s}}
    for section, values in (overrides or {}).items():
        merged[section] = {**merged.get(section, {}), **values}
    sitl_config, config = build(flavour, "benchmark", planner, speedup, seed, None, sensing, tmp_path,
                                list(faults), merged)
    return fly(sitl_config, config, timeout_s=timeout_s, during=during, stop=stop, notifier=notifier,
               until_landed=until_landed)


def records(service: Service, kind: str | None = None) -> list[dict[str, Any]]:
    log = read_log(service.log_dir)
    return log.records if kind is None else log.of_kind(kind)


def uploaded_missions(service: Service) -> list[list[MissionItem]]:
    return [[MissionItem(**i) for i in r["items"]] for r in records(service, "upload") if r["ok"]]


def check_complete_log(service: Service, summary: dict[str, Any]) -> None:
    """The log rebuilds the live map exactly, agrees with the summary, and the .tlog holds both directions."""
    log = read_log(service.log_dir)
    assert log.skipped == 0 and log.finished
    assert len(log.of_kind("measurement")) == summary["measurements"]
    rebuilt = log.rebuild_belief()
    assert np.array_equal(rebuilt.mean, service.record.belief.mean)
    assert np.array_equal(rebuilt.cov, service.record.belief.cov)
    assert log.of_kind("end")[-1]["summary"]["measurements"] == summary["measurements"]
    for items in uploaded_missions(service):
        assert items[-1].command == MAV_CMD_NAV_RETURN_TO_LAUNCH  # every mission ends with the end action
        for item in items[1:]:
            if item.command == MAV_CMD_NAV_WAYPOINT:
                assert service.area.is_valid(service.area.position_of(item), tolerance_m=0.05)
    from pymavlink import mavutil

    tlog = mavutil.mavlink_connection(str(service.log_dir / "traffic.tlog"))
    ours = theirs = items_sent = 0
    notes: list[str] = []
    while (m := tlog.recv_match()) is not None:
        if m.get_type() == "STATUSTEXT" and m.get_srcComponent() == 191:
            notes.append(m.text)
        if m.get_type() == "HEARTBEAT":
            if m.get_srcComponent() == 191 and m.type == 18:
                ours += 1
            elif m.get_srcComponent() == 1:
                theirs += 1
        elif m.get_type() == "MISSION_ITEM_INT" and m.get_srcComponent() == 191:
            items_sent += 1
    assert ours > 0 and theirs > 0 and items_sent > 0
    assert any(n.startswith("IPP: active") for n in notes) and any(n.startswith("IPP: replanned") for n in notes)
