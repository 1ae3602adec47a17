"""The `train` job: one agent-training chunk; its checkpoint artefact and losses."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from sqlalchemy.orm import Session

from scots_core.hyperparams import dataset_kind
from service.db import repo
from service.db.models import Artifact, Job
from service.jobs import lineage
from service.jobs.plans.common import PlanError, Stage, chunk, flatten, job_dir


def _dataset_paths(session: Session, ids: list[str], data_dir: Path) -> list[Artifact]:
    arts = []
    for i in ids:
        art = session.get(Artifact, i)
        if art is None or art.kind != "dataset" or not (data_dir / art.path).is_file():
            raise PlanError(f"dataset artefact '{i}' is gone")
        arts.append(art)
    return arts


def _env_of(art: Artifact) -> str | None:
    from scots_core.agents import dataset_kind

    env = (art.meta or {}).get("env")
    if env:
        return str(env)
    kind = dataset_kind(art.name)
    return kind.env_id if kind is not None else None


def plan_train(session: Session, job: Job, data_dir: Path, stage: str | None) -> Stage | None:
    """One agent-training chunk on the dataset artefacts (with a controller checkpoint for HD)."""
    if stage is not None:
        return None
    arts = _dataset_paths(session, job.spec["dataset_ids"], data_dir)
    controller = None
    if job.spec.get("controller_id"):
        ck = session.get(Artifact, job.spec["controller_id"])
        if ck is None:
            raise PlanError(f"controller artefact '{job.spec['controller_id']}' is gone")
        controller = str((data_dir / ck.path).resolve())
    cfg = job.spec["train"]
    return "train", [
        chunk(
            "agent_train",
            cpus=cfg.get("threads", 2),
            long=True,
            cfg=cfg,
            datasets=[str((data_dir / a.path).resolve()) for a in arts],
            seed=int(job.spec["seed"]),
            out_dir=str(job_dir(data_dir, job.id) / "out" / "checkpoint"),
            controller=controller,
        )
    ]


def _base_dataset(name: str) -> str:
    kind = dataset_kind(name)
    return kind.name if kind is not None else name.removesuffix(".npz")


def finish_train(session: Session, job: Job, data_dir: Path, results: dict[str, list[dict]]) -> dict[str, Any]:
    """Register the checkpoint artefact and write the train params and losses."""
    out = results["train"][0]
    root = data_dir.resolve()
    arts = _dataset_paths(session, job.spec["dataset_ids"], data_dir)
    augmented = any("source_dataset_id" in (a.meta or {}) for a in arts)
    env = _env_of(arts[0])
    inputs = [lineage.input_entry(a, "data") for a in arts]
    ctrl = session.get(Artifact, job.spec["controller_id"]) if job.spec.get("controller_id") else None
    if ctrl is not None:
        inputs.append(lineage.input_entry(ctrl, "controller"))
    meta = {
        "agent": job.spec["agent"],
        "env": env,
        "config_hash": job.config_hash,
        "train_job_id": job.id,
        "inputs": inputs,
    }
    ids = []
    for entry in out["files"]:
        p = Path(entry["path"])
        kind = "checkpoint" if p.name == "agent.pt" else "checkpoint-file"
        art = repo.add_artifact(
            session, job.id, kind, p.name, str(p.relative_to(root)), entry["sha256"], entry["bytes"], meta
        )
        ids.append(art.id)
    rows = [(f"train/{k}" if "/" not in k else k, step, v) for step, info in out["history"] for k, v in info.items()]
    repo.append_metrics(session, job.id, rows)
    params = {
        "agent": job.spec["agent"],
        "profile": job.spec["profile"],
        "seed": job.spec["seed"],
        # the OGBench dataset the cell belongs to (an augmentation's source's name), the table's `dataset` key
        "dataset": _base_dataset(arts[0].name),
        "datasets": [a.name.removesuffix(".npz") for a in arts],
        "dataset_ids": job.spec["dataset_ids"],
        "augmented": augmented,
        "env": env,
    }
    repo.write_params(session, job.id, params | flatten("train", out["config"], {}))
    return {"checkpoint_id": ids[0], "seconds": out["seconds"], "augmented": augmented, "env": env}
