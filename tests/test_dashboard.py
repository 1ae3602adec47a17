"""The web dashboard in a real browser (Debian's Chromium through Playwright) against a real server (uvicorn on
loopback, migrations, the dispatcher, the session's local Ray) running smoke-sized jobs.

SCOTS_SCREENSHOTS=1 also writes docs/dashboard-job.png and docs/dashboard-results.png."""

from __future__ import annotations

import os
import re
import shutil
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import httpx
import pytest
import uvicorn
from fastapi.testclient import TestClient
from service_helpers import AUTH, seed_comparison, settings_for

from service.api.app import create_app
from service.db import repo
from service.db.engine import make_engine, session_factory
from service.db.models import JobStatus
from service.local.server import ROOT, free_port
from service.settings import Settings

CHROMIUM = os.environ.get("SCOTS_CHROMIUM") or shutil.which("chromium") or shutil.which("chromium-browser")
try:
    from playwright.sync_api import Page, expect, sync_playwright
except ImportError:  # pragma: no cover - depends on the machine
    sync_playwright = None

needs_browser = pytest.mark.skipif(
    sync_playwright is None or CHROMIUM is None,
    reason="browser tests need Playwright (requirements.lock) and a Chromium binary (apt-get install chromium; "
    ".ci/run installs it)",
)

TOKEN = "dash-token"
GEN_YAML = "kind: generate\ndataset: pointmaze-medium-stitch-v0\nepisodes: 12\nseed: 11\nchunk_episodes: 4\n"
SHOTS = os.environ.get("SCOTS_SCREENSHOTS") == "1"


@dataclass
class Server:
    url: str
    data_dir: Path


@contextmanager
def serve(settings: Settings) -> Iterator[Server]:
    port = free_port()
    uv = uvicorn.Server(uvicorn.Config(create_app(settings), host="127.0.0.1", port=port, log_level="warning"))
    thread = threading.Thread(target=uv.run, daemon=True)
    thread.start()
    deadline = time.time() + 60
    while not uv.started:
        assert thread.is_alive() and time.time() < deadline, "the server did not start"
        time.sleep(0.05)
    try:
        yield Server(f"http://127.0.0.1:{port}", settings.data_dir)
    finally:
        uv.should_exit = True
        thread.join(timeout=60)


@pytest.fixture(scope="module")
def server(tmp_path_factory, ray_session):
    """A real uvicorn server (in a thread of this process) with the dispatcher on, over the session's Ray."""
    # one chunk at a time: a single Ray worker, warmed once, runs them all (cold workers cost most here)
    settings = settings_for(tmp_path_factory.mktemp("dash"), token=TOKEN, start_dispatcher=True, task_cpus=2.0)
    with serve(settings) as srv:
        yield srv


@pytest.fixture(scope="module")
def browser():
    with sync_playwright() as pw:
        b = pw.chromium.launch(executable_path=CHROMIUM, headless=True, args=["--no-sandbox"])
        yield b
        b.close()


@pytest.fixture
def page(browser, server):
    ctx = browser.new_context(viewport={"width": 1280, "height": 900})
    pg = ctx.new_page()
    pg.set_default_timeout(30_000)
    pg.goto(server.url + "/")
    yield pg
    ctx.close()


def set_token(page: Page, value: str) -> None:
    page.fill("#token", value)
    page.click("#token-form button[type=submit]")


def submit_text(page: Page, text: str) -> None:
    page.goto(page.url.split("#")[0] + "#/submit")
    page.fill("#spec-text", text)
    page.click("#submit")


def wait_job(url: str, job_id: str, timeout: float = 240) -> dict:
    t0 = time.time()
    while time.time() - t0 < timeout:
        job = httpx.get(f"{url}/v1/jobs/{job_id}").json()
        if job["status"] in ("SUCCEEDED", "FAILED", "CANCELLED"):
            return job
        time.sleep(0.3)
    raise AssertionError(f"job {job_id} did not finish")


