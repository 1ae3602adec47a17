"""Benchmark: batched lockstep stitching vs a straightforward per-trajectory loop, side by side.

The per-trajectory loop is what the authors' release does per segment step: one φ forward of the current
endpoint, one exact faiss search with a single query (k = 10), φ forwards of the 10 candidates' first and last
states, distances to the visited set, scores, argmax. It runs with faiss on 1 thread (its best setting,
per the performance notes). The batched loop (`scots_core.stitching.stitch_chunk`) advances a whole chunk of
trajectories per step with one batched search and precomputed pool embeddings.

Both use the same pool and the same φ (the paper's 512-512-512 -> 32 MLP, untrained). Its weights do not change
faiss's cost (a flat scan), but they do change the k-d tree's: an untrained φ's embeddings fill their 32
dimensions, a trained φ's have a low intrinsic dimension, where the tree prunes better (on the 875k antmaze pool: 122
segment steps/s with the untrained φ, 962 with the `cpu` run's trained one, against faiss's 859);
`--phi phi.pt` times a trained one.
The baseline is timed on a subset of trajectories (it would take hours on all), so both are reported as
segment steps per second. Usage:
    .venv/bin/python bench/bench_stitch.py [--pools 100000 300000 1000000] [--trajs 100 1000 5500]
    .venv/bin/python bench/bench_stitch.py --datasets antmaze-medium-stitch-v0 --pools 875000 \
        --trajs 100 1000 --out bench/results/speed/stitch_antmaze.json     # the antmaze pool: 5000 x 175 windows, 29-d
Data: the generated npz files in runs/data (default pointmaze-{medium,large}-stitch-v0; `scots generate`).
"""

from __future__ import annotations

import argparse
import resource
import time
from pathlib import Path

import faiss
import numpy as np
import torch
from benchio import save
from rich.console import Console
from rich.table import Table

from scots_core.checkpoints import load_embedding
from scots_core.config import StitchConfig
from scots_core.datasets import concat, load_npz
from scots_core.embedding import embed
from scots_core.nets import MLP
from scots_core.stitching import WindowPool, build_pool, make_index, novelty, score_candidates, stitch_chunk


