"""API tests through TestClient on a freshly migrated temp database (no dispatcher: records only)."""

from __future__ import annotations

import copy
import hashlib
import io
from pathlib import Path

import numpy as np
import pytest
import yaml
from fastapi.testclient import TestClient
from service_helpers import AUTH, settings_for

from scots_core.datasets import save_npz
from service.api.app import create_app
from service.db import repo
from service.db.models import JobStatus
from service.jobs import results
from service.jobs.schemas import AugmentJob, TrainJob, spec_hash

# every test runs on SQLite and on PostgreSQL (skipped where PostgreSQL is not installed)
pytestmark = pytest.mark.usefixtures("db_backend")

GEN = {"spec": {"kind": "generate", "dataset": "pointmaze-medium-stitch-v0", "episodes": 4, "seed": 0}}


@pytest.fixture
def client(tmp_path):
    with TestClient(create_app(settings_for(tmp_path))) as c:
        yield c


def test_health_and_openapi(client):
    assert client.get("/v1/health").json()["status"] == "ok"
    paths = client.get("/openapi.json").json()["paths"]
    assert {"/v1/jobs", "/v1/jobs/{job_id}/cancel", "/v1/results/table", "/v1/datasets"} <= set(paths)


def test_mutations_need_the_token(client):
    assert client.post("/v1/jobs", json=GEN).status_code == 401
    assert client.post("/v1/jobs", json=GEN, headers={"Authorization": "Bearer nope"}).status_code == 401
    assert client.get("/v1/jobs").status_code == 200  # reads are open


def test_submit_is_idempotent_and_conflicts_on_a_different_body(client):
    a = client.post("/v1/jobs", json=GEN, headers=AUTH)
    assert a.status_code == 201 and a.json()["status"] == "PENDING"
    b = client.post("/v1/jobs", json=GEN, headers=AUTH)
    assert b.status_code == 200 and b.json()["id"] == a.json()["id"]
    other = {"spec": {**GEN["spec"], "seed": 1}}
    assert client.post("/v1/jobs", json=other, headers=AUTH).json()["id"] != a.json()["id"]  # new seed: new job
    keyed = {**AUTH, "Idempotency-Key": "mine"}
    assert client.post("/v1/jobs", json=GEN, headers=keyed).status_code == 201
    clash = client.post("/v1/jobs", json=other, headers=keyed)
    assert clash.status_code == 409 and "Idempotency-Key 'mine'" in clash.json()["detail"]
    spec = a.json()["spec"]["generate"]
    assert spec["episodes"] == 4 and spec["episode_length"] == 201 and spec["action_noise"] == 0.5  # resolved


def test_spec_hash_ignores_a_field_added_since_at_its_legacy_value():
    """A job submitted before `stitcher.input_fourier` existed (its resolved spec lacks the field) hashes as the
    same job today, for an augmentation and for HD's two levels; any other value, or another seed, is another job."""
    name = "pointmaze-medium-stitch-v0.npz"
    aug = AugmentJob(dataset_id="d").resolved(name)
    old = copy.deepcopy(aug)
    del old["augment"]["stitcher"]["input_fourier"]
    assert spec_hash(old) == spec_hash(aug)
    assert spec_hash(AugmentJob(dataset_id="d", seed=1).resolved(name)) != spec_hash(aug)
    fourier = AugmentJob(dataset_id="d", overrides={"stitcher": {"input_fourier": 2}}).resolved(name)
    assert spec_hash(fourier) != spec_hash(aug)
    hd = TrainJob(agent="hd", dataset_ids=["d"]).resolved([name])
    old_hd = copy.deepcopy(hd)
    del old_hd["train"]["low"]["input_fourier"]  # 0: the legacy value
    assert spec_hash(old_hd) == spec_hash(hd)
    assert hd["train"]["high"]["input_fourier"] == 4  # the cpu profile's pointmaze high level: not legacy
    del old_hd["train"]["high"]["input_fourier"]
    assert spec_hash(old_hd) != spec_hash(hd)
    assert spec_hash(TrainJob(agent="hd", dataset_ids=["d"], seed=3).resolved([name])) != spec_hash(hd)


