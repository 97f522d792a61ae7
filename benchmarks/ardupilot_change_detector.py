"""Which mission writes make the real ArduCopter restart its current waypoint ("Auto mission changed, ...")?

Starts ArduCopter SITL, flies a 12-waypoint mission in AUTO and, while it flies, writes to the mission in
different ways, counting the restart STATUSTEXTs each write causes:

    python benchmarks/ardupilot_change_detector.py --script ../shared/ardupilot/start-sitl [--speedup 5]

Item by item (MISSION_WRITE_PARTIAL_LIST of one item, the vehicle requesting it): identical rewrites of the last
item, of the current waypoint and of one three NAV items ahead, changed items four and two NAV items ahead and a
changed camera item. As bursts (the opening and every item in one write, unrequested): identical last three
items, four changed items, and a whole MISSION_COUNT upload.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from companion.geo import MissionArea  # noqa: E402
from companion.link import Link  # noqa: E402
from companion.mission import MissionUpload, Outcome  # noqa: E402
from companion.missionplan import CompanionMission  # noqa: E402
from companion.operator import Operator  # noqa: E402
from companion.profiles import ARDUPILOT  # noqa: E402
from mapping import GeoFrame, Grid  # noqa: E402


class Bench:
    def __init__(self, connection: str, operator: str) -> None:
        self.link = Link(connection, component_id=191)
        self.operator = Operator(operator)
        self.target: tuple[int, int] | None = None
        self.home: tuple[float, float] | None = None
        self.current: int | None = None
        self.texts: list[str] = []
        self.transfer: MissionUpload | None = None

    def pump(self, duration_s: float) -> None:
        end = time.monotonic() + duration_s
        while time.monotonic() < end:
            for m in self.link.poll(0.01):
                kind = m.get_type()
                if kind == "HEARTBEAT" and m.get_srcComponent() == 1 and self.target is None:
                    self.target = (m.get_srcSystem(), 1)
                    self.link.set_system_id(self.target[0])
                elif kind == "HOME_POSITION":
                    self.home = (m.latitude / 1e7, m.longitude / 1e7)
                elif kind == "STATUSTEXT":
                    self.texts.append(m.text)
                elif kind == "MISSION_CURRENT":
                    self.current = m.seq
                if self.transfer is not None:
                    self.transfer.handle(m, time.monotonic())
            if self.transfer is not None:
                self.transfer.poll(time.monotonic())
            self.operator.step()

    def restarts(self) -> int:
        return sum("mission changed" in t for t in self.texts)

    def upload(self, items: list[Any], partial: tuple[int, int] | None = None, burst: bool = False) -> Outcome:
        assert self.target is not None
        self.transfer = MissionUpload(self.link.mav, self.link.send, self.target, items, partial, burst=burst,
                                      send_many=self.link.send_many)
        self.transfer.start(time.monotonic())
        while self.transfer.outcome is Outcome.RUNNING:
            self.pump(0.02)
        outcome, self.transfer = self.transfer.outcome, None
        return outcome


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--script", required=True, help="ArduCopter SITL start script (../shared/ardupilot/start-sitl)")
    p.add_argument("--speedup", type=float, default=5.0)
    args = p.parse_args()
    from sitl.real import start_ardupilot

    with tempfile.TemporaryDirectory() as tmp:
        vehicle = start_ardupilot(args.script, 0, Path(tmp), args.speedup)
        try:
            run(Bench(vehicle.connection, vehicle.operator))
        finally:
            vehicle.stop()
    return 0


def run(b: Bench) -> None:
    b.pump(2.0)
    assert b.target is not None
    while b.home is None:
        b.link.send(b.link.mav.command_long_encode(*b.target, 512, 0, 242, 0, 0, 0, 0, 0, 0))
        b.pump(1.0)
    b.link.send(b.link.mav.command_long_encode(*b.target, 511, 0, 42, 200000, 0, 0, 0, 0, 0))  # MISSION_CURRENT
    area = MissionArea.with_geofence(Grid(40, 40, 2.5), GeoFrame(*b.home), 5.0, 30.0, [])
    waypoints = tuple((10.0 * (i % 2) + 5.0, 5.0 * i + 5.0, 10.0) for i in range(12))
    mission = CompanionMission(waypoints, "RTL", (0.0, 0.0, 10.0), 10.0, 2.0)
    items = mission.items(area, ARDUPILOT)
    assert b.upload(items) is Outcome.DONE
    b.operator.start_mission()
    while b.current is None or b.current < mission.seq_of_waypoint(2, ARDUPILOT):
        b.pump(0.1)
    print(f"{'write':<46} {'seq':>9} {'current':>9} {'restarts':>8}")

    def write(label: str, new: list[Any], partial: tuple[int, int] | None, burst: bool) -> None:
        before, current = b.restarts(), b.current
        outcome = b.upload(new, partial, burst)
        b.pump(1.0)
        where = "all" if partial is None else f"{partial[0]}-{partial[1]}"
        print(f"{label:<46} {where:>9} {current!s:>9} {b.restarts() - before:>8}   ({outcome.value})", flush=True)

    cur = b.current
    assert cur is not None
    last = len(items) - 1
    write("item by item: identical last item (RTL)", items, (last, last), False)
    write("item by item: identical current waypoint", items, (cur, cur), False)
    write("item by item: identical waypoint 3 NAV ahead", items, (cur + 6, cur + 6), False)
    changed = list(items)
    changed[cur + 8] = dataclasses.replace(items[cur + 8], z=12.0)
    write("item by item: changed waypoint 4 NAV ahead", changed, (cur + 8, cur + 8), False)
    changed[cur + 4] = dataclasses.replace(items[cur + 4], z=12.0)
    write("item by item: changed waypoint 2 NAV ahead", changed, (cur + 4, cur + 4), False)
    write("item by item: 4 items, one request each", changed, (cur + 8, cur + 11), False)
    write("burst: identical last 3 items", changed, (last - 2, last), True)
    changed[cur + 10] = dataclasses.replace(items[cur + 10], z=12.0)
    write("burst: 4 items, 2 changed", changed, (cur + 8, cur + 11), True)
    write(f"burst: whole mission ({len(changed)} items, MISSION_COUNT)", changed, None, True)


if __name__ == "__main__":
    sys.exit(main())
