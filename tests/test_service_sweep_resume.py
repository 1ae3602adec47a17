"""A sweep resubmitted after one of its cells failed for real (a worker raising on its chunk) re-runs that cell
alone and reuses the others; the dry run before it says so and stores nothing; the results API scopes the
resubmitted sweep to its cells, reused ones included."""

from __future__ import annotations

import pytest
from fastapi.testclient import TestClient
from service_helpers import AUTH, settings_for, wait_for

from service.api.app import create_app
from service.db import repo
from service.db.models import Job
from service.jobs.dispatcher import Dispatcher

pytestmark = pytest.mark.usefixtures("ray_session")

BASE = {"kind": "generate", "dataset": "pointmaze-medium-stitch-v0", "episodes": 2, "seed": 0, "chunk_episodes": 2}
SWEEP = {"kind": "sweep", "base": BASE, "grid": {"episode_length": [30, 40]}, "seeds": [3, 4]}
FAILING = 2  # the cell (episode_length 40, seed 3); its sibling (40, seed 4) has the same size


def _jobs(client) -> int:
    with client.app.state.session_factory() as s:
        return len(repo.list_jobs(s, limit=500)[0])


def _chunks(client, job_id: str) -> list[tuple[str, int, int, str]]:
    with client.app.state.session_factory() as s:
        return [(c.stage, c.chunk_index, c.attempts, c.status) for c in repo.chunks_of(s, job_id)]


def test_a_resubmitted_sweep_reruns_only_the_cell_that_failed(tmp_path):
    settings = settings_for(tmp_path, max_attempts=1)
    with TestClient(create_app(settings)) as c:
        factory = c.app.state.session_factory
        disp = Dispatcher(settings, factory)
        first = c.post("/v1/jobs", json={"spec": SWEEP}, headers=AUTH).json()
        disp._start_pending_jobs()  # the sweep's 4 cells, each a new child
        kids = c.get(f"/v1/jobs/{first['id']}").json()["children"]
        assert len(kids) == 4 and c.get(f"/v1/jobs/{first['id']}").json()["reused"] == []
        disp._start_pending_jobs()  # the children plan their first stage
        with factory.begin() as s:  # one cell's chunks name a dataset no env answers: its worker raises
            for ch in repo.chunks_of(s, kids[FAILING]):
                kw = ch.payload["kwargs"]
                kw = {**kw, "cfg": {**kw["cfg"], "dataset": "pointmaze-nowhere-stitch-v0"}}
                ch.payload = {**ch.payload, "kwargs": kw}
        disp.start()
        try:
            done = wait_for(c, first["id"])
            assert done["status"] == "FAILED" and done["message"] == "1 of 4 children did not succeed"
            assert done["result"]["failed"] == [kids[FAILING]]
            assert c.get(f"/v1/jobs/{kids[FAILING]}").json()["status"] == "FAILED"
            before = {k: _chunks(c, k) for k in kids}

            n_jobs = _jobs(c)
            r = c.post("/v1/jobs", params={"dry_run": "true"}, json={"spec": SWEEP}, headers=AUTH)
            assert r.status_code == 200, r.text
            dry = r.json()
            assert _jobs(c) == n_jobs  # stored nothing
            assert [cell["action"] for cell in dry["cells"]] == ["reuse", "reuse", "run", "reuse"]
            assert [cell["job_id"] for cell in dry["cells"]] == [kids[0], kids[1], None, kids[3]]
            assert dry["cells"][FAILING]["point"] == {"episode_length": 40, "seed": 3}
            assert (dry["reuse"], dry["run"]) == (3, 1)
            # the estimate: the measured chunk time of the succeeded sibling of the same size, at its CPUs
            assert dry["cells"][FAILING]["estimate_from_jobs"] == 1
            with factory() as s:
                chunks = repo.chunks_of(s, kids[3])
                took = [c.result.get("seconds") or (c.finished_at - c.started_at).total_seconds() for c in chunks]
                sibling = [
                    t * (c.payload.get("cpus") or settings.task_cpus) / 3600 for t, c in zip(took, chunks, strict=True)
                ]
            assert len(sibling) >= 2 and all(h > 0 for h in sibling)  # its episodes chunk and its merge
            assert dry["estimate_core_hours"] == pytest.approx(sum(sibling))
            assert dry["estimate_note"] == ""

            again = c.post("/v1/jobs", json={"spec": SWEEP}, headers=AUTH)
            assert again.status_code == 201 and again.json()["id"] != first["id"]
            second = wait_for(c, again.json()["id"])
        finally:
            disp.stop()
        assert second["status"] == "SUCCEEDED", second["message"]
        new = second["children"]
        assert [new[i] for i in (0, 1, 3)] == [kids[i] for i in (0, 1, 3)] and new[FAILING] != kids[FAILING]
        assert second["reused"] == [kids[0], kids[1], kids[3]] == second["result"]["reused"]
        assert {k: _chunks(c, k) for k in (kids[0], kids[1], kids[3])} == {
            k: before[k] for k in (kids[0], kids[1], kids[3])
        }  # reused cells ran nothing more
        rerun = c.get(f"/v1/jobs/{new[FAILING]}").json()
        assert rerun["status"] == "SUCCEEDED" and rerun["parent_id"] == second["id"]
        assert rerun["spec"] == c.get(f"/v1/jobs/{kids[FAILING]}").json()["spec"]
        listed = c.get("/v1/jobs", params={"sweep": second["id"], "limit": 10}).json()["jobs"]
        assert sorted(j["id"] for j in listed) == sorted(new)
        # the results API scopes a sweep to its cells, the reused ones included
        runs = c.get("/v1/results", params={"kind": "generate", "filter": f"sweep={second['id']}"}).json()["runs"]
        assert sorted(r["id"] for r in runs) == sorted(new)
        runs = c.get("/v1/results", params={"kind": "generate", "filter": f"sweep={first['id']}"}).json()["runs"]
        assert sorted(r["id"] for r in runs) == sorted(kids[i] for i in (0, 1, 3))
        with factory() as s:
            assert s.get(Job, kids[FAILING]).status == "FAILED"  # the failed attempt stays as it ended


def test_a_dry_run_of_a_new_spec_says_it_has_no_estimate_and_refuses_bad_input(tmp_path):
    with TestClient(create_app(settings_for(tmp_path))) as c:
        r = c.post("/v1/jobs", params={"dry_run": "true"}, json={"spec": {**BASE, "seed": 9}}, headers=AUTH)
        assert r.status_code == 200
        dry = r.json()
        assert [cell["action"] for cell in dry["cells"]] == ["run"] and dry["estimate_core_hours"] is None
        assert dry["estimate_note"] == "no earlier job of the same kind and size for every cell to run"
        bad = {**SWEEP, "grid": {"episodes": [2, 0]}}
        r = c.post("/v1/jobs", params={"dry_run": "true"}, json={"spec": bad}, headers=AUTH)
        assert r.status_code == 422 and "spec.grid" in r.json()["detail"] and "episodes" in r.json()["detail"]
        assert _jobs(c) == 0
