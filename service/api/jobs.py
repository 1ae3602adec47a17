"""/v1/jobs: submit, list, inspect, cancel, logs."""

from __future__ import annotations

import asyncio
import json
from collections.abc import AsyncIterator
from typing import Annotated, Any

from fastapi import APIRouter, Header, HTTPException, Query, Request, Response, status
from fastapi.responses import StreamingResponse
from pydantic import ValidationError
from sqlalchemy.orm import Session

from service import repo
from service.api.deps import AuthDep, SessionDep
from service.models import Artifact, Job, JobStatus
from service.schemas import (
    AugmentJob,
    ChunkOut,
    EvaluateJob,
    GenerateJob,
    JobList,
    JobOut,
    JobRequest,
    LogsOut,
    PipelineJob,
    StageProgress,
    SweepJob,
    TrainJob,
    spec_hash,
)

AnySpec = GenerateJob | AugmentJob | TrainJob | EvaluateJob | PipelineJob | SweepJob

router = APIRouter(prefix="/v1/jobs", tags=["jobs"])


def _dataset_artifact(session: Session, artifact_id: str, field: str) -> Artifact:
    art = session.get(Artifact, artifact_id)
    if art is None or art.kind != "dataset":
        raise HTTPException(422, f"{field}: no dataset artefact '{artifact_id}'")
    return art


def resolve_spec(session: Session, spec: AnySpec) -> dict[str, Any]:
    """The fully resolved spec stored with the job (profiles applied), or a 422 naming the field."""
    try:
        if isinstance(spec, AugmentJob):
            return spec.resolved(_dataset_artifact(session, spec.dataset_id, "spec.dataset_id").name)
        if isinstance(spec, TrainJob):
            arts = [_dataset_artifact(session, i, "spec.dataset_ids") for i in spec.dataset_ids]
            if spec.controller_id is not None:
                ctrl = session.get(Artifact, spec.controller_id)
                if ctrl is None or ctrl.kind != "checkpoint" or (ctrl.meta or {}).get("agent") not in ("gciql", "crl"):
                    raise HTTPException(422, f"spec.controller_id: no GCIQL/CRL checkpoint '{spec.controller_id}'")
            return spec.resolved([a.name for a in arts])
        if isinstance(spec, EvaluateJob):
            ck = session.get(Artifact, spec.checkpoint_id)
            if ck is None or ck.kind != "checkpoint" or "agent" not in (ck.meta or {}):
                raise HTTPException(422, f"spec.checkpoint_id: no agent checkpoint artefact '{spec.checkpoint_id}'")
            env = spec.env or (ck.meta or {}).get("env")
            if env is None:
                raise HTTPException(422, "spec.env: the checkpoint's training data names no env; give one")
            return spec.resolved(env)
        if isinstance(spec, PipelineJob) and spec.dataset_id is not None:
            _dataset_artifact(session, spec.dataset_id, "spec.dataset_id")
        return spec.resolved()
    except (ValidationError, ValueError) as exc:
        raise HTTPException(422, f"spec: {exc}") from exc


def submit_spec(session: Session, spec: AnySpec, key: str | None, parent_id: str | None = None) -> tuple[Job, bool]:
    resolved = resolve_spec(session, spec)
    chash = spec_hash(resolved)
    return repo.create_job(session, spec.kind, resolved, chash, key or f"{spec.kind}:{chash}", parent_id)


def to_out(session: Session, job: Job) -> JobOut:
    return JobOut(
        id=job.id,
        kind=job.kind,
        status=job.status,
        message=job.message,
        spec=job.spec,
        config_hash=job.config_hash,
        parent_id=job.parent_id,
        result=job.result,
        progress={k: StageProgress(**v) for k, v in repo.stage_progress(session, job.id).items()},
        created_at=job.created_at,
        started_at=job.started_at,
        finished_at=job.finished_at,
        children=[c.id for c in repo.children_of(session, job.id)] if job.kind in ("sweep", "pipeline") else [],
    )


@router.post("", response_model=JobOut, status_code=201)
def create_job(
    body: JobRequest,
    session: SessionDep,
    _: AuthDep,
    response: Response,
    idempotency_key: Annotated[str | None, Header(alias="Idempotency-Key", max_length=200)] = None,
) -> JobOut:
    """Submit a job. The same Idempotency-Key (default: kind + config hash, seed included) returns the existing
    job (200); the same key with a different body is a 409."""
    try:
        job, created = submit_spec(session, body.spec, idempotency_key)
    except repo.ConflictError as exc:
        raise HTTPException(status.HTTP_409_CONFLICT, str(exc)) from exc
    if not created:
        response.status_code = 200
    return to_out(session, job)


