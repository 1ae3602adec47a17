"""The compare endpoint (`GET /v1/results/compare`) checked value by value against the seeded runs, its refusals,
and the client's `results compare`, `lineage` and `submit --dry-run` rendering those answers."""

from __future__ import annotations

import json

import pytest
from fastapi.testclient import TestClient
from rich.console import Console
from service_helpers import AUTH, TOKEN, seed_comparison, settings_for
from typer.testing import CliRunner

from service import client as client_mod
from service.api.app import create_app
from service.db import repo


@pytest.fixture
def app_client(tmp_path):
    with TestClient(create_app(settings_for(tmp_path))) as c:
        with c.app.state.session_factory.begin() as s:
            c.ids = seed_comparison(s)
        yield c


@pytest.fixture
def cli(app_client, monkeypatch):
    """`scots-client` talking to the in-process app: its commands open the test client instead of a socket."""

    class Borrowed:
        def __init__(self, token):
            app_client.headers.pop("Authorization", None)
            if token:
                app_client.headers["Authorization"] = f"Bearer {token}"

        def __enter__(self):
            return app_client

        def __exit__(self, *exc):
            return False

    monkeypatch.setattr(client_mod, "_client", lambda url, token: Borrowed(token))
    monkeypatch.setattr(client_mod, "console", Console(width=240))  # tables unwrapped, ids whole
    runner = CliRunner()

    def invoke(*args: str):
        return runner.invoke(client_mod.app, [*args, "--token", TOKEN])

    return invoke


def test_compare_returns_each_runs_values_the_differing_config_and_fingerprint_fields(app_client):
    ids = app_client.ids
    picked = [ids["cmp:10:0"], ids["cmp:10:1"], ids["cmp:50:1"]]
    out = app_client.get("/v1/results/compare", params={"ids": ",".join(picked)}).json()
    assert [r["id"] for r in out["runs"]] == picked
    assert [r["success"] for r in out["runs"]] == pytest.approx([0.3, 0.4, 0.4])
    # task t of seed s scored (t + s) / 10, listed per task in the runs' order
    assert list(out["tasks"]) == ["1", "2", "3", "4", "5"]
    assert out["tasks"]["3"] == pytest.approx([0.3, 0.4, 0.4])
    # config: seed and episodes and checkpoint differ between these three; nothing else is listed
    assert out["config_diff"]["episodes"] == [10, 10, 50]
    assert out["config_diff"]["seed"] == [1000, 1001, 1001]
    assert set(out["config_diff"]) == {"episodes", "seed", "checkpoint_id"}
    # each evaluation's curves are its checkpoint's train job's: loss 1 / (step + 1 + seed)
    for run, seed in zip(out["runs"], (0, 1, 1), strict=True):
        assert run["curves_job_id"] != run["id"]
        assert run["curves"]["train/loss"] == [[k, pytest.approx(1 / (k + 1 + seed))] for k in range(5)]
    assert out["fingerprint_differs"] == ["episodes"]
    same = app_client.get("/v1/results/compare", params={"ids": f"{ids['cmp:50:0']},{ids['cmp:50:1']}"}).json()
    assert same["fingerprint_differs"] == [] and set(same["config_diff"]) == {"seed", "checkpoint_id"}


def test_compare_refuses_bad_ids_naming_the_field(app_client):
    r = app_client.get("/v1/results/compare", params={"ids": f"{app_client.ids['cmp:10:0']},nope"})
    assert r.status_code == 404 and r.json()["detail"] == "ids: no job 'nope'"
    r = app_client.get("/v1/results/compare", params={"ids": " , "})
    assert r.status_code == 422 and r.json()["detail"].startswith("ids:")
    r = app_client.get("/v1/results/compare", params={"ids": ",".join(f"j{i}" for i in range(51))})
    assert r.status_code == 422 and "51 runs" in r.json()["detail"]


def test_client_compare_prints_the_differing_fields_and_every_runs_success(cli, app_client):
    ids = app_client.ids
    res = cli("results", "compare", ids["cmp:10:0"], ids["cmp:50:1"])
    assert res.exit_code == 0, res.output
    assert "configs: the fields that differ" in res.output and "episodes" in res.output
    task3 = next(ln for ln in res.output.splitlines() if ln.strip("│ ").startswith("3 "))
    assert "0.300" in task3 and "0.400" in task3
    assert "fingerprints differ in: episodes" in res.output
    as_json = cli("results", "compare", ids["cmp:10:0"], ids["cmp:50:1"], "--json")
    assert json.loads(as_json.output)["fingerprint_differs"] == ["episodes"]
    bad = cli("results", "compare", ids["cmp:10:0"], "nope")
    assert bad.exit_code == 2 and "no job 'nope'" in bad.output


def test_client_lineage_lists_each_input_and_whether_its_hash_still_matches(cli, app_client):
    with app_client.app.state.session_factory.begin() as s:
        data = repo.add_artifact(s, None, "dataset", "d.npz", "d.npz", "a" * 64, 1, {})
        job, _ = repo.create_job(s, "train", {"agent": "x"}, "lin", "lin")
        inputs = [{"id": data.id, "role": "data", "sha256": "b" * 64}]  # recorded before the file was replaced
        ck = repo.add_artifact(s, job.id, "checkpoint", "agent.pt", "a.pt", "c" * 64, 1, {"inputs": inputs})
    res = cli("lineage", ck.id)
    assert res.exit_code == 0, res.output
    assert data.id in res.output and "(uploaded)" in res.output and "sha256 CHANGED" in res.output
    as_json = json.loads(cli("lineage", job.id, "--job", "--json").output)
    assert as_json["roots"] == [ck.id] and as_json["edges"][0]["sha256_matches"] is False
    assert cli("lineage", "nope").exit_code == 2


def test_client_dry_run_prints_the_cells_and_submits_nothing(cli, app_client, tmp_path):
    spec = tmp_path / "sweep.yaml"
    spec.write_text(
        "kind: sweep\nbase: {kind: generate, dataset: pointmaze-medium-stitch-v0, episodes: 2, seed: 0}\n"
        "grid: {episode_length: [30, 40]}\nseeds: [3, 4]\n"
    )
    with app_client.app.state.session_factory() as s:
        before = len(repo.list_jobs(s, limit=500)[0])
    res = cli("submit", str(spec), "--dry-run")
    assert res.exit_code == 0, res.output
    assert "nothing submitted" in res.output and "4 cells: 4 to run, 0 reused" in res.output
    assert "no earlier job of the same kind and size" in res.output
    with app_client.app.state.session_factory() as s:
        assert len(repo.list_jobs(s, limit=500)[0]) == before
    spec.write_text("kind: sweep\nbase: {kind: generate, dataset: pointmaze-medium-stitch-v0}\ngrid: {episodes: [0]}\n")
    bad = cli("submit", str(spec), "--dry-run")
    assert bad.exit_code == 2 and "422" in bad.output and "episodes" in bad.output
    assert app_client.post("/v1/jobs", params={"dry_run": "true"}, json={}, headers=AUTH).status_code == 422
