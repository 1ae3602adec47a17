"""MuJoCo evaluation on OGBench's 5 tasks: success from the env, per task and overall.

An episode is (task_id, index). Its env reset seed and its policy randomness (HD's diffusion noise) come
from SeedSequence([seed, task_id, index]) only. A worker steps up to `batch` episodes in lockstep, one env
each (reused across episodes), with one batched policy forward per step (`run_lockstep`); since a forward's
rows do not change each other's bits (`agents.policy.ROW_FLOOR`), any split of the episodes into chunks, run in
any order by any number of workers at any batch size, gives the same results.
An episode ends at the first step whose `info['success']` is 1 (the env terminates at the goal) or after
`max_steps` steps (OGBench: 1000 for every pointmaze size; the SCoTS code gives HD 2000 on giant).
"""

from __future__ import annotations

import multiprocessing as mp
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from scots_core.agents import Policy, load_policy
from scots_core.agents.checkpoint import check_controller, check_planning
from scots_core.agents.policy import BatchPolicy, as_batch_policy
from scots_core.device import DeviceLike, resolve_device
from scots_core.envs import MazeEnv, make_env
from scots_core.expert import AntExpert, load_expert
from scots_core.fingerprint import eval_fingerprint
from scots_core.suites import SUITES, Pair, Suite, heldout_pairs


@dataclass(frozen=True)
class Episode:
    task_id: int  # OGBench's task id; in a held-out suite, the pair's number (1..N)
    index: int
    pair: Pair | None = None  # held-out suites: the (start, goal) cells this episode resets to


HELDOUT_STREAM = 0x4E1D  # held-out episodes draw from SeedSequence([seed, HELDOUT_STREAM, pair, index])


@dataclass
class EpisodeResult:
    task_id: int
    index: int
    success: bool
    length: int  # steps taken (= max_steps when it failed)
    path: list[list[float]] | None  # xy per step, kept for the first few episodes of each task (plots)


class OraclePolicy:
    """The data-collection expert: towards OGBench's BFS subgoal, straight to the goal inside its cell.

    Point: the unit vector itself. Ant: the walking expert commanded with that unit vector (the observation is
    the ant's qpos + qvel), plus Gaussian action noise of std `noise` drawn from the episode's generator.
    An upper reference for any learned policy, and a check of the evaluation loop."""

    def __init__(self, env: MazeEnv, expert: AntExpert | None = None, noise: float = 0.0):
        self.geo = env.geometry
        self.goal = np.zeros(2)
        self.goal_cell = -1
        self.expert = expert
        self.noise = noise
        self.rng = np.random.default_rng(0)
        self.nq = getattr(env, "nq", 2)

    def reset(self, goal: np.ndarray, rng: np.random.Generator) -> None:
        self.goal = np.asarray(goal[:2], np.float64)
        self.goal_cell = self.geo.cell_of(self.goal[0], self.goal[1])
        self.rng = rng

    def act(self, obs: np.ndarray) -> np.ndarray:
        xy = obs[:2]
        cur = self.geo.cell_of(xy[0], xy[1])
        target = (
            self.goal
            if cur == self.goal_cell or cur < 0
            else self.geo.cell_centres[self.geo.oracle_next_cell[self.goal_cell, cur]]
        )
        delta = target - xy
        direction = delta / (np.linalg.norm(delta) + 1e-6)
        if self.expert is None:
            action = direction
        else:
            action = self.expert.act(np.concatenate([obs[2 : self.nq], obs[self.nq :], direction]))
        if self.noise > 0:
            action = action + self.rng.normal(0.0, self.noise, size=action.shape)
        return np.clip(action, -1.0, 1.0)


def episode_plan(tasks: Sequence[int], episodes: int) -> list[Episode]:
    return [Episode(t, i) for t in tasks for i in range(episodes)]


@dataclass(frozen=True)
class EvalPlan:
    """The episodes of one evaluation, its goal suite's record and its protocol fingerprint."""

    episodes: list[Episode]
    suite: dict[str, Any]
    fingerprint: dict[str, Any]


