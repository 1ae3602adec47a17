"""Benchmark evaluation throughput: episodes and env steps per second with 1 vs 2 parallel workers
(one MuJoCo env per worker, reused), for a GCRL policy and the HD planner, on the same episodes side by side.

    .venv/bin/python bench/bench_eval.py [--checkpoint DIR ...] [--episodes 10] [--max-steps 1000]

Without --checkpoint it trains two small checkpoints (GCIQL and HD, `smoke` profile) on a freshly generated
20-episode dataset; their policies fail most tasks, so episodes run the full step budget (the worst case).
Prints a table and writes bench/results/speed/eval.json. Results of the two worker counts must be identical.
"""

from __future__ import annotations

import argparse
import json
import tempfile
from pathlib import Path

from benchio import save
from rich.console import Console
from rich.table import Table

from scots_core.agents import agent_config, save_checkpoint, train
from scots_core.evaluate import evaluate_checkpoint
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


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--checkpoint", type=Path, nargs="*", default=None)
    p.add_argument("--env", default="pointmaze-medium-v0")
    p.add_argument("--episodes", type=int, default=10, help="episodes per task (5 tasks)")
    p.add_argument("--max-steps", type=int, default=1000)
    p.add_argument("--out", type=Path, default=Path(__file__).parent / "results" / "speed" / "eval.json")
    args = p.parse_args()
    tmp = Path(tempfile.mkdtemp(prefix="bench-eval-"))
    checkpoints = args.checkpoint or small_checkpoints(tmp)
    rows = []
    for ck in checkpoints:
        runs = {}
        for workers in (1, 2):
            summary, results = evaluate_checkpoint(
                ck, args.env, args.episodes, seed=0, max_steps=args.max_steps, workers=workers
            )
            steps = sum(r.length for r in results)
            runs[workers] = (summary, [(r.success, r.length) for r in results], steps)
        assert runs[1][1] == runs[2][1], "1 and 2 workers must give identical episodes"
        agent = json.loads((ck / "config.json").read_text())["agent"]
        for workers, (summary, _, steps) in runs.items():
            rows.append(
                {
                    "checkpoint": str(ck),
                    "agent": agent,
                    "workers": workers,
                    "episodes": summary["episodes"],
                    "env_steps": steps,
                    "seconds": summary["seconds"],
                    "episodes_per_s": summary["episodes_per_s"],
                    "steps_per_s": steps / summary["seconds"],
                    "speedup": runs[1][0]["seconds"] / summary["seconds"],
                    "success": summary["success"],
                }
            )
    table = Table(title=f"evaluation throughput on {args.env} (max {args.max_steps} steps)")
    for col in ("agent", "workers", "episodes", "env steps", "seconds", "episodes/s", "steps/s", "speedup"):
        table.add_column(col, justify="right")
    for r in rows:
        table.add_row(
            r["agent"],
            str(r["workers"]),
            str(r["episodes"]),
            str(r["env_steps"]),
            f"{r['seconds']:.1f}",
            f"{r['episodes_per_s']:.2f}",
            f"{r['steps_per_s']:.0f}",
            f"{r['speedup']:.2f}x",
        )
    Console().print(table)
    save(args.out, rows)


if __name__ == "__main__":
    main()
