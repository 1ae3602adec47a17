"""Repository functions: every read and write of the record goes through here.

Status changes use one compare-and-set (`UPDATE ... WHERE id = ? AND status IN (...)`); terminal states are
final because no transition starts from one.
"""

from __future__ import annotations

import base64
import json
import uuid
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from datetime import datetime, timedelta
from typing import Any

from sqlalchemy import Engine, bindparam, delete, func, or_, select, update
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session

from service.db.models import (
    TERMINAL,
    Artifact,
    Chunk,
    ChunkStatus,
    DispatcherLock,
    Job,
    JobStatus,
    LogLine,
    Metric,
    MetricSummary,
    Param,
    ResultsGeneration,
    SweepMember,
    utcnow,
)


class ConflictError(Exception):
    """The same idempotency key was used with a different body."""


class WriteOnceError(Exception):
    """A param was written again with a different value."""


def new_id() -> str:
    return uuid.uuid4().hex[:16]


# --- jobs ----------------------------------------------------------------------------------------------
RETRYABLE = frozenset({JobStatus.FAILED, JobStatus.CANCELLED})


def job_by_key(session: Session, idempotency_key: str) -> Job | None:
    return session.scalar(select(Job).where(Job.idempotency_key == idempotency_key))


def create_job(
    session: Session,
    kind: str,
    spec: dict[str, Any],
    config_hash: str,
    idempotency_key: str,
    parent_id: str | None = None,
    retry_failed: bool = False,
    insert_savepoint: bool = False,
) -> tuple[Job, bool]:
    """Insert a PENDING job, or return the existing one with the same key (`created` False).

    With `retry_failed` (a default key), a key whose job FAILED or was CANCELLED gets a new attempt, keyed
    `<key>#<n>` for the n-th attempt (2, 3, ...), so the earlier attempts stay in the record as they ended and
    the children of the new attempt get keys of their own. The same key with a different body is a conflict.
    With `insert_savepoint` the insert alone runs in a SAVEPOINT, so that a concurrent insert of the same key
    (an IntegrityError) rolls back only the insert and the caller can look the key up again."""
    key, attempt, previous = idempotency_key, 1, None
    while (existing := job_by_key(session, key)) is not None:
        if existing.config_hash != config_hash or existing.kind != kind:
            raise ConflictError(
                f"Idempotency-Key '{idempotency_key}' was used for job {existing.id} with a different body"
            )
        if not (retry_failed and existing.status in RETRYABLE):
            return existing, False
        attempt, previous = attempt + 1, existing
        key = f"{idempotency_key}#{attempt}"
    job = Job(
        id=new_id(),
        kind=kind,
        status=JobStatus.PENDING,
        spec=spec,
        config_hash=config_hash,
        idempotency_key=key,
        parent_id=parent_id,
        message="waiting for the dispatcher",
        created_at=utcnow(),
    )
    if insert_savepoint:
        with session.begin_nested():
            session.add(job)
    else:
        session.add(job)
        session.flush()
    if previous is not None:
        add_log(
            session,
            job.id,
            f"attempt {attempt} of this spec; attempt {attempt - 1} was job {previous.id} "
            f"({previous.status}: {previous.message})",
        )
    return job, True


def bump_results_generation(session: Session, job_id: str) -> None:
    """Count a write to `job_id` that can change a results table (see `ResultsGeneration`) and stamp the job
    with the new count, in the caller's transaction (the counter's row lock orders concurrent writers)."""
    if any(isinstance(o, Job) for o in session.new):
        session.flush()  # a job created in this transaction: its row must exist to be stamped
    conn = session.connection()  # on the connection: without the ORM's autoflush and session sync
    conn.execute(update(ResultsGeneration).where(ResultsGeneration.id == 1).values(value=ResultsGeneration.value + 1))
    now = select(ResultsGeneration.value).where(ResultsGeneration.id == 1).scalar_subquery()
    conn.execute(update(Job).where(Job.id == job_id).values(results_generation=now))


def jobs_written_since(session: Session, generation: int) -> list[str]:
    """The jobs with a write that can change a results table after `generation` (`Job.results_generation`)."""
    return list(session.scalars(select(Job.id).where(Job.results_generation > generation)))


