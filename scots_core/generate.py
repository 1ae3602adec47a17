"""Local dataset generation with OGBench's pointmaze and antmaze protocol.

Per episode (OGBench's generate_locomaze protocol):
- start: a uniformly random free cell;
- goal: `stitch` a cell exactly `stitch_goal_distance` (4) BFS steps away (the start itself if none);
  `navigate` a random vertex (non-corridor) cell, re-drawn every time it is reached; `explore` no goal,
  a random unit direction re-drawn every `explore_redraw_every` (10) steps;
- d is the unit vector to the oracle subgoal (the centre of the neighbouring cell closest to the goal by BFS),
  or the explore direction;
- point: action = clip(d + N(0, sigma^2 I), -1, 1), sigma = 0.5;
- ant: action = clip(expert(qpos[2:], qvel, d) + N(0, sigma^2 I), -1, 1), the deterministic SAC walker of
  `scots_core.expert`, sigma = 0.2 (explore: 1.0);
- the env runs with terminate_at_goal=False and the episode length as its time limit; every step records
  (observation, action, qpos, qvel) before the step; the last row is terminal.

Determinism: episode k of split s draws all randomness (cells, action noise, and the global `np.random`
that OGBench reads) from SeedSequence([seed, s, k]). So episodes are independent given (seed, split, k),
any chunking concatenates to the same arrays, and `save_npz` makes the files byte-identical.
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from scots_core.datasets import Dataset, concat, save_npz, val_path
from scots_core.envs import MazeEnv, make_env, parse_dataset_name
from scots_core.errors import ExpertError
from scots_core.expert import AntExpert, load_expert

log = logging.getLogger(__name__)

SPLITS = {"train": 0, "val": 1}

# OGBench's published setups (episodes x rows per episode; docs/datasets.md).
_PUBLISHED: dict[tuple[str, str], tuple[int, int]] = {
    ("navigate", "medium"): (1000, 1001),
    ("navigate", "large"): (1000, 1001),
    ("navigate", "teleport"): (1000, 1001),
    ("navigate", "giant"): (500, 2001),
    ("stitch", "medium"): (5000, 201),
    ("stitch", "large"): (5000, 201),
    ("stitch", "teleport"): (5000, 201),
    ("stitch", "giant"): (5000, 201),
    ("explore", "medium"): (10000, 501),
    ("explore", "large"): (10000, 501),
    ("explore", "teleport"): (10000, 501),
    ("explore", "giant"): (10000, 501),
}
# OGBench's action noise per robot and dataset type (its generate_locomaze.py; docs/datasets.md)
_NOISE = {("point", "navigate"): 0.5, ("point", "stitch"): 0.5, ("point", "explore"): 0.5}
_NOISE.update({("ant", "navigate"): 0.2, ("ant", "stitch"): 0.2, ("ant", "explore"): 1.0})


class GenerateConfig(BaseModel):
    """How one dataset is collected. Defaults come from `default_generate_config(name)`."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    dataset: str = Field(description="Dataset name, e.g. pointmaze-medium-stitch-v0 or PointMaze_Medium-v3-stitch")
    episodes: int = Field(gt=0, description="Training episodes (the -val file gets val_fraction more)")
    episode_length: int = Field(ge=2, description="Rows per episode (T+1); also the env's time limit, in steps")
    val_fraction: float = Field(
        0.1, gt=0.0, le=1.0, description="Validation episodes as a fraction of episodes (at least 1)"
    )
    action_noise: float = Field(0.5, ge=0.0, description="Std of the Gaussian noise added to the oracle action")
    explore_redraw_every: int = Field(10, gt=0, description="explore: steps between random direction draws")
    stitch_goal_distance: int = Field(4, gt=0, description="stitch: BFS steps between start and goal cell")
    velocity_damping: float = Field(
        0.0,
        ge=0.0,
        description="Subtracted velocity gain (action units per unit/s); only the gymnasium-robotics point "
        "carries velocity, OGBench's does not (0 there)",
    )
    seed: int = Field(0, ge=0, description="Root seed; episode k of a split depends only on (seed, split, k)")
    expert: str | None = Field(
        None, description="ant: path of the expert npz that walks the ant (None: the one shipped in scots_core/assets)"
    )
    expert_sha256: str | None = Field(
        None, description="ant: sha256 of the expert file; generation refuses an expert with another digest"
    )

    @property
    def val_episodes(self) -> int:
        return max(1, round(self.episodes * self.val_fraction))


