"""The results table's cache: a repeated table is served from it, and every write that can change the table
(a metric, a param, a job's success, a sweep member) makes the next read recompute it."""

from __future__ import annotations

import pytest
from fastapi.testclient import TestClient
from service_helpers import settings_for

from service.api.app import create_app
from service.db import repo
from service.db.models import JobStatus

Q = {"metric": "m", "group_by": "g", "kind": "augment"}


def _run(s, name: str, g: int, value: float, status=JobStatus.SUCCEEDED) -> str:
    job, _ = repo.create_job(s, "augment", {"name": name}, name, name)
    repo.write_params(s, job.id, {"g": g, "seed": len(name)})
    repo.append_metrics(s, job.id, [("m", 0, value)])
    if status == JobStatus.SUCCEEDED:
        repo.transition(s, job.id, [JobStatus.PENDING], JobStatus.SUCCEEDED, "done")
    return job.id


@pytest.fixture
def client(tmp_path):
    with TestClient(create_app(settings_for(tmp_path))) as c:
        yield c


def table(c) -> dict[int, tuple[float, int]]:
    return {r["g"]: (r["mean"], r["n"]) for r in c.get("/v1/results/table", params=Q).json()}


def test_every_write_that_changes_a_table_recomputes_it_and_a_repeat_is_a_hit(client):
    factory, cache = client.app.state.session_factory, client.app.state.table_cache
    with factory.begin() as s:
        a = _run(s, "a", 1, 0.5)
        _run(s, "bb", 2, 1.0)
    assert table(client) == {1: (0.5, 1), 2: (1.0, 1)}
    hits = cache.hits
    assert table(client) == {1: (0.5, 1), 2: (1.0, 1)} and cache.hits == hits + 1  # unchanged: from the cache
    with factory.begin() as s:  # a later metric of a run: its `last` value
        repo.append_metrics(s, a, [("m", 1, 0.25)])
    assert table(client)[1] == (0.25, 1)
    with factory.begin() as s:  # a new run, not yet succeeded: not in the table, then in it
        c = _run(s, "ccc", 1, 0.75, status=JobStatus.RUNNING)
    assert table(client)[1] == (0.25, 1)
    with factory.begin() as s:
        repo.transition(s, c, [JobStatus.PENDING], JobStatus.SUCCEEDED, "done")
    assert table(client)[1] == (pytest.approx(0.5), 2)
    with factory.begin() as s:  # a param the table groups by, written late
        d, _ = repo.create_job(s, "augment", {"name": "d"}, "d", "d")
        repo.append_metrics(s, d.id, [("m", 0, 2.0)])
        repo.transition(s, d.id, [JobStatus.PENDING], JobStatus.SUCCEEDED, "done")
    assert table(client)[None] == (2.0, 1)
    with factory.begin() as s:
        repo.write_params(s, d.id, {"g": 2})
    assert table(client) == {1: (pytest.approx(0.5), 2), 2: (1.5, 2)}
    # a sweep's members: the `sweep=` filter covers a reused job as soon as it is linked
    with factory.begin() as s:
        sweep, _ = repo.create_job(s, "sweep", {"name": "sw"}, "sw", "sw")
    scoped = {**Q, "filter": f"sweep={sweep.id}"}
    assert client.get("/v1/results/table", params=scoped).json() == []
    with factory.begin() as s:
        repo.add_sweep_member(s, sweep.id, 0, a, reused=True)
    assert [r["n"] for r in client.get("/v1/results/table", params=scoped).json()] == [1]


def test_a_database_without_the_counter_row_never_serves_from_the_cache(client):
    from sqlalchemy import delete

    from service.db.models import ResultsGeneration

    factory, cache = client.app.state.session_factory, client.app.state.table_cache
    with factory.begin() as s:
        s.execute(delete(ResultsGeneration))
        _run(s, "a", 1, 0.5)
    assert table(client) == {1: (0.5, 1)}
    assert table(client) == {1: (0.5, 1)} and cache.hits == 0
