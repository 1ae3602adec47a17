"""Chunk tasks: thin wrappers that read inputs from paths, call `scots_core`, write outputs atomically and
return a small JSON-able manifest. No algorithm logic lives here.

Each function is plain Python (callable in-process for tests); `workers.ray_tasks` runs them as Ray tasks.
Paths are absolute and chosen by the dispatcher under the service's data directory.

Devices: the tasks of `GPU_TASKS` train or sample on the device `scots_core.device` resolves (`$SCOTS_DEVICE`,
else auto); Ray gives them a GPU share when there is one. The other tasks that load a model run it on the CPU:
Ray gives them no GPU (and hides the GPUs from them), whatever `$SCOTS_DEVICE` says.
"""

from __future__ import annotations

import os
import shutil
import tempfile
import time
from collections.abc import Callable
from functools import lru_cache
from pathlib import Path
from typing import Any

import numpy as np

from scots_core.augment import (
    CHECKPOINT_FILES,
    finalize,
    load_models,
    make_pool,
    refine_part,
    sha256_file,
    stitch_part,
    train_models,
    write_manifest,
)
from scots_core.config import AugmentSpec
from scots_core.datasets import concat, load_npz, save_npz, val_path
from scots_core.envs import make_env
from scots_core.generate import GenerateConfig, generate_episodes
from scots_core.metrics import MetricsConfig, dataset_metrics

# Chunks whose time goes into torch training or sampling. Evaluation stays on the CPU: it steps a MuJoCo env
# with one batch-1 policy call per step, and its many parallel chunks would queue for a shared GPU.
GPU_TASKS = frozenset({"augment_train", "augment_stitch", "augment_refine", "agent_train"})
CPU_ONLY = "cpu"  # the device of the torch work of a task outside GPU_TASKS


def _save_array(path: Path, arr: np.ndarray) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    with os.fdopen(fd, "wb") as fh:
        np.save(fh, arr, allow_pickle=False)
    os.replace(tmp, path)


def _file_entry(path: Path) -> dict[str, Any]:
    return {"path": str(path), "sha256": sha256_file(path), "bytes": path.stat().st_size}


# --- generate ------------------------------------------------------------------------------------------
def generate_chunk(cfg: dict[str, Any], split: str, first: int, count: int, out: str) -> dict[str, Any]:
    t0 = time.perf_counter()
    gen = GenerateConfig.model_validate(cfg)
    part = generate_episodes(gen, split, first, count)
    path = save_npz(Path(out), part)
    return {"files": [_file_entry(path)], "seconds": time.perf_counter() - t0}


def generate_assemble(
    cfg: dict[str, Any], train_parts: list[str], val_parts: list[str], out_dir: str
) -> dict[str, Any]:
    gen = GenerateConfig.model_validate(cfg)
    train = save_npz(Path(out_dir) / f"{gen.dataset}.npz", concat([load_npz(p) for p in train_parts]))
    val = save_npz(val_path(train), concat([load_npz(p) for p in val_parts]))
    env = make_env(gen.dataset)
    try:
        metrics = dataset_metrics(load_npz(train), env, MetricsConfig())
    finally:
        env.close()
    for p in (*train_parts, *val_parts):
        Path(p).unlink(missing_ok=True)
    return {"files": [_file_entry(train), _file_entry(val)], "metrics": metrics, "datasets": [str(train), str(val)]}


# --- augment -------------------------------------------------------------------------------------------
def augment_train(
    dataset: str, spec: dict[str, Any], ck_dir: str, checkpoints: dict[str, str], only: list[str] | None = None
) -> dict[str, Any]:
    s = AugmentSpec.model_validate(spec)
    history: list[tuple[str, int, dict[str, float]]] = []
    timings = train_models(
        load_npz(dataset),
        s,
        Path(ck_dir),
        {k: Path(v) for k, v in checkpoints.items()},
        on_metrics=lambda stage, step, info: history.append((stage, step, info)),
        only=only,
    )
    names = [CHECKPOINT_FILES[k] for k in (only or CHECKPOINT_FILES)]
    files = [_file_entry(Path(ck_dir) / name) for name in names]
    return {"files": files, "timings": timings, "history": history}


@lru_cache(maxsize=1)
def _pool(dataset: str, spec_json: str, ck_dir: str) -> tuple[Any, Any, Any]:
    """A Ray worker process runs many stitch chunks of one job: embed the pool and build its index once."""
    s = AugmentSpec.model_validate_json(spec_json)
    models = load_models(Path(ck_dir))
    return (models, *make_pool(load_npz(dataset), models, s))


def augment_stitch(dataset: str, spec: dict[str, Any], ck_dir: str, first: int, count: int, out: str) -> dict[str, Any]:
    t0 = time.perf_counter()
    s = AugmentSpec.model_validate(spec)
    models, pool, index = _pool(dataset, s.model_dump_json(), ck_dir)
    _save_array(Path(out), stitch_part(pool, index, models, s, first, count))
    return {"files": [_file_entry(Path(out))], "seconds": time.perf_counter() - t0, "pool_windows": pool.size}


def augment_refine(spec: dict[str, Any], ck_dir: str, first: int, stitched: str, out: str) -> dict[str, Any]:
    t0 = time.perf_counter()
    s = AugmentSpec.model_validate(spec)
    models = load_models(Path(ck_dir))
    _save_array(Path(out), refine_part(np.load(stitched), models, s, first))
    return {"files": [_file_entry(Path(out))], "seconds": time.perf_counter() - t0}