def suite_plan(
    suite: Suite, env_name: str, episodes: int, tasks: Sequence[int], pairs: int, suite_seed: int
) -> tuple[list[Episode], dict[str, Any]]:
    """The episodes of a goal suite (`scots_core.suites`) and what its record keeps of it: `ogbench`, `episodes`
    per task of `tasks`; `heldout`, one episode per pair of `pairs` drawn with `suite_seed` on `env_name`'s maze
    (the record lists the pairs; only this suite reads the maze, so planning OGBench's tasks builds no env)."""
    if suite == "ogbench":
        return episode_plan(tasks, episodes), {"name": "ogbench", "tasks": list(tasks)}
    if suite != "heldout":
        raise ValueError(f"suite '{suite}' is not one of {', '.join(SUITES)}")
    from scots_core.envs import maze_geometry

    drawn = heldout_pairs(maze_geometry(env_name), pairs, suite_seed)
    plan = [Episode(k + 1, 0, p) for k, p in enumerate(drawn)]
    record = {"name": "heldout", "suite_seed": int(suite_seed), "pairs": [[list(a), list(b)] for a, b in drawn]}
    return plan, record


def evaluation_plan(
    checkpoint: Path | None,
    env_name: str,
    seed: int,
    max_steps: int,
    episodes: int = 50,
    tasks: Sequence[int] = (1, 2, 3, 4, 5),
    suite: Suite = "ogbench",
    pairs: int = 50,
    suite_seed: int = 0,
    planning: dict[str, Any] | None = None,
    controller: dict[str, Any] | None = None,
) -> EvalPlan:
    """What an evaluation of `checkpoint` (None: the oracle) runs and what its record says it ran: the suite's
    episodes and record, and the fingerprint (`scots_core.fingerprint`; `controller`: the record of a
    controller that replaces an HD's own). The CLI, the reproduction and the service's evaluate job all build
    their evaluation here."""
    plan, record = suite_plan(suite, env_name, episodes, tasks, pairs, suite_seed)
    per_task = episodes if suite == "ogbench" else len(plan)
    fp = eval_fingerprint(checkpoint, record, seed, per_task, max_steps, planning, controller)
    return EvalPlan(plan, record, fp)


def parse_tasks(spec: str) -> list[int]:
    """`1-5`, `2`, `1,3,5` or `1-2,5` -> sorted task ids, each in 1..5."""
    out: set[int] = set()
    for part in spec.split(","):
        part = part.strip()
        lo, _, hi = part.partition("-")
        try:
            a, b = int(lo), int(hi or lo)
        except ValueError:
            raise ValueError(f"tasks: '{spec}' is not like 1-5 or 1,3") from None
        if not 1 <= a <= b <= 5:
            raise ValueError(f"tasks: '{part}' is outside 1..5")
        out.update(range(a, b + 1))
    return sorted(out)


def _episode_seeds(ep: Episode, seed: int) -> tuple[int, np.random.Generator]:
    """An episode's env reset seed and policy generator: SeedSequence([seed, task, index]) (held-out pairs:
    [seed, HELDOUT_STREAM, pair, index]), whatever else runs."""
    stream = [ep.task_id, ep.index] if ep.pair is None else [HELDOUT_STREAM, ep.task_id, ep.index]
    env_seed, policy_seed = np.random.SeedSequence([seed, *stream]).spawn(2)
    return int(env_seed.generate_state(1)[0]), np.random.default_rng(policy_seed)


