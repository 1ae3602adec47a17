"""The results table's cache: a repeated table is served from it, and every write that can change the table
(a metric, a param, a job's success, a sweep member) makes the next read recompute it."""

from __future__ import annotations

import json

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


@pytest.mark.parametrize("store", ["synced", "reread"])
def test_a_table_brought_up_to_date_by_its_written_runs_equals_one_built_afresh(client, store):
    """Random writes of every kind that can change a table; after each, every cached table (aggregated from the
    column store, which reads the jobs written since its last sync) equals the table the SQL reference
    computes, row for row and bit for bit. `reread`: a store that reads every column afresh after any write
    and holds one column at a time (so every table evicts another's), which must change nothing."""
    import random

    from service.jobs import results

    rng = random.Random(7)
    factory, cache = client.app.state.session_factory, client.app.state.table_cache
    if store == "reread":
        cache = results.TableCache(rebuild_share=0.0, rebuild_min=0, max_columns=1)
    with factory.begin() as s:
        sweep, _ = repo.create_job(s, "sweep", {"name": "sw"}, "sw", "sw")
    queries = [
        ([], "", "last"),
        (["g"], "", "last"),
        (["g"], "", "best"),
        (["g", "h"], "h!=1", "mean"),
        (["h"], f"sweep={sweep.id}", "last"),
    ]
    jobs: list[tuple[str, set[str], bool]] = []  # (id, param keys written, succeeded)
    members, linked = 0, set()
    for step in range(60):
        with factory.begin() as s:
            action = rng.choice(["new", "new", "metric", "param", "succeed", "member"]) if jobs else "new"
            if action == "new":
                name = f"run{step}"
                job, _ = repo.create_job(s, "augment", {"name": name}, name, name)
                seed_key = "seed" if step > 20 else rng.choice(["embed.seed", "stitch.seed"])  # new seed keys late
                params = {"g": rng.choice([1, 2, 2.0, "x"]), seed_key: step}
                if rng.random() < 0.5:
                    params["h"] = rng.choice([0, 1])
                repo.write_params(s, job.id, params)
                repo.append_metrics(s, job.id, [("m", rng.randrange(3), rng.random())])
                done = rng.random() < 0.7
                if done:
                    repo.transition(s, job.id, [JobStatus.PENDING], JobStatus.SUCCEEDED, "done")
                jobs.append((job.id, set(params), done))
            else:
                k = rng.randrange(len(jobs))
                jid, keys, done = jobs[k]
                if action == "metric":
                    repo.append_metrics(s, jid, [("m", rng.randrange(4), rng.random() * 10)])
                elif action == "param" and "h" not in keys:  # params are written once: a late one is new
                    late = {"h": rng.choice([0, 1])}
                    if "seed" not in keys and rng.random() < 0.5:
                        late["seed"] = 1000 + step  # a seed key that takes precedence over the run's own
                    repo.write_params(s, jid, late)
                    jobs[k] = (jid, keys | set(late), done)
                elif action == "succeed" and not done:
                    repo.transition(s, jid, [JobStatus.PENDING], JobStatus.SUCCEEDED, "done")
                    jobs[k] = (jid, keys, True)
                elif action == "member":
                    repo.add_sweep_member(s, sweep.id, members, jid, reused=True)
                    members, linked = members + 1, linked | {jid}
        for group_by, text, how in queries:
            conditions = results.parse_filter(text)
            with factory() as s:
                kept = cache.rows(s, "augment", conditions, "m", group_by, how)
                fresh = results.table_rows(s, "augment", conditions, "m", group_by, how)
            assert kept == fresh, (step, action, group_by, text, how)
    assert cache.updates > 100 and cache.misses == len(queries)
    if store == "synced":  # read once, then brought up to date job by job
        assert cache.columns.loads == 1 and cache.columns.syncs > 30
    else:
        assert cache.columns.loads > 30 and cache.columns.syncs == 0
    succeeded = {jid for jid, _, done in jobs if done}
    assert sum(r["n"] for r in fresh) == len(linked & succeeded) > 3  # the last query: the sweep's runs


