"""The floor that bench/bench_service.py measures `GET /v1/jobs/{id}` against: a bare FastAPI app, in the same
venv and served by the same uvicorn, that looks a job row up by id and returns it as JSON. No ORM, no auth, no
progress or children: one pooled DB-API connection per thread and one SELECT.

    BARE_DATABASE_URL=sqlite:////tmp/x/scots.db .venv/bin/python bench/bare_app.py --port 8001
    (or postgresql://user@/db?host=/socket/dir)
"""

from __future__ import annotations

import argparse
import json
import os
import sqlite3
import threading
from typing import Any

from fastapi import FastAPI, HTTPException

URL = os.environ.get("BARE_DATABASE_URL", "sqlite:///scots-data/scots.db")
COLUMNS = "id, kind, status, spec, config_hash, parent_id, message, result, created_at, started_at, finished_at"
_local = threading.local()


def _connect() -> Any:
    if URL.startswith("sqlite:///"):
        conn = sqlite3.connect(URL.removeprefix("sqlite:///"), check_same_thread=False)
        conn.execute("PRAGMA busy_timeout=30000")
        return conn
    import psycopg

    conn = psycopg.connect(URL.replace("postgresql+psycopg://", "postgresql://"), autocommit=True)
    return conn


def connection() -> Any:
    """This thread's connection, opened on its first request."""
    conn = getattr(_local, "conn", None)
    if conn is None:
        conn = _local.conn = _connect()
    return conn


PLACEHOLDER = "?" if URL.startswith("sqlite") else "%s"
app = FastAPI(title="bare job lookup")


@app.get("/v1/jobs/{job_id}")
def get_job(job_id: str) -> dict[str, Any]:
    row = connection().execute(f"SELECT {COLUMNS} FROM jobs WHERE id = {PLACEHOLDER}", (job_id,)).fetchone()
    if row is None:
        raise HTTPException(404, f"no job '{job_id}'")
    out = dict(zip([c.strip() for c in COLUMNS.split(",")], row, strict=True))
    for key in ("spec", "result"):
        if isinstance(out[key], str):
            out[key] = json.loads(out[key])
    for key in ("created_at", "started_at", "finished_at"):
        if out[key] is not None and not isinstance(out[key], str):
            out[key] = out[key].isoformat()
    return out


@app.get("/v1/health")
def health() -> dict[str, str]:
    return {"status": "ok"}


def main() -> None:
    import uvicorn

    parser = argparse.ArgumentParser()
    parser.add_argument("--host", default="127.0.0.1")
    parser.add_argument("--port", type=int, default=8001)
    args = parser.parse_args()
    uvicorn.run(app, host=args.host, port=args.port, log_level="warning", access_log=False)


if __name__ == "__main__":
    main()