def run_lockstep(
    policy: Policy | BatchPolicy,
    envs: Sequence[MazeEnv],
    episodes: Sequence[Episode],
    seed: int,
    max_steps: int,
    keep_paths: int = 2,
    make_policy: Callable[[], Policy] | None = None,
    on_result: Callable[[EpisodeResult], None] | None = None,
) -> list[EpisodeResult]:
    """Roll out `episodes` with one env per slot, `len(envs)` episodes at a time in lockstep: each step asks
    the policy once for the actions of every live episode (`BatchPolicy.act_batch`), and a slot whose episode
    ends takes the next one. A plain `Policy` is driven per slot (`agents.policy.as_batch_policy`; slots past
    the first need `make_policy`). Results come back in `episodes`' order; each is what that episode gives alone
    (`agents.policy`: the forwards' rows are independent). `on_result` sees each as its episode ends."""
    batch = as_batch_policy(policy, make_policy)
    queue = list(enumerate(episodes))
    results: dict[int, EpisodeResult] = {}
    live: dict[int, list[Any]] = {}  # slot -> [order, episode, obs, steps, path]

    def begin(slot: int) -> None:
        order, ep = queue.pop(0)
        reset_seed, rng = _episode_seeds(ep, seed)
        env = envs[slot]
        obs, goal = env.reset_task(ep.task_id, reset_seed) if ep.pair is None else env.reset_pair(*ep.pair, reset_seed)
        batch.start(slot, goal, rng)
        live[slot] = [order, ep, obs, 0, [obs[:2].tolist()] if ep.index < keep_paths else None]

    for slot in range(min(len(envs), len(queue))):
        begin(slot)
    while live:
        slots = np.array(sorted(live), np.int64)
        actions = batch.act_batch(slots, np.stack([live[int(s)][2] for s in slots]))
        for s, action in zip(slots.tolist(), actions, strict=True):
            state = live[s]
            obs, success, time_up = envs[s].step(np.clip(action, -1.0, 1.0))
            state[2], state[3] = obs, state[3] + 1
            if state[4] is not None:
                state[4].append(obs[:2].tolist())
            if success or time_up or state[3] >= max_steps:
                ep = state[1]
                results[state[0]] = EpisodeResult(ep.task_id, ep.index, bool(success), state[3], state[4])
                if on_result is not None:
                    on_result(results[state[0]])
                del live[s]
                if queue:
                    begin(s)
    return [results[k] for k in range(len(episodes))]


def run_episodes(
    policy: Policy | BatchPolicy,
    env: MazeEnv,
    episodes: Sequence[Episode],
    seed: int,
    max_steps: int,
    keep_paths: int = 2,
) -> list[EpisodeResult]:
    """Roll out `episodes` one after another on the one `env` (`run_lockstep` with one slot)."""
    return run_lockstep(policy, [env], episodes, seed, max_steps, keep_paths)


def summarize(results: Sequence[EpisodeResult]) -> dict[str, Any]:
    """Overall and per-task success rate and episode lengths (OGBench's overall = mean over tasks)."""
    tasks = sorted({r.task_id for r in results})
    per_task = {}
    for t in tasks:
        rs = [r for r in results if r.task_id == t]
        lengths = [r.length for r in rs]
        per_task[str(t)] = {
            "success": float(np.mean([r.success for r in rs])),
            "episodes": len(rs),
            "length_mean": float(np.mean(lengths)),
            "length_success_mean": float(np.mean([r.length for r in rs if r.success]))
            if any(r.success for r in rs)
            else None,
        }
    return {
        "success": float(np.mean([v["success"] for v in per_task.values()])) if per_task else 0.0,
        "episodes": len(results),
        "tasks": per_task,
    }


def oracle_success(
    expert: AntExpert,
    env_id: str,
    episodes_per_task: int = 4,
    max_steps: int = 1000,
    noise: float = 0.2,
    seed: int = 0,
    progress: Callable[[int, int], None] | None = None,
) -> dict[str, float]:
    """Success of the expert driven by the BFS oracle (OGBench's collection policy) on the 5 evaluation tasks,
    through the evaluation loop every agent is scored with (`run_episodes`)."""
    env = make_env(env_id, max_episode_steps=max_steps, terminate_at_goal=True)
    policy = OraclePolicy(env, expert=expert, noise=noise)
    results = []
    plan = episode_plan(range(1, 6), episodes_per_task)
    try:
        for n, ep in enumerate(plan):
            results += run_episodes(policy, env, [ep], seed, max_steps, keep_paths=0)
            if progress is not None:
                progress(n + 1, len(plan))
    finally:
        env.close()
    summary = summarize(results)
    out = {f"oracle/task{t}_success": float(v["success"]) for t, v in summary["tasks"].items()}
    out["oracle/success"] = float(summary["success"])
    out["oracle/length_mean"] = float(np.mean([r.length for r in results]))
    return out


