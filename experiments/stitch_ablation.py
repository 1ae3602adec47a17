"""Stitching ablations on fixed learned parts: how the score and the novelty memory shape the trajectories.

    python experiments/stitch_ablation.py runs/data/pointmaze-medium-stitch-v0.npz \
        --checkpoints runs/aug-medium-cpu2/checkpoints --out bench/results/ablations/stitch_ablation_medium.json

φ, inverse dynamics and the stitcher come from an augment run's `checkpoints/` (nothing is trained), so every
variant stitches over the same pool and index with the same seed, and only the stitching options differ:
(α, β) of S = α·P + β·N, the novelty memory (segment endpoints vs all states) and the score space (φ vs raw).
Refinement does not change which cells a trajectory visits, so the unrefined trajectories are measured
(coverage, BFS start→end and max reach, task reachability; no replay). The maze's own BFS statistics are
printed beside them: a trajectory that wanders the whole maze ends at a median start→end distance close to the
maze's median pair distance, so that is the scale to read start→end against.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch
from rich.console import Console
from rich.table import Table

from scots_core.atomic import atomic_write_json
from scots_core.augment import load_models, make_pool, stitch_part
from scots_core.config import augment_spec, parse_overrides
from scots_core.datasets import load_npz
from scots_core.envs import make_env
from scots_core.metrics import dataset_metrics
from scots_core.refine import to_dataset

VARIANTS: dict[str, list[str]] = {
    "SCoTS (α=1, β=2, endpoints, φ)": [],
    "progress only (β=0)": ["stitch.beta=0"],
    "novelty only (α=0)": ["stitch.alpha=0"],
    "α=1, β=0.5": ["stitch.beta=0.5"],
    "novelty memory: all states": ["stitch.novelty_memory=all_states"],
    "score space: raw xy": ["stitch.score_space=raw"],
    "random among K (α=β=0)": ["stitch.alpha=0", "stitch.beta=0"],
}
KEYS = (
    "data/coverage_per_traj_median",
    "data/horizon_start_end_median",
    "data/horizon_start_end_p90",
    "data/horizon_max_reach_median",
    "data/horizon_max_reach_p90",
    "data/tasks_reachable",
)


def maze_scale(env_name: str) -> dict[str, float]:
    env = make_env(env_name)
    try:
        d = env.geometry.distances
        pairs = d[np.triu_indices(len(d), 1)]
        return {
            "maze/pair_distance_median": float(np.median(pairs)),
            "maze/pair_distance_p90": float(np.percentile(pairs, 90)),
            "maze/eccentricity_median": float(np.median(d.max(1))),
            "maze/diameter": float(d.max()),
        }
    finally:
        env.close()


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("dataset", type=Path)
    p.add_argument("--checkpoints", type=Path, required=True, help="an augment run's checkpoints/ folder")
    p.add_argument("--profile", default="cpu")
    p.add_argument("--trajectories", type=int, default=1000)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--out", type=Path, default=None, help="JSON file for the table")
    args = p.parse_args()
    torch.set_num_threads(args.threads)

    name = args.dataset.stem
    original = load_npz(args.dataset)
    models = load_models(args.checkpoints)
    env = make_env(name)
    rows: list[dict[str, Any]] = []
    try:
        base = dataset_metrics(original, env, replay=False)
        rows.append({"variant": "original data", **{k: base[k] for k in KEYS}, "seconds": 0.0})
        pool = index = None
        for label, sets in VARIANTS.items():
            over = parse_overrides([*sets, f"stitch.num_train={args.trajectories}", "stitch.num_val=0"])
            spec = augment_spec(args.profile, args.seed, over, name)  # type: ignore[arg-type]
            if pool is None:
                pool, index = make_pool(original, models, spec)
            t0 = time.perf_counter()
            traj = stitch_part(pool, index, models, spec, 0, args.trajectories)
            seconds = time.perf_counter() - t0
            m = dataset_metrics(to_dataset(traj, models.invdyn, models.invdyn_norm), env, replay=False)
            rows.append({"variant": label, "overrides": sets, **{k: m[k] for k in KEYS}, "seconds": seconds})
    finally:
        env.close()
    scale = maze_scale(name)

    table = Table(title=f"stitching ablation, {name} ({args.trajectories} trajectories, unrefined)")
    for col in ("variant", "cov/traj", "start→end med", "p90", "max reach med", "p90", "tasks", "s"):
        table.add_column(col)
    for r in rows:
        table.add_row(
            r["variant"],
            *(f"{r[k]:.2f}" if "coverage" in k else f"{r[k]:g}" for k in KEYS),
            f"{r['seconds']:.1f}",
        )
    console = Console(width=150)
    console.print(table)
    console.print(
        f"maze: BFS pair distance median {scale['maze/pair_distance_median']:g} (p90 "
        f"{scale['maze/pair_distance_p90']:g}), eccentricity median {scale['maze/eccentricity_median']:g}, "
        f"diameter {scale['maze/diameter']:g}"
    )
    if args.out is not None:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        atomic_write_json(args.out, {"dataset": name, "maze": scale, "rows": rows}, indent=1)


if __name__ == "__main__":
    main()
