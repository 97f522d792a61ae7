"""What the status page costs the MAVLink loop: loop-pass p99 with 5 clients at 2 Hz against none, and RSS added.

Each pair flies the same dry-run mission twice, in fresh processes (``companion --sitl``'s ``build``/``fly``:
built-in SITL at ``--speedup``, greedy planner in its worker process, frames sensing, budget 150 s):

- **off**: no status server (``status.listen: null``);
- **on**: the server on 127.0.0.1, and a separate client process with ``--clients`` threads, each fetching
  ``/api/state`` and ``/api/map.png`` (new connection each, as a polling phone does) ``--hz`` times a second.
  The clients are on and off in alternating windows of ``--window-s``; every loop pass is tagged with whether
  the clients were on, so *5 clients* and *none* are measured side by side in the same mission.

A loop pass is one ``Service.step`` (read what arrived, waiting up to 5 ms in ``select``, then timers, the state
machine, transfers, the planner, captures and the status snapshot), timed around the call; *work* is the pass
minus its ``Link.poll`` (the wait). Memory: the mission process's peak RSS (``ru_maxrss``; the planner worker and
the clients are other processes) and, with the server, its server process's private memory (``Private_Clean`` +
``Private_Dirty`` in ``/proc/PID/smaps_rollup``: what it adds to the machine; the interpreter's code it shares
with the mission is not counted twice) and its peak RSS (``VmHWM``, shared pages included), read when the
mission is done; and the CPU the page used, in the mission process's ``status-*`` threads (``/proc/self/task``)
and in the server process. What the page adds: ``on`` − ``off`` of the mission process's peak, plus the server process's
private memory.

The p99 of a pass on this shared 2-core machine is set by the scheduler as much as by the loop, and moves by
tens of percent between identical missions; so the figures are pooled over all missions of a run (every pass
with no client against every pass with 5, windows interleaved), with the median of the per-mission ratios
beside them. The clients run at the lowest CPU priority (``nice 19``): they stand in for phones, which in the
field bring no load to the companion's cores.

Run: ``python benchmarks/status_page.py [--pairs 4] [--clients 5] [--hz 2] [--window-s 0.5] [--speedup 10]
[--json FILE]``. Prints one line per mission, then the pooled figures.
"""

from __future__ import annotations

import argparse
import json
import math
import multiprocessing
import os
import platform
import resource
import socket
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any
from urllib.parse import urlsplit

# As benchmarks/_common.py does, inline (see benchmarks/lossy_link.py): the planner's worker and the client
# process re-run this file on start-up with the parent's sys.path, where ``import _common`` would not resolve.
for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ[_var] = "1"
_here = Path(__file__).resolve().parent
sys.path[:] = [p for p in sys.path if Path(p or ".").resolve() != _here]
sys.path.insert(0, str(_here.parent))


def _p(values: list[float], q: float) -> float:
    """The ``q`` quantile (nearest rank) of ``values``."""
    ordered = sorted(values)
    return ordered[min(len(ordered) - 1, max(0, math.ceil(q * len(ordered)) - 1))] if ordered else math.nan


def _fetch(host: str, port: int, path: str) -> int:
    """One ``GET`` on a new connection, read to the end; its HTTP status. Raw sockets: the clients run on this
    machine's cores here (on a phone in the field), so each request should cost as little of them as it can."""
    with socket.create_connection((host, port), timeout=5) as s:
        s.sendall(f"GET /{path} HTTP/1.0\r\nHost: {host}\r\n\r\n".encode())
        head = s.recv(65536)
        while s.recv(65536):
            pass
    return int(head[9:12])


