"""Does ``DO_SET_MISSION_CURRENT`` to the ``NAV_LOITER_TIME`` a vehicle flies restart the loiter's timer?

Against a real SITL (or the stand-in): uploads take-off, a waypoint 10 m north, a 20 s ``NAV_LOITER_TIME`` there
and RTL; starts the mission (ArduPilot: GUIDED, arm, AUTO, MISSION_START; PX4: AUTO.MISSION, arm); once the
vehicle has been at the hold for ``RESET_AFTER`` seconds of its time, sends ``DO_SET_MISSION_CURRENT`` to the
hold and prints the COMMAND_ACK and when the vehicle left the hold, from arriving and from the command
(``companion/hold.py`` rests on the answer).

Run: ``../shared/ardupilot/start-sitl 7 --speedup 5`` then ``.venv/bin/python benchmarks/hold_restart_probe.py
tcp:127.0.0.1:5830 [RESET_AFTER]``; PX4: ``../shared/px4/start-sitl 7 --speed 5`` then ``... udpin:127.0.0.1:14547``.
"""

from __future__ import annotations

import sys
import time

from pymavlink import mavutil
from pymavlink.dialects.v20 import ardupilotmega as M

HOLD_S = 20.0


def main() -> None:
    url = sys.argv[1]
    reset_after_s = float(sys.argv[2]) if len(sys.argv) > 2 else 12.0
    px4 = url.startswith("udp")
    m = mavutil.mavlink_connection(url, source_system=245, source_component=190)
    m.wait_heartbeat(timeout=30)
    target = (m.target_system, 1)

    def command(cmd: int, *params: float, wait: bool = True) -> int | None:
        m.mav.command_long_send(*target, cmd, 0, *(list(params) + [0.0] * (7 - len(params))))
        ack = m.recv_match(type="COMMAND_ACK", blocking=True, timeout=3) if wait else None
        return None if ack is None else int(ack.result)

    for msg_id in (M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, M.MAVLINK_MSG_ID_MISSION_CURRENT,
                   M.MAVLINK_MSG_ID_SYSTEM_TIME):
        command(M.MAV_CMD_SET_MESSAGE_INTERVAL, msg_id, 200_000)
    while (g := m.recv_match(type="GLOBAL_POSITION_INT", blocking=True, timeout=5)) is None or g.lat == 0:
        pass
    north = round(10 / 111_320 * 1e7)
    rel = M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT
    items = [] if px4 else [(0, M.MAV_CMD_NAV_WAYPOINT, 0.0, g.lat, g.lon, 0.0)]  # ArduPilot: home at 0
    items += [(rel, M.MAV_CMD_NAV_TAKEOFF, 0.0, g.lat, g.lon, 10.0),
              (rel, M.MAV_CMD_NAV_WAYPOINT, 0.0, g.lat + north, g.lon, 10.0),
              (rel, M.MAV_CMD_NAV_LOITER_TIME, HOLD_S, g.lat + north, g.lon, 10.0),
              (M.MAV_FRAME_MISSION if px4 else rel, M.MAV_CMD_NAV_RETURN_TO_LAUNCH, 0.0, 0, 0, 0.0)]
    hold_seq = len(items) - 2
    m.mav.mission_count_send(*target, len(items), 0)
    while (r := m.recv_match(type=["MISSION_REQUEST", "MISSION_REQUEST_INT", "MISSION_ACK"], blocking=True,
                             timeout=5)) is not None and r.get_type() != "MISSION_ACK":
        frame, cmd, p1, x, y, z = items[r.seq]
        m.mav.mission_item_int_send(*target, r.seq, frame, cmd, 0, 1, p1, 0, 0, 0, x, y, z, 0)
    print("upload", None if r is None else r.type)
    for _ in range(120):
        command(M.MAV_CMD_DO_SET_MODE, 1, 4, 4) if px4 else command(M.MAV_CMD_DO_SET_MODE, 1, 4)
        if command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1) == M.MAV_RESULT_ACCEPTED:
            break
        time.sleep(0.5)
    if not px4:
        command(M.MAV_CMD_DO_SET_MODE, 1, 3)
        command(M.MAV_CMD_MISSION_START, 0, 0)

    def boot_s() -> float:
        st = m.messages.get("SYSTEM_TIME")
        return st.time_boot_ms / 1e3 if st else float("nan")

    arrived = sent = None
    deadline = time.time() + 200
    while time.time() < deadline:
        msg = m.recv_match(type=["MISSION_CURRENT", "COMMAND_ACK"], blocking=True, timeout=1)
        if msg is None:
            continue
        if msg.get_type() == "COMMAND_ACK":
            print(f"{boot_s():8.2f} COMMAND_ACK {msg.command} result {msg.result}")
            continue
        if msg.seq == hold_seq and arrived is None:
            arrived = boot_s()
            print(f"{arrived:8.2f} at the hold (item {hold_seq}, {HOLD_S:g} s)")
        if arrived is not None and sent is None and boot_s() - arrived > reset_after_s:
            sent = boot_s()
            print(f"{sent:8.2f} DO_SET_MISSION_CURRENT {hold_seq} ({sent - arrived:.1f} s into the hold)")
            command(M.MAV_CMD_DO_SET_MISSION_CURRENT, hold_seq, wait=False)
        if msg.seq == hold_seq + 1 and arrived is not None:
            left = boot_s()
            print(f"left the hold {left - arrived:.1f} s after arriving, "
                  f"{left - sent if sent is not None else float('nan'):.1f} s after the command")
            return
    print("the vehicle did not leave the hold in 200 s")


if __name__ == "__main__":
    main()
