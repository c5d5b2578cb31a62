"""Pictures a person would rather look at than read: trajectories and convergence (the cost
histogram is tuner/histogram.py, drawn with Pillow for the Monte Carlo command's start-up).

matplotlib's object API (Figure, no pyplot: 0.15 s less start-up and no global figure state);
every function writes one PNG and returns its path.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np
from matplotlib import colormaps
from matplotlib.figure import Figure
from matplotlib.ticker import MaxNLocator

from lcv.tasks.base import Trajectory

GROUP_COLOURS = ["tab:blue", "tab:orange", "tab:green", "tab:red", "tab:purple", "tab:brown"]


def trajectory_png(
    traj: Trajectory, path: str | Path, title: str = "", switches: Sequence[int] = (), estops: Sequence[dict] = ()
) -> Path:
    """Robot paths (thin lines), spawns (hollow circles), final poses (dots with heading), goals
    (x) and search points (black squares). ``switches``: ticks where parameters changed, marked
    on every path; ``estops``: the run's e-stops (``RealtimeRecord.estops``), each marked where
    the robots stood when it was engaged, with its time and length in the legend."""
    path = Path(path)
    task = traj.task
    fig = Figure(figsize=(6.4, 6.4), dpi=110)
    ax = fig.subplots()
    uniq = list(np.unique(task.group_of))
    for i, colour in enumerate(robot_colours(task, traj.pos.shape[1])):
        p = traj.pos[:, i]
        ax.plot(p[:, 0], p[:, 1], "-", lw=0.7, color=colour, alpha=0.75)
        ax.plot(*p[0], "o", mfc="none", mec=colour, ms=5)
        ax.plot(*p[-1], "o", color=colour, ms=4)
        for k in switches:
            if 0 < k < len(p):
                ax.plot(*p[k], "D", color="black", ms=3)
        for e in estops:
            if 0 <= e["first_tick"] < len(p):
                ax.plot(*p[e["first_tick"]], "s", mfc="none", mec="red", ms=7, mew=1.2)
    arena(ax, traj, goal_ms=8, point_ms=3)
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_title(title or f"{task.id}: {traj.steps} steps", fontsize=10)
    ax.plot([], [], "o", mfc="none", mec="grey", ms=5, label="start")
    ax.plot([], [], "o", color="grey", ms=4, label="end")
    if len(uniq) > 1:
        for k, g in enumerate(uniq):
            ax.plot([], [], "-", color=GROUP_COLOURS[k % len(GROUP_COLOURS)], label=f"group {g}")
    for n, k in enumerate(k for k in switches if 0 < k <= traj.steps):
        ax.plot([], [], "D", color="black", ms=3, label=f"parameter switch {n + 1} (tick {k})")
    for e in estops:
        held = f"{e['held_s']:.1f} s" + ("" if e.get("released_at_s") is not None else ", not released")
        ax.plot([], [], "s", mfc="none", mec="red", ms=7, label=f"e-stop at {e['engaged_at_s']:.1f} s ({held})")
    ax.legend(loc="upper right", fontsize=7, framealpha=0.8)
    fig.tight_layout()
    fig.savefig(path)
    return path


def robot_colours(task, n: int) -> list:
    """Each robot's colour: its group's when the task has groups, else along viridis."""
    uniq = list(np.unique(task.group_of))
    if len(uniq) > 1:
        return [GROUP_COLOURS[uniq.index(g) % len(GROUP_COLOURS)] for g in task.group_of]
    return [colormaps["viridis"](i / max(1, n - 1)) for i in range(n)]


def arena(ax, traj: Trajectory, goal_ms: float, point_ms: float) -> None:
    """The square the run happened in (square axes, a grid), its goals and its search points."""
    task = traj.task
    if task.goals is not None:
        ax.plot(task.goals[:, 0], task.goals[:, 1], "kx", ms=goal_ms, label="goals")
    points = getattr(task.environment, "points_array", None)
    if points is not None:
        ax.plot(points[:, 0], points[:, 1], "ks", ms=point_ms, label="search points")
    lim = max(task.arena_m, float(np.abs(traj.pos).max()) * 1.05)
    ax.set_xlim(-lim, lim)
    ax.set_ylim(-lim, lim)
    ax.set_aspect("equal")
    ax.grid(True, lw=0.3)


def trajectory_animation(traj: Trajectory, path: str | Path, title: str = "", frames: int = 80, fps: int = 10) -> Path:
    """The run as an animation: robots (dots) with their recent trails, goals and search points.
    An MP4 if ``path`` ends in .mp4 and ffmpeg is there, else a GIF (Pillow, which matplotlib
    brings). At most ``frames`` frames, evenly over the run."""
    import shutil

    from matplotlib.animation import FFMpegWriter, FuncAnimation, PillowWriter

    path = Path(path)
    if path.suffix == ".mp4" and shutil.which("ffmpeg") is None:
        path = path.with_suffix(".gif")
    task, T, N = traj.task, traj.pos.shape[0], traj.pos.shape[1]
    ticks = np.unique(np.linspace(0, T - 1, min(frames, T)).astype(int))
    fig = Figure(figsize=(4.8, 4.8), dpi=80)
    ax = fig.subplots()
    arena(ax, traj, goal_ms=7, point_ms=2)
    colours = robot_colours(task, N)
    trails = [ax.plot([], [], "-", lw=0.8, color=c, alpha=0.7)[0] for c in colours]
    dots = ax.scatter(traj.pos[0, :, 0], traj.pos[0, :, 1], c=colours, s=16, zorder=3)
    label = ax.set_title(title, fontsize=9)
    tail = max(1, T // 5)

    def draw(k):
        for i, line in enumerate(trails):
            line.set_data(traj.pos[max(0, k - tail) : k + 1, i, 0], traj.pos[max(0, k - tail) : k + 1, i, 1])
        dots.set_offsets(traj.pos[k])
        label.set_text(f"{title}  t = {k * task.dt_s:.1f} s")
        return [*trails, dots, label]

    anim = FuncAnimation(fig, draw, frames=ticks, blit=False)
    writer = FFMpegWriter(fps=fps) if path.suffix == ".mp4" else PillowWriter(fps=fps)
    anim.save(str(path), writer=writer)
    return path


def convergence_png(
    runs: dict[str, Sequence[float]], path: str | Path, title: str = "", marks: dict[str, float] | None = None
) -> Path:
    """Best cost so far against evaluation, one line per run (label -> costs in order); runs of
    one optimizer (the label's first word) share a colour. The axis starts where most runs have
    left the first wild guesses behind."""
    path = Path(path)
    fig = Figure(figsize=(7, 4), dpi=110)
    ax = fig.subplots()
    colours: dict[str, str] = {}  # optimizer -> colour; the first line of each gets the legend entry
    palette = ["tab:blue", "tab:orange", "tab:green", "tab:purple", "tab:brown", "tab:pink"]
    bests = {}
    for label, costs in runs.items():
        best = np.minimum.accumulate(np.asarray(costs, dtype=float))
        bests[label] = best
        family = label.split()[0]
        first = family not in colours
        colour = colours.setdefault(family, palette[len(colours) % len(palette)])
        ax.plot(np.arange(1, len(best) + 1), best, lw=1.0, color=colour, alpha=0.8, label=family if first else None)
    for (label, value), colour in zip((marks or {}).items(), ["tab:red", "tab:blue", "tab:green"]):
        ax.axhline(value, color=colour, lw=1.0, ls="--", label=f"{label}: {value:.1f}")
    low = min(b.min() for b in bests.values())
    top = np.median([b[min(len(b) - 1, 4)] for b in bests.values()])
    if marks:  # every reference line inside the plotted range
        top, low = max(top, *marks.values()), min(low, *marks.values())
    ax.set_ylim(low - 0.05 * (top - low) - 1e-9, top + 0.1 * (top - low) + 1e-9)
    ax.xaxis.set_major_locator(MaxNLocator(integer=True))
    return _save(fig, ax, path, "evaluation", "best cost so far", title)


def sim_to_real_png(rows: Sequence[dict], path: str | Path, title: str = "") -> Path:
    """Each evaluated P of a lab tune: its cost on the lab (y) against its cost in the batch engine
    (x), numbered by trial, with the line lab = sim; failed trials sit on the x axis as red
    crosses (they have no lab cost). rows: {"trial", "sim_cost", "lab_cost" (None: failed)}."""
    path = Path(path)
    fig = Figure(figsize=(5.6, 5.0), dpi=110)
    ax = fig.subplots()
    scored = [r for r in rows if r["lab_cost"] is not None]
    failed = [r for r in rows if r["lab_cost"] is None]
    values = [r["sim_cost"] for r in rows] + [r["lab_cost"] for r in scored]
    lo, hi = min(values), max(values)
    ax.plot([lo, hi], [lo, hi], "--", color="grey", lw=0.8, label="lab = sim")
    ax.plot([r["sim_cost"] for r in scored], [r["lab_cost"] for r in scored], "o", color="tab:blue", label="trial")
    for r in scored:
        ax.annotate(
            str(r["trial"]), (r["sim_cost"], r["lab_cost"]), fontsize=7, xytext=(3, 3), textcoords="offset points"
        )
    if failed:
        ax.plot([r["sim_cost"] for r in failed], [lo] * len(failed), "x", color="tab:red", label="failed on the lab")
    return _save(fig, ax, path, "cost in the batch engine (sim)", "cost on the lab (motion capture)", title)


def _save(fig: Figure, ax, path: Path, xlabel: str, ylabel: str, title: str) -> Path:
    """A chart's labels, grid and legend, written to ``path``."""
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    ax.set_title(title, fontsize=10)
    ax.grid(True, lw=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path)
    return path
