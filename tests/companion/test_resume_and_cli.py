"""The service as a process: kill -9 mid-mission and restart, bad configs, check-config; signing on a link."""

from __future__ import annotations

import dataclasses
import os
import signal
import subprocess
import sys
import time
import typing
from pathlib import Path

import numpy as np
import pytest
import yaml

from companion.commands.dryrun import build
from companion.config import CompanionConfig
from companion.link import Link
from companion.missionlog import read_log
from companion.operator import Operator
from companion.state import belief_digest
from sitl import Sitl

COMMAND = [sys.executable, "-m", "companion.cli"]


def _log_dirs(state: Path) -> list[Path]:
    root = state / "missions"
    return sorted(root.iterdir()) if root.is_dir() else []


def _kinds(state: Path, kind: str) -> list[dict]:
    dirs = _log_dirs(state)
    if not dirs:
        return []
    try:
        return read_log(dirs[-1]).of_kind(kind)
    except ValueError:
        return []


def _wait(condition, operator: Operator, timeout_s: float) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        operator.step(0.01)
        if condition():
            return True
    return False


@pytest.mark.slow  # ~25 s: a whole mission, killed and restarted (CI's slow step runs it)
@pytest.mark.parametrize("sensing", ["simulated", "frames"])
def test_kill_9_and_restart_resumes_the_same_mission_with_the_same_map(tmp_path, sensing: str) -> None:
    # The vehicle flies on while the companion is dead and restarting, and its planner worker starting (10 s and
    # more on a loaded 2-core machine, ×10 here): it holds at its last queued waypoint for up to 200 s, and the
    # budget leaves room after that, so the resumed companion finds the mission still going.
    sitl_config, config = build("ardupilot", "benchmark", "greedy", 10.0, 4, None, sensing, tmp_path, [],
                                {"problem": {"budget_s": 200.0}, "mission": {"hold_s": 200.0}})
    if sensing == "simulated":
        # On TCP, as the real ArduCopter's SERIAL0: the last image taken while the companion was dead comes on its
        # new connection (ArduPilot's deferred CAMERA_FEEDBACK), before it knows which autopilot it follows.
        sitl_config = dataclasses.replace(sitl_config, endpoint="tcpin:127.0.0.1:0")
    sim = Sitl(sitl_config)
    endpoint = sim.start()
    state = tmp_path / "state"
    config["link"]["connection"] = endpoint
    config["log"].update({"state_dir": str(state), "resume": True})
    if sensing == "simulated":
        field = tmp_path / "field.npy"
        np.save(field, np.asarray(sim.truth)[::-1])  # rasters are stored north-up
        config["sensing"]["field"] = str(field)
    path = tmp_path / "companion.yaml"
    path.write_text(yaml.safe_dump(config))
    env = {**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parents[2])}
    cmd = [*COMMAND, "run", "--config", str(path), "--until-done"]
    operator = Operator(endpoint)
    first = subprocess.Popen(cmd, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    second = None
    try:
        assert _wait(lambda: any(u["ok"] for u in _kinds(state, "upload")), operator, 30), "no first upload"
        operator.start_mission()
        assert _wait(lambda: len(_kinds(state, "measurement")) >= 4, operator, 40), "no measurements"
        os.kill(first.pid, signal.SIGKILL)
        first.wait(timeout=10)
        before = read_log(_log_dirs(state)[-1])
        n_before = len(before.of_kind("measurement"))
        digest = belief_digest(before.rebuild_belief())
        budget_start = before.of_kind("budget_start")[0]["budget_start_s"]

        second = subprocess.Popen(cmd, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
        assert _wait(lambda: bool(_kinds(state, "end")), operator, 180), "the resumed mission did not end"
        assert second.wait(timeout=20) == 0
    finally:
        for p in (first, second):
            if p is not None and p.poll() is None:
                p.kill()
        operator.close()
        sim.stop()
    assert len(_log_dirs(state)) == 1  # the same mission, not a new one
    log = read_log(_log_dirs(state)[0])
    resume = log.of_kind("resume")
    assert len(resume) == 1
    assert resume[0]["measurements"] == n_before  # no measurement lost
    assert resume[0]["belief_sha256"] == digest  # the map it had, bit for bit
    assert resume[0]["budget_start_s"] == budget_start  # the budget already spent stays spent
    assert len(log.of_kind("measurement")) > n_before  # and it went on measuring
    end = log.of_kind("end")[0]
    assert end["summary"]["state"] == "done"
    # The budget, dead time included (a restarted budget clock would fly ~30 s more). The end is begun on the first
    # loop pass after the budget ran out: a pass late by 0.4 s of wall time on CI's loaded 2 cores (vehicle,
    # companion, planner worker, operator) was 3.9 s of this 10x vehicle's time (CI, stop 31: 203.9 s).
    assert end["summary"]["mission_time_s"] <= 200.0 + 1.0 + 0.5 * 10.0
    # The images the vehicle took while the companion was down (the waypoints it had queued) have no camera
    # event the resumed companion could hear: with geotagged frames on disk they are fused from those, the gap
    # looked for from the last image index in the log; without, they are counted as lost.
    last_before = max(m["image_index"] for m in before.of_kind("measurement"))
    during_down = [m for m in log.of_kind("measurement")[n_before:] if m.get("recovered")]
    lost = log.of_kind("image_lost")
    if sensing == "frames":
        assert during_down and end["summary"]["recovered_images"] == len(during_down), end["summary"]
        assert all(m["image_index"] > last_before for m in during_down)
        assert not lost
    else:
        assert not during_down and all(r["image_index"] > last_before for r in lost)
        assert end["summary"]["lost_images"] == len(lost)
        # The last of them was heard on the new connection and fused (the earlier ones are lost).
        back = next(r for r in log.of_kind("state") if r["state"] == "active" and r["seq"] > resume[0]["seq"])
        late = [m for m in log.of_kind("measurement")[n_before:] if m["capture_time_s"] is not None
                and m["capture_time_s"] < back["autopilot_time_s"]]
        # (A waypoint reached after the restart but before the hand-over may add the next index: its event is heard
        # live and held; CI once had [5, 6] with none lost.)
        indices = [m["image_index"] for m in late]
        first = last_before + len(lost) + 1
        assert indices[:1] == [first] and indices == list(range(first, first + len(indices))), \
            (late, lost, last_before)


def _check(tmp_path: Path, config: dict) -> subprocess.CompletedProcess:
    path = tmp_path / "bad.yaml"
    path.write_text(yaml.safe_dump(config))
    return subprocess.run([*COMMAND, "check-config", str(path)], capture_output=True, text=True, timeout=60)


AREA = {"origin_lat_deg": 47.39, "origin_lon_deg": 8.54}


@pytest.mark.parametrize(("config", "key", "words"), [
    ({"area": AREA, "link": {"connexion": "udpin:0.0.0.0:14550"}}, "link.connexion", "not a known key"),
    ({"area": AREA, "problem": {"budget_s": "long"}}, "problem.budget_s", "must be a number"),
    ({"area": {**AREA, "rows": 80, "cols": 80}}, "area", "MB"),
    ({"area": AREA, "planner": {"name": "greedy", "settings": {"model": "/nonexistent/model.pt"}}},
     "planner.settings.model", "does not exist"),
    ({"area": AREA, "link": {"signing_key_file": "/nonexistent/key"}}, "link.signing_key_file", "does not exist"),
    ({"area": AREA, "handover": {"mode": "GUIDED"}}, "handover.mode", "must be a mode"),
    ({"area": AREA, "sensing": {"source": "frames", "frames_dir": "/nonexistent/frames"}}, "sensing.frames_dir",
     "'/nonexistent/frames', which does not exist; accepted: an existing, readable directory"),
    ({"area": AREA, "link": {"connection": "foo"}}, "link.connection",
     "is not a connection string, got 'foo'; accepted: DEVICE:BAUD, DEVICE,BAUD, udpin:HOST:PORT"),
    ({"area": AREA, "link": {"connection": "udpin:0.0.0.0:70000"}}, "link.connection",
     "has port 70000, which must be 1-65535"),
])
def test_bad_configs_exit_2_with_one_line_naming_the_key(tmp_path, config, key, words) -> None:
    result = _check(tmp_path, config)
    assert result.returncode == 2, result.stdout + result.stderr
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(f"config: {key} ") and words in lines[0], result.stderr


def test_check_config_accepts_the_example_and_explains_it(tmp_path) -> None:
    shipped = Path(__file__).resolve().parents[2] / "systemd" / "companion.example.yaml"
    text = shipped.read_text()
    assert "frames_dir: /var/lib/companion/frames" in text
    example = tmp_path / "example.yaml"  # the example as installed: its frames directory exists
    (tmp_path / "frames").mkdir()
    example.write_text(text.replace("/var/lib/companion/frames", str(tmp_path / "frames")))
    result = subprocess.run([*COMMAND, "check-config", str(example)], capture_output=True, text=True, timeout=60)
    assert result.returncode == 0, result.stderr
    assert result.stderr == ""  # no warnings: every key set applies to its source
    assert "valid" in result.stdout and "planner:" in result.stdout and "RTL" in result.stdout
    bad_yaml = tmp_path / "broken.yaml"
    bad_yaml.write_text("area: [1, 2\n")
    broken = subprocess.run([*COMMAND, "run", "--config", str(bad_yaml)], capture_output=True, text=True,
                            timeout=60)
    assert broken.returncode == 2 and "not valid YAML at line" in broken.stderr


def test_signing_drops_unsigned_commands_but_accepts_signed_ones() -> None:
    key = bytes(range(32))
    server = Link("udpin:127.0.0.1:0", component_id=191, system_id=1, signing_key=key)
    assert server.poll(0.0) == []
    port = server._conn.port.getsockname()[1]
    signed = Link(f"udpout:127.0.0.1:{port}", component_id=190, system_id=255, signing_key=key)
    unsigned = Link(f"udpout:127.0.0.1:{port}", component_id=190, system_id=254)
    try:
        for sender in (unsigned, signed):
            sender.poll(0.0)
            sender.send(sender.mav.command_long_encode(1, 191, 31010, 0, 1, 0, 0, 0, 0, 0, 0))
            sender.send(sender.mav.heartbeat_encode(6, 8, 0, 0, 4))
        got: list = []
        deadline = time.monotonic() + 2
        while time.monotonic() < deadline and len(got) < 3:
            got += server.poll(0.05)
        kinds = sorted((m.get_type(), m.get_srcSystem()) for m in got)
        # The unsigned COMMAND_LONG is dropped; its HEARTBEAT (not a command) and everything signed come through.
        assert kinds == [("COMMAND_LONG", 255), ("HEARTBEAT", 254), ("HEARTBEAT", 255)]
        assert server.bad_packets >= 1
    finally:
        for link in (server, signed, unsigned):
            link.close()


def _undocumented(cls, data: dict, prefix: str) -> list[str]:
    hints = typing.get_type_hints(cls)
    missing = []
    for f in dataclasses.fields(cls):
        if f.name in ("grid", "start_m"):  # derived from `area` and the vehicle, not keys of the file
            continue
        if f.name not in data:
            missing.append(prefix + f.name)
        elif dataclasses.is_dataclass(hints[f.name]):
            missing += _undocumented(hints[f.name], data[f.name] or {}, f"{prefix}{f.name}.")
    return missing


def test_example_config_documents_every_key() -> None:
    example = yaml.safe_load((Path(__file__).resolve().parents[2] / "systemd" / "companion.example.yaml").read_text())
    assert _undocumented(CompanionConfig, example, "") == []


def test_auto_with_a_named_model_that_does_not_fit_is_rejected_not_swapped(tmp_path) -> None:
    """``auto`` falls back to greedy only when the *shipped* model does not fit; a model the user named must."""
    from planning.alphazero.model import new_model, save_model
    from planning.alphazero.network import Architecture
    from planning.problem import PlanningProblem

    model = tmp_path / "small-map.pt"
    save_model(new_model(PlanningProblem.from_preset("ablation"),
                         Architecture(encoding="covariance", channels=4, blocks=1, downsample=2), seed=0), model)
    result = _check(tmp_path, {"area": AREA, "planner": {"name": "auto", "settings": {"model": str(model)}}})
    assert result.returncode == 2, result.stdout + result.stderr
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("config: planner.settings.model "), result.stderr
    assert "10×10" in lines[0] and "covariance" in lines[0], result.stderr
    shipped = _check(tmp_path, {"area": AREA, "planner": {"name": "auto"}})
    assert shipped.returncode == 0 and "planner: alphazero" in shipped.stdout, shipped.stdout + shipped.stderr


def test_every_cli_command_module_exists_and_has_its_entry_points() -> None:
    """The CLI imports a command's module only when it runs, without a fallback: each one must be there."""
    import importlib

    from companion.cli import COMMANDS, DRYRUN_MODULE

    for module in [*(m for m, _ in COMMANDS.values()), DRYRUN_MODULE]:
        mod = importlib.import_module(module)
        assert callable(mod.add_arguments) and callable(mod.run), module
