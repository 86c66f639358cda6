"""A top-down picture of an episode (``episode.png``): paths, plans, obstacles, detections, tracks and clearance.

For a first look without a Rerun viewer; the recording holds the full detail. The map shows every global path
the planner followed (earlier ones faint and dashed, the last one solid), the planned trajectory every
``PLAN_EVERY_S`` seconds and a cross where each contact started.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from sim.records import TickRecord, contact_onsets
from sim.scenario import Scenario

PLAN_EVERY_S = 1.0  # the planned trajectory is drawn at ticks this far apart [s]


def distinct_global_paths(ticks: list[TickRecord]) -> list[np.ndarray]:
    """The planner's global paths in the order they were followed, each once (consecutive repeats dropped)."""
    paths: list[np.ndarray] = []
    for r in ticks:
        g = r.global_path_m
        if g is None or len(g) < 2:
            continue
        g = np.asarray(g, dtype=float)[:, :2]
        if not paths or paths[-1].shape != g.shape or not np.array_equal(paths[-1], g):
            paths.append(g)
    return paths


def _plot_plans(ax, ticks: list[TickRecord], period_s: float) -> None:
    """Global paths (earlier faint and dashed, the last solid) and the planned trajectory every ``PLAN_EVERY_S``."""
    paths = distinct_global_paths(ticks)
    for k, g in enumerate(paths):
        last = k == len(paths) - 1
        ax.plot(g[:, 0], g[:, 1], color="tab:purple", lw=1.6 if last else 0.9, ls="-" if last else "--",
                alpha=0.9 if last else 0.35, label="global path" if last else None, zorder=2)  # fmt: skip
    every = max(int(round(PLAN_EVERY_S / period_s)), 1)
    labelled = False
    for r in ticks[::every]:
        p = r.planned_path_m
        if p is None or len(p) < 2:
            continue
        ax.plot(p[:, 0], p[:, 1], color="tab:green", lw=1.0, alpha=0.6, zorder=4,
                label=None if labelled else f"planned trajectory (every {PLAN_EVERY_S:g} s)")  # fmt: skip
        labelled = True


def plot_episode(
    ticks: list[TickRecord], scenario: Scenario, status: str, path: Path, robot_radius_m: float = 0.265
) -> Path:
    """Write a two-panel PNG: the map (left) and clearance / tracking error over time (right).

    ``robot_radius_m`` is the footprint drawn at the robot's last position [m] (the episode passes the model's).
    """
    # A bare Figure with the Agg canvas: no pyplot (its import and backend selection cost ~0.15 s) and a fixed
    # layout instead of tight_layout (~0.2 s); the run's whole process time is a bar (issue 6).
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure
    from matplotlib.patches import Circle, Rectangle

    fig = Figure(figsize=(12, 5.2))
    FigureCanvasAgg(fig)
    ax, ax_t = fig.subplots(1, 2, gridspec_kw={"width_ratios": [1.3, 1]})
    fig.subplots_adjust(left=0.06, right=0.985, bottom=0.1, top=0.94, wspace=0.17)
    a = scenario.arena
    ax.add_patch(Rectangle((a.x_min, a.y_min), a.x_max - a.x_min, a.y_max - a.y_min, fill=False, lw=1.5))
    for o in scenario.static_obstacles:
        if o.shape == "box":
            box = Rectangle((o.center[0] - o.size[0], o.center[1] - o.size[1]), 2 * o.size[0], 2 * o.size[1],
                            angle=np.degrees(o.yaw_rad), rotation_point="center", color="0.55")  # fmt: skip
            ax.add_patch(box)
        else:
            ax.add_patch(Circle(o.center, o.radius_m, color="0.55"))
    if ticks:
        robot = np.array([r.pose[:2] for r in ticks])
        obstacles = np.array([r.obstacle_xy_m for r in ticks])  # (T, N, 2)
        names = ticks[-1].obstacle_names
        for k in range(obstacles.shape[1]):
            ax.plot(obstacles[:, k, 0], obstacles[:, k, 1], color="tab:blue", lw=1, alpha=0.7)
            radius = ticks[-1].obstacle_radii_m[k]
            ax.add_patch(Circle(obstacles[-1, k], radius, color="tab:blue", alpha=0.35))
            if k < len(names):  # the scenario's name, below the final circle (as in the recording)
                ax.annotate(names[k], (obstacles[-1, k, 0], obstacles[-1, k, 1] - radius), xytext=(0, -3),
                            textcoords="offset points", ha="center", va="top", fontsize=7, color="C0")  # fmt: skip
        dets = np.concatenate([r.detections_m for r in ticks if len(r.detections_m)] or [np.zeros((0, 2))])
        ax.scatter(dets[:, 0], dets[:, 1], s=3, color="tab:orange", label="detections", zorder=3)
        est = np.array([t.position_m for r in ticks for t in r.tracks]).reshape(-1, 2)
        ax.scatter(est[:, 0], est[:, 1], s=3, color="tab:green", label="track estimates", zorder=4)
        _plot_plans(ax, ticks, scenario.control_period_s)
        ax.plot(robot[:, 0], robot[:, 1], color="tab:red", lw=2, label="robot", zorder=5)
        ax.add_patch(Circle(robot[-1], robot_radius_m, color="tab:red", alpha=0.5))
        onsets = contact_onsets(np.array([r.min_clearance_m for r in ticks], dtype=float))
        if onsets.any():
            ax.scatter(robot[onsets, 0], robot[onsets, 1], marker="x", s=60, color="k", zorder=6,
                       label=f"contact starts ({int(onsets.sum())})")  # fmt: skip
    ax.plot(*scenario.robot.start, "ks", ms=6)
    ax.plot(*scenario.robot.goal, "k*", ms=12, label="goal")
    ax.set_aspect("equal")
    ax.set_xlim(a.x_min - 0.5, a.x_max + 0.5)
    ax.set_ylim(a.y_min - 0.5, a.y_max + 0.5)
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_title(f"{scenario.name}: {status}")
    ax.legend(loc="upper left", fontsize=8)

    t = np.array([r.t_s for r in ticks])
    clear = np.array([r.min_clearance_m for r in ticks])
    ax_t.plot(t, clear, color="tab:red", label="min clearance [m]")
    ax_t.axhline(0.0, color="k", lw=0.8)
    errs = [np.nanmean(e) if np.isfinite(e).any() else np.nan for e in (r.tracking_errors_m() for r in ticks)]
    ax_t.plot(t, errs, color="tab:green", label="mean tracking error [m]")
    ax_t.set_xlabel("t [s]")
    top = float(np.nanmax(np.concatenate([clear, np.asarray(errs, dtype=float)]), initial=1.0))
    ax_t.set_ylim(bottom=min(-0.2, float(np.nanmin(clear, initial=0.0))), top=1.2 * top + 0.1)  # room for the legend
    ax_t.grid(alpha=0.3)
    ax_t.legend(loc="upper center", ncol=2, fontsize=8)  # a fixed place: "best" searches over every plotted point
    path = Path(path)
    fig.savefig(path, dpi=110)
    return path
