"""How each augmentation stage's time grows with dataset size and trajectory count (`cpu` profile models).

    .venv/bin/python bench/bench_scaling.py [--dataset runs/data/pointmaze-medium-stitch-v0.npz] \
        [--checkpoints runs/aug-medium-cpu2/checkpoints]

Dataset sizes are the first 1000 / 2500 / 5000 episodes of the dataset; trajectory counts 100 / 300 / 1000
(40 segments each). Training stages are timed per step (their cost does not depend on the dataset size: a
step samples a fixed batch) at the smallest and largest size. Pool = φ of every window's endpoints + the
KNN index; stitching and refinement are timed end to end. Prints a table, writes bench/results/speed/scaling.json.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import torch
from benchio import save
from rich.console import Console
from rich.table import Table

from scots_core.augment import load_models, make_pool, refine_part, stitch_part
from scots_core.config import augment_spec
from scots_core.datasets import Dataset, Normalizer, load_npz
from scots_core.diffusion import train_stitcher
from scots_core.embedding import train_embedding
from scots_core.invdyn import train_inverse_dynamics


def first_episodes(ds: Dataset, n: int) -> Dataset:
    end = int(ds.episode_ends[n - 1]) + 1
    return Dataset(ds.observations[:end], ds.actions[:end], ds.terminals[:end])


def per_step(fn, steps: int) -> float:
    t0 = time.perf_counter()
    fn(steps)
    return (time.perf_counter() - t0) / steps


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--dataset", type=Path, default=Path("runs/data/pointmaze-medium-stitch-v0.npz"))
    p.add_argument("--checkpoints", type=Path, default=Path("runs/aug-medium-cpu2/checkpoints"))
    p.add_argument("--sizes", type=int, nargs="+", default=[1000, 2500, 5000])
    p.add_argument("--trajectories", type=int, nargs="+", default=[100, 300, 1000])
    p.add_argument("--out", type=Path, default=Path(__file__).parent / "results" / "speed" / "scaling.json")
    args = p.parse_args()
    torch.set_num_threads(2)
    full = load_npz(args.dataset)
    models = load_models(args.checkpoints)
    spec = augment_spec("cpu", 0, dataset=args.dataset.name)
    rows: list[dict] = []

    for n in (args.sizes[0], args.sizes[-1]):
        ds = first_episodes(full, n)
        norm = Normalizer.fit(ds.observations)
        for stage, steps, run in (
            ("φ train step", 50, lambda k, d=ds: train_embedding(d, spec.embed.model_copy(update={"steps": k}), 0)),
            (
                "invdyn train step",
                50,
                lambda k, d=ds, m=norm: train_inverse_dynamics(d, m, spec.invdyn.model_copy(update={"steps": k}), 0),
            ),
            (
                "stitcher train step",
                30,
                lambda k, d=ds, m=norm: train_stitcher(d, m, spec.stitcher.model_copy(update={"steps": k}), 0),
            ),
        ):
            rows.append({"stage": stage, "episodes": n, "seconds": per_step(run, steps)})

    for n in args.sizes:
        ds = first_episodes(full, n)
        t0 = time.perf_counter()
        pool, index = make_pool(ds, models, spec)
        rows.append(
            {"stage": "pool (φ + k-d tree)", "episodes": n, "windows": pool.size, "seconds": time.perf_counter() - t0}
        )
        count = args.trajectories[-1]
        t0 = time.perf_counter()
        stitch_part(pool, index, models, spec, 0, count)
        rows.append(
            {
                "stage": "stitch",
                "episodes": n,
                "windows": pool.size,
                "trajectories": count,
                "seconds": time.perf_counter() - t0,
            }
        )

    pool, index = make_pool(full, models, spec)
    for count in args.trajectories:
        t0 = time.perf_counter()
        stitched = stitch_part(pool, index, models, spec, 0, count)
        rows.append(
            {"stage": "stitch", "episodes": args.sizes[-1], "trajectories": count, "seconds": time.perf_counter() - t0}
        )
        if count <= 300:
            t0 = time.perf_counter()
            refine_part(stitched, models, spec, 0)
            rows.append(
                {"stage": "refine", "trajectories": count, "windows": count * 40, "seconds": time.perf_counter() - t0}
            )

    table = Table(title="stage time vs dataset size and trajectory count (cpu profile, 2 threads)")
    for col in ("stage", "episodes", "windows", "trajectories", "seconds"):
        table.add_column(col, justify="right")
    for r in rows:
        secs = r["seconds"]
        table.add_row(
            r["stage"],
            str(r.get("episodes", "")),
            str(r.get("windows", "")),
            str(r.get("trajectories", "")),
            f"{secs * 1000:.1f} ms" if secs < 1 else f"{secs:.2f} s",
        )
    Console().print(table)
    save(args.out, rows)


if __name__ == "__main__":
    main()
