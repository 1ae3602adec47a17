"""Are a Hierarchical Diffuser's plans physically possible? Plans sampled for OGBench's 5 tasks, judged on the grid.

    python experiments/hd_plans.py runs/repro/large/original/hd-s0 runs/repro/large/scots/hd-s0 \
        runs/repro-v2/large/scots/hd-s0 --env pointmaze-large-v0 --out bench/results/hd/hd_plans_large.json

For each HD checkpoint, sample `--plans` dense plans per task from the task's start cell centre to its goal
cell centre (what the planner does at step 0 of an episode) and measure them with
`scots_core.metrics.path_metrics`: points in walls, moves between cells that are not neighbours (through a
wall), plans free of both, subgoals in walls, step lengths, detour (cell moves over the BFS distance) and
the BFS progress of the first `--lookahead` points (the part executed before the first replan). As a
reference, windows of the same length drawn from the checkpoint's own training data get the same wall and
step measures (a planner cannot be expected to be more physical than its data). The checkpoint's
evaluation success, when its `eval-<env>.json` exists, is printed beside them.

`--planning plan_samples=8` (repeatable, `KEY=V,KEY=V`) judges each checkpoint again with other planning
settings of the trained planner (`HDConfig`'s `PLANNING_FIELDS`), and `--episodes N` also evaluates each
setting in MuJoCo (5 tasks x N episodes, the cell's evaluation seed 1000 + training seed; the checkpoint's
own settings are read from its eval-<env>.json where one exists):
    python experiments/hd_plans.py runs/repro-pm/medium/scots/hd-s0 --env pointmaze-medium-v0 \
        --planning "" --planning plan_samples=8 --episodes 10 --out bench/results/hd/hd_plan_selection.json

The table of docs/results/hd-plans.md (`bench/results/hd/hd_plans_{medium,large}.json`):
    python experiments/hd_plans.py runs/repro/medium/{original,scots}/hd-s{0,1,2} --env pointmaze-medium-v0 \
        --out bench/results/hd/hd_plans_medium.json
    python experiments/hd_plans.py runs/repro/large/{original,scots}/hd-s{0,1,2} runs/repro-v2/large/scots/hd-s0 \
        runs/hd-exp/v2-start-s0 --env pointmaze-large-v0 --out bench/results/hd/hd_plans_large.json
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
from rich.markup import escape
from rich.table import Table

from scots_core.agents.checkpoint import load_trained
from scots_core.agents.hd import HDConfig, HDPlanner
from scots_core.atomic import atomic_write_text
from scots_core.config import parse_overrides
from scots_core.datasets import Dataset, concat, load_npz
from scots_core.envs import maze_geometry
from scots_core.evaluate import evaluate_checkpoint
from scots_core.metrics import path_metrics
from scots_core.provenance import stamp
from scots_core.suites import tuning_protocol


@functools.cache
def _training_data(paths: tuple[str, ...]) -> Dataset:
    """A checkpoint's training datasets, concatenated (loaded once for the checkpoints that share them)."""
    return concat([load_npz(p) for p in paths])


def find_datasets(names: list[str], dirs: list[Path]) -> list[str] | None:
    """The paths of a checkpoint's training files (by name) in the first of `dirs` holding each; None if one is
    in none of them."""
    paths = []
    for name in names:
        hit = next((d / name for d in dirs if (d / name).is_file()), None)
        if hit is None:
            return None
        paths.append(str(hit))
    return paths


def data_windows(paths: list[str], length: int, n: int, seed: int) -> np.ndarray:
    """n random xy windows of `length` rows, each inside one episode of the concatenated datasets."""
    ds = _training_data(tuple(paths))
    starts = ds.window_starts(length)
    if not len(starts):
        raise ValueError(f"no episode holds {length} rows")
    pick = np.random.default_rng(seed).choice(starts, size=n, replace=len(starts) < n)
    return ds.windows(length, starts=pick)[..., :2]


def judge(
    ck: Path,
    env: str,
    plans_per_task: int,
    lookahead: int,
    seed: int,
    planning: dict[str, Any] | None = None,
    data_dirs: tuple[Path, ...] = (),
) -> dict[str, Any]:
    trained = load_trained(ck, planning=planning or None)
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
    found = find_datasets(config["datasets"], [*data_dirs, ck.parent.parent / "augmented", Path("runs/data")])
    out: dict[str, Any] = {
        "plan_samples": n,
        "plan_length": int(plans.shape[1]),
        "high_horizon": trained.cfg.high.horizon,
        "plans": path_metrics(plans, geo, lookahead),
        # every `subgoal_stride`-th dense point is a high-level subgoal (segments are joined at them)
        "subgoal_wall_fraction": path_metrics(plans[:, :: trained.cfg.subgoal_stride], geo)["plan/wall_point_fraction"],
        "per_task": per_task,
        # the reference windows, where the training files are found (config.json records their names only)
        "data": path_metrics(data_windows(found, plans.shape[1], len(plans), seed), geo, lookahead) if found else None,
        "datasets": config["datasets"],
    }
    ev = ck / f"eval-{env}.json"
    if ev.is_file() and not planning:
        e = json.loads(ev.read_text())
        out["success"] = e["success"]
        out["per_task_success"] = {t: v["success"] for t, v in e["tasks"].items()}
    return out


