"""Benchmark the service against its floor, side by side in one run, with the dispatcher on (as users run it).

- The floor: bench/bare_app.py (bare FastAPI + one pooled DB connection per thread, one SELECT by id) served
  by the same uvicorn from the same venv, on the same database.
- Saturation: `wrk -t1 -c100 -d10s` of `GET /v1/jobs/{id}` (req/s), service and floor.
- Paced: `hey -z 20s -c 100 -q 2` (100 clients polling at 2 req/s each): p99 and errors, service and floor.
- The ablation table (`GET /v1/results/table`, grouped by one param over `--runs` runs of 7 metric rows each):
  built from scratch (a query not asked before: aggregated from the column store), after a write (one run's
  metric written before each request: the store reads that job again, the table is aggregated anew), warm
  (repeated), after a restart (a server started anew on the same database builds the tables asked most
  recently before; the first request once it has), and cold (the first table of a server started with
  `SCOTS_WARM_TABLES=0`: the store reads the jobs and the table's columns inside the request).
- The jobs list's first page (`GET /v1/jobs?limit=50`, unfiltered and filtered by kind and status) over those runs.
- The dashboard's jobs page (`/#/jobs`) in headless Chromium (Playwright, Debian's `chromium`): from navigation
  in a fresh browser context until its first page's 50 rows are in the DOM.
- Ray: the same 4 stitching chunks on a local Ray of 1 and then 2 CPUs (bit-identical outputs checked).

Load generators: Debian's `wrk` and `hey` (apt-get install wrk hey), on loopback. Prints a table and writes
bench/results/speed/service.json (service_postgresql.json with --database postgresql). Usage:
    .venv/bin/python bench/bench_service.py [--database sqlite|postgresql] [--runs 100000] [--skip-ray]
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import re
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import httpx
import numpy as np
from benchio import save
from rich.console import Console
from rich.table import Table

from service.local.server import free_port, local_server

TOKEN = "bench"
ROOT = Path(__file__).resolve().parent.parent
TARGETS = {
    "saturation_ratio_min": 0.5,
    "paced_p99_ratio_max": 2.0,
    "table_ms_max": 100.0,  # at 100k runs
    "jobs_page_ms_max": 50.0,
    "dashboard_first_page_ms_max": 1000.0,
    "ray_speedup_min": 1.8,
}
METRIC_STEPS = 7  # metric rows per run: 100k runs -> 700k rows
PAGE = 50  # the dashboard's jobs per page
TABLE = {"metric": "data/coverage", "group_by": "augment.stitch.beta", "kind": "augment"}  # the table timed


def seed_runs(db_url: str, runs: int) -> str:
    """`runs` finished augment jobs with params and metrics, inserted in bulk into a migrated database; returns
    the id of one of them (the job the status benchmarks poll)."""
    from sqlalchemy import text

    from service.db import repo
    from service.db.engine import make_engine, session_factory
    from service.db.migrate import upgrade_head
    from service.db.models import Job, JobStatus, Param, utcnow

    upgrade_head(db_url)
    engine = make_engine(db_url)
    rng = np.random.default_rng(0)
    jobs, params, metrics = [], [], {}
    for i in range(runs):
        beta, seed = [0, 1, 2, 4, 8][i % 5], i // 5
        jid = repo.new_id()
        spec = {"kind": "augment", "profile": "cpu", "seed": seed, "stitch": {"beta": beta}}
        now = utcnow()
        jobs.append(
            dict(
                id=jid, kind="augment", status=JobStatus.SUCCEEDED, spec=spec, config_hash=f"{i:064x}",
                idempotency_key=f"key{i}", parent_id=None, message="done", result={"artifacts": []},
                cancel_requested=False, created_at=now, started_at=now, finished_at=now,
            )
        )  # fmt: skip
        for key, value in {"augment.stitch.beta": beta, "augment.seed": seed, "profile": "cpu"}.items():
            params.append(dict(job_id=jid, key=key, value=json.dumps(value)))
        coverage = [("data/coverage", s, float(rng.random())) for s in range(5)]
        metrics[jid] = [*coverage, ("data/size", 0, 1000.0), ("s", 0, 1.0)]
    factory = session_factory(engine)
    with factory.begin() as s:
        for model, rows in ((Job, jobs), (Param, params)):
            for start in range(0, len(rows), 5000):
                s.execute(model.__table__.insert(), rows[start : start + 5000])
    ids = list(metrics)
    for start in range(0, len(ids), 5000):  # the service's own write path: metric rows and their summaries
        with factory.begin() as s:  # in batches: one session's identity map would hold every row
            if engine.dialect.name == "sqlite":  # the seeding's own connection: a page cache the indexes fit in
                s.execute(text("PRAGMA cache_size=-262144"))
            for jid in ids[start : start + 5000]:
                repo.append_metrics(s, jid, metrics[jid])
    engine.dispose()
    return str(jobs[len(jobs) // 2]["id"])


def wait_up(url: str, proc: subprocess.Popen[bytes], what: str, timeout: float = 120) -> None:
    deadline = time.time() + timeout
    while time.time() < deadline:
        try:
            if httpx.get(f"{url}/v1/health", timeout=1).status_code == 200:
                return
        except httpx.HTTPError:
            pass
        if proc.poll() is not None:
            break
        time.sleep(0.2)
    raise RuntimeError(f"{what} did not come up")


@contextmanager
def bare_app(db_url: str) -> Iterator[str]:
    port = free_port()
    env = {**os.environ, "BARE_DATABASE_URL": db_url, "PYTHONPATH": str(ROOT)}
    proc = subprocess.Popen([sys.executable, str(ROOT / "bench" / "bare_app.py"), "--port", str(port)], env=env)
    url = f"http://127.0.0.1:{port}"
    try:
        wait_up(url, proc, "bench/bare_app.py")
        yield url
    finally:
        proc.terminate()
        proc.wait(30)


def saturation(url: str, seconds: int, connections: int) -> dict[str, float]:
    """wrk -t1 -c<connections> -d<seconds>s: requests/s, and the non-2xx responses and socket errors."""
    out = subprocess.run(
        ["wrk", "-t1", f"-c{connections}", f"-d{seconds}s", "--timeout", "10s", url],
        capture_output=True, text=True, check=True,
    ).stdout  # fmt: skip
    rps = float(re.search(r"Requests/sec:\s+([\d.]+)", out).group(1))  # type: ignore[union-attr]
    non2xx = re.search(r"Non-2xx or 3xx responses:\s+(\d+)", out)
    sock = re.search(r"Socket errors: connect (\d+), read (\d+), write (\d+), timeout (\d+)", out)
    errors = (int(non2xx.group(1)) if non2xx else 0) + (sum(map(int, sock.groups())) if sock else 0)
    return {"requests_per_s": rps, "errors": errors}


def paced(url: str, seconds: int, clients: int, rate: float) -> dict[str, float]:
    """hey -z <seconds>s -c <clients> -q <rate>: latency percentiles (ms) and errors (non-200 or failed)."""
    out = subprocess.run(
        ["hey", "-z", f"{seconds}s", "-c", str(clients), "-q", str(rate), "-t", "20", url],
        capture_output=True, text=True, check=True,
    ).stdout  # fmt: skip
    pct = {int(p): float(v) * 1e3 for p, v in re.findall(r"(\d+)%+ in ([\d.]+) secs", out)}
    codes = {int(c): int(n) for c, n in re.findall(r"\[(\d+)\]\s+(\d+) responses", out)}
    errors_section = out.split("Error distribution:")[1] if "Error distribution:" in out else ""
    failed = sum(int(n) for n in re.findall(r"\[(\d+)\]", errors_section))
    ok = codes.get(200, 0)
    return {
        "p50_ms": pct.get(50, float("nan")),
        "p99_ms": pct.get(99, float("nan")),
        "requests": ok + sum(n for c, n in codes.items() if c != 200) + failed,
        "errors": sum(n for c, n in codes.items() if c != 200) + failed,
    }


def table_query(url: str, db_url: str, runs: int, repeats: int = 7) -> dict[str, dict[str, float]]:
    """`GET /v1/results/table` built from scratch (a query not asked before: each request filters by another
    value no run has, so it reads every run), after a write (one run's metric written through `repo` before
    each request, as a running sweep writes: the cached table re-reads that run alone) and warm (repeated)."""
    from sqlalchemy import select

    from service.db import repo
    from service.db.engine import make_engine, session_factory
    from service.db.models import Job

    engine = make_engine(db_url)
    factory = session_factory(engine)
    with factory() as s:
        some = list(s.scalars(select(Job.id).where(Job.kind == "augment").limit(1000)))
    rng = np.random.default_rng(1)
    out = {}
    try:
        with httpx.Client(base_url=url, timeout=120) as client:
            for name in ("first", "after_write", "warm"):
                times = []
                for k in range(repeats):
                    query = TABLE | {"filter": f"augment.stitch.beta!={1000 + k}"} if name == "first" else TABLE
                    if name == "after_write":
                        with factory.begin() as s:
                            repo.append_metrics(s, str(rng.choice(some)), [("data/coverage", 10 + k, 0.5)])
                    t0 = time.perf_counter()
                    r = client.get("/v1/results/table", params=query)
                    times.append((time.perf_counter() - t0) * 1e3)
                    assert r.status_code == 200 and sum(row["n"] for row in r.json()) == runs, r.text[:300]
                out[name] = {
                    "median_ms": statistics.median(times),
                    "min_ms": min(times),
                    "first_ms": times[0],
                    "repeats": repeats,
                }
    finally:
        engine.dispose()
    return out


def _first_table(client: httpx.Client, runs: int) -> float:
    """ms of one `GET /v1/results/table` of `TABLE` on `client`'s open connection, checked to hold every run."""
    t0 = time.perf_counter()
    r = client.get("/v1/results/table", params=TABLE)
    ms = (time.perf_counter() - t0) * 1e3
    assert r.status_code == 200 and sum(row["n"] for row in r.json()) == runs, r.text[:300]
    return ms


