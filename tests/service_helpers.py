"""Helpers shared by the service tests."""

from __future__ import annotations

import time

from service.settings import Settings

TOKEN = "test-token"
AUTH = {"Authorization": f"Bearer {TOKEN}"}
# the database of the service under test: None = SQLite in the data dir; set by conftest's `db_backend`
DATABASE_URL: str | None = None


def settings_for(tmp_path, **kw) -> Settings:
    base = dict(data_dir=tmp_path / "data", token=TOKEN, poll_seconds=0.1, task_cpus=0.5, start_dispatcher=False)
    if DATABASE_URL is not None:
        base["database_url"] = DATABASE_URL
    base.update(kw)
    return Settings(**base)


def wait_for(client, job_id: str, timeout: float = 240.0, states=("SUCCEEDED", "FAILED", "CANCELLED")) -> dict:
    t0 = time.time()
    while time.time() - t0 < timeout:
        job = client.get(f"/v1/jobs/{job_id}").json()
        if job["status"] in states:
            return job
        time.sleep(0.2)
    raise AssertionError(f"job {job_id} still {job['status']} after {timeout} s: {job['message']}")
