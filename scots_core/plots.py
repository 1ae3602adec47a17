"""PNG plots: trajectories drawn over the maze map (what researchers look at first)."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np
from matplotlib.axes import Axes

from scots_core.datasets import Dataset
from scots_core.mazes import MazeGeometry


def draw_maze(ax: Axes, geo: MazeGeometry) -> None:
    """Walls as grey squares, evaluation tasks as start (o) -> goal (*) markers."""
    half = geo.cell_size / 2
    for i, j in np.argwhere(geo.maze_map == 1):
        x, y = geo.ij_to_xy(np.array([i, j]))
        ax.add_patch(plt.Rectangle((x - half, y - half), 2 * half, 2 * half, color="0.35", lw=0))
    for task in geo.tasks:
        s, g = geo.ij_to_xy(np.array(task.init_ij)), geo.ij_to_xy(np.array(task.goal_ij))
        ax.plot(*s, "o", ms=6, mfc="none", mec="k")
        ax.plot(*g, "*", ms=9, color="k")
        ax.annotate(str(task.task_id), g, textcoords="offset points", xytext=(4, 4), fontsize=7)
    corners = geo.ij_to_xy(np.array([[0, 0], list(np.array(geo.maze_map.shape) - 1)]))
    ax.set_xlim(corners[:, 0].min() - half, corners[:, 0].max() + half)
    ax.set_ylim(corners[:, 1].min() - half, corners[:, 1].max() + half)
    if geo.dy > 0:  # OGBench's rows grow with y: draw row 0 at the top, as the maze map reads
        ax.invert_yaxis()
    ax.set_aspect("equal")
    ax.set_xticks([])
    ax.set_yticks([])


def plot_trajectories(
    datasets: dict[str, Dataset], geo: MazeGeometry, path: str | Path, n: int = 30, seed: int = 0
) -> Path:
    """One panel per dataset, `n` sampled trajectories each (one colour per trajectory)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig, axes = plt.subplots(1, len(datasets), figsize=(5 * len(datasets), 5), squeeze=False)
    rng = np.random.default_rng(seed)
    for ax, (title, ds) in zip(axes[0], datasets.items(), strict=True):
        draw_maze(ax, geo)
        picks = np.sort(rng.choice(ds.num_episodes, size=min(n, ds.num_episodes), replace=False))
        colours = plt.get_cmap("turbo")(np.linspace(0.05, 0.95, len(picks)))
        for colour, k in zip(colours, picks, strict=True):
            xy = ds.episode(int(k))[:, :2]
            ax.plot(xy[:, 0], xy[:, 1], "-", color=colour, lw=0.9, alpha=0.85)
            ax.plot(xy[0, 0], xy[0, 1], ".", color=colour, ms=5)
        ax.set_title(f"{title}\n{len(picks)} of {ds.num_episodes} trajectories", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def plot_rollouts(
    paths: dict[int, list[tuple[list[list[float]], bool]]], geo: MazeGeometry, path: str | Path, title: str = ""
) -> Path:
    """Evaluation rollouts over the maze, one colour per task; successes solid, failures dashed.
    `paths` maps task id -> [(xy per step, success), ...]."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig, ax = plt.subplots(figsize=(6, 6))
    draw_maze(ax, geo)
    cmap = plt.get_cmap("tab10")
    for task_id, rollouts in sorted(paths.items()):
        for k, (xy_list, success) in enumerate(rollouts):
            xy = np.asarray(xy_list)
            label = f"task {task_id}" if k == 0 else None
            ax.plot(
                xy[:, 0], xy[:, 1], "-" if success else "--", color=cmap(task_id - 1), lw=1.1, alpha=0.9, label=label
            )
    if paths:
        ax.legend(fontsize=7, loc="upper right")
    ax.set_title(title, fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