def test_on_sqlite_the_tables_query_walks_the_metrics_rows_in_job_id_order(client):
    """SQLite joins by nested loops: the table's query must drive from the metric's covering index (job ids in
    order, so each job's lookups land next to the previous one's) and look jobs and params up from there,
    whatever order its planner would choose by itself; the rows are those of the plain join."""
    from sqlalchemy import select

    from service.db.engine import refresh_statistics
    from service.db.models import Job
    from service.jobs import results

    factory = client.app.state.session_factory
    with factory.begin() as s:
        for i in range(30):
            jid = _run(s, f"r{i}", i % 3, i / 7, JobStatus.SUCCEEDED if i % 4 else JobStatus.PENDING)
            repo.append_metrics(s, jid, [(f"other{k}", 0, 1.0) for k in range(4)])  # as training curves do
    refresh_statistics(factory.kw["bind"])
    with factory() as s:
        conds = results.parse_filter("g!=2")
        q = results._run_query(s, "augment", conds, "m", ["g"], "last")
        conn = s.connection()
        assert " CROSS JOIN jobs " in str(q.compile(conn))
        compiled = q.compile(conn, compile_kwargs={"literal_binds": True})
        plan = [r[-1] for r in conn.exec_driver_sql("EXPLAIN QUERY PLAN " + str(compiled)).all()]
        assert "metric_summaries" in plan[0] and "INDEX" in plan[0], plan  # in the index's order
        assert "jobs" in plan[1] and "id=?" in plan[1], plan
        got = sorted(conn.execute(q).all())
        ids = {j for (j,) in s.execute(select(Job.id).where(Job.status == JobStatus.SUCCEEDED))}
        assert len(got) == len(ids) - sum(1 for i in range(30) if i % 4 and i % 3 == 2)
        assert all(row[0] in ids and row[1] != "2" for row in got)


def test_the_tables_asked_most_recently_are_built_when_the_server_starts(tmp_path):
    """A server records the tables it was asked for (off the request path: a table it builds, and one it serves
    from the cache at most hourly) and builds the most recent `warm_tables` of them when it starts again, so
    they are hits before anyone asks; a recorded query that no longer parses is skipped."""
    from datetime import timedelta

    from service.db.models import TableQuery, utcnow

    other = {"metric": "m", "kind": "augment", "filter": "g=1"}
    with TestClient(create_app(settings_for(tmp_path))) as c:
        with c.app.state.session_factory.begin() as s:
            for i in range(6):
                _run(s, f"r{i}", i % 2, float(i))
        first = c.get("/v1/results/table", params=Q).json()
        c.get("/v1/results/table", params=other)
        c.get("/v1/results/table", params=Q)  # served from the cache: not recorded again within the hour
    with TestClient(create_app(settings_for(tmp_path, warm_tables=0))) as c:  # the shutdown wrote the records
        cache = c.app.state.table_cache
        assert cache.warmed.wait(30) and not cache.entries
        with c.app.state.session_factory.begin() as s:
            asked = {r.query: r.asked_at for r in s.query(TableQuery)}
            assert len(asked) == 2
            assert max(asked, key=asked.__getitem__) == (
                '{"filter": [["g", "=", 1]], "group_by": [], "kind": "augment", "metric": "m", "reduce": "last"}'
            )
            s.add(TableQuery(key="0" * 64, query="{not json", asked_at=utcnow() + timedelta(days=1)))
    with TestClient(create_app(settings_for(tmp_path, warm_tables=2))) as c:
        cache = c.app.state.table_cache
        assert cache.warmed.wait(30)
        assert (cache.misses, len(cache.entries)) == (1, 1)  # the broken one skipped, then the newest: `other`
        store = c.get("/v1/health").json()["table_store"]
        assert store["runs"] == 6 and store["columns"] == 3  # `other`'s: m, g and the seed key
        c.get("/v1/results/table", params=other)
        assert (cache.hits, cache.misses) == (1, 1)
        assert c.get("/v1/results/table", params=Q).json() == first and cache.misses == 2


