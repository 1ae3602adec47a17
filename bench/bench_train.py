"""Benchmark: training throughput (gradient steps/s) of every learned model, against the code at a baseline
commit, this machine's single-thread matmul peak and OGBench's JAX agents, measured in one run.

Models: the GC agents (gcbc, gciql, hiql, crl, qrl), φ (the embedding), the stitcher and HD's two levels
(the stitcher's model and loss; the high level on windows of 25-row strides). Sizes: `cpu` (the `cpu`
profile: agents batch 256 with 256³ MLPs) and `paper` (OGBench's: batch 1024, 512³). Columns per model and
size: steps/s float32 and bfloat16 (autocast), one training alone (1 thread; and 2 threads) and two side by
side (separate processes, 1 thread each, one per core), the baseline's float32 steps/s (a git worktree of
`--baseline`, run from the same script in a subprocess), achieved GFLOP/s (matmul FLOPs of one step counted
by torch's FlopCounterMode) and its fraction of the measured peak.

Every measurement is a fresh subprocess that trains on a synthetic random-walk dataset (2-D states and
actions, 1001-row episodes) through the library's own training loop (`train_agent`, `train_embedding`,
`train_stitcher`), timed from its log callback: one warm-up round, then `--rounds` rounds of `--steps`
steps. Each measurement runs `--repeats` times in fresh processes, round-robin with the others of the same
model and size (before, after, bf16, ...), so that outside load falls on all alike; the best round is
reported (the least disturbed) and the JSON keeps every round and the median.

    .venv/bin/python bench/bench_train.py                  # everything (writes bench/results/speed/train.json)
    .venv/bin/python bench/bench_train.py --quick          # cpu size only, fewer steps
    .venv/bin/python bench/bench_train.py --models hiql gciql --sizes paper --no-baseline
"""

from __future__ import annotations

import argparse
import contextlib
import itertools
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

from benchio import commit, save

ROOT = Path(__file__).resolve().parent.parent
AGENTS = ("gcbc", "gciql", "hiql", "crl", "qrl")
MODELS = (*AGENTS, "phi", "stitcher", "hd_high", "hd_low")
SIZES = ("cpu", "paper")
DTYPES = ("float32", "bfloat16")

# OGBench's JAX agents (impls/ at the commit SCoTS pins), measured on this project's 2-core machine with the
# same sizes, back to back, nothing else running (issue 18). No JAX is installed here: quoted, not re-measured.
JAX_REFERENCE: dict[tuple[str, str], tuple[float, float]] = {
    ("hiql", "cpu"): (41.0, 41.0),
    ("gciql", "paper"): (6.1, 6.4),
    ("hiql", "paper"): (4.2, 4.4),
}


# ---------------------------------------------------------------- worker (runs inside the measured tree)


def _walk_dataset(episodes: int = 300, length: int = 1001) -> Any:
    import numpy as np

    from scots_core.datasets import Dataset

    rng = np.random.default_rng(0)
    steps = rng.normal(0, 0.2, size=(episodes, length, 2))
    obs = np.cumsum(steps, axis=1).reshape(-1, 2).astype(np.float32)
    actions = np.clip(steps.reshape(-1, 2) * 4, -1, 1).astype(np.float32)
    terminals = np.zeros(len(obs), bool)
    terminals[length - 1 :: length] = True
    return Dataset(observations=obs, actions=actions, terminals=terminals)


def _stitcher_cfg(model: str, size: str) -> Any:
    from scots_core.agents.registry import agent_config
    from scots_core.config import augment_spec

    if model == "stitcher":
        return augment_spec(size).stitcher  # type: ignore[arg-type]
    hd = agent_config("hd", size)  # type: ignore[arg-type]
    return hd.high if model == "hd_high" else hd.low


