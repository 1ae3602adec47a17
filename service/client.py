"""`scots-client`: submit job specs, follow them, fetch logs, artefacts and results tables over HTTP.

Server URL and token come from --url/--token or SCOTS_URL/SCOTS_TOKEN. `submit --follow` and `status`
exit 0 when the job succeeded and 1 when it failed or was cancelled.
"""

from __future__ import annotations

import json
import os
import time
from pathlib import Path
from typing import Annotated, Any, NoReturn

import httpx
import typer
import yaml
from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn
from rich.table import Table

app = typer.Typer(add_completion=False, no_args_is_help=True, help="Client of the SCoTS experiment service")
results_app = typer.Typer(no_args_is_help=True, help="Results and ablation tables")
artifacts_app = typer.Typer(no_args_is_help=True, help="Artefacts and datasets")
app.add_typer(results_app, name="results")
app.add_typer(artifacts_app, name="artifacts")
console = Console()
err_console = Console(stderr=True)
TERMINAL = {"SUCCEEDED", "FAILED", "CANCELLED"}

UrlOpt = Annotated[str, typer.Option("--url", envvar="SCOTS_URL", help="Server URL")]
TokenOpt = Annotated[str | None, typer.Option("--token", envvar="SCOTS_TOKEN", help="Bearer token")]


def _client(url: str, token: str | None) -> httpx.Client:
    headers = {"Authorization": f"Bearer {token}"} if token else {}
    return httpx.Client(base_url=url.rstrip("/"), headers=headers, timeout=60)


def _fail(message: str, code: int = 2) -> NoReturn:
    Console(stderr=True).print(f"[bold red]error:[/] {message}")
    raise typer.Exit(code)


def _check(resp: httpx.Response) -> Any:
    if resp.status_code >= 400:
        try:
            detail = resp.json().get("detail", resp.text)
        except ValueError:
            detail = resp.text
        _fail(f"HTTP {resp.status_code}: {detail}")
    ctype = resp.headers.get("content-type", "")
    return resp.json() if ctype.startswith("application/json") else resp.text


def _exit_for(job: dict[str, Any]) -> None:
    raise typer.Exit(0 if job["status"] == "SUCCEEDED" else 1)


def _job_label(job: dict[str, Any]) -> str:
    return " ".join(str(x) for x in (job["kind"], job["spec"].get("agent", ""), job["id"][:6]) if x)


def _progress_line(job: dict[str, Any]) -> str:
    stages = " ".join(f"{stage} {p['succeeded']}/{p['total']}" for stage, p in job["progress"].items())
    return (
        f"{_job_label(job)}: {job['status']}"
        + (f" ({job['message']})" if job.get("message") else "")
        + (f" [{stages}]" if stages else "")
    )


def follow_job(client: httpx.Client, job_id: str, poll: float = 1.0) -> dict[str, Any]:
    """Until the job is terminal: rich progress bars per stage (chunks done / total) on a terminal; where
    stdout is a file or a pipe (a log, CI), one plain timestamped line per job whose status or progress
    changed, so a log shows how far a job got."""
    bars: dict[str, Any] = {}
    last: dict[str, str] = {}
    live = console.is_terminal

    def plain(job: dict[str, Any]) -> None:
        line = _progress_line(job)
        if last.get(job["id"]) != line:
            last[job["id"]] = line
            print(f"[{time.strftime('%H:%M:%S')}] {line}", flush=True)

    with Progress(
        TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(), console=console,
        disable=not live,
    ) as progress:  # fmt: skip
        while True:
            job = _check(client.get(f"/v1/jobs/{job_id}"))
            if not live:
                plain(job)
            for stage, p in job["progress"].items():
                if stage not in bars:
                    bars[stage] = progress.add_task(stage, total=p["total"])
                progress.update(bars[stage], completed=p["succeeded"], total=p["total"])
            if job["kind"] in ("sweep", "pipeline") and job["children"]:
                kids = [_check(client.get(f"/v1/jobs/{c}")) for c in job["children"]]
                if "children" not in bars:
                    bars["children"] = progress.add_task("child jobs", total=len(kids))
                progress.update(bars["children"], completed=sum(k["status"] in TERMINAL for k in kids), total=len(kids))
                for kid in kids:
                    if not live:
                        plain(kid)
                    if job["kind"] != "pipeline":
                        continue
                    for stage, p in kid["progress"].items():
                        name = f"  {_job_label(kid)} {stage}"
                        if name not in bars:
                            bars[name] = progress.add_task(name, total=p["total"])
                        progress.update(bars[name], completed=p["succeeded"], total=p["total"])
            if job["status"] in TERMINAL:
                break
            time.sleep(poll)
    console.print(f"job {job_id}: [bold]{job['status']}[/] {job['message']}")
    return job