def results_generation(session: Session) -> int | None:
    """The count of writes that can change a results table: a cached table is valid while it is equal. None
    where the counter row is missing (a schema not made by the migrations): nothing may then be cached."""
    value = session.scalar(select(ResultsGeneration.value).where(ResultsGeneration.id == 1))
    return None if value is None else int(value)


def transition(
    session: Session, job_id: str, from_states: Iterable[JobStatus], to: JobStatus, message: str | None = None
) -> bool:
    """Compare-and-set the job's status; False if it was not in `from_states` (someone else moved it)."""
    sources = [s for s in from_states if s not in TERMINAL]
    values: dict[str, Any] = {"status": to}
    if message is not None:
        values["message"] = message
    if to == JobStatus.RUNNING:
        values["started_at"] = utcnow()
    if to in TERMINAL:
        values["finished_at"] = utcnow()
    res = session.execute(update(Job).where(Job.id == job_id, Job.status.in_(sources)).values(**values))
    moved = res.rowcount == 1  # type: ignore[attr-defined]
    if moved and to == JobStatus.SUCCEEDED:  # results tables read succeeded jobs only
        bump_results_generation(session, job_id)
    return moved


def request_cancel(session: Session, job_id: str, message: str) -> list[str]:
    """Ask `job_id` and every non-terminal descendant (children of sweeps and pipelines, and theirs) to stop: each
    is flagged `cancel_requested` and, if still PENDING, cancelled at once (CAS); the dispatcher stops the RUNNING
    ones. `message` is the root's; a descendant's names its parent. Returns the ids flagged."""
    messages: dict[str, str] = {}
    frontier = list(session.scalars(select(Job).where(Job.id == job_id)))
    parent_kind: dict[str, str] = {}
    while frontier:
        for job in frontier:
            if not JobStatus(job.status).is_terminal():
                job.cancel_requested = True
                messages[job.id] = message if job.id == job_id else f"cancelled with its {parent_kind[job.id]}"
        kinds = {j.id: j.kind for j in frontier}
        frontier = list(session.scalars(select(Job).where(Job.parent_id.in_(list(kinds)))))
        parent_kind |= {j.id: kinds[j.parent_id] for j in frontier if j.parent_id is not None}
    session.flush()
    for jid, msg in messages.items():
        transition(session, jid, [JobStatus.PENDING], JobStatus.CANCELLED, msg)
    return list(messages)


def get_job(session: Session, job_id: str) -> Job | None:
    return session.get(Job, job_id)


def encode_page_token(created_at: datetime, row_id: str) -> str:
    """Opaque keyset token of the last row of a page (newest-first or oldest-first by created_at, then id)."""
    return base64.urlsafe_b64encode(json.dumps([created_at.isoformat(), row_id]).encode()).decode()


def decode_page_token(token: str) -> tuple[datetime, str]:
    try:
        ts, job_id = json.loads(base64.urlsafe_b64decode(token.encode()))
        return datetime.fromisoformat(ts), str(job_id)
    except (ValueError, TypeError) as exc:
        raise ValueError("page_token is not a token returned by this API") from exc


def list_jobs(
    session: Session,
    kind: str | None = None,
    status: str | None = None,
    parent_id: str | None = None,
    params: dict[str, str] | None = None,
    newest_first: bool = True,
    limit: int = 50,
    page_token: str | None = None,
) -> tuple[list[Job], str | None]:
    """Filtered, keyset-paginated jobs; the token is opaque to clients."""
    q = select(Job)
    if kind:
        q = q.where(Job.kind == kind)
    if status:
        q = q.where(Job.status == status)
    if parent_id:  # a pipeline's children, or a sweep's members (its own children and the jobs it reused)
        members = select(SweepMember.job_id).where(SweepMember.sweep_id == parent_id)
        q = q.where(or_(Job.parent_id == parent_id, Job.id.in_(members)))
    for key, value in (params or {}).items():
        sub = select(Param.job_id).where(Param.key == key, Param.value == value)
        q = q.where(Job.id.in_(sub))
    order = (Job.created_at.desc(), Job.id.desc()) if newest_first else (Job.created_at.asc(), Job.id.asc())
    if page_token:
        ts, jid = decode_page_token(page_token)
        if newest_first:
            q = q.where((Job.created_at < ts) | ((Job.created_at == ts) & (Job.id < jid)))
        else:
            q = q.where((Job.created_at > ts) | ((Job.created_at == ts) & (Job.id > jid)))
    rows = list(session.scalars(q.order_by(*order).limit(limit + 1)))
    token = encode_page_token(rows[limit - 1].created_at, rows[limit - 1].id) if len(rows) > limit else None
    return rows[:limit], token


