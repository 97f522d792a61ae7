"""Figures of a planner comparison (matplotlib ``Figure`` objects; the caller saves them).

Built on ``matplotlib.figure.Figure`` directly, without pyplot: no global backend or figure state is touched.

- :func:`metric_curves`: ROI uncertainty and ROI RMSE over effective mission time, mean ± std per planner
  (the paper's Fig. 3), with the 33 / 67 % read-outs marked;
- :func:`runtime_figure`: replanning wall-clock per planner on a log axis (every call, with its median);
- :func:`path_figure`: one repetition's path of each planner over the ground truth, altitude by marker and
  colour, order along the path by line shade.
"""

from __future__ import annotations

import numpy as np
from matplotlib import colormaps
from matplotlib.figure import Figure
from matplotlib.lines import Line2D

from planning.evaluation import READOUTS, Comparison

_COLOURS = {"random": "#7f7f7f", "lawnmower": "#ff7f0e", "greedy": "#1f77b4", "cmaes": "#2ca02c",
            "mcts": "#9467bd", "alphazero": "#d62728"}
_EXTRA = ["#8c564b", "#e377c2", "#17becf", "#bcbd22"]
_LABELS = {"random": "random", "lawnmower": "lawnmower", "greedy": "greedy", "cmaes": "CMA-ES", "mcts": "MCTS",
           "alphazero": "AlphaZero (ours)"}


def colour(name: str, order: int = 0) -> str:
    return _COLOURS.get(name, _EXTRA[order % len(_EXTRA)])


def label(name: str) -> str:
    return _LABELS.get(name, name)


def metric_curves(comparison: Comparison, title: str = "") -> Figure:
    """Two panels: ``roi_trace`` and ``roi_rmse`` against effective mission time."""
    fig = Figure(figsize=(11.5, 4.2), layout="constrained")
    axes = fig.subplots(1, 2)
    t = comparison.times_s
    budget = comparison.problem.config.budget_s
    n_rep = len(comparison.fields)
    for ax, metric, ylabel in ((axes[0], "roi_trace", "ROI uncertainty  Tr(P) over ROI"),
                               (axes[1], "roi_rmse", "ROI RMSE")):
        for k, name in enumerate(comparison.planners):
            curves = comparison.curves(name, metric)
            if curves.size == 0:
                continue
            mean, std = curves.mean(axis=0), curves.std(axis=0)
            c = colour(name, k)
            ax.plot(t, mean, color=c, lw=2.0, label=label(name), drawstyle="steps-post")
            ax.fill_between(t, mean - std, mean + std, color=c, alpha=0.15, lw=0, step="post")
        for key, frac in READOUTS.items():
            if frac < 1.0:
                ax.axvline(frac * budget, color="0.6", lw=0.8, ls=":")
                ax.text(frac * budget, 1.0, f" {key} %", transform=ax.get_xaxis_transform(), va="top",
                        ha="left", fontsize=8, color="0.4")
        ax.set_xlim(0.0, budget)
        ax.set_ylim(bottom=0.0)
        ax.set_xlabel("effective mission time [s]  (flight + measurement + planning)")
        ax.set_ylabel(ylabel)
        ax.grid(alpha=0.3)
    axes[0].legend(loc="upper right", frameon=False)
    fig.suptitle(title or f"Mean ± std over {n_rep} paired repetition(s)", fontsize=11)
    return fig


def runtime_figure(comparison: Comparison) -> Figure:
    """Every replanning wall-clock per planner (jittered points), with a box of the quartiles; log axis."""
    fig = Figure(figsize=(1.4 * len(comparison.planners) + 2.5, 4.0), layout="constrained")
    ax = fig.subplots()
    rng = np.random.default_rng(0)
    for k, name in enumerate(comparison.planners):
        ms = np.array([t for m in comparison.of(name) for t in m.planning_s]) * 1000.0
        ms = np.maximum(ms, 1e-3)
        if ms.size == 0:
            continue
        c = colour(name, k)
        ax.scatter(k + rng.uniform(-0.18, 0.18, ms.size), ms, s=6, color=c, alpha=0.35, lw=0)
        ax.boxplot(ms, positions=[k], widths=0.5, showfliers=False, medianprops={"color": "k", "lw": 1.5},
                   boxprops={"color": c}, whiskerprops={"color": c}, capprops={"color": c})
        ax.text(k + 0.27, float(np.median(ms)), f"{np.median(ms):.3g} ms", va="center", ha="left", fontsize=8)
    ax.set_yscale("log")
    ax.set_xticks(range(len(comparison.planners)), [label(n) for n in comparison.planners])
    ax.set_xlim(-0.6, len(comparison.planners) - 0.2)
    ax.set_ylabel("replanning time per step [ms]  (one core)")
    ax.grid(axis="y", which="both", alpha=0.3)
    ax.set_title("Replanning runtime (median labelled)", fontsize=11)
    return fig


