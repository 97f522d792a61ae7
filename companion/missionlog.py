"""The mission log: append-only, crash-safe, versioned record of everything a mission did (DESIGN §9).

File format (``mission.log``, UTF-8 text, one record per line)::

    <crc32 of the JSON text, 8 lower-case hex digits> <space> <JSON object> <newline>

Every record is a JSON object with ``kind`` (what it is), ``seq`` (0, 1, 2, ... in the file) and ``wall_time_s``
(Unix time when it was written). The first record is the header (``kind = "header"``, ``format``, ``version``,
the config, the map geometry). Numeric arrays are stored exactly, as ``{"dtype": "<f8", "shape": [...],
"b64": "..."}`` (little-endian bytes in base64), so a replay reproduces the logged map bit for bit.

Crash safety: each record is written with one ``write`` of the whole line before the writer returns, so a killed
process (``kill -9``) loses nothing that was appended; a background thread then ``fsync``-s the file (the
service's loop never waits on the disk, which on an SD card can take a few hundred milliseconds), so after a
power loss at most the records of the last ``fsync`` are missing and at most the last line is torn.

The exception is a record with a large array (a map checkpoint: the ``N × N`` covariance, 72 MB at 3,000 cells,
96 MB of base64 and 0.8 s to encode in one piece). It is handed, with the arrays themselves (the map's arrays are
read-only, so no copy is needed), to a writer thread that encodes and writes it in pieces of about 1 MB, letting
the service's loop run between them; records appended meanwhile queue behind it, so the file keeps their order.
A ``kill -9`` while it is being written loses it and the records queued behind it (a torn last line, skipped by
readers), never an earlier one: the log stays a prefix of what was appended. :meth:`MissionLogWriter.flush`
waits for the queue, :meth:`~MissionLogWriter.close` drains it. Readers
skip any line whose checksum or JSON does not verify (a torn last record, or a record cut off by a crash before a
resume) and count it in :attr:`MissionLog.skipped`; it is never fatal. A writer reopening a log whose last line
is torn first ends that line, so new records start on a line of their own.

Record kinds written by the service are listed in ``docs/companion.md``; the ones this module interprets:
``header``, ``measurement`` (``cells [k]``, ``h [m, k]``, ``z [m]``, ``noise_variance``, ``altitude_m``: the
exact Kalman update), ``checkpoint`` (``measurements``: how many measurements it includes, ``mean [N]``,
``cov [N, N]``) and ``end``.
"""

from __future__ import annotations

import base64
import json
import math
import os
import queue
import threading
import time
import uuid
import zlib
from collections.abc import Iterator, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from mapping import Belief, GPParams, Grid, MeasurementModel, update

FORMAT = "ipp-companion-mission-log"
VERSION = 1
"""Bumped when a record changes meaning; readers refuse versions they do not know."""
LOG_NAME = "mission.log"
TLOG_NAME = "traffic.tlog"


class LogError(ValueError):
    """A log that cannot be used at all (not a mission log, unknown version); one-line message."""


def encode_array(a: NDArray[Any]) -> dict[str, Any]:
    """An array as a JSON-safe mapping that decodes to exactly the same values."""
    arr = _little_endian(a)
    return {"dtype": arr.dtype.str, "shape": list(arr.shape), "b64": base64.b64encode(arr.tobytes()).decode()}


def decode_array(d: Mapping[str, Any]) -> NDArray[Any]:
    """Inverse of :func:`encode_array`."""
    raw = base64.b64decode(d["b64"])
    return np.frombuffer(raw, dtype=np.dtype(d["dtype"])).reshape(d["shape"]).copy()


LARGE_ARRAY = 1 << 16
"""Arrays of at least this many elements make a record large: it is encoded and written off the caller's thread,
in pieces (:meth:`MissionLogWriter.append`)."""
_B64_CHUNK = 3 << 18
"""Bytes of an array base64-encoded at a time (a multiple of 3, so the pieces join into the one-piece encoding)."""
_IOV_MAX = 512


def _little_endian(a: NDArray[Any]) -> NDArray[Any]:
    arr = np.ascontiguousarray(a)
    dtype = arr.dtype.newbyteorder("<") if arr.dtype.byteorder not in ("<", "|") else arr.dtype
    return arr.astype(dtype, copy=False)


def _jsonable(value: Any, large: list[NDArray[Any]] | None = None, token: str = "") -> Any:
    if isinstance(value, np.ndarray):
        if large is not None and value.size >= LARGE_ARRAY:
            large.append(value)
            return f"{token}{len(large) - 1}"
        return encode_array(value)
    if isinstance(value, Mapping):
        return {str(k): _jsonable(v, large, token) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_jsonable(v, large, token) for v in value]
    if isinstance(value, np.integer):
        return int(value)
    if isinstance(value, float | np.floating):
        f = float(value)
        return f if math.isfinite(f) else None
    return value