def table_after_restart(url: str, runs: int, timeout: float = 300) -> dict[str, float]:
    """The table `table_query` asked, asked again from a server started anew on the same database, once the
    tables asked most recently before are built (`/v1/health`'s `tables_warm`): the first request's time (on
    a connection already open, as `table_query`'s), and how long the wait for the tables was after the server
    first answered."""
    with httpx.Client(base_url=url, timeout=120) as client:
        t0 = time.perf_counter()
        while not client.get("/v1/health").json().get("tables_warm"):
            if time.perf_counter() - t0 > timeout:
                raise TimeoutError("the restarted server did not build its tables")
            time.sleep(0.05)
        waited = time.perf_counter() - t0
        ms = _first_table(client, runs)
    return {"median_ms": ms, "min_ms": ms, "repeats": 1, "waited_for_tables_s": waited}


def table_cold(url: str, runs: int) -> dict[str, float]:
    """The first table of a server that has read nothing of the results (started with `SCOTS_WARM_TABLES=0`):
    the column store reads the succeeded jobs, the param keys and the table's columns from the database
    inside the request, on a connection already open."""
    with httpx.Client(base_url=url, timeout=120) as client:
        assert client.get("/v1/health").json()["table_store"]["generation"] is None
        ms = _first_table(client, runs)
    return {"median_ms": ms, "min_ms": ms, "repeats": 1}


