"""Benchmark evaluation throughput: episodes and env steps per second one episode at a time against episodes in
lockstep (`scots_core.evaluate.run_lockstep`: one env per slot, one batched policy forward per step, HD's
replanning episodes' plans in one batched sampling), on 1 and 2 worker processes, on the same episodes side by
side in one run; and the cost of OGBench's 50 episodes per task in lockstep against 10 one at a time.

    .venv/bin/python bench/bench_eval.py [--checkpoint DIR ...] [--env E] [--episodes 10] [--target-episodes 50]
        [--batch 32] [--max-steps N] [--out FILE]

Without --checkpoint it trains two small checkpoints (GCIQL and HD, `smoke` profile) on a freshly generated
20-episode pointmaze-medium-stitch dataset; their policies fail most tasks, so episodes run the full step budget
(the worst case). Every mode must give the same episodes bit for bit (checked). Prints a table and writes
bench/results/speed/eval.json (or --out).
"""

from __future__ import annotations

import argparse
import json
import tempfile
from pathlib import Path
from typing import Any

from benchio import save
from rich.console import Console
from rich.table import Table

from scots_core.agents import agent_config, save_checkpoint, train
from scots_core.evaluate import EVAL_BATCH, evaluate_checkpoint
from scots_core.experiment import checkpoint_step_budget
from scots_core.generate import default_generate_config, generate_dataset


def small_checkpoints(root: Path) -> list[Path]:
    data, _ = generate_dataset(default_generate_config("pointmaze-medium-stitch-v0", episodes=20), root / "data")
    from scots_core.datasets import load_npz

    ds = load_npz(data)
    out = []
    for agent in ("gciql", "hd"):
        trained = train(agent_config(agent, "smoke", data), [ds], seed=0)
        save_checkpoint(root / agent, trained)
        out.append(root / agent)
    return out


def measure(ck: Path, env: str, episodes: int, max_steps: int, workers: int, batch: int) -> dict[str, Any]:
    summary, results = evaluate_checkpoint(ck, env, episodes, seed=0, max_steps=max_steps, workers=workers, batch=batch)
    steps = sum(r.length for r in results)
    return {
        "workers": workers,
        "batch": batch,
        "episodes": summary["episodes"],
        "env_steps": steps,
        "seconds": summary["seconds"],
        "episodes_per_s": summary["episodes_per_s"],
        "steps_per_s": steps / summary["seconds"],
        "success": summary["success"],
        "_episodes": [(r.task_id, r.index, r.success, r.length, r.path) for r in results],
    }


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--checkpoint", type=Path, nargs="*", default=None)
    p.add_argument("--env", default="pointmaze-medium-v0")
    p.add_argument("--episodes", type=int, default=10, help="episodes per task (5 tasks) of the side-by-side modes")
    p.add_argument("--target-episodes", type=int, default=50, help="episodes per task of the lockstep-only run")
    p.add_argument("--batch", type=int, default=EVAL_BATCH, help="episodes per worker in lockstep")
    p.add_argument("--max-steps", type=int, default=None, help="default: the checkpoint's cell budget")
    p.add_argument("--out", type=Path, default=Path(__file__).parent / "results" / "speed" / "eval.json")
    args = p.parse_args()
    tmp = Path(tempfile.mkdtemp(prefix="bench-eval-"))
    checkpoints = args.checkpoint or small_checkpoints(tmp)
    modes = [(1, 1), (1, args.batch), (2, 1), (2, args.batch)]
    rows, targets = [], []
    for ck in checkpoints:
        agent = json.loads((ck / "config.json").read_text())["agent"]
        budget = args.max_steps or checkpoint_step_budget(ck)
        runs = [measure(ck, args.env, args.episodes, budget, w, b) for w, b in modes]
        for r in runs[1:]:
            assert r["_episodes"] == runs[0]["_episodes"], f"{agent}: {r['workers']} x {r['batch']} differs"
        base = runs[0]["seconds"]
        for r in runs:
            r.pop("_episodes")
            speedup = base / r["seconds"]
            rows.append({"checkpoint": str(ck), "agent": agent, "max_steps": budget, **r, "speedup": speedup})
        if args.target_episodes:
            t = measure(ck, args.env, args.target_episodes, budget, 1, args.batch)
            t.pop("_episodes")
            targets.append(
                {
                    "checkpoint": str(ck),
                    "agent": agent,
                    "max_steps": budget,
                    "one_at_a_time": {"episodes_per_task": args.episodes, "seconds": base},
                    "lockstep": {"episodes_per_task": args.target_episodes, **t},
                    "cost_ratio": t["seconds"] / base,
                }
            )
    table = Table(title=f"evaluation throughput on {args.env}, side by side (speedup against 1 worker, batch 1)")
    for col in ("agent", "workers", "batch", "episodes", "env steps", "seconds", "episodes/s", "steps/s", "speedup"):
        table.add_column(col, justify="right")
    for r in rows:
        table.add_row(
            r["agent"],
            str(r["workers"]),
            str(r["batch"]),
            str(r["episodes"]),
            str(r["env_steps"]),
            f"{r['seconds']:.1f}",
            f"{r['episodes_per_s']:.2f}",
            f"{r['steps_per_s']:.0f}",
            f"{r['speedup']:.2f}x",
        )
    Console(width=150).print(table)
    if targets:
        cost = Table(title="OGBench's episodes per task in lockstep (1 worker) against fewer one at a time")
        for col in ("agent", "one at a time", "seconds", "lockstep", "seconds", "cost ratio"):
            cost.add_column(col, justify="right")
        for t in targets:
            cost.add_row(
                t["agent"],
                f"{t['one_at_a_time']['episodes_per_task']}/task",
                f"{t['one_at_a_time']['seconds']:.1f}",
                f"{t['lockstep']['episodes_per_task']}/task",
                f"{t['lockstep']['seconds']:.1f}",
                f"{t['cost_ratio']:.2f}",
            )
        Console(width=150).print(cost)
    save(args.out, {"env": args.env, "batch": args.batch, "modes": rows, "target": targets})


if __name__ == "__main__":
    main()