def has_large_array(value: Any) -> bool:
    """Whether ``value`` holds an array of at least :data:`LARGE_ARRAY` elements (at any depth)."""
    if isinstance(value, np.ndarray):
        return value.size >= LARGE_ARRAY
    if isinstance(value, Mapping):
        return any(has_large_array(v) for v in value.values())
    if isinstance(value, list | tuple):
        return any(has_large_array(v) for v in value)
    return False


def encode_record(record: Mapping[str, Any]) -> bytes:
    """One line of the log for ``record``."""
    text = json.dumps(_jsonable(record), separators=(",", ":"), allow_nan=False, ensure_ascii=False)
    crc = zlib.crc32(text.encode()) & 0xFFFFFFFF
    return f"{crc:08x} {text}\n".encode()


def encode_record_pieces(record: Mapping[str, Any]) -> list[bytes]:
    """The line of :func:`encode_record` in pieces of at most about 1 MB (they join into exactly that line),
    made without one long call that would hold the interpreter: large arrays are base64-encoded a chunk at a
    time, straight from their memory."""
    large: list[NDArray[Any]] = []
    token = f"@@ipp-array-{uuid.uuid4().hex}-"
    text = json.dumps(_jsonable(record, large, token), separators=(",", ":"), allow_nan=False, ensure_ascii=False)
    pieces: list[bytes] = []
    rest = text
    for i, a in enumerate(large):
        head, rest = rest.split(f'"{token}{i}"', 1)
        pieces.append(head.encode())
        arr = _little_endian(a)
        pieces.append(f'{{"dtype":"{arr.dtype.str}","shape":{json.dumps(list(arr.shape))},"b64":"'
                      .replace(", ", ",").encode())
        raw = arr.data.cast("B") if arr.size else memoryview(b"")
        pieces.extend(base64.b64encode(raw[j:j + _B64_CHUNK]) for j in range(0, len(raw), _B64_CHUNK))
        pieces.append(b'"}')
    pieces.append(rest.encode())
    crc = 0
    for piece in pieces:
        crc = zlib.crc32(piece, crc)
    return [f"{crc & 0xFFFFFFFF:08x} ".encode(), *pieces, b"\n"]


def decode_line(line: bytes) -> dict[str, Any] | None:
    """The record of one line, or ``None`` when the line is torn or corrupt."""
    if not line.endswith(b"\n") or len(line) < 11 or line[8:9] != b" ":
        return None
    body = line[9:-1]
    try:
        crc = int(line[:8], 16)
    except ValueError:
        return None
    if zlib.crc32(body) & 0xFFFFFFFF != crc:
        return None
    try:
        record = json.loads(body)
    except ValueError:
        return None
    return record if isinstance(record, dict) else None


class MissionLogWriter:
    """Appends records to ``<directory>/mission.log`` (created with a header when new)."""

    def __init__(self, directory: Path, header: Mapping[str, Any] | None = None, fsync: bool = True) -> None:
        self.directory = Path(directory)
        self.directory.mkdir(parents=True, exist_ok=True)
        self.path = self.directory / LOG_NAME
        existing = read_log(self.path) if self.path.exists() and self.path.stat().st_size > 0 else None
        self._fd = os.open(self.path, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o644)
        self._dirty = threading.Event()
        self._closing = False
        self._syncer: threading.Thread | None = None
        self._queue: queue.Queue[dict[str, Any] | None] = queue.Queue()
        self._writer: threading.Thread | None = None
        self.write_error: OSError | None = None
        """The error that stopped the writer thread (a full disk), if any; later records are not written."""
        if fsync:
            self._syncer = threading.Thread(target=self._sync_loop, name="missionlog-fsync", daemon=True)
            self._syncer.start()
        if existing is None:
            if header is None:
                raise LogError(f"mission log {self.path}: a new log needs a header")
            self._seq = 0
            self.append("header", {"format": FORMAT, "version": VERSION, **header})
        else:
            self._seq = existing.next_seq
            if existing.torn_tail:
                self._write(b"\n")

    @property
    def tlog_path(self) -> Path:
        return self.directory / TLOG_NAME

    def _sync_loop(self) -> None:
        while True:
            self._dirty.wait()
            self._dirty.clear()
            if self._fd >= 0:
                try:
                    os.fsync(self._fd)
                except OSError:
                    pass  # closed under us; close() syncs once more itself
            if self._closing:
                return

    def _write(self, data: bytes) -> None:
        os.write(self._fd, data)
        self._dirty.set()

    def append(self, kind: str, payload: Mapping[str, Any] | None = None) -> int:
        """Write one record (one ``write`` call); returns its ``seq``.

        A record with a large array (:data:`LARGE_ARRAY`), and any record appended while one is still being
        written, goes to the writer thread instead and is written in order; its arrays must not change
        afterwards (the map's never do)."""
        seq = self._seq
        record = {"kind": kind, "seq": seq, "wall_time_s": time.time(), **(payload or {})}
        self._seq += 1
        if self._queue.unfinished_tasks or has_large_array(record):
            if self._writer is None:
                self._writer = threading.Thread(target=self._write_loop, name="missionlog-writer", daemon=True)
                self._writer.start()
            self._queue.put(record)
        else:
            self._write(encode_record(record))
        return seq

    @property
    def backlog(self) -> int:
        """Records appended and not written yet."""
        return self._queue.unfinished_tasks

    def flush(self) -> None:
        """Wait until every record appended so far is written."""
        if self._writer is not None:
            self._queue.join()

    def _write_loop(self) -> None:
        while True:
            record = self._queue.get()
            try:
                if record is None:
                    return
                if self.write_error is None:
                    self._write_pieces(encode_record_pieces(record))
            except OSError as exc:
                self.write_error = exc
            finally:
                self._queue.task_done()

    def _write_pieces(self, pieces: list[bytes]) -> None:
        while pieces:
            batch = pieces[:_IOV_MAX]
            n = os.writev(self._fd, batch)
            done = 0
            for k, piece in enumerate(batch):
                if done + len(piece) > n:
                    pieces = [piece[n - done:], *pieces[k + 1:]]
                    break
                done += len(piece)
            else:
                pieces = pieces[len(batch):]
        self._dirty.set()

    def close(self) -> None:
        if self._fd < 0:
            return
        if self._writer is not None:
            self._queue.put(None)
            self._writer.join()
            self._writer = None
        if self._syncer is not None:
            self._closing = True
            self._dirty.set()
            self._syncer.join()
            os.fsync(self._fd)
        os.close(self._fd)
        self._fd = -1

    def __enter__(self) -> MissionLogWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