def children_of(session: Session, job_id: str) -> list[Job]:
    return list(session.scalars(select(Job).where(Job.parent_id == job_id).order_by(Job.created_at, Job.id)))


# --- sweep members -------------------------------------------------------------------------------------
def newest_succeeded(session: Session, kind: str, config_hash: str) -> Job | None:
    """The newest SUCCEEDED job of this kind and config hash: what a sweep's cell of that spec reuses."""
    q = select(Job).where(Job.kind == kind, Job.config_hash == config_hash, Job.status == JobStatus.SUCCEEDED)
    return session.scalar(q.order_by(Job.created_at.desc(), Job.id.desc()).limit(1))


def add_sweep_member(session: Session, sweep_id: str, position: int, job_id: str, reused: bool) -> None:
    session.add(SweepMember(sweep_id=sweep_id, position=position, job_id=job_id, reused=reused))
    session.flush()
    bump_results_generation(session, job_id)  # a results filter `sweep=ID` covers the members


def sweep_members(session: Session, sweep_id: str) -> list[tuple[Job, bool]]:
    """(job, reused) of each of the sweep's cells, in grid order."""
    q = (
        select(Job, SweepMember.reused)
        .join(SweepMember, SweepMember.job_id == Job.id)
        .where(SweepMember.sweep_id == sweep_id)
        .order_by(SweepMember.position)
    )
    return [(job, bool(reused)) for job, reused in session.execute(q)]


def sweep_member_ids(session: Session, sweep_ids: Sequence[str]) -> dict[str, list[tuple[str, bool]]]:
    """(job id, reused) of each sweep's cells, in grid order, in one query."""
    out: dict[str, list[tuple[str, bool]]] = {}
    if not sweep_ids:
        return out
    q = (
        select(SweepMember.sweep_id, SweepMember.job_id, SweepMember.reused)
        .where(SweepMember.sweep_id.in_(list(sweep_ids)))
        .order_by(SweepMember.sweep_id, SweepMember.position)
    )
    for sweep_id, job_id, reused in session.execute(q):
        out.setdefault(str(sweep_id), []).append((str(job_id), bool(reused)))
    return out


# --- chunks --------------------------------------------------------------------------------------------
def add_chunks(session: Session, job_id: str, stage: str, payloads: Sequence[dict[str, Any]]) -> None:
    for i, payload in enumerate(payloads):
        session.add(Chunk(job_id=job_id, stage=stage, chunk_index=i, status=ChunkStatus.PENDING, payload=payload))
    session.flush()


def chunks_of(session: Session, job_id: str, stage: str | None = None) -> list[Chunk]:
    q = select(Chunk).where(Chunk.job_id == job_id)
    if stage is not None:
        q = q.where(Chunk.stage == stage)
    return list(session.scalars(q.order_by(Chunk.id)))


def lease_chunk(session: Session, chunk_id: int, lease_seconds: float) -> bool:
    """PENDING -> RUNNING with a lease; counts an attempt."""
    now = utcnow()
    res = session.execute(
        update(Chunk)
        .where(Chunk.id == chunk_id, Chunk.status == ChunkStatus.PENDING)
        .values(
            status=ChunkStatus.RUNNING,
            attempts=Chunk.attempts + 1,
            started_at=now,
            lease_expires_at=now + timedelta(seconds=lease_seconds),
        )
    )
    return res.rowcount == 1  # type: ignore[attr-defined]


