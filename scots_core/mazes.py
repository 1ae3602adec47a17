"""Maze geometry shared by data generation, metrics, plots and evaluation.

A maze is a 0/1 grid (1 = wall) plus an affine map between cells (i, j) and xy:
    x = x0 + j * dx,    y = y0 + i * dy
OGBench: x0 = y0 = -4, dx = dy = 4 (cell (i, j) is centred at (4j - 4, 4i - 4)).
gymnasium-robotics: dx = s, dy = -s (rows grow downwards), origin at the map centre.
Distances between cells are BFS steps with 4-connectivity over free cells, as OGBench's oracle uses.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass
from functools import cached_property

import numpy as np

# Neighbour order of OGBench's oracle; it decides ties, so it is part of the protocol.
NEIGHBOURS = ((-1, 0), (0, -1), (1, 0), (0, 1))


@dataclass(frozen=True)
class MazeTask:
    """An evaluation task: start cell -> goal cell."""

    task_id: int
    init_ij: tuple[int, int]
    goal_ij: tuple[int, int]


@dataclass(frozen=True, eq=False)
class MazeGeometry:
    """Grid, cell <-> xy map, BFS distances and evaluation tasks of one maze."""

    name: str
    maze_map: np.ndarray  # [rows, cols] int, 1 = wall
    x0: float
    y0: float
    dx: float
    dy: float
    tasks: tuple[MazeTask, ...] = ()

    @property
    def cell_size(self) -> float:
        return abs(self.dx)

    @cached_property
    def free_cells(self) -> np.ndarray:
        """(i, j) of every free cell in row-major order, [F, 2] int."""
        return np.argwhere(self.maze_map == 0).astype(np.int64)

    @property
    def num_free(self) -> int:
        return len(self.free_cells)

    @cached_property
    def cell_centres(self) -> np.ndarray:
        """xy of every free cell's centre, [F, 2]."""
        return self.ij_to_xy(self.free_cells)

    @cached_property
    def cell_index(self) -> np.ndarray:
        """[rows, cols] -> index into `free_cells`, -1 for walls."""
        idx = -np.ones(self.maze_map.shape, dtype=np.int64)
        idx[self.free_cells[:, 0], self.free_cells[:, 1]] = np.arange(self.num_free)
        return idx

    def ij_to_xy(self, ij: np.ndarray) -> np.ndarray:
        """Cell centres, [..., 2] (i, j) -> [..., 2] (x, y)."""
        ij = np.asarray(ij, dtype=np.float64)
        return np.stack([self.x0 + ij[..., 1] * self.dx, self.y0 + ij[..., 0] * self.dy], axis=-1)

    def xy_to_ij(self, xy: np.ndarray) -> np.ndarray:
        """Cell containing each point, [..., 2] (x, y) -> [..., 2] int (i, j) (may be out of the map)."""
        xy = np.asarray(xy, dtype=np.float64)
        j = np.floor((xy[..., 0] - self.x0) / self.dx + 0.5)
        i = np.floor((xy[..., 1] - self.y0) / self.dy + 0.5)
        return np.stack([i, j], axis=-1).astype(np.int64)

    def xy_to_cell(self, xy: np.ndarray) -> np.ndarray:
        """Free-cell index of each point, [...] int; -1 where the point lies in a wall or off the map."""
        ij = self.xy_to_ij(xy)
        rows, cols = self.maze_map.shape
        inside = (ij[..., 0] >= 0) & (ij[..., 0] < rows) & (ij[..., 1] >= 0) & (ij[..., 1] < cols)
        safe_i = np.where(inside, ij[..., 0], 0)
        safe_j = np.where(inside, ij[..., 1], 0)
        return np.where(inside, self.cell_index[safe_i, safe_j], -1)

    def cell_of(self, x: float, y: float) -> int:
        """Scalar `xy_to_cell` for per-step loops (no array overhead)."""
        i = math.floor((y - self.y0) / self.dy + 0.5)
        j = math.floor((x - self.x0) / self.dx + 0.5)
        rows, cols = self.maze_map.shape
        if 0 <= i < rows and 0 <= j < cols:
            return int(self.cell_index[i, j])
        return -1

    def bfs_map(self, goal_ij: tuple[int, int]) -> np.ndarray:
        """[rows, cols] BFS steps to `goal_ij` over free cells; -1 for walls and unreachable cells."""
        rows, cols = self.maze_map.shape
        dist = -np.ones((rows, cols), dtype=np.int64)
        dist[goal_ij] = 0
        queue = deque([tuple(goal_ij)])
        while queue:
            i, j = queue.popleft()
            for di, dj in NEIGHBOURS:
                ni, nj = i + di, j + dj
                if 0 <= ni < rows and 0 <= nj < cols and self.maze_map[ni, nj] == 0 and dist[ni, nj] == -1:
                    dist[ni, nj] = dist[i, j] + 1
                    queue.append((ni, nj))
        return dist

    @cached_property
    def distances(self) -> np.ndarray:
        """All-pairs BFS steps between free cells, [F, F] int (-1 = unreachable)."""
        fc = self.free_cells
        return np.stack([self.bfs_map((int(i), int(j)))[fc[:, 0], fc[:, 1]] for i, j in fc])

    @cached_property
    def oracle_next_cell(self) -> np.ndarray:
        """[F goal, F current] -> free-cell index of the oracle subgoal cell (OGBench's rule: the neighbour
        with the strictly smallest BFS value towards the goal, ties broken by NEIGHBOURS order; the current
        cell if none is smaller). Unreachable cells carry -1, exactly as in OGBench's BFS map."""
        rows, cols = self.maze_map.shape
        fc = self.free_cells
        table = np.empty((self.num_free, self.num_free), dtype=np.int64)
        for g in range(self.num_free):
            dist = -np.ones((rows, cols), dtype=np.int64)
            dist[fc[:, 0], fc[:, 1]] = self.distances[g]
            for c, (i, j) in enumerate(fc):
                best_i, best_j = i, j
                for di, dj in NEIGHBOURS:
                    ni, nj = i + di, j + dj
                    if (
                        0 <= ni < rows
                        and 0 <= nj < cols
                        and self.maze_map[ni, nj] == 0
                        and dist[ni, nj] < dist[best_i, best_j]
                    ):
                        best_i, best_j = ni, nj
                table[g, c] = self.cell_index[best_i, best_j]
        return table

    @cached_property
    def vertex_cells(self) -> np.ndarray:
        """Free cells that are not straight corridor cells (navigate goals), [V, 2]."""
        m = self.maze_map
        keep = []
        for i, j in self.free_cells:
            vertical = m[i - 1, j] == 0 and m[i + 1, j] == 0 and m[i, j - 1] == 1 and m[i, j + 1] == 1
            horizontal = m[i, j - 1] == 0 and m[i, j + 1] == 0 and m[i - 1, j] == 1 and m[i + 1, j] == 1
            if not (vertical or horizontal):
                keep.append((i, j))
        return np.asarray(keep, dtype=np.int64)

    def cells_at_distance(self, ij: tuple[int, int], steps: int) -> np.ndarray:
        """Free cells exactly `steps` BFS steps from `ij`, [n, 2]."""
        row = self.distances[self.cell_index[ij]]
        return self.free_cells[row == steps]
