"""What does a vehicle hold after a whole mission upload that the link cut off half-way?

Against a real SITL (or the stand-in), on the ground: uploads a short mission (take-off, one waypoint, a hold,
RTL) and downloads it; then begins a longer one (MISSION_COUNT of more items: take-off, five waypoints, the hold,
RTL), answers the vehicle's item requests only up to ``CUT`` (the link "cut" there), and stays silent until the
vehicle gives the upload up (its MISSION_ACK, or 20 s). Then it downloads the mission again and prints what the
vehicle holds. ArduCopter writes an upload's items as they arrive, so it is expected to keep the new mission's
first items and none of the old end; an atomic autopilot (PX4) keeps the old mission whole.
``companion/missionplan.py`` (``CompanionMission.accepts``) rests on the answer.

Run: ``../shared/ardupilot/start-sitl 7`` then ``.venv/bin/python benchmarks/cut_upload_probe.py
tcp:127.0.0.1:5830 [CUT]``; PX4: ``../shared/px4/start-sitl 7`` then ``... udpin:127.0.0.1:14547``.
"""

from __future__ import annotations

import sys
import time

from pymavlink import mavutil
from pymavlink.dialects.v20 import ardupilotmega as M

NAMES = {M.MAV_CMD_NAV_WAYPOINT: "WP", M.MAV_CMD_NAV_TAKEOFF: "TAKEOFF", M.MAV_CMD_NAV_LOITER_TIME: "HOLD",
         M.MAV_CMD_NAV_RETURN_TO_LAUNCH: "RTL"}


def main() -> None:
    url = sys.argv[1]
    px4 = url.startswith("udp")
    m = mavutil.mavlink_connection(url, source_system=245, source_component=190)
    m.wait_heartbeat(timeout=30)
    target = (m.target_system, 1)
    m.mav.command_long_send(*target, M.MAV_CMD_SET_MESSAGE_INTERVAL, 0,
                            M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, 200_000, 0, 0, 0, 0, 0)
    while (g := m.recv_match(type="GLOBAL_POSITION_INT", blocking=True, timeout=5)) is None or g.lat == 0:
        pass
    rel = M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT
    step = round(5 / 111_320 * 1e7)

    def mission(waypoints: int) -> list[tuple[int, int, float, int, int, float]]:
        items = [] if px4 else [(0, M.MAV_CMD_NAV_WAYPOINT, 0.0, g.lat, g.lon, 0.0)]  # ArduPilot: home at 0
        items.append((rel, M.MAV_CMD_NAV_TAKEOFF, 0.0, g.lat, g.lon, 10.0))
        items += [(rel, M.MAV_CMD_NAV_WAYPOINT, 0.0, g.lat + k * step, g.lon, 10.0) for k in range(1, waypoints + 1)]
        items.append((rel, M.MAV_CMD_NAV_LOITER_TIME, 10.0, g.lat + waypoints * step, g.lon, 10.0))
        items.append((M.MAV_FRAME_MISSION if px4 else rel, M.MAV_CMD_NAV_RETURN_TO_LAUNCH, 0.0, 0, 0, 0.0))
        return items

    def upload(items: list[tuple[int, int, float, int, int, float]], cut: int | None = None) -> str:
        m.mav.mission_count_send(*target, len(items), 0)
        deadline = time.time() + 20
        while time.time() < deadline:
            r = m.recv_match(type=["MISSION_REQUEST", "MISSION_REQUEST_INT", "MISSION_ACK", "STATUSTEXT"],
                             blocking=True, timeout=1)
            if r is None:
                continue
            if r.get_type() == "STATUSTEXT":
                print(f"  STATUSTEXT {r.text!r}")
                continue
            if r.get_type() == "MISSION_ACK":
                return f"MISSION_ACK {r.type}"
            if cut is not None and r.seq >= cut:
                continue  # the link is cut: nothing more reaches the vehicle
            frame, cmd, p1, x, y, z = items[r.seq]
            m.mav.mission_item_int_send(*target, r.seq, frame, cmd, 0, 1, p1, 0, 0, 0, x, y, z, 0)
        return "no MISSION_ACK in 20 s"

    def download() -> list[str]:
        for _ in range(10):
            m.mav.mission_request_list_send(*target, 0)
            c = m.recv_match(type=["MISSION_COUNT", "MISSION_ACK"], blocking=True, timeout=2)
            if c is not None and c.get_type() == "MISSION_COUNT":
                break
            print("  download refused:", c)
            time.sleep(1)
        else:
            return ["(no download)"]
        out = []
        for seq in range(c.count):
            m.mav.mission_request_int_send(*target, seq, 0)
            it = m.recv_match(type="MISSION_ITEM_INT", blocking=True, timeout=2)
            out.append("?" if it is None else f"{NAMES.get(it.command, it.command)}@{(it.x - g.lat) / step:.0f}")
        m.mav.mission_ack_send(*target, 0, 0)
        return out

    old, new = mission(1), mission(5)
    cut = int(sys.argv[2]) if len(sys.argv) > 2 else len(old) + 1
    print("old mission:", upload(old), download())
    print(f"new mission of {len(new)} items cut before item {cut}:", upload(new, cut))
    print("the vehicle now holds:", download())


if __name__ == "__main__":
    main()
