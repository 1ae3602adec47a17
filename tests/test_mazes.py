from __future__ import annotations

import numpy as np

from scots_core.envs import make_env
from scots_core.mazes import MazeGeometry

# 5x5 toy: a corridor cell (1,2) between two rooms; (2,1) is a vertical corridor cell.
TOY = np.array(
    [
        [1, 1, 1, 1, 1],
        [1, 0, 0, 0, 1],
        [1, 0, 1, 1, 1],
        [1, 0, 0, 0, 1],
        [1, 1, 1, 1, 1],
    ]
)


def toy() -> MazeGeometry:
    return MazeGeometry("toy", TOY, x0=-4.0, y0=-4.0, dx=4.0, dy=4.0)


def test_cell_xy_round_trip_ogbench_convention():
    g = toy()
    np.testing.assert_allclose(g.ij_to_xy(np.array([1, 1])), [0.0, 0.0])
    np.testing.assert_allclose(g.ij_to_xy(np.array([3, 2])), [4.0, 8.0])  # x = 4j - 4, y = 4i - 4
    # anywhere within +-2 of a centre maps back to that cell
    assert g.xy_to_ij(np.array([4.0 + 1.99, 8.0 - 1.99])).tolist() == [3, 2]
    assert g.cell_of(4.0 + 1.99, 8.0 - 1.99) == g.cell_index[3, 2]
    assert g.xy_to_cell(np.array([8.0, 4.0])) == -1  # (2, 3) is a wall
    assert g.xy_to_cell(np.array([100.0, 0.0])) == -1  # off the map


def test_bfs_distances_and_oracle_on_toy():
    g = toy()
    c = g.cell_index
    # path (1,3) -> (1,2) -> (1,1) -> (2,1) -> (3,1) -> (3,2) -> (3,3): 6 steps
    assert g.distances[c[1, 3], c[3, 3]] == 6
    assert g.distances[c[1, 1], c[1, 1]] == 0
    assert (g.distances == g.distances.T).all()
    # oracle from (1,3) towards (3,3) goes west first
    assert g.oracle_next_cell[c[3, 3], c[1, 3]] == c[1, 2]
    assert g.oracle_next_cell[c[3, 3], c[3, 3]] == c[3, 3]  # at the goal cell: stay
    assert {tuple(v) for v in g.cells_at_distance((1, 1), 2)} == {(1, 3), (3, 1)}


def test_vertex_cells_exclude_straight_corridors():
    g = toy()
    vertices = {tuple(v) for v in g.vertex_cells}
    assert (2, 1) not in vertices  # walls left and right, free above and below
    assert (1, 2) not in vertices  # walls above and below, free left and right
    assert (1, 1) in vertices and (1, 3) in vertices


def test_oracle_table_matches_ogbench_oracle_everywhere():
    env = make_env("pointmaze-large-v0")
    g, u = env.geometry, env._u
    assert g.dx == 4.0 and g.x0 == -4.0
    for goal in range(g.num_free):
        goal_xy = g.cell_centres[goal]
        for cur in range(0, g.num_free, 3):
            ref_xy, bfs = u.get_oracle_subgoal(g.cell_centres[cur], goal_xy)
            assert g.xy_to_cell(ref_xy) == g.oracle_next_cell[goal, cur]
        fc = g.free_cells
        np.testing.assert_array_equal(bfs[fc[:, 0], fc[:, 1]], g.distances[goal])
    env.close()


def test_gymnasium_robotics_geometry_matches_its_own_cell_map():
    env = make_env("PointMaze_Medium-v3")
    maze = env._u.maze
    g = env.geometry
    for i, j in g.free_cells:
        np.testing.assert_allclose(g.ij_to_xy(np.array([i, j])), maze.cell_rowcol_to_xy(np.array([i, j])))
        assert tuple(g.xy_to_ij(maze.cell_rowcol_to_xy(np.array([i, j])))) == (i, j)
    # same grid as OGBench's medium maze, so OGBench's tasks are valid cells
    assert (g.maze_map == make_env("pointmaze-medium-v0").geometry.maze_map).all()
    assert all(g.maze_map[t.init_ij] == 0 and g.maze_map[t.goal_ij] == 0 for t in g.tasks)
    env.close()
