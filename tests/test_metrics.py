from __future__ import annotations

import numpy as np
import pytest

from scots_core.datasets import Dataset
from scots_core.mazes import MazeGeometry
from scots_core.metrics import (
    MetricsConfig,
    dataset_metrics,
    densify,
    path_metrics,
    replay_error,
    task_windows,
    trajectory_cells,
)


def path_dataset(geo, cell_paths, reps=3) -> Dataset:
    """Trajectories that visit the given cells in order (each cell centre repeated `reps` times)."""
    obs = []
    terminals = []
    for cells in cell_paths:
        xy = np.repeat(geo.ij_to_xy(np.array(cells)), reps, axis=0)
        obs.append(xy)
        t = np.zeros(len(xy), bool)
        t[-1] = True
        terminals.append(t)
    obs = np.concatenate(obs).astype(np.float32)
    return Dataset.from_arrays(
        {"observations": obs, "actions": np.zeros_like(obs), "terminals": np.concatenate(terminals)}
    )


def test_coverage_horizon_and_reachability_on_hand_built_paths(medium_env):
    geo = medium_env.geometry
    assert geo.num_free == 26
    # task 3 of medium, (5,3) -> (4,2): the BFS-shortest path from its start to its goal, and reversed
    start, goal = (5, 3), (4, 2)
    path = [start]
    while path[-1] != goal:
        nxt = geo.oracle_next_cell[geo.cell_index[goal], geo.cell_index[path[-1]]]
        path.append(tuple(int(v) for v in geo.free_cells[nxt]))
    d = geo.distances[geo.cell_index[start], geo.cell_index[goal]]
    assert len(path) == d + 1
    ds = path_dataset(geo, [path, path[::-1]])
    m = dataset_metrics(ds, medium_env, replay=False)
    assert m["data/trajectories"] == 2
    assert m["data/coverage"] == len(set(path)) / 26
    assert m["data/coverage_per_traj_mean"] == len(set(path)) / 26
    assert m["data/horizon_start_end_median"] == d
    assert m["data/horizon_max_reach_median"] == d
    assert m["data/cells_travelled_median"] == d  # a shortest path moves one cell per BFS step
    # forward path reaches task 3; the reversed one visits both cells in the wrong order
    assert m["data/task3_reachable"] == 1.0 and m["data/task3_trajectories"] == 1
    reversed_only = dataset_metrics(path_dataset(geo, [path[::-1]]), medium_env, replay=False)
    assert reversed_only["data/task3_reachable"] == 0.0
    # xy step: 0 inside a repeated cell, 4 (one cell) between cells
    steps = np.r_[np.zeros(2), 4.0][np.arange(3 * len(path) - 1) % 3]
    np.testing.assert_allclose(m["data/xy_step_mean"], steps.mean(), rtol=1e-6)
    assert m["data/xy_step_max"] == 4.0


def test_task_windows_count_start_to_goal_windows_no_longer_than_the_plan(medium_env):
    geo = medium_env.geometry
    start, goal = (5, 3), (4, 2)  # task 3 of medium
    path = [start]
    while path[-1] != goal:
        nxt = geo.oracle_next_cell[geo.cell_index[goal], geo.cell_index[path[-1]]]
        path.append(tuple(int(v) for v in geo.free_cells[nxt]))
    d = len(path) - 1
    detour = [(1, 1), (1, 2), (1, 1)]  # a wander elsewhere before the route
    # the route; the route reversed (wrong order); the route after a detour that started at the start cell
    trajs = [path, path[::-1], [start, *detour, *path]]
    ds = path_dataset(geo, trajs, reps=3)
    cells = trajectory_cells(ds, geo)
    # 3 rows per cell: the route's first start row to its first goal row is 3 d rows; leaving the start cell
    # last (its third row), 3 d - 2
    tight = task_windows(ds, geo, cells, rows=3 * d - 2)
    assert tight["data/task3_through_start"] == 3.0
    assert tight["data/task3_windows"] == 2.0  # the route, and the detoured one from its last start row
    assert task_windows(ds, geo, cells, rows=3 * d - 3)["data/task3_windows"] == 0.0
    # with no bound it is task_reachability's count
    loose = task_windows(ds, geo, cells, rows=10**6)
    m = dataset_metrics(ds, medium_env, replay=False)
    for task in geo.tasks:
        k = task.task_id
        assert loose[f"data/task{k}_windows"] == m[f"data/task{k}_trajectories"]
    # a trajectory that ends in the start cell and one that begins in the goal cell are not joined
    split = path_dataset(geo, [[(1, 1), start], [goal, (1, 1)]])
    assert task_windows(split, geo, trajectory_cells(split, geo), rows=100)["data/task3_windows"] == 0.0


