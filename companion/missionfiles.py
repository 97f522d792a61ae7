"""A mission's files and record: a new mission's log (and ``.tlog``) with the parts reset, a resumed one read
back, and the end record (the last checkpoint and the summary) when a mission finishes.

The log is the mission's truth (:mod:`companion.missionlog`): a killed companion finds the unfinished mission of
the same config and planner (:func:`companion.state.find_resumable`) and carries on from it.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import TYPE_CHECKING

from companion import readout
from companion.link import Tlog
from companion.missionlog import MissionLogWriter, read_log
from companion.state import MissionRecord, Resumable, belief_digest, mission_header, new_mission_dir

if TYPE_CHECKING:
    from companion.service import Service


class MissionFiles:
    """Where :attr:`Service.log` and :attr:`Service.record` come from."""

    def __init__(self, service: Service) -> None:
        self.svc = service

    def open_new(self) -> None:
        """A new mission: its log (and ``.tlog``), a fresh record, the parts reset."""
        svc = self.svc
        c = svc.config
        header = mission_header(c, svc.sensing.truth, svc.header_extra)
        svc.log = MissionLogWriter(new_mission_dir(Path(c.log.state_dir)), header, fsync=c.log.fsync)
        svc.record = MissionRecord.fresh(svc.problem.prior_belief())
        svc.landed = False
        svc.replanner.reset()
        svc.mission.reset()
        svc.ending.reset()
        svc.hold.reset()
        svc.budget.reset()
        svc.fusion.start_mission()
        self.attach_tlog()
        svc.flight.new_mission()

    def resume(self, resumed: Resumable) -> None:
        """Carry on with an unfinished mission of this config: its record, its map rebuilt from the log."""
        svc = self.svc
        svc.log = MissionLogWriter(resumed.directory, fsync=svc.config.log.fsync)
        svc.record = resumed.record
        svc.fusion.start_mission(read_log(resumed.directory))
        svc.event("resume", measurements=svc.record.measurements, waypoints=len(svc.record.waypoints),
                  budget_start_s=svc.record.budget_start_s, belief_sha256=belief_digest(svc.record.belief),
                  pid=os.getpid())
        self.attach_tlog()

    def next_mission(self) -> None:
        """Close this mission's log and open the next one's."""
        self.svc.log.close()
        self.open_new()

    def attach_tlog(self) -> None:
        svc = self.svc
        if svc.link.tlog is not None:
            svc.link.tlog.close()
        svc.link.tlog = Tlog(svc.log.tlog_path) if svc.config.link.tlog else None

    def finish(self, reason: str) -> None:
        """The mission's end record: the last images fused, a checkpoint of the map, the summary."""
        svc = self.svc
        svc.fusion.collect(wait=True)
        svc.fusion.checkpoint()
        svc.record.finished = True
        svc.event("end", reason=reason, summary=readout.summary(svc))
