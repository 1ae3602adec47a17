"""End to end: a real `scots serve` (uvicorn, migrations, local Ray) on loopback, driven by `scots-client`,
then SIGTERM: the server must exit cleanly (Ray's own SIGTERM handler must not swallow uvicorn's)."""

from __future__ import annotations

import json
import subprocess

import httpx
import pytest

from scots_core.datasets import save_npz
from service.localserver import BIN, ROOT, local_server


def run_client(*args: str, env: dict[str, str], check: bool = True) -> subprocess.CompletedProcess:
    return subprocess.run(
        [str(BIN / "scots-client"), *args], env=env, capture_output=True, text=True, check=check, timeout=600
    )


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
