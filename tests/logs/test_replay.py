"""``companion replay``: the rebuilt map is the live map, the summary is the live summary, torn logs replay."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from companion.cli import main
from companion.missionlog import LOG_NAME, LogError, read_log
from companion.replay import SUMMARY_KEYS, load, mission_dirs, replay, summary, summary_mismatch
from companion.replayreport import FIGURES
from tests.logs.conftest import Flown, fly_mission


def test_replay_reproduces_the_live_map_bit_for_bit(missions: list[Flown]) -> None:
    for flown in missions:
        rebuilt = load(flown.directory)
        assert np.array_equal(rebuilt.final.mean, flown.belief.mean)
        assert np.array_equal(rebuilt.final.cov, flown.belief.cov)
        assert rebuilt.checkpoints >= 1 and rebuilt.checkpoint_difference == 0.0
        assert len(rebuilt.steps) == flown.summary["measurements"] + 1 >= 4
        # Every metric the service logged after each image is recomputed exactly.
        assert all(s.roi_trace == s.logged_roi_trace for s in rebuilt.steps[1:])
        assert rebuilt.warnings == []


def test_replay_of_a_frames_mission_matches_the_live_map_bit_for_bit(field_file: Path, tmp_path: Path) -> None:
    """With camera frames the fused ``H`` comes from the pixels; it is built C-ordered like the logged copy, so
    BLAS rounds the same way and the rebuilt map is the live one exactly."""
    flown = fly_mission(tmp_path, field_file, 3, sensing="frames")
    rebuilt = load(flown.directory)
    np.testing.assert_array_equal(rebuilt.final.mean, flown.belief.mean)
    np.testing.assert_array_equal(rebuilt.final.cov, flown.belief.cov)
    assert rebuilt.checkpoint_difference == 0.0 and rebuilt.warnings == []


def test_replayed_summary_equals_the_live_summary(missions: list[Flown]) -> None:
    for flown in missions:
        rebuilt = load(flown.directory)
        figures = summary(rebuilt)
        assert {k: figures[k] for k in SUMMARY_KEYS} == {k: flown.summary[k] for k in SUMMARY_KEYS}
        assert figures["state"] == "done" and summary_mismatch(rebuilt, figures) == {}


def test_the_end_of_planning_at_the_budgets_end_is_not_a_replanning_time(missions: list[Flown], tmp_path: Path) -> None:
    """CI once saw a replayed p50 of 12.3 ms against the live 12.57: the budget ran out while the planner was
    still wanted, and ``EndAction`` logged the end of planning as a ``plan`` record with ``planning_ms`` 0 (no
    latency). Live, that is no replanning time; the replay counted it. Here such a record is appended to a
    flown mission's log: the replayed times and their read-out stay the live ones."""
    from companion.missionlog import MissionLogWriter
    from companion.state import restore

    flown = missions[0]
    directory = tmp_path / "mission"
    shutil.copytree(flown.directory, directory)
    live = restore(read_log(directory)).replan_ms
    writer = MissionLogWriter(directory, fsync=False)
    writer.append("plan", {"autopilot_time_s": 99.0, "chosen_m": None, "planning_ms": 0.0, "budget_left_s": 0.0})
    writer.close()
    assert restore(read_log(directory)).replan_ms == live
    assert summary(load(directory))["replan_ms_p50"] == flown.summary["replan_ms_p50"]


def test_replay_command_writes_figures_json_and_markdown(missions: list[Flown], tmp_path: Path,
                                                         capsys: pytest.CaptureFixture[str]) -> None:
    flown = missions[0]
    out = tmp_path / "report"
    assert main(["replay", str(flown.directory.parent.parent), "--out", str(out)]) == 0
    assert "bit for bit" in capsys.readouterr().out
    report = json.loads((out / "report.json").read_text())
    assert {k: report[k] for k in SUMMARY_KEYS if k != "log_dir"} == \
        {k: flown.summary[k] for k in SUMMARY_KEYS if k != "log_dir"}
    assert report["replay"]["checkpoint_difference"] == 0.0 and report["replay"]["ground_truth"] is True
    assert [s["index"] for s in report["steps"]] == list(range(flown.summary["measurements"] + 1))
    markdown = (out / "report.md").read_text()
    for name in FIGURES:
        assert f"]({name})" in markdown
        with Image.open(out / name) as image:
            width, height = image.size
        assert 600 <= width <= 1700 and 350 <= height <= 700, (name, image.size)
    assert len(markdown.splitlines()) < 50


def _cut(directory: Path, tmp_path: Path, at_measurement: int) -> Path:
    """A copy of the mission whose log ends half-way through its ``at_measurement``-th measurement record."""
    copy = tmp_path / directory.name
    shutil.copytree(directory, copy)
    path = copy / LOG_NAME
    lines = path.read_bytes().splitlines(keepends=True)
    seen = 0
    for i, line in enumerate(lines):
        if b'"kind":"measurement"' in line:
            seen += 1
            if seen == at_measurement:
                path.write_bytes(b"".join(lines[:i]) + line[: len(line) // 2])
                return copy
    raise AssertionError("the mission has too few measurements")


def test_torn_log_replays_up_to_its_last_whole_record(missions: list[Flown], tmp_path: Path,
                                                      capsys: pytest.CaptureFixture[str]) -> None:
    flown = missions[0]
    cut = _cut(flown.directory, tmp_path, at_measurement=4)
    log = read_log(cut)
    assert log.torn_tail and log.skipped == 1
    rebuilt = replay(log)
    assert len(rebuilt.steps) == 4  # the prior and three whole measurements
    reference = log.rebuild_belief()
    assert np.array_equal(rebuilt.final.cov, reference.cov) and np.array_equal(rebuilt.final.mean, reference.mean)
    assert all(s.roi_trace == s.logged_roi_trace for s in rebuilt.steps[1:])
    assert len(rebuilt.warnings) == 1 and "torn" in rebuilt.warnings[0] and str(cut) in rebuilt.warnings[0]
    figures = summary(rebuilt)
    assert figures["measurements"] == 3 and figures["state"] != "done"
    assert summary_mismatch(rebuilt, figures) == {}  # no end record to compare with

    out = tmp_path / "torn-report"
    assert main(["replay", str(cut), "--out", str(out)]) == 0
    assert "warning" in capsys.readouterr().err
    report = json.loads((out / "report.json").read_text())
    assert report["replay"]["torn_tail"] is True and report["measurements"] == 3
    assert "⚠" in (out / "report.md").read_text()


def test_missing_or_foreign_logs_are_one_line_errors(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(LogError, match="does not exist"):
        mission_dirs(tmp_path / "nowhere")
    with pytest.raises(LogError, match="holds no mission.log"):
        mission_dirs(tmp_path)
    (tmp_path / LOG_NAME).write_text("not a log\n")
    assert main(["replay", str(tmp_path)]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("companion replay: mission log") and "not a mission log" in err and "\n" not in err