def test_max_reach_exceeds_start_end_for_a_round_trip(medium_env):
    geo = medium_env.geometry
    there = [(1, 1), (1, 2), (2, 2), (3, 2)]
    ds = path_dataset(geo, [there + there[::-1][1:]])
    m = dataset_metrics(ds, medium_env, replay=False)
    assert m["data/horizon_start_end_median"] == 0
    assert m["data/horizon_max_reach_median"] == 3
    assert m["data/cells_travelled_median"] == 6  # 3 cells out, 3 back: start -> end shows none of it
    # trajectories of 0 and 6 moves: median 3, p90 0 + 0.9 * 6; the second starting in another cell than where
    # the first ends adds no move (counts never cross an episode boundary)
    two = dataset_metrics(path_dataset(geo, [[(5, 3)], there + there[::-1][1:]]), medium_env, replay=False)
    assert two["data/cells_travelled_median"] == 3
    np.testing.assert_allclose(two["data/cells_travelled_p90"], 5.4)


def test_replay_error_is_zero_on_generated_data_and_measures_corruption(stitch_small, medium_env):
    _, ds = stitch_small
    clean = replay_error(ds, medium_env, samples=0)
    assert clean["data/replay_transitions"] == 12 * 200
    assert clean["data/replay_error_max"] < 1e-4
    # without qpos/qvel the observation is the state: same answer
    no_state = Dataset.from_arrays({k: v for k, v in ds.arrays().items() if k not in ("qpos", "qvel")})
    assert replay_error(no_state, medium_env, samples=0)["data/replay_error_max"] < 1e-4
    # move one stored next state by (0.3, 0.4): exactly one transition is off by 0.5
    obs = ds.observations.copy()
    obs[50] += np.array([0.3, 0.4], np.float32)
    bad = Dataset.from_arrays({**no_state.arrays(), "observations": obs})
    err = replay_error(bad, medium_env, samples=0)
    np.testing.assert_allclose(err["data/replay_error_max"], 0.5, atol=0.05)
    # the sample option replays a subset (deterministic)
    a = replay_error(ds, medium_env, samples=100, seed=1)
    assert a["data/replay_transitions"] == 100
    assert a == replay_error(ds, medium_env, samples=100, seed=1)


def test_stitch_data_has_short_horizons(stitch_small, medium_env):
    _, ds = stitch_small
    m = dataset_metrics(ds, medium_env, MetricsConfig(replay_samples=200))
    assert m["data/horizon_start_end_median"] == 4
    assert m["data/horizon_max_reach_p90"] <= 5
    assert m["data/length_mean"] == 201


# 5x5 toy maze: a U from (1,3) over (1,1) and (3,1) to (3,3); (2,2) and (2,3) are walls.
TOY = np.array([[1, 1, 1, 1, 1], [1, 0, 0, 0, 1], [1, 0, 1, 1, 1], [1, 0, 0, 0, 1], [1, 1, 1, 1, 1]])


def dense(geo, cells, per_cell=4):
    """Straight segments between consecutive cell centres, `per_cell` points per segment, plus the last centre."""
    c = geo.ij_to_xy(np.array(cells))
    t = np.arange(per_cell)[:, None] / per_cell
    return np.concatenate([c[k] + t * (c[k + 1] - c[k]) for k in range(len(c) - 1)] + [c[-1:]])