def _count_flops(spec: dict[str, Any]) -> float:
    """Matmul FLOPs (forward + backward) of one training step, counted by torch on one batch."""
    import numpy as np
    import torch
    from torch.utils.flop_counter import FlopCounterMode

    model, size = spec["model"], spec["size"]
    data = _walk_dataset(20)
    counter = FlopCounterMode(display=False)
    if model in AGENTS:
        from scots_core.agents.common import GoalSampler
        from scots_core.agents.registry import agent_config, build_agent

        cfg = agent_config(model, size, "pointmaze-medium-stitch-v0.npz")  # type: ignore[arg-type]
        agent = build_agent(cfg, 2, 2)
        batch = {
            k: torch.from_numpy(v)
            for k, v in GoalSampler.from_dataset(data).sample(np.random.default_rng(0), cfg).items()
        }
        with counter:
            agent.loss(batch)[0].backward()
    elif model == "phi":
        from scots_core.config import augment_spec
        from scots_core.embedding import GoalSampler as PhiSampler
        from scots_core.embedding import ivl_loss
        from scots_core.nets import EnsembleMLP

        cfg = augment_spec(size).embed  # type: ignore[arg-type]
        online = EnsembleMLP(2, 2, cfg.hidden, cfg.latent_dim)
        target = EnsembleMLP(2, 2, cfg.hidden, cfg.latent_dim).requires_grad_(False)
        np_batch = PhiSampler.from_dataset(data).sample(
            np.random.default_rng(0), cfg.batch_size, cfg.discount, 0.6, 0.4
        )
        with counter:
            ivl_loss(online, target, {k: torch.from_numpy(v) for k, v in np_batch.items()}, cfg)[0].backward()
    else:
        from scots_core.diffusion import build_dit, diffusion_loss

        cfg = _stitcher_cfg(model, size)
        dit = build_dit(2, cfg)
        x0 = torch.randn(cfg.batch_size, cfg.horizon, 2)
        t = torch.rand(cfg.batch_size)
        cond = torch.randn(cfg.batch_size, 4) if cfg.frame == "start" else None
        with counter:
            diffusion_loss(dit, x0, t, torch.randn_like(x0), cond).backward()
    return float(counter.get_total_flops())


def _train(spec: dict[str, Any], total: int, log_every: int, on_log: Any) -> None:
    """The library's own training loop for `spec`'s model and size, `total` steps."""
    import torch

    model, size, data = spec["model"], spec["size"], _walk_dataset()
    if model in AGENTS:
        from scots_core.agents.common import GoalSampler, train_agent
        from scots_core.agents.registry import agent_config, build_agent

        over: dict[str, Any] = {"steps": total, "log_every": log_every, "threads": int(spec["threads"])}
        if spec["bf16"]:
            over["bf16"] = True
        torch.manual_seed(0)
        cfg = agent_config(model, size, "pointmaze-medium-stitch-v0.npz", over)  # type: ignore[arg-type]
        train_agent(build_agent(cfg, 2, 2), GoalSampler.from_dataset(data), cfg, 0, on_log)
    elif model == "phi":
        from scots_core.config import augment_spec
        from scots_core.embedding import train_embedding

        cfg = augment_spec(size).embed.model_copy(update={"steps": total, "log_every": log_every})  # type: ignore[arg-type]
        train_embedding(data, cfg, 0, on_log, **({"bf16": True} if spec["bf16"] else {}))
    else:
        from scots_core.datasets import Normalizer
        from scots_core.diffusion import train_stitcher

        update = {"steps": total, "log_every": log_every, "bf16": bool(spec["bf16"])}
        cfg = _stitcher_cfg(model, size).model_copy(update=update)
        stride = 25 if model == "hd_high" else 1
        train_stitcher(data, Normalizer.fit(data.observations), cfg, 0, on_log, stride=stride)


