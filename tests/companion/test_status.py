"""The status page without a browser: addresses and tokens, the server's answers, the picture, the snapshot a
real dry-run mission publishes, and ``companion --sitl --config``."""

from __future__ import annotations

import io
import json
import os
import signal
import subprocess
import sys
import threading
import time
import urllib.error
import urllib.request
from pathlib import Path

import numpy as np
import pytest
import yaml
from PIL import Image

from companion.commands.dryrun import build_from_config
from companion.config import config_from_mapping
from companion.geo import MissionArea
from companion.status import render
from companion.status.address import parse_listen
from companion.status.server import StatusServer
from companion.status.snapshot import Snapshot
from mapping import Belief
from planning.config import ConfigError
from planning.problem import PlanningProblem
from tests.companion.sitl_helpers import mission

COMMAND = [sys.executable, "-m", "companion.cli"]
ROOT = Path(__file__).resolve().parents[2]
AREA = {"origin_lat_deg": 47.39, "origin_lon_deg": 8.54}


def _get(url: str, headers: dict[str, str] | None = None) -> tuple[int, bytes]:
    try:
        with urllib.request.urlopen(urllib.request.Request(url, headers=headers or {}), timeout=5) as r:
            return r.status, r.read()
    except urllib.error.HTTPError as exc:
        return exc.code, exc.read()


@pytest.mark.parametrize(("text", "host", "port", "loopback"), [
    ("127.0.0.1:8080", "127.0.0.1", 8080, True), ("127.3.4.5:1", "127.3.4.5", 1, True),
    ("localhost:0", "localhost", 0, True), ("[::1]:8080", "::1", 8080, True),
    ("0.0.0.0:8080", "0.0.0.0", 8080, False), ("192.168.4.1:80", "192.168.4.1", 80, False),
    ("[::]:8080", "::", 8080, False), ("companion.local:8080", "companion.local", 8080, False),
])
def test_listen_addresses_and_which_are_loopback(text, host, port, loopback) -> None:
    address = parse_listen(text)
    assert (address.host, address.port, address.loopback) == (host, port, loopback)


@pytest.mark.parametrize(("text", "words"), [
    ("8080", "is not an address, got '8080'; accepted: HOST:PORT, [IPV6]:PORT"),
    ("127.0.0.1:70000", "has port 70000, which must be 0-65535"),
    ("[1:2:3:4:5:6:7:8:9]:80", "is not an IPv6 address"), ("http://x:80", "is not an address"),
])
def test_bad_listen_addresses_are_one_line_errors(text, words) -> None:
    with pytest.raises(ConfigError) as err:
        config_from_mapping({"area": AREA, "status": {"listen": text}}, build_planner=False)
    assert str(err.value).startswith("config: status.listen ") and words in str(err.value)


def test_token_is_required_off_loopback_and_a_missing_or_empty_file_is_a_config_error(tmp_path) -> None:
    def error(status: dict) -> str:
        with pytest.raises(ConfigError) as err:
            config_from_mapping({"area": AREA, "status": status}, build_planner=False)
        return str(err.value)

    assert error({"listen": "0.0.0.0:8080"}).startswith(
        "config: status.token_file is required when listen (0.0.0.0:8080) is not a loopback address")
    assert "which does not exist" in error({"listen": "0.0.0.0:8080", "token_file": str(tmp_path / "none")})
    (tmp_path / "empty").write_text(" \n")
    assert "which is empty" in error({"listen": "0.0.0.0:8080", "token_file": str(tmp_path / "empty")})
    assert config_from_mapping({"area": AREA}, build_planner=False).status.listen == "127.0.0.1:8080"
    assert config_from_mapping({"area": AREA, "status": {"listen": None}}, build_planner=False).status.listen is None
    # As the operator meets it: check-config (the unit's ExecStartPre) refuses it before anything flies.
    path = tmp_path / "c.yaml"
    path.write_text(yaml.safe_dump({"area": AREA, "status": {"listen": "0.0.0.0:8080",
                                                             "token_file": str(tmp_path / "empty")}}))
    result = subprocess.run([*COMMAND, "check-config", str(path)], capture_output=True, text=True, timeout=60)
    assert result.returncode == 2 and len(result.stderr.strip().splitlines()) == 1, result.stderr
    assert result.stderr.startswith("config: status.token_file names") and "which is empty" in result.stderr