def per_trajectory_loop(
    pool: WindowPool, phi: MLP, index: faiss.IndexFlatL2, cfg: StitchConfig, seed: int, trajs: int, segments: int
) -> np.ndarray:
    """One trajectory at a time, one query per step, φ evaluated on the fly (the release's structure)."""
    out = np.empty((trajs, segments), dtype=np.int64)
    first_states, last_states = pool.first, pool.last
    for i in range(trajs):
        rng = np.random.default_rng(np.random.SeedSequence([seed, 0x5717C4, i]))
        w0 = int(rng.integers(pool.size))
        z = rng.standard_normal(pool.phi_first.shape[1])
        z /= np.linalg.norm(z)
        with torch.no_grad():
            c = phi(torch.from_numpy(first_states[w0 : w0 + 1])).numpy()
        visited = [c[0].astype(np.float64)]
        for n in range(segments):
            _, cand = index.search(c.astype(np.float32), cfg.k_neighbours)
            cand = cand[0]
            with torch.no_grad():
                beg = phi(torch.from_numpy(first_states[cand])).numpy()
                end = phi(torch.from_numpy(last_states[cand])).numpy()
            prog = (end.astype(np.float64) - beg) @ z
            nov = novelty(end[None], np.asarray(visited)[None], cfg.k_density)[0]
            j = int(np.argmax(score_candidates(prog[None], nov[None], cfg.alpha, cfg.beta)[0]))
            out[i, n] = cand[j]
            c = end[j : j + 1]
            visited.append(end[j].astype(np.float64))
    return out


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--pools", type=int, nargs="+", default=[100_000, 300_000, 1_000_000])
    parser.add_argument("--trajs", type=int, nargs="+", default=[100, 1000, 5500])
    parser.add_argument("--baseline-trajs", type=int, default=20)
    parser.add_argument("--backends", nargs="+", default=["faiss", "kdtree"])
    parser.add_argument(
        "--faiss-max-trajs", type=int, default=1000, help="faiss costs the same per query at any count: skip bigger"
    )
    parser.add_argument("--segments", type=int, default=40)
    parser.add_argument("--data", type=Path, default=Path("runs/data"))
    parser.add_argument("--datasets", nargs="+", default=["pointmaze-medium-stitch-v0", "pointmaze-large-stitch-v0"])
    parser.add_argument("--out", type=Path, default=Path(__file__).parent / "results" / "speed" / "stitch.json")
    parser.add_argument(
        "--phi", type=Path, default=None, help="a trained φ checkpoint (phi.pt) instead of the untrained paper-size MLP"
    )
    args = parser.parse_args()
    torch.set_num_threads(2)
    torch.manual_seed(0)

    source = concat([load_npz(args.data / f"{name}.npz") for name in args.datasets])
    if args.phi is not None:
        phi = load_embedding(args.phi)[0].eval()
    else:
        phi = MLP(source.obs_dim, (512, 512, 512), 32).eval()  # the paper's φ architecture
    rows = []
    for pool_size in args.pools:
        cfg = StitchConfig(min_xy_displacement=0.0, max_pool=pool_size, segments=args.segments, chunk_trajectories=1000)
        t0 = time.perf_counter()
        pool = build_pool(source, lambda x: embed(phi, x), 26, cfg, seed=0)
        t_pool = time.perf_counter() - t0
        if pool.size < pool_size:
            print(f"note: only {pool.size} windows available for a pool of {pool_size}")

        faiss.omp_set_num_threads(1)
        raw_index = faiss.IndexFlatL2(32)
        raw_index.add(pool.phi_first)
        nb = args.baseline_trajs
        t0 = time.perf_counter()
        base = per_trajectory_loop(pool, phi, raw_index, cfg, 0, nb, args.segments)
        base_rate = nb * args.segments / (time.perf_counter() - t0)

        grid = [(b, t) for b in args.backends for t in args.trajs if b != "faiss" or t <= args.faiss_max_trajs]
        for backend, trajs in grid:
            t0 = time.perf_counter()
            index = make_index(backend, pool.phi_first, cfg.rerank_margin, threads=2)
            t_index = time.perf_counter() - t0
            t0 = time.perf_counter()
            chosen = []
            for first in range(0, trajs, cfg.chunk_trajectories):
                count = min(cfg.chunk_trajectories, trajs - first)
                chosen.append(stitch_chunk(pool, index, cfg, 0, first, count).windows)
            dt = time.perf_counter() - t0
            batched = np.concatenate(chosen)
            agree = float(np.mean(batched[:nb] == base[: min(nb, trajs)])) if trajs >= nb else float("nan")
            rate = trajs * args.segments / dt
            rows.append(
                {
                    "pool_windows": pool.size,
                    "backend": backend,
                    "index_build_s": t_index,
                    "trajectories": trajs,
                    "segments": args.segments,
                    "pool_build_s": t_pool,
                    "batched_s": dt,
                    "batched_steps_per_s": rate,
                    "baseline_steps_per_s": base_rate,
                    "baseline_trajectories_timed": nb,
                    "speedup": rate / base_rate,
                    "choice_agreement_with_baseline": agree,
                }
            )
            print(rows[-1], flush=True)

    table = Table(title="stitching: batched lockstep vs per-trajectory loop (segment steps / s)")
    for col in ("pool", "index", "trajs", "batched s", "batched steps/s", "baseline steps/s", "speedup", "same"):
        table.add_column(col, justify="right")
    for r in rows:
        table.add_row(
            f"{r['pool_windows']:,}",
            r["backend"],
            str(r["trajectories"]),
            f"{r['batched_s']:.1f}",
            f"{r['batched_steps_per_s']:,.0f}",
            f"{r['baseline_steps_per_s']:,.0f}",
            f"{r['speedup']:.0f}x",
            f"{r['choice_agreement_with_baseline']:.3f}",
        )
    Console().print(table)
    result = {
        "datasets": args.datasets,
        "rows": rows,
        "peak_rss_mib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
        "threads": 2,
        "phi": str(args.phi) if args.phi else "untrained 512-512-512 -> 32",
    }
    save(args.out, result)


if __name__ == "__main__":
    main()