@dataclass
class MissionLog:
    """A log read back: its header, the valid records in order, and how many lines were skipped."""

    path: Path
    header: dict[str, Any]
    records: list[dict[str, Any]]
    """Every valid record after the header, in file order."""
    skipped: int = 0
    """Lines that did not verify (torn or corrupt) and were left out."""
    torn_tail: bool = False
    """The file does not end with a complete line (the writer was killed mid-record)."""
    next_seq: int = 0
    _by_kind: dict[str, list[dict[str, Any]]] = field(default_factory=dict, repr=False)

    def of_kind(self, kind: str) -> list[dict[str, Any]]:
        if not self._by_kind:
            for r in self.records:
                self._by_kind.setdefault(r["kind"], []).append(r)
        return self._by_kind.get(kind, [])

    @property
    def finished(self) -> bool:
        """Whether the mission ended (an ``end`` record exists)."""
        return bool(self.of_kind("end"))

    def measurements(self) -> Iterator[tuple[MeasurementModel, NDArray[np.float64], dict[str, Any]]]:
        """``(model, z, record)`` of every logged measurement, in order."""
        for r in self.of_kind("measurement"):
            model = MeasurementModel(
                cells=decode_array(r["cells"]).astype(np.intp),
                h=decode_array(r["h"]),
                noise_variance=float(r["noise_variance"]),
                altitude_m=float(r["altitude_m"]),
            )
            yield model, decode_array(r["z"]), r

    def grid(self) -> Grid:
        g = self.header["grid"]
        return Grid(int(g["rows"]), int(g["cols"]), float(g["resolution_m"]))

    def prior(self) -> Belief:
        """The prior belief the mission started from (the header's grid and GP parameters)."""
        return Belief.prior(self.grid(), GPParams(**self.header["gp"]))

    def rebuild_belief(self, upto: int | None = None) -> Belief:
        """The map after the first ``upto`` measurements (all when ``None``).

        Starts from the newest checkpoint that does not go past ``upto`` and fuses the later measurements with
        the same update as the service, so the result equals the live map bit for bit.
        """
        measured = list(self.measurements())
        n = len(measured) if upto is None else min(upto, len(measured))
        belief, done = self.prior(), 0
        for c in reversed(self.of_kind("checkpoint")):
            if int(c["measurements"]) <= n:
                belief, done = Belief.of(decode_array(c["mean"]), decode_array(c["cov"])), int(c["measurements"])
                break
        for model, z, _ in measured[done:n]:
            belief = update(belief, model, z)
        return belief


def read_log(path: str | Path) -> MissionLog:
    """Read a mission log, skipping torn or corrupt lines; :class:`LogError` if it is not one at all."""
    p = Path(path)
    if p.is_dir():
        p = p / LOG_NAME
    try:
        data = p.read_bytes()
    except OSError as exc:
        raise LogError(f"mission log {p}: cannot be read ({exc.strerror})") from None
    lines = data.splitlines(keepends=True)
    torn = bool(lines) and not lines[-1].endswith(b"\n")
    records: list[dict[str, Any]] = []
    skipped = 0
    for line in lines:
        r = decode_line(line)
        if r is None:
            skipped += 1 if line.strip() else 0
        else:
            records.append(r)
    if not records or records[0].get("kind") != "header" or records[0].get("format") != FORMAT:
        raise LogError(f"mission log {p}: not a mission log (no valid header record)")
    header = records[0]
    version = header.get("version")
    if not isinstance(version, int) or version > VERSION:
        raise LogError(f"mission log {p}: format version {version!r} is newer than this reader's {VERSION}")
    next_seq = max(int(r.get("seq", 0)) for r in records) + 1
    return MissionLog(p, header, records[1:], skipped, torn, next_seq)