def test_without_the_token_a_non_loopback_server_answers_401_and_with_it_200(tmp_path) -> None:
    token = tmp_path / "token"
    token.write_text("s3cret-t0ken\n")
    server = StatusServer("0.0.0.0:0", str(token))  # every interface: the vehicle's network
    try:
        base = f"http://127.0.0.1:{server.port}"
        for path in ("/", "/api/state", "/api/map.png", "/api/events"):
            status, body = _get(base + path)
            assert status == 401 and b"token" in body, path
        assert _get(base + "/api/state?token=s3cret-t0ke")[0] == 401  # a prefix is not the token
        assert _get(base + "/?token=wrong", {"Authorization": "Bearer s3cret-t0ken"})[0] == 401
        assert _get(base + "/", {"Authorization": "Bearer wrong"})[0] == 401
        assert _get(base + "/?token=s3cret-t0ken")[0] == 200
        assert _get(base + "/", {"Authorization": "Bearer s3cret-t0ken"})[0] == 200
        # No snapshot published yet: the API says so instead of serving nothing.
        status, body = _get(base + "/api/state?token=s3cret-t0ken")
        assert status == 503 and b"first snapshot" in body
    finally:
        server.close()
    with pytest.raises(ValueError, match="status.token_file is required"):
        StatusServer("0.0.0.0:0", None)


def test_a_taken_port_is_one_line_and_the_page_is_read_only(tmp_path) -> None:
    server = StatusServer("127.0.0.1:0")
    try:
        with pytest.raises(ValueError, match=r"status.listen 127.0.0.1:\d+: cannot listen there \(Address already"):
            StatusServer(f"127.0.0.1:{server.port}")
        request = urllib.request.Request(f"http://127.0.0.1:{server.port}/api/state", data=b"x", method="POST")
        with pytest.raises(urllib.error.HTTPError) as err:
            urllib.request.urlopen(request, timeout=5)
        assert err.value.code == 501
        assert _get(f"http://127.0.0.1:{server.port}/nothing")[0] == 404
    finally:
        server.close()


