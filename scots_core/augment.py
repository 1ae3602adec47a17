"""The augmentation pipeline: dataset in, SCoTS-augmented OGBench npz (+ val), checkpoints, manifest out.

Stages (each a function here, called in sequence by `augment` and one by one by the Ray workers):
    train_models   φ, inverse dynamics and the stitcher (or reuse given checkpoints) -> checkpoints/
    stitch_part    trajectories [first, first + count): pool + exact KNN + lockstep stitching -> raw states
    refine_part    the same trajectories refined (every window, or with refine.junction_horizon the states
                   around every junction, regenerated with its endpoints fixed)
    finalize       label actions, write `<name>-augmented.npz` / `-val.npz`, metrics (original vs unrefined vs
                   augmented), plot and manifest
A part depends only on (spec, dataset, checkpoints, first, count), so any split into parts gives the same files
as the local run with the same `stitch.chunk_trajectories`. The local run stages everything in a hidden folder
and moves it into place at the end: a failure leaves no partial artefact.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import platform
import shutil
import time
from collections.abc import Callable, Collection
from dataclasses import dataclass, field
from importlib import metadata
from pathlib import Path
from typing import Any

import numpy as np
import torch

from scots_core.atomic import atomic_write_json
from scots_core.checkpoints import (
    load_embedding,
    load_invdyn,
    load_stitcher,
    save_embedding,
    save_invdyn,
    save_stitcher,
)
from scots_core.config import AugmentSpec, canonical_json, config_hash
from scots_core.datasets import Dataset, Normalizer, load_npz, save_npz, val_path
from scots_core.device import DeviceLike, module_device, resolve_device, use_bf16
from scots_core.diffusion import StitcherModel, train_stitcher
from scots_core.embedding import embed, train_embedding
from scots_core.envs import MazeEnv, make_env, parse_env_id
from scots_core.invdyn import InverseDynamics, train_inverse_dynamics
from scots_core.metrics import MetricsConfig, dataset_metrics, replay_error
from scots_core.nets import MLP
from scots_core.plots import plot_trajectories

# sha256_file is re-exported: service and workers import it from here
from scots_core.provenance import machine, sha256_file
from scots_core.refine import refine_trajectories, refine_windows, to_dataset
from scots_core.resume import Resume
from scots_core.stitching import (
    KnnIndex,
    WindowPool,
    build_pool,
    compose,
    junction_rows,
    make_index,
    segments_for,
    stitch_chunk,
)

log = logging.getLogger(__name__)

ProgressFn = Callable[[str, int, int], None]  # (stage, done, total)
MetricFn = Callable[[int, dict[str, float]], None]  # (step, {key: value})
CHECKPOINT_FILES = {"phi": "phi.pt", "invdyn": "invdyn.pt", "stitcher": "stitcher.pt"}


def package_versions() -> dict[str, str]:
    out = {"python": platform.python_version()}
    for pkg in (
        "scots",
        "numpy",
        "torch",
        "faiss-cpu",
        "scipy",
        "ogbench",
        "mujoco",
        "gymnasium",
        "gymnasium-robotics",
    ):
        try:
            out[pkg] = metadata.version(pkg)
        except metadata.PackageNotFoundError:
            out[pkg] = "absent"
    return out


@dataclass
class Models:
    encoder: MLP
    invdyn: InverseDynamics
    invdyn_norm: Normalizer
    stitcher: StitcherModel


# --- stage 1: the learned parts -----------------------------------------------------------------------
def _check_stitcher_horizon(model: StitcherModel, spec: AugmentSpec) -> None:
    want = spec.denoiser_config().horizon
    if model.cfg.horizon != want:
        raise ValueError(
            f"the reused stitcher samples {model.cfg.horizon}-state windows and this spec refines {want}-state ones "
            "(stitcher.horizon, or refine.junction_horizon when set): reuse a stitcher trained for this "
            "refinement or train a new one"
        )


def check_checkpoints(spec: AugmentSpec, checkpoints: dict[str, Path] | None) -> None:
    """Fail before any training when a checkpoint to reuse cannot serve `spec` (a stitcher of another horizon)."""
    if checkpoints and "stitcher" in checkpoints:
        _check_stitcher_horizon(load_stitcher(checkpoints["stitcher"], "cpu"), spec)


def train_models(
    original: Dataset,
    spec: AugmentSpec,
    ck_dir: Path,
    checkpoints: dict[str, Path] | None = None,
    on_metrics: Callable[[str, int, dict[str, float]], None] | None = None,
    only: Collection[str] | None = None,
    device: DeviceLike = None,
    resume: Resume | None = None,
) -> dict[str, float]:
    """Train (or copy the given) φ, inverse dynamics and stitcher into `ck_dir`; returns seconds per stage.
    `resume` (`scots_core.resume`) keeps each training loop's state, so a stopped call resumes mid-training.

    The three are independent given the dataset (each seeds itself), so `only` trains a subset: the service
    runs them as three parallel chunks and gets the same checkpoints as this sequential call. Training runs on
    `device` (`scots_core.device`); the checkpoints hold CPU tensors whatever the device."""
    dev = resolve_device(device)
    wanted = set(only) if only is not None else set(CHECKPOINT_FILES)
    torch.set_num_threads(spec.threads)
    checkpoints = checkpoints or {}
    # a reused stitcher is loaded (and its horizon checked) before anything trains
    reused_stitcher = None
    if "stitcher" in checkpoints and "stitcher" in wanted:
        reused_stitcher = load_stitcher(checkpoints["stitcher"], dev)
        _check_stitcher_horizon(reused_stitcher, spec)
    ck_dir.mkdir(parents=True, exist_ok=True)
    normalizer = Normalizer.fit(original.observations)
    timings: dict[str, float] = {}

    def hook(stage: str) -> MetricFn | None:
        if on_metrics is None:
            return None
        return lambda step, info: on_metrics(stage, step, info)

    def phi() -> None:
        if "phi" in checkpoints:
            encoder, _ = load_embedding(checkpoints["phi"], dev)
        else:
            encoder = train_embedding(original, spec.embed, spec.seed, hook("embed"), dev, resume=resume).encoder
        save_embedding(ck_dir / CHECKPOINT_FILES["phi"], encoder, spec.embed, original.obs_dim)

    def invdyn() -> None:
        if "invdyn" in checkpoints:
            model, norm = load_invdyn(checkpoints["invdyn"], dev)
        else:
            model = train_inverse_dynamics(
                original, normalizer, spec.invdyn, spec.seed, hook("invdyn"), dev, resume=resume
            ).model
            norm = normalizer
        save_invdyn(ck_dir / CHECKPOINT_FILES["invdyn"], model, spec.invdyn, norm, (original.obs_dim, original.act_dim))

    def stitcher() -> None:
        cfg = spec.denoiser_config()  # with refine.junction_horizon: the same model on junction-length windows
        if reused_stitcher is not None:
            model = reused_stitcher
        else:
            model = train_stitcher(
                original, normalizer, cfg, spec.seed, hook("stitcher"), device=dev, resume=resume
            ).model
        save_stitcher(ck_dir / CHECKPOINT_FILES["stitcher"], model, original.obs_dim)

    for part, run in (("phi", phi), ("invdyn", invdyn), ("stitcher", stitcher)):
        if part in wanted:
            t0 = time.perf_counter()
            run()
            timings[part] = time.perf_counter() - t0
    return timings


def load_models(ck_dir: Path, device: DeviceLike = None) -> Models:
    """The three checkpoints of `ck_dir`, loaded onto `device`."""
    dev = resolve_device(device)
    encoder, _ = load_embedding(ck_dir / CHECKPOINT_FILES["phi"], dev)
    invdyn, inv_norm = load_invdyn(ck_dir / CHECKPOINT_FILES["invdyn"], dev)
    return Models(encoder, invdyn, inv_norm, load_stitcher(ck_dir / CHECKPOINT_FILES["stitcher"], dev))


# --- stages 2 and 3: stitching and refinement parts -----------------------------------------------------
def make_pool(original: Dataset, models: Models, spec: AugmentSpec) -> tuple[WindowPool, KnnIndex]:
    """The window pool (embedded on φ's device) and its KNN index (on the GPU too where faiss can)."""
    pool = build_pool(original, lambda x: embed(models.encoder, x), spec.stitcher.horizon, spec.stitch, spec.seed)
    index = make_index(
        spec.stitch.knn_backend, pool.phi_first, spec.stitch.rerank_margin, spec.threads, module_device(models.encoder)
    )
    return pool, index


def stitch_part(
    pool: WindowPool, index: KnnIndex, models: Models, spec: AugmentSpec, first: int, count: int
) -> np.ndarray:
    """Unrefined trajectories [count, L, obs] of ids first..first+count-1."""
    res = stitch_chunk(pool, index, spec.stitch, spec.seed, first, count, lambda x: embed(models.encoder, x))
    return compose(pool, res.windows)


def refine_part(
    stitched: np.ndarray, models: Models, spec: AugmentSpec, first: int, stats: dict[str, int] | None = None
) -> np.ndarray:
    """Refined trajectories; `stats` (if given) accumulates the window counts of `refine_trajectories`."""
    torch.set_num_threads(spec.threads)
    if not spec.refine.enabled:
        return stitched
    part: dict[str, int] = {}
    out = refine_trajectories(models.stitcher, stitched, spec.refine, spec.seed, first, part, spec.stitcher.horizon)
    if stats is not None:
        for k, v in part.items():
            stats[k] = stats.get(k, 0) + v
    return out


def chunk_ranges(spec: AugmentSpec) -> list[tuple[int, int]]:
    """(first, count) of every stitching/refinement part, train trajectories first then val."""
    total = spec.stitch.num_train + spec.stitch.num_val
    step = spec.stitch.chunk_trajectories
    return [(first, min(step, total - first)) for first in range(0, total, step)]


# --- stage 4: outputs ------------------------------------------------------------------------------------
def junction_error(dataset: Dataset, env: MazeEnv, segments: int, horizon: int, samples: int) -> dict[str, float]:
    """Replay error restricted to the transitions that cross from one chosen window into the next."""
    offsets = junction_rows(segments, horizon)
    if len(offsets) == 0:
        return {}
    rows = (dataset.episode_starts[:, None] + offsets[None, :]).reshape(-1)
    pairs = np.stack([rows, rows + 1], axis=1).reshape(-1)  # 2-row episodes (s_t, s_t+1)
    term = np.zeros(len(pairs), dtype=bool)
    term[1::2] = True
    sub = Dataset(observations=dataset.observations[pairs], actions=dataset.actions[pairs], terminals=term)
    err = replay_error(sub, env, samples=samples)
    return {k.replace("data/replay_", "data/junction_"): v for k, v in err.items() if "transitions" not in k}


def finalize(
    original: Dataset,
    name: str,
    env_id: str,
    stitched: np.ndarray,
    refined: np.ndarray,
    models: Models,
    spec: AugmentSpec,
    out_dir: Path,
    metrics_cfg: MetricsConfig | None = None,
    refine_stats: dict[str, int] | None = None,
) -> dict[str, Any]:
    """Write the augmented train/val npz, the plot and the metrics into `out_dir`; returns the metrics.
    `refine_stats` (window counts of the refinement, where the caller kept them) adds the fractions of windows
    redrawn (a first draw left the support) and rescued (a redraw landed inside it)."""
    n_train = spec.stitch.num_train
    aug_train = to_dataset(refined[:n_train], models.invdyn, models.invdyn_norm)
    aug_val = to_dataset(refined[n_train:], models.invdyn, models.invdyn_norm) if spec.stitch.num_val else aug_train
    raw_stitch = to_dataset(stitched[:n_train], models.invdyn, models.invdyn_norm)
    train_path = save_npz(out_dir / f"{name}-augmented.npz", aug_train)
    save_npz(val_path(train_path), aug_val)
    mcfg = metrics_cfg or MetricsConfig()
    h = spec.stitcher.horizon  # the segment length (the stitcher's own horizon differs under junction refinement)
    env = make_env(env_id)
    try:
        metrics = {
            "original": dataset_metrics(original, env, mcfg, reference=original),
            "stitched (unrefined)": dataset_metrics(raw_stitch, env, mcfg, reference=original),
            "augmented": dataset_metrics(aug_train, env, mcfg, reference=original),
        }
        for key, ds in (("stitched (unrefined)", raw_stitch), ("augmented", aug_train)):
            metrics[key].update(junction_error(ds, env, segments_for(spec.stitch, h), h, mcfg.replay_samples))
        # windows refinement left stitched (refine.resample_invalid found no draw inside the data's support)
        starts, w = refine_windows(refined.shape[1], h, spec.refine.junction_horizon)
        if len(starts):
            inner = starts[:, None] + np.arange(1, w - 1)[None, :]  # [windows, w - 2] positions
            same = (refined[:, inner] == stitched[:, inner]).all(axis=(2, 3))
            metrics["augmented"]["data/unrefined_window_fraction"] = float(same.mean())
        if refine_stats and refine_stats.get("windows"):
            n = refine_stats["windows"]
            metrics["augmented"]["data/redrawn_window_fraction"] = refine_stats["redrawn"] / n
            metrics["augmented"]["data/rescued_window_fraction"] = (
                refine_stats["redrawn"] - refine_stats["left_stitched"]
            ) / n
        plot_trajectories(
            {"original": original, "augmented (SCoTS)": aug_train}, env.geometry, out_dir / f"{name}-augmented.png"
        )
    finally:
        env.close()
    return metrics


def write_manifest(
    out_dir: Path,
    dataset_path: Path,
    env_id: str,
    spec: AugmentSpec,
    metrics: dict[str, Any],
    timings: dict[str, float],
    extra: dict[str, Any] | None = None,
    input_sha256: str | None = None,
) -> Path:
    """manifest.json: sha256 and size of every file under out_dir, shapes, spec, config hash, versions, CPU
    (`input_sha256`: the dataset's hash when the caller has it already)."""
    files = sorted(p for p in out_dir.rglob("*") if p.is_file() and p.name != "manifest.json")
    shapes = {}
    for p in files:
        if p.suffix == ".npz":
            with np.load(p) as npz:
                shapes[p.name] = {k.removesuffix(".npy"): list(npz[k].shape) for k in npz.files}
    manifest: dict[str, Any] = {
        "kind": "augment",
        "input": {"path": str(dataset_path), "sha256": input_sha256 or sha256_file(dataset_path), "env": env_id},
        "spec": json.loads(canonical_json(spec)),
        "config_hash": config_hash(spec),
        "files": {str(p.relative_to(out_dir)): {"sha256": sha256_file(p), "bytes": p.stat().st_size} for p in files},
        "shapes": shapes,
        "metrics": metrics,
        "timings_s": timings,
        "versions": package_versions(),
        "machine": machine(),
        **(extra or {}),
    }
    path = out_dir / "manifest.json"
    atomic_write_json(path, manifest, indent=2)
    return path


@dataclass
class AugmentResult:
    train_path: Path
    val_path: Path
    manifest_path: Path
    plot_path: Path
    metrics: dict[str, dict[str, float]]
    timings: dict[str, float]
    history: dict[str, list[tuple[int, dict[str, float]]]] = field(default_factory=dict)


def _stage_key(data_sha256: str, env_id: str, spec: AugmentSpec, checkpoints: dict[str, Path] | None) -> str:
    """What an augmentation's outputs depend on (the dataset's bytes, the env, the spec, the reused
    checkpoints' bytes), hashed: the name of its stage folder."""
    parts = {
        "data": data_sha256,
        "env": env_id,
        "spec": config_hash(spec),
        "reused": {k: sha256_file(Path(v)) for k, v in sorted((checkpoints or {}).items())},
    }
    return hashlib.sha256(json.dumps(parts, sort_keys=True).encode()).hexdigest()[:16]


def _save_part(path: Path, array: np.ndarray) -> None:
    """`np.save` to a temp name, then renamed: a part file on disk is always whole."""
    tmp = path.with_name(path.name + ".partial.npy")
    np.save(tmp, array)
    os.replace(tmp, path)


def augment(
    dataset_path: Path,
    out_dir: Path,
    spec: AugmentSpec,
    env_name: str | None = None,
    checkpoints: dict[str, Path] | None = None,
    progress: ProgressFn | None = None,
    metrics_cfg: MetricsConfig | None = None,
    device: DeviceLike = None,
) -> AugmentResult:
    """The whole pipeline in this process; `checkpoints` may hold `phi`, `invdyn`, `stitcher` paths to reuse.

    `device` (`scots_core.device`) is where training and sampling run; it is not part of the spec, so it does
    not change the config hash, and on the CPU the outputs are the bytes of a run without it."""
    dev = resolve_device(device)
    torch.set_num_threads(spec.threads)
    name = dataset_path.name.removesuffix(".npz")
    env_id = parse_env_id(env_name or name)[1]  # fail before any work on an unknown env
    report = progress or (lambda stage, done, total: None)
    original = load_npz(dataset_path)
    out_dir.mkdir(parents=True, exist_ok=True)
    # the stage folder is named after everything the outputs depend on, so a run stopped midway (killed, or
    # interrupted) is resumed by the same call: trained models and finished parts are reused, not redone
    data_sha256 = sha256_file(dataset_path)  # hashed once: the stage key and the manifest's input
    stage_dir = out_dir / f".augment-{_stage_key(data_sha256, env_id, spec, checkpoints)}"
    stage_dir.mkdir(exist_ok=True)
    history: dict[str, list[tuple[int, dict[str, float]]]] = {}
    totals = {"embed": spec.embed.steps, "invdyn": spec.invdyn.steps, "stitcher": spec.stitcher.steps}

    def on_metrics(stage: str, step: int, info: dict[str, float]) -> None:
        history.setdefault(stage, []).append((step, info))
        report(stage, step, totals[stage])

    resumed: dict[str, Any] = {}
    try:
        check_checkpoints(spec, checkpoints)  # a stitcher to reuse of another horizon fails before any training
        ck_dir = stage_dir / "checkpoints"
        done = {k for k, f in CHECKPOINT_FILES.items() if (ck_dir / f).is_file()}
        timings: dict[str, float] = {}
        resume = Resume(stage_dir / "resume")  # mid-training states: a stop resumes inside a training too
        for part_name in [k for k in CHECKPOINT_FILES if k not in done]:  # each moved into place when complete
            tmp = stage_dir / "checkpoints-partial"
            timings.update(
                train_models(original, spec, tmp, checkpoints, on_metrics, only={part_name}, device=dev, resume=resume)
            )
            ck_dir.mkdir(exist_ok=True)
            os.replace(tmp / CHECKPOINT_FILES[part_name], ck_dir / CHECKPOINT_FILES[part_name])
        if done:
            resumed["checkpoints"] = sorted(done)
        models = load_models(ck_dir, dev)
        t0 = time.perf_counter()
        pool, index = make_pool(original, models, spec)
        timings["pool"] = time.perf_counter() - t0
        stitched, refined = [], []
        refine_stats: dict[str, int] = {}
        timings["stitch"] = timings["refine"] = 0.0
        total = spec.stitch.num_train + spec.stitch.num_val
        parts = chunk_ranges(spec)  # all stitching first (seconds), then all refinement (minutes)
        part_dir = stage_dir / "parts"
        part_dir.mkdir(exist_ok=True)
        for first, count in parts:
            t0 = time.perf_counter()
            path = part_dir / f"stitched-{first}-{count}.npy"
            if path.is_file():
                stitched.append(np.load(path))
                resumed["stitched_parts"] = resumed.get("stitched_parts", 0) + 1
            else:
                stitched.append(stitch_part(pool, index, models, spec, first, count))
                _save_part(path, stitched[-1])
            timings["stitch"] += time.perf_counter() - t0
            report("stitch", first + count, total)
        report("refine", 0, total)
        for (first, count), part in zip(parts, stitched, strict=True):
            t0 = time.perf_counter()
            path, stats_path = part_dir / f"refined-{first}-{count}.npy", part_dir / f"refined-{first}-{count}.json"
            if path.is_file() and stats_path.is_file():
                refined.append(np.load(path))
                part_stats = json.loads(stats_path.read_text())
                resumed["refined_parts"] = resumed.get("refined_parts", 0) + 1
            else:
                part_stats = {}
                refined.append(refine_part(part, models, spec, first, part_stats))
                _save_part(path, refined[-1])
                atomic_write_json(stats_path, part_stats)  # written after the part: both, or it is redone
            for k, v in part_stats.items():
                refine_stats[k] = refine_stats.get(k, 0) + v
            timings["refine"] += time.perf_counter() - t0
            report("refine", first + count, total)
        t0 = time.perf_counter()
        metrics = finalize(
            original,
            name,
            env_id,
            np.concatenate(stitched),
            np.concatenate(refined),
            models,
            spec,
            stage_dir,
            metrics_cfg,
            refine_stats,
        )
        timings["finalize"] = time.perf_counter() - t0
        extra = {"pool": {"windows": pool.size, "candidates": pool.candidates_total}}
        extra["checkpoints_reused"] = {k: str(v) for k, v in (checkpoints or {}).items()}
        extra["refine_bf16"] = use_bf16(spec.refine.bf16, module_device(models.stitcher.ema))  # what 'auto' ran
        if resumed:
            extra["resumed"] = resumed  # what an earlier, stopped run of this call had finished (times exclude it)
        shutil.rmtree(part_dir)
        shutil.rmtree(stage_dir / "checkpoints-partial", ignore_errors=True)
        resume.clear()
        write_manifest(stage_dir, dataset_path, env_id, spec, metrics, timings, extra, input_sha256=data_sha256)
        # move into place: files first, manifest last (its presence marks a complete artefact)
        for p in sorted(stage_dir.rglob("*"), key=lambda p: (p.name == "manifest.json", str(p))):
            if p.is_file():
                dest = out_dir / p.relative_to(stage_dir)
                dest.parent.mkdir(parents=True, exist_ok=True)
                os.replace(p, dest)
    except Exception:  # a failure leaves nothing; a stop (Ctrl-C, SystemExit, a kill) leaves the stage to resume
        shutil.rmtree(stage_dir, ignore_errors=True)
        raise
    shutil.rmtree(stage_dir, ignore_errors=True)
    train_path = out_dir / f"{name}-augmented.npz"
    return AugmentResult(
        train_path=train_path,
        val_path=val_path(train_path),
        manifest_path=out_dir / "manifest.json",
        plot_path=out_dir / f"{name}-augmented.png",
        metrics=metrics,
        timings=timings,
        history=history,
    )
