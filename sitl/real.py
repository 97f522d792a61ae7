"""The real autopilots, simulated: start and stop ArduCopter SITL and PX4 SITL (SIH) from their start scripts.

The built-in stand-in (:mod:`sitl.sim`) is checked against these. A start script is the one shipped beside the
firmware (``../shared/ardupilot/start-sitl``, ``../shared/px4/start-sitl``; the environment variables
``ARDUPILOT_SITL`` and ``PX4_SITL`` name them in the conformance suite and CI). What each instance offers:

- ArduCopter instance N: SERIAL0 on ``tcp:127.0.0.1:5760+10N`` (the companion) and SERIAL1 on ``5762+10N`` (a
  ground-station operator); one client each.
- PX4 instance N (system id N+1): the onboard link sends to UDP 14540+N (the companion listens there,
  ``udpin:``), the GCS link of every instance sends to 14550 (the operator listens there).

PX4's ``bin/`` holds one alias per module (``px4-param``, ``px4-commander``, ...) that must be a link to
``bin/px4``; a copy of the tree that turned those links into small text files naming ``px4`` (as a copy without
symlinks does) makes every startup command fail with "Permission denied". :func:`start_px4` puts real links in
the run folder's ``rc/``, which the start script puts first on ``PATH``.
"""

from __future__ import annotations

import os
import re
import subprocess
from dataclasses import dataclass
from pathlib import Path


@dataclass(frozen=True)
class RealAutopilot:
    """One running instance."""

    flavour: str
    """``ardupilot`` or ``px4``."""
    script: Path
    instance: int
    run_dir: Path
    speedup: float
    connection: str
    """The companion's pymavlink connection string."""
    operator: str
    """A ground-station operator's connection string."""
    system_id: int

    def stop(self) -> None:
        subprocess.run([str(self.script), "--stop", str(self.instance), "--dir", str(self.run_dir)],
                       capture_output=True, timeout=60, check=False)


def _run(cmd: list[str]) -> str:
    done = subprocess.run(cmd, capture_output=True, text=True, timeout=60, check=False)
    if done.returncode != 0:
        raise RuntimeError(f"{' '.join(cmd)}: exit {done.returncode}: {(done.stderr or done.stdout).strip()}")
    return done.stdout


def start_ardupilot(script: str | Path, instance: int, run_dir: Path, speedup: float = 10.0,
                    params: list[Path] | None = None) -> RealAutopilot:
    """ArduCopter SITL instance ``instance`` at ``speedup``; ``params`` are extra defaults files."""
    script = Path(script).resolve()
    run_dir.mkdir(parents=True, exist_ok=True)
    cmd = [str(script), str(instance), "--speedup", f"{speedup:g}", "--dir", str(run_dir)]
    for p in params or []:
        cmd += ["--params", str(p)]
    _run(cmd)
    port = 5760 + 10 * instance
    return RealAutopilot("ardupilot", script, instance, run_dir, speedup, f"tcp:127.0.0.1:{port}",
                         f"tcp:127.0.0.1:{port + 2}", 1)


def _repair_px4_aliases(script: Path, rc_dir: Path) -> int:
    """Links ``rc_dir/px4-NAME`` → ``bin/px4`` for every alias in ``bin`` that is not a working link."""
    bin_dir = script.parent / "bin"
    px4 = bin_dir / "px4"
    made = 0
    rc_dir.mkdir(parents=True, exist_ok=True)
    for alias in bin_dir.glob("px4-*"):
        if alias.is_symlink() or os.access(alias, os.X_OK) or alias.stat().st_size > 64:
            continue
        if alias.read_text(errors="replace").strip() != "px4":
            continue
        link = rc_dir / alias.name
        if link.is_symlink() or link.exists():
            link.unlink()
        link.symlink_to(px4)
        made += 1
    return made


def start_px4(script: str | Path, instance: int, run_dir: Path, speedup: float = 4.0,
              params: dict[str, str] | None = None) -> RealAutopilot:
    """PX4 SITL (SIH quadrotor) instance ``instance`` at ``speedup``, with the camera trigger on (TRIG_MODE 4)
    unless ``params`` says otherwise."""
    script = Path(script).resolve()
    run_dir.mkdir(parents=True, exist_ok=True)
    _repair_px4_aliases(script, run_dir / str(instance) / "rc")
    cmd = [str(script), str(instance), "--speed", f"{speedup:g}", "--dir", str(run_dir)]
    for k, v in {"TRIG_MODE": "4", **(params or {})}.items():
        cmd += ["--param", f"{k}={v}"]
    out = _run(cmd)
    if not re.search(r"onboard udpin:", out):
        raise RuntimeError(f"{script}: unexpected start-up output: {out.strip()}")
    return RealAutopilot("px4", script, instance, run_dir, speedup, f"udpin:127.0.0.1:{14540 + instance}",
                         "udpin:127.0.0.1:14550", instance + 1)


def start(flavour: str, script: str | Path, instance: int, run_dir: Path, speedup: float) -> RealAutopilot:
    if flavour == "ardupilot":
        return start_ardupilot(script, instance, run_dir, speedup)
    if flavour == "px4":
        return start_px4(script, instance, run_dir, speedup)
    raise ValueError(f"sitl: no real autopilot named {flavour!r}; accepted: ardupilot, px4")