def jobs_first_page(url: str, repeats: int = 15) -> dict[str, dict[str, float]]:
    """Median / max ms of the jobs list's first page, unfiltered and filtered (kind + status)."""
    out = {}
    with httpx.Client(base_url=url, timeout=60) as client:
        for name, extra in (("all", {}), ("kind_status", {"kind": "augment", "status": "SUCCEEDED"})):
            params = {"limit": PAGE, **extra}
            client.get("/v1/jobs", params=params)  # warm-up
            times = []
            for _ in range(repeats):
                t0 = time.perf_counter()
                r = client.get("/v1/jobs", params=params)
                times.append((time.perf_counter() - t0) * 1e3)
                assert r.status_code == 200 and len(r.json()["jobs"]) == PAGE and r.json()["next_page_token"], r.text
            out[name] = {"median_ms": statistics.median(times), "max_ms": max(times), "repeats": repeats}
    return out


def dashboard_first_page(url: str, repeats: int = 5) -> dict[str, float | str] | None:
    """ms from navigating a fresh browser context to `/#/jobs` until its first page's rows are in the DOM
    (the first context's time is the cold one: the static files come from the server, not the cache)."""
    chromium = os.environ.get("SCOTS_CHROMIUM") or shutil.which("chromium") or shutil.which("chromium-browser")
    try:
        from playwright.sync_api import sync_playwright
    except ImportError:
        return None
    if chromium is None:
        return None
    times = []
    with sync_playwright() as pw:
        browser = pw.chromium.launch(executable_path=chromium, headless=True, args=["--no-sandbox"])
        try:
            for _ in range(repeats):
                ctx = browser.new_context(viewport={"width": 1280, "height": 900})
                page = ctx.new_page()
                t0 = time.perf_counter()
                page.goto(url + "/#/jobs")
                page.wait_for_function(f"document.querySelectorAll('#jobs tbody tr').length === {PAGE}", timeout=30_000)
                times.append((time.perf_counter() - t0) * 1e3)
                assert page.locator("#page-info").inner_text() == f"page 1, {PAGE} jobs"
                ctx.close()
        finally:
            browser.close()
    return {"median_ms": statistics.median(times), "cold_ms": times[0], "max_ms": max(times), "repeats": repeats}


