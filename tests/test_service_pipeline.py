"""Train, evaluate and pipeline jobs through the API, the dispatcher and Ray workers."""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

import pytest
import yaml
from fastapi.testclient import TestClient
from service_helpers import AUTH, settings_for, wait_for

from service.api.app import create_app
from service.jobs.schemas import SweepJob

pytestmark = pytest.mark.usefixtures("ray_session")


ROOT = Path(__file__).parent.parent


@pytest.fixture
def served(tmp_path):
    with TestClient(create_app(settings_for(tmp_path, start_dispatcher=True))) as c:
        yield c


@pytest.fixture(scope="module")
def paper_table(tmp_path_factory):
    """examples/smoke-paper-table.yaml submitted once and run to the end: (client, finished sweep, spec, tmp)."""
    tmp = tmp_path_factory.mktemp("paper-table")
    spec = yaml.safe_load((ROOT / "examples" / "smoke-paper-table.yaml").read_text())
    with TestClient(create_app(settings_for(tmp, start_dispatcher=True))) as c:
        job = c.post("/v1/jobs", json={"spec": spec}, headers=AUTH).json()
        done = wait_for(c, job["id"], timeout=600)
        assert done["status"] == "SUCCEEDED", done["message"]
        yield c, done, spec, tmp


def _children(client, job_id: str) -> list[dict]:
    return [client.get(f"/v1/jobs/{c}").json() for c in client.get(f"/v1/jobs/{job_id}").json()["children"]]


def test_smoke_pipeline_runs_every_phase_and_returns_the_table(paper_table):
    client, done, spec, tmp = paper_table
    pipeline = client.get(f"/v1/jobs/{done['children'][0]}").json()
    assert pipeline["kind"] == "pipeline" and pipeline["status"] == "SUCCEEDED"
    kinds = [j["kind"] for j in _children(client, pipeline["id"])]
    assert kinds.count("generate") == 1 and kinds.count("augment") == 1
    assert kinds.count("train") == 4 and kinds.count("evaluate") == 4  # 2 agents x {original, augmented}
    table = pipeline["result"]["table"]
    assert {(r["agent"], r["augmented"]) for r in table} == {(a, b) for a in ("gciql", "hd") for b in (False, True)}
    assert all(r["n"] == 1 and r["seeds"] == [0] and 0.0 <= r["mean"] <= 1.0 for r in table)

    # the same table from the results API, as a researcher would ask for it
    md = client.get(
        "/v1/results/table",
        params={
            "metric": "eval/success",
            "group_by": "agent,augmented",
            "kind": "evaluate",
            "filter": f"pipeline={pipeline['id']}",
            "format": "markdown",
        },
    )
    assert md.status_code == 200 and md.text.count("\n") == 2 + 4
    # an evaluation's artefacts: eval.json (per task) and the rollout plot
    ev = next(j["id"] for j in _children(client, pipeline["id"]) if j["kind"] == "evaluate")
    arts = {a["kind"]: a for a in client.get("/v1/artifacts", params={"job_id": ev}).json()}
    assert set(arts) == {"eval", "plot"}
    detail = json.loads(client.get(f"/v1/artifacts/{arts['eval']['id']}/download").content)
    assert set(detail["tasks"]) == {"1", "2", "3", "4", "5"} and len(detail["episodes_detail"]) == 5
    chunks = client.get(f"/v1/jobs/{ev}/chunks").json()
    assert [c["stage"] for c in chunks] == ["episodes", "summary"]
    assert all(c["status"] == "SUCCEEDED" and c["attempts"] == 1 and c["node"] for c in chunks)
    assert client.get("/v1/jobs/nope/chunks").status_code == 404
    # resubmitting the same sweep returns it, without new children
    again = client.post("/v1/jobs", json={"spec": spec}, headers=AUTH)
    assert again.status_code == 200 and again.json()["id"] == done["id"]
    assert len(_children(client, pipeline["id"])) == len(kinds)
    _same_cell_through_the_cli(client, pipeline, spec["base"], tmp)