@pytest.mark.parametrize("public", [True, False])
def test_page_and_spec_helper_without_a_browser(tmp_path, public):
    """The page is served (without the token even when reads are private); the helper turns YAML or JSON into
    the body of POST /v1/jobs and answers bad text with a 422; with private reads it needs the token."""
    with TestClient(create_app(settings_for(tmp_path, public_reads=public))) as c:
        page = c.get("/")
        assert page.status_code == 200 and "/dashboard/static/dashboard.js" in page.text
        assert "fetch(" in c.get("/dashboard/static/dashboard.js").text
        assert c.get("/dashboard/static/dashboard.css").status_code == 200
        headers = {} if public else AUTH
        if not public:
            assert c.post("/dashboard/spec", content=GEN_YAML).status_code == 401
        got = c.post("/dashboard/spec", content=GEN_YAML, headers=headers)
        assert got.status_code == 200 and got.json()["spec"]["episodes"] == 12
        wrapped = c.post("/dashboard/spec", content='{"spec": {"kind": "generate"}}', headers=headers)
        assert wrapped.json() == {"spec": {"kind": "generate"}}
        bad = c.post("/dashboard/spec", content="kind: [unclosed", headers=headers)
        assert bad.status_code == 422 and "not valid YAML" in bad.json()["detail"]
        assert c.post("/dashboard/spec", content="- a list", headers=headers).status_code == 422


@needs_browser
def test_submit_is_refused_without_the_token_and_shows_the_servers_422(page):
    submit_text(page, GEN_YAML)
    out = page.locator("#submit-out")
    expect(out).to_contain_text("Refused without a valid token")
    expect(out).to_contain_text("missing or wrong bearer token")
    set_token(page, "wrong")
    submit_text(page, GEN_YAML)
    expect(out).to_contain_text("Refused without a valid token")
    # the token lives in sessionStorage, never in the URL
    assert "wrong" not in page.url and page.evaluate("sessionStorage.getItem('scots-token')") == "wrong"
    set_token(page, TOKEN)
    submit_text(page, "kind: generate\ndataset: pointmaze-huge-stitch-v0\n")
    expect(out).to_contain_text("The server rejected the spec (422)")
    expect(out).to_contain_text("pointmaze-huge-stitch-v0")
    submit_text(page, "kind: [unclosed")
    expect(out).to_contain_text("not valid YAML")


@needs_browser
def test_job_list_updates_live_then_job_page_shows_stages_chunks_logs_and_the_plot(page, server):
    set_token(page, TOKEN)
    submit_text(page, GEN_YAML)
    link = page.locator("#submit-out a")
    expect(link).to_be_visible()
    job_id = link.inner_text()
    page.goto(server.url + "/#/jobs")
    page.evaluate("window.__notReloaded = true")
    status = page.locator(f'#jobs tr[data-job="{job_id}"] .status')
    first = status.inner_text()
    assert first in ("PENDING", "RUNNING"), first
    expect(status).to_have_text("SUCCEEDED", timeout=120_000)
    assert page.evaluate("window.__notReloaded") is True  # updated by polling, not by a reload

    job = httpx.get(f"{server.url}/v1/jobs/{job_id}").json()
    spec = {"kind": "augment", "dataset_id": job["result"]["dataset_id"], "profile": "smoke", "seed": 0}
    spec["replay_samples"] = 200
    aug = httpx.post(f"{server.url}/v1/jobs", json={"spec": spec}, headers={"Authorization": f"Bearer {TOKEN}"}).json()
    page.goto(f"{server.url}/#/jobs/{aug['id']}")
    expect(page.locator(".status").first).to_have_text("SUCCEEDED", timeout=180_000)
    for stage in ("train", "stitch", "refine", "finalize"):
        expect(page.locator(f'[data-stage="{stage}"]')).to_be_visible()
    expect(page.locator("#chunks tbody tr").first).to_be_visible()
    expect(page.locator("#log")).to_contain_text("finalize[0] done")
    img = page.locator("#artifacts img.artifact")
    expect(img).to_be_visible()
    page.wait_for_function(
        "() => { const i = document.querySelector('#artifacts img'); return i && i.naturalWidth > 0; }"
    )
    expect(page.locator("#artifacts a[download]").first).to_have_attribute(
        "href", re.compile(r"^/v1/artifacts/.+/download$")
    )
    if SHOTS:
        page.screenshot(path=str(ROOT / "docs" / "dashboard-job.png"), full_page=True)

    # the lineage: the augmented dataset <- the source dataset and the φ, stitcher and invdyn trained on it
    done = httpx.get(f"{server.url}/v1/jobs/{aug['id']}").json()
    src = job["result"]["dataset_id"]
    expect(page.locator("#lineage svg.lineage")).to_be_visible()
    for role in ("source", "phi", "stitcher", "invdyn", "data"):
        expect(page.locator(f'#lineage path.lineage-edge[data-role="{role}"]').first).to_be_attached()
    expect(page.locator("#lineage-mismatch")).to_have_count(0)
    page.goto(f"{server.url}/#/artifacts/{done['result']['dataset_id']}")
    expect(page.locator("#lineage .lineage-node")).to_have_count(5)  # itself, the source, φ, stitcher, invdyn
    page.locator(f'#lineage .lineage-node[data-artifact="{src}"] a.lineage-job').click()
    expect(page).to_have_url(re.compile(f"#/jobs/{job_id}$"))  # each box links to the job that made it
    expect(page.locator(".status").first).to_have_text("SUCCEEDED")

    # datasets: the generated and the augmented dataset's metrics side by side
    page.goto(f"{server.url}/#/datasets?a={job['result']['dataset_id']}&b={done['result']['dataset_id']}")
    metrics = page.locator("#metrics")
    expect(metrics.locator("thead th")).to_have_count(3)
    assert metrics.locator("tbody tr").count() > 3