def default_generate_config(dataset: str, **overrides: object) -> GenerateConfig:
    """OGBench's published setup for `dataset`, with any field overridden."""
    parsed = parse_dataset_name(dataset)
    episodes, length = _PUBLISHED[(parsed.dataset_type, parsed.maze)]
    base: dict[str, object] = {"dataset": dataset, "episodes": episodes, "episode_length": length}
    base["action_noise"] = _NOISE[(parsed.robot, parsed.dataset_type)]
    if parsed.backend == "gymnasium-robotics":
        base["velocity_damping"] = 0.3
    base.update({k: v for k, v in overrides.items() if v is not None})
    if parsed.robot == "ant" and base.get("expert_sha256") is None:
        base["expert_sha256"] = expert_digest(base.get("expert"))  # type: ignore[arg-type]
    return GenerateConfig(**base)  # type: ignore[arg-type]


def expert_digest(path: str | Path | None) -> str:
    """sha256 of an expert file, after checking that it loads as an ant expert."""
    import hashlib

    from scots_core.expert import DEFAULT_EXPERT_PATH

    p = Path(path) if path is not None else DEFAULT_EXPERT_PATH
    load_expert(p)
    return hashlib.sha256(p.read_bytes()).hexdigest()


def _expert_for(cfg: GenerateConfig) -> AntExpert:
    expert = load_expert(cfg.expert)
    if cfg.expert_sha256 is not None and expert_digest(cfg.expert) != cfg.expert_sha256:
        raise ExpertError(f"expert file {cfg.expert or '(shipped)'} does not match expert_sha256 {cfg.expert_sha256}")
    return expert


def episode_rng(seed: int, split: str, index: int) -> np.random.Generator:
    return np.random.default_rng(np.random.SeedSequence([seed, SPLITS[split], index]))


@contextmanager
def _global_np_random_preserved() -> Iterator[None]:
    """OGBench seeds from the global generator; leave the caller's global state as we found it."""
    state = np.random.get_state()
    try:
        yield
    finally:
        np.random.set_state(state)


def _run_episode(
    env: MazeEnv, cfg: GenerateConfig, kind: str, rng: np.random.Generator, expert: AntExpert | None
) -> dict[str, np.ndarray]:
    geo = env.geometry
    cells = geo.free_cells
    init_ij = tuple(cells[rng.integers(len(cells))])
    if kind == "stitch":
        options = geo.cells_at_distance(init_ij, cfg.stitch_goal_distance)
        goal_ij = tuple(options[rng.integers(len(options))]) if len(options) else init_ij
    else:
        goal_ij = tuple(geo.vertex_cells[rng.integers(len(geo.vertex_cells))])
    obs = env.reset_to(init_ij, goal_ij, seed=int(rng.integers(2**32)))

    n = cfg.episode_length
    out = {
        "observations": np.empty((n, env.obs_dim), np.float32),
        "actions": np.empty((n, env.act_dim), np.float32),
        "qpos": None,
        "qvel": None,
    }
    goal_cell = int(geo.cell_index[goal_ij])
    next_cell, centres = geo.oracle_next_cell, geo.cell_centres
    direction = np.zeros(2)
    for t in range(n):
        xy = obs[:2]
        if kind == "explore":
            if t % cfg.explore_redraw_every == 0:
                v = rng.normal(size=2)
                direction = v / (np.linalg.norm(v) + 1e-6)
        else:
            cur = geo.cell_of(xy[0], xy[1])
            sub_xy = centres[next_cell[goal_cell, cur]] if cur >= 0 else xy
            delta = sub_xy - xy
            direction = delta / (np.linalg.norm(delta) + 1e-6)
        qpos, qvel = env.sim_state()
        if expert is not None:
            command = expert.act(np.concatenate([qpos[2:], qvel, direction]))
        elif cfg.velocity_damping:
            command = direction - cfg.velocity_damping * obs[2:4]
        else:
            command = direction
        action = np.clip(command + rng.normal(0.0, cfg.action_noise, size=env.act_dim), -1.0, 1.0)
        if out["qpos"] is None:
            out["qpos"] = np.empty((n, len(qpos)), np.float32)
            out["qvel"] = np.empty((n, len(qvel)), np.float32)
        out["observations"][t] = obs
        out["actions"][t] = action
        out["qpos"][t] = qpos
        out["qvel"][t] = qvel
        obs, success, _ = env.step(action)
        if success and kind == "navigate":
            goal_ij = tuple(geo.vertex_cells[rng.integers(len(geo.vertex_cells))])
            goal_cell = int(geo.cell_index[goal_ij])
            env.set_goal_cell(goal_ij)
    return out  # type: ignore[return-value]


