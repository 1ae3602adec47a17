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


def seed_comparison(s) -> dict[str, str]:
    """Four evaluations of one agent (seeds 0, 1 under 10 and 50 episodes per task), each behind a train job with
    a loss curve 1 / (step + 1 + seed); overall success 0.3 + seed / 10, task t's (t + seed) / 10. Returns
    "cmp:EPISODES:SEED" -> evaluation job id."""
    from scots_core.evaluate import evaluation_plan
    from service.db import repo
    from service.db.models import JobStatus

    fps = {n: evaluation_plan(None, "pointmaze-medium-v0", 1000, 1000, episodes=n).fingerprint for n in (10, 50)}
    ids = {}
    for episodes, fp in fps.items():
        for seed in (0, 1):
            name = f"cmp:{episodes}:{seed}"
            train, _ = repo.create_job(s, "train", {"agent": "dash-cmp", "seed": seed}, name + ":t", name + ":t")
            repo.transition(s, train.id, [JobStatus.PENDING], JobStatus.SUCCEEDED, "seeded")
            repo.append_metrics(s, train.id, [("train/loss", step, 1.0 / (step + 1 + seed)) for step in range(5)])
            ck = repo.add_artifact(s, train.id, "checkpoint", "agent.pt", f"{name}/agent.pt", "0" * 64, 1, {})
            spec = {"checkpoint_id": ck.id, "episodes": episodes, "seed": 1000 + seed}
            ev, _ = repo.create_job(s, "evaluate", spec, name, name)
            repo.transition(s, ev.id, [JobStatus.PENDING], JobStatus.SUCCEEDED, "seeded")
            params = {"agent": "dash-cmp", "seed": seed, "checkpoint_id": ck.id, "eval.episodes": episodes}
            fingerprint = {"eval.fingerprint": fp["hash"], "eval.fingerprint_fields": fp["fields"]}
            repo.write_params(s, ev.id, params | fingerprint)
            tasks = [(f"eval/task{t}/success", 0, (t + seed) / 10) for t in range(1, 6)]
            repo.append_metrics(s, ev.id, [("eval/success", 0, 0.3 + seed / 10), *tasks])
            ids[name] = ev.id
    return ids