def write_runs(server, kind: str, runs: dict[str, tuple[dict, str, float]]) -> None:
    """Finished runs (idempotency key -> params, metric, value), written straight into the server's database."""
    engine = make_engine(Settings(data_dir=server.data_dir, token=TOKEN).db_url)
    try:
        with session_factory(engine)() as s, s.begin():
            for key, (params, metric, value) in runs.items():
                job, _ = repo.create_job(s, kind, {"seeded": True}, key, key)
                repo.transition(s, job.id, [JobStatus.PENDING], JobStatus.SUCCEEDED, "seeded")
                repo.write_params(s, job.id, params)
                repo.append_metrics(s, job.id, [(metric, 0, value)])
    finally:
        engine.dispose()


def seed_runs(server) -> None:
    """Augment runs of three stitching betas x three seeds with one metric."""
    runs = {
        f"dash:{beta}:{seed}": ({"augment.stitch.beta": beta, "augment.seed": seed}, "dash/score", base + 0.05 * seed)
        for beta, base in ((0.5, 0.4), (1.0, 0.6), (2.0, 0.7))
        for seed in (0, 1, 2)
    }
    write_runs(server, "augment", runs)


@needs_browser
def test_results_page_builds_the_table_and_the_bar_chart(page, server):
    seed_runs(server)
    page.goto(server.url + "/#/results")
    page.fill("input[name=metric]", "dash/score")
    page.fill("input[name=group_by]", "augment.stitch.beta")
    page.click(".builder button[type=submit]")
    rows = page.locator("#results tbody tr")
    expect(rows).to_have_count(3)
    expect(rows.first).to_contain_text("0.5")
    expect(rows.first.locator("td").nth(3)).to_have_text("3")  # n
    expect(page.locator("#chart rect.chart-bar")).to_have_count(3)
    expect(page.locator("#chart line.errorbar")).to_have_count(3)
    href = page.locator('a.export[data-format="markdown"]').get_attribute("href")
    md = page.request.get(server.url + href).text()
    assert "| augment.stitch.beta | dash/score | n |" in md
    csv = page.request.get(server.url + page.locator('a.export[data-format="csv"]').get_attribute("href")).text()
    assert csv.startswith("augment.stitch.beta,metric,mean,std,n,seeds")
    if SHOTS:
        page.screenshot(path=str(ROOT / "docs" / "dashboard-results.png"), full_page=False)


def seed_evaluations(server) -> dict[int, str]:
    """Evaluate runs of one agent under two protocols that differ only in episodes per task."""
    from scots_core.evaluate import evaluation_plan

    fps = {n: evaluation_plan(None, "pointmaze-medium-v0", 1000, 1000, episodes=n).fingerprint for n in (10, 50)}
    runs = {}
    for episodes, fp in fps.items():
        for seed in (0, 1):
            params = {"agent": "dash-hd", "seed": seed, "eval.episodes": episodes}
            params |= {"eval.fingerprint": fp["hash"], "eval.fingerprint_fields": fp["fields"]}
            runs[f"fp:{episodes}:{seed}"] = (params, "dash/success", episodes / 100 + 0.1 * seed)
    write_runs(server, "evaluate", runs)
    return {n: fp["hash"] for n, fp in fps.items()}