def augment_finalize(
    dataset: str,
    name: str,
    env_id: str,
    spec: dict[str, Any],
    ck_dir: str,
    stitched_parts: list[str],
    refined_parts: list[str],
    out_dir: str,
    replay_samples: int,
) -> dict[str, Any]:
    s = AugmentSpec.model_validate(spec)
    models = load_models(Path(ck_dir), CPU_ONLY)  # action labelling only (not a GPU task)
    stitched = np.concatenate([np.load(p) for p in stitched_parts])
    refined = np.concatenate([np.load(p) for p in refined_parts])
    out = Path(out_dir)
    metrics = finalize(
        load_npz(dataset), name, env_id, stitched, refined, models, s, out, MetricsConfig(replay_samples=replay_samples)
    )
    for p in (*stitched_parts, *refined_parts):
        Path(p).unlink(missing_ok=True)
    manifest = write_manifest(out, Path(dataset), env_id, s, metrics, {})
    train = out / f"{name}-augmented.npz"
    files = [_file_entry(p) for p in (train, val_path(train), out / f"{name}-augmented.png", manifest)]
    return {"files": files, "metrics": metrics, "datasets": [str(train), str(val_path(train))]}


# --- train ---------------------------------------------------------------------------------------------
def agent_train(
    cfg: dict[str, Any], datasets: list[str], seed: int, out_dir: str, controller: str | None = None
) -> dict[str, Any]:
    """Train an agent on the concatenated datasets; write its checkpoint directory (staged, then renamed)."""
    from scots_core.agents import save_checkpoint, train
    from scots_core.agents.registry import config_model, load_trained
    from scots_core.config import config_hash

    resolved = config_model(cfg)
    ctrl = load_trained(Path(controller).parent).agent if controller else None
    trained = train(resolved, [load_npz(p) for p in datasets], seed, controller=ctrl)
    out = Path(out_dir)
    stage = out.parent / f".{out.name}.staging"
    shutil.rmtree(stage, ignore_errors=True)
    meta = {
        "datasets": datasets,
        "seed": seed,
        "config_hash": config_hash(trained.cfg),
        "train_seconds": trained.seconds,
    }
    save_checkpoint(stage, trained, meta)
    shutil.rmtree(out, ignore_errors=True)
    os.replace(stage, out)
    files = [_file_entry(out / name) for name in ("agent.pt", "config.json", "train_metrics.json")]
    return {
        "files": files,
        "seconds": trained.seconds,
        "history": trained.history,
        "config": trained.cfg.model_dump(mode="json"),
    }


# --- evaluate ------------------------------------------------------------------------------------------
_EVAL_CACHE: dict[tuple[str, str, int], tuple[Any, Any]] = {}


def _policy_and_env(checkpoint_dir: str, env: str, max_steps: int) -> tuple[Any, Any]:
    """One env (and policy) per worker process, reused by every evaluation chunk it runs. Ray keeps worker
    processes alive between tasks, so this is the actor pool's 'one env per actor' without pinning chunks
    to actors; the env of an older checkpoint is closed when another one arrives (each env holds an fd)."""
    import torch

    from scots_core.agents import load_policy
    from scots_core.envs import make_env

    key = (checkpoint_dir, env, max_steps)
    if key not in _EVAL_CACHE:
        for old in list(_EVAL_CACHE):
            _EVAL_CACHE.pop(old)[1].close()
        torch.set_num_threads(1)
        policy = load_policy(Path(checkpoint_dir), CPU_ONLY)  # evaluation is not a GPU task
        _EVAL_CACHE[key] = (policy, make_env(env, max_episode_steps=max_steps, terminate_at_goal=True))
    return _EVAL_CACHE[key]


def evaluate_chunk(
    checkpoint_dir: str, env: str, episodes: list[list[int]], seed: int, max_steps: int, keep_paths: int = 2
) -> dict[str, Any]:
    from dataclasses import asdict

    from scots_core.evaluate import Episode, run_episodes

    t0 = time.perf_counter()
    policy, maze_env = _policy_and_env(checkpoint_dir, env, max_steps)
    plan = [Episode(int(t), int(i)) for t, i in episodes]
    results = run_episodes(policy, maze_env, plan, seed, max_steps, keep_paths)
    return {"episodes": [asdict(r) for r in results], "seconds": time.perf_counter() - t0, "files": []}


def evaluate_summarize(parts: list[list[dict[str, Any]]], env: str, title: str, out_dir: str) -> dict[str, Any]:
    """Per-task and overall success from the chunks' episodes; eval.json + eval.png."""
    from scots_core.evaluate import EpisodeResult, summarize, write_report

    results = sorted((EpisodeResult(**e) for part in parts for e in part), key=lambda r: (r.task_id, r.index))
    summary = {**summarize(results), "env": env}
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    write_report(summary, results, out / "eval.json", out / "eval.png", title, env)
    return {"files": [_file_entry(out / "eval.json"), _file_entry(out / "eval.png")], "summary": summary}


TASKS: dict[str, Callable[..., dict[str, Any]]] = {
    "generate_chunk": generate_chunk,
    "generate_assemble": generate_assemble,
    "augment_train": augment_train,
    "augment_stitch": augment_stitch,
    "augment_refine": augment_refine,
    "augment_finalize": augment_finalize,
    "agent_train": agent_train,
    "evaluate_chunk": evaluate_chunk,
    "evaluate_summarize": evaluate_summarize,
}


def run_task(name: str, kwargs: dict[str, Any]) -> dict[str, Any]:
    """Entry point of every chunk: look up the task by name and call it with its payload."""
    return TASKS[name](**kwargs)
