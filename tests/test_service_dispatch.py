"""Dispatcher + Ray workers end to end on smoke-sized jobs, and the fault cases: a worker killed mid-chunk,
a server restarted mid-job, cancel while pending and running, sweeps."""

from __future__ import annotations

import hashlib
import os
import signal
import time

import pytest
from fastapi.testclient import TestClient
from service_helpers import AUTH, settings_for, wait_for

from scots_core.augment import augment
from scots_core.config import augment_spec
from scots_core.generate import default_generate_config, generate_dataset
from scots_core.metrics import MetricsConfig
from service.api.app import create_app
from service.db import repo
from service.db.models import ChunkStatus
from service.jobs.dispatcher import Dispatcher

pytestmark = pytest.mark.usefixtures("ray_session")

GEN = {"kind": "generate", "dataset": "pointmaze-medium-stitch-v0", "episodes": 12, "seed": 2, "chunk_episodes": 4}


def sha(path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


@pytest.fixture
def served(tmp_path):
    with TestClient(create_app(settings_for(tmp_path, start_dispatcher=True))) as c:
        yield c


def artifact_path(client, art_id):
    data_dir = client.app.state.settings.data_dir.resolve()
    with client.app.state.session_factory() as s:
        from service.db.models import Artifact

        return data_dir / s.get(Artifact, art_id).path


def test_generate_then_augment_jobs_match_the_local_run(served, tmp_path):
    job = served.post("/v1/jobs", json={"spec": GEN}, headers=AUTH).json()
    done = wait_for(served, job["id"])
    assert done["status"] == "SUCCEEDED", done["message"]
    assert done["progress"]["episodes"]["succeeded"] == 4  # 3 train chunks of 4 + 1 val chunk
    train = artifact_path(served, done["result"]["dataset_id"])
    local_train, _ = generate_dataset(
        default_generate_config(GEN["dataset"], episodes=12, seed=2), tmp_path / "local", chunk_episodes=12
    )
    assert sha(train) == sha(local_train)  # chunked on Ray workers == one local pass, byte for byte

    spec = {
        "kind": "augment",
        "dataset_id": done["result"]["dataset_id"],
        "profile": "smoke",
        "seed": 3,
        "overrides": {"stitch": {"chunk_trajectories": 3}},
        "replay_samples": 200,
    }
    aug = served.post("/v1/jobs", json={"spec": spec}, headers=AUTH).json()
    finished = wait_for(served, aug["id"])
    assert finished["status"] == "SUCCEEDED", finished["message"]
    assert finished["progress"]["stitch"]["total"] == 3  # 6 train + 2 val trajectories in chunks of 3
    out = artifact_path(served, finished["result"]["dataset_id"])
    local = augment(
        local_train,
        tmp_path / "local-aug",
        augment_spec("smoke", 3, {"stitch": {"chunk_trajectories": 3}}, dataset=GEN["dataset"]),
        metrics_cfg=MetricsConfig(replay_samples=200),
    )
    assert sha(out) == sha(local.train_path)
    arts = served.get("/v1/artifacts", params={"job_id": aug["id"]}).json()
    assert {a["kind"] for a in arts} == {"dataset", "dataset-val", "plot", "manifest", "checkpoint"}
    table = served.get(
        "/v1/results/table", params={"metric": "data/coverage", "group_by": "augment.seed", "kind": "augment"}
    ).json()
    assert table[0]["augment.seed"] == 3 and table[0]["n"] == 1
    logs = served.get(f"/v1/jobs/{aug['id']}/logs").json()["lines"]
    assert any("finalize[0] done" in ln["message"] for ln in logs)


def test_antmaze_generate_job_matches_the_local_run(served, tmp_path):
    spec = {"kind": "generate", "dataset": "antmaze-medium-stitch-v0", "episodes": 3, "episode_length": 40}
    job = served.post("/v1/jobs", json={"spec": {**spec, "chunk_episodes": 2}}, headers=AUTH).json()
    done = wait_for(served, job["id"])
    assert done["status"] == "SUCCEEDED", done["message"]
    assert done["spec"]["generate"]["expert_sha256"]  # the shipped expert, recorded in the job's spec
    local, _ = generate_dataset(
        default_generate_config(spec["dataset"], episodes=3, episode_length=40), tmp_path / "l", chunk_episodes=3
    )
    assert sha(artifact_path(served, done["result"]["dataset_id"])) == sha(local)
    bad = served.post("/v1/jobs", json={"spec": {**spec, "dataset": "antmaze-giant-explore-v0"}}, headers=AUTH)
    assert bad.status_code == 422 and "antmaze-giant-explore" in bad.text
    sneaky = served.post("/v1/jobs", json={"spec": {**spec, "expert": "/etc/passwd"}}, headers=AUTH)
    assert sneaky.status_code == 422 and "expert" in sneaky.text  # no client path reaches the file system


def _parent_pid(pid: int) -> int:
    with open(f"/proc/{pid}/stat") as fh:  # "pid (comm) state ppid ...": comm may hold spaces
        return int(fh.read().rsplit(")", 1)[1].split()[1])


def _descends_from_this_process(pid: int) -> bool:
    """Whether `pid` is in this test process's tree (its local Ray's workers are), not another test run's."""
    me = os.getpid()
    try:
        while pid > 1:
            pid = _parent_pid(pid)
            if pid == me:
                return True
    except (OSError, ValueError, IndexError):
        return False
    return False


def _kill_a_running_task(timeout=60.0) -> int:
    t0 = time.time()
    while time.time() - t0 < timeout:
        for entry in os.scandir("/proc"):
            if not entry.name.isdigit():
                continue
            try:
                with open(f"/proc/{entry.name}/cmdline", "rb") as fh:
                    cmd = fh.read().replace(b"\0", b" ").decode(errors="replace")
            except OSError:
                continue
            # a Ray worker of this process's cluster while it executes a chunk
            if cmd.startswith("ray::run_task") and _descends_from_this_process(int(entry.name)):
                os.kill(int(entry.name), signal.SIGKILL)
                return int(entry.name)
        time.sleep(0.05)
    raise AssertionError("no running task to kill")


def test_worker_killed_mid_chunk_is_retried_with_the_same_bytes(served, tmp_path):
    spec = {**GEN, "seed": 9, "episodes": 8, "chunk_episodes": 8}
    job = served.post("/v1/jobs", json={"spec": spec}, headers=AUTH).json()
    _kill_a_running_task()
    done = wait_for(served, job["id"])
    assert done["status"] == "SUCCEEDED", done["message"]
    with served.app.state.session_factory() as s:
        attempts = [c.attempts for c in repo.chunks_of(s, job["id"], "episodes")]
    assert max(attempts) >= 2
    local, _ = generate_dataset(default_generate_config(GEN["dataset"], episodes=8, seed=9), tmp_path / "l")
    assert sha(artifact_path(served, done["result"]["dataset_id"])) == sha(local)
    logs = " ".join(ln["message"] for ln in served.get(f"/v1/jobs/{job['id']}/logs").json()["lines"])
    assert "will retry" in logs


def test_server_restart_mid_job_resumes_without_duplicate_chunks(tmp_path):
    settings = settings_for(tmp_path)
    spec = {**GEN, "seed": 4, "episodes": 16, "chunk_episodes": 4}
    with TestClient(create_app(settings)) as c:
        job = c.post("/v1/jobs", json={"spec": spec}, headers=AUTH).json()
        first = Dispatcher(settings, c.app.state.session_factory)
        first.start()
        wait_for(c, job["id"], states=("RUNNING",))
        deadline = time.time() + 60
        while time.time() < deadline:
            with c.app.state.session_factory() as s:
                statuses = [ch.status for ch in repo.chunks_of(s, job["id"])]
            if ChunkStatus.RUNNING in statuses:
                break
            time.sleep(0.05)
        first.stop()  # the server dies: its in-flight tasks are gone
        second = Dispatcher(settings, c.app.state.session_factory)
        second.start()  # a new server: reconciles the RUNNING chunks
        try:
            done = wait_for(c, job["id"])
        finally:
            second.stop()
        assert done["status"] == "SUCCEEDED", done["message"]
        with c.app.state.session_factory() as s:
            chunks = repo.chunks_of(s, job["id"])
        keys = [(ch.stage, ch.chunk_index) for ch in chunks]
        assert len(keys) == len(set(keys)) and len([k for k in keys if k[0] == "episodes"]) == 5
        assert all(ch.status == ChunkStatus.SUCCEEDED for ch in chunks)
        local, _ = generate_dataset(default_generate_config(GEN["dataset"], episodes=16, seed=4), tmp_path / "l")
        assert sha(artifact_path(c, done["result"]["dataset_id"])) == sha(local)


def test_cancel_while_running(served):
    spec = {**GEN, "seed": 5, "episodes": 400, "chunk_episodes": 200}
    job = served.post("/v1/jobs", json={"spec": spec}, headers=AUTH).json()
    wait_for(served, job["id"], states=("RUNNING",))
    time.sleep(0.5)
    served.post(f"/v1/jobs/{job['id']}/cancel", headers=AUTH)
    done = wait_for(served, job["id"], timeout=30)
    assert done["status"] == "CANCELLED"
    time.sleep(0.5)
    assert served.get(f"/v1/jobs/{job['id']}").json()["status"] == "CANCELLED"  # stays terminal


def test_sweep_over_seeds_expands_and_finishes(served):
    sweep = {
        "kind": "sweep",
        "base": {**GEN, "episodes": 2, "chunk_episodes": 2},
        "grid": {"episode_length": [30, 40]},
        "seeds": [0, 1],
    }
    job = served.post("/v1/jobs", json={"spec": sweep}, headers=AUTH).json()
    done = wait_for(served, job["id"])
    assert done["status"] == "SUCCEEDED", done["message"]
    assert len(done["children"]) == 4
    kids = served.get("/v1/jobs", params={"sweep": job["id"]}).json()["jobs"]
    assert {k["spec"]["generate"]["episode_length"] for k in kids} == {30, 40}
    assert {k["status"] for k in kids} == {"SUCCEEDED"}
    # resubmitting the sweep returns the same job; its children are not duplicated
    again = served.post("/v1/jobs", json={"spec": sweep}, headers=AUTH).json()
    assert again["id"] == job["id"] and len(served.get("/v1/jobs", params={"sweep": job["id"]}).json()["jobs"]) == 4


def test_chunks_wait_pending_until_the_cluster_has_their_cpus(tmp_path):
    """Chunks asking 2 CPUs each on a 2-CPU Ray run one at a time; the others stay PENDING in the record
    (their leases do not tick while they wait), and all finish on their first attempt."""
    settings = settings_for(tmp_path)
    spec = {**GEN, "seed": 6, "episodes": 8, "chunk_episodes": 2}
    with TestClient(create_app(settings)) as c:
        job = c.post("/v1/jobs", json={"spec": spec}, headers=AUTH).json()
        disp = Dispatcher(settings, c.app.state.session_factory)
        disp._start_pending_jobs()
        with c.app.state.session_factory.begin() as s:
            for ch in repo.chunks_of(s, job["id"]):
                ch.payload = {**ch.payload, "cpus": 2.0}
        seen = set()
        try:
            disp.start()
            deadline = time.time() + 240
            while time.time() < deadline:
                with c.app.state.session_factory() as s:
                    statuses = [ch.status for ch in repo.chunks_of(s, job["id"]) if ch.stage == "episodes"]
                seen.add((statuses.count(ChunkStatus.RUNNING), statuses.count(ChunkStatus.PENDING)))
                if all(st == ChunkStatus.SUCCEEDED for st in statuses):
                    break
                time.sleep(0.02)
            done = wait_for(c, job["id"])
        finally:
            disp.stop()
        assert done["status"] == "SUCCEEDED", done["message"]
        assert max(running for running, _ in seen) == 1
        assert any(running == 1 and pending >= 1 for running, pending in seen)
        with c.app.state.session_factory() as s:
            assert all(ch.attempts == 1 for ch in repo.chunks_of(s, job["id"]))