def _hours(value: float | None) -> str:
    return "unknown" if value is None else f"{value:.3g}"


def print_preview(p: dict[str, Any]) -> None:
    """A dry run's cells as a table, then what would run and its estimated cost."""
    table = Table(title=f"dry run: {p['kind']} {p['config_hash'][:12]} (nothing submitted)")
    for col in ("#", "kind", "point", "config hash", "action", "job", "est. core-h", "from jobs"):
        table.add_column(col)
    for c in p["cells"]:
        point = ", ".join(f"{k}={v}" for k, v in c["point"].items())
        table.add_row(
            str(c["position"]),
            c["kind"],
            point,
            c["config_hash"][:12],
            c["action"],
            c["job_id"] or "",
            _hours(c["estimate_core_hours"]) if c["action"] == "run" else "",
            str(c["estimate_from_jobs"]) if c["action"] == "run" else "",
        )
    console.print(table)
    console.print(
        f"{len(p['cells'])} cells: {p['run']} to run, {p['reuse']} reused"
        + (f", {p['in_flight']} in flight" if p["in_flight"] else "")
        + f"; estimated {_hours(p['estimate_core_hours'])} core-hours"
    )
    if p["estimate_note"]:
        console.print(f"note: {p['estimate_note']}")


@app.command()
def submit(
    file: Annotated[Path, typer.Argument(help="YAML job or sweep spec (`kind: ...`, optionally under `spec:`)")],
    url: UrlOpt = "http://127.0.0.1:8000",
    token: TokenOpt = None,
    follow: Annotated[bool, typer.Option("--follow", help="Show progress until the job ends")] = False,
    idempotency_key: Annotated[str | None, typer.Option(help="Default: kind + config hash")] = None,
    dry_run: Annotated[
        bool,
        typer.Option("--dry-run", help="Submit nothing: print the cells, which are reused, and a core-hours estimate"),
    ] = False,
) -> None:
    """Submit a job or sweep (or, with --dry-run, preview it)."""
    try:
        body = yaml.safe_load(file.read_text())
    except (OSError, yaml.YAMLError) as exc:
        _fail(f"{file}: {exc}")
    if not isinstance(body, dict):
        _fail(f"{file}: expected a mapping with a `kind`")
    body = body if "spec" in body else {"spec": body}
    headers = {"Idempotency-Key": idempotency_key} if idempotency_key else {}
    with _client(url, token) as client:
        if dry_run:
            print_preview(_check(client.post("/v1/jobs", params={"dry_run": "true"}, json=body, headers=headers)))
            return
        job = _check(client.post("/v1/jobs", json=body, headers=headers))
        console.print(f"job {job['id']} ({job['kind']}): {job['status']}")
        if follow:
            _exit_for(follow_job(client, job["id"]))


@app.command()
def status(job_id: str, url: UrlOpt = "http://127.0.0.1:8000", token: TokenOpt = None) -> None:
    """A job's status, progress and result as JSON."""
    with _client(url, token) as client:
        job = _check(client.get(f"/v1/jobs/{job_id}"))
    console.print_json(json.dumps(job))
    if job["status"] in TERMINAL:
        _exit_for(job)


@app.command("list")
def list_jobs(
    url: UrlOpt = "http://127.0.0.1:8000",
    token: TokenOpt = None,
    kind: str | None = None,
    status_: Annotated[str | None, typer.Option("--status")] = None,
    sweep: str | None = None,
    limit: int = 50,
) -> None:
    params = {k: v for k, v in {"kind": kind, "status": status_, "sweep": sweep, "limit": limit}.items() if v}
    with _client(url, token) as client:
        page = _check(client.get("/v1/jobs", params=params))
    table = Table("id", "kind", "status", "message", "created")
    for j in page["jobs"]:
        table.add_row(j["id"], j["kind"], j["status"], j["message"][:60], j["created_at"][:19])
    console.print(table)


