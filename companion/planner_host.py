"""Runs the planner beside the service loop, in a worker process (default) or a thread.

Planning must not hold up the loop that keeps the MAVLink link alive, and the loop must not slow the planner
down. In one process they share Python's interpreter lock: a planner thread that computes makes every socket or
file call of the loop wait for the lock, and the loop (and an in-process simulator) steals time from the plan.
A worker process has neither problem and also keeps a crashing or leaking planner away from the link. Its cost
is one start-up (the worker imports the planner; the loop keeps running meanwhile) and pickling the state per
plan (≈ 1 MB for a 15 × 15 map with its history: about a millisecond; 216 MB at 3,000 cells), which a sender
thread does, with the state's own preparation, so the loop never waits for it.

The worker builds the planner itself (``auto`` is resolved there, see :func:`companion.config.resolve_auto`), so
the service process never imports what only the planner needs (torch for the learned planner).

Protocol on the pipe: the worker sends ``("ready", planner name)`` or ``("error", message)`` once, then answers each
``(state, rng_seed, flight, prior)`` with ``("plan", (plan, planning_ms))`` or ``("error", message)``.
``planning_ms`` is the wall-clock time of ``planner.plan`` inside the worker. ``flight`` is the flight model to
cost legs with and ``prior`` the map's prior (``None``: the problem's own; ``prior`` is an onboard refit's,
``problem.gp.fit``). When the flight model changes, the worker builds its planner again on the problem with that
model (a few milliseconds: the measurement models are shared, the learned planner's network is cached); when the
prior changes, it hands the planner the new prior (:func:`planning.planner.for_prior`, as the evaluation harness
does: the learned planner with ``follow_refit`` rebuilds itself on it, the others plan on as they were).
"""

from __future__ import annotations

import multiprocessing
import multiprocessing.connection
import queue
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import replace
from typing import Any, Literal, NamedTuple

import numpy as np

from mapping import GPParams
from planning.planner import for_prior, make_planner
from planning.problem import FlightModel, Plan, PlanningProblem, PlanningState, ProblemConfig

Isolation = Literal["process", "thread"]


class PlannerError(RuntimeError):
    """The planner could not be built or failed on a state; the message says why."""


def _serve(conn: multiprocessing.connection.Connection, name: str, problem: ProblemConfig, settings: Any) -> None:
    """The worker's loop (runs in the worker process or thread)."""
    try:
        if name == "auto":
            from companion.config import resolve_auto

            name = resolve_auto(problem, settings)
        base = PlanningProblem(problem)
        bare = planner = make_planner(name, base, settings)
        built_for = (problem.flight, None)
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
        state, seed, flight, prior = request
        try:
            wanted = problem.flight if flight is None else flight
            if (wanted, prior) != built_for:
                if wanted != built_for[0]:
                    bare = make_planner(name, base.variant(replace(problem, flight=wanted)), settings)
                planner = bare if prior is None else for_prior(bare, prior)
                built_for = (wanted, prior)
            t0 = time.perf_counter()
            plan = planner.plan(state, np.random.default_rng(seed))
            conn.send(("plan", (plan, (time.perf_counter() - t0) * 1e3)))
        except Exception as exc:  # noqa: BLE001 - a planner bug is reported, not raised in the service
            conn.send(("error", f"{type(exc).__name__}: {exc}"))


class Answer(NamedTuple):
    """A plan, with what it took and the state it was planned from (made on the sender thread)."""

    plan: Plan
    planning_ms: float
    state: PlanningState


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
        self._outbox: queue.Queue[tuple[Any, list[int], FlightModel | None, GPParams | None] | None] = queue.Queue()
        self._sender: threading.Thread | None = None
        self._send_error: str | None = None
        self._sent: PlanningState | None = None
        """The state of the plan in progress, set by the sender thread before it goes to the worker (so before
        the worker can answer)."""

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

    def submit(self, state: PlanningState | Callable[[], PlanningState], seed: Sequence[int],
               flight: FlightModel | None = None, prior: GPParams | None = None) -> None:
        """Ask for a plan (with legs costed by ``flight``, else the problem's flight model, on a map whose prior is
        ``prior``, else the problem's); returns at once.
        ``state`` may be a function that makes it: it is called, and the
        state pickled and written to the worker, on a sender thread, so the loop never waits for that (at
        3,000 cells a state holds three 72 MB covariances, and a pipe write blocks until the worker reads)."""
        assert self.ready and not self.busy, "one plan at a time, once the planner is ready"
        self.busy = True
        self.submitted_s = time.perf_counter()
        if self._sender is None:
            self._sender = threading.Thread(target=self._send_loop, name=f"planner-{self.name}-send", daemon=True)
            self._sender.start()
        self._outbox.put((state, list(seed), flight, prior))

    def _send_loop(self) -> None:
        while True:
            item = self._outbox.get()
            if item is None:
                return
            make, seed, flight, prior = item
            try:
                state = make() if callable(make) else make
                self._sent = state
                self._conn.send((state, seed, flight, prior))
            except Exception as exc:  # noqa: BLE001 - reported by the next poll, as a worker error would be
                self._send_error = f"{type(exc).__name__}: {exc}"

    def poll(self) -> Answer | None:
        """The :class:`Answer` once it is in, else ``None``; :class:`PlannerError` on a failure."""
        if not self.busy:
            return None
        if self._send_error is not None:
            why, self._send_error = self._send_error, None
            self.busy = False
            raise PlannerError(f"planner {self.name}: the state could not be sent ({why})")
        msg = self._receive()
        if msg is None:
            return None
        self.busy = False
        kind, detail = msg
        if kind == "error":
            raise PlannerError(f"planner {self.name}: {detail}")
        plan, ms = detail
        state, self._sent = self._sent, None
        assert state is not None, "an answer without a state sent"
        return Answer(plan, float(ms), state)

    def close(self) -> None:
        if self._sender is not None:
            self._outbox.put(None)
            self._sender.join(timeout=5.0)
        try:
            self._conn.send(None)
        except (OSError, ValueError):
            pass
        self._worker.join(timeout=2.0)
        if isinstance(self._worker, multiprocessing.process.BaseProcess) and self._worker.is_alive():
            self._worker.terminate()
            self._worker.join(timeout=2.0)
        self._conn.close()
