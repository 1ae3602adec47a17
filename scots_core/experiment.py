"""One cell of an experiment table: train an agent on datasets, then evaluate it, the same way wherever it runs.

`scots train` + `scots evaluate`, `experiments/reproduce.py` and the service's `train` and `evaluate` jobs
(alone or as a pipeline's children) all go through the functions here, so a cell (agent, datasets, profile,
seed, evaluation settings) gives the same `eval-ENV.json` bytes whichever way it was run:

- `train_checkpoint`: train and write the checkpoint directory with one kind of metadata (`checkpoint_meta`).
- `eval_seed`: the validation evaluation seed of a cell trained with seed s is `EVAL_SEED_OFFSET + s`, so
  evaluation episodes never reuse the training seed's streams (`scots_core.suites`: the two protocols).
- `eval_record`: what `eval-ENV.json` holds — the success per task and overall, the episodes, and the settings
  that decide them (env, seed, step budget). How it was run (wall time, worker processes, device) is left
  out of it and written beside it (`eval-ENV.run.json`).
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from scots_core.agents.checkpoint import load_trained, save_checkpoint
from scots_core.agents.common import GCAgent
from scots_core.agents.registry import AnyAgentConfig
from scots_core.agents.trained import Trained, train
from scots_core.atomic import atomic_write_json
from scots_core.config import canonical_hash, config_hash
from scots_core.datasets import Dataset, load_npz
from scots_core.device import DeviceLike
from scots_core.evaluate import EpisodeResult, summarize, write_report
from scots_core.provenance import machine, run_commit, sha256_file
from scots_core.resume import Resume
from scots_core.suites import VALIDATION

EVAL_SEED_OFFSET = VALIDATION.eval_seed_offset  # the validation protocol's (`scots_core.suites`)
# the fields of an evaluation summary that describe how it was run, not what it measured
RUN_FIELDS = ("workers", "device", "seconds", "episodes_per_s", "checkpoint")


def eval_seed(train_seed: int) -> int:
    """The validation evaluation seed of the cell trained with `train_seed` (`scots evaluate`'s default; the
    test protocol's is `suites.TEST.eval_seed`)."""
    return EVAL_SEED_OFFSET + int(train_seed)


def step_budget(agent: str, dataset: str | Path | None) -> int:
    """The evaluation step budget of a cell: OGBench's 1000 for the GCRL agents, the SCoTS code's for HD
    (`hyperparams.hd_step_budget`: 2000 on giant mazes and antmaze large and explore) on its training data."""
    from scots_core.hyperparams import dataset_kind, hd_step_budget

    if agent != "hd":
        return 1000
    return hd_step_budget(dataset_kind(str(dataset)) if dataset is not None else None)


def checkpoint_step_budget(checkpoint: Path) -> int:
    """`step_budget` of a checkpoint directory, from its config.json (the agent and its first dataset)."""
    saved = json.loads((Path(checkpoint) / "config.json").read_text())
    datasets = saved.get("datasets") or [None]
    return step_budget(str(saved.get("agent")), datasets[0])


def checkpoint_meta(
    cfg: AnyAgentConfig, datasets: Sequence[Path], seed: int, trained: Trained, controller: Path | None = None
) -> dict[str, Any]:
    """What a checkpoint's config.json records beside the resolved config: the dataset file names (not their
    location) and the sha256 of each (a dataset regenerated on another machine can differ in its bytes), the
    augmentation that wrote each (when one did: `augmentation_of`), the seed, the config hash, the training
    time, the commit of the code that trained it (`provenance.run_commit`), the CPU it ran on
    (`provenance.machine`) and, for HD driven by a trained controller, that controller's agent, config hash
    and seed."""
    meta: dict[str, Any] = {
        "datasets": [Path(p).name for p in datasets],
        "dataset_sha256": [sha256_file(Path(p)) for p in datasets],
        "seed": int(seed),
        "config_hash": config_hash(cfg),
        "train_seconds": trained.seconds,
        "commit": run_commit(),
        "machine": machine(),
    }
    augmentations = [augmentation_of(Path(p)) for p in datasets]
    if any(a is not None for a in augmentations):
        meta["augmentation"] = augmentations
    if controller is not None:
        saved = json.loads((Path(controller) / "config.json").read_text())
        meta["controller"] = {k: saved.get(k) for k in ("agent", "config_hash", "seed")}
    return meta


def augmentation_of(dataset: Path) -> dict[str, Any] | None:
    """What the augmentation that wrote `dataset` was (its folder's manifest.json lists the file): its config
    hash, that hash with the augmentation's seed and thread count left out (the recipe: the per-seed
    augmentations of one spec share it), and the sha256 of the data it augmented; None for data no augmentation
    wrote."""
    manifest = Path(dataset).parent / "manifest.json"
    if not manifest.is_file():
        return None
    try:
        saved = json.loads(manifest.read_text())
    except json.JSONDecodeError:
        return None
    if saved.get("kind") != "augment" or Path(dataset).name not in saved.get("files", {}):
        return None
    recipe = {k: v for k, v in saved.get("spec", {}).items() if k not in ("seed", "threads")}
    return {
        "config_hash": saved.get("config_hash"),
        "recipe_hash": canonical_hash(recipe),
        "input_sha256": saved.get("input", {}).get("sha256"),
    }


def train_checkpoint(
    cfg: AnyAgentConfig,
    datasets: Sequence[Path],
    seed: int,
    out: Path,
    controller: Path | None = None,
    on_log: Callable[[int, dict[str, float]], None] | None = None,
    device: DeviceLike = None,
    loaded: Sequence[Dataset] | None = None,
    resume: Resume | None = None,
    snapshot_steps: Sequence[int] = (),
) -> Trained:
    """Train `cfg` on the concatenated `datasets` (npz paths; `loaded`: the same files already read) with `seed`
    (HD: driven by the GCRL checkpoint directory `controller`, else its own controller) and write the
    checkpoint directory `out`.

    `resume` (`scots_core.resume`) keeps the training's state while it runs and is cleared once `out` is
    written. At each of `snapshot_steps` (GCRL agents) the agent as it stands is written as the checkpoint
    directory `out/step-N`, with `steps` = N in its config: the checkpoint a training of N steps writes."""
    run_commit()  # taken before training, not after it
    ctrl = None
    if controller is not None:
        ctrl = load_trained(controller, device).agent
        if ctrl is None:
            raise ValueError(f"{controller} is an HD checkpoint, not a GCRL agent to drive HD")
    data = list(loaded) if loaded is not None else [load_npz(p) for p in datasets]
    dims = (data[0].obs_dim, data[0].act_dim)
    t0 = time.perf_counter()

    def snapshot(step: int, agent: GCAgent, rows: list[tuple[int, dict[str, float]]]) -> None:
        snap_cfg = cfg.model_copy(update={"steps": step})
        snap = Trained(snap_cfg, dims, agent=agent, history=rows)
        snap.seconds = time.perf_counter() - t0
        save_checkpoint(snapshot_dir(out, step), snap, checkpoint_meta(snap_cfg, datasets, seed, snap, controller))

    trained = train(cfg, data, seed, on_log, ctrl, device, resume, snapshot_steps, snapshot)
    save_checkpoint(out, trained, checkpoint_meta(trained.cfg, datasets, seed, trained, controller))
    if resume is not None:
        resume.clear()
    return trained


def snapshot_dir(out: Path, step: int) -> Path:
    """Where `train_checkpoint` writes the snapshot of step `step` of the training that writes `out`."""
    return Path(out) / f"step-{int(step)}"


def eval_record(
    results: Sequence[EpisodeResult],
    env: str,
    seed: int,
    max_steps: int,
    suite: dict[str, Any] | None = None,
    fingerprint: dict[str, Any] | None = None,
) -> dict[str, Any]:
    """The summary `eval-ENV.json` holds (see the module docstring), from episodes in any order; the same keys,
    in the same order, as `evaluate_checkpoint`'s summary without its `RUN_FIELDS` (`suite` and `fingerprint`:
    the evaluation's `evaluate.evaluation_plan` records; a record made without them has neither)."""
    record = {**summarize(results), "env": env, "seed": int(seed), "max_steps": int(max_steps)}
    if suite is None or fingerprint is None:
        return record
    return {**record, "suite": suite, "fingerprint": fingerprint}


def write_eval(
    summary: dict[str, Any],
    results: Sequence[EpisodeResult],
    json_path: Path,
    png_path: Path,
    title: str,
) -> None:
    """eval-ENV.json (the summary without its `RUN_FIELDS`: the cell's record), eval-ENV.png and, when the
    summary says how it was run, those fields in eval-ENV.run.json beside them."""
    record = {k: v for k, v in summary.items() if k not in RUN_FIELDS}
    write_report(record, sorted(results, key=lambda r: (r.task_id, r.index)), json_path, png_path, title, record["env"])
    run = {k: summary[k] for k in RUN_FIELDS if k in summary}
    if run:
        atomic_write_json(json_path.with_name(f"{json_path.stem}.run.json"), run, indent=2)
