"""How close the windows φ retrieves are to where the trajectory stands: junction gaps of stitched trajectories.

    python experiments/phi_retrieval.py runs/data/antmaze-medium-stitch-v0.npz --steps 3000 10000 \
        --out bench/results/ablations/phi_retrieval_antmaze_medium.json

For each φ training length, train φ (the `--profile` settings with `embed.steps` = that length, seed 0), build
the stitching pool, stitch `--trajectories` trajectories and measure, at every junction (the last state of a
chosen window -> the first state of the next one), the gap refinement has to bridge: in xy (maze units), in
qpos and in the whole state. For reference: the gap to the pool window whose first state is nearest in xy.
"""

from __future__ import annotations

import argparse
import functools
import time
from pathlib import Path

import numpy as np
import torch
from rich.console import Console
from rich.table import Table
from scipy.spatial import cKDTree

from scots_core.atomic import atomic_write_json
from scots_core.config import augment_spec
from scots_core.datasets import load_npz
from scots_core.embedding import embed, train_embedding
from scots_core.profiles import PROFILES
from scots_core.stitching import build_pool, make_index, stitch_chunk


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("dataset", type=Path)
    p.add_argument("--steps", type=int, nargs="+", default=[3000, 10000])
    p.add_argument("--trajectories", type=int, default=200)
    p.add_argument("--profile", default="cpu", choices=PROFILES)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--out", type=Path, default=None)
    args = p.parse_args()
    torch.set_num_threads(args.threads)
    ds = load_npz(args.dataset)
    rows = []
    for steps in args.steps:
        spec = augment_spec(args.profile, 0, {"embed": {"steps": steps}}, args.dataset.name)  # type: ignore[arg-type]
        t0 = time.perf_counter()
        encoder = train_embedding(ds, spec.embed, spec.seed).encoder
        train_s = time.perf_counter() - t0
        phi = functools.partial(embed, encoder)
        pool = build_pool(ds, phi, spec.stitcher.horizon, spec.stitch, spec.seed)
        index = make_index(spec.stitch.knn_backend, pool.phi_first, spec.stitch.rerank_margin, args.threads)
        res = stitch_chunk(pool, index, spec.stitch, spec.seed, 0, args.trajectories, phi)
        last, first = pool.last[res.windows[:, :-1]], pool.first[res.windows[:, 1:]]
        xy = np.linalg.norm(last[..., :2] - first[..., :2], axis=-1)
        qpos = np.linalg.norm(last[..., :15] - first[..., :15], axis=-1) if ds.obs_dim > 2 else xy
        whole = np.linalg.norm(last - first, axis=-1)
        nearest, _ = cKDTree(pool.first[:, :2]).query(last.reshape(-1, ds.obs_dim)[:, :2])
        rows.append(
            {
                "embed_steps": steps,
                "train_s": train_s,
                "xy_gap_mean": float(xy.mean()),
                "xy_gap_median": float(np.median(xy)),
                "xy_gap_p95": float(np.percentile(xy, 95)),
                "qpos_gap_mean": float(qpos.mean()),
                "state_gap_mean": float(whole.mean()),
                "nearest_xy_gap_mean": float(nearest.mean()),
            }
        )
        print(rows[-1], flush=True)
    table = Table(title=f"junction gaps of {args.trajectories} stitched trajectories on {args.dataset.stem}")
    for col in ("φ steps", "train s", "xy mean", "xy median", "xy p95", "qpos mean", "state mean", "nearest-xy"):
        table.add_column(col, justify="right")
    for r in rows:
        table.add_row(
            str(r["embed_steps"]),
            f"{r['train_s']:.0f}",
            *(
                f"{r[k]:.3f}"
                for k in (
                    "xy_gap_mean",
                    "xy_gap_median",
                    "xy_gap_p95",
                    "qpos_gap_mean",
                    "state_gap_mean",
                    "nearest_xy_gap_mean",
                )
            ),
        )
    Console().print(table)
    if args.out is not None:
        atomic_write_json(args.out, {"dataset": args.dataset.stem, "profile": args.profile, "rows": rows}, indent=1)


if __name__ == "__main__":
    main()