def _sampling_seconds(spec: dict[str, Any], reps: int = 20) -> float:
    """Seconds per step spent drawing the batch in numpy (invisible to torch's profiler)."""
    import numpy as np

    model, size, data = spec["model"], spec["size"], _walk_dataset()
    rng = np.random.default_rng(0)
    if model in AGENTS:
        from scots_core.agents.common import GoalSampler
        from scots_core.agents.registry import agent_config

        cfg = agent_config(model, size, "pointmaze-medium-stitch-v0.npz")  # type: ignore[arg-type]
        sampler = GoalSampler.from_dataset(data)
        draw: Any = lambda: sampler.sample(rng, cfg)  # noqa: E731
    elif model == "phi":
        from scots_core.config import augment_spec
        from scots_core.embedding import GoalSampler as PhiSampler

        ecfg = augment_spec(size).embed  # type: ignore[arg-type]
        phi_sampler = PhiSampler.from_dataset(data)
        draw = lambda: phi_sampler.sample(rng, ecfg.batch_size, ecfg.discount, ecfg.p_trajgoal, ecfg.p_randomgoal)  # noqa: E731
    else:
        scfg = _stitcher_cfg(model, size)
        starts = np.arange(len(data.observations) - scfg.horizon * 25)

        def draw() -> None:  # what train_stitcher draws per step: window starts, noise levels, noise
            rng.choice(starts, size=scfg.batch_size)
            rng.uniform(1e-3, 1.0, size=scfg.batch_size).astype(np.float32)
            rng.standard_normal((scfg.batch_size, scfg.horizon, 2)).astype(np.float32)

    draw()
    t0 = time.perf_counter()
    for _ in range(reps):
        draw()
    return (time.perf_counter() - t0) / reps


MATMUL_OPS = ("aten::mm", "aten::addmm", "aten::bmm", "aten::baddbmm", "aten::_scaled_dot_product", "aten::_flash")
OPTIMIZER_OPS = ("aten::_fused_adam", "Optimizer.", "aten::_foreach_lerp", "aten::lerp")
NORM_ACT_OPS = ("aten::gelu", "aten::native_layer_norm", "aten::layer_norm", "aten::mish", "aten::silu")


def profile_worker(spec: dict[str, Any]) -> dict[str, Any]:
    """Where one training step's time goes: torch's profiler over `steps` steps after a warm-up round."""
    import torch
    from torch.profiler import ProfilerActivity, profile

    if spec.get("cpu") is not None:
        os.sched_setaffinity(0, {int(spec["cpu"])})
    torch.set_num_threads(int(spec["threads"]))
    steps = int(spec["steps"])
    prof = profile(activities=[ProfilerActivity.CPU])
    stamps: list[float] = []

    def on_log(step: int, info: dict[str, float]) -> None:
        stamps.append(time.perf_counter())
        if step == steps:
            prof.start()
        elif step == 2 * steps:
            prof.stop()

    _train(spec, 2 * steps, steps, on_log)
    wall = (stamps[1] - stamps[0]) / steps
    groups = {"matmul": 0.0, "optimizer + target update": 0.0, "GELU / LayerNorm / Mish": 0.0, "other torch ops": 0.0}
    for ev in prof.key_averages():
        t = ev.self_cpu_time_total / 1e6 / steps
        if ev.key.startswith(MATMUL_OPS):
            groups["matmul"] += t
        elif ev.key.startswith(OPTIMIZER_OPS):
            groups["optimizer + target update"] += t
        elif ev.key.startswith(NORM_ACT_OPS) or ev.key.startswith(tuple(k + "_backward" for k in NORM_ACT_OPS)):
            groups["GELU / LayerNorm / Mish"] += t
        elif ev.key.startswith("aten::"):
            groups["other torch ops"] += t
    sampling = _sampling_seconds(spec)
    groups["batch sampling (numpy)"] = sampling
    groups["Python, autograd engine, profiler"] = max(0.0, wall - sum(groups.values()))
    return {"seconds_per_step_profiled": wall, "seconds": groups}