@app.command()
def logs(
    job_id: str,
    url: UrlOpt = "http://127.0.0.1:8000",
    token: TokenOpt = None,
    follow: Annotated[bool, typer.Option("--follow")] = False,
    offset: int = 0,
) -> None:
    with _client(url, token) as client:
        if not follow:
            out = _check(client.get(f"/v1/jobs/{job_id}/logs", params={"offset": offset}))
            for line in out["lines"]:
                console.print(f"{line['time'][:19]} {line['level']:7} {line['message']}")
            return
        with client.stream(
            "GET", f"/v1/jobs/{job_id}/logs", params={"offset": offset, "follow": True}, timeout=None
        ) as resp:
            if resp.status_code >= 400:
                resp.read()
                _check(resp)
            for raw in resp.iter_lines():
                if raw:
                    line = json.loads(raw)
                    console.print(f"{line['time'][:19]} {line['level']:7} {line['message']}")


@app.command()
def cancel(job_id: str, url: UrlOpt = "http://127.0.0.1:8000", token: TokenOpt = None) -> None:
    with _client(url, token) as client:
        job = _check(client.post(f"/v1/jobs/{job_id}/cancel"))
    console.print(f"job {job_id}: {job['status']} ({job['message']})")


@results_app.command("table")
def results_table(
    metric: Annotated[str, typer.Option(help="Metric key, e.g. data/coverage")],
    group_by: Annotated[str, typer.Option(help="Comma-separated param keys")] = "",
    filter_: Annotated[str | None, typer.Option("--filter", help="key=value,key!=value")] = None,
    reduce: str = "last",
    format_: Annotated[str, typer.Option("--format", help="json | csv | markdown | latex")] = "markdown",
    kind: str | None = None,
    url: UrlOpt = "http://127.0.0.1:8000",
    token: TokenOpt = None,
) -> None:
    """The ablation table: runs grouped by params, the metric aggregated over seeds (mean ± std, n). Rows
    measured under different protocol fingerprints are kept apart; the fields in which they differ are
    printed below the table (on stderr)."""
    params = {"metric": metric, "group_by": group_by, "reduce": reduce, "format": format_}
    if filter_:
        params["filter"] = filter_
    if kind:
        params["kind"] = kind
    with _client(url, token) as client:
        out = _check(client.get("/v1/results/table", params=params))
        rows = (
            out if format_ == "json" else _check(client.get("/v1/results/table", params={**params, "format": "json"}))
        )
    print(json.dumps(out, indent=2) if not isinstance(out, str) else out, end="" if isinstance(out, str) else "\n")
    for line in fingerprint_notes(rows):
        err_console.print(line)


def fingerprint_notes(rows: list[dict[str, Any]]) -> list[str]:
    """Lines naming, per group of rows measured under several protocol fingerprints, the fields that differ
    and each row's values of them."""
    lines = []
    for r in rows:
        if r.get("fingerprint_differs"):
            values = ", ".join(f"{k}={json.dumps(v)}" for k, v in r["fingerprint_values"].items())
            lines.append(f"fingerprint {str(r.get('eval.fingerprint'))[:8]} differs in {values}")
    return lines


@results_app.command("compare")
def results_compare(
    ids: Annotated[list[str], typer.Argument(help="Job ids (2 to 50): evaluations, trainings, any runs")],
    json_: Annotated[bool, typer.Option("--json", help="Print the API's JSON instead of tables")] = False,
    url: UrlOpt = "http://127.0.0.1:8000",
    token: TokenOpt = None,
) -> None:
    """Runs side by side: the config fields that differ, per-task success with each run's value, and the
    evaluation fingerprint fields that differ (the dashboard's #/compare view also overlays training curves)."""
    with _client(url, token) as client:
        out = _check(client.get("/v1/results/compare", params={"ids": ",".join(ids)}))
    if json_:
        print(json.dumps(out, indent=2))
        return
    runs = out["runs"]
    heads = [f"{r['id'][:8]} ({r['kind']})" for r in runs]
    config = Table("config field", *heads, title="configs: the fields that differ")
    for key, values in out["config_diff"].items():
        config.add_row(key, *(json.dumps(v) for v in values))
    console.print(config if out["config_diff"] else "configs: equal")
    success = Table("task", *heads, title="success")
    for task, values in out["tasks"].items():
        success.add_row(task, *("-" if v is None else f"{v:.3f}" for v in values))
    success.add_row("overall", *("-" if r["success"] is None else f"{r['success']:.3f}" for r in runs))
    console.print(success)
    differs = out["fingerprint_differs"]
    console.print(f"fingerprints differ in: {', '.join(differs)}" if differs else "fingerprints: equal or absent")


