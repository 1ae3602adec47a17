"""Chunk tasks: thin wrappers that read inputs from paths, call `scots_core`, write outputs atomically and
return a small JSON-able manifest. No algorithm logic lives here.

Each function is plain Python (callable in-process for tests); `workers.ray_tasks` runs them as Ray tasks.
Paths are absolute and chosen by the dispatcher under the service's data directory.

Every writer is idempotent and atomic under two overlapping runs of the same chunk: it writes into a
per-attempt staging folder (`<job>/.staging/<task>-<random>`), fsyncs each file, renames each into place and
fsyncs the folder; a chunk never deletes its inputs (the dispatcher removes a job's intermediate parts after the
job's terminal commit). A chunk is deterministic, so any run's files are the same bytes.

Fault injection (tests only, off by default): `run_task(..., fault="task:point[:attempt],...")`, or
`$SCOTS_FAULT_INJECT`, stops the named task at `point` on the given attempt (default 1): `after_write` raises
`InjectedFault`, `kill_after_write` ends the worker process, both after the chunk's files are in place and before
its result reaches the dispatcher (the window between a chunk's write and its commit).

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

from scots_core.atomic import atomic_write, fsync_path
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
from scots_core.resume import Resume

# Chunks whose time goes into torch training or sampling. Evaluation stays on the CPU: it steps a MuJoCo env
# with one batch-1 policy call per step, and its many parallel chunks would queue for a shared GPU.
GPU_TASKS = frozenset({"augment_train", "augment_stitch", "augment_refine", "agent_train"})
CPU_ONLY = "cpu"  # the device of the torch work of a task outside GPU_TASKS


FAULT_ENV = "SCOTS_FAULT_INJECT"
FAULT_POINTS = frozenset({"after_write", "kill_after_write"})


class InjectedFault(RuntimeError):
    """Raised by the fault-injection hook (tests only)."""


def _staging(dest: Path, task: str) -> Path:
    """A fresh staging folder of this attempt, beside the job's `out` folder (never inside it: the augment
    manifest lists every file under `out`)."""
    root = next((p.parent for p in (dest, *dest.parents) if p.name == "out"), dest.parent) / ".staging"
    root.mkdir(parents=True, exist_ok=True)
    return Path(tempfile.mkdtemp(prefix=f"{task}-", dir=root))


def _resume(dest: Path, chunk: str) -> Resume:
    """The training state of one chunk, beside the job's `out` folder and shared by the chunk's attempts: a
    chunk retried after a lost worker resumes its training where the last attempt's state was written (every
    attempt draws the same steps, so whichever attempt wrote it, the state is the one the training reaches)."""
    root = next((p.parent for p in (dest, *dest.parents) if p.name == "out"), dest.parent) / ".resume"
    return Resume(root / chunk)


def _publish(stage: Path, dest: Path, names: list[str]) -> list[Path]:
    """Move `names` from `stage` into `dest`, each fsynced then renamed (atomic: a reader sees one whole run's
    file), then fsync `dest`; the staging folder is removed."""
    dest.mkdir(parents=True, exist_ok=True)
    for name in names:
        fsync_path(stage / name)
        os.replace(stage / name, dest / name)
    fsync_path(dest)
    shutil.rmtree(stage, ignore_errors=True)
    return [dest / name for name in names]


def _save_array(path: Path, arr: np.ndarray) -> None:
    atomic_write(path, lambda p: np.save(p, arr, allow_pickle=False), suffix=".npy", fsync=True)


def _file_entry(path: Path) -> dict[str, Any]:
    return {"path": str(path), "sha256": sha256_file(path), "bytes": path.stat().st_size}


# --- generate ------------------------------------------------------------------------------------------
def generate_chunk(cfg: dict[str, Any], split: str, first: int, count: int, out: str) -> dict[str, Any]:
    """Episodes [first, first + count) of one split as an npz part at `out` (fsynced); deterministic."""
    t0 = time.perf_counter()
    gen = GenerateConfig.model_validate(cfg)
    part = generate_episodes(gen, split, first, count)
    path = save_npz(Path(out), part)  # temp file + rename
    fsync_path(path)
    fsync_path(path.parent)
    return {"files": [_file_entry(path)], "seconds": time.perf_counter() - t0}


def generate_assemble(
    cfg: dict[str, Any], train_parts: list[str], val_parts: list[str], out_dir: str
) -> dict[str, Any]:
    """Concatenate the parts into the train and val npz (staged, then renamed into `out_dir`), with metrics.

    The parts are left in place: the dispatcher removes them only after the job commits SUCCEEDED."""
    gen = GenerateConfig.model_validate(cfg)
    out = Path(out_dir)
    stage = _staging(out, "generate_assemble")
    staged = save_npz(stage / f"{gen.dataset}.npz", concat([load_npz(p) for p in train_parts]))
    save_npz(val_path(staged), concat([load_npz(p) for p in val_parts]))
    env = make_env(gen.dataset)
    try:
        metrics = dataset_metrics(load_npz(staged), env, MetricsConfig())
    finally:
        env.close()
    train, val = _publish(stage, out, [staged.name, val_path(staged).name])
    return {"files": [_file_entry(train), _file_entry(val)], "metrics": metrics, "datasets": [str(train), str(val)]}


# --- augment -------------------------------------------------------------------------------------------
def augment_train(
    dataset: str, spec: dict[str, Any], ck_dir: str, checkpoints: dict[str, str], only: list[str] | None = None
) -> dict[str, Any]:
    """Train the augmentation models (φ, inverse dynamics, stitcher; `only` a subset) into `ck_dir`.

    Checkpoints given in `checkpoints` are reused instead of trained; files are staged, then renamed."""
    s = AugmentSpec.model_validate(spec)
    history: list[tuple[str, int, dict[str, float]]] = []
    stage_dir = _staging(Path(ck_dir), "augment_train")
    resume = _resume(Path(ck_dir), "augment_train-" + "-".join(sorted(only or CHECKPOINT_FILES)))
    timings = train_models(
        load_npz(dataset),
        s,
        stage_dir,
        {k: Path(v) for k, v in checkpoints.items()},
        on_metrics=lambda stage, step, info: history.append((stage, step, info)),
        only=only,
        resume=resume,
    )
    names = [CHECKPOINT_FILES[k] for k in (only or CHECKPOINT_FILES)]
    files = [_file_entry(p) for p in _publish(stage_dir, Path(ck_dir), names)]
    resume.clear()
    return {"files": files, "timings": timings, "history": history}


@lru_cache(maxsize=1)
def _pool(dataset: str, spec_json: str, ck_dir: str) -> tuple[Any, Any, Any]:
    """A Ray worker process runs many stitch chunks of one job: embed the pool and build its index once."""
    s = AugmentSpec.model_validate_json(spec_json)
    models = load_models(Path(ck_dir))
    return (models, *make_pool(load_npz(dataset), models, s))


def augment_stitch(dataset: str, spec: dict[str, Any], ck_dir: str, first: int, count: int, out: str) -> dict[str, Any]:
    """Stitch trajectories [first, first + count) over the pool of `dataset`; writes an .npy of states."""
    t0 = time.perf_counter()
    s = AugmentSpec.model_validate(spec)
    models, pool, index = _pool(dataset, s.model_dump_json(), ck_dir)
    _save_array(Path(out), stitch_part(pool, index, models, s, first, count))
    return {"files": [_file_entry(Path(out))], "seconds": time.perf_counter() - t0, "pool_windows": pool.size}


def augment_refine(spec: dict[str, Any], ck_dir: str, first: int, stitched: str, out: str) -> dict[str, Any]:
    """Refine the stitched trajectories of one chunk (the stitcher regenerates every window)."""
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
    """Label actions, write the augmented train/val npz, plot and manifest, and the metrics side by side."""
    s = AugmentSpec.model_validate(spec)
    models = load_models(Path(ck_dir), CPU_ONLY)  # action labelling only (not a GPU task)
    stitched = np.concatenate([np.load(p) for p in stitched_parts])
    refined = np.concatenate([np.load(p) for p in refined_parts])
    out = Path(out_dir)
    stage = _staging(out, "augment_finalize")
    metrics = finalize(
        load_npz(dataset),
        name,
        env_id,
        stitched,
        refined,
        models,
        s,
        stage,
        MetricsConfig(replay_samples=replay_samples),
    )
    names = [f"{name}-augmented.npz", f"{name}-augmented-val.npz", f"{name}-augmented.png"]
    assert val_path(stage / names[0]).name == names[1]
    # the manifest lists every file under out (checkpoints included): the staged folder gets links to them
    ck = Path(ck_dir)
    if ck.parent == out and ck.is_dir():
        (stage / ck.name).mkdir()
        for p in ck.iterdir():
            if p.is_file() and not p.name.startswith("."):
                try:
                    os.link(p, stage / ck.name / p.name)
                except OSError:  # a file system without hard links
                    shutil.copy2(p, stage / ck.name / p.name)
    write_manifest(stage, Path(dataset), env_id, s, metrics, {})
    train, val, plot, manifest = _publish(stage, out, [*names, "manifest.json"])
    files = [_file_entry(p) for p in (train, val, plot, manifest)]
    return {"files": files, "metrics": metrics, "datasets": [str(train), str(val)]}


# --- train ---------------------------------------------------------------------------------------------
def agent_train(
    cfg: dict[str, Any], datasets: list[str], seed: int, out_dir: str, controller: str | None = None
) -> dict[str, Any]:
    """Train an agent on the concatenated datasets; write its checkpoint directory (staged, then renamed)."""
    from scots_core.agents.registry import config_model
    from scots_core.experiment import train_checkpoint

    out = Path(out_dir)
    stage = _staging(out, "agent_train")
    ctrl = Path(controller).parent if controller else None  # the controller's agent.pt -> its checkpoint dir
    resume = _resume(out, "agent_train")  # cleared by train_checkpoint once the checkpoint is written
    trained = train_checkpoint(config_model(cfg), [Path(p) for p in datasets], seed, stage, ctrl, resume=resume)
    files = [_file_entry(p) for p in _publish(stage, out, ["agent.pt", "config.json", "train_metrics.json"])]
    return {
        "files": files,
        "seconds": trained.seconds,
        "history": trained.history,
        "config": trained.cfg.model_dump(mode="json"),
    }


# --- evaluate ------------------------------------------------------------------------------------------
_EVAL_CACHE: dict[tuple[str, str, int], tuple[Any, list[Any]]] = {}


def _policy_and_envs(checkpoint_dir: str, env: str, max_steps: int, count: int) -> tuple[Any, list[Any]]:
    """A policy and `count` envs per worker process, reused by every evaluation chunk it runs. Ray keeps worker
    processes alive between tasks, so this is the actor pool's 'envs per actor' without pinning chunks to
    actors; the envs of an older checkpoint are closed when another one arrives (each env holds an fd)."""
    import torch

    from scots_core.agents import load_policy
    from scots_core.evaluate import worker_envs

    key = (checkpoint_dir, env, max_steps)
    if key not in _EVAL_CACHE:
        for old in list(_EVAL_CACHE):
            for e in _EVAL_CACHE.pop(old)[1]:
                e.close()
        torch.set_num_threads(1)
        policy = load_policy(Path(checkpoint_dir), CPU_ONLY)  # evaluation is not a GPU task
        _EVAL_CACHE[key] = (policy, [])
    policy, envs = _EVAL_CACHE[key]
    return policy, worker_envs(envs, count, env, max_steps)


def _pair(cells: Any) -> tuple[tuple[int, int], tuple[int, int]]:
    (a, b), (c, d) = cells
    return (int(a), int(b)), (int(c), int(d))


def evaluate_chunk(
    checkpoint_dir: str,
    env: str,
    episodes: list[list[Any]],
    seed: int,
    max_steps: int,
    keep_paths: int = 2,
    batch: int | None = None,
) -> dict[str, Any]:
    """Roll out `episodes` ([task_id, index], or [pair number, index, [start cell, goal cell]] in a held-out
    suite) of a checkpoint on `env`, up to `batch` of them (default `EVAL_BATCH`) in lockstep
    (`scots_core.evaluate.run_lockstep`), with envs kept per worker and reused."""
    from dataclasses import asdict

    from scots_core.evaluate import EVAL_BATCH, Episode, run_lockstep

    batch = EVAL_BATCH if batch is None else batch
    t0 = time.perf_counter()
    plan = [Episode(int(e[0]), int(e[1]), _pair(e[2]) if len(e) > 2 else None) for e in episodes]
    policy, envs = _policy_and_envs(checkpoint_dir, env, max_steps, max(1, min(batch, len(plan))))
    results = run_lockstep(policy, envs, plan, seed, max_steps, keep_paths)
    return {"episodes": [asdict(r) for r in results], "seconds": time.perf_counter() - t0, "files": []}


def evaluate_summarize(
    parts: list[list[dict[str, Any]]],
    env: str,
    title: str,
    out_dir: str,
    seed: int,
    max_steps: int,
    suite: dict[str, Any] | None = None,
    fingerprint: dict[str, Any] | None = None,
) -> dict[str, Any]:
    """Per-task and overall success from the chunks' episodes; eval.json (the cell's record,
    `scots_core.experiment.eval_record`, with the suite's record and the fingerprint) + eval.png."""
    from scots_core.evaluate import EpisodeResult
    from scots_core.experiment import eval_record, write_eval

    results = [EpisodeResult(**e) for part in parts for e in part]
    # a summary chunk queued by an older server carries neither: its record then has no fingerprint
    summary = eval_record(results, env, seed, max_steps, suite, fingerprint)
    out = Path(out_dir)
    stage = _staging(out, "evaluate_summarize")
    write_eval(summary, results, stage / "eval.json", stage / "eval.png", title)
    files = [_file_entry(p) for p in _publish(stage, out, ["eval.json", "eval.png"])]
    return {"files": files, "summary": summary}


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


