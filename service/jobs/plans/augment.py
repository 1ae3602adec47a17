"""The `augment` job: train (φ, inverse dynamics, stitcher in parallel) -> stitch -> refine -> finalize."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from sqlalchemy.orm import Session

from scots_core.config import AugmentSpec
from scots_core.envs import parse_env_id
from service.db import repo
from service.db.models import Artifact, Job
from service.jobs import lineage
from service.jobs.plans.common import PlanError, Stage, chunk, flatten, job_dir


def _input_dataset(session: Session, job: Job, data_dir: Path) -> tuple[Path, str, str]:
    """(path, name, env id) of the augment job's input dataset artefact."""
    art = session.get(Artifact, job.spec["dataset_id"])
    if art is None or art.kind != "dataset":
        raise PlanError(f"dataset_id '{job.spec['dataset_id']}' is not a dataset artefact")
    path = (data_dir / art.path).resolve()
    if not path.is_file():
        raise PlanError(f"dataset artefact {art.id} is missing its file")
    name = art.name.removesuffix(".npz")
    return path, name, (art.meta or {}).get("env") or parse_env_id(name)[1]


def plan_augment(
    session: Session, job: Job, data_dir: Path, stage: str | None, results: dict[str, list[dict]]
) -> Stage | None:
    """The augment job's next stage: train, stitch chunks, refine chunks, finalize; None when done."""
    from scots_core.augment import chunk_ranges

    spec = AugmentSpec.model_validate(job.spec["augment"])
    dataset, name, env_id = _input_dataset(session, job, data_dir)
    root = job_dir(data_dir, job.id)
    ck = str(root / "out" / "checkpoints")
    ranges = chunk_ranges(spec)
    if stage is None:  # φ, inverse dynamics and stitcher are independent: three parallel chunks
        return "train", [
            chunk(
                "augment_train",
                cpus=spec.threads,
                long=True,
                dataset=str(dataset),
                spec=job.spec["augment"],
                ck_dir=ck,
                checkpoints={},
                only=[part],
            )
            for part in ("stitcher", "phi", "invdyn")
        ]
    if stage == "train":
        return "stitch", [
            chunk(
                "augment_stitch",
                cpus=spec.threads,
                dataset=str(dataset),
                spec=job.spec["augment"],
                ck_dir=ck,
                first=first,
                count=count,
                out=str(root / "parts" / f"stitched-{first:07d}.npy"),
            )
            for first, count in ranges
        ]
    if stage == "stitch":
        return "refine", [
            chunk(
                "augment_refine",
                cpus=spec.threads,
                spec=job.spec["augment"],
                ck_dir=ck,
                first=first,
                stitched=r["files"][0]["path"],
                out=str(root / "parts" / f"refined-{first:07d}.npy"),
            )
            for (first, _), r in zip(ranges, results["stitch"], strict=True)
        ]
    if stage == "refine":
        return "finalize", [
            chunk(
                "augment_finalize",
                cpus=spec.threads,
                dataset=str(dataset),
                name=name,
                env_id=env_id,
                spec=job.spec["augment"],
                ck_dir=ck,
                stitched_parts=[r["files"][0]["path"] for r in results["stitch"]],
                refined_parts=[r["files"][0]["path"] for r in results["refine"]],
                out_dir=str(root / "out"),
                replay_samples=int(job.spec["replay_samples"]),
            )
        ]
    return None


def finish_augment(session: Session, job: Job, data_dir: Path, results: dict[str, list[dict]]) -> dict[str, Any]:
    """Register the augmented datasets, plot, manifest and checkpoints, and write params + metrics."""
    out = results["finalize"][0]
    root = data_dir.resolve()
    kinds = ("dataset", "dataset-val", "plot", "manifest")
    ids: dict[str, str] = {}
    source = session.get(Artifact, job.spec["dataset_id"])
    source_input = [lineage.input_entry(source, "source")] if source is not None else []
    models = []  # the stitching's models, each trained on the source dataset
    for entry in (e for r in results["train"] for e in r["files"]):
        p = Path(entry["path"])
        meta = {"config_hash": job.config_hash, "inputs": [{**e, "role": "data"} for e in source_input]}
        ck = repo.add_artifact(
            session, job.id, "checkpoint", p.name, str(p.relative_to(root)), entry["sha256"], entry["bytes"], meta
        )
        models.append(lineage.input_entry(ck, lineage.augment_checkpoint_role(p.name)))
    for entry, kind in zip(out["files"], kinds, strict=True):
        p = Path(entry["path"])
        meta = {
            "config_hash": job.config_hash,
            "source_dataset_id": job.spec["dataset_id"],
            "inputs": source_input + models,
        }
        art = repo.add_artifact(
            session, job.id, kind, p.name, str(p.relative_to(root)), entry["sha256"], entry["bytes"], meta
        )
        ids[kind] = art.id
    rows = [
        (key, step, value)
        for r in results["train"]
        for _stage, step, info in r["history"]
        for key, value in info.items()
    ]
    for label, prefix in (("augmented", ""), ("original", "original/"), ("stitched (unrefined)", "unrefined/")):
        rows += [(prefix + k, 0, v) for k, v in out["metrics"][label].items()]
    repo.append_metrics(session, job.id, rows)
    repo.write_params(
        session, job.id, flatten("", {"augment": job.spec["augment"]}, {}) | {"dataset_id": job.spec["dataset_id"]}
    )
    return {
        "dataset_id": ids["dataset"],
        "val_dataset_id": ids["dataset-val"],
        "plot_id": ids["plot"],
        "manifest_id": ids["manifest"],
        "metrics": out["metrics"]["augmented"],
    }
