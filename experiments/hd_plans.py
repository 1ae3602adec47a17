"""Are a Hierarchical Diffuser's plans physically possible? Plans sampled for OGBench's 5 tasks, judged on the grid.

    python experiments/hd_plans.py runs/repro/large/original/hd-s0 runs/repro/large/scots/hd-s0 \
        runs/repro-v2/large/scots/hd-s0 --env pointmaze-large-v0 --out bench/results/hd_plans_large.json

For each HD checkpoint, sample `--plans` dense plans per task from the task's start cell centre to its goal
cell centre (what the planner does at step 0 of an episode) and measure them with
`scots_core.metrics.path_metrics`: points in walls, moves between cells that are not neighbours (through a
wall), plans free of both, subgoals in walls, step lengths, detour (cell moves over the BFS distance) and
the BFS progress of the first `--lookahead` points (the part executed before the first replan). As a
reference, windows of the same length drawn from the checkpoint's own training data get the same wall and
step measures (a planner cannot be expected to be more physical than its data). The checkpoint's
evaluation success, when its `eval-<env>.json` exists, is printed beside them.

The table of docs/results/hd-plans.md (`bench/results/hd_plans_{medium,large}.json`):
    python experiments/hd_plans.py runs/repro/medium/{original,scots}/hd-s{0,1,2} --env pointmaze-medium-v0 \
        --out bench/results/hd_plans_medium.json
    python experiments/hd_plans.py runs/repro/large/{original,scots}/hd-s{0,1,2} runs/repro-v2/large/scots/hd-s0 \
        runs/hd-exp/v2-start-s0 --env pointmaze-large-v0 --out bench/results/hd_plans_large.json
"""

from __future__ import annotations

import argparse
import functools
import json
from pathlib import Path
from typing import Any

import numpy as np
import torch
from rich.console import Console
from rich.table import Table

from scots_core.agents.checkpoint import load_trained
from scots_core.agents.hd import HDConfig, HDPlanner
from scots_core.datasets import Dataset, concat, load_npz
from scots_core.envs import maze_geometry
from scots_core.metrics import path_metrics


@functools.cache
def _training_data(paths: tuple[str, ...]) -> Dataset:
    """A checkpoint's training datasets, concatenated (loaded once for the checkpoints that share them)."""
    return concat([load_npz(p) for p in paths])


def data_windows(paths: list[str], length: int, n: int, seed: int) -> np.ndarray:
    """n random xy windows of `length` rows, each inside one episode of the concatenated datasets."""
    ds = _training_data(tuple(paths))
    starts = ds.window_starts(length)
    if not len(starts):
        raise ValueError(f"no episode holds {length} rows")
    pick = np.random.default_rng(seed).choice(starts, size=n, replace=len(starts) < n)
    return ds.windows(length, starts=pick)[..., :2]


