"""A pilot takeover cancels every command the companion still has queued or in flight (issue 12's review finding:
a queued RTL DO_SET_MODE was resent 3 times after the state went passive, so on a lossy link the companion could
override the pilot's mode switch)."""

from __future__ import annotations

from typing import Any

import pytest
from pymavlink import mavutil

from tests.companion.sitl_helpers import mission

DO_SET_MODE = 176
RTL, LOITER = 6, 5


def _mode_commands_after_loiter(tlog_path: Any) -> tuple[bool, list[float]]:
    """(a LOITER HEARTBEAT was seen, the DO_SET_MODE custom modes the companion sent after it)."""
    tlog = mavutil.mavlink_connection(str(tlog_path))
    switched, sent = False, []
    while (m := tlog.recv_match()) is not None:
        kind = m.get_type()
        if kind == "HEARTBEAT" and m.get_srcComponent() == 1 and m.custom_mode == LOITER and m.base_mode & 128:
            switched = True
        elif switched and kind == "COMMAND_LONG" and m.get_srcComponent() == 191 and m.command == DO_SET_MODE:
            sent.append(float(m.param2))
    return switched, sent


@pytest.mark.slow  # ~10 s: a whole stand-in mission; CI runs it in its slow step
def test_a_takeover_during_the_end_action_cancels_the_rtl_being_resent(tmp_path) -> None:
    state: dict[str, Any] = {"taken": False, "ignored": 0}

    def during(service, sim, operator) -> None:
        if not state.get("patched"):
            # The vehicle loses the companion's RTL (a lossy link): no ACK, no mode change, so it is resent.
            real = sim.dispatcher._command

            def lossy(msg, t_s):  # type: ignore[no-untyped-def]
                if msg.get_srcComponent() == 191 and msg.command == DO_SET_MODE and int(msg.param2) == RTL:
                    state["ignored"] += 1
                    return
                real(msg, t_s)

            sim.dispatcher._command = lossy
            state["patched"] = True
        command = service.protocol.command
        if not state["taken"] and service.state == "ending" and command is not None \
                and command.command == DO_SET_MODE and command.sends == 1:
            sim.faults.pilot_mode_change()  # the pilot switches to LOITER while the RTL waits for its ACK
            state["taken"] = True

    # The pilot lands from LOITER; the service runs on until the vehicle is down (as `companion run` does).
    def land_after_takeover(service, sim, operator) -> None:
        during(service, sim, operator)
        if state["taken"] and service.state == "done" and "done_at" not in state:
            state["done_at"] = sim.time_s
        # 5 simulated seconds in LOITER (room for every resend the RTL had left), then the pilot lands.
        if "done_at" in state and sim.time_s > state["done_at"] + 5.0 and not state.get("landing"):
            operator.land()
            state["landing"] = True

    summary, service = mission(tmp_path, "ardupilot", sensing="simulated", budget_s=30.0, during=land_after_takeover,
                               overrides={"link": {"command_retries": 3}}, until_landed=True)
    assert state["taken"] and state["ignored"] >= 1
    assert summary["state"] == "done"
    switched, after = _mode_commands_after_loiter(service.log_dir / "traffic.tlog")
    assert switched
    assert after == [], f"DO_SET_MODE sent after the pilot's LOITER: {after}"
