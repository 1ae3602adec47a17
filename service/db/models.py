"""SQLAlchemy 2 models: the system of record. The schema changes only through Alembic migrations."""

from __future__ import annotations

import enum
from datetime import UTC, datetime
from typing import Any

from sqlalchemy import JSON, Boolean, DateTime, Float, ForeignKey, Index, Integer, String, Text, UniqueConstraint
from sqlalchemy.orm import DeclarativeBase, Mapped, mapped_column


def utcnow() -> datetime:
    return datetime.now(UTC)


class Base(DeclarativeBase):
    pass


class JobStatus(enum.StrEnum):
    PENDING = "PENDING"
    RUNNING = "RUNNING"
    SUCCEEDED = "SUCCEEDED"
    FAILED = "FAILED"
    CANCELLED = "CANCELLED"

    def is_terminal(self) -> bool:
        return self in TERMINAL


TERMINAL = frozenset({JobStatus.SUCCEEDED, JobStatus.FAILED, JobStatus.CANCELLED})


class ChunkStatus(enum.StrEnum):
    PENDING = "PENDING"
    RUNNING = "RUNNING"
    SUCCEEDED = "SUCCEEDED"
    FAILED = "FAILED"


class Job(Base):
    __tablename__ = "jobs"
    # the results table's per-run status and kind check, answered from the index alone
    __table_args__ = (
        Index("ix_jobs_id_status_kind", "id", "status", "kind"),
        # the jobs list's pages, filtered by kind and/or status, newest first, read in index order
        Index("ix_jobs_kind_created", "kind", "created_at", "id"),
        Index("ix_jobs_status_created", "status", "created_at", "id"),
        Index("ix_jobs_kind_status_created", "kind", "status", "created_at", "id"),
    )

    id: Mapped[str] = mapped_column(String(32), primary_key=True)
    kind: Mapped[str] = mapped_column(String(32), index=True)
    status: Mapped[str] = mapped_column(String(16), index=True, default=JobStatus.PENDING)
    spec: Mapped[dict[str, Any]] = mapped_column(JSON)
    config_hash: Mapped[str] = mapped_column(String(64), index=True)
    idempotency_key: Mapped[str] = mapped_column(String(200), unique=True)
    parent_id: Mapped[str | None] = mapped_column(ForeignKey("jobs.id", ondelete="CASCADE"), index=True)
    message: Mapped[str] = mapped_column(Text, default="")
    result: Mapped[dict[str, Any] | None] = mapped_column(JSON, nullable=True)
    cancel_requested: Mapped[bool] = mapped_column(Boolean, default=False)
    created_at: Mapped[datetime] = mapped_column(DateTime(timezone=True), default=utcnow, index=True)
    started_at: Mapped[datetime | None] = mapped_column(DateTime(timezone=True), nullable=True)
    finished_at: Mapped[datetime | None] = mapped_column(DateTime(timezone=True), nullable=True)
    # the results generation of the job's last write that can change a results table (`ResultsGeneration`);
    # None: none since the column was added. A cached table re-reads the jobs above its own generation.
    results_generation: Mapped[int | None] = mapped_column(Integer, nullable=True, index=True)


class Chunk(Base):
    """The unit of progress and retry: (job, stage, index) is unique; deterministic given its payload."""

    __tablename__ = "chunks"
    __table_args__ = (UniqueConstraint("job_id", "stage", "chunk_index", name="uq_chunk"),)

    id: Mapped[int] = mapped_column(Integer, primary_key=True, autoincrement=True)
    job_id: Mapped[str] = mapped_column(ForeignKey("jobs.id", ondelete="CASCADE"), index=True)
    stage: Mapped[str] = mapped_column(String(32))
    chunk_index: Mapped[int] = mapped_column(Integer)
    status: Mapped[str] = mapped_column(String(16), default=ChunkStatus.PENDING, index=True)
    payload: Mapped[dict[str, Any]] = mapped_column(JSON)
    result: Mapped[dict[str, Any] | None] = mapped_column(JSON, nullable=True)
    attempts: Mapped[int] = mapped_column(Integer, default=0)
    lease_expires_at: Mapped[datetime | None] = mapped_column(DateTime(timezone=True), nullable=True)
    error: Mapped[str] = mapped_column(Text, default="")
    started_at: Mapped[datetime | None] = mapped_column(DateTime(timezone=True), nullable=True)
    finished_at: Mapped[datetime | None] = mapped_column(DateTime(timezone=True), nullable=True)


class Artifact(Base):
    __tablename__ = "artifacts"

    id: Mapped[str] = mapped_column(String(32), primary_key=True)
    job_id: Mapped[str | None] = mapped_column(ForeignKey("jobs.id", ondelete="SET NULL"), index=True)
    kind: Mapped[str] = mapped_column(String(32), index=True)  # dataset | checkpoint | plot | manifest
    name: Mapped[str] = mapped_column(String(300))
    path: Mapped[str] = mapped_column(String(1000))  # relative to the data dir; never from a client
    sha256: Mapped[str] = mapped_column(String(64))
    size_bytes: Mapped[int] = mapped_column(Integer)
    meta: Mapped[dict[str, Any]] = mapped_column(JSON, default=dict)  # shapes, config hash, versions, ...
    created_at: Mapped[datetime] = mapped_column(DateTime(timezone=True), default=utcnow)