def test_paper_table_submission_gives_the_table_reproduce_exports_for_the_same_cells(paper_table):
    """One experiment plan (`scots_core.experiment.plan_cells`): the paper's table submitted as one sweep of
    pipelines (examples/smoke-paper-table.yaml), tabled by the results API over dataset x agent x augmented,
    holds what `experiments/reproduce.py` exports when it runs the same cells on the same data files: the same
    success and the same evaluation records, episode by episode."""
    client, done, spec, tmp = paper_table
    # the full-size table is the same submission with other sizes: 8 pipelines of the test protocol
    sweep = SweepJob.model_validate(yaml.safe_load((ROOT / "examples" / "paper-table.yaml").read_text()))
    assert sweep.size() == 8 and all(sweep.child(*point).resolved()["protocol"] == "test" for point in sweep.points())
    params = {
        "metric": "eval/success",
        "group_by": "dataset,agent,augmented",
        "kind": "evaluate",
        "filter": f"sweep={done['id']}",
    }
    rows = client.get("/v1/results/table", params=params).json()
    datasets, agents = spec["grid"]["dataset"], spec["base"]["agents"]
    assert {(r["dataset"], r["agent"], r["augmented"]) for r in rows} == {
        (d, a, aug) for d in datasets for a in agents for aug in (False, True)
    }

    # the same cells through reproduce.py, on the files the service generated and augmented
    data_dir, out = tmp / "data-repro", tmp / "repro"
    records = {}
    for pipeline_id in done["children"]:
        jobs = _children(client, pipeline_id)
        gen = next(j for j in jobs if j["kind"] == "generate")["result"]
        aug = next(j for j in jobs if j["kind"] == "augment")["result"]
        name = client.get(f"/v1/artifacts/{gen['dataset_id']}").json()["name"].removesuffix(".npz")
        files = {
            data_dir / f"{name}.npz": gen["dataset_id"],
            out / name / "augmented" / f"{name}-augmented.npz": aug["dataset_id"],
            out / name / "augmented" / "manifest.json": aug["manifest_id"],
        }
        for path, art in files.items():
            path.parent.mkdir(parents=True, exist_ok=True)
            path.write_bytes(client.get(f"/v1/artifacts/{art}/download").content)
        for ev in (j for j in jobs if j["kind"] == "evaluate"):
            ck = client.get(f"/v1/artifacts/{ev['spec']['checkpoint_id']}").json()
            train = client.get(f"/v1/jobs/{ck['job_id']}").json()
            data = "original" if train["spec"]["dataset_ids"] == [gen["dataset_id"]] else "scots"
            arts = client.get("/v1/artifacts", params={"job_id": ev["id"]}).json()
            (art,) = [a for a in arts if a["kind"] == "eval"]
            record = client.get(f"/v1/artifacts/{art['id']}/download").json()
            records[f"{name}/{data}/{train['spec']['agent']}"] = record
    load = importlib.util.spec_from_file_location("reproduce", ROOT / "experiments" / "reproduce.py")
    assert load is not None and load.loader is not None
    reproduce = importlib.util.module_from_spec(load)
    load.loader.exec_module(reproduce)
    base = spec["base"]
    export = tmp / "export.json"
    reproduce.main(
        ["--profile", "smoke", "--augment-profile", "smoke", "--datasets", *datasets, "--agents", *agents,
         "--seeds", "0", "--episodes", str(base["eval_episodes"]), "--max-steps", str(base["max_steps"]),
         "--workers", "1", "--out", str(out), "--data-dir", str(data_dir), "--export", str(export)]
    )  # fmt: skip
    cells = json.loads(export.read_text())["cells"]
    assert set(cells) == set(records)
    for r in rows:
        key = f"{r['dataset']}/{'scots' if r['augmented'] else 'original'}/{r['agent']}"
        assert set(cells[key]["seeds"]) == {"s0"} and r["n"] == 1 and r["seeds"] == [0]
        assert cells[key]["mean"] == pytest.approx(100 * r["mean"]), (r, cells[key])
        assert cells[key]["seeds"]["s0"]["record"] == records[key]  # episode by episode, fingerprint included


def _same_cell_through_the_cli(served, pipeline, spec, tmp_path):
    """One experiment path: the pipeline's GCIQL cell on the original data, re-run with `scots train` and
    `scots evaluate` (defaults: the cell's evaluation seed) on the same dataset file, gives eval.json's bytes."""
    from typer.testing import CliRunner

    from scots_core.cli import app

    jobs = _children(served, pipeline["id"])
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
    tasks = ",".join(str(t) for t in spec.get("eval_tasks", [1, 2, 3, 4, 5]))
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