@needs_browser
def test_the_table_builder_keeps_runs_of_different_protocols_apart_and_names_the_field(page, server):
    hashes = seed_evaluations(server)
    page.goto(server.url + "/#/results")
    page.fill("input[name=metric]", "dash/success")
    page.fill("input[name=group_by]", "agent")
    page.click(".builder button[type=submit]")
    rows = page.locator("#results tbody tr")
    expect(rows).to_have_count(2)
    expect(page.locator("#results thead th").nth(1)).to_have_text("fingerprint")
    expect(page.locator("#fingerprint-note")).to_contain_text("differ in episodes")
    for n, h in hashes.items():
        row = page.locator("#results tbody tr", has_text=h[:8])
        expect(row).to_contain_text(f"episodes={n}")
        expect(row.locator("td").nth(4)).to_have_text("2")  # n: the two seeds of that protocol only


@needs_browser
def test_private_reads_send_the_token_on_reads_too(browser, tmp_path):
    settings = settings_for(tmp_path, token=TOKEN, public_reads=False)
    with serve(settings) as srv:
        engine = make_engine(settings.db_url)
        try:
            with session_factory(engine)() as s, s.begin():
                job, _ = repo.create_job(s, "generate", {"seeded": True}, "h", "dash:private")
        finally:
            engine.dispose()
        ctx = browser.new_context()
        try:
            pg = ctx.new_page()
            pg.set_default_timeout(15_000)
            pg.goto(srv.url + "/")
            expect(pg.locator("#banner")).to_contain_text("Reads need the bearer token")
            expect(pg.locator(f'#jobs tr[data-job="{job.id}"]')).to_have_count(0)
            set_token(pg, TOKEN)
            expect(pg.locator(f'#jobs tr[data-job="{job.id}"] .status')).to_have_text("PENDING")
            expect(pg.locator("#banner")).to_be_hidden()
        finally:
            ctx.close()


@needs_browser
def test_a_refusal_answering_a_read_sent_before_the_token_is_not_shown(browser, tmp_path):
    # a poll sent without the token and answered 401 after the token was set must not bring the banner back
    settings = settings_for(tmp_path, token=TOKEN, public_reads=False)
    with serve(settings) as srv:
        ctx = browser.new_context()
        try:
            pg = ctx.new_page()
            pg.set_default_timeout(15_000)
            held: list = []

            def hold_tokenless(route):
                if "authorization" in route.request.headers:
                    route.continue_()
                else:
                    held.append(route)

            pg.goto(srv.url + "/")
            expect(pg.locator("#banner")).to_contain_text("Reads need the bearer token")
            pg.route("**/v1/jobs*", hold_tokenless)
            for _ in range(150):  # the jobs view retries a failed load within 5 s
                if held:
                    break
                pg.wait_for_timeout(100)
            assert held, "no tokenless poll was sent"
            set_token(pg, TOKEN)
            expect(pg.locator("#banner")).to_be_hidden()
            expect(pg.locator("#jobs")).to_be_visible()
            with pg.expect_response(lambda r: r.status == 401):
                for route in held:
                    route.continue_()  # the stale poll reaches the server without the token: 401
            pg.wait_for_timeout(200)  # its handler runs after the response event
            expect(pg.locator("#banner")).to_be_hidden()
        finally:
            ctx.close()


def seed_compare(server) -> dict[str, str]:
    """`service_helpers.seed_comparison` in the served database; returns name -> evaluation job id."""
    engine = make_engine(Settings(data_dir=server.data_dir, token=TOKEN).db_url)
    try:
        with session_factory(engine)() as s, s.begin():
            return seed_comparison(s)
    finally:
        engine.dispose()


