"""Does the data hold each task's route at the length a planner plans? Start-to-goal windows per OGBench task.

    python experiments/task_windows.py runs/data/antmaze-large-stitch-v0.npz \
        runs/repro-ant-long/antmaze-large-stitch-v0/augmented/antmaze-large-stitch-v0-augmented.npz \
        --env antmaze-large-v0 --rows 500 --out bench/results/hd/task_windows_antmaze_large_stitch.json

HD's high level learns its plans from windows of its training data (21 subgoals 25 rows apart: 500 rows).
For each dataset and each of OGBench's 5 tasks this counts (`scots_core.metrics.task_windows`) the
trajectories that pass through the task's start cell, those with a window of at most `--rows` rows from a row
in the start cell to a later row in the goal cell, and those that reach the goal cell at any later row (the
dataset metrics' `task{k}_trajectories`). Beside each dataset's counts, `--success FILE` (repeatable, in the
order of the datasets) prints the per-task success of an evaluation record (`eval-ENV*.json`) of a planner
trained on it.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

from rich.console import Console
from rich.table import Table

from scots_core.atomic import atomic_write_text
from scots_core.datasets import load_npz
from scots_core.envs import maze_geometry
from scots_core.metrics import task_reachability, task_windows, trajectory_cells
from scots_core.provenance import sha256_file, stamp
from scots_core.suites import task_distances


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("data", type=Path, nargs="+", help="dataset npz files")
    p.add_argument("--env", required=True, help="the maze, e.g. antmaze-large-v0")
    p.add_argument("--rows", type=int, default=500, help="the plan's length in rows (HD: (subgoals - 1) x 25)")
    p.add_argument("--success", type=Path, action="append", default=[], help="an eval record per dataset, in order")
    p.add_argument("--out", type=Path)
    args = p.parse_args(argv)
    if args.rows < 1:
        p.error("--rows must be at least 1")
    if len(args.success) > len(args.data):
        p.error(f"{len(args.success)} --success records for {len(args.data)} datasets")
    for f in [*args.data, *args.success]:
        if not f.is_file():
            p.error(f"no such file: {f}")
    geo = maze_geometry(args.env)
    distances = task_distances(geo)
    results: dict[str, Any] = {**stamp(), "env": args.env, "rows": args.rows, "task_bfs": distances, "datasets": {}}
    title = f"{args.env}: trajectories through each task's start, and start-to-goal windows ≤ {args.rows} rows"
    table = Table(title=title)
    table.add_column("dataset")
    for k, d in enumerate(distances, 1):
        table.add_column(f"task {k} (BFS {d})", justify="right")
    for i, path in enumerate(args.data):
        ds = load_npz(path)
        cells_of_rows = trajectory_cells(ds, geo)
        counts = task_windows(ds, geo, cells_of_rows, args.rows)
        anywhere = task_reachability(ds, geo, cells_of_rows)
        success = None
        if i < len(args.success):
            tasks = json.loads(args.success[i].read_text())["tasks"]
            success = {k: float(v["success"]) for k, v in tasks.items()}
        entry: dict[str, Any] = {"sha256": sha256_file(path), "trajectories": ds.num_episodes, "tasks": {}}
        cells = []
        for task in geo.tasks:
            k = task.task_id
            row = {
                "through_start": counts[f"data/task{k}_through_start"],
                "windows": counts[f"data/task{k}_windows"],
                "reach_later": anywhere[f"data/task{k}_trajectories"],
            }
            if success is not None:
                row["success"] = success.get(str(k))
            entry["tasks"][str(k)] = row
            cell = f"{row['through_start']:.0f} / {row['windows']:.0f} / {row['reach_later']:.0f}"
            if row.get("success") is not None:
                cell += f" · {100 * row['success']:.0f} %"
            cells.append(cell)
        results["datasets"][path.name] = entry
        table.add_row(path.name, *cells)
    Console(width=200).print(table)
    print("each cell: through the start cell / a window to the goal within --rows / the goal reached later (· success)")
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        atomic_write_text(args.out, json.dumps(results, indent=1) + "\n")
        print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
