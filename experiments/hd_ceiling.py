"""How far does an HD cell's controller get when the plan is perfect? The planner's share and the controller's.

    python experiments/hd_ceiling.py runs/repro-pm/large/{original,scots}/hd-s{0,1,2} --env pointmaze-large-v0 \
        --episodes 10 --out bench/results/hd/hd_ceiling_large.json
    python experiments/hd_ceiling.py --controllers RUN/crl-s0-300k/step-{22000,100000} RUN/crl-s0-300k \
        --env antmaze-large-v0 --episodes 10 --out ceiling.json      # a controller's budget curve, no HD needed

HD's success is bounded twice: by its plans (do they lead through the corridors?) and by its controller (does
it reach the subgoals it is sent to?). For each HD checkpoint this evaluates its own controller, executed
exactly as HD executes it (`HDPlanner.act`: the goal is the observation with the plan point's xy, the pointer
starts `pointer_step` points ahead and moves on by `pointer_step` within `goal_tol`, replanning every
`replan_every` steps), but following the maze's shortest path instead of the diffusion plan: the BFS cells from
the current cell to the goal's (OGBench's oracle rule, `MazeGeometry.oracle_next_cell`), their centres, then
the goal, walked every `--spacing` units (the data's own step: a dense plan point per environment step). The
maze map is read only here: this is an upper bound on what HD with this controller can do, not a planner.

Same episodes as the cell's record (5 tasks x N, the validation protocol's evaluation seed 1000 + training seed:
a ceiling chooses budgets, so it never reads the test protocol; the SCoTS step budget); the cell's own success
(its `eval-<env>.json`, the diffusion plans) is printed beside it when N matches. `--controllers` takes GCRL
checkpoints instead (HD's controller trained alone, e.g. the snapshots of one long training): each follows the
BFS plans with the execution settings of HD's `--profile` for its dataset. A controller that `--out` already
holds, measured on the same checkpoint (config hash, steps) with the same settings, is kept with the stamp of
the run that measured it (`--redo` evaluates it again): a curve run again after its training went on evaluates
the new snapshots only.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

import numpy as np
import torch
from rich.console import Console
from rich.table import Table

from scots_core.agents.checkpoint import load_trained
from scots_core.agents.hd import HDConfig, HDPlanner
from scots_core.atomic import atomic_write_json
from scots_core.envs import make_env, maze_geometry
from scots_core.evaluate import episode_plan, run_episodes, summarize
from scots_core.experiment import checkpoint_step_budget, step_budget
from scots_core.mazes import MazeGeometry
from scots_core.metrics import densify
from scots_core.profiles import PROFILES
from scots_core.provenance import stamp
from scots_core.suites import tuning_protocol


def bfs_plan(geo: MazeGeometry, xy: np.ndarray, goal_xy: np.ndarray, spacing: float) -> np.ndarray:
    """Dense xy polyline [T, 2] from `xy` to `goal_xy` along the maze's shortest cell path: the centres of the
    cells the oracle moves through after the current one, then the goal, with points at most `spacing` apart
    (both ends kept). From a cell that cannot reach the goal's (or outside the maze), straight to the goal."""
    cur, goal = geo.cell_of(float(xy[0]), float(xy[1])), geo.cell_of(float(goal_xy[0]), float(goal_xy[1]))
    corners = [np.asarray(xy, np.float64)]
    if cur >= 0 and goal >= 0:
        for _ in range(geo.num_free):  # a shortest path visits each cell at most once
            nxt = int(geo.oracle_next_cell[goal, cur])
            if nxt < 0 or nxt == cur:
                break
            cur = nxt
            if cur == goal:
                break
            corners.append(geo.cell_centres[cur])
    corners.append(np.asarray(goal_xy, np.float64))
    return densify(np.stack(corners), spacing)


class BFSPlanHD(HDPlanner):
    """`HDPlanner` whose plans are the maze's shortest path (`bfs_plan`) instead of diffusion samples; the
    controller and the execution (pointer, tolerance, replanning) are HD's own (`high`/`low` may be None: no
    diffusion level is read, and with `skip_outside` off no support either)."""

    def __init__(self, high: Any, low: Any, controller: Any, cfg: HDConfig, geo: MazeGeometry, spacing: float):
        super().__init__(high, low, controller, cfg)
        self.geo, self.spacing = geo, spacing

    def plan_many(
        self, xy: np.ndarray, goal_xy: np.ndarray, rngs: list[np.random.Generator], obs: np.ndarray
    ) -> list[np.ndarray]:
        return [bfs_plan(self.geo, a, b, self.spacing) for a, b in zip(xy, goal_xy, strict=True)]


