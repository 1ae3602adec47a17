"""Leases, attempts and the single-dispatcher lock against the record (no Ray), chunk writers run twice, and
artefact durability: a stale attempt's result is refused, a lease is committed before its task is submitted, a
second dispatcher idles while the first holds the lock and takes over once it expires, an orphaned chunk is
retried when its lease runs out, the assemble chunk can run again after a run that was never committed, and
`?verify=true` recomputes an artefact's sha256."""

from __future__ import annotations

import hashlib
import os
import time

import pytest
from fastapi.testclient import TestClient
from service_helpers import AUTH, settings_for

from service.api.app import create_app
from service.db import repo
from service.db.models import Chunk, ChunkStatus, JobStatus
from service.jobs.dispatcher import Dispatcher

# every test runs on SQLite and on PostgreSQL (skipped where PostgreSQL is not installed)
pytestmark = pytest.mark.usefixtures("db_backend")

GEN = {"kind": "generate", "dataset": "pointmaze-medium-stitch-v0", "episodes": 4, "seed": 0, "chunk_episodes": 2}


@pytest.fixture
def client(tmp_path):
    with TestClient(create_app(settings_for(tmp_path, dispatcher_lock_seconds=1.0, lease_seconds=0.3))) as c:
        yield c


def _dispatcher(client) -> Dispatcher:
    return Dispatcher(client.app.state.settings, client.app.state.session_factory)


def _started_job(client) -> tuple[str, list[int]]:
    job = client.post("/v1/jobs", json={"spec": GEN}, headers=AUTH).json()["id"]
    _dispatcher(client)._start_pending_jobs()
    with client.app.state.session_factory() as s:
        return job, [c.id for c in repo.chunks_of(s, job)]


def test_only_the_current_attempt_completes_a_chunk(client):
    _, (chunk, *_) = _started_job(client)
    with client.app.state.session_factory.begin() as s:
        assert repo.lease_chunk(s, chunk, 60)
        assert repo.fail_chunk(s, chunk, "lease expired", 3, attempt=1) == ChunkStatus.PENDING
        assert repo.lease_chunk(s, chunk, 60)  # attempt 2
    with client.app.state.session_factory.begin() as s:
        assert not repo.finish_chunk(s, chunk, {"files": []}, attempt=1)  # the stale attempt reports late
        assert repo.fail_chunk(s, chunk, "late error of attempt 1", 3, attempt=1) == ChunkStatus.RUNNING
        assert repo.finish_chunk(s, chunk, {"files": [], "from": 2}, attempt=2)
    with client.app.state.session_factory() as s:
        row = s.get(Chunk, chunk)
        assert row.status == ChunkStatus.SUCCEEDED and row.result == {"files": [], "from": 2} and row.attempts == 2


def test_a_lease_is_committed_before_its_task_is_submitted(client, monkeypatch):
    job, _ = _started_job(client)
    disp = _dispatcher(client)
    seen = []

    def submit(task, kwargs, cpus, *args, **kw):
        with client.app.state.session_factory() as s:  # another connection sees only committed rows
            seen.append([(c.status, c.attempts) for c in repo.chunks_of(s, job)])
        return object()

    monkeypatch.setattr("service.jobs.dispatcher.submit", submit)
    monkeypatch.setattr(disp, "cluster_resources", lambda: (1.0, 1.0, 0.0))
    disp._submit_pending_chunks()
    assert len(seen) == 2  # 1 CPU, 0.5 per chunk
    assert seen[0][0] == (ChunkStatus.RUNNING, 1) and seen[1][:2] == [(ChunkStatus.RUNNING, 1)] * 2
    assert set(disp.inflight_attempt.values()) == {1}


@pytest.mark.parametrize("device", ["cuda", "cpu"])
def test_a_gpu_task_waits_pending_for_its_gpu_share(tmp_path, monkeypatch, device):
    """On a CUDA service a GPU task is admitted only while its share of the cluster's GPUs is free (a CPU task
    behind it still runs); on a CPU service no task asks for a GPU."""
    monkeypatch.setenv("SCOTS_DEVICE", device)
    with TestClient(create_app(settings_for(tmp_path, task_gpus=0.75))) as client:
        job = client.post("/v1/jobs", json={"spec": {**GEN, "episodes": 6}}, headers=AUTH).json()["id"]
        disp = _dispatcher(client)
        disp._start_pending_jobs()
        with client.app.state.session_factory.begin() as s:
            chunks = repo.chunks_of(s, job)
            for c in chunks[:2]:  # two chunks that train (a GPU task), then the CPU-only generate chunks
                c.payload = {**c.payload, "task": "agent_train"}
            ids = [c.id for c in chunks]
        asked: list[tuple[str, float]] = []

        def submit(task, kwargs, cpus, num_gpus=None, **kw):
            asked.append((task, num_gpus))
            return object()

        monkeypatch.setattr("service.jobs.dispatcher.submit", submit)
        monkeypatch.setattr(disp, "cluster_resources", lambda: (4.0, 4.0, 1.0))
        disp._submit_pending_chunks()
        status = lambda: [c["status"] for c in client.get(f"/v1/jobs/{job}/chunks").json()]  # noqa: E731
        cpu_only = len(ids) - 2
        if device == "cpu":
            assert status() == ["RUNNING"] * len(ids) and disp.inflight_gpus == {}
            return
        # 0.25 of the GPU left: the second trainer waits, the generate chunks behind it run
        assert status() == ["RUNNING", "PENDING", *["RUNNING"] * cpu_only]
        assert disp.inflight_gpus == {ids[0]: 0.75}
        assert [t for t, _ in asked] == ["agent_train", *["generate_chunk"] * cpu_only]
        disp._forget(ids[0])  # the first trainer's task ended: its share is free again
        disp._submit_pending_chunks()
        assert status()[1] == "RUNNING" and disp.inflight_gpus == {ids[1]: 0.75}
        assert asked[-1] == ("agent_train", 0.75)


