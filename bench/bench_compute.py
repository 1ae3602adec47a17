"""Benchmark: achieved FLOP/s of refinement (denoiser passes) and training steps vs this machine's dense
matmul FLOP/s, measured in the same run; peak RSS; how each stage's time scales.

FLOPs are counted analytically (2 per multiply-add over linears and attention products): a training step
counts 3x the forward (forward + backward). Usage:
    .venv/bin/python bench/bench_compute.py [--threads 2]
"""

from __future__ import annotations

import argparse
import itertools
import resource
import time
from pathlib import Path

import numpy as np
import torch
from benchio import save
from rich.console import Console
from rich.table import Table

from scots_core.config import EmbedConfig, augment_spec
from scots_core.datasets import Dataset, Normalizer
from scots_core.diffusion import build_dit, ddim_inpaint, train_stitcher
from scots_core.embedding import train_embedding


def matmul_peak(threads: int, n: int = 2048, reps: int = 10, dtype: torch.dtype = torch.float32) -> float:
    a, b = torch.randn(n, n, dtype=dtype), torch.randn(n, n, dtype=dtype)
    a @ b
    t0 = time.perf_counter()
    for _ in range(reps):
        a @ b
    return 2 * n**3 * reps / (time.perf_counter() - t0)


def row(stage: str, batch: int, seconds: float, flops: float, peak: float) -> dict:
    return {
        "stage": stage,
        "batch": batch,
        "seconds": seconds,
        "flops": flops,
        "gflops_per_s": flops / seconds / 1e9,
        "fraction_of_matmul_peak": flops / seconds / peak,
    }


def timed(fn, reps: int) -> float:
    fn()
    t0 = time.perf_counter()
    for _ in range(reps):
        fn()
    return (time.perf_counter() - t0) / reps


def walk_dataset(episodes: int = 200, length: int = 201) -> Dataset:
    rng = np.random.default_rng(0)
    obs = np.cumsum(rng.normal(0, 0.2, size=(episodes, length, 2)), axis=1).reshape(-1, 2).astype(np.float32)
    term = np.zeros(len(obs), bool)
    term[length - 1 :: length] = True
    return Dataset(observations=obs, actions=np.zeros_like(obs), terminals=term)


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--out", type=Path, default=Path(__file__).parent / "results" / "speed" / "compute.json")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    peak = matmul_peak(args.threads)
    peak_bf16 = matmul_peak(args.threads, dtype=torch.bfloat16)
    rows = []
    sizes = {"paper": augment_spec("paper").stitcher, "cpu": augment_spec("cpu").stitcher}
    for name, cfg in sizes.items():
        model = build_dit(2, cfg).eval()
        f = model.flops_per_window(cfg.horizon)
        for batch in (50, 100, 200, 400, 1000):
            x = torch.randn(batch, cfg.horizon, 2)
            t = torch.full((batch,), 0.5)
            c = torch.randn(batch, model.cond_dim) if model.cond_dim else None  # start frame: (first, last)
            with torch.no_grad():
                dt = timed(lambda m=model, x=x, t=t, c=c: m(x, t, c), reps=3)
            rows.append(row(f"refine pass ({name} DiT)", batch, dt, f * batch, peak))
        # a full sampling call: sample_steps passes and nothing else, float32 and bf16 (refine.bf16), side by side;
        # the bf16 row's fraction is of the bf16 matmul peak
        batch = 200
        first = torch.randn(batch, 2)
        noise = torch.randn(batch, cfg.horizon, 2)
        cond = torch.randn(batch, model.cond_dim) if model.cond_dim else None
        for bf16, pk in ((False, peak), (True, peak_bf16)):

            def call(m=model, c=cfg, f=first, n=noise, cd=cond, h=bf16):
                return ddim_inpaint(m, f, f, c.horizon, c.sample_steps, 0.5, n, cond=cd, bf16=h)

            dt = timed(call, reps=2)
            rows.append(
                row(
                    f"refine DDIM call ({name} DiT, {cfg.sample_steps} passes{', bf16' if bf16 else ''})",
                    batch,
                    dt,
                    f * batch * cfg.sample_steps,
                    pk,
                )
            )
    data = walk_dataset()
    norm = Normalizer.fit(data.observations)
    for name, cfg in sizes.items():
        steps = 10
        c = cfg.model_copy(update={"steps": steps, "log_every": 10**9})
        t0 = time.perf_counter()
        train_stitcher(data, norm, c, seed=0)
        dt = (time.perf_counter() - t0) / steps
        fl = 3 * build_dit(2, cfg).flops_per_window(cfg.horizon) * cfg.batch_size
        rows.append(row(f"stitcher train step ({name})", cfg.batch_size, dt, fl, peak))
    for name, ecfg in {"paper": augment_spec("paper").embed, "cpu": augment_spec("cpu").embed}.items():
        steps = 10
        c: EmbedConfig = ecfg.model_copy(update={"steps": steps, "log_every": 10**9})
        t0 = time.perf_counter()
        train_embedding(data, c, seed=0)
        dt = (time.perf_counter() - t0) / steps
        dims = [2, *c.hidden, c.latent_dim]
        mlp = sum(2 * a * b for a, b in itertools.pairwise(dims))
        # 2 members; online forward on 2B rows (s, g) with backward (x3), target forward on 3B rows
        fl = 2 * mlp * c.batch_size * (2 * 3 + 3)
        rows.append(row(f"φ train step ({name})", c.batch_size, dt, fl, peak))
    title = f"compute vs dense matmul peak {peak / 1e9:.0f} GFLOP/s (bf16 {peak_bf16 / 1e9:.0f})"
    title += f", {args.threads} threads"
    table = Table(title=title)
    for col in ("stage", "batch", "ms", "GFLOP/s", "% of peak"):
        table.add_column(col, justify="right")
    for r in rows:
        table.add_row(
            r["stage"],
            str(r["batch"]),
            f"{r['seconds'] * 1e3:.1f}",
            f"{r['gflops_per_s']:.0f}",
            f"{100 * r['fraction_of_matmul_peak']:.0f}%",
        )
    Console().print(table)
    result = {
        "matmul_peak_gflops": peak / 1e9,
        "matmul_peak_bf16_gflops": peak_bf16 / 1e9,
        "threads": args.threads,
        "rows": rows,
        "peak_rss_mib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
    }
    save(args.out, result)


if __name__ == "__main__":
    main()