def follow_bfs(
    planner: BFSPlanHD, env_name: str, episodes: int, seed: int, max_steps: int
) -> dict[str, dict[str, Any] | float]:
    """`planner` on OGBench's 5 tasks x `episodes` (in an env of its own, closed after): success overall and
    per task, and the mean episode length per task."""
    env = make_env(env_name, max_episode_steps=max_steps, terminate_at_goal=True)
    try:
        results = run_episodes(planner, env, episode_plan([1, 2, 3, 4, 5], episodes), seed, max_steps)
    finally:
        env.close()
    summary = summarize(results)
    return {
        "success": summary["success"],
        "per_task": {t: v["success"] for t, v in summary["tasks"].items()},
        "length_mean": {t: v["length_mean"] for t, v in summary["tasks"].items()},
    }


def execution(cfg: HDConfig) -> dict[str, Any]:
    return {k: getattr(cfg, k) for k in ("pointer_step", "goal_tol", "replan_every")}


def ceiling(ck: Path, env_name: str, episodes: int, spacing: float, max_steps: int | None) -> dict[str, Any]:
    """One HD checkpoint's controller following BFS plans: the summary, with its cell's own record beside it.
    `max_steps` None: the budget of the cell's record (else the cell's HD budget, `experiment.step_budget`)."""
    own_path = ck / f"eval-{env_name}.json"
    own = json.loads(own_path.read_text()) if own_path.exists() else None
    if max_steps is None:
        max_steps = int(own["max_steps"]) if own and "max_steps" in own else checkpoint_step_budget(ck)
    trained = load_trained(ck, "cpu")
    if not isinstance(trained.cfg, HDConfig):
        raise SystemExit(f"{ck} is a {trained.cfg.agent} checkpoint, not HD")
    hd = trained.policy()
    assert isinstance(hd, HDPlanner)
    seed = tuning_protocol().eval_seed(int(json.loads((ck / "config.json").read_text()).get("seed", 0)))
    planner = BFSPlanHD(hd.high, hd.low, hd.controller, hd.cfg, maze_geometry(env_name), spacing)
    same = own is not None and own.get("episodes") == 5 * episodes and own.get("seed", seed) == seed
    return {
        "bfs_plans": follow_bfs(planner, env_name, episodes, seed, max_steps),
        "own_plans": (
            {"success": own["success"], "per_task": {t: v["success"] for t, v in own["tasks"].items()}}
            if same and own is not None
            else None
        ),
        "controller": trained.cfg.controller.agent,
        "execution": execution(trained.cfg),
        "eval": {"episodes": episodes, "seed": seed, "max_steps": max_steps, "spacing": spacing},
    }