def test_a_table_asked_in_an_older_snapshot_reads_its_columns_as_new_as_the_store(postgres_cluster, tmp_path):
    """A caller whose transaction began before another request synced the store (REPEATABLE READ on
    PostgreSQL) asks a table over a column the store has not read yet: the store reads it in its own newer
    transaction, so the runs it already holds get their values (read in the caller's snapshot, the newer run
    would group as null, and its param would never be read again)."""
    from service.jobs import results

    settings = settings_for(tmp_path, database_url=postgres_cluster.create_database())
    with TestClient(create_app(settings)) as c:
        factory, cache = c.app.state.session_factory, c.app.state.table_cache
        with factory.begin() as s:
            _run(s, "a", 1, 0.5)
        with factory() as old:
            old.connection(execution_options={"isolation_level": "REPEATABLE READ"})
            assert repo.results_generation(old) is not None  # its snapshot is taken here
            with factory.begin() as s:
                _run(s, "bb", 2, 1.0)
            with factory() as s:  # the store syncs past the old snapshot, reading `m` only
                assert [r["n"] for r in cache.rows(s, "augment", [], "m", [])] == [2]
            rows = cache.rows(old, "augment", [], "m", ["g"])
            assert {r["g"]: r["n"] for r in rows} == {1: 1, 2: 1}
            assert results.table_rows(old, "augment", [], "m", ["g"]) == rows[:1]  # the snapshot's own view


def test_odd_params_and_seeds_aggregate_from_columns_as_in_sql(client):
    """Seeds of every JSON type (a list, a bool, a string, a float, null, an int beyond 64 bits), group values
    of mixed types and texts (1, 1.0, true, "1", a dict), a missing group param and a job of another kind: the
    served table equals the SQL reference's, bit for bit, and keeps each value's type."""
    from service.jobs import results

    factory, cache = client.app.state.session_factory, client.app.state.table_cache
    seeds = [[1, 2], True, "s", 2.5, None, 2**70, 3, 0]
    groups = [1, 1.0, True, "1", {"a": 1}, 1, None, "x"]
    with factory.begin() as s:
        for i, (seed, g) in enumerate(zip(seeds, groups, strict=True)):
            job, _ = repo.create_job(s, "augment" if i != 7 else "train", {"i": i}, f"h{i}", f"k{i}")
            params = {"seed": seed} | ({"g": g} if g is not None else {})
            repo.write_params(s, job.id, params)
            repo.append_metrics(s, job.id, [("m", 0, i / 3), ("m", 1, (i + 1) / 7)])
            repo.transition(s, job.id, [JobStatus.PENDING], JobStatus.SUCCEEDED, "done")
    for group_by in ([], ["g"]):
        for how in ("last", "best", "mean"):
            for text in ("", "g=1", "g!=1", 'g="1"', "g=null"):
                conditions = results.parse_filter(text)
                with factory() as s:
                    got = cache.rows(s, "augment", conditions, "m", group_by, how)
                    assert got == results.table_rows(s, "augment", conditions, "m", group_by, how), (group_by, text)
    with factory() as s:
        (row,) = cache.rows(s, "augment", [], "m", [])
    assert row["n"] == 7 and row["seeds"] == sorted([[1, 2], True, "s", 2.5, 2**70, 3], key=lambda x: (str(type(x)), x))
    with factory() as s:
        by_g = {json.dumps(r["g"]): r["n"] for r in cache.rows(s, "augment", [], "m", ["g"])}
    assert by_g == {"1": 2, "1.0": 1, "true": 1, '"1"': 1, '{"a": 1}': 1, "null": 1}