def finish_chunk(session: Session, chunk_id: int, result: dict[str, Any], attempt: int | None = None) -> bool:
    """RUNNING -> SUCCEEDED with `result`, only from `attempt` (None: any) while it holds the lease: the result
    of a stale attempt (one whose lease expired and was retried) is refused, so a chunk counts one result."""
    cond = [Chunk.id == chunk_id, Chunk.status == ChunkStatus.RUNNING]
    if attempt is not None:
        cond.append(Chunk.attempts == attempt)
    res = session.execute(
        update(Chunk)
        .where(*cond)
        .values(status=ChunkStatus.SUCCEEDED, result=result, finished_at=utcnow(), lease_expires_at=None)
    )
    return res.rowcount == 1  # type: ignore[attr-defined]


def fail_chunk(session: Session, chunk_id: int, error: str, max_attempts: int, attempt: int | None = None) -> str:
    """RUNNING -> PENDING (retry) or FAILED when attempts are used up; returns the new status. An error from an
    attempt other than `attempt` (None: any) changes nothing and returns the chunk's status."""
    chunk = session.get(Chunk, chunk_id)
    if chunk is None or chunk.status != ChunkStatus.RUNNING or (attempt is not None and chunk.attempts != attempt):
        return chunk.status if chunk else "missing"
    new = ChunkStatus.PENDING if chunk.attempts < max_attempts else ChunkStatus.FAILED
    session.execute(
        update(Chunk)
        .where(Chunk.id == chunk_id, Chunk.status == ChunkStatus.RUNNING, Chunk.attempts == chunk.attempts)
        .values(status=new, error=error[-4000:], lease_expires_at=None)
    )
    return new


def renew_lease(session: Session, chunk_id: int, attempt: int, lease_seconds: float) -> bool:
    """The heartbeat of a running attempt: its lease runs `lease_seconds` from now."""
    res = session.execute(
        update(Chunk)
        .where(Chunk.id == chunk_id, Chunk.status == ChunkStatus.RUNNING, Chunk.attempts == attempt)
        .values(lease_expires_at=utcnow() + timedelta(seconds=lease_seconds))
    )
    return res.rowcount == 1  # type: ignore[attr-defined]


def expired_chunks(session: Session, exclude: Iterable[int] = ()) -> list[Chunk]:
    """RUNNING chunks whose lease has run out (no heartbeat), except those in `exclude`."""
    q = select(Chunk).where(Chunk.status == ChunkStatus.RUNNING, Chunk.lease_expires_at < utcnow())
    skip = list(exclude)
    if skip:
        q = q.where(Chunk.id.not_in(skip))
    return list(session.scalars(q.order_by(Chunk.id)))


def requeue_running_chunks(session: Session, exclude: Iterable[int] = ()) -> int:
    """When a dispatcher takes the lock: chunks left RUNNING by an earlier holder have no live task it can hear
    from; run them again (except `exclude`, its own tasks)."""
    cond = [Chunk.status == ChunkStatus.RUNNING]
    skip = list(exclude)
    if skip:
        cond.append(Chunk.id.not_in(skip))
    res = session.execute(
        update(Chunk)
        .where(*cond)
        .values(status=ChunkStatus.PENDING, lease_expires_at=None, error="requeued after a server restart")
    )
    return int(res.rowcount)  # type: ignore[attr-defined]


# --- the single-dispatcher lock --------------------------------------------------------------------------
def hold_lock(session: Session, name: str, owner: str, seconds: float) -> bool:
    """Take or renew lock `name` for `owner` for `seconds` from now: renewed if `owner` holds it, taken if it is
    free or expired; False while another owner holds it."""
    now = utcnow()
    until = now + timedelta(seconds=seconds)
    res = session.execute(
        update(DispatcherLock)
        .where(DispatcherLock.name == name, or_(DispatcherLock.owner == owner, DispatcherLock.expires_at < now))
        .values(owner=owner, expires_at=until, renewed_at=now)
    )
    if res.rowcount == 1:  # type: ignore[attr-defined]
        return True
    if session.get(DispatcherLock, name) is not None:
        return False
    try:
        with session.begin_nested():
            session.add(DispatcherLock(name=name, owner=owner, expires_at=until, renewed_at=now))
    except IntegrityError:  # another server inserted it first
        return False
    return True


def release_lock(session: Session, name: str, owner: str) -> None:
    session.execute(delete(DispatcherLock).where(DispatcherLock.name == name, DispatcherLock.owner == owner))