@pytest.mark.parametrize(
    ("spec", "needle"),
    [
        ({"kind": "generate", "dataset": "pointmaze-huge-stitch-v0"}, "dataset"),
        ({"kind": "generate", "dataset": "pointmaze-medium-stitch-v0", "episodes": 0}, "episodes"),
        ({"kind": "generate", "dataset": "pointmaze-medium-stitch-v0", "colour": 1}, "colour"),
        ({"kind": "teleport"}, "kind"),
        ({"kind": "augment", "dataset_id": "nope"}, "spec.dataset_id"),
    ],
)
def test_bad_specs_are_422_naming_the_field(client, spec, needle):
    r = client.post("/v1/jobs", json={"spec": spec}, headers=AUTH)
    assert r.status_code == 422 and needle in str(r.json()["detail"])
    assert client.get("/v1/jobs").json()["jobs"] == []  # nothing recorded


def test_list_filters_and_pages(client):
    ids = [
        client.post("/v1/jobs", json={"spec": {**GEN["spec"], "seed": s}}, headers=AUTH).json()["id"] for s in range(5)
    ]
    seen, token = [], None
    while True:
        page = client.get("/v1/jobs", params={"limit": 2, **({"page_token": token} if token else {})}).json()
        seen += [j["id"] for j in page["jobs"]]
        token = page["next_page_token"]
        if token is None:
            break
    assert seen == ids[::-1]  # newest first, every job exactly once
    assert len(client.get("/v1/jobs", params={"kind": "augment"}).json()["jobs"]) == 0
    assert len(client.get("/v1/jobs", params={"status": "PENDING"}).json()["jobs"]) == 5
    assert client.get("/v1/jobs", params={"status": "NOPE"}).status_code == 422
    assert client.get("/v1/jobs", params={"page_token": "garbage"}).status_code == 422


def test_cancel_pending_then_terminal_is_final(client):
    job = client.post("/v1/jobs", json=GEN, headers=AUTH).json()
    out = client.post(f"/v1/jobs/{job['id']}/cancel", headers=AUTH).json()
    assert out["status"] == "CANCELLED"
    assert client.post(f"/v1/jobs/{job['id']}/cancel", headers=AUTH).status_code == 409
    with client.app.state.session_factory.begin() as s:
        assert not repo.transition(s, job["id"], list(JobStatus), JobStatus.RUNNING)  # terminal states are final
    assert client.get(f"/v1/jobs/{job['id']}").json()["status"] == "CANCELLED"
    assert client.get("/v1/jobs/unknown").status_code == 404


def _npz_bytes(arrays) -> bytes:
    buf = io.BytesIO()
    np.savez(buf, **arrays)
    return buf.getvalue()