def _gone(pid: int, timeout_s: float) -> bool:
    """Whether process ``pid`` has exited (or is a zombie nobody reaped yet) within ``timeout_s``."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        try:
            if Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] == "Z":
                return True
        except FileNotFoundError:
            return True
        time.sleep(0.05)
    return False


def test_the_server_process_ends_with_the_companion_closed_or_killed(tmp_path) -> None:
    # Closed: the process ends, the port is free again.
    server = StatusServer("127.0.0.1:0")
    pid, port = server.pid, server.port
    assert _get(f"http://127.0.0.1:{port}/")[0] == 200
    server.close()
    assert _gone(pid, 5.0)
    StatusServer(f"127.0.0.1:{port}").close()
    # Killed (kill -9, no close): the process sees its end of the pair close and ends too. Ctrl-C and
    # SIGTERM, which reach the whole group, it ignores: the page stays up while the companion lands.
    companion = subprocess.Popen(
        [sys.executable, "-c", "import time; from companion.status.server import StatusServer; "
                               "s = StatusServer('127.0.0.1:0'); print(s.pid, s.port, flush=True); time.sleep(60)"],
        stdout=subprocess.PIPE, text=True, cwd=ROOT)
    try:
        pid, port = (int(v) for v in companion.stdout.readline().split())
        for sig in (signal.SIGINT, signal.SIGTERM):
            os.kill(pid, sig)
        time.sleep(0.2)
        assert _get(f"http://127.0.0.1:{port}/")[0] == 200
        companion.kill()
        companion.wait(timeout=5)
        assert _gone(pid, 5.0)
        with pytest.raises(OSError):
            _get(f"http://127.0.0.1:{port}/")
    finally:
        companion.kill()


def _published_mission(tmp_path: Path) -> tuple[dict, object, list[dict]]:
    """A short dry run with the page served; a client polls /api/state at 4 Hz throughout."""
    seen: list[dict] = []
    urls: list[str] = []

    def during(service, sim, operator) -> None:
        if not urls and service.status_page.url is not None:
            urls.append(service.status_page.url)
            threading.Thread(target=poll, daemon=True).start()

    def poll() -> None:
        while True:
            try:
                status, body = _get(urls[0] + "api/state")
            except OSError:
                return  # the mission is over and its server closed
            if status == 200:
                seen.append(json.loads(body))
            elif status != 503:
                return
            time.sleep(0.25)

    summary, service = mission(tmp_path, "ardupilot", budget_s=30.0, sensing="simulated", during=during,
                               overrides={"status": {"listen": "127.0.0.1:0"}})
    return summary, service, seen


def test_a_dry_run_publishes_what_the_mission_did(tmp_path) -> None:
    summary, service, seen = _published_mission(tmp_path)
    assert summary["state"] == "done" and summary["measurements"] >= 3
    assert service.status_page.url is None  # closed with the mission
    final = render.state(service.status_page.latest)
    assert final["state"] == "done" and final["measurements"] == summary["measurements"]
    assert len(final["images"]) == summary["measurements"]
    assert len(final["waypoints"]["flown"]) == summary["waypoints"]
    assert final["replan_ms_p50"] == pytest.approx(summary["replan_ms_p50"], abs=0.01)
    assert final["roi_trace"] == pytest.approx(summary["final_roi_trace"], abs=1e-3)
    assert final["last_statustext"].startswith("IPP: done: ") and final["reason"].startswith("end action")
    assert len(final["track"]) >= 3  # sampled at each publish (2 Hz wall, every 5 simulated s here)
    # What a client saw on the way: every state, time moving on, the queue ahead of the vehicle, fresh answers.
    states = [s["state"] for s in seen]
    assert {"passive", "active"} <= set(states)
    active = [s for s in seen if s["state"] == "active"]
    assert any(s["waypoints"]["queued"] for s in active)
    assert all(s["age_s"] < 1.0 for s in seen)
    assert [s["version"] for s in seen] == sorted(s["version"] for s in seen)
    mid = active[len(active) // 2]
    b = mid["budget"]
    assert b["used_s"] == pytest.approx(mid["elapsed_s"], abs=0.01) and 0 < b["used_s"] < 30.0
    assert b["used_s"] + b["committed_s"] + b["left_s"] + b["reserve_s"] == pytest.approx(30.0, abs=0.05)
    assert mid["position"] is not None and mid["reason"] == "handed over in AUTO"


def test_the_map_picture_is_mean_and_variance_with_the_roi_contour(tmp_path) -> None:
    config = config_from_mapping({"area": {**AREA, "rows": 6, "cols": 10, "resolution_m": 2.0}},
                                 build_planner=False)
    problem = PlanningProblem(config.problem)
    prior = problem.prior_belief()
    mean = np.zeros(60)
    mean[3 * 10 + 4] = 1.0  # one ROI cell: row 3 (from the south), col 4
    belief = Belief.of(mean, prior.cov)
    snap = Snapshot(version=1, wall_time_s=time.time(), state="active", reason=None, mode="AUTO", armed=True,
                    flavour="px4", planner="greedy", last_statustext=None, measurements=0, elapsed_s=0.0,
                    budget_s=150.0, reserve_s=0.0, committed_s=0.0, roi_trace=0.0, belief=belief, map_version=1,
                    position=None, position_m=None, waypoints=(), next_waypoint=0, uploaded_waypoints=0,
                    images=(), track=(), replan_ms=(), area=MissionArea.with_geofence(
                        config.area.grid, config.area.frame, 5.0, 30.0, ()), problem=problem)
    g = render.geometry(snap)
    image = np.asarray(Image.open(io.BytesIO(render.map_png(snap))).convert("RGB"))
    s = g["cell_px"]
    assert image.shape == (g["height_px"], g["width_px"], 3) == (6 * s, 2 * 10 * s + s, 3) and s == 4

    def cell(panel: int, row: int, col: int) -> np.ndarray:  # row counted from the south: the picture is north up
        x0 = g["panels"][panel]["x_px"]
        block = image[(5 - row) * s:(6 - row) * s, x0 + col * s:x0 + (col + 1) * s]
        assert (block == block[0, 0]).all()  # one colour per cell
        return block[0, 0]

    assert tuple(cell(0, 3, 4)) == tuple(render.MEAN_LUT[255])  # mean 1 = the top of the mean scale
    assert tuple(cell(0, 0, 0)) == tuple(render.MEAN_LUT[0])
    assert tuple(cell(1, 0, 0)) == tuple(render.VARIANCE_LUT[255])  # prior variance = the top of its scale
    assert (image[:, 10 * s:11 * s] == 255).all()  # the gap between the panels
    doc = render.state(snap)
    assert doc["roi_cells"] == 1 and doc["map"]["px_per_m"] == s / 2.0
    # The contour: the four edges of the one ROI cell (x 8-10 m, y 6-8 m), nothing else.
    assert sorted(doc["roi_contour_m"]) == sorted([[8.0, 6.0, 8.0, 8.0], [10.0, 6.0, 10.0, 8.0],
                                                   [8.0, 6.0, 10.0, 6.0], [8.0, 8.0, 10.0, 8.0]])


def test_dry_run_of_ones_own_config_replaces_only_what_cannot_be_flown(tmp_path) -> None:
    data = yaml.safe_load((ROOT / "systemd" / "companion.example.yaml").read_text())
    data["area"].update({"rotation_deg": 30.0, "rows": 12, "cols": 8, "resolution_m": 3.0})
    data["handover"]["trigger"] = "user_command"
    data["link"]["signing_key_file"] = "/nonexistent/key"
    data["problem"]["budget_s"] = 90.0
    path = tmp_path / "mine.yaml"
    path.write_text(yaml.safe_dump(data))
    sitl, config, notes = build_from_config(str(path), "px4", 10.0, 3, tmp_path / "logs")
    assert [n.split(" ", 1)[0] for n in notes] == [
        "link.connection", "link.signing_key_file", "sensing.frames_dir", "log.state_dir", "handover.trigger",
        "status.listen", "link.heartbeat_timeout_s,"]
    assert "a serial port cannot be dry-run" in notes[0]
    checked = config_from_mapping(config, build_planner=False)  # what fly() validates, files included
    area = checked.area
    assert (area.rotation_deg, area.rows, area.cols, area.resolution_m) == (30.0, 12, 8, 3.0)
    assert checked.problem.budget_s == 90.0 and checked.link.heartbeat_timeout_s == pytest.approx(0.3)
    assert checked.handover.trigger == "either" and checked.status.listen is None
    assert Path(checked.sensing.frames_dir) == Path(sitl.frames_dir) and checked.log.resume is False
    # The SITL flies the config's world: its grid, rotation, camera and flight profile, home at the start.
    assert (sitl.grid_rows, sitl.grid_cols, sitl.resolution_m, sitl.map_rotation_deg) == (12, 8, 3.0, 30.0)
    assert sitl.camera == checked.problem.camera and sitl.speed_m_s == checked.problem.flight.max_speed_m_s
    x, y = area.frame.to_local(sitl.home[0], sitl.home[1])
    assert (x, y) == pytest.approx((12.0, 18.0), abs=1e-6)  # the map's centre: 8 × 3 m by 12 × 3 m
    assert sitl.signing_key is None


@pytest.mark.slow
def test_companion_sitl_config_flies_the_example_to_done(tmp_path) -> None:
    """``companion --sitl --config systemd/companion.example.yaml`` (greedy: the learned planner is slower); the
    browser test (test_status_page.py) flies it too, in the default suite."""
    result = subprocess.run([*COMMAND, "--sitl", "--config", str(ROOT / "systemd" / "companion.example.yaml"),
                             "--planner", "greedy", "--quiet", "--log-dir", str(tmp_path)],
                            capture_output=True, text=True, timeout=180)
    assert result.returncode == 0, result.stderr
    notes = [line for line in result.stderr.splitlines() if line.startswith("companion --sitl: ")]
    assert any("link.connection /dev/ttyAMA0:921600: a serial port cannot be dry-run" in n for n in notes)
    assert any("sensing.frames_dir /var/lib/companion/frames: frames from a real camera" in n for n in notes)
    summary = dict(line.split(None, 1) for line in result.stdout.splitlines() if " " in line.strip())
    assert summary["state"].strip() == "done" and int(summary["measurements"]) >= 10