def run_worker(spec: dict[str, Any]) -> dict[str, Any]:
    """Train one model for (rounds + 1) · steps steps; seconds per round from the log callback."""
    import torch

    if spec.get("profile"):
        return profile_worker(spec)
    if spec.get("cpu") is not None:
        os.sched_setaffinity(0, {int(spec["cpu"])})
    torch.set_num_threads(int(spec["threads"]))
    steps, rounds = int(spec["steps"]), int(spec["rounds"])
    stamps: list[float] = []

    def on_log(step: int, info: dict[str, float]) -> None:
        stamps.append(time.perf_counter())

    _train(spec, steps * (rounds + 1), steps, on_log)
    rates = [steps / (b - a) for a, b in itertools.pairwise(stamps)]
    out: dict[str, Any] = {"steps_per_s": rates}
    # the peak under the same conditions as the training it is compared with (same process, same load)
    out["peak_gflops"] = matmul_peak("bfloat16" if spec["bf16"] else "float32")
    if spec.get("flops"):
        out["flops_per_step"] = _count_flops(spec)
    return out


# ---------------------------------------------------------------- driver


def profile_table(args: argparse.Namespace, cpu: int, out: Path) -> None:
    """--profile: one profiled float32 round per model and size, as a table of milliseconds and shares."""
    from rich.console import Console
    from rich.table import Table

    rows = []
    for size in args.sizes:
        for model in args.models:
            steps = args.steps or {"cpu": 10, "paper": 3}[size]
            spec = {"model": model, "size": size, "steps": steps, "threads": 1, "bf16": False, "profile": True}
            res = measure(ROOT, [{**spec, "cpu": cpu}])[0]
            rows.append({"model": model, "size": size, **res})
            print(json.dumps({"model": model, "size": size}), flush=True)
    groups = next((list(r["seconds"]) for r in rows if "seconds" in r), [])
    table = Table(title="where a float32 training step's time goes (1 thread; ms per step, share of the step)")
    for col in ["model", "size", "ms/step", *groups]:
        table.add_column(col, justify="right")
    for r in rows:
        if "seconds" not in r:
            table.add_row(r["model"], r["size"], r.get("error", "err"))
            continue
        wall = r["seconds_per_step_profiled"]
        cells = [f"{1e3 * r['seconds'][g]:.1f} ({100 * r['seconds'][g] / wall:.0f} %)" for g in groups]
        table.add_row(r["model"], r["size"], f"{1e3 * wall:.1f}", *cells)
    Console(width=220).print(table)
    save(out, {"started": time.strftime("%Y-%m-%d %H:%M:%S"), "rows": rows})


def matmul_peak(dtype_name: str, n: int = 2048, reps: int = 8, threads: int | None = None) -> float:
    """Dense matmul GFLOP/s (n x n) on `threads` (None: torch's current setting), best of 3 timed batches."""
    import torch

    if threads is not None:
        torch.set_num_threads(threads)
    dtype = getattr(torch, dtype_name)
    a, b = torch.randn(n, n, dtype=dtype), torch.randn(n, n, dtype=dtype)
    a @ b
    best = 0.0
    for _ in range(3):
        t0 = time.perf_counter()
        for _ in range(reps):
            a @ b
        best = max(best, 2 * n**3 * reps / (time.perf_counter() - t0) / 1e9)
    return best