def _faults(spec: str | None, name: str, attempt: int) -> set[str]:
    """The points of `spec` ('task:point[:attempt],...') that apply to task `name` at `attempt`."""
    points = set()
    for item in (spec or "").split(","):
        parts = item.strip().split(":")
        if len(parts) < 2 or parts[0] != name:
            continue
        if parts[1] not in FAULT_POINTS:
            raise ValueError(f"{FAULT_ENV}: unknown point '{parts[1]}' (one of {sorted(FAULT_POINTS)})")
        if attempt == (int(parts[2]) if len(parts) > 2 else 1):
            points.add(parts[1])
    return points


def run_task(name: str, kwargs: dict[str, Any], attempt: int = 1, fault: str | None = None) -> dict[str, Any]:
    """Entry point of every chunk: look up the task by name and call it with its payload. `attempt` is the
    dispatcher's attempt number (echoed in the result); `fault` (else `$SCOTS_FAULT_INJECT`) is for tests."""
    points = _faults(fault if fault is not None else os.environ.get(FAULT_ENV), name, attempt)
    result = TASKS[name](**kwargs)
    if "kill_after_write" in points:
        os._exit(137)  # as a SIGKILL would: no cleanup, no result
    if "after_write" in points:
        raise InjectedFault(f"{name}: injected fault after its write (attempt {attempt})")
    return {**result, "attempt": attempt}
