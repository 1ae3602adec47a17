"""Benchmark the service: status-endpoint latency under 100 concurrent clients (a real uvicorn server on
loopback), results-table query time over 10k runs, and stitching scaling from 1 to 2 Ray workers.

Prints tables and writes bench/results/service.json. Usage:
    .venv/bin/python bench/bench_service.py [--runs 10000] [--clients 100] [--requests 20]
"""

from __future__ import annotations

import argparse
import asyncio
import json
import tempfile
import time
from pathlib import Path

import httpx
import numpy as np
from rich.console import Console
from rich.table import Table

from service.localserver import local_server

TOKEN = "bench"


def seed_runs(data_dir: Path, runs: int) -> str:
    """Write `runs` finished augment jobs with params and metrics straight into a migrated database."""
    from service import repo
    from service.db import make_engine, session_factory
    from service.migrate import upgrade_head
    from service.models import JobStatus
    from service.settings import Settings

    settings = Settings(data_dir=data_dir, token=TOKEN)
    upgrade_head(settings.db_url)
    factory = session_factory(make_engine(settings.db_url))
    rng = np.random.default_rng(0)
    job_id = ""
    with factory.begin() as s:
        for i in range(runs):
            beta, seed = [0, 1, 2, 4, 8][i % 5], i // 5
            job, _ = repo.create_job(s, "augment", {"i": i}, f"hash{i}", f"key{i}")
            repo.write_params(s, job.id, {"augment.stitch.beta": beta, "augment.seed": seed, "profile": "cpu"})
            repo.append_metrics(s, job.id, [("data/coverage", step, float(rng.random())) for step in range(3)])
            repo.transition(s, job.id, [JobStatus.PENDING], JobStatus.SUCCEEDED)
            job_id = job.id
    return job_id


async def hammer(url: str, job_id: str, clients: int, requests: int) -> list[float]:
    lat: list[float] = []
    async with httpx.AsyncClient(base_url=url, timeout=60, limits=httpx.Limits(max_connections=clients)) as client:

        async def one_client() -> None:
            for _ in range(requests):
                t0 = time.perf_counter()
                r = await client.get(f"/v1/jobs/{job_id}")
                lat.append(time.perf_counter() - t0)
                assert r.status_code == 200

        await asyncio.gather(*(one_client() for _ in range(clients)))
    return lat


def stitch_scaling(data: Path) -> dict[str, float]:
    """The same stitching chunks on a local Ray with 1 and then 2 CPUs (tasks of 1 CPU each)."""
    import ray

    from scots_core.augment import chunk_ranges, train_models
    from scots_core.config import augment_spec
    from scots_core.datasets import load_npz
    from workers.tasks import augment_stitch

    spec = augment_spec(
        "smoke",
        0,
        {
            "stitch": {
                "num_train": 400,
                "num_val": 0,
                "segments": 40,
                "chunk_trajectories": 100,
                "knn_backend": "faiss",
                "max_pool": 300_000,
            }
        },
    )
    spec = spec.model_copy(update={"threads": 1})
    ck = Path(tempfile.mkdtemp()) / "ck"
    dataset = data / "pointmaze-medium-stitch-v0.npz"
    train_models(load_npz(dataset), spec, ck)
    out: dict[str, float] = {}
    for cpus in (1, 2):
        ray.init(num_cpus=cpus, include_dashboard=False, log_to_driver=False)
        task = ray.remote(num_cpus=1, max_retries=0)(augment_stitch)
        ray.get(task.remote(str(dataset), spec.model_dump(mode="json"), str(ck), 0, 1, str(ck / "warm.npy")))
        t0 = time.perf_counter()
        refs = [
            task.remote(str(dataset), spec.model_dump(mode="json"), str(ck), first, count, str(ck / f"p{first}.npy"))
            for first, count in chunk_ranges(spec)
        ]
        ray.get(refs, timeout=3600)
        out[f"workers_{cpus}_s"] = time.perf_counter() - t0
        ray.shutdown()
    out["speedup_2_over_1"] = out["workers_1_s"] / out["workers_2_s"]
    return out


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--runs", type=int, default=10_000)
    parser.add_argument("--clients", type=int, default=100)
    parser.add_argument("--requests", type=int, default=20)
    parser.add_argument("--data", type=Path, default=Path("runs/data"))
    parser.add_argument("--out", type=Path, default=Path(__file__).parent / "results" / "service.json")
    args = parser.parse_args()
    data_dir = Path(tempfile.mkdtemp(prefix="scots-bench-"))
    t0 = time.perf_counter()
    job_id = seed_runs(data_dir, args.runs)
    t_seed = time.perf_counter() - t0

    with local_server(data_dir, TOKEN, extra_env={"SCOTS_START_DISPATCHER": "false"}) as server:
        lat = np.array(asyncio.run(hammer(server.url, job_id, args.clients, args.requests)))
        table_times = []
        params = {"metric": "data/coverage", "group_by": "augment.stitch.beta", "kind": "augment"}
        for _ in range(5):
            t0 = time.perf_counter()
            r = httpx.get(f"{server.url}/v1/results/table", params=params, timeout=120)
            table_times.append(time.perf_counter() - t0)
            assert r.status_code == 200 and sum(row["n"] for row in r.json()) == args.runs
    scaling = stitch_scaling(args.data)
    result = {
        "status_latency_ms": {
            "p50": float(np.percentile(lat, 50) * 1e3),
            "p99": float(np.percentile(lat, 99) * 1e3),
            "requests": len(lat),
            "clients": args.clients,
        },
        "results_table_s": {"runs": args.runs, "median": float(np.median(table_times)), "min": float(min(table_times))},
        "seed_runs_s": t_seed,
        "stitch_scaling": scaling,
    }
    t = Table(title="service benchmarks")
    t.add_column("measure")
    t.add_column("value", justify="right")
    t.add_row(
        f"GET /v1/jobs/{{id}} p50, {args.clients} concurrent clients", f"{result['status_latency_ms']['p50']:.1f} ms"
    )
    t.add_row(
        f"GET /v1/jobs/{{id}} p99, {args.clients} concurrent clients", f"{result['status_latency_ms']['p99']:.1f} ms"
    )
    t.add_row(f"results table over {args.runs} runs (median of 5)", f"{result['results_table_s']['median']:.2f} s")
    t.add_row("stitching, 4 chunks x 100 trajectories, 1 worker", f"{scaling['workers_1_s']:.1f} s")
    t.add_row("stitching, same chunks, 2 workers", f"{scaling['workers_2_s']:.1f} s")
    t.add_row("speed-up 2 over 1 worker", f"{scaling['speedup_2_over_1']:.2f}x")
    Console().print(t)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=2))
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
