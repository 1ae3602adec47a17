"""Train, evaluate and pipeline jobs through the API, the dispatcher and Ray workers."""

from __future__ import annotations

import json

import pytest
import yaml
from fastapi.testclient import TestClient
from service_helpers import AUTH, settings_for, wait_for

from service.app import create_app

pytestmark = pytest.mark.usefixtures("ray_session")


@pytest.fixture
def served(tmp_path):
    with TestClient(create_app(settings_for(tmp_path, start_dispatcher=True))) as c:
        yield c


def test_smoke_pipeline_runs_every_phase_and_returns_the_table(served, tmp_path):
    from pathlib import Path

    spec = yaml.safe_load((Path(__file__).parent.parent / "examples" / "smoke-pipeline.yaml").read_text())
    job = served.post("/v1/jobs", json={"spec": spec}, headers=AUTH).json()
    done = wait_for(served, job["id"], timeout=400)
    assert done["status"] == "SUCCEEDED", done["message"]
    kinds = [served.get(f"/v1/jobs/{c}").json()["kind"] for c in done["children"]]
    assert kinds.count("generate") == 1 and kinds.count("augment") == 1
    assert kinds.count("train") == 4 and kinds.count("evaluate") == 4  # 2 agents x {original, augmented}
    table = done["result"]["table"]
    assert {(r["agent"], r["augmented"]) for r in table} == {(a, b) for a in ("gciql", "hd") for b in (False, True)}
    assert all(r["n"] == 1 and r["seeds"] == [0] and 0.0 <= r["mean"] <= 1.0 for r in table)

    # the same table from the results API, as a researcher would ask for it
    md = served.get(
        "/v1/results/table",
        params={
            "metric": "eval/success",
            "group_by": "agent,augmented",
            "kind": "evaluate",
            "filter": f"pipeline={job['id']}",
            "format": "markdown",
        },
    )
    assert md.status_code == 200 and md.text.count("\n") == 2 + 4
    # an evaluation's artefacts: eval.json (per task) and the rollout plot
    ev = next(c for c in done["children"] if served.get(f"/v1/jobs/{c}").json()["kind"] == "evaluate")
    arts = {a["kind"]: a for a in served.get("/v1/artifacts", params={"job_id": ev}).json()}
    assert set(arts) == {"eval", "plot"}
    detail = json.loads(served.get(f"/v1/artifacts/{arts['eval']['id']}/download").content)
    assert set(detail["tasks"]) == {"1", "3"} and len(detail["episodes_detail"]) == 2
    chunks = served.get(f"/v1/jobs/{ev}/chunks").json()
    assert [c["stage"] for c in chunks] == ["episodes", "summary"]
    assert all(c["status"] == "SUCCEEDED" and c["attempts"] == 1 and c["node"] for c in chunks)
    assert served.get("/v1/jobs/nope/chunks").status_code == 404
    # resubmitting the same pipeline returns it, without new children
    again = served.post("/v1/jobs", json={"spec": spec}, headers=AUTH)
    assert again.status_code == 200 and again.json()["id"] == job["id"]
    _same_cell_through_the_cli(served, done, spec, tmp_path)


def _same_cell_through_the_cli(served, done, spec, tmp_path):
    """One experiment path: the pipeline's GCIQL cell on the original data, re-run with `scots train` and
    `scots evaluate` (defaults: the cell's evaluation seed) on the same dataset file, gives eval.json's bytes."""
    from typer.testing import CliRunner

    from scots_core.cli import app

    jobs = [served.get(f"/v1/jobs/{c}").json() for c in done["children"]]
    original = next(j for j in jobs if j["kind"] == "generate")["result"]["dataset_id"]
    trains = [j for j in jobs if j["kind"] == "train" and j["spec"]["agent"] == "gciql"]
    train = next(j for j in trains if j["spec"]["dataset_ids"] == [original])
    checkpoint = train["result"]["checkpoint_id"]
    ev = next(j for j in jobs if j["kind"] == "evaluate" and j["spec"]["checkpoint_id"] == checkpoint)
    dataset = served.get(f"/v1/artifacts/{train['spec']['dataset_ids'][0]}").json()
    data = tmp_path / "cli" / dataset["name"]
    data.parent.mkdir()
    data.write_bytes(served.get(f"/v1/artifacts/{dataset['id']}/download").content)
    ck = tmp_path / "cli" / "ck"
    runner = CliRunner()
    args = ["train", "gciql", "--dataset", str(data), "--out", str(ck), "--profile", "smoke", "--seed", "0"]
    res = runner.invoke(app, args)
    assert res.exit_code == 0, res.output
    tasks = ",".join(str(t) for t in spec["eval_tasks"])
    args = ["evaluate", str(ck), "--env", "pointmaze-medium-v0", "--episodes", str(spec["eval_episodes"])]
    res = runner.invoke(app, [*args, "--tasks", tasks, "--max-steps", str(spec["max_steps"])])
    assert res.exit_code == 0, res.output
    arts = {a["kind"]: a for a in served.get("/v1/artifacts", params={"job_id": ev["id"]}).json()}
    service_bytes = served.get(f"/v1/artifacts/{arts['eval']['id']}/download").content
    assert json.loads(service_bytes)["seed"] == 1000  # eval_seed(0)
    assert (ck / "eval-pointmaze-medium-v0.json").read_bytes() == service_bytes
    assert (ck / "eval-pointmaze-medium-v0.run.json").is_file()  # how the CLI ran it, beside the record


def test_train_and_evaluate_jobs_reject_bad_references(served):
    bad_train = {"kind": "train", "agent": "gciql", "dataset_ids": ["nope"]}
    r = served.post("/v1/jobs", json={"spec": bad_train}, headers=AUTH)
    assert r.status_code == 422 and "spec.dataset_ids" in r.json()["detail"]
    r = served.post("/v1/jobs", json={"spec": {**bad_train, "agent": "sac"}}, headers=AUTH)
    assert r.status_code == 422 and "agent" in json.dumps(r.json())
    r = served.post("/v1/jobs", json={"spec": {"kind": "evaluate", "checkpoint_id": "nope"}}, headers=AUTH)
    assert r.status_code == 422 and "spec.checkpoint_id" in r.json()["detail"]
    r = served.post(
        "/v1/jobs", json={"spec": {"kind": "evaluate", "checkpoint_id": "x", "tasks": [0, 6]}}, headers=AUTH
    )
    assert r.status_code == 422 and "tasks" in json.dumps(r.json())
    r = served.post(
        "/v1/jobs",
        json={"spec": {"kind": "pipeline", "dataset": "pointmaze-medium-stitch-v0", "train_overrides": {"crl": {}}}},
        headers=AUTH,
    )
    assert r.status_code == 422 and "train_overrides" in r.json()["detail"]
    assert served.get("/v1/jobs").json()["jobs"] == []  # nothing was stored