def test_an_orphaned_chunk_is_retried_when_its_lease_runs_out(client):
    _, (chunk, *_) = _started_job(client)
    disp = _dispatcher(client)
    with client.app.state.session_factory.begin() as s:
        repo.lease_chunk(s, chunk, 0.3)  # leased by a dispatcher that died before anyone heard from its task
    disp._expire_leases()
    with client.app.state.session_factory() as s:
        assert s.get(Chunk, chunk).status == ChunkStatus.RUNNING  # its lease still runs
    time.sleep(0.4)
    disp._expire_leases()
    with client.app.state.session_factory() as s:
        row = s.get(Chunk, chunk)
        assert row.status == ChunkStatus.PENDING and "expired" in row.error


def test_a_second_dispatcher_waits_for_the_lock_and_takes_over_when_it_expires(client):
    first, second = _dispatcher(client), _dispatcher(client)
    assert first.hold_lock() and not second.hold_lock()
    job = client.post("/v1/jobs", json={"spec": GEN}, headers=AUTH).json()["id"]
    second.tick()  # holds no lock: does nothing
    assert client.get(f"/v1/jobs/{job}").json()["status"] == "PENDING"
    first._start_pending_jobs()
    with client.app.state.session_factory.begin() as s:
        chunk = repo.chunks_of(s, job)[0].id
        repo.lease_chunk(s, chunk, 600)  # the first dispatcher's task, which dies with it
    assert first.hold_lock()  # renewed
    time.sleep(0.5)
    assert not second.hold_lock()  # 0.5 s after the renewal: still held
    time.sleep(0.7)  # the first stops renewing: its 1 s lock expires
    assert second.hold_lock()
    with client.app.state.session_factory() as s:
        assert s.get(Chunk, chunk).status == ChunkStatus.PENDING  # requeued by the new holder
        assert repo.lock_holder(s, "dispatcher").owner == second.owner
    assert not first.hold_lock() and not first.has_lock
    second.stop()  # a clean stop releases the lock at once
    assert first.hold_lock()


def test_assemble_can_run_again_after_a_run_that_was_not_committed(tmp_path):
    """A killed or duplicated assemble chunk: the retry finds its inputs and writes the same bytes."""
    from scots_core.generate import default_generate_config
    from workers import tasks

    cfg = default_generate_config(GEN["dataset"], episodes=2, seed=1, episode_length=30).model_dump(mode="json")
    parts = tmp_path / "job" / "parts"
    train = tasks.generate_chunk(cfg, "train", 0, 2, str(parts / "train-0.npz"))["files"][0]["path"]
    val = tasks.generate_chunk(cfg, "val", 0, 1, str(parts / "val-0.npz"))["files"][0]["path"]
    out = tmp_path / "job" / "out"
    first = tasks.generate_assemble(cfg, [train], [val], str(out))
    second = tasks.generate_assemble(cfg, [train], [val], str(out))
    assert [f["sha256"] for f in first["files"]] == [f["sha256"] for f in second["files"]]
    assert os.path.exists(train) and os.path.exists(val)
    assert sorted(p.name for p in out.iterdir()) == [
        "pointmaze-medium-stitch-v0-val.npz",
        "pointmaze-medium-stitch-v0.npz",
    ]


def test_verify_recomputes_an_artifacts_sha256(client, stitch_small, tmp_path, monkeypatch):
    from scots_core.datasets import save_npz

    synced = []
    real = os.fsync
    monkeypatch.setattr(os, "fsync", lambda fd: synced.append(fd) or real(fd))
    data = save_npz(tmp_path / "pointmaze-medium-stitch-v0.npz", stitch_small[1]).read_bytes()
    synced.clear()
    art = client.post("/v1/datasets", files={"file": ("pointmaze-medium-stitch-v0.npz", data)}, headers=AUTH).json()
    assert len(synced) >= 2  # the file and its folder, before its row was committed
    assert art["sha256"] == hashlib.sha256(data).hexdigest()
    assert client.get(f"/v1/artifacts/{art['id']}").json()["verified"] is None
    assert client.get(f"/v1/artifacts/{art['id']}", params={"verify": "true"}).json()["verified"] is True
    path = client.app.state.settings.data_dir / "uploads" / art["id"] / "pointmaze-medium-stitch-v0.npz"
    path.write_bytes(data[:-1] + bytes([data[-1] ^ 1]))  # a flipped bit on the disk
    assert client.get(f"/v1/artifacts/{art['id']}", params={"verify": "true"}).json()["verified"] is False


def test_a_job_succeeds_before_its_parts_are_removed(client, monkeypatch):
    """The dispatcher removes a job's parts after its SUCCEEDED commit, never inside the chunk."""
    from service.jobs import plans

    job, _ = _started_job(client)
    disp = _dispatcher(client)
    parts = plans.job_dir(disp.data_dir, job) / "parts"
    parts.mkdir(parents=True)
    (parts / "train-0.npz").write_bytes(b"x")
    with client.app.state.session_factory.begin() as s:
        for c in repo.chunks_of(s, job):
            c.status = ChunkStatus.SUCCEEDED
    statuses = []

    def finish(s, j, data_dir, results):
        statuses.append(parts.exists())
        return {}

    monkeypatch.setattr(plans, "next_stage", lambda *a: None)
    monkeypatch.setattr(plans, "finish", finish)
    disp._advance_jobs()
    assert statuses == [True] and not parts.exists()
    assert client.get(f"/v1/jobs/{job}").json()["status"] == JobStatus.SUCCEEDED
