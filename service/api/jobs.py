"""/v1/jobs: submit, list, inspect, cancel, logs."""

from __future__ import annotations

import asyncio
import json
from collections.abc import AsyncIterator
from pathlib import Path
from typing import Annotated, Any

from fastapi import APIRouter, Depends, Header, HTTPException, Query, Request, Response, status
from fastapi.concurrency import run_in_threadpool
from fastapi.responses import StreamingResponse
from pydantic import BaseModel
from sqlalchemy import select
from sqlalchemy.orm import Session, sessionmaker

from service.api.deps import AuthDep, SessionDep, SettingsDep, require_read_token
from service.api.public import public_json, public_text
from service.db import repo
from service.db.models import Artifact, Job, JobStatus
from service.jobs import lineage, preview, submission
from service.jobs.schemas import ChunkOut, DryRunOut, JobList, JobOut, JobRequest, LineageOut, LogsOut, StageProgress
from service.settings import Settings

router = APIRouter(prefix="/v1/jobs", tags=["jobs"], dependencies=[Depends(require_read_token)])
PARENT_KINDS = ("sweep", "pipeline")  # the kinds whose status lists their child jobs


def to_out(
    session: Session | None,
    job: Any,
    data_dir: Path,
    progress: dict[str, dict[str, int]] | None = None,
    children: list[str] | None = None,
    reused: list[str] | None = None,
) -> JobOut:
    """`job`: a Job or a row with its columns; `progress`, `children` and `reused` are read with `session`
    unless given."""
    if progress is None:
        assert session is not None
        progress = repo.stage_progress(session, job.id)
    if children is None:
        assert session is not None
        children = repo.children_ids_of(session, [job.id]).get(job.id, []) if job.kind in PARENT_KINDS else []
    if reused is None:
        reused = repo.reused_ids_of(session, [job.id]).get(job.id, []) if session and job.kind == "sweep" else []
    return JobOut(
        id=job.id,
        kind=job.kind,
        status=job.status,
        message=public_text(job.message, data_dir),
        spec=job.spec,
        config_hash=job.config_hash,
        parent_id=job.parent_id,
        result=public_json(job.result, data_dir),
        progress={k: StageProgress(**v) for k, v in progress.items()},
        created_at=job.created_at,
        started_at=job.started_at,
        finished_at=job.finished_at,
        children=children if job.kind in PARENT_KINDS else [],
        reused=reused,
    )


def json_response(model: BaseModel, status_code: int = 200) -> Response:
    """The model's JSON as it is: FastAPI would validate it against the response model a second time."""
    return Response(model.model_dump_json(), status_code=status_code, media_type="application/json")


@router.post("", response_model=JobOut | DryRunOut, status_code=201)
def create_job(
    body: JobRequest,
    session: SessionDep,
    settings: SettingsDep,
    _: AuthDep,
    response: Response,
    dry_run: Annotated[
        bool,
        Query(description="Store nothing; answer (200) the cells the spec expands to, the reused ones, an estimate"),
    ] = False,
    idempotency_key: Annotated[
        str | None,
        Header(
            alias="Idempotency-Key",
            max_length=200,
            description="Returns the job submitted under this key, whatever its state (default: kind + config hash)",
        ),
    ] = None,
) -> JobOut | DryRunOut:
    """Submit a job (201), or get the one already submitted (200).

    - An explicit Idempotency-Key returns the job submitted under it, whatever its state; the same key with a
      different body is a 409.
    - Without one, the key is kind + config hash (seed included): a repeat returns the existing job while it is
      PENDING, RUNNING or SUCCEEDED; if that job FAILED or was CANCELLED, the spec runs again as a new job (a
      new attempt; the earlier one stays as it ended, and the new job's log names it).
    - A sweep is validated whole (every child spec, and at most SCOTS_MAX_SWEEP_CHILDREN children) before
      anything is stored; a bad child is a 422 naming the grid point and the field.
    - A sweep's cell whose spec (kind + config hash) already SUCCEEDED reuses that job: resubmitting a sweep
      whose children partly failed runs only the failed and cancelled cells again.
    - `?dry_run=true` stores nothing and answers 200 with the cells, the reused ones and a core-hours estimate.
    """
    # API docs: resubmitting a FAILED/CANCELLED spec without an Idempotency-Key starts a new attempt; with one,
    # the existing job comes back (see submission.submit_request).
    if dry_run:
        try:
            out = preview.preview(session, body.spec, settings.max_sweep_children, settings.task_cpus)
        except submission.InvalidSpec as exc:
            raise HTTPException(status.HTTP_422_UNPROCESSABLE_CONTENT, str(exc)) from exc
        session.rollback()
        response.status_code = 200
        return DryRunOut.model_validate(out)
    try:
        job, created = submission.submit_request(session, body.spec, idempotency_key, settings.max_sweep_children)
    except submission.InvalidSpec as exc:
        raise HTTPException(status.HTTP_422_UNPROCESSABLE_CONTENT, str(exc)) from exc
    except repo.ConflictError as exc:
        raise HTTPException(status.HTTP_409_CONFLICT, str(exc)) from exc
    if not created:
        response.status_code = 200
    return to_out(session, job, settings.data_dir)