def controller_ceiling(
    ctrl: Path,
    env_name: str,
    episodes: int,
    spacing: float,
    max_steps: int | None,
    profile: str,
    previous: dict[str, Any] | None = None,
) -> dict[str, Any]:
    """A GCRL checkpoint (HD's controller, trained alone: `scots train crl|gciql`) following BFS plans with the
    execution settings of HD's `profile` for the controller's dataset (skip_outside off: no planner here). The
    budget curve of a controller: its snapshots `OUT/step-N` evaluated one by one. `previous`: this
    checkpoint's result from an earlier run, returned as it is when it was measured on the same checkpoint
    (config hash and steps) with the same execution and evaluation settings (episodes are deterministic)."""
    from scots_core.agents import agent_config

    saved = json.loads((ctrl / "config.json").read_text())
    dataset = saved["datasets"][0]
    cfg = agent_config("hd", profile, dataset, {"controller": {"agent": saved["agent"]}})  # type: ignore[arg-type]
    assert isinstance(cfg, HDConfig)
    cfg = cfg.model_copy(update={"skip_outside": False})
    max_steps = max_steps or step_budget("hd", dataset)
    seed = tuning_protocol().eval_seed(int(saved.get("seed", 0)))
    head = {
        "controller": saved["agent"],
        "controller_steps": saved["config"]["steps"],
        "controller_seed": saved.get("seed"),
        "controller_config_hash": saved.get("config_hash"),
        "execution": execution(cfg),
        "eval": {
            "protocol": "validation",
            "episodes": episodes,
            "seed": seed,
            "max_steps": max_steps,
            "spacing": spacing,
        },
    }
    if previous is not None and head["controller_config_hash"] is not None:
        if all(previous.get(k) == v for k, v in head.items()) and "bfs_plans" in previous:
            return previous
    agent = load_trained(ctrl, "cpu").agent
    if agent is None:
        raise SystemExit(f"{ctrl} is an HD checkpoint: pass it as a positional checkpoint")
    planner = BFSPlanHD(None, None, agent, cfg, maze_geometry(env_name), spacing)
    return {"bfs_plans": follow_bfs(planner, env_name, episodes, seed, max_steps), "own_plans": None, **head}


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("checkpoints", nargs="*", type=Path, help="HD checkpoint directories")
    p.add_argument(
        "--controllers",
        nargs="+",
        type=Path,
        default=[],
        help="GCRL checkpoint directories (CRL/GCIQL, e.g. a training's step-N snapshots) to follow BFS plans "
        "with HD's --profile execution settings, without an HD checkpoint",
    )
    p.add_argument("--profile", default="cpu", choices=PROFILES, help="HD profile (--controllers)")
    p.add_argument("--env", default="pointmaze-large-v0")
    p.add_argument("--episodes", type=int, default=10, help="episodes per task")
    p.add_argument("--spacing", type=float, default=0.2, help="xy units between dense plan points")
    p.add_argument("--max-steps", type=int, default=None, help="step budget (default: the cell's record's)")
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--out", type=Path)
    p.add_argument(
        "--redo",
        action="store_true",
        help="evaluate every controller again, even those --out already holds with equal settings",
    )
    args = p.parse_args(argv)
    if args.spacing <= 0 or args.episodes <= 0:
        p.error("--spacing and --episodes must be positive")
    if not args.checkpoints and not args.controllers:
        p.error("give HD checkpoint directories or --controllers")
    provenance = stamp()
    torch.set_num_threads(args.threads)
    earlier: dict[str, Any] = {}
    if args.out and args.out.exists() and not args.redo:  # a resumed curve keeps what it measured already
        old = json.loads(args.out.read_text())
        if old.get("env") == args.env:
            measured = {k: old[k] for k in ("commit", "command", "date", "machine") if k in old}
            earlier = {k: {"measured": measured, **r} for k, r in old.get("results", {}).items()}
    results = {str(ck): ceiling(ck, args.env, args.episodes, args.spacing, args.max_steps) for ck in args.checkpoints}
    for ck in args.controllers:
        prev = earlier.get(str(ck))
        r = controller_ceiling(ck, args.env, args.episodes, args.spacing, args.max_steps, args.profile, prev)
        if r is prev:
            print(f"{ck}: kept from {args.out} (measured {r['measured'].get('date')}, {r['measured'].get('commit')})")
        else:
            r = {"measured": provenance, **r}
        results[str(ck)] = r
        if args.out:  # what has landed, after every checkpoint
            atomic_write_json(
                args.out, {**provenance, "env": args.env, "results": results, "complete": False}, indent=1
            )
    table = Table(
        title=f"HD's controller on {args.env}: its own plans vs the maze's shortest path ({args.episodes}/task)"
    )
    for col in ("checkpoint", "controller", "own plans", "BFS plans", "BFS per task"):
        table.add_column(col)
    for name, r in results.items():
        own = r["own_plans"]
        per = " / ".join(f"{100 * v:.0f}" for v in r["bfs_plans"]["per_task"].values())
        own_s = f"{100 * own['success']:.0f} %" if own else "–"
        table.add_row(name, r["controller"], own_s, f"{100 * r['bfs_plans']['success']:.0f} %", per)
    Console(width=160).print(table)
    if args.out:
        atomic_write_json(args.out, {**provenance, "env": args.env, "results": results, "complete": True}, indent=1)
        print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
