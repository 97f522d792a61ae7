"""Mission log: exact array round trip, torn and corrupt lines skipped, reopen after a crash, rebuild."""

import os

import numpy as np
import pytest

from companion.missionlog import (
    LOG_NAME,
    LogError,
    MissionLogWriter,
    decode_array,
    encode_array,
    read_log,
)
from mapping import Belief, CameraModel, GPParams, Grid, update

GRID = Grid(6, 5, 2.0)
HEADER = {"grid": {"rows": 6, "cols": 5, "resolution_m": 2.0},
          "gp": {"variance": 1.82, "lengthscale_m": 3.67, "mean": 0.5}}


def test_arrays_round_trip_bit_for_bit() -> None:
    rng = np.random.default_rng(0)
    for a in (rng.standard_normal((7, 3)), np.arange(5, dtype=np.intp), rng.random(4).astype(np.float32)):
        b = decode_array(encode_array(a))
        assert b.dtype == a.dtype.newbyteorder("<") or b.dtype == a.dtype
        assert np.array_equal(a, b) and a.shape == b.shape


def _measure(writer: MissionLogWriter, belief: Belief, pose: tuple[float, float, float], rng) -> Belief:
    model = CameraModel().measurement_model(GRID, *pose)
    z = model.simulate(rng.random(GRID.n_cells), rng)
    writer.append("measurement", {"cells": model.cells, "h": model.h, "z": z,
                                  "noise_variance": model.noise_variance, "altitude_m": model.altitude_m})
    return update(belief, model, z)


def test_rebuild_equals_live_map_with_and_without_checkpoints(tmp_path) -> None:
    rng = np.random.default_rng(1)
    belief = Belief.prior(GRID, GPParams())
    with MissionLogWriter(tmp_path, HEADER, fsync=False) as w:
        for i, pose in enumerate([(2, 2, 8), (5, 7, 14), (8, 3, 8), (3, 10, 14)]):
            belief = _measure(w, belief, pose, rng)
            if i == 1:
                w.append("checkpoint", {"measurements": 2, "mean": belief.mean, "cov": belief.cov})
    log = read_log(tmp_path)
    assert log.skipped == 0 and not log.torn_tail
    rebuilt = log.rebuild_belief()
    assert np.array_equal(rebuilt.mean, belief.mean) and np.array_equal(rebuilt.cov, belief.cov)
    assert log.rebuild_belief(upto=1).cov[0, 0] > rebuilt.cov[0, 0] - 1e-12


def test_torn_last_record_is_skipped_and_writer_resumes_on_a_new_line(tmp_path) -> None:
    with MissionLogWriter(tmp_path, HEADER, fsync=False) as w:
        w.append("event", {"n": 1})
        w.append("event", {"n": 2})
    path = tmp_path / LOG_NAME
    data = path.read_bytes()
    path.write_bytes(data[:-7])  # kill -9 in the middle of the last record
    log = read_log(tmp_path)
    assert log.torn_tail and log.skipped == 1
    assert [r["n"] for r in log.of_kind("event")] == [1]
    with MissionLogWriter(tmp_path, fsync=False) as w:
        seq = w.append("event", {"n": 3})
    log = read_log(tmp_path)
    assert [r["n"] for r in log.of_kind("event")] == [1, 3]
    assert seq == 2 and log.skipped == 1 and not log.torn_tail


def test_corrupt_record_in_the_middle_is_skipped_not_fatal(tmp_path) -> None:
    with MissionLogWriter(tmp_path, HEADER, fsync=True) as w:
        for n in range(3):
            w.append("event", {"n": n})
    path = tmp_path / LOG_NAME
    lines = path.read_bytes().splitlines(keepends=True)
    lines[2] = lines[2].replace(b'"n":1', b'"n":7')  # a flipped digit: the checksum no longer matches
    path.write_bytes(b"".join(lines))
    log = read_log(path)
    assert [r["n"] for r in log.of_kind("event")] == [0, 2] and log.skipped == 1


def test_not_a_log_and_newer_version_are_clear_errors(tmp_path) -> None:
    (tmp_path / LOG_NAME).write_text("hello\n")
    with pytest.raises(LogError, match="not a mission log"):
        read_log(tmp_path)
    os.remove(tmp_path / LOG_NAME)
    with MissionLogWriter(tmp_path, {**HEADER, "version": 99}, fsync=False):
        pass
    with pytest.raises(LogError, match="version 99"):
        read_log(tmp_path)


def test_a_large_record_in_pieces_is_the_same_line() -> None:
    from companion.missionlog import LARGE_ARRAY, encode_record, encode_record_pieces

    rng = np.random.default_rng(3)
    for n in (0, 7, LARGE_ARRAY, 400 * 400):
        a = rng.standard_normal(n)
        record = {"kind": "checkpoint", "seq": 1, "nan": float("nan"), "small": a[:3], "cov": a.reshape(-1, 1),
                  "text": "@@ipp-array-0", "nested": [{"big": a}]}
        pieces = encode_record_pieces(record)
        assert b"".join(pieces) == encode_record(record)
        assert max(len(p) for p in pieces) <= (1 << 20) + 2  # ~1 MB pieces


def test_records_behind_a_large_one_keep_their_order_and_nothing_waits_for_it(tmp_path) -> None:
    big = np.arange(1500 * 1500, dtype=np.float64).reshape(1500, 1500)  # 18 MB: ~24 MB of base64
    big.setflags(write=False)
    with MissionLogWriter(tmp_path, {"grid": {}}, fsync=False) as w:
        w.append("before")
        w.append("checkpoint", {"measurements": 1, "cov": big})
        for i in range(5):
            w.append("after", {"i": i})
        queued = w.backlog
        w.flush()
        assert w.backlog == 0
    log = read_log(tmp_path)
    assert [r["kind"] for r in log.records] == ["before", "checkpoint", "after", "after", "after", "after", "after"]
    assert [r["seq"] for r in log.records] == list(range(1, 8))
    assert np.array_equal(decode_array(log.records[1]["cov"]), big)
    assert queued >= 1, "the checkpoint was encoded on the caller's thread"
