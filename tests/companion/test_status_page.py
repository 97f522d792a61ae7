"""The status page in a real browser: headless Chromium (Debian's ``chromium`` + ``chromium-driver``, driven by
selenium) loads the page of a running ``companion --sitl --config systemd/companion.example.yaml`` and the test
checks what is drawn against the JSON the page was drawn from and the companion's own answer.

Without Chromium the test skips, saying why; in CI (``CI=true``) it fails instead, since a browser test that
skips there proves nothing. ``STATUS_PAGE_SCREENSHOT=PATH`` also saves the phone-sized screenshot there (the one
in docs/companion.md).
"""

from __future__ import annotations

import json
import os
import queue
import re
import shutil
import subprocess
import sys
import threading
import time
import urllib.error
import urllib.request
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
CHROMIUM = shutil.which("chromium") or "/usr/bin/chromium"
CHROMEDRIVER = shutil.which("chromedriver") or "/usr/bin/chromedriver"
PHONE = (412, 915)
"""A phone's viewport in CSS pixels (Pixel 7)."""


def _browser():  # type: ignore[no-untyped-def]
    missing = [p for p in (CHROMIUM, CHROMEDRIVER) if not os.access(p, os.X_OK)]
    try:
        from selenium import webdriver
    except ImportError:
        missing.append("selenium (pip install -e '.[test]')")
    if missing:
        why = f"no browser to test the status page with: {', '.join(missing)} missing " \
              f"(apt-get install chromium chromium-driver)"
        if os.environ.get("CI") == "true":
            pytest.fail(f"CI: {why}")
        pytest.skip(why)
    options = webdriver.ChromeOptions()
    options.binary_location = CHROMIUM
    for arg in ("--headless=new", "--no-sandbox", "--disable-gpu", "--disable-dev-shm-usage",
                f"--window-size={PHONE[0]},{PHONE[1]}", "--hide-scrollbars", "--force-device-scale-factor=1"):
        options.add_argument(arg)
    driver = webdriver.Chrome(options=options, service=webdriver.ChromeService(executable_path=CHROMEDRIVER))
    # A phone's viewport and touch screen, not a desktop window made narrow (headless windows are ≥ 500 px).
    driver.execute_cdp_cmd("Emulation.setDeviceMetricsOverride", {"width": PHONE[0], "height": PHONE[1],
                                                                   "deviceScaleFactor": 2, "mobile": True})
    driver.execute_cdp_cmd("Emulation.setTouchEmulationEnabled", {"enabled": True})
    return driver


def _get(url: str) -> tuple[int, bytes]:
    try:
        with urllib.request.urlopen(url, timeout=5) as r:
            return r.status, r.read()
    except urllib.error.HTTPError as exc:
        return exc.code, exc.read()


def _wait(condition, timeout_s: float, what: str):  # type: ignore[no-untyped-def]
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        value = condition()
        if value:
            return value
        time.sleep(0.1)
    raise AssertionError(f"timed out after {timeout_s:g} s waiting for {what}")


DRAWN = """
const n = (sel) => document.querySelectorAll(sel).length;
const img = document.getElementById('map-img');
const canvas = document.createElement('canvas');
canvas.width = img.naturalWidth; canvas.height = img.naturalHeight;
const ctx = canvas.getContext('2d');
ctx.drawImage(img, 0, 0);
const px = ctx.getImageData(0, 0, canvas.width, canvas.height).data;
const colours = new Set();
for (let i = 0; i < px.length; i += 4) colours.add((px[i] << 16) | (px[i + 1] << 8) | px[i + 2]);
const bar = document.getElementById('budget').getBoundingClientRect().width;
const width = (id) => document.getElementById(id).getBoundingClientRect().width / bar;
const vehicle = document.querySelector('#panel-mean .vehicle');
return {
  version: +document.body.dataset.version, state: document.body.dataset.state,
  images_text: document.getElementById('images').textContent,
  waypoints_text: document.getElementById('waypoints').textContent,
  budget_text: document.getElementById('budget-text').textContent,
  statustext: document.getElementById('statustext').textContent,
  age_text: document.getElementById('age').textContent,
  image_markers: n('#panel-mean .image'), image_markers_variance: n('#panel-variance .image'),
  roi_segments: (document.querySelector('#panel-mean .roi')?.getAttribute('d') || '').split('M').length - 1,
  queued_markers: n('#panel-mean .queued'), planned_markers: n('#panel-mean .planned'),
  track_points: (document.querySelector('#panel-mean .track')?.getAttribute('points') || '').split(' ').length,
  vehicle: vehicle ? [+vehicle.getAttribute('cx'), +vehicle.getAttribute('cy')] : null,
  viewbox: document.getElementById('overlay').getAttribute('viewBox'),
  img: [img.naturalWidth, img.naturalHeight, img.complete], colours: colours.size,
  used: width('b-used'), committed: width('b-committed'), left: width('b-left'),
  budget_s: {...document.getElementById('budget').dataset},
  scroll_width: document.documentElement.scrollWidth, inner_width: window.innerWidth,
};
"""


