"""API tests through TestClient on a freshly migrated temp database (no dispatcher: records only)."""

from __future__ import annotations

import hashlib
import io
from pathlib import Path

import numpy as np
import pytest
import yaml
from fastapi.testclient import TestClient
from service_helpers import AUTH, settings_for

from scots_core.datasets import save_npz
from service import repo, results
from service.app import create_app
from service.models import JobStatus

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
    runs = client.get("/v1/results", params={"filter": "augment.stitch.beta=0"}).json()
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
    from service.schemas import JobRequest, PipelineJob, SweepJob

    body = yaml.safe_load(path.read_text())
    req = JobRequest.model_validate({"spec": body})
    if isinstance(req.spec, PipelineJob):
        req.spec.resolved()  # profiles and overrides of every child resolve
    if isinstance(req.spec, SweepJob):
        assert req.spec.children()
