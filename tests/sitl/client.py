"""A small pymavlink ground-station client for the SITL tests (real loopback sockets, MAVLink 2)."""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass

from pymavlink import mavutil
from pymavlink.dialects.v20 import ardupilotmega as mavlink

import sitl
from mapping import GeoFrame

M = mavlink


@dataclass(frozen=True)
class Item:
    """A mission item as the client uploads it (MISSION_ITEM_INT fields)."""

    command: int
    frame: int = M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT
    params: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 0.0)
    x: int = 0
    y: int = 0
    z: float = 0.0
    current: int = 0


def waypoint(home: tuple[float, float, float], east_m: float, north_m: float, alt_m: float,
             hold_s: float = 0.0) -> Item:
    lat, lon = GeoFrame(home[0], home[1]).to_geodetic(east_m, north_m)
    return Item(M.MAV_CMD_NAV_WAYPOINT, params=(hold_s, 0.0, 0.0, 0.0), x=round(lat * 1e7), y=round(lon * 1e7),
                z=alt_m)


def takeoff(alt_m: float) -> Item:
    return Item(M.MAV_CMD_NAV_TAKEOFF, z=alt_m)


def digicam() -> Item:
    # DO_DIGICAM_CONTROL: param5 (shoot = 1) travels in the integer field x of MISSION_ITEM_INT.
    return Item(M.MAV_CMD_DO_DIGICAM_CONTROL, frame=M.MAV_FRAME_MISSION, x=1)


def rtl() -> Item:
    return Item(M.MAV_CMD_NAV_RETURN_TO_LAUNCH, frame=M.MAV_FRAME_MISSION)


def survey(flavour: str, home: tuple[float, float, float], points_enu: Sequence[tuple[float, float, float]],
           capture: bool = True, end_rtl: bool = True) -> list[Item]:
    """Takeoff, waypoints (each followed by a camera trigger), RTL; with ArduPilot's home placeholder at 0."""
    items: list[Item] = [Item(M.MAV_CMD_NAV_WAYPOINT, frame=M.MAV_FRAME_GLOBAL)] if flavour == "ardupilot" else []
    items.append(takeoff(points_enu[0][2]))
    for east, north, alt in points_enu:
        items.append(waypoint(home, east, north, alt))
        if capture:
            items.append(digicam())
    if end_rtl:
        items.append(rtl())
    return items