def test_upload_validates_and_downloads(client, tmp_path, stitch_small):
    _, ds = stitch_small
    path = save_npz(tmp_path / "pointmaze-medium-stitch-v0.npz", ds)
    data = path.read_bytes()
    r = client.post("/v1/datasets", files={"file": (path.name, data)}, headers=AUTH)
    assert r.status_code == 201, r.text
    art = r.json()
    assert art["sha256"] == hashlib.sha256(data).hexdigest() and art["meta"]["episodes"] == 12
    got = client.get(f"/v1/artifacts/{art['id']}/download")
    assert got.content == data and got.headers["x-content-sha256"] == art["sha256"]
    assert [d["id"] for d in client.get("/v1/datasets").json()] == [art["id"]]

    arrays = ds.arrays()
    bad_cases = [
        (data[: len(data) // 2], "not a readable npz archive"),
        (_npz_bytes({k: v for k, v in arrays.items() if k != "actions"}), "key 'actions': required array is missing"),
        (_npz_bytes({**arrays, "actions": arrays["actions"][:-1]}), "key 'actions': has 2411 rows"),
        (b"", "file is empty"),
    ]
    for blob, needle in bad_cases:
        r = client.post("/v1/datasets", files={"file": ("pointmaze-medium-stitch-v0.npz", blob)}, headers=AUTH)
        assert r.status_code == 422 and needle in r.json()["detail"], r.text
    r = client.post("/v1/datasets", files={"file": ("data.csv", b"x")}, headers=AUTH)
    assert r.status_code == 422 and "not an .npz" in r.json()["detail"]
    r = client.post("/v1/datasets", files={"file": ("whatever.npz", data)}, headers=AUTH)
    assert r.status_code == 422 and "env" in r.json()["detail"]
    uploads = tmp_path / "data" / "uploads"
    assert sorted(p.name for p in uploads.iterdir()) == [art["id"]]  # nothing left by the failures
    assert len(client.get("/v1/datasets").json()) == 1


def test_results_table_aggregates_over_seeds(client):
    factory = client.app.state.session_factory
    values = {(0, 0): 0.5, (0, 1): 0.7, (2, 0): 0.9, (2, 1): 0.8, (2, 2): 1.0}
    with factory.begin() as s:
        for (beta, seed), v in values.items():
            job, _ = repo.create_job(s, "augment", {}, f"h{beta}{seed}", f"k{beta}{seed}")
            repo.write_params(s, job.id, {"augment.stitch.beta": beta, "augment.seed": seed, "profile": "cpu"})
            repo.append_metrics(s, job.id, [("data/coverage", 0, v - 0.1), ("data/coverage", 1, v)])
            repo.transition(s, job.id, [JobStatus.PENDING], JobStatus.SUCCEEDED)
        with pytest.raises(repo.WriteOnceError):
            repo.write_params(s, job.id, {"profile": "paper"})
    rows = client.get("/v1/results/table", params={"metric": "data/coverage", "group_by": "augment.stitch.beta"}).json()
    assert [r["augment.stitch.beta"] for r in rows] == [0, 2]
    assert rows[0]["n"] == 2 and rows[0]["seeds"] == [0, 1]
    assert rows[0]["mean"] == pytest.approx(0.6) and rows[0]["std"] == pytest.approx(np.std([0.5, 0.7], ddof=1))
    assert rows[1]["mean"] == pytest.approx(0.9) and rows[1]["n"] == 3
    best = client.get("/v1/results/table", params={"metric": "data/coverage", "reduce": "mean"}).json()
    assert best[0]["mean"] == pytest.approx(np.mean([v - 0.05 for v in values.values()]))
    md = client.get(
        "/v1/results/table",
        params={
            "metric": "data/coverage",
            "group_by": "augment.stitch.beta",
            "format": "markdown",
            "filter": "profile=cpu,augment.seed!=2",
        },
    ).text
    assert "| augment.stitch.beta | data/coverage | n |" in md and "| 2 | 0.85 ± 0.0707 | 2 |" in md
    tex = client.get(
        "/v1/results/table", params={"metric": "data/coverage", "group_by": "augment.stitch.beta", "format": "latex"}
    ).text
    assert r"\begin{tabular}" in tex and r"$\pm$" in tex
    csv = client.get("/v1/results/table", params={"metric": "data/coverage", "format": "csv"}).text
    assert csv.splitlines()[0] == "metric,mean,std,n,seeds"
    assert client.get("/v1/results/table", params={"metric": "m", "filter": "oops"}).status_code == 422
    runs = client.get("/v1/results", params={"filter": "augment.stitch.beta=0"}).json()["runs"]
    assert len(runs) == 2 and runs[0]["metrics"]["data/coverage"][-1][1] in (0.5, 0.7)
    assert results.parse_filter("a=1 and b!=x") == [results.Condition("a", "=", 1), results.Condition("b", "!=", "x")]


def test_logs_offset(client):
    job = client.post("/v1/jobs", json=GEN, headers=AUTH).json()
    with client.app.state.session_factory.begin() as s:
        for i in range(3):
            repo.add_log(s, job["id"], f"line {i}")
    out = client.get(f"/v1/jobs/{job['id']}/logs").json()
    assert [ln["message"] for ln in out["lines"]] == ["line 0", "line 1", "line 2"]
    rest = client.get(f"/v1/jobs/{job['id']}/logs", params={"offset": out["lines"][0]["id"]}).json()
    assert [ln["message"] for ln in rest["lines"]] == ["line 1", "line 2"]
    assert rest["next_offset"] == out["next_offset"]


@pytest.mark.parametrize(
    "path", sorted((Path(__file__).parent.parent / "examples").glob("*.yaml")), ids=lambda p: p.name
)
def test_every_example_spec_validates(path):
    from service.jobs.schemas import JobRequest, PipelineJob, SweepJob

    body = yaml.safe_load(path.read_text())
    req = JobRequest.model_validate({"spec": body})
    if isinstance(req.spec, PipelineJob):
        req.spec.resolved()  # profiles and overrides of every child resolve
    if isinstance(req.spec, SweepJob):
        assert req.spec.children()


# --- issue 16: sweeps validated at submit, idempotency races and retries, reads ------------------------------
SWEEP = {"kind": "sweep", "base": GEN["spec"], "grid": {"episode_length": [30, 40]}, "seeds": [0, 1]}


@pytest.mark.parametrize(
    ("sweep", "needles"),
    [
        ({**SWEEP, "grid": {"episodes": [4, 0]}}, ["spec.grid", "'episodes': 0", "greater than 0"]),
        ({**SWEEP, "grid": {"episodes.x": [1]}}, ["spec.grid", "grid key 'episodes.x'"]),
        ({**SWEEP, "seeds": []}, ["spec.grid", "no points"]),
        (
            {**SWEEP, "base": {"kind": "augment", "dataset_id": "nope"}, "grid": {"seed": [1]}},
            ["spec.grid", "spec.dataset_id", "'nope'"],
        ),
        ({**SWEEP, "grid": {"episode_length": list(range(30, 40))}, "seeds": [0, 1]}, ["20 child jobs", "limit of 8"]),
    ],
    ids=["bad-value", "bad-key", "no-points", "bad-reference", "too-many"],
)
def test_sweep_children_are_validated_and_capped_at_submit(tmp_path, sweep, needles):
    with TestClient(create_app(settings_for(tmp_path, max_sweep_children=8))) as c:
        r = c.post("/v1/jobs", json={"spec": sweep}, headers=AUTH)
        assert r.status_code == 422, r.text
        assert all(n in r.json()["detail"] for n in needles), r.json()["detail"]
        assert c.get("/v1/jobs").json()["jobs"] == []  # nothing recorded
        assert c.post("/v1/jobs", json={"spec": SWEEP}, headers=AUTH).status_code == 201  # 4 children: fine


def test_a_failed_or_cancelled_spec_is_resubmitted_as_a_new_attempt(client):
    first = client.post("/v1/jobs", json=GEN, headers=AUTH).json()
    client.post(f"/v1/jobs/{first['id']}/cancel", headers=AUTH)
    second = client.post("/v1/jobs", json=GEN, headers=AUTH)
    assert second.status_code == 201 and second.json()["id"] != first["id"]
    assert second.json()["status"] == "PENDING"
    again = client.post("/v1/jobs", json=GEN, headers=AUTH)
    assert again.status_code == 200 and again.json()["id"] == second.json()["id"]  # a live attempt is reused
    logs = client.get(f"/v1/jobs/{second.json()['id']}/logs").json()["lines"]
    assert f"attempt 1 was job {first['id']} (CANCELLED" in logs[0]["message"]
    with client.app.state.session_factory.begin() as s:
        repo.transition(s, second.json()["id"], [JobStatus.PENDING], JobStatus.FAILED, "boom")
    third = client.post("/v1/jobs", json=GEN, headers=AUTH)
    assert third.status_code == 201 and third.json()["id"] not in (first["id"], second.json()["id"])
    assert client.get(f"/v1/jobs/{first['id']}").json()["status"] == "CANCELLED"  # earlier attempts stay

    keyed = {**AUTH, "Idempotency-Key": "mine"}
    mine = client.post("/v1/jobs", json={"spec": {**GEN["spec"], "seed": 7}}, headers=keyed).json()
    client.post(f"/v1/jobs/{mine['id']}/cancel", headers=AUTH)
    repeat = client.post("/v1/jobs", json={"spec": {**GEN["spec"], "seed": 7}}, headers=keyed)
    assert repeat.status_code == 200 and repeat.json()["id"] == mine["id"]  # an explicit key names that job
    assert repeat.json()["status"] == "CANCELLED"


def test_a_resubmitted_sweep_gets_children_of_its_own(client):
    from service.jobs.dispatcher import Dispatcher

    factory = client.app.state.session_factory
    disp = Dispatcher(client.app.state.settings, factory)
    old = client.post("/v1/jobs", json={"spec": SWEEP}, headers=AUTH).json()
    disp._start_pending_jobs()  # expands the sweep into 4 PENDING children
    client.post(f"/v1/jobs/{old['id']}/cancel", headers=AUTH)
    disp._handle_cancels()
    assert client.get(f"/v1/jobs/{old['id']}").json()["status"] == "CANCELLED"
    new = client.post("/v1/jobs", json={"spec": SWEEP}, headers=AUTH)
    assert new.status_code == 201 and new.json()["id"] != old["id"]
    disp._start_pending_jobs()
    old_kids = client.get(f"/v1/jobs/{old['id']}").json()["children"]
    new_kids = client.get(f"/v1/jobs/{new.json()['id']}").json()["children"]
    assert len(old_kids) == len(new_kids) == 4 and not set(old_kids) & set(new_kids)
    assert {client.get(f"/v1/jobs/{k}").json()["status"] for k in new_kids} == {"PENDING"}
    assert {client.get(f"/v1/jobs/{k}").json()["status"] for k in old_kids} == {"CANCELLED"}


def test_two_identical_concurrent_posts_return_the_same_job(client, monkeypatch):
    """Both requests look the key up before either inserts (a barrier right after the lookup): the loser's
    insert hits the unique key and it answers with the winner's job, not a 500."""
    import threading
    import uuid

    barrier = threading.Barrier(2, timeout=10)
    calls = []

    def new_id_after_both_looked() -> str:
        calls.append(1)
        if len(calls) <= 2:
            barrier.wait()
        return uuid.uuid4().hex[:16]

    monkeypatch.setattr(repo, "new_id", new_id_after_both_looked)
    out: list = []

    def post() -> None:
        try:
            r = client.post("/v1/jobs", json=GEN, headers=AUTH)
            out.append((r.status_code, r.json()["id"]))
        except Exception as exc:  # the server's exception, re-raised by TestClient
            out.append((500, repr(exc)))

    threads = [threading.Thread(target=post) for _ in range(2)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(30)
    assert sorted(code for code, _ in out) == [200, 201], out
    assert len({job_id for _, job_id in out}) == 1
    assert len(client.get("/v1/jobs").json()["jobs"]) == 1


def test_private_reads_need_the_token_except_health(tmp_path):
    with TestClient(create_app(settings_for(tmp_path, public_reads=False))) as c:
        reads = [
            "/v1/jobs",
            "/v1/jobs/x",
            "/v1/jobs/x/chunks",
            "/v1/jobs/x/logs",
            "/v1/artifacts",
            "/v1/artifacts/x",
            "/v1/artifacts/x/download",
            "/v1/datasets",
            "/v1/results",
            "/v1/results/table?metric=m",
            "/openapi.json",
        ]
        for path in reads:
            assert c.get(path).status_code == 401, path
            assert c.get(path, headers={"Authorization": "Bearer nope"}).status_code == 401, path
            assert c.get(path, headers=AUTH).status_code in (200, 404), path
        assert c.get("/v1/health").status_code == 200
        assert c.get("/docs").status_code == 404  # the browser docs cannot send the token: not served
    with TestClient(create_app(settings_for(tmp_path / "public"))) as c:
        assert c.get("/v1/jobs").status_code == 200 and c.get("/openapi.json").status_code == 200  # the default


def test_a_non_ascii_authorization_header_is_401(tmp_path):
    with TestClient(create_app(settings_for(tmp_path, public_reads=False))) as c:
        for value in ("Bearer tökén".encode(), "Bearer tökén".encode("latin-1"), b"Bearer \xff\xfe"):
            assert c.post("/v1/jobs", json=GEN, headers={"Authorization": value}).status_code == 401
            assert c.get("/v1/jobs", headers={"Authorization": value}).status_code == 401


def test_results_are_paged_with_opaque_tokens(client):
    factory = client.app.state.session_factory
    ids = []
    with factory.begin() as s:
        for i in range(7):
            job, _ = repo.create_job(s, "augment", {}, f"h{i}", f"k{i}")
            repo.write_params(s, job.id, {"augment.seed": i, "parity": i % 2})
            repo.append_metrics(s, job.id, [("data/coverage", 0, i / 10)])
            repo.transition(s, job.id, [JobStatus.PENDING], JobStatus.SUCCEEDED)
            ids.append(job.id)
    for filter_, expect in ((None, ids[::-1]), ("parity=1", [ids[i] for i in (5, 3, 1)])):
        seen, token = [], None
        while True:
            params = {
                "limit": 2,
                **({"filter": filter_} if filter_ else {}),
                **({"page_token": token} if token else {}),
            }
            page = client.get("/v1/results", params=params).json()
            assert len(page["runs"]) <= 2
            seen += [r["id"] for r in page["runs"]]
            token = page["next_page_token"]
            if token is None:
                break
        assert seen == expect  # newest first, each run exactly once
    one = client.get("/v1/results", params={"limit": 1, "metric": "data/coverage"}).json()["runs"][0]
    assert one["params"] == {"augment.seed": 6, "parity": 0} and one["metrics"] == {"data/coverage": [[0, 0.6]]}
    assert client.get("/v1/results", params={"page_token": "garbage"}).status_code == 422
    assert client.get("/v1/results", params={"limit": 0}).status_code == 422


def test_responses_carry_no_server_paths_or_tracebacks(tmp_path):
    data_dir = (tmp_path / "data").resolve()
    trace = (
        "ray.exceptions.RayTaskError(FileNotFoundError): ray::run_task() (pid=1, ip=10.0.0.1)\n"
        "Traceback (most recent call last):\n"
        f'  File "{data_dir.parent}/venv/lib/python3.11/site-packages/workers/tasks.py", line 12, in run_task\n'
        "    return fn(**kwargs)\n"
        "           ^^^^^^^^^^^^\n"
        f"FileNotFoundError: [Errno 2] No such file or directory: '{data_dir}/jobs/abc/parts/a.npz'"
    )
    with TestClient(create_app(settings_for(tmp_path)), raise_server_exceptions=False) as c:
        with c.app.state.session_factory.begin() as s:
            job, _ = repo.create_job(s, "generate", {}, "h", "k")
            repo.add_chunks(s, job.id, "episodes", [{"task": "t", "kwargs": {}}])
            repo.lease_chunk(s, repo.chunks_of(s, job.id)[0].id, 60)
            repo.fail_chunk(s, repo.chunks_of(s, job.id)[0].id, trace, 1)
            repo.transition(s, job.id, [JobStatus.PENDING], JobStatus.FAILED, f"episodes[0] failed 1 times: {trace}")
            repo.add_log(s, job.id, trace, "ERROR")
            repo.add_artifact(s, job.id, "plot", "p.png", "jobs/p.png", "0" * 64, 1, {"src": f"{data_dir}/jobs/p"})
        bodies = [
            c.get(f"/v1/jobs/{job.id}").text,
            c.get("/v1/jobs").text,
            c.get(f"/v1/jobs/{job.id}/chunks").text,
            c.get(f"/v1/jobs/{job.id}/logs").text,
            c.get("/v1/artifacts").text,
        ]
        for body in bodies:
            assert str(tmp_path) not in body and "Traceback" not in body and 'File \\"' not in body, body
        assert "jobs/abc/parts/a.npz" in bodies[0]  # a data-dir path is kept, relative to the data dir
        assert "No such file or directory" in bodies[0] and "RayTaskError" in bodies[2]  # the message stays

        def broken(*_a, **_k):
            raise RuntimeError(f"boom in {data_dir}/secret/x.py")

        with pytest.MonkeyPatch.context() as mp:
            mp.setattr(repo, "job_with_progress", broken)  # the status path's query
            r = c.get(f"/v1/jobs/{job.id}")
        assert r.status_code == 500 and r.json()["detail"].startswith("internal server error")
        assert "secret" not in r.text and "Traceback" not in r.text


@pytest.mark.parametrize("raw", ["25", "-1", "low"])
def test_ray_worker_niceness_out_of_range_names_the_variable(monkeypatch, raw):
    from pydantic import ValidationError

    from service.settings import Settings

    monkeypatch.setenv("SCOTS_RAY_WORKER_NICENESS", raw)
    with pytest.raises(ValidationError, match="ray_worker_niceness"):
        Settings()
    monkeypatch.setenv("SCOTS_RAY_WORKER_NICENESS", "7")
    assert Settings().ray_worker_niceness == 7


def test_evaluations_of_different_protocols_never_share_a_cell(client):
    """Two evaluations that differ only in episodes per task land in different rows, each naming the field."""
    from scots_core.evaluate import evaluation_plan

    factory = client.app.state.session_factory
    fps = {n: evaluation_plan(None, "pointmaze-medium-v0", 1000, 1000, episodes=n).fingerprint for n in (10, 50)}
    with factory.begin() as s:
        for i, (episodes, seed, value) in enumerate([(10, 0, 0.6), (10, 1, 0.8), (50, 0, 0.3), (50, 1, 0.5)]):
            job, _ = repo.create_job(s, "evaluate", {}, f"e{i}", f"ke{i}")
            fp = fps[episodes]
            params = {"agent": "hd", "seed": seed, "eval.episodes": episodes}
            params |= {"eval.fingerprint": fp["hash"], "eval.fingerprint_fields": fp["fields"]}
            repo.write_params(s, job.id, params)
            repo.append_metrics(s, job.id, [("eval/success", 0, value)])
            repo.transition(s, job.id, [JobStatus.PENDING], JobStatus.SUCCEEDED)
        job, _ = repo.create_job(s, "augment", {}, "a0", "ka0")  # a run without a fingerprint: tables unchanged
        repo.write_params(s, job.id, {"agent": "none"})
        repo.append_metrics(s, job.id, [("data/coverage", 0, 1.0)])
        repo.transition(s, job.id, [JobStatus.PENDING], JobStatus.SUCCEEDED)
    rows = client.get("/v1/results/table", params={"metric": "eval/success", "group_by": "agent"}).json()
    assert len(rows) == 2 and all(r["agent"] == "hd" and r["n"] == 2 for r in rows)
    by_fp = {r["eval.fingerprint"]: r for r in rows}
    assert by_fp[fps[10]["hash"]]["mean"] == pytest.approx(0.7) and by_fp[fps[50]["hash"]]["mean"] == pytest.approx(0.4)
    assert all(r["fingerprint_differs"] == ["episodes"] for r in rows)
    assert sorted(r["fingerprint_values"]["episodes"] for r in rows) == [10, 50]
    md = client.get(
        "/v1/results/table", params={"metric": "eval/success", "group_by": "agent", "format": "markdown"}
    ).text
    assert "| agent | fingerprint | eval/success | n |" in md and fps[10]["hash"][:8] in md
    # one protocol only: no fingerprint column, no notes
    one = client.get(
        "/v1/results/table", params={"metric": "eval/success", "group_by": "agent", "filter": "eval.episodes=50"}
    ).json()
    assert len(one) == 1 and "fingerprint_differs" not in one[0]
    plain = client.get("/v1/results/table", params={"metric": "data/coverage", "group_by": "agent"}).json()
    assert plain == [{"agent": "none", "metric": "data/coverage", "mean": 1.0, "std": 0.0, "n": 1, "seeds": []}]
    from service.client import fingerprint_notes

    assert fingerprint_notes(rows) == [
        f"fingerprint {r['eval.fingerprint'][:8]} differs in episodes={r['fingerprint_values']['episodes']}"
        for r in rows
    ]