def path_figure(comparison: Comparison, repetition: int = 0) -> Figure:
    """The path of each planner in ``repetition`` over its ground truth; ROI boundary in white."""
    names = comparison.planners
    cols = min(len(names), 3)
    rows = int(np.ceil(len(names) / cols))
    fig = Figure(figsize=(4.3 * cols, 4.1 * rows), layout="constrained")
    axes = fig.subplots(rows, cols, squeeze=False)
    grid = comparison.problem.grid
    truth = comparison.fields[repetition]
    extent = (0.0, grid.width_m, 0.0, grid.height_m)
    altitudes = sorted(comparison.problem.config.altitudes_m)
    markers = ["o", "^", "s", "D"]
    alt_colours = colormaps["cool"](np.linspace(0.0, 1.0, max(len(altitudes), 2)))
    image = None
    for ax, name in zip(axes.ravel(), names, strict=False):
        image = ax.imshow(truth, origin="lower", extent=extent, cmap="YlGn", vmin=0.0, vmax=1.0)
        xs = (np.arange(grid.cols) + 0.5) * grid.resolution_m
        ys = (np.arange(grid.rows) + 0.5) * grid.resolution_m
        ax.contour(xs, ys, truth, levels=[comparison.problem.config.roi_threshold], colors="white",
                   linewidths=1.0, linestyles="--")
        mission = next(m for m in comparison.of(name) if m.repetition == repetition)
        pts = np.array([s.position_m for s in mission.steps])
        n = len(pts)
        shade = colormaps["Greys"](np.linspace(0.35, 0.95, max(n - 1, 1)))
        for i in range(n - 1):
            ax.plot(pts[i:i + 2, 0], pts[i:i + 2, 1], color=shade[i], lw=1.3)
        for j, h in enumerate(altitudes):
            sel = np.isclose(pts[1:, 2], h)
            other = ~np.isclose(pts[1:, 2][:, None], np.array(altitudes)[None, :]).any(axis=1)
            if j == 0:
                sel |= other & (pts[1:, 2] < np.mean(altitudes))
            elif j == len(altitudes) - 1:
                sel |= other & (pts[1:, 2] >= np.mean(altitudes))
            ax.scatter(pts[1:][sel, 0], pts[1:][sel, 1], marker=markers[j % 4], s=30, color=alt_colours[j],
                       edgecolors="k", linewidths=0.5, zorder=3)
        ax.scatter([pts[0, 0]], [pts[0, 1]], marker="*", s=160, color="gold", edgecolors="k", zorder=4)
        final = mission.steps[-1].metrics
        ax.set_title(f"{label(name)}: {mission.waypoints} images, ROI Tr {final.roi_trace:.1f}", fontsize=10)
        ax.set_xlim(extent[0], extent[1])
        ax.set_ylim(extent[2], extent[3])
        ax.set_xlabel("x (east) [m]")
        ax.set_ylabel("y (north) [m]")
    for ax in axes.ravel()[len(names):]:
        ax.axis("off")
    handles = [Line2D([], [], marker="*", ls="", color="gold", markeredgecolor="k", markersize=12, label="start")]
    handles += [Line2D([], [], marker=markers[j % 4], ls="", color=alt_colours[j], markeredgecolor="k",
                       label=f"image at ≈{h:g} m") for j, h in enumerate(altitudes)]
    handles += [Line2D([], [], color="0.45", ls="--", label="ROI boundary (truth ≥ 0.4, white)")]
    fig.legend(handles=handles, loc="outside lower center", ncol=len(handles), frameon=False)
    if image is not None:
        fig.colorbar(image, ax=axes.ravel().tolist(), shrink=0.7, label="ground truth")
    fig.suptitle(f"Paths of repetition {repetition} (line darkens along the path)", fontsize=11)
    return fig
