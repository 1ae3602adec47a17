"""How each job kind becomes stages of chunks, and what a finished job leaves in the record.

A plan is pure bookkeeping: it names the worker task and the arguments (paths under the job's folder) of
every chunk of the next stage, given the results of the stages before. The dispatcher runs them. One module
per job kind (`generate`, `augment`, `train`, `evaluate`), what they share in `common`; `next_stage` and
`finish` dispatch on the kind.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from sqlalchemy.orm import Session

from service.db.models import Job
from service.jobs.plans.augment import finish_augment, plan_augment
from service.jobs.plans.common import Payload, PlanError, Stage, chunk, flatten, job_dir
from service.jobs.plans.evaluate import finish_evaluate, plan_evaluate
from service.jobs.plans.generate import finish_generate, plan_generate
from service.jobs.plans.train import finish_train, plan_train

__all__ = [
    "Payload",
    "PlanError",
    "Stage",
    "chunk",
    "finish",
    "flatten",
    "job_dir",
    "next_stage",
]


def next_stage(
    session: Session, job: Job, data_dir: Path, stage: str | None, results: dict[str, list[dict]]
) -> Stage | None:
    """Dispatch to the job kind's `plan_*`: the next stage's chunk payloads, or None when none is left."""
    if job.kind == "generate":
        return plan_generate(job, data_dir, stage, results)
    if job.kind == "augment":
        return plan_augment(session, job, data_dir, stage, results)
    if job.kind == "train":
        return plan_train(session, job, data_dir, stage)
    if job.kind == "evaluate":
        return plan_evaluate(session, job, data_dir, stage, results)
    raise PlanError(f"job kind '{job.kind}' has no stages")


def finish(session: Session, job: Job, data_dir: Path, results: dict[str, list[dict]]) -> dict[str, Any]:
    """Dispatch to the job kind's `finish_*` after its last stage; returns the job's result."""
    if job.kind == "generate":
        return finish_generate(session, job, data_dir, results)
    if job.kind == "train":
        return finish_train(session, job, data_dir, results)
    if job.kind == "evaluate":
        return finish_evaluate(session, job, data_dir, results)
    return finish_augment(session, job, data_dir, results)
