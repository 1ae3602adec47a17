"""Benchmark: full OGBench-protocol dataset generation on 1 and 2 worker processes, then the dataset metrics.

Each worker count runs alone, pinned to that many cores; the files of every run must be byte-identical.
Prints a table and writes bench/results/data/generate_<dataset>.json (or --out). Usage:
    .venv/bin/python bench/bench_generate.py [--dataset pointmaze-medium-stitch-v0] [--episodes N] \
        [--workers 1 2] [--keep DIR]
"""

from __future__ import annotations

import argparse
import hashlib
import os
import platform
import resource
import shutil
import tempfile
import time
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")

from benchio import save
from rich.console import Console
from rich.table import Table

from scots_core.datasets import load_npz
from scots_core.envs import make_env
from scots_core.generate import default_generate_config, generate_dataset
from scots_core.metrics import MetricsConfig, dataset_metrics


def sha(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--dataset", default="pointmaze-medium-stitch-v0")
    parser.add_argument("--episodes", type=int, default=None, help="default: OGBench's published count")
    parser.add_argument("--workers", type=int, nargs="+", default=[1], help="worker counts to time, one run each")
    parser.add_argument("--chunk", type=int, default=250, help="episodes per chunk")
    parser.add_argument("--keep", type=Path, default=None, help="copy the generated files here")
    parser.add_argument("--out", type=Path, default=None, help="default: bench/results/data/generate_<dataset>.json")
    args = parser.parse_args()
    if args.out is None:
        args.out = Path(__file__).parent / "results" / "data" / f"generate_{args.dataset}.json"
    cores = sorted(os.sched_getaffinity(0))
    cfg = default_generate_config(args.dataset, episodes=args.episodes)

    runs, digests = [], set()
    with tempfile.TemporaryDirectory() as tmp:
        for w in args.workers:
            os.sched_setaffinity(0, set(cores[:w]))  # spawned workers inherit this mask
            t0 = time.perf_counter()
            train, val = generate_dataset(cfg, Path(tmp) / f"w{w}", chunk_episodes=args.chunk, workers=w)
            seconds = time.perf_counter() - t0
            digests.add((sha(train), sha(val)))
            runs.append({"workers": w, "cores": len(cores[:w]), "seconds": seconds})
        os.sched_setaffinity(0, set(cores))
        ds = load_npz(train)
        rows = ds.num_rows + load_npz(val).num_rows
        for r in runs:
            r["rows_per_second"] = rows / r["seconds"]
        env = make_env(args.dataset)
        t0 = time.perf_counter()
        m = dataset_metrics(ds, env, MetricsConfig(replay_samples=0), replay=False)
        t_geo = time.perf_counter() - t0
        t0 = time.perf_counter()
        m.update(dataset_metrics(ds, env, MetricsConfig(replay_samples=20000)))
        t_all = time.perf_counter() - t0
        size_mb = (train.stat().st_size + val.stat().st_size) / 2**20
        if args.keep is not None:
            args.keep.mkdir(parents=True, exist_ok=True)
            for p in (train, val):
                shutil.copy2(p, args.keep / p.name)

    result = {
        "dataset": args.dataset,
        "generate_config": cfg.model_dump(mode="json"),
        "episodes_train": cfg.episodes,
        "episodes_val": cfg.val_episodes,
        "rows_total": rows,
        "runs": runs,
        "byte_identical_across_runs": len(digests) == 1,
        "speedup": runs[-1]["rows_per_second"] / runs[0]["rows_per_second"] if len(runs) > 1 else None,
        "file_mib": size_mb,
        "metrics_without_replay_seconds": t_geo,
        "metrics_with_20k_replay_seconds": t_all,
        "peak_rss_mib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
        "machine": platform.processor() or platform.machine(),
        "metrics": m,
    }
    table = Table(title=f"generation of {args.dataset} ({rows} rows)")
    table.add_column("workers")
    table.add_column("seconds", justify="right")
    table.add_column("rows/s", justify="right")
    for r in runs:
        table.add_row(str(r["workers"]), f"{r['seconds']:.1f}", f"{r['rows_per_second']:.0f}")
    Console().print(table)
    print(f"byte-identical across runs: {result['byte_identical_across_runs']}; speedup {result['speedup']}")
    print(f"metrics {t_geo:.1f} s without replay, {t_all:.1f} s with 20k replays; file {size_mb:.1f} MiB")
    save(args.out, result)


if __name__ == "__main__":
    main()
