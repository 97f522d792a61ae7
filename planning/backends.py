"""Where self-play episodes and evaluation missions run: worker processes on this machine, or Ray tasks.

An :class:`Executor` maps a worker function over plain-data payloads and yields the results **in payload
order**, whatever order they finish in; every payload carries its own seeds, so the results, and what is built
from them, do not depend on the backend or on the number of workers.

- ``local`` (the default, no extra dependency): ``workers`` spawned processes (``multiprocessing``), or the
  calling process itself for one worker.
- ``ray``: one Ray task per payload (``pip install -e '.[ray]'``). ``address`` ``None`` starts a private Ray
  instance of ``workers`` CPUs (default: all of this machine's); ``"auto"`` or ``HOST:PORT`` joins a running
  cluster (``ray start --head``), where ``workers`` caps the tasks in flight (default: the cluster's CPUs). The
  data every task of one call shares (the network weights) goes to the object store once per call
  (``ray.put``), not once per task. A task whose worker process or node dies is rerun (``max_retries``), which
  gives the same result, since its seeds are in its payload.
"""

from __future__ import annotations

import logging
import multiprocessing
import signal
import threading
from collections.abc import Callable, Iterator, Sequence
from typing import Any, Literal, Protocol

Backend = Literal["local", "ray"]
BACKENDS: tuple[str, ...] = ("local", "ray")
MAX_RETRIES = 3
"""Reruns of a Ray task whose worker died (Ray's own default for tasks, stated here on purpose)."""

Payload = dict[str, Any]
WorkerFn = Callable[[Payload], Any]


class BackendError(ValueError):
    """A one-line user error: unknown backend, Ray missing, a bad address or worker count."""


class Executor(Protocol):
    backend: str
    workers: int
    """How many payloads run at once."""

    def map(self, fn: WorkerFn, payloads: Sequence[Payload], shared: Payload | None = None) -> Iterator[Any]:
        """``fn({**payload, **shared})`` for every payload, yielded in payload order."""
        ...

    def close(self, abort: bool = False) -> None:
        """Release the workers (``abort``: stop them without waiting for running work)."""
        ...


class LocalExecutor:
    """``workers`` spawned processes, or this process for one worker (see the module docstring)."""

    backend = "local"

    def __init__(self, workers: int = 1) -> None:
        if workers < 1:
            raise BackendError(f"--workers must be ≥ 1, got {workers}")
        self.workers = workers
        self._pool = multiprocessing.get_context("spawn").Pool(workers) if workers > 1 else None

    def map(self, fn: WorkerFn, payloads: Sequence[Payload], shared: Payload | None = None) -> Iterator[Any]:
        merged = [{**p, **(shared or {})} for p in payloads]
        return self._pool.imap(fn, merged) if self._pool is not None else map(fn, merged)

    def close(self, abort: bool = False) -> None:
        if self._pool is None:
            return
        if abort:
            self._pool.terminate()
        else:
            self._pool.close()
        self._pool.join()
        self._pool = None


def _call(fn: WorkerFn, payload: Payload, shared: Payload | None) -> Any:
    """What a Ray task runs (``shared`` arrives resolved from its object reference)."""
    return fn({**payload, **(shared or {})})


def import_ray() -> Any:
    """The ``ray`` module, or a one-line :class:`BackendError` telling how to install it."""
    try:
        import ray
    except ImportError:
        raise BackendError("--backend ray needs Ray, which is not installed; install the extra: "
                           "pip install -e '.[ray]'") from None
    return ray


class RayExecutor:
    """Ray tasks (see the module docstring)."""

    backend = "ray"

    def __init__(self, address: str | None = None, workers: int | None = None,
                 max_retries: int = MAX_RETRIES) -> None:
        if workers is not None and workers < 1:
            raise BackendError(f"--workers must be ≥ 1, got {workers}")
        ray = import_ray()
        self._ray = ray
        self._owned = False
        if not ray.is_initialized():
            # ray.init installs a SIGTERM handler that kills the driver on the spot; keep the caller's (the CLI
            # unwinds, stops the workers and tells how to --resume).
            previous = signal.getsignal(signal.SIGTERM) if threading.current_thread() is threading.main_thread() \
                else None
            try:
                ray.init(address=address, num_cpus=workers if address is None else None, include_dashboard=False,
                         logging_level=logging.WARNING)
            except (ConnectionError, ValueError, RuntimeError) as exc:
                first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
                raise BackendError(f"--address {address}: cannot connect to a Ray cluster ({first})") from None
            finally:
                if previous is not None:
                    signal.signal(signal.SIGTERM, previous)
            self._owned = True
        cpus = int(ray.cluster_resources().get("CPU", 1))
        self.workers = workers if workers is not None else max(1, cpus)
        self._task = ray.remote(num_cpus=1, max_retries=max_retries, retry_exceptions=False)(_call)
        self._pending: list[Any] = []

    def map(self, fn: WorkerFn, payloads: Sequence[Payload], shared: Payload | None = None) -> Iterator[Any]:
        ray = self._ray
        shared_ref = ray.put(shared) if shared else None
        task = self._task.options(name=getattr(fn, "__name__", "task"))
        results: dict[int, Any] = {}
        index_of: dict[Any, int] = {}
        submitted = 0
        for want in range(len(payloads)):
            while want not in results:
                while submitted < len(payloads) and len(index_of) < self.workers:
                    ref = task.remote(fn, payloads[submitted], shared_ref)
                    index_of[ref] = submitted
                    self._pending.append(ref)
                    submitted += 1
                done, _ = ray.wait(list(index_of), num_returns=1)
                for ref in done:
                    results[index_of.pop(ref)] = ray.get(ref)
                    self._pending.remove(ref)
            yield results.pop(want)

    def close(self, abort: bool = False) -> None:
        if abort:
            for ref in self._pending:
                self._ray.cancel(ref, force=True)
        self._pending = []
        if self._owned and self._ray.is_initialized():
            self._ray.shutdown()
            self._owned = False


def make_executor(backend: str, workers: int | None = None, address: str | None = None) -> Executor:
    """The executor of ``backend`` (``local``: ``workers`` default 1)."""
    if backend not in BACKENDS:
        raise BackendError(f"--backend must be one of {', '.join(BACKENDS)}, got {backend!r}")
    if backend == "local":
        if address is not None:
            raise BackendError(f"--address {address} needs --backend ray")
        return LocalExecutor(1 if workers is None else workers)
    return RayExecutor(address, workers)