_WORKER: dict[str, Any] = {}
ORACLE = "oracle"  # the checkpoint name that evaluates `OraclePolicy` (with the shipped expert on antmaze)
EVAL_BATCH = 32  # episodes a worker steps in lockstep by default, one env each (created as first needed)


def _worker_init(
    checkpoint: str,
    env_name: str,
    max_steps: int,
    threads: int,
    device: str | None = None,
    planning: dict[str, Any] | None = None,
    controller: str | None = None,
) -> None:
    import torch

    torch.set_num_threads(threads)
    env = make_env(env_name, max_episode_steps=max_steps, terminate_at_goal=True)
    _WORKER.update(envs=[env], env_name=env_name, max_steps=max_steps, make_policy=None)
    if checkpoint == ORACLE:
        expert = load_expert() if getattr(env, "robot", "point") == "ant" else None
        _WORKER["policy"] = OraclePolicy(env, expert=expert)
        _WORKER["make_policy"] = lambda: OraclePolicy(env, expert=expert)
    else:
        _WORKER["policy"] = load_policy(Path(checkpoint), device, planning, Path(controller) if controller else None)


def worker_envs(envs: list[MazeEnv], count: int, env_name: str, max_steps: int) -> list[MazeEnv]:
    """The first `count` of `envs`, creating the missing ones (kept in `envs` for reuse: OGBench leaks a temp
    file and a descriptor per env created)."""
    while len(envs) < count:
        envs.append(make_env(env_name, max_episode_steps=max_steps, terminate_at_goal=True))
    return envs[:count]


def _worker_close() -> None:
    for env in _WORKER.pop("envs", []):
        env.close()


def _worker_run(
    args: tuple[list[Episode], int, int, int, int], on_result: Callable[[EpisodeResult], None] | None = None
) -> list[EpisodeResult]:
    episodes, seed, max_steps, keep, batch = args
    envs = worker_envs(_WORKER["envs"], max(1, min(batch, len(episodes))), _WORKER["env_name"], _WORKER["max_steps"])
    return run_lockstep(_WORKER["policy"], envs, episodes, seed, max_steps, keep, _WORKER["make_policy"], on_result)


