"""The augmentation pipeline: dataset in, SCoTS-augmented OGBench npz (+ val), checkpoints, manifest out.

train (or reuse) φ, inverse dynamics and the stitcher -> window pool + exact KNN index -> stitch chunks ->
refine -> label actions -> `<name>-augmented.npz` and `<name>-augmented-val.npz`, with the dataset metrics of
the original, the unrefined stitch and the augmented data side by side. Everything is written into a
staging folder and moved into place at the end, so a failure leaves no partial artefact.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import platform
import shutil
import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from importlib import metadata
from pathlib import Path
from typing import Any

import numpy as np
import torch

from scots_core.config import (
    AugmentSpec,
    EmbedConfig,
    InvDynConfig,
    StitcherConfig,
    canonical_json,
    config_hash,
)
from scots_core.datasets import Dataset, Normalizer, load_npz, save_npz, val_path
from scots_core.diffusion import StitcherModel, build_dit, train_stitcher
from scots_core.embedding import embed, train_embedding
from scots_core.envs import make_env, parse_env_id
from scots_core.invdyn import InverseDynamics, train_inverse_dynamics
from scots_core.metrics import MetricsConfig, dataset_metrics, replay_error
from scots_core.nets import MLP
from scots_core.plots import plot_trajectories
from scots_core.refine import refine_trajectories, to_dataset
from scots_core.stitching import build_pool, compose, junction_rows, make_index, segments_for, stitch_chunk

log = logging.getLogger(__name__)

ProgressFn = Callable[[str, int, int], None]  # (stage, done, total)
MetricFn = Callable[[int, dict[str, float]], None]  # (step, {key: value})


# --- checkpoints ----------------------------------------------------------------------------------
def save_embedding(path: Path, encoder: MLP, cfg: EmbedConfig, obs_dim: int) -> None:
    torch.save({"state": encoder.state_dict(), "cfg": cfg.model_dump(mode="json"), "obs_dim": obs_dim}, path)


def load_embedding(path: Path) -> tuple[MLP, EmbedConfig]:
    ck = torch.load(path, weights_only=True)
    cfg = EmbedConfig.model_validate(ck["cfg"])
    mlp = MLP(ck["obs_dim"], tuple(cfg.hidden), cfg.latent_dim)
    mlp.load_state_dict(ck["state"])
    return mlp.eval(), cfg


def save_invdyn(path: Path, model: InverseDynamics, cfg: InvDynConfig, norm: Normalizer, dims: tuple[int, int]) -> None:
    torch.save(
        {
            "state": model.state_dict(),
            "cfg": cfg.model_dump(mode="json"),
            "norm": norm.to_dict(),
            "dims": dims,
            "delta_scale": None if model.delta_scale is None else model.delta_scale.tolist(),
        },
        path,
    )


def load_invdyn(path: Path) -> tuple[InverseDynamics, Normalizer]:
    ck = torch.load(path, weights_only=True)
    cfg = InvDynConfig.model_validate(ck["cfg"])
    model = InverseDynamics(ck["dims"][0], ck["dims"][1], cfg.hidden, cfg.dropout, ck["delta_scale"])
    model.load_state_dict(ck["state"], strict=False)
    return model.eval(), Normalizer.from_dict(ck["norm"])


def save_stitcher(path: Path, model: StitcherModel, obs_dim: int) -> None:
    torch.save(
        {
            "state": model.ema.state_dict(),
            "cfg": model.cfg.model_dump(mode="json"),
            "norm": model.normalizer.to_dict(),
            "obs_dim": obs_dim,
            "bounds": None if model.bounds is None else [b.tolist() for b in model.bounds],
        },
        path,
    )


def load_stitcher(path: Path) -> StitcherModel:
    ck = torch.load(path, weights_only=True)
    cfg = StitcherConfig.model_validate(ck["cfg"])
    dit = build_dit(ck["obs_dim"], cfg)
    dit.load_state_dict(ck["state"])
    bounds = None if ck.get("bounds") is None else tuple(np.asarray(b, np.float32) for b in ck["bounds"])
    return StitcherModel(dit.eval(), Normalizer.from_dict(ck["norm"]), cfg, bounds)  # type: ignore[arg-type]


def sha256_file(path: Path) -> str:
    h = hashlib.sha256()
    with path.open("rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def package_versions() -> dict[str, str]:
    out = {"python": platform.python_version()}
    for pkg in (
        "scots",
        "numpy",
        "torch",
        "faiss-cpu",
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
class AugmentResult:
    train_path: Path
    val_path: Path
    manifest_path: Path
    metrics: dict[str, dict[str, float]]
    timings: dict[str, float]
    plot_path: Path | None = None
    history: dict[str, list[tuple[int, dict[str, float]]]] = field(default_factory=dict)


def augment(
    dataset_path: Path,
    out_dir: Path,
    spec: AugmentSpec,
    env_name: str | None = None,
    checkpoints: dict[str, Path] | None = None,
    progress: ProgressFn | None = None,
    on_metrics: MetricFn | None = None,
    metrics_cfg: MetricsConfig | None = None,
) -> AugmentResult:
    """Run the whole pipeline; `checkpoints` may hold `phi`, `invdyn`, `stitcher` paths to reuse."""
    torch.set_num_threads(spec.threads)
    checkpoints = checkpoints or {}
    name = dataset_path.name.removesuffix(".npz")
    env_id = parse_env_id(env_name or name)[1]  # fail before any work on an unknown env
    report = progress or (lambda stage, done, total: None)
    timings: dict[str, float] = {}
    history: dict[str, list[tuple[int, dict[str, float]]]] = {}

    def timed(stage: str, t0: float) -> None:
        timings[stage] = time.perf_counter() - t0
        log.info("%s: %.1f s", stage, timings[stage])

    original = load_npz(dataset_path)
    out_dir.mkdir(parents=True, exist_ok=True)
    stage_dir = Path(tempfile.mkdtemp(prefix=".augment-", dir=out_dir))
    try:
        ck_dir = stage_dir / "checkpoints"
        ck_dir.mkdir()
        normalizer = Normalizer.fit(original.observations)

        def logger(stage: str, total: int) -> MetricFn:
            history[stage] = []

            def fn(step: int, info: dict[str, float]) -> None:
                history[stage].append((step, info))
                report(stage, step, total)
                if on_metrics is not None:
                    on_metrics(step, info)

            return fn

        t0 = time.perf_counter()
        if "phi" in checkpoints:
            encoder, _ = load_embedding(checkpoints["phi"])
        else:
            encoder = train_embedding(original, spec.embed, spec.seed, logger("embed", spec.embed.steps)).encoder
        save_embedding(ck_dir / "phi.pt", encoder, spec.embed, original.obs_dim)
        timed("embed", t0)

        t0 = time.perf_counter()
        if "invdyn" in checkpoints:
            invdyn, inv_norm = load_invdyn(checkpoints["invdyn"])
        else:
            invdyn = train_inverse_dynamics(
                original, normalizer, spec.invdyn, spec.seed, logger("invdyn", spec.invdyn.steps)
            ).model
            inv_norm = normalizer
        save_invdyn(ck_dir / "invdyn.pt", invdyn, spec.invdyn, inv_norm, (original.obs_dim, original.act_dim))
        timed("invdyn", t0)

        t0 = time.perf_counter()
        if "stitcher" in checkpoints:
            stitcher = load_stitcher(checkpoints["stitcher"])
        else:
            stitcher = train_stitcher(
                original, normalizer, spec.stitcher, spec.seed, logger("stitcher", spec.stitcher.steps)
            ).model
        save_stitcher(ck_dir / "stitcher.pt", stitcher, original.obs_dim)
        timed("stitcher", t0)

        t0 = time.perf_counter()
        h = stitcher.cfg.horizon
        pool = build_pool(original, lambda x: embed(encoder, x), h, spec.stitch, spec.seed)
        index = make_index(spec.stitch.knn_backend, pool.phi_first, spec.stitch.rerank_margin, spec.threads)
        timed("pool", t0)

        total = spec.stitch.num_train + spec.stitch.num_val
        chunk = spec.stitch.chunk_trajectories
        stitched_parts, refined_parts = [], []
        t_stitch = t_refine = 0.0
        for first in range(0, total, chunk):
            count = min(chunk, total - first)
            t0 = time.perf_counter()
            res = stitch_chunk(pool, index, spec.stitch, spec.seed, first, count, lambda x: embed(encoder, x))
            trajs = compose(pool, res.windows)
            t_stitch += time.perf_counter() - t0
            report("stitch", first + count, total)
            t0 = time.perf_counter()
            refined = (
                refine_trajectories(stitcher, trajs, spec.refine, spec.seed, first) if spec.refine.enabled else trajs
            )
            t_refine += time.perf_counter() - t0
            report("refine", first + count, total)
            stitched_parts.append(trajs)
            refined_parts.append(refined)
        timings["stitch"], timings["refine"] = t_stitch, t_refine
        stitched = np.concatenate(stitched_parts)
        refined_all = np.concatenate(refined_parts)

        t0 = time.perf_counter()
        n_train = spec.stitch.num_train
        aug_train = to_dataset(refined_all[:n_train], invdyn, inv_norm)
        aug_val = to_dataset(refined_all[n_train:], invdyn, inv_norm) if spec.stitch.num_val else None
        raw_stitch = to_dataset(stitched[:n_train], invdyn, inv_norm)
        train_path = save_npz(stage_dir / f"{name}-augmented.npz", aug_train)
        vpath = val_path(train_path)
        save_npz(vpath, aug_val if aug_val is not None else aug_train)
        timed("label_and_write", t0)

        t0 = time.perf_counter()
        env = make_env(env_id)
        try:
            mcfg = metrics_cfg or MetricsConfig()
            metrics = {
                "original": dataset_metrics(original, env, mcfg),
                "stitched (unrefined)": dataset_metrics(raw_stitch, env, mcfg),
                "augmented": dataset_metrics(aug_train, env, mcfg),
            }
            metrics["stitched (unrefined)"].update(
                junction_error(raw_stitch, env, segments_for(spec.stitch, h), h, mcfg.replay_samples)
            )
            metrics["augmented"].update(
                junction_error(aug_train, env, segments_for(spec.stitch, h), h, mcfg.replay_samples)
            )
            plot_path = plot_trajectories(
                {"original": original, "augmented (SCoTS)": aug_train},
                env.geometry,
                stage_dir / f"{name}-augmented.png",
            )
        finally:
            env.close()
        timed("metrics", t0)

        files = sorted(p for p in stage_dir.rglob("*") if p.is_file())
        manifest: dict[str, Any] = {
            "kind": "augment",
            "input": {"path": str(dataset_path), "sha256": sha256_file(dataset_path), "env": env_id},
            "spec": json.loads(canonical_json(spec)),
            "config_hash": config_hash(spec),
            "checkpoints_reused": {k: str(v) for k, v in checkpoints.items()},
            "files": {
                str(p.relative_to(stage_dir)): {"sha256": sha256_file(p), "bytes": p.stat().st_size} for p in files
            },
            "shapes": {
                "train": {k: list(v.shape) for k, v in aug_train.arrays().items()},
                "val": {k: list(v.shape) for k, v in (aug_val or aug_train).arrays().items()},
            },
            "pool": {"windows": pool.size, "candidates": pool.candidates_total},
            "metrics": metrics,
            "timings_s": timings,
            "versions": package_versions(),
            "threads": spec.threads,
        }
        (stage_dir / "manifest.json").write_text(json.dumps(manifest, indent=2))
        # move into place: files first, manifest last (its presence marks a complete artefact)
        for p in sorted(stage_dir.rglob("*"), key=lambda p: (p.name == "manifest.json", str(p))):
            if p.is_file():
                dest = out_dir / p.relative_to(stage_dir)
                dest.parent.mkdir(parents=True, exist_ok=True)
                os.replace(p, dest)
    finally:
        shutil.rmtree(stage_dir, ignore_errors=True)
    return AugmentResult(
        train_path=out_dir / train_path.name,
        val_path=out_dir / vpath.name,
        manifest_path=out_dir / "manifest.json",
        metrics=metrics,
        timings=timings,
        plot_path=out_dir / plot_path.name,
        history=history,
    )


def junction_error(dataset: Dataset, env: Any, segments: int, horizon: int, samples: int) -> dict[str, float]:
    """Replay error restricted to the transitions that cross from one chosen window into the next."""
    offsets = junction_rows(segments, horizon)
    if len(offsets) == 0:
        return {}
    rows = (dataset.episode_starts[:, None] + offsets[None, :]).reshape(-1)
    # a dataset of 2-row episodes (s_t, s_t+1) at the junctions, replayed like any other
    pairs = np.stack([rows, rows + 1], axis=1).reshape(-1)
    term = np.zeros(len(pairs), dtype=bool)
    term[1::2] = True
    sub = Dataset(observations=dataset.observations[pairs], actions=dataset.actions[pairs], terminals=term)
    err = replay_error(sub, env, samples=samples)
    return {k.replace("data/replay_error", "data/junction_error"): v for k, v in err.items() if "transitions" not in k}
