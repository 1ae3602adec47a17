"""Benchmark: full OGBench-protocol dataset generation on one core, then the dataset metrics.

Prints a table and writes bench/results/generate.json. Usage:
    .venv/bin/python bench/bench_generate.py [--dataset pointmaze-medium-stitch-v0] [--episodes N]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import tempfile
import time
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")

from rich.console import Console
from rich.table import Table

from scots_core.datasets import load_npz
from scots_core.envs import make_env
from scots_core.generate import default_generate_config, generate_dataset
from scots_core.metrics import MetricsConfig, dataset_metrics


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--dataset", default="pointmaze-medium-stitch-v0")
    parser.add_argument("--episodes", type=int, default=None, help="default: OGBench's published count")
    parser.add_argument("--out", type=Path, default=Path(__file__).parent / "results" / "generate.json")
    args = parser.parse_args()
    os.sched_setaffinity(0, {min(os.sched_getaffinity(0))})  # one core, as the issue asks

    cfg = default_generate_config(args.dataset, episodes=args.episodes)
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        train, val = generate_dataset(cfg, tmp)
        t_gen = time.perf_counter() - t0
        ds = load_npz(train)
        rows = ds.num_rows + load_npz(val).num_rows
        env = make_env(args.dataset)
        t0 = time.perf_counter()
        m = dataset_metrics(ds, env, MetricsConfig(replay_samples=0), replay=False)
        t_geo = time.perf_counter() - t0
        t0 = time.perf_counter()
        m.update(dataset_metrics(ds, env, MetricsConfig(replay_samples=20000)))
        t_all = time.perf_counter() - t0
        size_mb = (train.stat().st_size + val.stat().st_size) / 2**20

    result = {
        "dataset": args.dataset,
        "episodes_train": cfg.episodes,
        "episodes_val": cfg.val_episodes,
        "rows_total": rows,
        "generate_seconds": t_gen,
        "rows_per_second": rows / t_gen,
        "file_mib": size_mb,
        "metrics_without_replay_seconds": t_geo,
        "metrics_with_20k_replay_seconds": t_all,
        "peak_rss_mib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
        "cores": 1,
        "machine": platform.processor() or platform.machine(),
        "metrics": m,
    }
    table = Table(title=f"generation of {args.dataset} on 1 core")
    for k in ("episodes_train", "episodes_val", "rows_total", "generate_seconds", "rows_per_second"):
        table.add_row(k, f"{result[k]:.1f}" if isinstance(result[k], float) else str(result[k]))
    for k in (
        "file_mib",
        "metrics_without_replay_seconds",
        "metrics_with_20k_replay_seconds",
        "peak_rss_mib",
    ):
        table.add_row(k, f"{result[k]:.2f}")
    Console().print(table)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=2))
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
