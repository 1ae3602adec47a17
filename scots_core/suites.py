"""Goal suites and the two evaluation protocols: which start/goal pairs an agent is scored on, with which seeds.

Suites:
- `ogbench`: OGBench's 5 evaluation tasks of the maze.
- `heldout`: N start/goal pairs of free cells drawn with a suite seed, at BFS distance >= the median of the 5
  tasks' distances, none equal to a task's pair (a maze with fewer such pairs repeats them: `heldout_pairs`).
  The pairs depend on the maze layout and the suite seed only (pointmaze-large and antmaze-large share them);
  an episode resets to its pair with OGBench's start and goal noise and is judged by OGBench's success check,
  exactly as a task's episode is.

Protocols (every number this project reports names one):
- `validation`: what every profile value, planning rule and budget is chosen on. Evaluation seed
  `VALIDATION.eval_seed_offset + training seed` (the stream every earlier table used, so every choice made so
  far was made on it), OGBench's tasks, and the validation held-out suite.
- `test`: what tables report. Seeds and a suite seed that no choice looks at: experiment scripts that tune
  (`hd_plans.py`, `hd_ceiling.py`, ...) take `tuning_protocol()` and refuse the test protocol.
"""

from __future__ import annotations

import zlib
from dataclasses import dataclass
from typing import Literal

import numpy as np

from scots_core.mazes import MazeGeometry

Suite = Literal["ogbench", "heldout"]
SUITES: tuple[Suite, ...] = ("ogbench", "heldout")
Pair = tuple[tuple[int, int], tuple[int, int]]  # (start cell (i, j), goal cell (i, j))


@dataclass(frozen=True)
class Protocol:
    """The seeds and sizes of one evaluation protocol."""

    name: Literal["validation", "test"]
    eval_seed_offset: int  # the evaluation seed of a cell trained with seed s is offset + s
    suite_seed: int  # the seed of its held-out suite
    episodes: int  # episodes per OGBench task
    pairs: int  # held-out pairs (one episode each)

    def eval_seed(self, train_seed: int) -> int:
        return self.eval_seed_offset + int(train_seed)


VALIDATION = Protocol("validation", eval_seed_offset=1000, suite_seed=1, episodes=10, pairs=50)
TEST = Protocol("test", eval_seed_offset=7000, suite_seed=2, episodes=50, pairs=50)
PROTOCOLS = {p.name: p for p in (VALIDATION, TEST)}


def tuning_protocol(name: str = "validation") -> Protocol:
    """The protocol a tuning script may evaluate with: validation only (a test-protocol name is refused)."""
    if name != VALIDATION.name:
        raise ValueError(
            f"protocol '{name}': settings are chosen on the validation protocol only; the test protocol's seeds "
            "and held-out goals are for the reported table (experiments/reproduce.py --protocol test)"
        )
    return VALIDATION


def task_distances(geo: MazeGeometry) -> list[int]:
    """BFS steps (cells) from each OGBench task's start cell to its goal cell."""
    idx = geo.cell_index
    return [int(geo.distances[idx[t.init_ij], idx[t.goal_ij]]) for t in geo.tasks]


def _maze_key(geo: MazeGeometry) -> int:
    """The maze layout as a number: the same for the point and the ant in one maze."""
    m = np.ascontiguousarray(geo.maze_map, dtype=np.int8)
    return zlib.crc32(np.asarray(m.shape, np.int64).tobytes() + m.tobytes())


def heldout_pairs(geo: MazeGeometry, n: int, suite_seed: int) -> list[Pair]:
    """`n` (start, goal) cell pairs of the maze, drawn without replacement with `suite_seed` among the ordered
    pairs of free cells at BFS distance >= the median task distance, excluding the tasks' own pairs. Where the
    maze has fewer such pairs than `n`, every pair is drawn once per pass (each pass in its own order), so
    every pair occurs floor(n / C) or ceil(n / C) times, each time as an episode with its own noise."""
    if n < 1:
        raise ValueError(f"pairs must be >= 1, got {n}")
    if not geo.tasks:
        raise ValueError(f"{geo.name} has no evaluation tasks to take the held-out distance from")
    min_dist = float(np.median(task_distances(geo)))
    cells = [(int(i), int(j)) for i, j in geo.free_cells]
    tasks = {(t.init_ij, t.goal_ij) for t in geo.tasks}
    d = geo.distances
    candidates = [
        (cells[a], cells[b])
        for a in range(len(cells))
        for b in range(len(cells))
        if d[a, b] >= min_dist and (cells[a], cells[b]) not in tasks
    ]
    if not candidates:
        raise ValueError(f"{geo.name} has no pair of cells at distance >= {min_dist:g} besides its tasks")
    rng = np.random.default_rng(np.random.SeedSequence([int(suite_seed), _maze_key(geo)]))
    order: list[int] = []
    while len(order) < n:  # a maze with fewer candidates than n (medium: 17) repeats them, each pass reshuffled
        order += rng.permutation(len(candidates)).tolist()
    return [candidates[k] for k in order[:n]]


def record_name(env: str, protocol: Protocol, suite: Suite) -> str:
    """The file a cell's evaluation under `protocol` on `suite` is written to, beside its checkpoint: the
    validation protocol's OGBench record is `eval-ENV.json` (what `scots evaluate` writes by default)."""
    if protocol.name == VALIDATION.name:
        return f"eval-{env}.json" if suite == "ogbench" else f"eval-{env}-heldout-s{protocol.suite_seed}.json"
    return f"eval-{env}-{protocol.name}.json" if suite == "ogbench" else f"eval-{env}-{protocol.name}-heldout.json"