@router.get("", response_model=JobList)
def list_jobs(
    request: Request,
    session: SessionDep,
    settings: SettingsDep,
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
    ids = [j.id for j in jobs]
    progress = repo.stage_progress_of(session, ids)
    children = repo.children_ids_of(session, [j.id for j in jobs if j.kind in PARENT_KINDS])
    reused = repo.reused_ids_of(session, [j.id for j in jobs if j.kind == "sweep"])
    out = [
        to_out(session, j, settings.data_dir, progress.get(j.id, {}), children.get(j.id, []), reused.get(j.id, []))
        for j in jobs
    ]
    return JobList(jobs=out, next_page_token=token)


def _job_or_404(session: Session, job_id: str) -> Job:
    job = repo.get_job(session, job_id)
    if job is None:
        raise HTTPException(404, f"no job '{job_id}'")
    return job


def read_job(factory: sessionmaker[Session], job_id: str, data_dir: Path) -> JobOut | None:
    """The status path: one query on a pooled connection (plus one for the children of a sweep or pipeline)."""
    engine = factory.kw["bind"]
    found = repo.job_with_progress(engine, job_id)
    if found is None:
        return None
    row, progress = found
    children: list[str] = []
    reused: list[str] = []
    if row.kind in PARENT_KINDS:
        with factory() as session:
            children = repo.children_ids_of(session, [row.id]).get(row.id, [])
            if row.kind == "sweep":
                reused = repo.reused_ids_of(session, [row.id]).get(row.id, [])
    return to_out(None, row, data_dir, progress, children, reused)


@router.get("/{job_id}", response_model=JobOut)
async def get_job(job_id: str, request: Request) -> Response:
    """A job's status, progress per stage, result and (for sweeps and pipelines) children. The polling path:
    its database work runs in one worker thread, its response is serialised once."""
    settings: Settings = request.app.state.settings
    out = await run_in_threadpool(read_job, request.app.state.session_factory, job_id, settings.data_dir)
    if out is None:
        raise HTTPException(404, f"no job '{job_id}'")
    return json_response(out)


@router.get("/{job_id}/lineage", response_model=LineageOut)
def job_lineage(job_id: str, session: SessionDep) -> LineageOut:
    """What a job's artefacts (an evaluation's report: a result) were computed from, as
    `/v1/artifacts/{id}/lineage` gives it for each of them."""
    _job_or_404(session, job_id)
    roots = list(session.scalars(select(Artifact).where(Artifact.job_id == job_id).order_by(Artifact.created_at)))
    return LineageOut.model_validate(lineage.lineage(session, roots))


@router.get("/{job_id}/chunks", response_model=list[ChunkOut])
def job_chunks(job_id: str, session: SessionDep, settings: SettingsDep) -> list[ChunkOut]:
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
                error=public_text(c.error, settings.data_dir),
                started_at=c.started_at,
                finished_at=c.finished_at,
                seconds=float(secs) if isinstance(secs, int | float) else None,
                node=result.get("node"),
            )
        )
    return out


@router.post("/{job_id}/cancel", response_model=JobOut)
def cancel_job(job_id: str, session: SessionDep, settings: SettingsDep, _: AuthDep) -> JobOut:
    """PENDING jobs are cancelled at once; RUNNING ones when the dispatcher has stopped their tasks. A sweep's or
    pipeline's children (and theirs) are cancelled with it, whatever state it is in."""
    job = _job_or_404(session, job_id)
    if JobStatus(job.status).is_terminal():
        raise HTTPException(409, f"job {job_id} is already {job.status}")
    repo.request_cancel(session, job_id, "cancelled before it started")
    session.flush()
    session.refresh(job)
    return to_out(session, job, settings.data_dir)


@router.get(
    "/{job_id}/logs",
    response_model=LogsOut,
    responses={200: {"content": {"application/x-ndjson": {"schema": {"type": "string"}}}}},
)
async def job_logs(
    job_id: str,
    request: Request,
    offset: Annotated[int, Query(ge=0, description="Return lines after this id (next_offset of the last call)")] = 0,
    follow: Annotated[bool, Query(description="Stream NDJSON lines until the job ends")] = False,
) -> Any:
    factory = request.app.state.session_factory
    data_dir = request.app.state.settings.data_dir

    def read(after: int) -> tuple[list[dict[str, Any]], int, bool]:
        with factory() as s:
            job = _job_or_404(s, job_id)
            lines = repo.read_logs(s, job_id, after)
            done = JobStatus(job.status).is_terminal()
        out = [
            {
                "id": ln.id,
                "time": ln.created_at.isoformat(),
                "level": ln.level,
                "message": public_text(ln.message, data_dir),
            }
            for ln in lines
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