@needs_browser
def test_compare_view_from_the_jobs_list_and_from_a_table_cell(page, server):
    ids = seed_compare(server)
    page.goto(server.url + "/#/jobs?kind=evaluate")
    for name in ("cmp:10:0", "cmp:50:0"):
        page.locator(f'#jobs tr[data-job="{ids[name]}"] input.pick').check()
    expect(page.locator("#compare-selected")).to_have_text("Compare selected (2)")
    page.click("#compare-selected")
    expect(page).to_have_url(re.compile("#/compare\\?ids="))
    # the configs, differences only: the episodes and the checkpoint, not the seed they share
    config = page.locator("#compare-config")
    expect(config.locator('tr[data-key="episodes"] td').nth(1)).to_have_text("10")
    expect(config.locator('tr[data-key="episodes"] td').nth(2)).to_have_text("50")
    expect(config.locator('tr[data-key="seed"]')).to_have_count(0)
    # every task's success, per run
    tasks = page.locator("#compare-tasks")
    expect(tasks.locator("tbody tr")).to_have_count(6)  # 5 tasks and the overall row
    expect(tasks.locator('tr[data-task="3"] td').nth(1)).to_have_text("0.3000")
    # the training curves of the train job behind each evaluation, overlaid
    expect(page.locator('#compare-curves svg.curve[data-metric="train/loss"] polyline.curve-line')).to_have_count(2)
    # the fingerprints: the differing field is named
    expect(page.locator("#fingerprint-summary")).to_contain_text("differ in episodes")
    expect(page.locator('#compare-fingerprints tr.differs[data-field="episodes"]')).to_have_count(1)

    # a table cell's runs: the seeds of one protocol
    page.goto(server.url + "/#/results?metric=eval/success&group_by=agent&filter=agent=dash-cmp&kind=evaluate")
    expect(page.locator("#results tbody tr")).to_have_count(2)
    page.locator("#results tbody tr", has_text="episodes=50").locator("a.compare-cell").click()
    expect(page).to_have_url(re.compile("#/compare\\?ids="))
    expect(page.locator("h2")).to_have_text("Compare 2 runs")
    expect(page.locator('#compare-config tr[data-key="seed"]')).to_have_count(1)
    expect(page.locator("#fingerprint-summary")).to_have_text("One protocol fingerprint for all of them")
    assert set(page.url.split("ids=")[1].split(",")) == {ids["cmp:50:0"], ids["cmp:50:1"]}


@needs_browser
def test_a_sweep_page_shows_which_cells_were_reused_and_the_jobs_list_pages_on_the_server(page, server):
    engine = make_engine(Settings(data_dir=server.data_dir, token=TOKEN).db_url)
    try:
        with session_factory(engine)() as s, s.begin():
            old, _ = repo.create_job(s, "sweep", {"kind": "sweep"}, "sw", "dash:sweep")
            new, _ = repo.create_job(s, "sweep", {"kind": "sweep"}, "sw", "dash:sweep#2")
            kept, _ = repo.create_job(s, "generate", {"seeded": True}, "g0", "dash:sweep/0", old.id)
            failed, _ = repo.create_job(s, "generate", {"seeded": True}, "g1", "dash:sweep/1", old.id)
            rerun, _ = repo.create_job(s, "generate", {"seeded": True}, "g1", "dash:sweep#2/1", new.id)
            for j, to in ((kept, JobStatus.SUCCEEDED), (failed, JobStatus.FAILED), (rerun, JobStatus.SUCCEEDED)):
                repo.transition(s, j.id, [JobStatus.PENDING], to, "seeded")
            repo.add_sweep_member(s, old.id, 0, kept.id, False)
            repo.add_sweep_member(s, old.id, 1, failed.id, False)
            repo.add_sweep_member(s, new.id, 0, kept.id, True)
            repo.add_sweep_member(s, new.id, 1, rerun.id, False)
            for i in range(120):  # enough jobs for three pages
                repo.create_job(s, "generate", {"seeded": True}, f"p{i}", f"dash:page:{i}")
            new_id, kept_id, rerun_id, old_id = new.id, kept.id, rerun.id, old.id
    finally:
        engine.dispose()
    page.goto(f"{server.url}/#/jobs/{new_id}")
    expect(page.locator("#reuse-summary")).to_have_text(
        "1 of 2 cells reused from earlier succeeded jobs; 1 run by this sweep"
    )
    expect(page.locator(f'#children tr[data-child="{kept_id}"]')).to_have_attribute("data-reused", "true")
    expect(page.locator(f'#children tr[data-child="{kept_id}"] td.source')).to_contain_text(old_id)
    expect(page.locator(f'#children tr[data-child="{rerun_id}"] td.source')).to_have_text("run by this sweep")

    page.goto(server.url + "/#/jobs?kind=generate")
    expect(page.locator("#jobs tbody tr")).to_have_count(50)
    expect(page.locator("#page-info")).to_have_text("page 1, 50 jobs")
    first = page.locator("#jobs tbody tr").first.get_attribute("data-job")
    page.click("#next-page")
    expect(page.locator("#page-info")).to_have_text("page 2, 50 jobs")
    expect(page.locator(f'#jobs tr[data-job="{first}"]')).to_have_count(0)
    page.click("#prev-page")
    expect(page.locator("#page-info")).to_have_text("page 1, 50 jobs")
    expect(page.locator("#jobs tbody tr").first).to_have_attribute("data-job", first)
