"""Self-play on Ray gives the model file of the local backend, byte for byte, also when a worker is killed.

Runs on a private Ray instance of two CPUs (``ray.init(num_cpus=2)``); skipped when Ray is not installed
(``pip install -e '.[ray]'``).
"""

from __future__ import annotations

import hashlib
import os
import signal
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

from planning.alphazero.loop import train
from planning.alphazero.train import TrainConfig
from planning.config import replace_from_mapping

ray = pytest.importorskip("ray", reason="Ray is not installed (the ray extra: pip install -e '.[ray]')")

pytestmark = pytest.mark.slow  # a Ray instance takes 10–25 s to start on the shared 2-core machine

TINY = {"episodes": 4, "simulations": 3, "leaf_batch": 2, "engine": "torch",
        "network": {"channels": 8, "blocks": 2, "pooled_channels": 4, "head_channels": 4},
        "episode": {"max_steps": 6}}


@pytest.fixture(scope="module")
def two_cpus() -> Iterator[None]:
    ray.init(num_cpus=2, include_dashboard=False)
    yield
    ray.shutdown()


def _sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def _train(out: Path, backend: str, workers: int, iterations: int = 2) -> str:
    config = replace_from_mapping(TrainConfig(), {**TINY, "workers": workers}, path="train")
    assert train(out, "ablation", config, iterations, "test", backend=backend, workers=workers, progress=False,
                 log=lambda _line: None) == iterations
    return _sha256(out / "model.pt")


def test_ray_gives_the_model_file_of_the_local_backend(two_cpus: None, tmp_path: Path) -> None:
    local = _train(tmp_path / "local", "local", workers=1)
    on_ray = _train(tmp_path / "ray", "ray", workers=2)
    assert on_ray == local
    assert (tmp_path / "ray" / "timing" / "iter_0001.json").read_text().count('"backend": "ray"') == 1


def _ray_workers_running(name: str) -> list[int]:
    """Process ids, among this process's descendants, of Ray workers running task ``name`` now."""
    parent: dict[int, int] = {}
    title: dict[int, str] = {}
    for entry in os.listdir("/proc"):
        if not entry.isdigit():
            continue
        try:
            stat = Path(f"/proc/{entry}/stat").read_text()
            cmdline = Path(f"/proc/{entry}/cmdline").read_bytes()
        except OSError:
            continue
        parent[int(entry)] = int(stat.rsplit(")", 1)[1].split()[1])
        title[int(entry)] = cmdline.split(b"\0")[0].decode(errors="replace")

    def ours(pid: int) -> bool:
        while pid > 1:
            pid = parent.get(pid, 0)
            if pid == os.getpid():
                return True
        return False

    return [pid for pid, t in title.items() if t.startswith(f"ray::{name}") and ours(pid)]


def test_a_worker_killed_mid_iteration_has_its_episodes_rerun(two_cpus: None, tmp_path: Path) -> None:
    reference = _train(tmp_path / "local", "local", workers=1)
    killed: list[int] = []
    stop = threading.Event()

    def kill_one() -> None:
        while not stop.is_set() and not killed:
            for pid in _ray_workers_running("generate_episodes"):
                os.kill(pid, signal.SIGKILL)
                killed.append(pid)
                print(f"kill -9 {pid}: a Ray worker in the middle of generate_episodes")
                break
            time.sleep(0.005)

    killer = threading.Thread(target=kill_one, daemon=True)
    killer.start()
    try:
        on_ray = _train(tmp_path / "ray", "ray", workers=2)
    finally:
        stop.set()
        killer.join()
    assert killed, "no Ray worker was seen running an episode"
    with pytest.raises(ProcessLookupError):
        os.kill(killed[0], 0)  # the worker really died
    assert on_ray == reference
    print(f"iteration completed; model.pt SHA-256 {on_ray} (local, no kill: {reference})")


def test_evaluation_missions_on_ray_are_the_local_ones(two_cpus: None) -> None:
    from planning.backends import RayExecutor
    from planning.evaluation import EvaluationSettings, compare
    from planning.planner import make_planner
    from planning.problem import PlanningProblem

    problem = PlanningProblem.from_preset("ablation")
    planners = [make_planner(n, problem) for n in ("random", "greedy")]
    settings = EvaluationSettings(charge_planning_time=False)
    here = compare(problem, planners, 5, 2, settings, time.perf_counter)
    executor = RayExecutor(workers=2)
    try:
        there = compare(problem, planners, 5, 2, settings, time.perf_counter, executor=executor)
    finally:
        executor.close()
    assert ray.is_initialized()  # an executor leaves a Ray instance it did not start running
    assert [(m.planner, m.repetition) for m in there.missions] == [(m.planner, m.repetition) for m in here.missions]
    for a, b in zip(here.missions, there.missions, strict=True):
        assert [(s.position_m, s.metrics) for s in a.steps] == [(s.position_m, s.metrics) for s in b.steps]