def measure_http(url: str, job_id: str, args: argparse.Namespace) -> dict[str, dict[str, float]]:
    target = f"{url}/v1/jobs/{job_id}"
    assert httpx.get(target, timeout=10).status_code == 200
    subprocess.run(["wrk", "-t1", "-c10", "-d2s", target], capture_output=True, check=True)  # warm-up
    return {
        "saturation": saturation(target, args.duration, args.connections),
        "paced": paced(target, args.paced_duration, args.clients, args.rate),
    }


def _digest(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def stitch_scaling(data: Path) -> dict[str, float | bool | str]:
    """The same stitching chunks on a local Ray with 1 and then 2 CPUs (tasks of 1 CPU each), after every worker
    built its pool: wall time, the warm-up (pool build) time, and whether both runs wrote the same bytes."""
    import ray

    from scots_core.augment import chunk_ranges, train_models
    from scots_core.config import augment_spec
    from scots_core.datasets import load_npz
    from workers.tasks import augment_stitch

    spec = augment_spec(
        "smoke",
        0,
        {
            "stitch": {
                "num_train": 400,
                "num_val": 0,
                "segments": 40,
                "chunk_trajectories": 100,
                "knn_backend": "faiss",
                "max_pool": 300_000,
            }
        },
    )
    spec = spec.model_copy(update={"threads": 1})
    ck = Path(tempfile.mkdtemp()) / "ck"
    dataset = data / "pointmaze-medium-stitch-v0.npz"
    if not dataset.exists():  # generated once (OGBench's protocol, 1000 episodes) and kept in --data
        print(f"{dataset} missing: generating it (1000 episodes)")
        workers = str(len(os.sched_getaffinity(0)))
        scots = str(Path(sys.executable).parent / "scots")
        cmd = [scots, "generate", dataset.stem, "--out", str(data), "--episodes", "1000", "--workers", workers]
        subprocess.run(cmd, check=True)
    train_models(load_npz(dataset), spec, ck)
    out: dict[str, float | bool | str] = {"dataset": dataset.name, "episodes": int(load_npz(dataset).num_episodes)}
    digests: dict[int, list[str]] = {}
    for cpus in (1, 2):
        ray.init(address="local", num_cpus=cpus, include_dashboard=False, log_to_driver=False)
        task = ray.remote(num_cpus=1, max_retries=0)(augment_stitch)
        # one warm-up task per worker, concurrently: each worker process embeds the pool and builds its index
        # once (workers.tasks._pool) and keeps it for every later chunk of the job; the timed chunks then
        # measure the stitching itself on 1 and on 2 workers
        warm = [
            task.remote(str(dataset), spec.model_dump(mode="json"), str(ck), 0, 1, str(ck / f"warm{i}.npy"))
            for i in range(cpus)
        ]
        t_warm = time.perf_counter()
        ray.get(warm)
        out[f"workers_{cpus}_warmup_s"] = time.perf_counter() - t_warm
        t0 = time.perf_counter()
        parts = [(first, count, ck / f"w{cpus}_p{first}.npy") for first, count in chunk_ranges(spec)]
        refs = [
            task.remote(str(dataset), spec.model_dump(mode="json"), str(ck), first, count, str(path))
            for first, count, path in parts
        ]
        ray.get(refs, timeout=3600)
        out[f"workers_{cpus}_s"] = time.perf_counter() - t0
        digests[cpus] = [_digest(p) for _, _, p in parts if p.exists()]
        ray.shutdown()
    out["speedup_2_over_1"] = float(out["workers_1_s"]) / float(out["workers_2_s"])
    out["bit_identical"] = digests[1] == digests[2] and len(digests[1]) > 0
    shutil.rmtree(ck.parent, ignore_errors=True)
    return out


@contextmanager
def paused(groups: list[int]) -> Iterator[None]:
    """SIGSTOP the given process groups (a long training sharing the machine) for the timed part, SIGCONT after."""
    import signal

    for g in groups:
        os.killpg(g, signal.SIGSTOP)
    try:
        yield
    finally:
        for g in groups:
            os.killpg(g, signal.SIGCONT)


@contextmanager
def database(kind: str, data_dir: Path) -> Iterator[str]:
    if kind == "sqlite":
        yield f"sqlite:///{data_dir / 'scots.db'}"
        return
    from service.local.postgres import start_local_postgres

    pg = start_local_postgres(durable=True)
    try:
        yield pg.create_database("bench")
    finally:
        pg.stop()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--database", choices=["sqlite", "postgresql"], default="sqlite")
    parser.add_argument("--runs", type=int, default=100_000)
    parser.add_argument("--duration", type=int, default=10, help="wrk seconds")
    parser.add_argument("--connections", type=int, default=100, help="wrk connections")
    parser.add_argument("--paced-duration", type=int, default=20, help="hey seconds")
    parser.add_argument("--clients", type=int, default=100, help="hey clients")
    parser.add_argument("--rate", type=float, default=2.0, help="hey requests/s per client")
    parser.add_argument("--skip-ray", action="store_true", help="leave out the Ray stitching scaling")
    parser.add_argument("--data", type=Path, default=ROOT / "runs" / "data")
    parser.add_argument("--out", type=Path, default=None)
    parser.add_argument(
        "--pause-group",
        type=int,
        action="append",
        default=[],
        help="process group to SIGSTOP while timing (seeding runs beside it); repeatable",
    )
    args = parser.parse_args()
    for tool in ("wrk", "hey"):
        if shutil.which(tool) is None:
            sys.exit(f"{tool} not found: apt-get install -y wrk hey")
    out_path = args.out or ROOT / "bench" / "results" / "speed" / (
        "service.json" if args.database == "sqlite" else f"service_{args.database}.json"
    )
    data_dir = Path(tempfile.mkdtemp(prefix="scots-bench-"))
    with database(args.database, data_dir) as db_url:
        t0 = time.perf_counter()
        job_id = seed_runs(db_url, args.runs)
        t_seed = time.perf_counter() - t0
        with paused(args.pause_group):
            with bare_app(db_url.replace("+psycopg", "")) as url:
                bare = measure_http(url, job_id, args)
            with local_server(data_dir, TOKEN, extra_env={"SCOTS_DATABASE_URL": db_url}) as server:
                assert httpx.get(f"{server.url}/v1/health").json()["dispatcher"] is True
                service = measure_http(server.url, job_id, args)
                table = table_query(server.url, db_url, args.runs)
                jobs_page = jobs_first_page(server.url)
                dashboard = dashboard_first_page(server.url)
            with local_server(data_dir, TOKEN, extra_env={"SCOTS_DATABASE_URL": db_url}) as server:
                table["after_restart"] = table_after_restart(server.url, args.runs)
            cold_env = {"SCOTS_DATABASE_URL": db_url, "SCOTS_WARM_TABLES": "0"}
            with local_server(data_dir, TOKEN, extra_env=cold_env) as server:
                table["cold"] = table_cold(server.url, args.runs)
    shutil.rmtree(data_dir, ignore_errors=True)
    first = {"bare_app": bare, "service": service, "results_table_ms": table, "jobs_page": jobs_page}
    print(json.dumps(first | {"dashboard": dashboard}))  # before the Ray part
    with paused(args.pause_group):
        scaling = None if args.skip_ray else stitch_scaling(args.data)
    sat_ratio = service["saturation"]["requests_per_s"] / bare["saturation"]["requests_per_s"]
    p99_ratio = service["paced"]["p99_ms"] / bare["paced"]["p99_ms"]
    result = {
        "database": args.database,
        "cpus": sorted(os.sched_getaffinity(0)),
        "runs": args.runs,
        "metric_rows": args.runs * METRIC_STEPS,
        "seed_runs_s": t_seed,
        "dispatcher": True,
        "bare_app": bare,
        "service": service,
        "saturation_ratio": sat_ratio,
        "paced_p99_ratio": p99_ratio,
        "results_table_ms": table,
        "jobs_first_page_ms": jobs_page,
        "dashboard_first_page_ms": dashboard,
        "stitch_scaling": scaling,
        "targets": TARGETS,
        "met": {
            "saturation": sat_ratio >= TARGETS["saturation_ratio_min"],
            "paced_p99": p99_ratio <= TARGETS["paced_p99_ratio_max"] and service["paced"]["errors"] == 0,
            "table_first": table["first"]["median_ms"] <= TARGETS["table_ms_max"],
            "table_after_write": table["after_write"]["median_ms"] <= TARGETS["table_ms_max"],
            "table_warm": table["warm"]["median_ms"] <= TARGETS["table_ms_max"],
            "table_after_restart": table["after_restart"]["median_ms"] <= TARGETS["table_ms_max"],
            "table_cold": table["cold"]["median_ms"] <= TARGETS["table_ms_max"],
            "jobs_page": max(v["median_ms"] for v in jobs_page.values()) <= TARGETS["jobs_page_ms_max"],
            "dashboard": None
            if dashboard is None
            else float(dashboard["median_ms"]) <= TARGETS["dashboard_first_page_ms_max"],
            "ray": None if scaling is None else float(scaling["speedup_2_over_1"]) >= TARGETS["ray_speedup_min"],
        },
    }
    t = Table(title=f"service vs bare FastAPI app ({args.database}, dispatcher on, CPUs {result['cpus']})")
    for col in ("measure", "service", "bare app", "ratio", "target"):
        t.add_column(col, justify="left" if col == "measure" else "right")
    s_sat, b_sat = service["saturation"], bare["saturation"]
    t.add_row(
        f"wrk -c{args.connections} GET /v1/jobs/{{id}} req/s",
        f"{s_sat['requests_per_s']:.0f}",
        f"{b_sat['requests_per_s']:.0f}",
        f"{sat_ratio:.0%}",
        ">= 50 %",
    )
    s_p, b_p = service["paced"], bare["paced"]
    t.add_row(
        f"hey -c{args.clients} -q{args.rate:g} p99 ms (errors)",
        f"{s_p['p99_ms']:.1f} ({s_p['errors']})",
        f"{b_p['p99_ms']:.1f} ({b_p['errors']})",
        f"{p99_ratio:.2f}x",
        "<= 2x, 0 errors",
    )
    for name in ("first", "after_write", "warm", "after_restart", "cold"):
        t.add_row(
            f"results table {name.replace('_', ' ')}, {args.runs} runs / {args.runs * METRIC_STEPS} metric rows (ms)",
            f"{table[name]['median_ms']:.1f}",
            "",
            "",
            f"<= {TARGETS['table_ms_max']:.0f} ms",
        )
    for name, v in jobs_page.items():
        label = "GET /v1/jobs?limit=50" + ("" if name == "all" else "&kind=augment&status=SUCCEEDED")
        t.add_row(f"{label} (median / max ms)", f"{v['median_ms']:.1f} / {v['max_ms']:.1f}", "", "", "<= 50 ms")
    if dashboard is not None:
        t.add_row(
            "dashboard #/jobs first page in Chromium (median / cold ms)",
            f"{dashboard['median_ms']:.0f} / {dashboard['cold_ms']:.0f}",
            "",
            "",
            "<= 1000 ms",
        )
    if scaling is not None:
        t.add_row(
            "stitching 4 chunks, 1 -> 2 Ray workers (s)",
            f"{scaling['workers_1_s']:.1f} -> {scaling['workers_2_s']:.1f}",
            "",
            f"{scaling['speedup_2_over_1']:.2f}x" + ("" if scaling["bit_identical"] else " (bytes differ!)"),
            ">= 1.8x, bit-identical",
        )
    Console().print(t)
    save(out_path, result)


if __name__ == "__main__":
    main()