def generate_episodes(
    cfg: GenerateConfig,
    split: str,
    first: int,
    count: int,
    env: MazeEnv | None = None,
    progress: Callable[[int], None] | None = None,
) -> Dataset:
    """Episodes [first, first + count) of `split`; a chunk of the full dataset, independent of other chunks.

    Pass `env` to reuse one environment across chunks (each construction leaks an fd and a temp file)."""
    if split not in SPLITS:
        raise ValueError(f"split must be one of {sorted(SPLITS)}, got '{split}'")
    parsed = parse_dataset_name(cfg.dataset)
    own_env = env is None
    expert = _expert_for(cfg) if parsed.robot == "ant" else None
    env = env or make_env(parsed.env_id, max_episode_steps=cfg.episode_length)
    rows = []
    try:
        with _global_np_random_preserved():
            for k in range(first, first + count):
                rows.append(_run_episode(env, cfg, parsed.dataset_type, episode_rng(cfg.seed, split, k), expert))
                if progress is not None:
                    progress(k - first + 1)
    finally:
        if own_env:
            env.close()
    terminals = np.zeros(count * cfg.episode_length, dtype=bool)
    terminals[cfg.episode_length - 1 :: cfg.episode_length] = True
    arrays = {key: np.concatenate([r[key] for r in rows]) for key in ("observations", "actions", "qpos", "qvel")}
    return Dataset(terminals=terminals, **arrays)


_POOL: dict[str, MazeEnv] = {}


def _pool_chunk(args: tuple[str, str, int, int]) -> tuple[str, int, Dataset]:
    """One chunk in a worker process, on that process's one env (built on first use, then reused)."""
    cfg_json, split, first, count = args
    cfg = GenerateConfig.model_validate_json(cfg_json)
    env_id = parse_dataset_name(cfg.dataset).env_id
    if env_id not in _POOL:
        _POOL[env_id] = make_env(env_id, max_episode_steps=cfg.episode_length)
    return split, first, generate_episodes(cfg, split, first, count, env=_POOL[env_id])


def generate_dataset(
    cfg: GenerateConfig,
    out_dir: str | Path,
    chunk_episodes: int = 1000,
    progress: Callable[[str, int, int], None] | None = None,
    workers: int = 1,
) -> tuple[Path, Path]:
    """Write `out_dir/<name>.npz` and `out_dir/<name>-val.npz`; returns both paths.

    `workers` > 1 generates the chunks in that many processes; the files are the same bytes either way."""
    parsed = parse_dataset_name(cfg.dataset)
    splits = (("train", cfg.episodes), ("val", cfg.val_episodes))
    plan = [
        (split, first, min(chunk_episodes, total - first))
        for split, total in splits
        for first in range(0, total, chunk_episodes)
    ]
    parts: dict[tuple[str, int], Dataset] = {}
    done = {"train": 0, "val": 0}
    totals = dict(splits)
    if workers > 1:
        import multiprocessing as mp

        # spawn: MuJoCo and torch do not survive fork; the numpy expert keeps each worker single-threaded
        with mp.get_context("spawn").Pool(workers) as pool:
            jobs = [(cfg.model_dump_json(), split, first, count) for split, first, count in plan]
            for split, first, part in pool.imap_unordered(_pool_chunk, jobs):
                parts[(split, first)] = part
                done[split] += part.num_episodes
                if progress is not None:
                    progress(split, done[split], totals[split])
    else:
        env = make_env(parsed.env_id, max_episode_steps=cfg.episode_length)
        try:
            for split, first, count in plan:

                def report(n: int, _first: int = first, _split: str = split) -> None:
                    if progress is not None:
                        progress(_split, _first + n, totals[_split])

                parts[(split, first)] = generate_episodes(cfg, split, first, count, env=env, progress=report)
        finally:
            env.close()
    paths = []
    for split, total in splits:
        path = Path(out_dir) / f"{cfg.dataset}.npz"
        if split == "val":
            path = val_path(path)
        chunks = [parts[(s, f)] for s, f, _ in plan if s == split]
        paths.append(save_npz(path, concat(chunks)))
        log.info("wrote %s (%d episodes)", path, total)
    return paths[0], paths[1]