@router.get("", response_model=JobList)
def list_jobs(
    request: Request,
    session: SessionDep,
    kind: str | None = None,
    status_: Annotated[str | None, Query(alias="status")] = None,
    sweep: Annotated[str | None, Query(description="Children of this sweep job")] = None,
    sort: Annotated[str, Query(pattern="^-?created_at$")] = "-created_at",
    limit: Annotated[int, Query(ge=1, le=500)] = 50,
    page_token: str | None = None,
) -> JobList:
    """Filter by kind, status, sweep and params (`param.<key>=<json value>`, e.g. param.augment.seed=0)."""
    if status_ is not None and status_ not in {s.value for s in JobStatus}:
        raise HTTPException(422, f"status: '{status_}' is not one of {[s.value for s in JobStatus]}")
    params = {k.removeprefix("param."): v for k, v in request.query_params.items() if k.startswith("param.")}
    try:
        jobs, token = repo.list_jobs(session, kind, status_, sweep, params, sort.startswith("-"), limit, page_token)
    except ValueError as exc:
        raise HTTPException(422, str(exc)) from exc
    return JobList(jobs=[to_out(session, j) for j in jobs], next_page_token=token)


def _job_or_404(session: Session, job_id: str) -> Job:
    job = repo.get_job(session, job_id)
    if job is None:
        raise HTTPException(404, f"no job '{job_id}'")
    return job


@router.get("/{job_id}", response_model=JobOut)
def get_job(job_id: str, session: SessionDep) -> JobOut:
    return to_out(session, _job_or_404(session, job_id))


@router.get("/{job_id}/chunks", response_model=list[ChunkOut])
def job_chunks(job_id: str, session: SessionDep) -> list[ChunkOut]:
    """Every chunk of the job: stage, index, status, attempts, last error, timings and the node it ran on."""
    _job_or_404(session, job_id)
    out = []
    for c in repo.chunks_of(session, job_id):
        result = c.result or {}
        secs = result.get("seconds")
        out.append(
            ChunkOut(
                stage=c.stage,
                index=c.chunk_index,
                status=c.status,
                attempts=c.attempts,
                error=c.error,
                started_at=c.started_at,
                finished_at=c.finished_at,
                seconds=float(secs) if isinstance(secs, int | float) else None,
                node=result.get("node"),
            )
        )
    return out


@router.post("/{job_id}/cancel", response_model=JobOut)
def cancel_job(job_id: str, session: SessionDep, _: AuthDep) -> JobOut:
    """PENDING jobs are cancelled at once; RUNNING ones when the dispatcher has stopped their tasks."""
    job = _job_or_404(session, job_id)
    if JobStatus(job.status).is_terminal():
        raise HTTPException(409, f"job {job_id} is already {job.status}")
    job.cancel_requested = True
    session.flush()
    repo.transition(session, job_id, [JobStatus.PENDING], JobStatus.CANCELLED, "cancelled before it started")
    for child in repo.children_of(session, job_id):
        child.cancel_requested = True
        repo.transition(session, child.id, [JobStatus.PENDING], JobStatus.CANCELLED, f"cancelled with its {job.kind}")
    session.flush()
    session.refresh(job)
    return to_out(session, job)


@router.get("/{job_id}/logs", response_model=LogsOut)
async def job_logs(
    job_id: str,
    request: Request,
    offset: Annotated[int, Query(ge=0, description="Return lines after this id (next_offset of the last call)")] = 0,
    follow: Annotated[bool, Query(description="Stream NDJSON lines until the job ends")] = False,
) -> Any:
    factory = request.app.state.session_factory

    def read(after: int) -> tuple[list[dict[str, Any]], int, bool]:
        with factory() as s:
            job = _job_or_404(s, job_id)
            lines = repo.read_logs(s, job_id, after)
            done = JobStatus(job.status).is_terminal()
        out = [
            {"id": ln.id, "time": ln.created_at.isoformat(), "level": ln.level, "message": ln.message} for ln in lines
        ]
        return out, (lines[-1].id if lines else after), done

    lines, nxt, done = read(offset)
    if not follow:
        return LogsOut(lines=lines, next_offset=nxt)

    async def stream() -> AsyncIterator[bytes]:
        after, batch, finished = nxt, lines, done
        while True:
            for line in batch:
                yield (json.dumps(line) + "\n").encode()
            if finished or await request.is_disconnected():
                return
            await asyncio.sleep(0.5)
            batch, after, finished = await asyncio.to_thread(read, after)

    return StreamingResponse(stream(), media_type="application/x-ndjson")