def _evaluation(client, pipeline_id: str, agent: str, augmented: bool) -> dict:
    for job in _children(client, pipeline_id):
        if job["kind"] != "evaluate":
            continue
        ck = client.get(f"/v1/artifacts/{job['spec']['checkpoint_id']}").json()
        train = client.get(f"/v1/jobs/{ck['job_id']}").json()
        data = [client.get(f"/v1/artifacts/{i}").json() for i in train["spec"]["dataset_ids"]]
        if ck["meta"]["agent"] == agent and any("source_dataset_id" in d["meta"] for d in data) == augmented:
            return job
    raise AssertionError(f"no evaluation of {agent} augmented={augmented}")


def test_a_results_lineage_reaches_the_generated_dataset_with_every_hash(paper_table):
    """HD on SCoTS data: evaluation <- HD checkpoint <- (augmented dataset <- source, φ, stitcher, invdyn <-
    source) + source + the controller checkpoint <- source; every node names the job that made it."""
    client, done, _, _ = paper_table
    pipeline = client.get(f"/v1/jobs/{done['children'][0]}").json()
    ev = _evaluation(client, pipeline["id"], "hd", True)
    report = next(a for a in client.get("/v1/artifacts", params={"job_id": ev["id"]}).json() if a["kind"] == "eval")
    graph = client.get(f"/v1/artifacts/{report['id']}/lineage").json()
    nodes = {n["id"]: n for n in graph["nodes"]}
    assert graph["roots"] == [report["id"]] and not graph["truncated"]
    assert all(not n["missing"] for n in nodes.values())
    roles = {(nodes[e["source"]]["kind"], e["role"], nodes[e["target"]]["kind"]) for e in graph["edges"]}
    assert roles == {
        ("checkpoint", "agent", "eval"),
        ("dataset", "data", "checkpoint"),  # HD's training data, and each model's
        ("checkpoint", "controller", "checkpoint"),
        ("dataset", "source", "dataset"),
        ("checkpoint", "phi", "dataset"),
        ("checkpoint", "stitcher", "dataset"),
        ("checkpoint", "invdyn", "dataset"),
    }
    by_job = {n["job_kind"] for n in nodes.values()}
    assert by_job == {"evaluate", "train", "augment", "generate"}
    for n in nodes.values():  # every node links to the job that made it, and the hash is that artefact's
        art = client.get(f"/v1/artifacts/{n['id']}").json()
        assert n["sha256"] == art["sha256"] and n["job_id"] == art["job_id"]
    assert all(e["sha256_matches"] is True and e["recorded_sha256"] == nodes[e["source"]]["sha256"]
               for e in graph["edges"])  # fmt: skip
    generated = [n for n in nodes.values() if n["job_kind"] == "generate"]
    assert [n["kind"] for n in generated] == ["dataset"]
    # a job's lineage is its artefacts' (the report and its plot)
    by_job_graph = client.get(f"/v1/jobs/{ev['id']}/lineage").json()
    assert set(by_job_graph["roots"]) == {
        a["id"] for a in client.get("/v1/artifacts", params={"job_id": ev["id"]}).json()
    }
    assert {n["id"] for n in by_job_graph["nodes"]} == set(nodes) | set(by_job_graph["roots"])
    assert client.get("/v1/artifacts/nope/lineage").status_code == 404
    assert client.get("/v1/jobs/nope/lineage").status_code == 404

    # an input replaced since it was used shows as a mismatch; records without inputs get them derived
    from service.db.models import Artifact

    source = generated[0]["id"]
    factory = client.app.state.session_factory
    with factory.begin() as s:
        s.get(Artifact, source).sha256 = "0" * 64
        art = s.get(Artifact, report["id"])
        art.meta = {k: v for k, v in art.meta.items() if k != "inputs"}
    try:
        graph2 = client.get(f"/v1/artifacts/{report['id']}/lineage").json()
        assert {n["id"] for n in graph2["nodes"]} == set(nodes)
        into_eval = [e for e in graph2["edges"] if e["target"] == report["id"]]
        assert [(e["role"], e["recorded_sha256"], e["sha256_matches"]) for e in into_eval] == [("agent", None, None)]
        from_source = [e for e in graph2["edges"] if e["source"] == source]
        assert from_source and all(e["sha256_matches"] is False for e in from_source)
    finally:
        with factory.begin() as s:
            s.get(Artifact, source).sha256 = generated[0]["sha256"]
            s.get(Artifact, report["id"]).meta = {
                **s.get(Artifact, report["id"]).meta,
                "inputs": report["meta"]["inputs"],
            }
