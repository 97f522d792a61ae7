"""Can an image whose CAMERA_IMAGE_CAPTURED fell into a link outage be asked for again from the real PX4?

Starts PX4 SITL, flies the example mission (seed 3) through a UDP relay that goes silent for 4 wall seconds after
the 4th image (as ``tests/conformance/test_link_loss_udp.py`` does), reads the image indices the companion heard
from its ``.tlog``, then asks the vehicle with ``MAV_CMD_REQUEST_MESSAGE`` (512) for CAMERA_IMAGE_CAPTURED (263)
with param2 = each lost index, and for the first, the last and one beyond the last heard, printing the
COMMAND_ACK result and any CAMERA_IMAGE_CAPTURED that comes back:

    python benchmarks/px4_image_rerequest.py --script ../shared/px4/start-sitl [--instance 3] [--speed 4]
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import _common  # noqa: F401, I001  (first: pins BLAS threads, un-shadows the packages)

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from pymavlink import mavutil  # noqa: E402

from companion.commands.dryrun import vehicle_home  # noqa: E402
from companion.fieldtest import FieldTest  # noqa: E402
from sitl.real import start  # noqa: E402
from tests.conformance.relay import UdpRelay  # noqa: E402

MAV_CMD_REQUEST_MESSAGE = 512
CAMERA_IMAGE_CAPTURED = 263
MAV_RESULT = {0: "ACCEPTED", 1: "TEMPORARILY_REJECTED", 2: "DENIED", 3: "UNSUPPORTED", 4: "FAILED",
              5: "IN_PROGRESS", 6: "CANCELLED"}


def _heard_indices(tlog: Path) -> list[int]:
    reader = mavutil.mavlink_connection(str(tlog))
    out = []
    while (m := reader.recv_match(type="CAMERA_IMAGE_CAPTURED")) is not None:
        out.append(int(m.image_index))
    return out


def _ask(conn: Any, index: int, wait_s: float = 2.0) -> list[str]:
    conn.mav.command_long_send(conn.target_system, 1, MAV_CMD_REQUEST_MESSAGE, 0, CAMERA_IMAGE_CAPTURED, index,
                               0, 0, 0, 0, 0)
    got: list[str] = []
    until = time.monotonic() + wait_s
    while time.monotonic() < until:
        m = conn.recv_match(type=["COMMAND_ACK", "CAMERA_IMAGE_CAPTURED"], blocking=True, timeout=0.2)
        if m is None:
            continue
        if m.get_type() == "COMMAND_ACK" and m.command == MAV_CMD_REQUEST_MESSAGE:
            got.append(f"COMMAND_ACK {m.result} ({MAV_RESULT.get(m.result, '?')})")
        elif m.get_type() == "CAMERA_IMAGE_CAPTURED":
            got.append(f"CAMERA_IMAGE_CAPTURED index {m.image_index} at ({m.lat / 1e7:.7f}, {m.lon / 1e7:.7f})")
    return got


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--script", required=True, help="PX4's start-sitl script")
    parser.add_argument("--instance", type=int, default=3)
    parser.add_argument("--speed", type=float, default=4.0)
    parser.add_argument("--silent-s", type=float, default=4.0)
    args = parser.parse_args()
    work = Path(tempfile.mkdtemp(prefix="px4-rerequest-"))
    real = start("px4", args.script, args.instance, work / "autopilot", args.speed)
    relay = UdpRelay(listen_port=14540 + args.instance)
    try:
        time.sleep(1.0)
        home = vehicle_home(relay.connection, 90.0)
        hold_s = (args.silent_s + 1.0) * args.speed + 10.0
        test = FieldTest(relay.connection, real.operator, work / "mission", home, seed=3,
                         overrides={"mission": {"hold_s": hold_s}})
        result = test.fly(timeout_s=150.0 * 3 / args.speed + 120.0 + args.silent_s,
                          during=relay.cut_after(4, args.silent_s))
        s = result.summary
        print(f"mission: state {s.get('state')}, {s.get('measurements')} images fused; relay "
              f"{[e for _, e in relay.events]}, {relay.dropped} datagrams dropped")
        if result.tlog is None:
            print("no .tlog: nothing to check", file=sys.stderr)
            return 1
        heard = _heard_indices(result.tlog)
        missing = sorted(set(range(max(heard) + 1)) - set(heard)) if heard else []
        print(f"image indices heard {heard}; lost {missing}")
        conn = mavutil.mavlink_connection(relay.connection, source_system=1, source_component=191)
        conn.wait_heartbeat(timeout=10)
        for index in [*missing, *([heard[0], heard[-1], heard[-1] + 5] if heard else [])]:
            print(f"request CAMERA_IMAGE_CAPTURED index {index}: {_ask(conn, index) or ['no answer in 2 s']}")
        conn.close()
    finally:
        relay.close()
        real.stop()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