@pytest.mark.slow  # ~40-60 s (a browser and a dry run); CI runs it in its own step
def test_the_page_draws_the_mission_in_a_real_browser(tmp_path) -> None:
    driver = _browser()
    token = "field-day-token"
    (tmp_path / "token").write_text(token + "\n")
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    dry_run = subprocess.Popen(
        [sys.executable, "-m", "companion.cli", "--sitl", "--config", str(ROOT / "systemd" / "companion.example.yaml"),
         "--planner", "greedy", "--quiet", "--log-dir", str(tmp_path / "logs"), "--status", "127.0.0.1:0",
         "--status-token-file", str(tmp_path / "token")],
        env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    lines: queue.Queue[str] = queue.Queue()
    threading.Thread(target=lambda: [lines.put(line) for line in dry_run.stderr], daemon=True).start()
    try:
        url = _wait(lambda: next((line.split(" at ", 1)[1].strip() for line in _drain(lines)
                                  if "status page at" in line), None), 60, "the status page's address")
        api = f"{url}api/state?token={token}"
        assert _get(f"{url}api/state")[0] == 401  # the token is asked for on loopback too once it is set
        driver.get(f"{url}?token={token}")
        _wait(lambda: driver.execute_script("return document.body.dataset.state") == "active", 60,
              "the page to show the mission active")
        _wait(lambda: int(driver.execute_script("return document.getElementById('images').textContent") or 0) >= 3,
              30, "three images on the page")
        drawn = driver.execute_script(DRAWN)
        state = json.loads(_get(api)[1])
        # Drawn from one snapshot: the markers agree with the numbers printed beside them.
        images = int(drawn["images_text"])
        assert drawn["image_markers"] == drawn["image_markers_variance"] == images >= 3
        flown, queued, planned = (int(w.split()[0]) for w in drawn["waypoints_text"].split(" · "))
        assert (drawn["queued_markers"], drawn["planned_markers"]) == (queued, planned)
        assert queued + planned >= 1 and flown >= images
        assert drawn["track_points"] >= 3 and drawn["vehicle"] is not None
        # ... and with the companion's own answer, which can only be as new or newer.
        assert state["measurements"] >= images and state["version"] >= drawn["version"]
        m = state["map"]
        assert drawn["img"] == [m["width_px"], m["height_px"], True]
        assert drawn["viewbox"] == f"0 0 {m['width_px']} {m['height_px']}"
        assert drawn["colours"] > 20  # a map, not a blank
        assert drawn["roi_segments"] > 0 and state["roi_cells"] > 0  # with its ROI contour
        # The budget bar: its three parts as wide as the seconds printed under it (reserve 0 in the example).
        seconds = {k: float(v) for k, v in drawn["budget_s"].items()}
        assert 0.0 < seconds["used"] <= state["elapsed_s"] and seconds["total"] == state["budget_s"]
        for part in ("used", "committed", "left"):
            assert drawn[part] == pytest.approx(seconds[part] / seconds["total"], abs=0.005), part
        assert seconds["used"] + seconds["committed"] + seconds["left"] == pytest.approx(seconds["total"], abs=0.05)
        assert drawn["budget_text"].startswith(f"used {seconds['used']:.1f} s · planned {seconds['committed']:.1f} s")
        assert drawn["statustext"].startswith("IPP: ") and drawn["age_text"].startswith("live")
        assert drawn["scroll_width"] <= drawn["inner_width"]  # fits a phone: no sideways scrolling
        # It refreshes itself (server-sent events): newer snapshots within a second, never more than 1 s old.
        first = drawn["version"]
        _wait(lambda: driver.execute_script("return +document.body.dataset.version") >= first + 2, 2.0,
              "two newer snapshots on the page")
        ages = []
        for _ in range(5):
            time.sleep(0.2)
            ages.append(float(driver.execute_script("return document.getElementById('age').textContent")
                              .split(" · ")[1].split()[0]))
        assert max(ages) <= 1.0, ages
        shot = tmp_path / "status-page.png"
        driver.save_screenshot(str(shot))
        assert shot.stat().st_size > 10_000 and drawn["inner_width"] == PHONE[0]
        if os.environ.get("STATUS_PAGE_SCREENSHOT"):
            shutil.copyfile(shot, os.environ["STATUS_PAGE_SCREENSHOT"])
        assert dry_run.wait(timeout=120) == 0  # and the dry run of the example config flew to done
        assert re.search(r"^state +done$", dry_run.stdout.read(), re.MULTILINE)  # the summary's column width varies
    finally:
        driver.quit()
        if dry_run.poll() is None:
            dry_run.kill()


def _drain(lines: queue.Queue[str]) -> list[str]:
    out = []
    while not lines.empty():
        out.append(lines.get())
    return out