def lock_holder(session: Session, name: str) -> DispatcherLock | None:
    return session.get(DispatcherLock, name)


def _add_progress(out: dict[str, dict[str, int]], stage: str, status: str, n: int) -> None:
    entry = out.setdefault(stage, {"total": 0, "succeeded": 0, "running": 0, "pending": 0, "failed": 0})
    entry["total"] += n
    entry[status.lower()] += n


def stage_progress(session: Session, job_id: str) -> dict[str, dict[str, int]]:
    return stage_progress_of(session, [job_id]).get(job_id, {})


def stage_progress_of(session: Session, job_ids: Sequence[str]) -> dict[str, dict[str, dict[str, int]]]:
    """Chunk counts per stage and status of each job, in one query: job id -> stage -> counts."""
    out: dict[str, dict[str, dict[str, int]]] = {}
    if not job_ids:
        return out
    rows = session.execute(
        select(Chunk.job_id, Chunk.stage, Chunk.status, func.count())
        .where(Chunk.job_id.in_(list(job_ids)))
        .group_by(Chunk.job_id, Chunk.stage, Chunk.status)
    )
    for job_id, stage, status, n in rows:
        _add_progress(out.setdefault(job_id, {}), stage, status, n)
    return out


def reused_ids_of(session: Session, sweep_ids: Sequence[str]) -> dict[str, list[str]]:
    """The ids of the jobs each sweep reused (earlier succeeded jobs answering its cells), in grid order."""
    return {s: [j for j, reused in rows if reused] for s, rows in sweep_member_ids(session, sweep_ids).items()}


def children_ids_of(session: Session, parent_ids: Sequence[str]) -> dict[str, list[str]]:
    """The child job ids of each parent: a sweep's members in grid order (reused jobs included), a pipeline's
    children in creation order; two queries at most."""
    out: dict[str, list[str]] = {}
    if not parent_ids:
        return out
    members = sweep_member_ids(session, parent_ids)
    for sweep_id, rows in members.items():
        out[sweep_id] = [job_id for job_id, _ in rows]
    rest = [p for p in parent_ids if p not in members]
    if not rest:
        return out
    q = select(Job.parent_id, Job.id).where(Job.parent_id.in_(rest)).order_by(Job.created_at, Job.id)
    for parent, child in session.execute(q):
        out.setdefault(str(parent), []).append(child)
    return out


JOB_COLUMNS = tuple(
    c for c in Job.__table__.c if c.name not in ("idempotency_key", "cancel_requested", "results_generation")
)
_STATUS_QUERY = (
    select(*JOB_COLUMNS, Chunk.stage, Chunk.status.label("chunk_status"), func.count(Chunk.id).label("n"))
    .select_from(Job.__table__.outerjoin(Chunk.__table__, Chunk.job_id == Job.id))
    .where(Job.id == bindparam("job_id"))
    .group_by(Job.id, Chunk.stage, Chunk.status)  # the other job columns depend on its primary key
)
_STATUS_SQL: dict[str, tuple[str, tuple[str, ...] | None]] = {}  # dialect -> (SQL, positional parameter names)


@dataclass(frozen=True)
class JobRow:
    """The columns of a job that a status response shows."""

    id: str
    kind: str
    status: str
    spec: dict[str, Any]
    config_hash: str
    parent_id: str | None
    message: str
    result: dict[str, Any] | None
    created_at: datetime
    started_at: datetime | None
    finished_at: datetime | None


def _json_value(raw: Any) -> Any:
    return json.loads(raw) if isinstance(raw, str | bytes) else raw


def _datetime_value(raw: Any) -> datetime | None:
    return datetime.fromisoformat(raw) if isinstance(raw, str) else raw


