"""Dataset quality metrics: how every dataset (original or augmented) is judged.

All metrics are computed on trajectories (episodes) of an OGBench-format dataset over the maze grid:
- replay dynamics error: set the simulator to a stored state, apply the stored action, compare with the
  next stored observation (L2 over the observation); generated data gives ~0, stitched data does not;
- coverage: fraction of free maze cells visited, overall and per trajectory;
- horizon: per trajectory, BFS cells between its first and last cell, and the farthest cell reached from its
  start (median, p90);
- task reachability: for each evaluation task, whether one trajectory visits the start cell and later the
  goal cell (and how many do);
- lengths and xy displacement per step.
`path_metrics` judges xy paths of equal length on the grid (walls, jumps through walls, detour): the HD
planner's plans, with data windows of the same length as the reference (`experiments/hd_plans.py`).
Keys are slash-namespaced (`data/...`) so they can be stored as metric rows unchanged.
"""

from __future__ import annotations

import itertools

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from scots_core.datasets import Dataset
from scots_core.envs import MazeEnv
from scots_core.mazes import MazeGeometry
from scots_core.profiles import ANT_POSTURE_DIMS


class MetricsConfig(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid")

    replay_samples: int = Field(
        20000, ge=0, description="Transitions replayed in the simulator (uniform sample); 0 = all of them"
    )
    seed: int = Field(0, ge=0, description="Seed of the replay sample")


def _stats(prefix: str, x: np.ndarray) -> dict[str, float]:
    if len(x) == 0:
        return {f"{prefix}_mean": float("nan"), f"{prefix}_p95": float("nan"), f"{prefix}_max": float("nan")}
    return {
        f"{prefix}_mean": float(np.mean(x)),
        f"{prefix}_p95": float(np.percentile(x, 95)),
        f"{prefix}_max": float(np.max(x)),
    }


def transition_rows(dataset: Dataset) -> np.ndarray:
    """Rows t that have a successor t+1 in the same episode, [T_total]."""
    return np.flatnonzero(~dataset.terminals)


def replay_error(dataset: Dataset, env: MazeEnv, samples: int = 20000, seed: int = 0) -> dict[str, float]:
    """L2 distance between the stored next observation and the simulated one (mean, p95, max)."""
    rows = transition_rows(dataset)
    if samples and samples < len(rows):
        rows = np.sort(np.random.default_rng(seed).choice(rows, size=samples, replace=False))
    if dataset.qpos is not None and dataset.qvel is not None:
        qpos, qvel = dataset.qpos[rows], dataset.qvel[rows]
    else:
        qpos, qvel = env.state_from_observation(dataset.observations[rows])
    actions = dataset.actions[rows]
    sim = np.empty((len(rows), dataset.obs_dim))
    state = np.random.get_state()  # OGBench's teleport maze draws from the global generator in step()
    try:
        np.random.seed(seed)
        for n in range(len(rows)):
            sim[n] = env.replay(qpos[n], qvel[n], actions[n])
    finally:
        np.random.set_state(state)
    diff = sim - dataset.observations[rows + 1]
    err = np.linalg.norm(diff, axis=1)
    out = _stats("data/replay_error", err)
    if dataset.obs_dim > 2:  # the xy part alone (a pointmaze state is only xy)
        out.update(_stats("data/replay_xy_error", np.linalg.norm(diff[:, :2], axis=1)))
    out["data/replay_transitions"] = float(len(rows))
    return out


def trajectory_cells(dataset: Dataset, geo: MazeGeometry) -> np.ndarray:
    """Free-cell index of every row (-1 if in a wall or off the map), [N]."""
    return geo.xy_to_cell(dataset.observations[:, :2])


def coverage(dataset: Dataset, geo: MazeGeometry, cells: np.ndarray) -> dict[str, float]:
    valid = cells >= 0
    overall = len(np.unique(cells[valid])) / geo.num_free
    keys = np.unique(dataset.episode_ids[valid] * geo.num_free + cells[valid])
    per_traj = np.bincount(keys // geo.num_free, minlength=dataset.num_episodes) / geo.num_free
    return {
        "data/coverage": float(overall),
        "data/coverage_per_traj_mean": float(per_traj.mean()),
        "data/coverage_per_traj_median": float(np.median(per_traj)),
        "data/off_map_fraction": float(1.0 - valid.mean()),
    }


def horizons(dataset: Dataset, geo: MazeGeometry, cells: np.ndarray) -> dict[str, float]:
    """BFS cell distances from each trajectory's first cell: to its last cell, and the maximum reached; and the
    number of cell-to-cell moves along each trajectory."""
    starts, ends = dataset.episode_starts, dataset.episode_ends
    c0 = cells[starts]
    ep = dataset.episode_ids
    start_of_row = c0[ep]
    ok = (cells >= 0) & (start_of_row >= 0)
    d = np.full(len(cells), -1, dtype=np.int64)
    d[ok] = geo.distances[start_of_row[ok], cells[ok]]
    max_reach = np.full(dataset.num_episodes, -1, dtype=np.int64)
    np.maximum.at(max_reach, ep, d)
    end_ok = (c0 >= 0) & (cells[ends] >= 0)
    start_end = np.where(end_ok, geo.distances[np.maximum(c0, 0), np.maximum(cells[ends], 0)], -1)
    se, mr = start_end[start_end >= 0], max_reach[max_reach >= 0]
    # cell-to-cell moves along each trajectory (rows whose cell differs from the previous row's, both on the
    # map, within one episode): how far it travels, which start->end cannot show once it has wandered the maze
    step = np.flatnonzero((ep[1:] == ep[:-1]) & (cells[1:] >= 0) & (cells[:-1] >= 0) & (cells[1:] != cells[:-1]))
    travelled = np.bincount(ep[step + 1], minlength=dataset.num_episodes)
    return {
        "data/cells_travelled_median": float(np.median(travelled)) if len(travelled) else float("nan"),
        "data/cells_travelled_p90": float(np.percentile(travelled, 90)) if len(travelled) else float("nan"),
        "data/horizon_start_end_median": float(np.median(se)) if len(se) else float("nan"),
        "data/horizon_start_end_p90": float(np.percentile(se, 90)) if len(se) else float("nan"),
        "data/horizon_max_reach_median": float(np.median(mr)) if len(mr) else float("nan"),
        "data/horizon_max_reach_p90": float(np.percentile(mr, 90)) if len(mr) else float("nan"),
    }


def task_reachability(dataset: Dataset, geo: MazeGeometry, cells: np.ndarray) -> dict[str, float]:
    """Per evaluation task: 1 if some trajectory visits the start cell and, later, the goal cell."""
    ep = dataset.episode_ids
    pos = np.arange(len(cells)) - dataset.episode_starts[ep]
    out: dict[str, float] = {}
    reached = 0
    big = np.iinfo(np.int64).max
    for task in geo.tasks:
        s, g = geo.cell_index[task.init_ij], geo.cell_index[task.goal_ij]
        first_s = np.full(dataset.num_episodes, big, dtype=np.int64)
        last_g = np.full(dataset.num_episodes, -1, dtype=np.int64)
        np.minimum.at(first_s, ep[cells == s], pos[cells == s])
        np.maximum.at(last_g, ep[cells == g], pos[cells == g])
        n_traj = int(np.sum(last_g > first_s))
        out[f"data/task{task.task_id}_reachable"] = float(n_traj > 0)
        out[f"data/task{task.task_id}_trajectories"] = float(n_traj)
        reached += n_traj > 0
    out["data/tasks_reachable"] = float(reached)
    return out


def task_windows(dataset: Dataset, geo: MazeGeometry, cells: np.ndarray, rows: int) -> dict[str, float]:
    """Per evaluation task, what a planner of `rows`-row plans can learn its route from: the trajectories that pass
    through the task's start cell (`task{k}_through_start`), and those holding a window of at most `rows` rows
    from a row in the start cell to a later row in the goal cell (`task{k}_windows`; with `rows` at least the
    longest trajectory this is `task{k}_trajectories` of `task_reachability`)."""
    ep = dataset.episode_ids
    first_row = dataset.episode_starts[ep]
    index = np.arange(len(cells))
    out: dict[str, float] = {}
    for task in geo.tasks:
        s, g = geo.cell_index[task.init_ij], geo.cell_index[task.goal_ij]
        # the latest row in the start cell at or before each row, within its trajectory
        last_s = np.maximum.accumulate(np.where(cells == s, index, -1))
        at_goal = np.flatnonzero((cells == g) & (last_s >= first_row) & (index - last_s <= rows) & (index > last_s))
        out[f"data/task{task.task_id}_through_start"] = float(len(np.unique(ep[cells == s])))
        out[f"data/task{task.task_id}_windows"] = float(len(np.unique(ep[at_goal])))
    return out


def shape_stats(dataset: Dataset) -> dict[str, float]:
    lengths = dataset.episode_lengths
    rows = transition_rows(dataset)
    step = np.linalg.norm(dataset.observations[rows + 1, :2] - dataset.observations[rows, :2], axis=1)
    out = {
        "data/trajectories": float(dataset.num_episodes),
        "data/rows": float(dataset.num_rows),
        "data/length_mean": float(lengths.mean()),
        "data/length_min": float(lengths.min()),
        "data/length_max": float(lengths.max()),
    }
    out.update(_stats("data/xy_step", step))
    return out


JUMP_FACTOR = 2.0  # a step this many times the longest real one is a teleport, not an overshoot


def xy_jumps(dataset: Dataset, reference: Dataset) -> dict[str, float]:
    """Steps no real transition makes: the share of transitions whose xy step is more than JUMP_FACTOR times the
    `reference` data's longest (0 for the reference itself), and the share of trajectories holding at least one.
    A stitched junction whose next window starts away from the current state shows up here wherever refinement
    moved it. (Refined pointmaze data overshoots the longest real step in 0.3 % of its steps, by little: at
    twice it, none.)"""
    rows = transition_rows(dataset)
    step = np.linalg.norm(dataset.observations[rows + 1, :2] - dataset.observations[rows, :2], axis=1)
    ref_rows = transition_rows(reference)
    ref = reference.observations
    longest = float(np.linalg.norm(ref[ref_rows + 1, :2] - ref[ref_rows, :2], axis=1).max()) if len(ref_rows) else 0.0
    jump = step > JUMP_FACTOR * longest
    per_traj = np.zeros(dataset.num_episodes, dtype=bool)
    per_traj[dataset.episode_ids[rows[jump]]] = True
    return {
        "data/xy_jump_fraction": float(jump.mean()) if len(jump) else 0.0,
        "data/xy_jump_trajectories": float(per_traj.mean()),
    }


ANT_OBS_DIM = 29  # qpos 15 (xy, torso z, torso quaternion w x y z, 8 joints) + qvel 14


def ant_posture(dataset: Dataset, reference: Dataset | None = None) -> dict[str, float]:
    """Antmaze only: torso height (m), how often the ant lies on its back, how far the torso quaternion is from
    unit norm, and (given the `reference` data) how often a state leaves the reference's range.

    The torso's up axis has world z-component 1 - 2 (qx² + qy²) for the unit quaternion (w, x, y, z);
    below 0 the ant is upside down, a state its walking expert cannot leave. `posture_outside_fraction`: rows
    whose torso height or one of the 8 joint angles (qpos 7-14) lies outside the reference's [min, max].
    OGBench's own episode starts are off unit norm by up to ~0.2 (its reset perturbs every qpos entry, the
    quaternion's too; MuJoCo renormalises it in the first step)."""
    obs = dataset.observations
    z = obs[:, 2]
    qx, qy = obs[:, 4], obs[:, 5]
    up_z = 1.0 - 2.0 * (qx**2 + qy**2)
    out = _stats("data/torso_height", z)
    out["data/torso_height_min"] = float(z.min())
    out["data/flipped_fraction"] = float(np.mean(up_z < 0.0))
    out["data/quaternion_norm_error_max"] = float(np.abs(np.linalg.norm(obs[:, 3:7], axis=1) - 1.0).max())
    if reference is not None:
        dims = list(ANT_POSTURE_DIMS)
        lo, hi = reference.observations[:, dims].min(0), reference.observations[:, dims].max(0)
        cols = obs[:, dims]
        out["data/posture_outside_fraction"] = float(np.mean(((cols < lo) | (cols > hi)).any(axis=1)))
    return out


def dataset_metrics(
    dataset: Dataset,
    env: MazeEnv,
    cfg: MetricsConfig | None = None,
    replay: bool = True,
    reference: Dataset | None = None,
) -> dict[str, float]:
    """All metrics above, one flat dict; `reference` (the original data) for the xy jumps and the antmaze
    support check."""
    cfg = cfg or MetricsConfig()
    geo = env.geometry
    cells = trajectory_cells(dataset, geo)
    out = shape_stats(dataset)
    out.update(coverage(dataset, geo, cells))
    out.update(horizons(dataset, geo, cells))
    out.update(task_reachability(dataset, geo, cells))
    if reference is not None:
        out.update(xy_jumps(dataset, reference))
    if getattr(env, "robot", "point") == "ant" and dataset.obs_dim == ANT_OBS_DIM:
        out.update(ant_posture(dataset, reference))
    if replay:
        out.update(replay_error(dataset, env, cfg.replay_samples, cfg.seed))
    return out


def densify(path: np.ndarray, spacing: float = 0.1) -> np.ndarray:
    """The polyline `path` [T, 2] walked at points at most `spacing` apart, its vertices and both ends kept: a
    subgoal sequence as the segments a controller drives along, for `path_metrics` (a move through a wall shows
    as wall points of the walk)."""
    path = np.asarray(path, np.float64)
    if path.ndim != 2 or len(path) == 0 or spacing <= 0:
        raise ValueError(f"densify: path must be [T, D] with T >= 1 and spacing > 0, got {path.shape}, {spacing}")
    pts = [path[:1]]
    for a, b in itertools.pairwise(path):
        n = max(1, int(np.ceil(np.linalg.norm(b - a) / spacing)))
        pts.append(a + (b - a) * (np.arange(1, n + 1) / n)[:, None])
    return np.concatenate(pts)


def path_metrics(paths: np.ndarray, geo: MazeGeometry, lookahead: int = 50) -> dict[str, float]:
    """Physical plausibility of xy paths [B, L, 2] on the maze grid (planner plans, or data windows of the same
    length as a reference). Keys (`plan/...`):
    - wall_point_fraction: points inside a wall or off the map;
    - jump_fraction: consecutive pairs whose cells are not the same or BFS neighbours (a move through a wall;
      a pair with a point in a wall counts too);
    - valid_fraction: paths with no wall point and no jump;
    - step_{mean,p95,max}: xy distance between consecutive points;
    - detour_median: cell-to-cell moves along a path / BFS distance between its first and last cell (1 = a
      shortest path; over paths whose ends are at least one cell apart and on the map);
    - progress_mean: BFS cells to the path's last cell at point 0 minus at point `lookahead` (how far the part
      of a plan that is executed before the next replan heads for the goal)."""
    paths = np.asarray(paths, dtype=np.float64)
    b, length = paths.shape[:2]
    cells = geo.xy_to_cell(paths)  # [B, L]
    on_map = cells >= 0
    a, c = cells[:, :-1], cells[:, 1:]
    both = (a >= 0) & (c >= 0)
    dist = np.where(both, geo.distances[np.maximum(a, 0), np.maximum(c, 0)], -1)
    jump = ~both | (dist > 1)
    step = np.linalg.norm(np.diff(paths, axis=1), axis=-1).ravel()
    out = {
        "plan/paths": float(b),
        "plan/wall_point_fraction": float(1.0 - on_map.mean()),
        "plan/jump_fraction": float(jump.mean()),
        "plan/valid_fraction": float(np.mean(on_map.all(axis=1) & ~jump.any(axis=1))),
    }
    out.update(_stats("plan/step", step))
    first, last = cells[:, 0], cells[:, -1]
    ends_ok = (first >= 0) & (last >= 0)
    span = np.where(ends_ok, geo.distances[np.maximum(first, 0), np.maximum(last, 0)], 0)
    moves = np.sum(both & (a != c), axis=1)
    keep = ends_ok & (span > 0)
    out["plan/detour_median"] = float(np.median(moves[keep] / span[keep])) if keep.any() else float("nan")
    k = min(lookahead, length - 1)
    mid = cells[:, k]
    prog_ok = ends_ok & (mid >= 0)
    gain = span - np.where(prog_ok, geo.distances[np.maximum(mid, 0), np.maximum(last, 0)], 0)
    out["plan/progress_mean"] = float(gain[prog_ok].mean()) if prog_ok.any() else float("nan")
    return out