@app.command()
def lineage(
    artifact_id: Annotated[str, typer.Argument(help="An artefact id (with --job: a job id)")],
    job: Annotated[bool, typer.Option("--job", help="The id is a job's: the lineage of all its artefacts")] = False,
    json_: Annotated[bool, typer.Option("--json", help="Print the API's JSON instead of a table")] = False,
    url: UrlOpt = "http://127.0.0.1:8000",
    token: TokenOpt = None,
) -> None:
    """What an artefact was computed from: every upstream artefact, the job that made it, and whether the
    content hash recorded when it was used still matches."""
    path = f"/v1/jobs/{artifact_id}/lineage" if job else f"/v1/artifacts/{artifact_id}/lineage"
    with _client(url, token) as client:
        out = _check(client.get(path))
    if json_:
        print(json.dumps(out, indent=2))
        return
    made_from: dict[str, list[str]] = {}
    for e in out["edges"]:
        ok = {True: "sha256 ok", False: "sha256 CHANGED", None: "no hash recorded"}[e["sha256_matches"]]
        made_from.setdefault(e["target"], []).append(f"{e['source'][:8]} as {e['role']} ({ok})")
    table = Table("artefact", "kind", "name", "made by job", "sha256", "made from", title="lineage")
    for n in out["nodes"]:
        if n["missing"]:
            table.add_row(n["id"], "-", "(missing)", "-", "-", "")
            continue
        by = f"{n['job_id']} {n['job_kind']} {n['job_status']}" if n["job_id"] else "(uploaded)"
        table.add_row(n["id"], n["kind"], n["name"], by, n["sha256"][:12], "\n".join(made_from.get(n["id"], [])))
    console.print(table)
    if out["truncated"]:
        err_console.print("the graph was truncated at the server's node limit")


@artifacts_app.command("get")
def artifact_get(
    artifact_id: str,
    out: Annotated[Path | None, typer.Option(help="File to write (default: the artefact's name)")] = None,
    url: UrlOpt = "http://127.0.0.1:8000",
    token: TokenOpt = None,
) -> None:
    """Download an artefact (checks its sha256)."""
    import hashlib

    with _client(url, token) as client:
        meta = _check(client.get(f"/v1/artifacts/{artifact_id}"))
        path = out or Path(meta["name"])
        digest = hashlib.sha256()
        with client.stream("GET", f"/v1/artifacts/{artifact_id}/download") as resp:
            if resp.status_code >= 400:
                resp.read()
                _check(resp)
            tmp = path.with_name(f".{path.name}.part")
            with tmp.open("wb") as fh:
                for block in resp.iter_bytes():
                    digest.update(block)
                    fh.write(block)
    if digest.hexdigest() != meta["sha256"]:
        tmp.unlink(missing_ok=True)
        _fail(f"artifact {artifact_id}: sha256 mismatch")
    os.replace(tmp, path)
    console.print(f"wrote {path} ({meta['size_bytes']} bytes, sha256 ok)")


@artifacts_app.command("list")
def artifact_list(
    job_id: str | None = None, kind: str | None = None, url: UrlOpt = "http://127.0.0.1:8000", token: TokenOpt = None
) -> None:
    params = {k: v for k, v in {"job_id": job_id, "kind": kind}.items() if v}
    with _client(url, token) as client:
        arts = _check(client.get("/v1/artifacts", params=params))
    table = Table("id", "kind", "name", "bytes", "job")
    for a in arts:
        table.add_row(a["id"], a["kind"], a["name"], str(a["size_bytes"]), a["job_id"] or "-")
    console.print(table)


@artifacts_app.command("upload")
def artifact_upload(
    file: Path, env: str | None = None, url: UrlOpt = "http://127.0.0.1:8000", token: TokenOpt = None
) -> None:
    """Upload an OGBench npz as a dataset artefact (validated by the server)."""
    with _client(url, token) as client, file.open("rb") as fh:
        art = _check(client.post("/v1/datasets", files={"file": (file.name, fh)}, data={"env": env} if env else {}))
    console.print(f"dataset {art['id']}: {art['name']} ({art['size_bytes']} bytes)")


def main() -> None:
    app()