def evaluate_checkpoint(
    checkpoint: Path,
    env_name: str,
    episodes: int,
    tasks: Sequence[int] = (1, 2, 3, 4, 5),
    seed: int = 0,
    max_steps: int = 1000,
    workers: int = 1,
    keep_paths: int = 2,
    progress: Callable[[int, int], None] | None = None,
    device: DeviceLike = None,
    planning: dict[str, Any] | None = None,
    controller: Path | None = None,
    suite: Suite = "ogbench",
    pairs: int = 50,
    suite_seed: int = 0,
    batch: int = EVAL_BATCH,
) -> tuple[dict[str, Any], list[EpisodeResult]]:
    """Evaluate a checkpoint directory; `workers` > 1 runs episode chunks in that many processes, each stepping
    up to `batch` episodes in lockstep (`run_lockstep`; the results do not depend on either). The policy
    runs on `device` (`scots_core.device`, resolved here so a missing GPU fails before any process starts);
    `planning` overrides an HD checkpoint's planning-time settings and `controller` (a GCIQL or CRL checkpoint
    directory) its low-level controller, both checked here, before any episode. `suite`: OGBench's `tasks`
    with `episodes` each, or `pairs` held-out pairs drawn with `suite_seed` (`scots_core.suites`), one
    episode each. The summary carries the suite's record and the protocol fingerprint (`scots_core.fingerprint`)."""
    dev = str(resolve_device(device))
    if planning and checkpoint != Path(ORACLE):
        check_planning(checkpoint, planning)  # a bad key or value fails now, not in every worker
    if controller is not None and checkpoint == Path(ORACLE):
        raise ValueError("--controller: the oracle has no controller to replace")
    ctrl_record = check_controller(checkpoint, controller) if controller is not None else None
    ctrl = str(controller) if controller is not None else None
    ck = None if checkpoint == Path(ORACLE) else checkpoint
    ev = evaluation_plan(
        ck, env_name, seed, max_steps, episodes, tasks, suite, pairs, suite_seed, planning, ctrl_record
    )
    plan = ev.episodes
    t0 = time.perf_counter()
    results: list[EpisodeResult] = []
    if batch < 1:
        raise ValueError(f"batch: {batch} episodes in lockstep; give at least 1")
    if workers <= 1:
        _worker_init(str(checkpoint), env_name, max_steps, 1, dev, planning, ctrl)
        done = [0]

        def tick(_: EpisodeResult) -> None:
            done[0] += 1
            if progress is not None:
                progress(done[0], len(plan))

        try:
            results += _worker_run((plan, seed, max_steps, keep_paths, batch), tick)
        finally:
            _worker_close()
    else:
        chunks = [plan[i::workers] for i in range(workers)]
        ctx = mp.get_context("spawn")  # MuJoCo envs and torch threads do not survive fork
        with ctx.Pool(workers, _worker_init, (str(checkpoint), env_name, max_steps, 1, dev, planning, ctrl)) as pool:
            for part in pool.imap_unordered(_worker_run, [(c, seed, max_steps, keep_paths, batch) for c in chunks]):
                results += part
                if progress is not None:
                    progress(len(results), len(plan))
    results.sort(key=lambda r: (r.task_id, r.index))
    summary = summarize(results)
    elapsed = time.perf_counter() - t0
    summary.update(
        env=env_name,
        seed=seed,
        max_steps=max_steps,
        workers=workers,
        batch=batch,
        device=dev,
        seconds=elapsed,
        episodes_per_s=len(results) / elapsed if elapsed > 0 else 0.0,
    )
    if planning:
        summary["planning"] = dict(planning)  # part of the record: it changes what the cell measures
    if ctrl_record is not None:
        summary["controller"] = ctrl_record  # so is who followed the plans
    summary.update(suite=ev.suite, fingerprint=ev.fingerprint)
    return summary, results


def rollout_paths(results: Sequence[EpisodeResult]) -> dict[int, list[tuple[list[list[float]], bool]]]:
    """task id -> [(xy path, success)] of the episodes whose path was kept (for `plots.plot_rollouts`)."""
    paths: dict[int, list[tuple[list[list[float]], bool]]] = {}
    for r in results:
        if r.path is not None:
            paths.setdefault(r.task_id, []).append((r.path, r.success))
    return paths


def results_json(results: Sequence[EpisodeResult]) -> list[dict[str, Any]]:
    return [{k: v for k, v in asdict(r).items() if k != "path"} for r in results]


def write_report(
    summary: dict[str, Any], results: Sequence[EpisodeResult], json_path: Path, png_path: Path, title: str, env: str
) -> None:
    """The evaluation's files: JSON (summary + one row per episode) and the rollout PNG, each written to a
    temp file and renamed into place."""
    from scots_core.atomic import atomic_write, atomic_write_json
    from scots_core.envs import maze_geometry
    from scots_core.plots import plot_rollouts

    title = f"{title}: success {summary['success']:.2f}"
    atomic_write(png_path, lambda p: plot_rollouts(rollout_paths(results), maze_geometry(env), p, title=title), ".png")
    atomic_write_json(json_path, {**summary, "episodes_detail": results_json(results)}, indent=2)