def test_path_metrics_on_a_shortest_path_a_wall_crossing_and_a_teleport():
    geo = MazeGeometry("toy", TOY, x0=-4.0, y0=-4.0, dx=4.0, dy=4.0)  # cell centre (i, j) = (4j - 4, 4i - 4)
    u = [(1, 3), (1, 2), (1, 1), (2, 1), (3, 1), (3, 2), (3, 3)]  # BFS distance 6
    good = path_metrics(dense(geo, u)[None], geo, lookahead=4)
    assert good["plan/valid_fraction"] == 1.0 and good["plan/jump_fraction"] == 0.0
    assert good["plan/wall_point_fraction"] == 0.0
    assert good["plan/detour_median"] == 1.0  # 6 moves over 6 BFS cells
    assert good["plan/progress_mean"] == 1.0  # point 4 is the next cell: 6 -> 5 cells to go
    np.testing.assert_allclose([good["plan/step_mean"], good["plan/step_max"]], [1.0, 1.0])  # 4 / 4 per step
    # straight down from (1,3) to (3,3) through the wall (2,3): y = 0, 2, 4, 6, 8 -> rows 1, 2, 2, 3, 3
    through = path_metrics(dense(geo, [(1, 3), (3, 3)], per_cell=4)[None], geo)
    np.testing.assert_allclose(through["plan/wall_point_fraction"], 2 / 5)
    np.testing.assert_allclose(through["plan/jump_fraction"], 3 / 4)  # every pair touching the wall
    assert through["plan/valid_fraction"] == 0.0
    teleport = path_metrics(geo.ij_to_xy(np.array([(1, 3), (3, 3)]))[None], geo)
    assert teleport["plan/wall_point_fraction"] == 0.0 and teleport["plan/jump_fraction"] == 1.0  # 6 BFS apart
    both = path_metrics(np.stack([dense(geo, u), dense(geo, u[::-1])]), geo)
    assert both["plan/paths"] == 2 and both["plan/valid_fraction"] == 1.0
    # a detour: (1,2) -> (1,1) -> (1,2) -> (1,3): 3 moves for 1 BFS cell
    detour = path_metrics(dense(geo, [(1, 2), (1, 1), (1, 2), (1, 3)])[None], geo)
    assert detour["plan/detour_median"] == 3.0


def test_densify_walks_each_segment_and_exposes_a_teleport_through_a_wall():
    # (0,0) -> (0.25,0) takes 3 steps of 0.25/3, (0.25,0) -> (0.25,0.05) one more; vertices and ends kept
    walk = densify(np.array([[0.0, 0.0], [0.25, 0.0], [0.25, 0.05]]), spacing=0.1)
    np.testing.assert_allclose(walk, [[0, 0], [0.25 / 3, 0], [0.5 / 3, 0], [0.25, 0], [0.25, 0.05]], atol=1e-12)
    np.testing.assert_allclose(densify(np.array([[1.0, 2.0]])), [[1.0, 2.0]])  # a single point stays one
    # the teleport of the test above, walked every 0.5: y = 0, 0.5, .., 8 at x = 8; the wall cell (2,3) holds
    # 2 <= y < 6, i.e. 8 of the 17 points
    geo = MazeGeometry("toy", TOY, x0=-4.0, y0=-4.0, dx=4.0, dy=4.0)
    pair = geo.ij_to_xy(np.array([(1, 3), (3, 3)]))
    walked = densify(pair, spacing=0.5)
    assert len(walked) == 17 and np.max(np.linalg.norm(np.diff(walked, axis=0), axis=1)) <= 0.5 + 1e-12
    wall = path_metrics(walked[None], geo)["plan/wall_point_fraction"]
    np.testing.assert_allclose(wall, 8 / 17)
    with pytest.raises(ValueError, match="spacing"):
        densify(pair, spacing=0.0)


def test_xy_jumps_count_steps_longer_than_any_real_one():
    from scots_core.metrics import xy_jumps

    def ds(*episodes):
        obs = np.concatenate([np.asarray(e, np.float32) for e in episodes])
        term = np.zeros(len(obs), bool)
        term[np.cumsum([len(e) for e in episodes]) - 1] = True
        return Dataset(observations=obs, actions=np.zeros_like(obs), terminals=term)

    ref = ds([[0, 0], [0.3, 0], [0.5, 0]], [[5, 5], [5, 5.1]])  # longest real step 0.3: a jump is > 0.6
    assert xy_jumps(ref, ref) == {"data/xy_jump_fraction": 0.0, "data/xy_jump_trajectories": 0.0}
    # 2 episodes, 5 transitions; one step of 1.0 in the second (0.5 overshoots the longest real step, no jump)
    aug = ds([[0, 0], [0.5, 0], [0.6, 0]], [[1, 1], [1.2, 1], [2.2, 1], [2.3, 1]])
    # the boundary between the episodes (0.6, 0) -> (1, 1) is not a transition
    got = xy_jumps(aug, ref)
    assert got["data/xy_jump_fraction"] == 1 / 5 and got["data/xy_jump_trajectories"] == 0.5
