"""The `generate` job: episode chunks, then one file per split with the metrics."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from sqlalchemy.orm import Session

from scots_core.envs import parse_env_id
from scots_core.generate import GenerateConfig
from service.db import repo
from service.db.models import Job
from service.jobs.plans.common import Stage, chunk, flatten, job_dir


def plan_generate(job: Job, data_dir: Path, stage: str | None, results: dict[str, list[dict]]) -> Stage | None:
    """The generate job's next stage: episode chunks per split, then one assemble chunk; None when done."""
    cfg = GenerateConfig.model_validate(job.spec["generate"])
    step = int(job.spec["chunk_episodes"])
    root = job_dir(data_dir, job.id)
    if stage is None:
        payloads = [
            chunk(
                "generate_chunk",
                cfg=job.spec["generate"],
                split=split,
                first=first,
                count=min(step, total - first),
                out=str(root / "parts" / f"{split}-{first:07d}.npz"),
            )
            for split, total in (("train", cfg.episodes), ("val", cfg.val_episodes))
            for first in range(0, total, step)
        ]
        return "episodes", payloads
    if stage == "episodes":
        parts = [r["files"][0]["path"] for r in results["episodes"]]
        train = [p for p in parts if Path(p).name.startswith("train-")]
        val = [p for p in parts if Path(p).name.startswith("val-")]
        return "assemble", [
            chunk(
                "generate_assemble",
                cfg=job.spec["generate"],
                train_parts=train,
                val_parts=val,
                out_dir=str(root / "out"),
            )
        ]
    return None


def finish_generate(session: Session, job: Job, data_dir: Path, results: dict[str, list[dict]]) -> dict[str, Any]:
    """Register the dataset artefacts and metrics of a finished generate job; returns its result."""
    out = results["assemble"][0]
    cfg = GenerateConfig.model_validate(job.spec["generate"])
    ids = []
    for entry, kind in zip(out["files"], ("dataset", "dataset-val"), strict=True):
        art = repo.add_artifact(
            session,
            job.id,
            kind,
            Path(entry["path"]).name,
            str(Path(entry["path"]).relative_to(data_dir.resolve())),
            entry["sha256"],
            entry["bytes"],
            {"dataset": cfg.dataset, "env": parse_env_id(cfg.dataset)[1], "config_hash": job.config_hash},
        )
        ids.append(art.id)
    repo.append_metrics(session, job.id, [(k, 0, v) for k, v in out["metrics"].items()])
    repo.write_params(session, job.id, flatten("", {"generate": job.spec["generate"]}, {}))
    return {"dataset_id": ids[0], "val_dataset_id": ids[1], "metrics": out["metrics"]}