def _clients(url: str, on: Any, stop: Any, clients: int, hz: float, ok: Any, failed: Any) -> None:
    """The client process: ``clients`` pollers, each ``GET /api/state`` and ``GET /api/map.png`` ``hz`` times a
    second while ``on`` is set; the counts are written once all have stopped (no lock shared across processes
    that a thread could die holding)."""
    os.nice(19 - os.nice(0))  # phones elsewhere, in the field: this machine's cores go to the companion first
    address = urlsplit(url)
    host, port = address.hostname or "127.0.0.1", address.port or 80
    counts = [[0, 0] for _ in range(clients)]

    def poller(i: int) -> None:
        time.sleep(i / (clients * hz))
        next_s = time.monotonic()
        while not stop.is_set():
            if not on.is_set():
                on.wait(0.1)
                next_s = time.monotonic()
                continue
            for path in ("api/state", "api/map.png"):
                try:
                    good = _fetch(host, port, path) == 200
                except OSError:
                    good = False
                counts[i][0 if good else 1] += 1
            next_s += 1.0 / hz
            time.sleep(max(0.0, next_s - time.monotonic()))

    threads = [threading.Thread(target=poller, args=(i,)) for i in range(clients)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    ok.value, failed.value = sum(c[0] for c in counts), sum(c[1] for c in counts)


def _process_mb(pid: int) -> dict[str, float]:
    """Process ``pid``'s private memory (``smaps_rollup``) and peak RSS (``VmHWM``), MB."""
    fields = {}
    for path in (f"/proc/{pid}/smaps_rollup", f"/proc/{pid}/status"):
        for line in Path(path).read_text().splitlines():
            key, _, value = line.partition(":")
            if value.strip().endswith("kB"):
                fields[key] = float(value.split()[0]) / 1024
    return {"private_mb": fields["Private_Clean"] + fields["Private_Dirty"], "peak_rss_mb": fields["VmHWM"]}


def _cpu_s(stat: str) -> float:
    """User + system CPU seconds from a ``/proc/.../stat`` line."""
    fields = stat.rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def _page_cpu_s(server: Any) -> tuple[float, float]:
    """CPU seconds the page has used so far: in the mission process (its ``status-*`` threads: the old server's
    request and event threads, or the publisher thread that renders and sends), and in its server process (none
    when the server runs in the mission process)."""
    mine = sum(_cpu_s(Path(f"/proc/self/task/{t.native_id}/stat").read_text()) for t in threading.enumerate()
               if t.name.startswith("status-") and t.native_id is not None)
    pid = getattr(server, "pid", None)
    return mine, _cpu_s(Path(f"/proc/{pid}/stat").read_text()) if pid is not None else 0.0


def child(mode: str, seed: int, speedup: float, clients: int, hz: float, window_s: float,
          sensing: str) -> dict[str, Any]:
    """One mission in this process; its pass times by window, its peak RSS."""
    from companion.commands.dryrun import build, fly
    from companion.link import Link
    from companion.service import Service
    from companion.status.server import StatusServer

    passes: list[tuple[float, float, bool, bool]] = []
    polled = [0.0]
    clients_on = [False]
    step, poll = Service.step, Link.poll

    def timed_poll(self: Link, timeout_s: float) -> list[Any]:
        t0 = time.perf_counter()
        try:
            return poll(self, timeout_s)
        finally:
            polled[0] += time.perf_counter() - t0

    def timed_step(self: Service, timeout_s: float) -> None:
        tag = clients_on[0]
        polled[0] = 0.0
        fused = self.record.measurements
        t0 = time.perf_counter()
        step(self, timeout_s)
        dt = time.perf_counter() - t0
        passes.append((dt, dt - polled[0], tag, self.record.measurements != fused))

    servers: list[StatusServer] = []
    server_init = StatusServer.__init__

    def recorded_init(self: StatusServer, *args: Any, **kwargs: Any) -> None:
        server_init(self, *args, **kwargs)
        servers.append(self)

    Link.poll = timed_poll  # type: ignore[method-assign]
    Service.step = timed_step  # type: ignore[method-assign]
    StatusServer.__init__ = recorded_init  # type: ignore[method-assign]
    server_mb = {"private_mb": 0.0, "peak_rss_mb": 0.0}
    page_cpu = [0.0, 0.0]
    ctx = multiprocessing.get_context("spawn")
    on, stop = ctx.Event(), ctx.Event()
    ok, failed = ctx.RawValue("i", 0), ctx.RawValue("i", 0)
    procs: list[Any] = []

    def toggle() -> None:
        while not stop.is_set():
            stop.wait(window_s)
            clients_on[0] = not clients_on[0]
            (on.set if clients_on[0] else on.clear)()

    def during(service: Service, sim: Any, operator: Any) -> None:
        if service.state == "done":
            stop.set()  # the clients stop before the server closes (a refused connection then is no failure)
            if servers and not page_cpu[0]:
                page_cpu[:] = _page_cpu_s(servers[0])
                if hasattr(servers[0], "pid"):  # a server process (not the old in-process server)
                    server_mb.update(_process_mb(servers[0].pid))
        elif mode == "on" and not procs and service.status_page.latest is not None:
            procs.append(ctx.Process(target=_clients, args=(service.status_page.url, on, stop, clients, hz, ok,
                                                            failed), daemon=True))
            procs[0].start()
            threading.Thread(target=toggle, daemon=True).start()

    log_dir = Path(tempfile.mkdtemp(prefix="status-bench-"))
    status = {"listen": "127.0.0.1:0"} if mode == "on" else {"listen": None}
    sitl_config, config = build("ardupilot", "benchmark", "greedy", speedup, seed, None, sensing, log_dir, [],
                                {"status": status})
    summary, _ = fly(sitl_config, config, during=during)
    stop.set()
    for p in procs:
        p.join(timeout=30)
    result: dict[str, Any] = {"mode": mode, "seed": seed, "state": summary["state"],
                              "measurements": summary["measurements"], "passes": len(passes),
                              "maxrss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
                              "server_private_mb": server_mb["private_mb"],
                              "server_peak_rss_mb": server_mb["peak_rss_mb"],
                              "page_cpu_s_mission": page_cpu[0], "page_cpu_s_server": page_cpu[1],
                              "requests_ok": ok.value, "requests_failed": failed.value}
    for tag, name in ((False, "none"), (True, "clients")):
        result[name] = {"pass_ms": [round(p[0] * 1e3, 3) for p in passes if p[2] == tag],
                        "work_ms": [round(p[1] * 1e3, 3) for p in passes if p[2] == tag],
                        "fusion_ms": [round(p[0] * 1e3, 3) for p in passes if p[2] == tag and p[3]],
                        "other_ms": [round(p[0] * 1e3, 3) for p in passes if p[2] == tag and not p[3]]}
    return result


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--pairs", type=int, default=4)
    parser.add_argument("--clients", type=int, default=5)
    parser.add_argument("--hz", type=float, default=2.0)
    parser.add_argument("--window-s", type=float, default=0.5)
    parser.add_argument("--speedup", type=float, default=10.0)
    parser.add_argument("--sensing", choices=("frames", "simulated"), default="frames",
                        help="frames (default: the SITL camera's images, as the example config) or simulated")
    parser.add_argument("--nice", type=int, default=0,
                        help="the missions' CPU priority (e.g. -10 on a machine shared with other work; root only)")
    parser.add_argument("--json", help="also write the figures here")
    parser.add_argument("--child", choices=("on", "off"), help=argparse.SUPPRESS)
    parser.add_argument("--seed", type=int, default=0, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.child is not None:
        os.nice(args.nice)  # the mission, its SITL and planner worker; the clients drop to 19 themselves
        print(json.dumps(child(args.child, args.seed, args.speedup, args.clients, args.hz, args.window_s,
                               args.sensing)))
        return 0
    runs = []
    print(f"{'pair':>4} {'mode':>4} {'passes':>6} {'p99 none':>9} {'p99 clients':>11} {'ratio':>6} "
          f"{'work p99 none':>13} {'work p99 cl':>11} {'req ok/failed':>13} {'RSS MB':>7} {'server MB':>9}")
    for pair in range(args.pairs):
        for mode in (("off", "on") if pair % 2 == 0 else ("on", "off")):
            out = subprocess.run([sys.executable, __file__, "--child", mode, "--seed", str(pair), "--speedup",
                                  str(args.speedup), "--clients", str(args.clients), "--hz", str(args.hz),
                                  "--window-s", str(args.window_s), "--sensing", args.sensing, "--nice",
                                  str(args.nice)],
                                 capture_output=True, text=True, timeout=600)
            if out.returncode != 0:
                print(out.stderr, file=sys.stderr)
                return 1
            r = json.loads(out.stdout.strip().splitlines()[-1])
            r["pair"] = pair
            runs.append(r)
            none, cl = r["none"], r["clients"]
            ratio = _p(cl["pass_ms"], 0.99) / _p(none["pass_ms"], 0.99)
            print(f"{pair:>4} {mode:>4} {len(none['pass_ms']) + len(cl['pass_ms']):>6} "
                  f"{_p(none['pass_ms'], 0.99):>9.2f} {_p(cl['pass_ms'], 0.99):>11.2f} {ratio:>6.3f} "
                  f"{_p(none['work_ms'], 0.99):>13.2f} {_p(cl['work_ms'], 0.99):>11.2f} "
                  f"{r['requests_ok']:>6}/{r['requests_failed']:<6} {r['maxrss_mb']:>7.1f} "
                  f"{r['server_private_mb']:>9.1f}")

    def pooled(mode: str, tag: str, key: str) -> list[float]:
        return [v for r in runs if r["mode"] == mode for v in r[tag][key]]

    on = [r for r in runs if r["mode"] == "on"]
    off = {r["pair"]: r for r in runs if r["mode"] == "off"}
    figures = {
        "passes_none": len(pooled("on", "none", "pass_ms")), "passes_clients": len(pooled("on", "clients", "pass_ms")),
        "pass_p50_ms_none": _p(pooled("on", "none", "pass_ms"), 0.5),
        "pass_p50_ms_clients": _p(pooled("on", "clients", "pass_ms"), 0.5),
        "pass_p99_ms_none": _p(pooled("on", "none", "pass_ms"), 0.99),
        "pass_p99_ms_clients": _p(pooled("on", "clients", "pass_ms"), 0.99),
        "work_p99_ms_none": _p(pooled("on", "none", "work_ms"), 0.99),
        "work_p99_ms_clients": _p(pooled("on", "clients", "work_ms"), 0.99),
        "pass_p99_ms_no_server": _p(pooled("off", "none", "pass_ms"), 0.99),
        "other_p99_ms_none": _p(pooled("on", "none", "other_ms"), 0.99),
        "other_p99_ms_clients": _p(pooled("on", "clients", "other_ms"), 0.99),
        "fusion_p50_ms_none": _p(pooled("on", "none", "fusion_ms"), 0.5),
        "fusion_p50_ms_clients": _p(pooled("on", "clients", "fusion_ms"), 0.5),
        "fusions_none": len(pooled("on", "none", "fusion_ms")),
        "fusions_clients": len(pooled("on", "clients", "fusion_ms")),
        "median_run_ratio": statistics.median(_p(r["clients"]["pass_ms"], 0.99) / _p(r["none"]["pass_ms"], 0.99)
                                              for r in on),
        "rss_mb_no_server": statistics.median(r["maxrss_mb"] for r in off.values()),
        "rss_mb_server_5_clients": statistics.median(r["maxrss_mb"] for r in on),
        "page_cpu_s_mission": statistics.median(r["page_cpu_s_mission"] for r in on),
        "page_cpu_s_server": statistics.median(r["page_cpu_s_server"] for r in on),
        "server_private_mb": statistics.median(r["server_private_mb"] for r in on),
        "server_peak_rss_mb": statistics.median(r["server_peak_rss_mb"] for r in on),
        "mission_rss_added_mb": statistics.median(r["maxrss_mb"] - off[r["pair"]]["maxrss_mb"] for r in on),
        "rss_added_mb": statistics.median(r["maxrss_mb"] - off[r["pair"]]["maxrss_mb"] + r["server_private_mb"]
                                          for r in on),
        "requests_ok": sum(r["requests_ok"] for r in on), "requests_failed": sum(r["requests_failed"] for r in on),
    }
    figures["pass_p99_ratio"] = figures["pass_p99_ms_clients"] / figures["pass_p99_ms_none"]
    figures["work_p99_ratio"] = figures["work_p99_ms_clients"] / figures["work_p99_ms_none"]
    f = figures
    print(f"pooled over {args.pairs} missions with the server ({f['passes_none']} passes with no client, "
          f"{f['passes_clients']} with {args.clients} at {args.hz:g} Hz):")
    print(f"  loop pass p99 {f['pass_p99_ms_none']:.2f} ms with no client, {f['pass_p99_ms_clients']:.2f} ms with "
          f"{args.clients} clients: ratio {f['pass_p99_ratio']:.3f} (median of the per-mission ratios "
          f"{f['median_run_ratio']:.3f}); work only {f['work_p99_ms_none']:.2f} → {f['work_p99_ms_clients']:.2f} ms, "
          f"ratio {f['work_p99_ratio']:.3f}; p50 {f['pass_p50_ms_none']:.2f} → {f['pass_p50_ms_clients']:.2f} ms")
    print(f"  passes without an image fused: p99 {f['other_p99_ms_none']:.2f} → {f['other_p99_ms_clients']:.2f} ms "
          f"(ratio {f['other_p99_ms_clients'] / f['other_p99_ms_none']:.3f}); passes that fused one: median "
          f"{f['fusion_p50_ms_none']:.2f} → {f['fusion_p50_ms_clients']:.2f} ms ({f['fusions_none']} and "
          f"{f['fusions_clients']} of them)")
    print(f"  without the server at all: loop pass p99 {f['pass_p99_ms_no_server']:.2f} ms")
    print(f"  peak RSS of the mission process {f['rss_mb_no_server']:.1f} MB without the server, "
          f"{f['rss_mb_server_5_clients']:.1f} MB with it and {args.clients} clients "
          f"({f['mission_rss_added_mb']:+.1f} MB); the server process {f['server_private_mb']:.1f} MB private "
          f"(peak RSS {f['server_peak_rss_mb']:.1f} MB, shared pages included): {f['rss_added_mb']:.1f} MB added "
          f"(median of pairs)")
    print(f"  CPU the page used per mission: {f['page_cpu_s_mission']:.2f} s in the mission process (its status "
          f"threads), {f['page_cpu_s_server']:.2f} s in the server process (median of missions)")
    print(f"  requests answered {f['requests_ok']}, failed {f['requests_failed']}")
    if args.json:
        Path(args.json).write_text(json.dumps({"machine": platform.processor() or platform.machine(),
                                               "args": vars(args), "figures": figures}, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