def job_with_progress(engine: Engine, job_id: str) -> tuple[JobRow, dict[str, dict[str, int]]] | None:
    """A job's row and its stage progress in one query, the status path's only round trip for a job that is
    not a sweep or a pipeline; None if there is no such job.

    The hot path of every poll: the statement is compiled once per dialect and run on a pooled driver
    connection directly (SQLAlchemy's session, cache key, type processors and row objects cost 20x the query
    itself on SQLite); JSON and time columns are decoded here from what the driver returns (text on SQLite,
    Python values on PostgreSQL), as the ORM would decode them."""
    dialect = engine.dialect
    if dialect.name not in _STATUS_SQL:
        compiled = _STATUS_QUERY.compile(dialect=dialect)
        names = tuple(compiled.positiontup or ()) if compiled.positional else None
        _STATUS_SQL[dialect.name] = (str(compiled), names)
    sql, names = _STATUS_SQL[dialect.name]
    params: Any = tuple(job_id for _ in names) if names is not None else {"job_id": job_id}
    conn = engine.raw_connection()  # back to the pool (rolled back) on close
    try:
        cursor = conn.cursor()
        cursor.execute(sql, params)
        rows = cursor.fetchall()
        cursor.close()
    finally:
        conn.close()
    if not rows:
        return None
    first = rows[0]
    job = JobRow(
        id=first[0],
        kind=first[1],
        status=first[2],
        spec=_json_value(first[3]),
        config_hash=first[4],
        parent_id=first[5],
        message=first[6],
        result=_json_value(first[7]),
        created_at=_datetime_value(first[8]),  # type: ignore[arg-type]
        started_at=_datetime_value(first[9]),
        finished_at=_datetime_value(first[10]),
    )
    progress: dict[str, dict[str, int]] = {}
    for r in rows:
        if r[11] is not None:
            _add_progress(progress, r[11], r[12], r[13])
    return job, progress


# --- artefacts, metrics, params, logs -------------------------------------------------------------------
def add_artifact(
    session: Session, job_id: str | None, kind: str, name: str, path: str, sha256: str, size: int, meta: dict
) -> Artifact:
    art = Artifact(
        id=new_id(), job_id=job_id, kind=kind, name=name, path=path, sha256=sha256, size_bytes=size, meta=meta
    )
    session.add(art)
    session.flush()
    return art


def append_metrics(session: Session, job_id: str, rows: Iterable[tuple[str, int, float]]) -> None:
    """Append metric rows and keep the job's per-key summaries (`MetricSummary`) in the same transaction.
    Metrics are written by the dispatcher (one per database, under its lock), so a summary has one writer."""
    rows = [(k, int(s), float(v)) for k, s, v in rows]
    if not rows:
        return
    session.add_all(Metric(job_id=job_id, key=k, step=s, value=v) for k, s, v in rows)
    bump_results_generation(session, job_id)
    keys = sorted({k for k, _, _ in rows})
    found = session.scalars(select(MetricSummary).where(MetricSummary.job_id == job_id, MetricSummary.key.in_(keys)))
    summaries = {m.key: m for m in found}
    for key, step, value in rows:  # in write order: `last` is the first value written at the highest step
        m = summaries.get(key)
        if m is None:
            m = MetricSummary(key=key, job_id=job_id, last_step=step, last_value=value, best=value, total=0.0, count=0)
            session.add(m)
            summaries[key] = m
        elif step > m.last_step:
            m.last_step, m.last_value = step, value
        m.best = max(m.best, value)
        m.total += value
        m.count += 1


def write_params(session: Session, job_id: str, params: dict[str, Any]) -> None:
    existing = {p.key: p.value for p in session.scalars(select(Param).where(Param.job_id == job_id))}
    added = False
    for key, value in params.items():
        text = json.dumps(value, sort_keys=True)
        if key in existing:
            if existing[key] != text:
                raise WriteOnceError(f"param '{key}' of job {job_id} is already {existing[key]}")
            continue
        session.add(Param(job_id=job_id, key=key, value=text))
        added = True
    if added:
        bump_results_generation(session, job_id)


def params_of(session: Session, job_id: str) -> dict[str, Any]:
    return {p.key: json.loads(p.value) for p in session.scalars(select(Param).where(Param.job_id == job_id))}


def add_log(session: Session, job_id: str, message: str, level: str = "INFO") -> None:
    session.add(LogLine(job_id=job_id, message=message, level=level))


def read_logs(session: Session, job_id: str, offset: int, limit: int = 1000) -> list[LogLine]:
    q = select(LogLine).where(LogLine.job_id == job_id, LogLine.id > offset).order_by(LogLine.id).limit(limit)
    return list(session.scalars(q))
