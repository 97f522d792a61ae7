"""Shared helpers: fly a companion mission against the in-process SITL over loopback (optionally with junk on
the link), and check its log."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from collections.abc import Callable, Iterator, Mapping
from pathlib import Path
from typing import Any

import numpy as np

from companion.commands.dryrun import build, fly
from companion.geo import MissionItem
from companion.mav import MAV_CMD_NAV_RETURN_TO_LAUNCH, MAV_CMD_NAV_WAYPOINT
from companion.missionlog import decode_array, read_log
from companion.service import Service
from sitl.junk import JunkSender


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


class JunkOnLink:
    """:mod:`sitl.junk` at the companion's end of the link, from the moment its socket is bound: pass
    :meth:`during` as a mission's ``during`` (it chains ``then``), call :meth:`stop` after.

    ``process``: the sender runs as its own process (``python -m sitl.junk``), as junk from another machine
    would, instead of a thread in the test's process (which shares the interpreter lock with the service)."""

    def __init__(self, rate_hz: float, seed: int, *, heartbeat_hz: float = 0.0, process: bool = False,
                 then: Callable[..., None] | None = None, **junk: Any) -> None:
        self.rate_hz, self.seed, self.heartbeat_hz, self.process, self.junk = rate_hz, seed, heartbeat_hz, process, junk
        self._then = then
        self._thread: JunkSender | None = None
        self._proc: subprocess.Popen[str] | None = None
        self.counts: dict[str, int] = {}
        """Datagrams sent per kind, known after :meth:`stop`."""

    def during(self, service: Service, sim: Any, operator: Any) -> None:
        if self._thread is None and self._proc is None:
            address = service.link.local_address
            if address is not None:
                self._start(("127.0.0.1" if address[0] in ("0.0.0.0", "") else address[0], address[1]))
        if self._then is not None:
            self._then(service, sim, operator)

    def _start(self, address: tuple[str, int]) -> None:
        if not self.process:
            self._thread = JunkSender(address, self.rate_hz, seed=self.seed, heartbeat_hz=self.heartbeat_hz,
                                      **self.junk).start()
            return
        args = [sys.executable, "-m", "sitl.junk", "--to", f"{address[0]}:{address[1]}", "--rate",
                str(self.rate_hz), "--seed", str(self.seed), "--heartbeat-hz", str(self.heartbeat_hz)]
        if "kinds" in self.junk:
            args += ["--kinds", ",".join(self.junk["kinds"])]
        if "foreign_system" in self.junk:
            args += ["--foreign-system", str(self.junk["foreign_system"])]
        self._proc = subprocess.Popen(args, stdout=subprocess.PIPE, text=True)

    def stop(self) -> None:
        if self._thread is not None:
            self._thread.stop()
            self.counts = dict(self._thread.counts)
        if self._proc is not None:
            self._proc.terminate()
            out, _ = self._proc.communicate(timeout=30)
            self.counts = json.loads(out.splitlines()[-1]) if out.strip() else {}


def junk_mission(tmp_path: Path, flavour: str, junk: JunkOnLink, **kwargs: Any) -> tuple[dict[str, Any], Service]:
    """:func:`mission` with ``junk`` on the link for the whole flight (its counts are set when this returns)."""
    junk._then = kwargs.pop("during", None)
    try:
        return mission(tmp_path, flavour, during=junk.during, **kwargs)
    finally:
        junk.stop()


_NUMERIC_RECORDS = ("measurement", "leg", "checkpoint")
"""Record kinds every field of which is a number, a string or a flag: a ``null`` there was a NaN or an infinity
(the log writer turns non-finite floats into ``null``)."""


def _values(value: Any) -> Iterator[Any]:
    if isinstance(value, Mapping):
        if set(value) == {"dtype", "shape", "b64"}:
            yield decode_array(value)
            return
        for v in value.values():
            yield from _values(v)
    elif isinstance(value, list):
        for v in value:
            yield from _values(v)
    else:
        yield value


def non_finite_in_log(log_dir: Path) -> int:
    """NaN and infinities in a mission log: non-finite numbers in its records (JSON's ``NaN`` / ``Infinity``,
    which the reader accepts) and in any array they hold, and ``null`` in the records that only hold numbers
    (:data:`_NUMERIC_RECORDS`)."""
    count = 0
    for record in read_log(log_dir).records:
        for v in _values(record):
            if isinstance(v, np.ndarray) and v.dtype.kind in "fc":
                count += int(np.count_nonzero(~np.isfinite(v)))
            elif isinstance(v, float) and not math.isfinite(v):
                count += 1
            elif v is None and record["kind"] in _NUMERIC_RECORDS:
                count += 1
    return count
