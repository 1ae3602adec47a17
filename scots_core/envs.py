"""Maze environment backends behind one small interface.

Two backends drive the same generator, metrics and evaluation code:
- `ogbench`: OGBench's own MuJoCo mazes. `pointmaze-{medium,large,giant,teleport}-v0`: the observation is
  qpos = xy; a step is qpos += 0.2 * action, qvel := 0, then 5 physics substeps. `antmaze-{medium,large,giant}-v0`:
  the observation is the ant's full state, qpos (15: xy, torso height, torso quaternion, 8 joints) + qvel (14),
  the action 8 joint torques in [-1, 1], 0.1 s per step.
- `gymnasium-robotics`: Farama's `PointMaze_{Medium,Large}-v3`. The observation is (x, y, vx, vy): the point
  carries velocity and the action is a force, so a trajectory is not a sequence of independent moves.

Traps handled here: OGBench draws reset/teleport noise from the global `np.random` (seeded per episode by the
caller through `reset_to(seed=...)`), every construction leaks a temp xml and an fd (build once, reuse), and
the env objects cannot be pickled (build them inside the process that uses them).
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from typing import Any, Literal

import gymnasium as gym
import numpy as np

from scots_core.errors import UnknownNameError
from scots_core.mazes import MazeGeometry, MazeTask

Backend = Literal["ogbench", "gymnasium-robotics"]
DatasetType = Literal["navigate", "stitch", "explore"]
Robot = Literal["point", "ant"]

_OGBENCH_DATASET = re.compile(r"^pointmaze-(medium|large|giant|teleport)-(navigate|stitch|explore)-v0$")
_OGBENCH_ENV = re.compile(r"^pointmaze-(medium|large|giant|teleport)-v0$")
# OGBench publishes antmaze-{medium,large,giant}-{navigate,stitch} and antmaze-{medium,large}-explore.
_ANT_DATASET = re.compile(r"^antmaze-(medium|large|giant)-(navigate|stitch|explore)-v0$")
_ANT_ENV = re.compile(r"^antmaze-(medium|large|giant)-v0$")
_GR_DATASET = re.compile(r"^PointMaze_(Medium|Large)-v3-(navigate|stitch|explore)$")
_GR_ENV = re.compile(r"^PointMaze_(Medium|Large)-v3$")


@dataclass(frozen=True)
class DatasetName:
    """A parsed dataset name: which backend, env and data-collection protocol."""

    name: str
    backend: Backend
    env_id: str
    maze: str  # medium | large | giant | teleport
    dataset_type: DatasetType
    robot: Robot = "point"

    @property
    def family(self) -> str:
        """`pointmaze` or `antmaze`: the key of the per-dataset hyperparameter table."""
        return f"{self.robot}maze"


def parse_dataset_name(name: str) -> DatasetName:
    """`pointmaze-medium-stitch-v0` (OGBench) or `PointMaze_Medium-v3-stitch` (gymnasium-robotics)."""
    if m := _OGBENCH_DATASET.match(name):
        maze, kind = m.group(1), m.group(2)
        return DatasetName(name, "ogbench", f"pointmaze-{maze}-v0", maze, kind)  # type: ignore[arg-type]
    if m := _ANT_DATASET.match(name):
        maze, kind = m.group(1), m.group(2)
        if kind == "explore" and maze == "giant":
            raise UnknownNameError(
                f"unknown dataset name '{name}': OGBench publishes no antmaze-giant-explore "
                "(antmaze explore sets: antmaze-{medium,large}-explore-v0)"
            )
        return DatasetName(name, "ogbench", f"antmaze-{maze}-v0", maze, kind, "ant")  # type: ignore[arg-type]
    if m := _GR_DATASET.match(name):
        maze, kind = m.group(1), m.group(2)
        return DatasetName(name, "gymnasium-robotics", f"PointMaze_{maze}-v3", maze.lower(), kind)  # type: ignore[arg-type]
    raise UnknownNameError(
        f"unknown dataset name '{name}': expected pointmaze-{{medium,large,giant,teleport}}-"
        f"{{navigate,stitch,explore}}-v0, antmaze-{{medium,large,giant}}-{{navigate,stitch}}-v0, "
        f"antmaze-{{medium,large}}-explore-v0 or PointMaze_{{Medium,Large}}-v3-{{navigate,stitch,explore}}"
    )


def parse_env_id(name: str) -> tuple[Backend, str]:
    """An env id, or a dataset name reduced to its env id."""
    if _OGBENCH_ENV.match(name) or _ANT_ENV.match(name):
        return "ogbench", name
    if _GR_ENV.match(name):
        return "gymnasium-robotics", name
    try:
        parsed = parse_dataset_name(name)
    except UnknownNameError:
        raise UnknownNameError(
            f"unknown environment '{name}': expected pointmaze-{{medium,large,giant,teleport}}-v0, "
            "antmaze-{medium,large,giant}-v0, PointMaze_{Medium,Large}-v3, or a dataset name of one"
        ) from None
    return parsed.backend, parsed.env_id


class MazeEnv:
    """One live environment. Subclasses wrap a backend; all arrays are float64 numpy."""

    backend: Backend
    env_id: str
    geometry: MazeGeometry
    obs_dim: int
    act_dim: int = 2
    goal_tol: float

    def reset_to(self, init_ij: tuple[int, int], goal_ij: tuple[int, int], seed: int) -> np.ndarray:
        raise NotImplementedError

    def reset_task(self, task_id: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
        """Reset to evaluation task `task_id` (1..5); returns (observation, goal observation)."""
        raise NotImplementedError

    def reset_pair(
        self, init_ij: tuple[int, int], goal_ij: tuple[int, int], seed: int
    ) -> tuple[np.ndarray, np.ndarray]:
        """Reset to start cell `init_ij` and goal cell `goal_ij` with the noise and success check of a task;
        returns (observation, goal observation)."""
        raise NotImplementedError

    def step(self, action: np.ndarray) -> tuple[np.ndarray, bool, bool]:
        """Returns (next observation, success, episode over by the time limit)."""
        raise NotImplementedError

    def sim_state(self) -> tuple[np.ndarray, np.ndarray]:
        """(qpos, qvel) of the current simulator state."""
        raise NotImplementedError

    def set_goal_cell(self, goal_ij: tuple[int, int]) -> None:
        raise NotImplementedError

    def goal_xy(self) -> np.ndarray:
        """The xy of the current goal (the success check's centre)."""
        raise NotImplementedError

    def replay(self, qpos: np.ndarray, qvel: np.ndarray, action: np.ndarray) -> np.ndarray:
        """Put the simulator in (qpos, qvel), apply `action`, return the resulting observation."""
        raise NotImplementedError

    def state_from_observation(self, obs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(qpos, qvel) for datasets that store no simulator state (the observation is the full state)."""
        raise NotImplementedError

    def close(self) -> None:
        self._env.close()

    _env: Any


class OgbenchMaze(MazeEnv):
    """OGBench's pointmaze and antmaze (one maze class in OGBench, with a point or an ant inside)."""

    backend: Backend = "ogbench"

    def __init__(self, env_id: str, max_episode_steps: int | None = None, terminate_at_goal: bool = False):
        import ogbench  # noqa: F401  (registers the env ids)

        kwargs: dict[str, Any] = {"terminate_at_goal": terminate_at_goal}
        if max_episode_steps is not None:
            kwargs["max_episode_steps"] = max_episode_steps
        self.env_id = env_id
        self._env = gym.make(env_id, **kwargs)
        u = self._env.unwrapped
        self._u = u
        unit = float(u._maze_unit)
        self.geometry = MazeGeometry(
            name=env_id,
            maze_map=np.asarray(u.maze_map, dtype=np.int64),
            x0=-float(u._offset_x),
            y0=-float(u._offset_y),
            dx=unit,
            dy=unit,
            tasks=tuple(MazeTask(k + 1, tuple(t["init_ij"]), tuple(t["goal_ij"])) for k, t in enumerate(u.task_infos)),
        )
        self.obs_dim = int(self._env.observation_space.shape[0])
        self.act_dim = int(self._env.action_space.shape[0])
        self.robot: Robot = "ant" if env_id.startswith("antmaze") else "point"
        self.nq = int(u.model.nq)
        self.goal_tol = float(u._goal_tol)

    def _seed(self, seed: int) -> None:
        # OGBench's start/goal/teleport noise reads the global generator; reset_model reads env.np_random
        # (seeded through reset(seed=...)), and the 5 settling steps sample the action space.
        np.random.seed(seed % 2**32)
        self._env.action_space.seed(seed)
        self._u.action_space.seed(seed)

    def reset_to(self, init_ij: tuple[int, int], goal_ij: tuple[int, int], seed: int) -> np.ndarray:
        self._seed(seed)
        task_info = {"init_ij": tuple(int(v) for v in init_ij), "goal_ij": tuple(int(v) for v in goal_ij)}
        obs, _ = self._env.reset(seed=seed % 2**32, options={"task_info": task_info})
        return np.asarray(obs, dtype=np.float64)

    def reset_task(self, task_id: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
        self._seed(seed)
        obs, info = self._env.reset(seed=seed % 2**32, options={"task_id": int(task_id)})
        return np.asarray(obs, dtype=np.float64), np.asarray(info["goal"], dtype=np.float64)

    def reset_pair(
        self, init_ij: tuple[int, int], goal_ij: tuple[int, int], seed: int
    ) -> tuple[np.ndarray, np.ndarray]:
        self._seed(seed)
        task_info = {"init_ij": tuple(int(v) for v in init_ij), "goal_ij": tuple(int(v) for v in goal_ij)}
        obs, info = self._env.reset(seed=seed % 2**32, options={"task_info": task_info})
        return np.asarray(obs, dtype=np.float64), np.asarray(info["goal"], dtype=np.float64)

    def step(self, action: np.ndarray) -> tuple[np.ndarray, bool, bool]:
        obs, _, terminated, truncated, info = self._env.step(action)
        return np.asarray(obs, dtype=np.float64), bool(info["success"]), bool(terminated or truncated)

    def sim_state(self) -> tuple[np.ndarray, np.ndarray]:
        return self._u.data.qpos.copy(), self._u.data.qvel.copy()

    def set_goal_cell(self, goal_ij: tuple[int, int]) -> None:
        self._u.set_goal(goal_ij=tuple(int(v) for v in goal_ij))

    def goal_xy(self) -> np.ndarray:
        return np.asarray(self._u.cur_goal_xy, np.float64).copy()

    def replay(self, qpos: np.ndarray, qvel: np.ndarray, action: np.ndarray) -> np.ndarray:
        self._u.set_state(np.asarray(qpos, np.float64), np.asarray(qvel, np.float64))
        obs = self._u.step(np.asarray(action, np.float64))[0]
        return np.asarray(obs, dtype=np.float64)

    def state_from_observation(self, obs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        if self.robot == "ant":  # the observation is the full state: qpos then qvel
            return np.asarray(obs[..., : self.nq], np.float64), np.asarray(obs[..., self.nq :], np.float64)
        return np.asarray(obs[..., :2], np.float64), np.zeros_like(obs[..., :2], dtype=np.float64)


class GymRoboticsPointMaze(MazeEnv):
    backend: Backend = "gymnasium-robotics"

    def __init__(self, env_id: str, max_episode_steps: int | None = None, terminate_at_goal: bool = False):
        import gymnasium_robotics

        gym.register_envs(gymnasium_robotics)
        kwargs: dict[str, Any] = {"continuing_task": not terminate_at_goal, "reset_target": False}
        if max_episode_steps is not None:
            kwargs["max_episode_steps"] = max_episode_steps
        self.env_id = env_id
        self._env = gym.make(env_id, **kwargs)
        u = self._env.unwrapped
        self._u = u
        maze = u.maze
        s = float(maze.maze_size_scaling)
        maze_map = np.asarray(maze.maze_map, dtype=np.int64)
        # gymnasium-robotics' Medium and Large grids are the same as OGBench's medium and large, so OGBench's
        # five evaluation tasks (cells) carry over; giant and teleport do not exist there.
        self.geometry = MazeGeometry(
            name=env_id,
            maze_map=maze_map,
            x0=0.5 * s - float(maze.x_map_center),
            y0=float(maze.y_map_center) - 0.5 * s,
            dx=s,
            dy=-s,
            tasks=_OGBENCH_TASKS.get(env_id, ()),
        )
        self.obs_dim = 4
        self.goal_tol = 0.45

    def reset_to(self, init_ij: tuple[int, int], goal_ij: tuple[int, int], seed: int) -> np.ndarray:
        options = {"reset_cell": np.asarray(init_ij), "goal_cell": np.asarray(goal_ij)}
        obs, _ = self._env.reset(seed=int(seed % 2**32), options=options)
        return np.asarray(obs["observation"], dtype=np.float64)

    def reset_task(self, task_id: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
        task = self.geometry.tasks[task_id - 1]
        return self.reset_pair(task.init_ij, task.goal_ij, seed)

    def reset_pair(
        self, init_ij: tuple[int, int], goal_ij: tuple[int, int], seed: int
    ) -> tuple[np.ndarray, np.ndarray]:
        obs = self.reset_to(init_ij, goal_ij, seed)
        goal = np.zeros(self.obs_dim)
        goal[:2] = self._u.goal
        return obs, goal

    def goal_xy(self) -> np.ndarray:
        return np.asarray(self._u.goal, np.float64).copy()

    def step(self, action: np.ndarray) -> tuple[np.ndarray, bool, bool]:
        obs, _, terminated, truncated, info = self._env.step(action)
        return (
            np.asarray(obs["observation"], np.float64),
            bool(info["success"]),
            bool(terminated or truncated),
        )

    def sim_state(self) -> tuple[np.ndarray, np.ndarray]:
        d = self._u.point_env.data
        return d.qpos.copy(), d.qvel.copy()

    def set_goal_cell(self, goal_ij: tuple[int, int]) -> None:
        xy = self._u.maze.cell_rowcol_to_xy(np.asarray(goal_ij))
        self._u.goal = self._u.add_xy_position_noise(xy)
        self._u.update_target_site_pos()

    def replay(self, qpos: np.ndarray, qvel: np.ndarray, action: np.ndarray) -> np.ndarray:
        pe = self._u.point_env
        pe.set_state(np.asarray(qpos, np.float64), np.asarray(qvel, np.float64))
        obs = pe.step(np.asarray(action, np.float64))[0]
        return np.asarray(obs, dtype=np.float64)

    def state_from_observation(self, obs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return np.asarray(obs[..., :2], np.float64), np.asarray(obs[..., 2:4], np.float64)


_OGBENCH_TASKS: dict[str, tuple[MazeTask, ...]] = {
    "PointMaze_Medium-v3": (
        MazeTask(1, (1, 1), (6, 6)),
        MazeTask(2, (6, 1), (1, 6)),
        MazeTask(3, (5, 3), (4, 2)),
        MazeTask(4, (6, 5), (6, 1)),
        MazeTask(5, (2, 6), (1, 1)),
    ),
    "PointMaze_Large-v3": (
        MazeTask(1, (1, 1), (7, 10)),
        MazeTask(2, (5, 4), (7, 1)),
        MazeTask(3, (7, 4), (1, 10)),
        MazeTask(4, (3, 8), (5, 4)),
        MazeTask(5, (1, 1), (5, 4)),
    ),
}


def make_env(name: str, max_episode_steps: int | None = None, terminate_at_goal: bool = False) -> MazeEnv:
    """Build an env from an env id or a dataset name (see `parse_env_id`)."""
    backend, env_id = parse_env_id(name)
    cls = OgbenchMaze if backend == "ogbench" else GymRoboticsPointMaze
    return cls(env_id, max_episode_steps=max_episode_steps, terminate_at_goal=terminate_at_goal)


_GEOMETRY_CACHE: dict[str, MazeGeometry] = {}


def maze_geometry(name: str) -> MazeGeometry:
    """Geometry of a maze (built once per process; creating the env is what costs an fd)."""
    _, env_id = parse_env_id(name)
    if env_id not in _GEOMETRY_CACHE:
        env = make_env(env_id)
        _GEOMETRY_CACHE[env_id] = env.geometry
        env.close()
    return _GEOMETRY_CACHE[env_id]
