"""Two `scots serve` processes on one database (real servers, real Ray): the second serves reads and
submissions but never dispatches while the first holds the dispatcher lock; when the first is killed (-9) the
second takes the lock over within a minute and finishes the work. On SQLite and on PostgreSQL."""

from __future__ import annotations

import signal
import time

import httpx
import pytest
from service_helpers import AUTH, TOKEN

from service.db import repo
from service.db.engine import make_engine, session_factory
from service.db.models import Chunk
from service.jobs.dispatcher import LOCK_NAME
from service.local.server import local_server

pytestmark = [pytest.mark.slow, pytest.mark.usefixtures("db_backend")]

GEN = {"kind": "generate", "dataset": "pointmaze-medium-stitch-v0", "episodes": 4, "seed": 0, "chunk_episodes": 2}
LOCK_SECONDS = 2.0


def _holder_pid(factory) -> int | None:
    with factory() as s:
        lock = repo.lock_holder(s, LOCK_NAME)
        return int(lock.owner.split(":")[1]) if lock is not None else None


def _wait(predicate, timeout: float, what: str):
    deadline = time.time() + timeout
    while time.time() < deadline:
        value = predicate()
        if value:
            return value
        time.sleep(0.2)
    raise AssertionError(f"not within {timeout} s: {what}")


def test_a_second_server_serves_but_dispatches_only_after_the_first_is_killed(tmp_path, db_backend):
    data_dir = tmp_path / "data"
    db_url = db_backend if db_backend != "sqlite" else f"sqlite:///{(data_dir / 'scots.db').resolve()}"
    env = {
        "SCOTS_DATABASE_URL": db_url,
        "SCOTS_DISPATCHER_LOCK_SECONDS": str(LOCK_SECONDS),
        "SCOTS_POLL_SECONDS": "0.2",
        "SCOTS_LEASE_SECONDS": "10",
        "SCOTS_RAY_NUM_CPUS": "1",
    }
    engine = None
    with local_server(data_dir, TOKEN, env, log_name="first.log") as first:
        engine = make_engine(db_url)
        factory = session_factory(engine)
        _wait(lambda: _holder_pid(factory) == first.proc.pid, 30, "the first server holds the lock")
        with local_server(data_dir, TOKEN, env, log_name="second.log") as second:
            # the second server answers reads and takes submissions
            assert httpx.get(f"{second.url}/v1/health").json()["dispatcher"] is True
            r = httpx.post(f"{second.url}/v1/jobs", json={"spec": GEN}, headers=AUTH, timeout=30)
            assert r.status_code == 201, r.text
            job = r.json()["id"]
            assert httpx.get(f"{second.url}/v1/jobs/{job}").json()["id"] == job
            assert httpx.get(f"{first.url}/v1/jobs/{job}").json()["id"] == job
            # the first dispatches it; over several lock periods the lock never leaves the first
            done = time.time() + 3 * LOCK_SECONDS
            while time.time() < done:
                assert _holder_pid(factory) == first.proc.pid
                time.sleep(0.3)
            assert "took the lock" not in second.log_path.read_text()
            with factory() as s:
                attempts = [c.attempts for c in repo.chunks_of(s, job)]
            assert attempts and all(a <= 1 for a in attempts)  # no chunk was dispatched twice

            # a second job, submitted through the second server, is in flight when the first dies
            spec2 = {**GEN, "seed": 1}
            job2 = httpx.post(f"{second.url}/v1/jobs", json={"spec": spec2}, headers=AUTH, timeout=30).json()["id"]
            _wait(lambda: httpx.get(f"{second.url}/v1/jobs/{job2}").json()["status"] == "RUNNING", 60, "job2 runs")
            killed_at = time.time()
            first.proc.send_signal(signal.SIGKILL)
            first.proc.wait(30)
            _wait(lambda: _holder_pid(factory) == second.proc.pid, 60, "the second server takes the lock over")
            took_over = time.time() - killed_at
            assert took_over < 60
            assert "took the lock" in second.log_path.read_text()
            for jid in (job, job2):
                status = _wait(
                    lambda jid=jid: (
                        (s := httpx.get(f"{second.url}/v1/jobs/{jid}").json()["status"])
                        in ("SUCCEEDED", "FAILED", "CANCELLED")
                        and s
                    ),
                    120,
                    f"job {jid} ends",
                )
                assert status == "SUCCEEDED", httpx.get(f"{second.url}/v1/jobs/{jid}/logs").text
            with factory() as s:
                assert all(c.status == "SUCCEEDED" for c in s.query(Chunk).filter(Chunk.job_id.in_([job, job2])))
    if engine is not None:
        engine.dispose()
