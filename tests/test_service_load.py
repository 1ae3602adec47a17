"""The pooled engine under load (a real server, 100 concurrent clients): no deadlock between the request threads
and the connection pool, whichever path a request takes (the async status path, sync endpoints with the
session dependency, submissions); and the results table's SQL aggregation against a plain Python reference,
on SQLite and PostgreSQL."""

from __future__ import annotations

import asyncio
import json
import math
import random
import time
from collections import defaultdict

import httpx
import pytest
from fastapi.testclient import TestClient
from service_helpers import AUTH, TOKEN, settings_for

from service.api.app import create_app
from service.db import repo
from service.db.models import JobStatus
from service.jobs import results
from service.local.server import local_server

GEN = {"kind": "generate", "dataset": "pointmaze-medium-stitch-v0", "episodes": 4, "seed": 0, "chunk_episodes": 2}


def test_a_hundred_concurrent_clients_on_every_kind_of_endpoint_all_get_answers(tmp_path):
    with local_server(tmp_path / "data", TOKEN, extra_env={"SCOTS_START_DISPATCHER": "false"}) as server:
        job = httpx.post(f"{server.url}/v1/jobs", json={"spec": GEN}, headers=AUTH).json()["id"]
        paths = [f"/v1/jobs/{job}", "/v1/jobs?limit=5", f"/v1/jobs/{job}/chunks", "/v1/results", "/v1/health"]

        async def client_loop(client: httpx.AsyncClient, i: int) -> list[int]:
            codes = []
            for k in range(6):
                if k == 5:  # a submission (a write) among the reads
                    spec = {**GEN, "seed": 1 + i % 7}
                    r = await client.post("/v1/jobs", json={"spec": spec}, headers=AUTH)
                else:
                    r = await client.get(paths[(i + k) % len(paths)])
                codes.append(r.status_code)
            return codes

        async def hammer() -> list[int]:
            limits = httpx.Limits(max_connections=100)
            async with httpx.AsyncClient(base_url=server.url, timeout=60, limits=limits) as client:
                lists = await asyncio.gather(*(client_loop(client, i) for i in range(100)))
            return [c for codes in lists for c in codes]

        t0 = time.monotonic()
        codes = asyncio.run(asyncio.wait_for(hammer(), timeout=120))
        assert time.monotonic() - t0 < 120
        assert len(codes) == 600 and set(codes) <= {200, 201}, sorted(set(codes))


# --- the results table against a reference -------------------------------------------------------------
def _reference(runs: list[dict], group_by: list[str], how: str, conditions) -> list[dict]:
    """The table's definition in plain Python, over (params, series in write order) of the succeeded runs."""
    groups: dict[tuple, list[tuple[float, object]]] = defaultdict(list)
    for run in runs:
        params, series = run["params"], run["series"]
        if not series or not all(
            (params.get(c.key) == c.value) if c.op == "=" else (params.get(c.key) != c.value) for c in conditions
        ):
            continue
        if how == "last":
            value = max(series, key=lambda sv: sv[0])[1]  # the first written of the highest step
        elif how == "best":
            value = max(v for _, v in series)
        else:
            value = sum(v for _, v in series) / len(series)
        seed_keys = sorted(k for k in params if k.endswith(".seed"))
        seed = params["seed"] if "seed" in params else params[seed_keys[0]] if seed_keys else None
        groups[tuple(json.dumps(params.get(g), sort_keys=True) for g in group_by)].append((value, seed))
    rows = []
    for key in sorted(groups):
        values = [v for v, _ in groups[key]]
        n, mean = len(values), sum(values) / len(values)
        std = math.sqrt(sum((v - mean) ** 2 for v in values) / (n - 1)) if n > 1 else 0.0
        row = {g: json.loads(k) for g, k in zip(group_by, key, strict=True)}
        seeds = sorted(s for _, s in groups[key] if s is not None)
        rows.append(row | {"metric": "m", "mean": mean, "std": std, "n": n, "seeds": seeds})
    return rows


@pytest.mark.usefixtures("db_backend")
def test_the_results_table_in_sql_and_from_columns_matches_its_python_definition(tmp_path):
    rng = random.Random(0)
    runs = []
    with TestClient(create_app(settings_for(tmp_path))) as c:
        with c.app.state.session_factory.begin() as s:
            for i in range(60):
                job, _ = repo.create_job(s, "augment" if i % 6 else "train", {}, f"h{i}", f"k{i}")
                params: dict = {"beta": rng.choice([0, 1, 2.5, "x"]), "profile": rng.choice(["cpu", "smoke"])}
                if i % 5:
                    params["augment.seed"] = i
                if i % 7 == 0:
                    params["seed"] = 100 + i
                if i % 4 == 0:
                    params["embed.seed"] = 200 + i  # sorts before augment.seed only by key, not by presence
                if i % 9 == 0:
                    del params["beta"]  # a missing group-by param groups as null
                steps = [rng.randrange(4) for _ in range(rng.randrange(0, 5))]  # repeated steps: ties
                series = [(step, rng.random()) for step in steps]
                repo.write_params(s, job.id, params)
                cut = rng.randrange(len(series) + 1)  # the summaries are kept across appends
                repo.append_metrics(s, job.id, [("m", st, v) for st, v in series[:cut]] + [("other", 0, 9.0)])
                repo.append_metrics(s, job.id, [("m", st, v) for st, v in series[cut:]])
                status = JobStatus.SUCCEEDED if i % 11 else JobStatus.FAILED
                repo.transition(s, job.id, [JobStatus.PENDING], status)
                if status == JobStatus.SUCCEEDED and job.kind == "augment":
                    runs.append({"params": params, "series": series})
        for group_by in ([], ["beta"], ["beta", "profile"]):
            for how in ("last", "best", "mean"):
                for text in ("", "profile=cpu", "beta!=0", "beta=2.5,profile!=smoke", "beta=null"):
                    conditions = results.parse_filter(text)
                    with c.app.state.session_factory() as s:
                        got = results.table_rows(s, "augment", conditions, "m", group_by, how)
                        # the served table (the column store's) is the SQL reference's, bit for bit
                        assert c.app.state.table_cache.rows(s, "augment", conditions, "m", group_by, how) == got
                    want = _reference(runs, group_by, how, conditions)
                    assert [(r["n"], r["seeds"]) for r in got] == [(r["n"], r["seeds"]) for r in want], (group_by, how)
                    for g, w in zip(got, want, strict=True):
                        assert {k: g[k] for k in group_by} == {k: w[k] for k in group_by}
                        assert g["mean"] == pytest.approx(w["mean"], rel=1e-9, abs=1e-12)
                        assert g["std"] == pytest.approx(w["std"], rel=1e-6, abs=1e-9)
