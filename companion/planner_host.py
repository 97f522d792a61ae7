"""Runs the planner beside the service loop, in a worker process (default) or a thread.

Planning must not hold up the loop that keeps the MAVLink link alive, and the loop must not slow the planner
down. In one process they share Python's interpreter lock: a planner thread that computes makes every socket or
file call of the loop wait for the lock, and the loop (and an in-process simulator) steals time from the plan.
A worker process has neither problem and also keeps a crashing or leaking planner away from the link. Its cost
is one start-up (the worker imports the planner; the loop keeps running meanwhile) and pickling the state per
plan (≈ 1 MB for a 15 × 15 map with its history: about a millisecond).

The worker builds the planner itself (``auto`` is resolved there, see :func:`companion.config.resolve_auto`), so
the service process never imports what only the planner needs (torch for the learned planner).

Protocol on the pipe: the worker sends ``("ready", planner name)`` or ``("error", message)`` once, then answers each
``(state, rng_seed)`` with ``("plan", (plan, planning_ms))`` or ``("error", message)``. ``planning_ms`` is the
wall-clock time of ``planner.plan`` inside the worker.
"""

from __future__ import annotations

import multiprocessing
import multiprocessing.connection
import threading
import time
from collections.abc import Sequence
from typing import Any, Literal

import numpy as np

from planning.planner import make_planner
from planning.problem import Plan, PlanningProblem, PlanningState, ProblemConfig

Isolation = Literal["process", "thread"]


class PlannerError(RuntimeError):
    """The planner could not be built or failed on a state; the message says why."""


def _serve(conn: multiprocessing.connection.Connection, name: str, problem: ProblemConfig, settings: Any) -> None:
    """The worker's loop (runs in the worker process or thread)."""
    try:
        if name == "auto":
            from companion.config import resolve_auto

            name = resolve_auto(problem, settings)
        planner = make_planner(name, PlanningProblem(problem), settings)
    except Exception as exc:  # noqa: BLE001 - reported to the service, which stops with the message
        conn.send(("error", str(exc) if isinstance(exc, ValueError) else f"{type(exc).__name__}: {exc}"))
        return
    conn.send(("ready", name))
    while True:
        try:
            request = conn.recv()
        except (EOFError, OSError):
            return
        if request is None:
            return
        state, seed = request
        try:
            t0 = time.perf_counter()
            plan = planner.plan(state, np.random.default_rng(seed))
            conn.send(("plan", (plan, (time.perf_counter() - t0) * 1e3)))
        except Exception as exc:  # noqa: BLE001 - a planner bug is reported, not raised in the service
            conn.send(("error", f"{type(exc).__name__}: {exc}"))


class PlannerHost:
    """One planner, one request at a time, answers collected without blocking."""

    def __init__(self, name: str, problem: ProblemConfig, settings: Any = None,
                 isolation: Isolation = "process") -> None:
        self.name = name
        self.isolation = isolation
        ours, theirs = multiprocessing.Pipe()
        self._conn = ours
        self._worker: multiprocessing.process.BaseProcess | threading.Thread
        if isolation == "process":
            # spawn: a fresh interpreter (forking a process that runs threads is unsafe).
            self._worker = multiprocessing.get_context("spawn").Process(
                target=_serve, args=(theirs, name, problem, settings), name=f"planner-{name}", daemon=True)
        else:
            self._worker = threading.Thread(target=_serve, args=(theirs, name, problem, settings),
                                            name=f"planner-{name}", daemon=True)
        self._worker.start()
        self.ready = False
        self.busy = False
        self.submitted_s = 0.0

    def _receive(self) -> tuple[str, Any] | None:
        if not self._conn.poll():
            if isinstance(self._worker, multiprocessing.process.BaseProcess) and not self._worker.is_alive():
                raise PlannerError(f"planner {self.name}: worker process exited (code {self._worker.exitcode})")
            return None
        try:
            return self._conn.recv()
        except (EOFError, OSError) as exc:
            raise PlannerError(f"planner {self.name}: worker gone ({exc})") from None

    def poll_ready(self) -> bool:
        """Whether the worker has built its planner; :class:`PlannerError` if it could not."""
        if not self.ready:
            msg = self._receive()
            if msg is not None:
                kind, detail = msg
                if kind == "error":
                    raise PlannerError(f"planner {self.name}: {detail}")
                self.name = str(detail)
                self.ready = True
        return self.ready

    def wait_ready(self, timeout_s: float) -> bool:
        deadline = time.monotonic() + timeout_s
        while not self.poll_ready():
            if time.monotonic() > deadline:
                return False
            time.sleep(0.01)
        return True

    def submit(self, state: PlanningState, seed: Sequence[int]) -> None:
        assert self.ready and not self.busy, "one plan at a time, once the planner is ready"
        self._conn.send((state, list(seed)))
        self.busy = True
        self.submitted_s = time.perf_counter()

    def poll(self) -> tuple[Plan, float] | None:
        """``(plan, planning_ms)`` once the answer is in, else ``None``; :class:`PlannerError` on a failure."""
        if not self.busy:
            return None
        msg = self._receive()
        if msg is None:
            return None
        self.busy = False
        kind, detail = msg
        if kind == "error":
            raise PlannerError(f"planner {self.name}: {detail}")
        plan, ms = detail
        return plan, float(ms)

    def close(self) -> None:
        try:
            self._conn.send(None)
        except (OSError, ValueError):
            pass
        self._worker.join(timeout=2.0)
        if isinstance(self._worker, multiprocessing.process.BaseProcess) and self._worker.is_alive():
            self._worker.terminate()
            self._worker.join(timeout=2.0)
        self._conn.close()