class Client:
    """A GCS-like pymavlink client that records every message it receives."""

    def __init__(self, endpoint: str, system_id: int = 255, component_id: int = 190,
                 signing_key: bytes | None = None) -> None:
        self.conn = mavutil.mavlink_connection(endpoint, source_system=system_id, source_component=component_id,
                                               dialect="ardupilotmega")
        if signing_key is not None:
            self.conn.setup_signing(signing_key, sign_outgoing=True)
        self.log: list[mavlink.MAVLink_message] = []
        self.arrivals_s: list[float] = []
        """Monotonic wall time at which each message in :attr:`log` was read."""
        self.conn.mav.heartbeat_send(M.MAV_TYPE_GCS, M.MAV_AUTOPILOT_INVALID, 0, 0, 0)
        hb = self.wait("HEARTBEAT", 5.0)
        assert hb is not None, "no heartbeat from the SITL"
        self.heartbeat = hb

    def close(self) -> None:
        self.conn.close()

    @property
    def mav(self) -> mavlink.MAVLink:
        return self.conn.mav

    def next(self, timeout_s: float) -> mavlink.MAVLink_message | None:
        msg = self.conn.recv_match(blocking=True, timeout=max(timeout_s, 0.0))
        if msg is not None and msg.get_type() != "BAD_DATA":
            self.log.append(msg)
            self.arrivals_s.append(time.monotonic())
            return msg
        return None

    def wait(self, types: str | Sequence[str], timeout_s: float,
             cond: Callable[[mavlink.MAVLink_message], bool] | None = None,
             since: int | None = None) -> mavlink.MAVLink_message | None:
        """The next matching message; with ``since``, also those already logged from that index on."""
        wanted = {types} if isinstance(types, str) else set(types)
        if since is not None:
            for msg in self.log[since:]:
                if msg.get_type() in wanted and (cond is None or cond(msg)):
                    return msg
        deadline = time.monotonic() + timeout_s
        while (remaining := deadline - time.monotonic()) > 0:
            msg = self.next(min(remaining, 0.2))
            if msg is not None and msg.get_type() in wanted and (cond is None or cond(msg)):
                return msg
        return None

    def collect(self, duration_s: float) -> list[mavlink.MAVLink_message]:
        start = len(self.log)
        deadline = time.monotonic() + duration_s
        while (remaining := deadline - time.monotonic()) > 0:
            self.next(min(remaining, 0.2))
        return self.log[start:]

    def collect_until(self, done: Callable[[list[mavlink.MAVLink_message]], bool],
                      timeout_s: float = 10.0) -> list[mavlink.MAVLink_message]:
        """Messages from now on until ``done(them)`` holds or ``timeout_s`` passes (a condition with a generous
        deadline, not a fixed window: on a loaded machine the stand-in's thread falls behind the wall clock)."""
        start = len(self.log)
        deadline = time.monotonic() + timeout_s
        while not done(self.log[start:]) and (remaining := deadline - time.monotonic()) > 0:
            self.next(min(remaining, 0.2))
        return self.log[start:]

    def command(self, command: int, *params: float, timeout_s: float = 3.0, retries: int = 3) -> int | None:
        """COMMAND_LONG with up to seven params; the COMMAND_ACK result (``None`` if never acknowledged)."""
        p = [*params, *[0.0] * (7 - len(params))]
        for attempt in range(retries):
            self.mav.command_long_send(1, 1, command, attempt, *p)
            ack = self.wait("COMMAND_ACK", timeout_s / retries, lambda m: m.command == command)
            if ack is not None:
                return int(ack.result)
        return None

    def set_interval(self, msg_id: int, rate_hz: float) -> int | None:
        return self.command(M.MAV_CMD_SET_MESSAGE_INTERVAL, msg_id, 1e6 / rate_hz if rate_hz > 0 else -1)

    def arm(self, timeout_s: float = 10.0) -> int | None:
        """Arm, retrying while the position estimate is not ready."""
        deadline = time.monotonic() + timeout_s
        result: int | None = None
        while time.monotonic() < deadline:
            result = self.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1)
            if result == M.MAV_RESULT_ACCEPTED:
                return result
            time.sleep(0.1)
        return result

    def set_mode(self, flavour: str, name: str) -> int | None:
        fl = sitl.flavours.flavour(flavour)
        mode = fl.mode(name)
        if flavour == "px4":
            main, sub = (mode.custom_mode >> 16) & 0xFF, (mode.custom_mode >> 24) & 0xFF
            return self.command(M.MAV_CMD_DO_SET_MODE, M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, main, sub)
        return self.command(M.MAV_CMD_DO_SET_MODE, M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, mode.custom_mode)

    def start_mission(self, flavour: str) -> int | None:
        """Armed on the ground: AUTO, then (ArduPilot, which has no RC throttle here) MAV_CMD_MISSION_START, as
        QGroundControl does; PX4 starts in AUTO.MISSION by itself. The first refusal, or the last result."""
        result = self.set_mode(flavour, sitl.flavours.flavour(flavour).mission_mode)
        if flavour == "ardupilot" and result == M.MAV_RESULT_ACCEPTED:
            result = self.command(M.MAV_CMD_MISSION_START, 0, 0)
        return result

    def upload(self, items: Sequence[Item], timeout_s: float = 5.0, answer: bool = True,
               as_float: bool = False, stop: Callable[[], bool] | None = None) -> int | None:
        """Upload; answers both request kinds (with legacy float MISSION_ITEMs when ``as_float``); returns the
        final MISSION_ACK type (``None`` if none arrived within ``timeout_s``, or once ``stop()`` is true).

        Like a ground station on a busy machine: what has arrived is read first and only the vehicle's latest
        request is answered (at a high speed-up the vehicle asks again every few wall milliseconds; answering
        each stale request would put items out of order). ArduPilot's INVALID_SEQUENCE is not final (an item
        answered twice) and the vehicle goes on asking; when the vehicle gives up waiting (OPERATION_CANCELLED:
        at speed-up 50 its timeout is 0.1 wall seconds) the upload starts again."""
        recoverable = self.heartbeat.autopilot == M.MAV_AUTOPILOT_ARDUPILOTMEGA
        kinds = ("MISSION_REQUEST", "MISSION_REQUEST_INT", "MISSION_ACK")
        self.drain()  # requests left from an earlier transfer are not for this one
        self.mav.mission_count_send(1, 1, len(items), 0)
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline and (stop is None or not stop()):
            msg = self.wait(kinds, min(deadline - time.monotonic(), 0.1))
            if msg is None:
                continue
            batch = [msg, *(m for m in self.drain() if m.get_type() in kinds)]
            acks = [m for m in batch if m.get_type() == "MISSION_ACK"
                    and not (recoverable and m.type == M.MAV_MISSION_INVALID_SEQUENCE)]
            if acks and not (answer and acks[-1].type == M.MAV_MISSION_OPERATION_CANCELLED):
                return int(acks[-1].type)
            if acks:
                self.mav.mission_count_send(1, 1, len(items), 0)
                continue
            requests = [m for m in batch if m.get_type() != "MISSION_ACK"]
            if answer and requests and 0 <= requests[-1].seq < len(items):
                self.send_item(requests[-1].seq, items[requests[-1].seq], as_float)
        return None

    def drain(self) -> list[mavlink.MAVLink_message]:
        """Every message already received and not yet read (logged as usual)."""
        start = len(self.log)
        while self.next(0.0) is not None:
            pass
        return self.log[start:]

    def send_item(self, seq: int, it: Item, as_float: bool = False) -> None:
        if not as_float:
            self.mav.mission_item_int_send(1, 1, seq, it.frame, it.command, it.current, 1, *it.params, it.x, it.y,
                                           it.z, 0)
            return
        # MISSION_ITEM: degrees as floats for positional frames (params 5-6 as they are otherwise), and the
        # frame without its _INT suffix.
        scale = 1e-7 if it.frame != M.MAV_FRAME_MISSION else 1.0
        frame = {M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT: M.MAV_FRAME_GLOBAL_RELATIVE_ALT}.get(it.frame, it.frame)
        self.mav.mission_item_send(1, 1, seq, frame, it.command, it.current, 1, *it.params, it.x * scale,
                                   it.y * scale, it.z, 0)

    def download(self, as_int: bool = True, timeout_s: float = 5.0) -> list[mavlink.MAVLink_message] | None:
        self.drain()  # (what an earlier transfer left is not an answer to this one)
        self.mav.mission_request_list_send(1, 1, 0)
        count = self.wait("MISSION_COUNT", timeout_s)
        if count is None:
            return None
        items = []
        for seq in range(count.count):
            for _ in range(3):
                if as_int:
                    self.mav.mission_request_int_send(1, 1, seq, 0)
                else:
                    self.mav.mission_request_send(1, 1, seq, 0)
                kind = "MISSION_ITEM_INT" if as_int else "MISSION_ITEM"
                item = self.wait(kind, timeout_s / 3, lambda m, s=seq: m.seq == s)
                if item is not None:
                    items.append(item)
                    break
            else:
                return None
        self.mav.mission_ack_send(1, 1, M.MAV_MISSION_ACCEPTED, 0)
        return items

    def of_type(self, kind: str) -> list[mavlink.MAVLink_message]:
        return [m for m in self.log if m.get_type() == kind]
