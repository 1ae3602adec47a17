"""End to end: a real `scots serve` (uvicorn, migrations, local Ray) on loopback, driven by `scots-client`,
then SIGTERM: the server must exit cleanly (Ray's own SIGTERM handler must not swallow uvicorn's)."""

from __future__ import annotations

import json
import re
import subprocess
from pathlib import Path

import httpx
import pytest

from scots_core.datasets import save_npz
from service.local.server import BIN, ROOT, local_server


def run_client(*args: str, env: dict[str, str], check: bool = True) -> subprocess.CompletedProcess:
    return subprocess.run(
        [str(BIN / "scots-client"), *args], env=env, capture_output=True, text=True, check=check, timeout=600
    )


def ray_workers_niceness(root_pid: int) -> list[int]:
    """Nice values of the Ray worker processes (`default_worker.py`) that descend from `root_pid`, from /proc."""
    parent: dict[int, int] = {}
    nice: dict[int, int] = {}
    workers = set()
    for d in Path("/proc").iterdir():
        if not d.name.isdigit():
            continue
        try:
            stat = (d / "stat").read_text()
            cmdline = (d / "cmdline").read_bytes()
        except OSError:
            continue
        fields = stat[stat.rindex(")") + 2 :].split()  # after "pid (comm) ": state ppid ... nice is field 19
        pid = int(d.name)
        parent[pid], nice[pid] = int(fields[1]), int(fields[16])
        argv0 = cmdline.split(b"\0")[0]
        # a worker renames itself ray::IDLE / ray::run_task; the raylet and the agents are not workers
        if argv0.startswith(b"ray::") and not argv0.endswith(b"Agent"):
            workers.add(pid)
        elif b"default_worker.py" in cmdline and not argv0.endswith(b"raylet"):
            workers.add(pid)

    def descends(pid: int) -> bool:
        while pid > 1:
            pid = parent.get(pid, 0)
            if pid == root_pid:
                return True
        return False

    return [nice[p] for p in workers if descends(p)]


@pytest.fixture
def server(tmp_path):
    with local_server(tmp_path / "data", token="e2e", extra_env={"SCOTS_RAY_NUM_CPUS": "2"}) as srv:
        yield srv


def test_client_against_a_real_server_then_clean_shutdown(server, tmp_path, stitch_small):
    env = server.env
    _, ds = stitch_small
    src = save_npz(tmp_path / "pointmaze-medium-stitch-v0.npz", ds)
    up = run_client("artifacts", "upload", str(src), env=env)
    dataset_id = up.stdout.split()[1].rstrip(":")
    spec = (ROOT / "examples" / "smoke-augment.yaml").read_text().replace("DATASET_ID", dataset_id)
    (tmp_path / "aug.yaml").write_text(spec)
    res = run_client("submit", str(tmp_path / "aug.yaml"), "--follow", env=env)
    assert "SUCCEEDED" in res.stdout, res.stdout + res.stderr
    job_id = res.stdout.split()[1]
    # stdout is a pipe here, not a terminal: one plain line per change instead of progress bars, the last one
    # with every stage complete
    lines = [ln for ln in res.stdout.splitlines() if f"augment {job_id[:6]}:" in ln]
    assert lines and re.match(r"\[\d\d:\d\d:\d\d\] ", lines[-1]), res.stdout
    assert "SUCCEEDED" in lines[-1] and re.findall(r"(\d+)/(\d+)", lines[-1]), lines
    assert all(a == b for a, b in re.findall(r"(\d+)/(\d+)", lines[-1])), lines[-1]
    assert len(set(lines)) == len(lines), "a line is printed only when something changed"
    # the stages ran in Ray workers at nice 0 (the service's default), not Ray's 15
    niceness = ray_workers_niceness(server.proc.pid)
    assert niceness and set(niceness) == {0}, niceness
    status = run_client("status", job_id, env=env)
    assert json.loads(status.stdout)["status"] == "SUCCEEDED"
    logs = run_client("logs", job_id, "--follow", env=env)
    assert "succeeded" in logs.stdout
    table = run_client("results", "table", "--metric", "data/coverage", "--group-by", "augment.seed", env=env)
    assert "| augment.seed | data/coverage | n |" in table.stdout
    arts = httpx.get(f"{env['SCOTS_URL']}/v1/artifacts", params={"job_id": job_id, "kind": "dataset"}).json()
    out = tmp_path / "got.npz"
    got = run_client("artifacts", "get", arts[0]["id"], "--out", str(out), env=env)
    assert "sha256 ok" in got.stdout and out.stat().st_size == arts[0]["size_bytes"]
    # failures: bad token -> exit 2 with the server's message; a failing job -> exit 1
    bad = run_client("cancel", job_id, env={**env, "SCOTS_TOKEN": "wrong"}, check=False)
    assert bad.returncode == 2 and "401" in bad.stderr
    (tmp_path / "bad.yaml").write_text("kind: generate\ndataset: pointmaze-huge-stitch-v0\n")
    bad = run_client("submit", str(tmp_path / "bad.yaml"), env=env, check=False)
    assert bad.returncode == 2 and "422" in bad.stderr

    rc, text = server.stop()  # SIGTERM
    # uvicorn shuts down gracefully, then re-raises the captured SIGTERM (exit -15), as a supervisor expects
    assert server.stopped_cleanly(rc, text), text[-3000:]
    assert "dispatcher stopped" in text, text[-3000:]


def test_a_server_that_loses_its_port_during_start_up_is_started_on_another(tmp_path, monkeypatch):
    """The port is taken between free_port() and the server's bind (by Ray's processes, in the suite): the
    helper sees "address already in use" and starts the server again on a fresh port."""
    import socket

    from service.local import server as localserver

    taken = socket.socket()
    taken.bind(("127.0.0.1", 0))
    taken.listen()
    ports = iter([taken.getsockname()[1]])
    real = localserver.free_port
    monkeypatch.setattr(localserver, "free_port", lambda: next(ports, None) or real())
    try:
        with local_server(tmp_path / "data", token="t", extra_env={"SCOTS_RAY_NUM_CPUS": "1"}) as srv:
            assert srv.url != f"http://127.0.0.1:{taken.getsockname()[1]}"
            assert httpx.get(f"{srv.url}/v1/health").status_code == 200
            assert "address already in use" not in srv.log_path.read_text()
    finally:
        taken.close()