def judge(ck: Path, env: str, plans_per_task: int, lookahead: int, seed: int, plan_samples: int = 1) -> dict[str, Any]:
    trained = load_trained(ck, planning={"plan_samples": plan_samples} if plan_samples > 1 else None)
    if trained.hd is None:
        raise SystemExit(f"{ck}: not an HD checkpoint")
    assert isinstance(trained.cfg, HDConfig)
    planner = HDPlanner(*trained.hd, trained.cfg)
    n = trained.cfg.plan_samples
    geo = maze_geometry(env)
    rng = np.random.default_rng(seed)
    all_plans, per_task = [], {}
    with torch.inference_mode():
        for task in geo.tasks:
            s = np.repeat(geo.ij_to_xy(np.array(task.init_ij))[None], plans_per_task * n, 0)
            g = np.repeat(geo.ij_to_xy(np.array(task.goal_ij))[None], plans_per_task * n, 0)
            plans = planner.plan_batch(s, g, rng)
            if n > 1:  # what the planner follows: the best of each group of n draws
                groups = plans.reshape(plans_per_task, n, *plans.shape[1:])
                plans = np.stack([grp[planner.best(grp)] for grp in groups])
            all_plans.append(plans)
            per_task[str(task.task_id)] = path_metrics(plans, geo, lookahead)
    plans = np.concatenate(all_plans)
    config = json.loads((ck / "config.json").read_text())
    windows = data_windows(config["datasets"], plans.shape[1], len(plans), seed)
    out: dict[str, Any] = {
        "plan_samples": n,
        "plan_length": int(plans.shape[1]),
        "high_horizon": trained.cfg.high.horizon,
        "plans": path_metrics(plans, geo, lookahead),
        # every `subgoal_stride`-th dense point is a high-level subgoal (segments are joined at them)
        "subgoal_wall_fraction": path_metrics(plans[:, :: trained.cfg.subgoal_stride], geo)["plan/wall_point_fraction"],
        "per_task": per_task,
        "data": path_metrics(windows, geo, lookahead),
        "datasets": config["datasets"],
    }
    ev = ck / f"eval-{env}.json"
    if ev.is_file():
        e = json.loads(ev.read_text())
        out["success"] = e["success"]
        out["per_task_success"] = {t: v["success"] for t, v in e["tasks"].items()}
    return out


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("checkpoints", nargs="+", type=Path, help="HD checkpoint directories")
    p.add_argument("--env", default="pointmaze-large-v0")
    p.add_argument("--plans", type=int, default=16, help="plans per task")
    p.add_argument("--lookahead", type=int, default=50, help="dense points executed before a replan")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--plan-samples", type=int, default=1, help="judge the best of N draws per plan (HD's plan_samples)")
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--out", type=Path)
    args = p.parse_args(argv)
    torch.set_num_threads(args.threads)
    results = {}
    for ck in args.checkpoints:
        results[str(ck)] = judge(ck, args.env, args.plans, args.lookahead, args.seed, args.plan_samples)
    best = f", each the best of {args.plan_samples} draws" if args.plan_samples > 1 else ""
    title = f"HD plans on {args.env}: {args.plans} per task x 5 tasks{best}, from start to goal cell centre"
    table = Table(title=title)
    for col in (
        "checkpoint",
        "success",
        "plan pts",
        "valid",
        "jump",
        "in wall",
        "subgoals in wall",
        "step mean/max",
        "detour",
        "progress",
        "data valid",
        "data step max",
    ):
        table.add_column(col)
    for name, r in results.items():
        m, d = r["plans"], r["data"]
        table.add_row(
            name,
            f"{r['success']:.2f}" if "success" in r else "–",
            str(r["plan_length"]),
            f"{m['plan/valid_fraction']:.2f}",
            f"{m['plan/jump_fraction']:.4f}",
            f"{m['plan/wall_point_fraction']:.4f}",
            f"{r['subgoal_wall_fraction']:.4f}",
            f"{m['plan/step_mean']:.2f}/{m['plan/step_max']:.2f}",
            f"{m['plan/detour_median']:.2f}",
            f"{m['plan/progress_mean']:.2f}",
            f"{d['plan/valid_fraction']:.2f}",
            f"{d['plan/step_max']:.2f}",
        )
    Console(width=200).print(table)
    per_task = Table(title="per task: valid plans / mean BFS progress of the first lookahead points / success")
    per_task.add_column("checkpoint")
    for t in ("1", "2", "3", "4", "5"):
        per_task.add_column(f"task {t}")
    for name, r in results.items():
        cells = []
        for t, m in r["per_task"].items():
            succ = r.get("per_task_success", {}).get(t)
            cells.append(
                f"{m['plan/valid_fraction']:.2f} / {m['plan/progress_mean']:+.1f}"
                + (f" / {succ:.1f}" if succ is not None else "")
            )
        per_task.add_row(name, *cells)
    Console(width=200).print(per_task)
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        meta = {
            "env": args.env,
            "plans_per_task": args.plans,
            "plan_samples": args.plan_samples,
            "lookahead": args.lookahead,
            "seed": args.seed,
        }
        args.out.write_text(json.dumps({"meta": meta, "checkpoints": results}, indent=2) + "\n")


if __name__ == "__main__":
    main()
