"""The dispatcher against a bad or racing record, without Ray: one bad job fails alone, and a cancelled parent
leaves no child running (its PENDING descendants are cancelled at once, late ones never start)."""

from __future__ import annotations

import pytest
from fastapi.testclient import TestClient
from service_helpers import AUTH, settings_for

from service.api.app import create_app
from service.db import repo
from service.db.models import JobStatus
from service.jobs.dispatcher import Dispatcher
from service.jobs.schemas import SweepJob

# every test runs on SQLite and on PostgreSQL (skipped where PostgreSQL is not installed)
pytestmark = pytest.mark.usefixtures("db_backend")

GEN = {"kind": "generate", "dataset": "pointmaze-medium-stitch-v0", "episodes": 4, "seed": 0}


@pytest.fixture
def client(tmp_path):
    with TestClient(create_app(settings_for(tmp_path))) as c:
        yield c


@pytest.fixture
def disp(client):
    return Dispatcher(client.app.state.settings, client.app.state.session_factory)


def _status(client, job_id: str) -> str:
    return client.get(f"/v1/jobs/{job_id}").json()["status"]


def _insert(client, kind: str, spec: dict, key: str, parent_id: str | None = None) -> str:
    """A job straight into the record, as an older server or a racing dispatcher pass may have left it."""
    with client.app.state.session_factory.begin() as s:
        return repo.create_job(s, kind, spec, f"hash-{key}", key, parent_id)[0].id


def test_a_bad_sweep_in_the_record_fails_alone_and_the_other_jobs_start(client, disp):
    bad = {"kind": "sweep", "base": GEN, "grid": {"episodes": [4, 0]}, "seeds": [0]}  # child 2 is invalid
    sweep_id = _insert(client, "sweep", bad, "old-sweep")
    job = client.post("/v1/jobs", json={"spec": GEN}, headers=AUTH).json()
    disp._start_pending_jobs()  # must not raise
    sweep = client.get(f"/v1/jobs/{sweep_id}").json()
    assert sweep["status"] == "FAILED" and "episodes" in sweep["message"] and "spec.grid" in sweep["message"]
    assert sweep["children"] == []  # the first, valid child was rolled back with the sweep's expansion
    assert _status(client, job["id"]) == "RUNNING"
    progress = client.get(f"/v1/jobs/{job['id']}").json()["progress"]["episodes"]
    assert progress["pending"] == progress["total"] > 0


def test_an_error_advancing_one_job_fails_it_and_the_others_advance(client, disp, monkeypatch):
    sweeps = []
    for name in ("a", "b"):
        sweep_id = _insert(client, "sweep", {"kind": "sweep"}, name)
        child = _insert(client, "generate", {}, f"{name}/0", parent_id=sweep_id)
        with client.app.state.session_factory.begin() as s:
            repo.transition(s, sweep_id, [JobStatus.PENDING], JobStatus.RUNNING)
            repo.transition(s, child, [JobStatus.PENDING], JobStatus.SUCCEEDED)
        sweeps.append(sweep_id)
    real = disp._advance_sweep

    def advance(s, job):
        if job.id == sweeps[0]:
            raise RuntimeError("boom")
        real(s, job)

    monkeypatch.setattr(disp, "_advance_sweep", advance)
    disp._advance_jobs()  # must not raise
    first = client.get(f"/v1/jobs/{sweeps[0]}").json()
    assert first["status"] == "FAILED" and first["message"] == "could not advance: RuntimeError: boom"
    assert _status(client, sweeps[1]) == "SUCCEEDED"


def test_cancelling_a_pending_parent_cancels_every_descendant(client, disp):
    sweep = client.post("/v1/jobs", json={"spec": {"kind": "sweep", "base": GEN}}, headers=AUTH).json()["id"]
    pipe = _insert(client, "pipeline", {}, "pipe", parent_id=sweep)  # children a racing expansion created
    grandchild = _insert(client, "generate", {}, "pipe/generate", parent_id=pipe)
    running = _insert(client, "generate", {}, "run", parent_id=sweep)
    with client.app.state.session_factory.begin() as s:
        repo.transition(s, running, [JobStatus.PENDING], JobStatus.RUNNING)
    assert client.post(f"/v1/jobs/{sweep}/cancel", headers=AUTH).json()["status"] == "CANCELLED"
    assert [_status(client, j) for j in (pipe, grandchild, running)] == ["CANCELLED", "CANCELLED", "RUNNING"]
    assert client.get(f"/v1/jobs/{grandchild}").json()["message"] == "cancelled with its pipeline"
    disp._handle_cancels()  # the dispatcher stops the running one
    assert _status(client, running) == "CANCELLED"


def test_children_created_after_their_parent_was_cancelled_never_start(client, disp):
    for kind, spec in (("sweep", {"kind": "sweep", "base": GEN}), ("pipeline", {**GEN, "kind": "pipeline"})):
        parent = client.post("/v1/jobs", json={"spec": spec}, headers=AUTH).json()["id"]
        client.post(f"/v1/jobs/{parent}/cancel", headers=AUTH)
        late = client.post("/v1/jobs", json={"spec": {**GEN, "seed": len(kind)}}, headers=AUTH).json()["id"]
        with client.app.state.session_factory.begin() as s:
            repo.get_job(s, late).parent_id = parent  # as a dispatcher pass that raced the cancel left it
        disp._handle_cancels()
        disp._start_pending_jobs()
        out = client.get(f"/v1/jobs/{late}").json()
        assert out["status"] == "CANCELLED" and out["progress"] == {}, (kind, out)
        assert out["message"] == f"cancelled with its {kind}"


def test_a_sweep_cancelled_while_the_dispatcher_expands_it_gets_no_children(client, disp, monkeypatch):
    """The cancel commits after the dispatcher read the sweep as PENDING and before it created children."""
    sweep = client.post(
        "/v1/jobs", json={"spec": {"kind": "sweep", "base": GEN, "seeds": [0, 1]}}, headers=AUTH
    ).json()["id"]
    real = SweepJob.model_validate

    def validate_then_cancel(obj, *args, **kwargs):
        with client.app.state.session_factory.begin() as s:
            repo.transition(s, sweep, [JobStatus.PENDING], JobStatus.CANCELLED, "cancelled before it started")
        return real(obj, *args, **kwargs)

    monkeypatch.setattr(SweepJob, "model_validate", validate_then_cancel)
    disp._start_pending_jobs()
    out = client.get(f"/v1/jobs/{sweep}").json()
    assert out["status"] == "CANCELLED" and out["children"] == []
