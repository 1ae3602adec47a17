"""Engine and sessions, for SQLite (the default) and any other SQLAlchemy URL (PostgreSQL is tested).

Connections are pooled. SQLite gets WAL, synchronous=FULL, foreign keys and a busy timeout once per pooled
connection. The pool holds more connections than the request threads can take at once (anyio's 40 worker
threads, the dispatcher and the log streams' threads), so a thread never waits for a connection that only a
thread still queued behind it could give back: 100 concurrent clients of a bounded pool smaller than that
deadlocked once (a sync endpoint held its connection while its dependency's teardown waited for a thread).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from sqlalchemy import Engine, create_engine, event
from sqlalchemy.orm import Session, sessionmaker

REQUEST_THREADS = 40  # anyio's default worker threads, which run the sync endpoints and dependencies
POOL_SIZE = REQUEST_THREADS + 8  # kept open: one per request thread, the dispatcher and the log streams
POOL_OVERFLOW = 32  # opened past POOL_SIZE under bursts, closed when given back


def is_sqlite(url: str) -> bool:
    return url.startswith("sqlite")


def make_engine(url: str) -> Engine:
    if is_sqlite(url):
        if url.startswith("sqlite:///"):
            Path(url.removeprefix("sqlite:///")).parent.mkdir(parents=True, exist_ok=True)
        engine = create_engine(
            url,
            pool_size=POOL_SIZE,
            max_overflow=POOL_OVERFLOW,
            pool_timeout=120,
            connect_args={"check_same_thread": False, "timeout": 30},
        )

        @event.listens_for(engine, "connect")
        def _pragmas(dbapi_conn: Any, _record: Any) -> None:
            cur = dbapi_conn.cursor()
            if cur.execute("PRAGMA journal_mode").fetchone()[0] != "wal":  # persistent: set once per file
                cur.execute("PRAGMA journal_mode=WAL")
            cur.execute("PRAGMA synchronous=FULL")
            cur.execute("PRAGMA foreign_keys=ON")
            cur.execute("PRAGMA busy_timeout=30000")
            cur.close()

        return engine
    # a server process keeps at most POOL_SIZE connections: two servers stay under PostgreSQL's default
    # max_connections (100)
    return create_engine(url, pool_pre_ping=True, pool_size=POOL_SIZE, max_overflow=POOL_OVERFLOW, pool_timeout=120)


def refresh_statistics(engine: Engine) -> None:
    """Refresh the query planner's statistics (once at start-up): without them SQLite joins params through its
    primary key and then reads each row, where the covering index on params(key, job_id, value) answers from
    the index alone (the results table's joins). SQLite samples at most 1000 rows per index, so this stays fast
    on a large database; PostgreSQL samples by itself."""
    with engine.begin() as conn:
        if engine.dialect.name == "sqlite":
            conn.exec_driver_sql("PRAGMA analysis_limit=1000")
            conn.exec_driver_sql("ANALYZE")
        elif engine.dialect.name == "postgresql":
            conn.exec_driver_sql("ANALYZE jobs, params, metrics, metric_summaries")


def session_factory(engine: Engine) -> sessionmaker[Session]:
    return sessionmaker(engine, expire_on_commit=False)