class Metric(Base):
    """Append-only (key, step, value) rows."""

    __tablename__ = "metrics"
    __table_args__ = (
        Index("ix_metrics_job_key", "job_id", "key"),
        # the results table reads one key of every run, from this index alone
        Index("ix_metrics_key_job_step", "key", "job_id", "step", "value"),
    )

    id: Mapped[int] = mapped_column(Integer, primary_key=True, autoincrement=True)
    job_id: Mapped[str] = mapped_column(ForeignKey("jobs.id", ondelete="CASCADE"))
    key: Mapped[str] = mapped_column(String(200))
    step: Mapped[int] = mapped_column(Integer)
    value: Mapped[float] = mapped_column(Float)


class MetricSummary(Base):
    """One row per (job, metric key), kept by `repo.append_metrics` in the same transaction as the metric rows:
    what the results table reduces each run to (`last`: the value at the highest step, the first written of
    equal steps; `best`: the largest; `mean`: total / count), so the table reads one row per run."""

    __tablename__ = "metric_summaries"
    __table_args__ = (
        Index("ix_metric_summaries_job", "job_id"),
        # the results table's per-run values, read from the index alone
        Index("ix_metric_summaries_cover", "key", "job_id", "last_value", "best", "total", "count"),
    )

    key: Mapped[str] = mapped_column(String(200), primary_key=True)
    job_id: Mapped[str] = mapped_column(ForeignKey("jobs.id", ondelete="CASCADE"), primary_key=True)
    last_step: Mapped[int] = mapped_column(Integer)
    last_value: Mapped[float] = mapped_column(Float)
    best: Mapped[float] = mapped_column(Float)
    total: Mapped[float] = mapped_column(Float)
    count: Mapped[int] = mapped_column(Integer)


class Param(Base):
    """Write-once run parameters (flattened spec fields), what results tables group by."""

    __tablename__ = "params"
    # the results table's group-by, filter and seed joins, answered from the index alone
    __table_args__ = (
        Index("ix_params_key_job", "key", "job_id", "value"),
        # a run's param of one key, looked up by job from the index alone
        Index("ix_params_job_key_value", "job_id", "key", "value"),
    )

    job_id: Mapped[str] = mapped_column(ForeignKey("jobs.id", ondelete="CASCADE"), primary_key=True)
    key: Mapped[str] = mapped_column(String(200), primary_key=True)
    value: Mapped[str] = mapped_column(Text)  # canonical JSON of the value


class ResultsGeneration(Base):
    """One row counting the writes that can change a results table (metrics, params, a job's success, a sweep's
    members); `repo` bumps it in the same transaction and stamps the written job with the new count
    (`Job.results_generation`): a cached table is valid while the count is equal, and is brought up to date
    by the jobs stamped above the count it was built at."""

    __tablename__ = "results_generation"

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    value: Mapped[int] = mapped_column(Integer, default=0)


class TableQuery(Base):
    """A results table that was asked for (its query as canonical JSON) and when it was last asked: a server
    starting builds the most recently asked ones before they are asked again (`results.TableCache.warm`), so
    the tables a dashboard shows are warm after a restart. Written off the request path when a table is built,
    and at most once an hour for a table served from the cache; the oldest beyond a few hundred are dropped."""

    __tablename__ = "table_queries"
    __table_args__ = (Index("ix_table_queries_asked_at", "asked_at"),)

    key: Mapped[str] = mapped_column(String(64), primary_key=True)  # sha256 of `query`
    query: Mapped[str] = mapped_column(Text)
    asked_at: Mapped[datetime] = mapped_column(DateTime(timezone=True), default=utcnow)


class SweepMember(Base):
    """A sweep's cell (its grid position) and the job that answers it: a child the sweep created, or an earlier
    succeeded job of the same kind and config hash (`reused`), so a resubmitted sweep re-runs only what failed."""

    __tablename__ = "sweep_members"
    __table_args__ = (Index("ix_sweep_members_job", "job_id"),)

    sweep_id: Mapped[str] = mapped_column(ForeignKey("jobs.id", ondelete="CASCADE"), primary_key=True)
    position: Mapped[int] = mapped_column(Integer, primary_key=True)
    job_id: Mapped[str] = mapped_column(ForeignKey("jobs.id", ondelete="CASCADE"))
    reused: Mapped[bool] = mapped_column(Boolean, default=False)


class LogLine(Base):
    __tablename__ = "logs"
    __table_args__ = (Index("ix_logs_job", "job_id", "id"),)

    id: Mapped[int] = mapped_column(Integer, primary_key=True, autoincrement=True)
    job_id: Mapped[str] = mapped_column(ForeignKey("jobs.id", ondelete="CASCADE"))
    created_at: Mapped[datetime] = mapped_column(DateTime(timezone=True), default=utcnow)
    level: Mapped[str] = mapped_column(String(10), default="INFO")
    message: Mapped[str] = mapped_column(Text)


class DispatcherLock(Base):
    """The single-dispatcher lock: one row per lock name, held by `owner` until `expires_at`. The holder renews
    it every tick; another server takes it over only once it has expired, so one dispatcher runs at a time."""

    __tablename__ = "dispatcher_locks"

    name: Mapped[str] = mapped_column(String(64), primary_key=True)
    owner: Mapped[str] = mapped_column(String(200))
    expires_at: Mapped[datetime] = mapped_column(DateTime(timezone=True))
    renewed_at: Mapped[datetime] = mapped_column(DateTime(timezone=True))
