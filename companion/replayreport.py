"""The field report of a replayed mission: PNG figures, ``report.json`` and a phone-sized ``report.md``.

Figures (matplotlib ``Figure`` objects without pyplot, saved at a width that reads on a phone):

- ``map.png``: final map mean and standard deviation ``√P_ii`` (and the ground truth when logged), the ROI
  ``μ_i + β P_ii ≥ μ_th`` outlined (solid) and, with a ground truth, the evaluation ROI ``x_i ≥ μ_th`` (dashed);
- ``path.png``: the flown path through the measurement positions, altitude by colour, over the final mean and
  (when logged) over the ground truth; planned waypoints that were never measured are grey crosses;
- ``metrics.png``: ROI uncertainty (and ROI RMSE with a ground truth) after each image over mission time;
- ``replanning.png``: wall-clock of every replanning call, with its median and 95th percentile;
- ``budget.png``: the budget left when each plan was made over mission time, the images and hover waits.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import numpy as np
from matplotlib.axes import Axes
from matplotlib.figure import Figure
from matplotlib.lines import Line2D
from matplotlib.ticker import ScalarFormatter

from companion.replay import SUMMARY_KEYS, Replay, mission_start, percentile_ms, summary, summary_mismatch
from companion.state import is_replan
from mapping.grid import FloatArray

FIGURES = ("map.png", "path.png", "metrics.png", "replanning.png", "budget.png")
_DPI = 110


def _image(ax: Axes, rebuilt: Replay, values: FloatArray, title: str, cmap: str, vmin: float, vmax: float) -> Any:
    g = rebuilt.problem.grid
    im = ax.imshow(values.reshape(g.rows, g.cols), origin="lower", extent=(0.0, g.width_m, 0.0, g.height_m),
                   cmap=cmap, vmin=vmin, vmax=vmax)
    ax.set_title(title)
    ax.set_xlabel("x east [m]")
    ax.set_ylabel("y north [m]")
    return im


def _outline(ax: Axes, rebuilt: Replay, values: FloatArray, colour: str, style: str) -> None:
    g = rebuilt.problem.grid
    field = values.reshape(g.rows, g.cols)
    if field.min() < rebuilt.problem.config.roi_threshold <= field.max():
        xs = (np.arange(g.cols) + 0.5) * g.resolution_m
        ys = (np.arange(g.rows) + 0.5) * g.resolution_m
        ax.contour(xs, ys, field, levels=[rebuilt.problem.config.roi_threshold], colors=colour, linewidths=1.6,
                   linestyles=style)


def _roi_outlines(ax: Axes, rebuilt: Replay, colour: str = "white") -> list[Line2D]:
    c = rebuilt.problem.config
    belief = rebuilt.final
    _outline(ax, rebuilt, belief.mean + c.roi_beta * belief.variance, colour, "solid")
    handles = [Line2D([], [], color="0.3", ls="-", label=f"map ROI (μ ≥ {c.roi_threshold:g})")]
    if rebuilt.truth is not None:
        _outline(ax, rebuilt, rebuilt.truth, colour, "dashed")
        handles.append(Line2D([], [], color="0.3", ls="--", label=f"true ROI (truth ≥ {c.roi_threshold:g})"))
    return handles


def map_figure(rebuilt: Replay) -> Figure:
    """Final mean, standard deviation (and ground truth) with the ROI outlined."""
    panels = 3 if rebuilt.truth is not None else 2
    fig = Figure(figsize=(4.2 * panels, 4.4), layout="constrained")
    axes = fig.subplots(1, panels)
    belief = rebuilt.final
    im = _image(axes[0], rebuilt, belief.mean, "final map mean", "YlGn", 0.0, 1.0)
    fig.colorbar(im, ax=axes[0], shrink=0.8)
    std = np.sqrt(np.maximum(belief.variance, 0.0))
    top = float(np.sqrt(rebuilt.prior.variance.max()))
    im = _image(axes[1], rebuilt, std, "uncertainty (std dev)", "magma", 0.0, top)
    fig.colorbar(im, ax=axes[1], shrink=0.8)
    if rebuilt.truth is not None:
        im = _image(axes[2], rebuilt, rebuilt.truth, "ground truth", "YlGn", 0.0, 1.0)
        fig.colorbar(im, ax=axes[2], shrink=0.8)
    handles: list[Line2D] = []
    for k, ax in enumerate(axes):
        handles = _roi_outlines(ax, rebuilt, "white" if k != 1 else "cyan")
    fig.legend(handles=handles, loc="outside lower center", ncol=len(handles), frameon=False)
    return fig


def _path(ax: Axes, rebuilt: Replay, vmin: float, vmax: float) -> Any:
    poses = np.array([s.pose_m for s in rebuilt.steps[1:] if s.pose_m is not None]).reshape(-1, 3)
    start = mission_start(rebuilt.log)
    line = poses if start is None else np.vstack([np.asarray(start)[None, :], poses])
    ax.plot(line[:, 0], line[:, 1], color="k", lw=1.2, alpha=0.75)
    sc = ax.scatter(poses[:, 0], poses[:, 1], c=poses[:, 2], cmap="cool", vmin=vmin, vmax=vmax, s=46,
                    edgecolors="k", linewidths=0.6, zorder=3)
    planned = np.array([p["chosen_m"] for p in rebuilt.log.of_kind("plan") if p.get("chosen_m") is not None])
    measured = {int(r["index"]) for r in rebuilt.log.of_kind("measurement")}
    missed = [p for i, p in enumerate(planned) if i not in measured]
    if missed:
        m = np.array(missed)
        ax.scatter(m[:, 0], m[:, 1], marker="x", s=50, color="0.35", zorder=3)
    if start is not None:
        ax.scatter([start[0]], [start[1]], marker="*", s=220, color="gold", edgecolors="k", zorder=4)
    if len(poses):
        ax.annotate("last", (float(poses[-1, 0]), float(poses[-1, 1])), textcoords="offset points",
                    xytext=(6, 6), fontsize=10)
    g = rebuilt.problem.grid
    ax.set_xlim(0.0, g.width_m)
    ax.set_ylim(0.0, g.height_m)
    return sc


def path_figure(rebuilt: Replay) -> Figure:
    """The flown path over the final mean (and over the ground truth)."""
    panels = 2 if rebuilt.truth is not None else 1
    fig = Figure(figsize=(4.6 * panels + 1.2, 4.8), layout="constrained")
    axes = fig.subplots(1, panels, squeeze=False)[0]
    altitudes = rebuilt.problem.config.altitudes_m
    vmin, vmax = min(altitudes), max(altitudes)
    if vmin == vmax:
        vmin, vmax = vmin - 1.0, vmax + 1.0
    n = len(rebuilt.steps) - 1
    backgrounds = [(rebuilt.final.mean, f"path over the final mean ({n} images)")]
    if rebuilt.truth is not None:
        backgrounds.append((rebuilt.truth, "path over the ground truth"))
    sc = None
    for ax, (values, title) in zip(axes, backgrounds, strict=True):
        _image(ax, rebuilt, values, title, "YlGn", 0.0, 1.0)
        sc = _path(ax, rebuilt, vmin, vmax)
    assert sc is not None
    fig.colorbar(sc, ax=list(axes), shrink=0.8, label="image altitude [m]")
    handles = [Line2D([], [], marker="*", ls="", color="gold", markeredgecolor="k", markersize=13, label="start"),
               Line2D([], [], marker="x", ls="", color="0.35", label="planned, not measured")]
    fig.legend(handles=handles, loc="outside lower center", ncol=2, frameon=False)
    return fig


def metrics_figure(rebuilt: Replay) -> Figure:
    """ROI uncertainty (and RMSE) after each image against mission time."""
    with_truth = rebuilt.truth is not None
    fig = Figure(figsize=(10.0 if with_truth else 6.0, 4.0), layout="constrained")
    axes = fig.subplots(1, 2 if with_truth else 1, squeeze=False)[0]
    t = np.array([s.elapsed_s for s in rebuilt.steps])
    budget = rebuilt.problem.config.budget_s
    roi = "true ROI" if with_truth else "map ROI"
    series = [("roi_trace", f"ROI uncertainty  Tr(P) over the {roi}")]
    if with_truth:
        series.append(("roi_rmse", "ROI RMSE against the ground truth"))
    for ax, (key, ylabel) in zip(axes, series, strict=True):
        y = np.array([getattr(s, key) for s in rebuilt.steps], dtype=np.float64)
        ax.plot(t, y, drawstyle="steps-post", color="#d62728", lw=2.0)
        ax.plot(t[1:], y[1:], "o", color="#d62728", ms=3.5)
        ax.axvline(budget, color="0.5", ls=":", lw=1.0)
        ax.text(budget, 1.0, " budget", transform=ax.get_xaxis_transform(), va="top", ha="right", fontsize=9,
                color="0.4")
        ax.set_xlim(0.0, max(budget, float(np.nanmax(t))) * 1.02)
        ax.set_ylim(bottom=0.0)
        ax.set_xlabel("mission time [s]")
        ax.set_ylabel(ylabel)
        ax.grid(alpha=0.3)
    first, last = rebuilt.steps[0], rebuilt.steps[-1]
    fig.suptitle(f"{len(rebuilt.steps) - 1} images: ROI uncertainty {first.roi_trace:.1f} → {last.roi_trace:.1f}")
    return fig


def replanning_figure(rebuilt: Replay) -> Figure:
    """Wall-clock of every replanning call."""
    fig = Figure(figsize=(7.0, 3.8), layout="constrained")
    ax = fig.subplots()
    ms = np.array([float(p["planning_ms"]) for p in rebuilt.log.of_kind("plan") if is_replan(p)])
    if ms.size:
        steps = np.arange(1, ms.size + 1)
        ax.bar(steps, ms, color="#1f77b4", width=0.8)
        p50, p95 = np.median(ms), percentile_ms(list(ms), 0.95) or 0.0
        ax.axhline(p50, color="k", lw=1.2, label=f"median {p50:.3g} ms")
        ax.axhline(p95, color="k", lw=1.0, ls="--", label=f"95 % {p95:.3g} ms")
        if ms.max() > 50 * max(ms.min(), 1e-3):
            ax.set_yscale("log")
            ax.yaxis.set_major_formatter(ScalarFormatter())
        ax.legend(frameon=False, loc="upper right")
    ax.set_xlabel("replanning call")
    ax.set_ylabel("planning time [ms]")
    ax.set_title(f"Replanning latency ({rebuilt.log.header.get('planner')}, {ms.size} calls)")
    ax.grid(axis="y", alpha=0.3)
    return fig


def budget_figure(rebuilt: Replay) -> Figure:
    """Budget left at each plan against mission time, the images, hover waits and the reserve."""
    log = rebuilt.log
    fig = Figure(figsize=(7.0, 3.8), layout="constrained")
    ax = fig.subplots()
    budget = rebuilt.problem.config.budget_s
    starts = log.of_kind("budget_start")
    t0 = float(starts[0]["budget_start_s"]) if starts else None
    plans = [p for p in log.of_kind("plan") if p.get("autopilot_time_s") is not None and t0 is not None]
    if plans and t0 is not None:
        t = np.array([max(0.0, p["autopilot_time_s"] - t0) for p in plans])
        ax.plot(t, [p["budget_left_s"] for p in plans], "o-", ms=3.5, color="#2ca02c", label="budget left at plan")
    ax.plot([0.0, budget], [budget, 0.0], color="0.6", ls=":", label="budget − time")
    reserve = float(log.header.get("config", {}).get("mission", {}).get("reserve_s", 0.0) or 0.0)
    if reserve > 0:
        ax.axhline(reserve, color="#ff7f0e", ls="--", lw=1.0, label=f"reserve {reserve:g} s")
    images = [s.elapsed_s for s in rebuilt.steps[1:] if math.isfinite(s.elapsed_s)]
    if images:
        ax.plot(images, np.zeros(len(images)), "|", color="k", ms=14, mew=1.4, label="image fused")
    if t0 is not None:
        for h in log.of_kind("hover"):
            end = h.get("autopilot_time_s")
            if end is not None:
                ax.axvspan(end - t0 - float(h["wait_s"]), end - t0, color="#d62728", alpha=0.2, lw=0)
        for h in log.of_kind("hover_unseen"):  # found after a link loss: the whole wait, seen part included
            ax.axvspan(float(h["from_s"]) - t0, float(h["to_s"]) - t0, color="#d62728", alpha=0.2, lw=0)
    ax.set_xlim(0.0, budget * 1.02)
    ax.set_ylim(bottom=-0.04 * budget, top=budget * 1.05)
    ax.set_xlabel("mission time [s]")
    ax.set_ylabel("budget left [s]")
    waits = sum(float(h["wait_s"]) for h in (*log.of_kind("hover"), *log.of_kind("hover_unseen")))
    ax.set_title(f"Budget use (hover waits {waits:.1f} s, shaded)")
    ax.legend(frameon=False, loc="upper right", fontsize=9)
    ax.grid(alpha=0.3)
    return fig


def json_safe(value: Any) -> Any:
    """``value`` with non-finite floats as ``None`` (JSON has no NaN) and tuples as lists."""
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, dict):
        return {k: json_safe(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [json_safe(v) for v in value]
    return value


def _fmt(v: Any, unit: str = "") -> str:
    if v is None:
        return "–"
    return f"{v:.4g}{unit}" if isinstance(v, float) else f"{v}{unit}"


def report_markdown(rebuilt: Replay, figures: dict[str, Any]) -> str:
    """``report.md``: a few lines and a small table, then the figures."""
    s = figures
    name = rebuilt.directory.name
    check = (f"map reproduced bit for bit ({rebuilt.checkpoints} checkpoint(s) compared)"
             if rebuilt.checkpoint_difference == 0.0 else
             f"map reproduced to {rebuilt.checkpoint_difference:.2g} relative ({rebuilt.checkpoints} checkpoint(s))")
    rmse = s["final_roi_rmse"]
    rows = [("images", f"{s['measurements']} ({s['waypoints']} waypoints planned)"),
            ("mission time", f"{_fmt(s['mission_time_s'], ' s')} of {_fmt(s['budget_s'], ' s')}"),
            ("ROI uncertainty", f"{_fmt(s['initial_roi_trace'])} → {_fmt(s['final_roi_trace'])}"),
            ("ROI RMSE", _fmt(rmse) if rmse is not None else "– (no ground truth)"),
            ("replanning", f"p50 {_fmt(s['replan_ms_p50'], ' ms')}, p95 {_fmt(s['replan_ms_p95'], ' ms')}"),
            ("uploads", f"{s['uploads']} ({s['upload_retries']} retries, {s['upload_failures']} failed)"),
            ("hover wait", _fmt(s["hover_wait_s"], " s")),
            ("skipped images", str(s["skipped_captures"])),
            ("images without a camera event", f"{s['recovered_images']} fused from their frames, "
                                              f"{s['lost_images']} lost")]
    lines = [f"# Mission {name}", "",
             f"**{s['planner']}** on **{s['flavour'] or 'unknown autopilot'}**, state **{s['state']}**; {check}.",
             ""]
    lines += [f"> ⚠ {w}" for w in rebuilt.warnings]
    if rebuilt.warnings:
        lines.append("")
    lines += ["| | |", "|---|---|", *(f"| {k} | {v} |" for k, v in rows), ""]
    captions = {"map.png": "Final map and uncertainty, ROI outlined", "path.png": "Flown path, altitude by colour",
                "metrics.png": "ROI uncertainty over mission time", "replanning.png": "Replanning latency",
                "budget.png": "Budget use"}
    for f in FIGURES:
        lines += [f"**{captions[f]}**", "", f"![{captions[f]}]({f})", ""]
    return "\n".join(lines)


def write_report(rebuilt: Replay, out: Path) -> dict[str, Any]:
    """Write the figures, ``report.json`` and ``report.md`` to ``out``; returns the report's data."""
    out.mkdir(parents=True, exist_ok=True)
    import matplotlib

    with matplotlib.rc_context({"font.size": 11}):
        for name, make in zip(FIGURES, (map_figure, path_figure, metrics_figure, replanning_figure, budget_figure),
                              strict=True):
            make(rebuilt).savefig(out / name, dpi=_DPI)
    figures = summary(rebuilt)
    mismatch = summary_mismatch(rebuilt, figures)
    log = rebuilt.log
    report = {
        **{k: figures[k] for k in SUMMARY_KEYS}, "skipped_captures": figures["skipped_captures"],
        "recovered_images": figures["recovered_images"], "lost_images": figures["lost_images"],
        "state": figures["state"],
        "replay": {
            "log": str(log.path), "format_version": log.header.get("version"), "finished": log.finished,
            "skipped_lines": log.skipped, "torn_tail": log.torn_tail,
            "checkpoints_compared": rebuilt.checkpoints, "checkpoint_difference": rebuilt.checkpoint_difference,
            "logged_summary_mismatch": mismatch, "warnings": rebuilt.warnings, "figures": list(FIGURES),
            "ground_truth": rebuilt.truth is not None,
        },
        "steps": [{"index": s.index, "elapsed_s": s.elapsed_s, "pose_m": s.pose_m, "roi_trace": s.roi_trace,
                   "roi_rmse": s.roi_rmse} for s in rebuilt.steps],
    }
    (out / "report.json").write_text(json.dumps(json_safe(report), indent=1, allow_nan=False) + "\n",
                                     encoding="utf-8")
    (out / "report.md").write_text(report_markdown(rebuilt, figures) + "\n", encoding="utf-8")
    return report
