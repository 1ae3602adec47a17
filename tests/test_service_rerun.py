"""Every chunk kind under the faults of issue 16, through the real dispatcher and Ray workers, on a smoke-sized
chain (generate -> augment -> train -> evaluate): stopped between its write and its commit (the fault-injection
hook of workers.tasks, deterministic, on every chunk's first attempt; one of them kills its worker process),
and run three times (back to back, then twice overlapping). Each time every job succeeds and the artefacts'
sha256 equal a clean run's; a slow chunk outlives many lease periods on heartbeats alone."""

from __future__ import annotations

import pytest
import ray
from fastapi.testclient import TestClient
from service_helpers import AUTH, settings_for, wait_for

from service.api.app import create_app
from service.db import repo
from workers.tasks import TASKS

pytestmark = pytest.mark.usefixtures("ray_session")

GEN = {"kind": "generate", "dataset": "pointmaze-medium-stitch-v0", "episodes": 8, "seed": 5, "chunk_episodes": 4}
AUG = {"kind": "augment", "profile": "smoke", "seed": 1, "overrides": {"stitch": {"chunk_trajectories": 3}}}
TRAIN = {"kind": "train", "agent": "gciql", "profile": "smoke", "seed": 0}
EVAL = {"kind": "evaluate", "episodes": 1, "tasks": [1, 2], "max_steps": 30, "chunk_episodes": 1}
# files whose bytes name the run (absolute input paths, job ids in a plot title, training seconds)
RUN_SPECIFIC = {"manifest", "checkpoint-file"}


def _run(client, spec: dict) -> dict:
    job = client.post("/v1/jobs", json={"spec": spec}, headers=AUTH).json()
    done = wait_for(client, job["id"], timeout=300)
    assert done["status"] == "SUCCEEDED", (spec["kind"], done["message"])
    return done


def _chain(client) -> dict[str, str]:
    """Run the chain; (kind/artefact name) -> sha256 of every artefact whose bytes depend only on the specs."""
    gen = _run(client, GEN)
    aug = _run(client, {**AUG, "dataset_id": gen["result"]["dataset_id"]})
    train = _run(client, {**TRAIN, "dataset_ids": [aug["result"]["dataset_id"]]})
    ev = _run(client, {**EVAL, "checkpoint_id": train["result"]["checkpoint_id"]})
    shas = {}
    for job in (gen, aug, train, ev):
        for art in client.get("/v1/artifacts", params={"job_id": job["id"]}).json():
            if art["kind"] in RUN_SPECIFIC or (job is ev and art["kind"] == "plot"):
                continue
            checked = client.get(f"/v1/artifacts/{art['id']}", params={"verify": "true"}).json()
            assert checked["verified"] is True, art["name"]
            shas[f"{job['kind']}/{art['name']}"] = art["sha256"]
    return shas


@pytest.fixture(scope="module")
def clean(tmp_path_factory) -> dict[str, str]:
    with TestClient(create_app(settings_for(tmp_path_factory.mktemp("clean"), start_dispatcher=True))) as c:
        return _chain(c)


def _attempts(client) -> dict[str, list[int]]:
    out: dict[str, list[int]] = {}
    with client.app.state.session_factory() as s:
        for job in repo.list_jobs(s, limit=100)[0]:
            for ch in repo.chunks_of(s, job.id):
                out.setdefault(ch.payload["task"], []).append(ch.attempts)
    return out


def test_every_chunk_kind_stopped_between_its_write_and_its_commit(tmp_path, clean):
    faults = ",".join(f"{t}:{'kill_after_write' if t == 'generate_assemble' else 'after_write'}" for t in TASKS)
    with TestClient(create_app(settings_for(tmp_path, start_dispatcher=True, fault_inject=faults))) as c:
        assert _chain(c) == clean
        attempts = _attempts(c)
    assert set(attempts) == set(TASKS)
    assert all(a == 2 for runs in attempts.values() for a in runs), attempts  # each failed once, then succeeded


def test_every_chunk_kind_run_back_to_back_and_overlapping(tmp_path, clean, monkeypatch):
    from workers import ray_tasks

    def second(first: dict, second: dict) -> dict:
        """Ready once both overlapping runs ended (a failed one fails it); the record gets the second's result.
        Defined here so that Ray ships it by value (the test module is not importable on its workers)."""
        return second

    both = ray.remote(num_cpus=0)(second)

    def three_runs(task, kwargs, cpus, *args, **kw):
        ray.get(ray_tasks.submit(task, kwargs, cpus, *args, **kw))  # a run that finished, never committed
        overlapping = [ray_tasks.submit(task, kwargs, cpus, *args, **kw) for _ in range(2)]  # at the same time
        return both.remote(*overlapping)

    monkeypatch.setattr("service.jobs.dispatcher.submit", three_runs)
    with TestClient(create_app(settings_for(tmp_path, start_dispatcher=True))) as c:
        assert _chain(c) == clean
        assert all(a == 1 for runs in _attempts(c).values() for a in runs)  # no run of any chunk failed


def test_a_chunk_slower_than_its_lease_lives_on_heartbeats(tmp_path):
    spec = {**GEN, "episodes": 160, "chunk_episodes": 160, "seed": 8}  # ~3 s: ten leases of 0.3 s
    with TestClient(create_app(settings_for(tmp_path, start_dispatcher=True, lease_seconds=0.3))) as c:
        done = _run(c, spec)
        chunks = c.get(f"/v1/jobs/{done['id']}/chunks").json()
    slow = next(ch for ch in chunks if ch["stage"] == "episodes" and ch["index"] == 0)
    assert slow["attempts"] == 1 and slow["seconds"] > 3 * 0.3, slow  # lived through its lease three times