def _launch(tree: Path, spec: dict[str, Any]) -> subprocess.Popen[str]:
    env = {**os.environ, "PYTHONPATH": str(tree), "OMP_NUM_THREADS": str(spec["threads"])}
    cmd = [sys.executable, str(Path(__file__).resolve()), "--worker", json.dumps(spec)]
    return subprocess.Popen(cmd, cwd=tree, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def _collect(proc: subprocess.Popen[str]) -> dict[str, Any]:
    out, err = proc.communicate()
    if proc.returncode != 0:
        return {"error": err.strip().splitlines()[-1] if err.strip() else f"exit {proc.returncode}"}
    return json.loads(out.strip().splitlines()[-1])


def measure(tree: Path, specs: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """Run the specs at the same time (one process each) and return their results."""
    return [_collect(p) for p in [_launch(tree, s) for s in specs]]


def _summary(results: list[dict[str, Any]]) -> dict[str, Any]:
    """Best and median over the rounds of every repeat of one measurement."""
    errors = [r["error"] for r in results if "error" in r]
    rates = [x for r in results if "error" not in r for x in r["steps_per_s"]]
    if not rates:
        return {"error": errors[0] if errors else "no rounds"}
    out: dict[str, Any] = {"best": max(rates), "median": statistics.median(rates), "rounds": rates}
    flops = [r["flops_per_step"] for r in results if "flops_per_step" in r]
    if flops:
        out["flops_per_step"] = flops[0]
    peaks = [r["peak_gflops"] for r in results if "peak_gflops" in r]
    if peaks:
        out["peak_gflops"] = max(peaks)
    return out


def measure_interleaved(jobs: dict[str, tuple[Path, list[dict[str, Any]]]], repeats: int) -> dict[str, Any]:
    """Each job (label -> tree, specs run at the same time) `repeats` times, round-robin over the jobs, so
    that load from outside the benchmark falls on all of them alike; per label the summary of each spec."""
    raw: dict[str, list[list[dict[str, Any]]]] = {k: [] for k in jobs}
    for rep in range(repeats):
        for label, (tree, specs) in jobs.items():
            specs = [{**s, "flops": s.get("flops", False) and rep == 0} for s in specs]
            raw[label].append(measure(tree, specs))
    out: dict[str, Any] = {}
    for label, reps in raw.items():
        per_spec = [_summary([rep[i] for rep in reps]) for i in range(len(jobs[label][1]))]
        out[label] = per_spec[0] if len(per_spec) == 1 else per_spec
    return out


@contextlib.contextmanager
def baseline_tree(rev: str | None, given: Path | None):
    """A checkout of `rev` in a temporary git worktree (removed afterwards), `given` as is, or None."""
    if given is not None or rev is None:
        yield given
        return
    tmp = Path(tempfile.mkdtemp(prefix="scots-base-"))
    path = tmp / "tree"
    subprocess.run(["git", "worktree", "add", "--detach", str(path), rev], cwd=ROOT, check=True, capture_output=True)
    try:
        yield path
    finally:
        subprocess.run(["git", "worktree", "remove", "--force", str(path)], cwd=ROOT, check=False, capture_output=True)
        tmp.rmdir()


def _fmt(x: Any, digits: int = 1) -> str:
    if isinstance(x, dict):
        if "error" in x:
            return "–" if "no bf16 switch" in x["error"] else "err"
        return f"{x['best']:.{digits}f}"
    return "–" if x is None else f"{x:.{digits}f}"


def markdown(result: dict[str, Any]) -> str:
    """The results file as a markdown table (steps/s, best round; '–' where not measured)."""
    lines = [
        "| model | size | before f32 | f32 | after/before | bf16 | bf16/before | f32 2 threads | bf16 2 threads "
        "| pair f32 (each) | pair bf16 (each) | % of 1-thread peak f32 / bf16 | JAX |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in result["rows"]:
        before, f32, bf = r.get("baseline_float32") or {}, r["float32"], r.get("bfloat16") or {}

        def ratio(a: dict[str, Any], b: dict[str, Any]) -> str:
            return f"{a['best'] / b['best']:.2f}×" if "best" in a and "best" in b else "–"

        pairs = [r.get(f"{dt}_pair") for dt in DTYPES]
        pair_txt = [" / ".join(_fmt(x) for x in pair) if pair else "–" for pair in pairs]
        frac = " / ".join(f"{100 * x['fraction_of_peak']:.0f} %" if "fraction_of_peak" in x else "–" for x in (f32, bf))
        jax = r.get("jax_reference")
        jax_txt = "–" if not jax else (f"{jax[0]:g}" if jax[0] == jax[1] else f"{jax[0]:g}–{jax[1]:g}")
        cells = [r["model"], r["size"], _fmt(before or None), _fmt(f32), ratio(f32, before), _fmt(bf or None)]
        cells += [ratio(bf, before), _fmt(r.get("float32_2threads")), _fmt(r.get("bfloat16_2threads")), *pair_txt]
        cells += [frac, jax_txt]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--models", nargs="+", default=list(MODELS), choices=MODELS)
    p.add_argument("--sizes", nargs="+", default=list(SIZES), choices=SIZES)
    p.add_argument("--steps", type=int, default=None, help="steps per timed round (default: by size)")
    p.add_argument("--rounds", type=int, default=3, help="timed rounds after one warm-up round")
    p.add_argument("--repeats", type=int, default=2, help="fresh processes per measurement, interleaved")
    p.add_argument("--quick", action="store_true", help="cpu size, 2 rounds of few steps, no 2-thread column")
    p.add_argument("--baseline", default="HEAD", help="git revision measured as 'before' (float32 solo)")
    p.add_argument("--baseline-dir", type=Path, default=None, help="an existing checkout to use as the baseline")
    p.add_argument("--no-baseline", action="store_true")
    p.add_argument("--no-pair", action="store_true", help="skip the two-side-by-side column")
    p.add_argument("--no-bf16", action="store_true")
    p.add_argument("--cores", type=int, nargs="+", default=None, help="CPUs for the workers (default: this process's)")
    p.add_argument("--out", type=Path, default=ROOT / "bench" / "results" / "speed" / "train.json")
    p.add_argument("--profile", action="store_true", help="only the time breakdown of a step (float32, 1 thread)")
    p.add_argument("--markdown", type=Path, default=None, help="print a results file as a markdown table")
    p.add_argument("--worker", help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if args.worker:
        print(json.dumps(run_worker(json.loads(args.worker))))
        return
    if args.markdown:
        print(markdown(json.loads(args.markdown.read_text())))
        return
    from rich.console import Console
    from rich.table import Table

    if args.quick:
        args.sizes, args.rounds, args.repeats = ["cpu"], 2, 1
    cores = args.cores or sorted(os.sched_getaffinity(0))
    if args.profile:
        out = args.out if args.out != p.get_default("out") else args.out.with_name("train_profile.json")
        profile_table(args, cores[0], out)
        return
    peak = {"float32": matmul_peak("float32", threads=1), "bfloat16": matmul_peak("bfloat16", threads=1)}
    # rounds of a few seconds: 30-step rounds at cpu size (under 1 s) put the bf16/float32 ratio anywhere in
    # 0.8-1.5x between runs (bench/results/speed/train.json vs train_cpu_long_rounds.json)
    default_steps = {"cpu": 10 if args.quick else 150, "paper": 6 if args.quick else 10}
    rows: list[dict[str, Any]] = []
    started = time.strftime("%Y-%m-%d %H:%M:%S")
    rev = None if args.no_baseline else args.baseline
    with baseline_tree(rev, args.baseline_dir) as base:
        for size in args.sizes:
            for model in args.models:
                steps = args.steps or default_steps[size]
                if model in ("stitcher", "hd_high", "hd_low"):  # 5-10x slower steps than the agents
                    steps = max(2, steps // (2 if size == "paper" else 4))
                spec = {"model": model, "size": size, "steps": steps, "rounds": args.rounds, "threads": 1}
                spec.update(cpu=cores[0], bf16=False)
                jobs: dict[str, tuple[Path, list[dict[str, Any]]]] = {"float32": (ROOT, [{**spec, "flops": True}])}
                if base is not None:
                    jobs["baseline_float32"] = (base, [spec])
                if not args.no_bf16:
                    jobs["bfloat16"] = (ROOT, [{**spec, "bf16": True}])
                if not args.quick and len(cores) > 1:
                    jobs["float32_2threads"] = (ROOT, [{**spec, "threads": 2, "cpu": None}])
                    if not args.no_bf16:
                        jobs["bfloat16_2threads"] = (ROOT, [{**spec, "threads": 2, "cpu": None, "bf16": True}])
                if not args.no_pair:
                    for dt in ("float32",) + (() if args.no_bf16 else ("bfloat16",)):
                        pair = [{**spec, "bf16": dt == "bfloat16", "cpu": cores[i % len(cores)]} for i in range(2)]
                        jobs[f"{dt}_pair"] = (ROOT, pair)
                row: dict[str, Any] = {"model": model, "size": size, "steps_per_round": steps}
                row.update(measure_interleaved(jobs, args.repeats))
                jax = JAX_REFERENCE.get((model, size))
                row["jax_reference"] = list(jax) if jax else None
                flops = row["float32"].get("flops_per_step")
                if flops:
                    for dt in ("float32", "bfloat16"):
                        if dt in row and "best" in row[dt]:
                            peak[dt] = max(peak[dt], row[dt].get("peak_gflops", 0.0))
                            row[dt]["gflops_per_s"] = flops * row[dt]["best"] / 1e9
                            row[dt]["fraction_of_peak"] = row[dt]["gflops_per_s"] / row[dt].get("peak_gflops", peak[dt])
                rows.append(row)
                print(json.dumps({k: row[k] for k in ("model", "size")}), _fmt(row["float32"]), flush=True)

    title = f"training steps/s (best of {args.repeats} x {args.rounds} rounds; 1 thread unless noted)"
    table = Table(title=title)
    columns = ["model", "size", "before f32", "f32", "after/before", "bf16", "f32 2 threads", "bf16 2 threads"]
    columns += ["pair f32 (each)", "pair bf16 (each)", "pair/solo f32", "% of peak f32/bf16", "JAX", "best/JAX"]
    for col in columns:
        table.add_column(col, justify="right")
    for r in rows:
        before, f32 = r.get("baseline_float32"), r["float32"]
        gain = f"{f32['best'] / before['best']:.2f}" if before and "best" in before and "best" in f32 else "–"
        pairs = {dt: r.get(f"{dt}_pair") for dt in ("float32", "bfloat16")}
        pair_txt = {dt: " / ".join(_fmt(x) for x in v) if v else "–" for dt, v in pairs.items()}
        eff = "–"
        if pairs["float32"] and all("best" in x for x in pairs["float32"]) and "best" in f32:
            r["pair_over_solo_float32"] = statistics.mean(x["best"] for x in pairs["float32"]) / f32["best"]
            eff = f"{100 * r['pair_over_solo_float32']:.0f} %"
        frac = "/".join(
            f"{100 * r[dt]['fraction_of_peak']:.0f}" if dt in r and "fraction_of_peak" in r[dt] else "–"
            for dt in ("float32", "bfloat16")
        )
        jax, vs_jax = r["jax_reference"], "–"
        if jax is not None:
            best = max(
                x["best"]
                for x in (f32, *(r.get(k) or {} for k in ("bfloat16", "float32_2threads", "bfloat16_2threads")))
                if "best" in x
            )
            vs_jax = f"{best / jax[1]:.2f}–{best / jax[0]:.2f}" if jax[0] != jax[1] else f"{best / jax[0]:.2f}"
        table.add_row(
            r["model"],
            r["size"],
            _fmt(before),
            _fmt(f32),
            gain,
            _fmt(r.get("bfloat16")),
            _fmt(r.get("float32_2threads")),
            _fmt(r.get("bfloat16_2threads")),
            pair_txt["float32"],
            pair_txt["bfloat16"],
            eff,
            frac,
            "–" if jax is None else (f"{jax[0]:g}" if jax[0] == jax[1] else f"{jax[0]:g}–{jax[1]:g}"),
            vs_jax,
        )
    Console(width=200).print(table)
    print(f"single-thread matmul peak: {peak['float32']:.0f} GFLOP/s float32, {peak['bfloat16']:.0f} bfloat16")
    result = {
        "started": started,
        "commit": commit(),
        "baseline": None if rev is None and args.baseline_dir is None else str(args.baseline_dir or rev),
        "command": " ".join(sys.argv),
        "cores": cores,
        "matmul_peak_gflops_1thread": peak,
        "jax_reference_provenance": "issue 18: OGBench's JAX agents on this machine kind, same sizes, quoted",
        "rows": rows,
    }
    save(args.out, result)


if __name__ == "__main__":
    main()