def parse_planning(text: str) -> dict[str, Any]:
    """'plan_samples=8,replan_every=25' -> {'plan_samples': 8, 'replan_every': 25} ('' -> {})."""
    return parse_overrides([item for item in text.split(",") if item.strip()])


def format_planning(planning: dict[str, Any]) -> str:
    return ",".join(f"{k}={v}" for k, v in planning.items())


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("checkpoints", nargs="+", type=Path, help="HD checkpoint directories")
    p.add_argument("--env", default="pointmaze-large-v0")
    p.add_argument("--plans", type=int, default=16, help="plans per task")
    p.add_argument("--lookahead", type=int, default=50, help="dense points executed before a replan")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument(
        "--planning",
        action="append",
        default=None,
        help="planning settings to judge each checkpoint with, e.g. plan_samples=8,replan_every=25 (repeatable; "
        "default: the checkpoint's own)",
    )
    p.add_argument(
        "--episodes", type=int, default=0, help="also evaluate each setting on the 5 tasks x N episodes (0: no)"
    )
    p.add_argument("--max-steps", type=int, default=1000, help="evaluation step budget (HD's: 1000 medium/large)")
    p.add_argument("--workers", type=int, default=1, help="evaluation worker processes")
    p.add_argument(
        "--data-dir",
        type=Path,
        action="append",
        default=[],
        help="where the checkpoints' training files lie (repeatable; also searched: CK/../../augmented, runs/data)",
    )
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--out", type=Path)
    args = p.parse_args(argv)
    provenance = stamp()  # the tree this run starts from, not the one it ends in
    torch.set_num_threads(args.threads)
    settings = [parse_planning(p) for p in (args.planning or [""])]
    meta = {
        "env": args.env,
        "plans_per_task": args.plans,
        "planning": settings,
        "episodes": args.episodes,
        "max_steps": args.max_steps,
        "lookahead": args.lookahead,
        "seed": args.seed,
    }
    results: dict[str, Any] = {}
    for ck in args.checkpoints:
        for planning in settings:
            name = str(ck) + (f" [{format_planning(planning)}]" if planning else "")
            r = judge(ck, args.env, args.plans, args.lookahead, args.seed, planning, tuple(args.data_dir))
            results[name] = r
            if args.episodes and (planning or "success" not in r):  # the checkpoint's own: its eval-ENV.json
                train_seed = json.loads((ck / "config.json").read_text()).get("seed", 0)
                summary, _ = evaluate_checkpoint(
                    ck,
                    args.env,
                    args.episodes,
                    seed=tuning_protocol().eval_seed(train_seed),
                    max_steps=args.max_steps,
                    workers=args.workers,
                    planning=planning or None,
                )
                r["success"] = summary["success"]
                r["per_task_success"] = {t: v["success"] for t, v in summary["tasks"].items()}
                r["eval"] = {
                    "episodes": args.episodes,
                    "seed": tuning_protocol().eval_seed(train_seed),
                    "max_steps": args.max_steps,
                }
            r["planning"] = planning
            succ = f", success {r['success']:.2f}" if "success" in r else ""
            Console(stderr=True).print(
                f"{escape(name)}: through a wall {r['plans']['plan/jump_fraction']:.4f}, in walls "
                f"{r['plans']['plan/wall_point_fraction']:.4f}{succ}"
            )
            if args.out:  # what has landed so far, so a run stopped part-way keeps its finished checkpoints
                write(args.out, provenance, meta, results, complete=False)
    title = f"HD plans on {args.env}: {args.plans} per task x 5 tasks, from start to goal cell centre"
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
        m, d = r["plans"], r["data"] or {"plan/valid_fraction": float("nan"), "plan/step_max": float("nan")}
        table.add_row(
            escape(name),  # "[plan_samples=8]" is not rich markup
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
        per_task.add_row(escape(name), *cells)
    Console(width=200).print(per_task)
    if args.out:
        write(args.out, provenance, meta, results, complete=True)


def write(out: Path, provenance: dict[str, Any], meta: dict[str, Any], results: dict[str, Any], complete: bool) -> None:
    """The results file: `complete` is false while checkpoints are still to come."""
    out.parent.mkdir(parents=True, exist_ok=True)
    doc = {**provenance, "meta": {**meta, "complete": complete}, "checkpoints": results}
    atomic_write_text(out, json.dumps(doc, indent=2) + "\n")


if __name__ == "__main__":
    main()
