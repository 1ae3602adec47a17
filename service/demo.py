"""`make demo`: the service end to end through its real entry points.

Starts `scots serve` (embedded SQLite + local Ray) in a temp data dir, submits the demo generate and augment
jobs with `scots-client submit --follow`, prints the results tables (original vs SCoTS-augmented), and
shuts the server down with SIGTERM, checking that it exits cleanly.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import httpx

ROOT = Path(__file__).resolve().parent.parent
BIN = Path(sys.executable).parent
METRICS = [
    "data/coverage_per_traj_mean",
    "data/horizon_start_end_median",
    "data/horizon_max_reach_median",
    "data/tasks_reachable",
    "data/replay_error_mean",
]


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def client(*args: str, env: dict[str, str]) -> str:
    out = subprocess.run([str(BIN / "scots-client"), *args], env=env, check=True, capture_output=True, text=True)
    return out.stdout


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--data-dir", type=Path, default=None, help="default: a fresh temp dir")
    args = parser.parse_args()
    data_dir = args.data_dir or Path(tempfile.mkdtemp(prefix="scots-demo-"))
    port = free_port()
    env = {
        **os.environ,
        "SCOTS_DATA_DIR": str(data_dir),
        "SCOTS_TOKEN": "demo-token",
        "SCOTS_URL": f"http://127.0.0.1:{port}",
    }
    data_dir.mkdir(parents=True, exist_ok=True)
    log = (data_dir / "server.log").open("w")
    server = subprocess.Popen(
        [str(BIN / "scots"), "serve", "--port", str(port)], env=env, stdout=log, stderr=subprocess.STDOUT, cwd=ROOT
    )
    try:
        for _ in range(240):
            try:
                if httpx.get(f"{env['SCOTS_URL']}/v1/health", timeout=1).status_code == 200:
                    break
            except httpx.HTTPError:
                time.sleep(0.5)
        else:
            raise SystemExit(f"server did not come up; see {data_dir / 'server.log'}")
        print(f"server up on {env['SCOTS_URL']} (data: {data_dir})", flush=True)

        gen = ROOT / "examples" / "demo-generate.yaml"
        subprocess.run([str(BIN / "scots-client"), "submit", str(gen), "--follow"], env=env, check=True)
        jobs = json.loads(httpx.get(f"{env['SCOTS_URL']}/v1/jobs", params={"kind": "generate"}).text)["jobs"]
        dataset_id = jobs[0]["result"]["dataset_id"]

        spec = (ROOT / "examples" / "demo-augment.yaml").read_text().replace("DATASET_ID", dataset_id)
        aug = data_dir / "demo-augment.yaml"
        aug.write_text(spec)
        subprocess.run([str(BIN / "scots-client"), "submit", str(aug), "--follow"], env=env, check=True)

        print("\nResults (GET /v1/results/table, one augment run; mean ± std over seeds, n):")
        for metric in METRICS:
            for prefix, label in (
                ("original/", "original"),
                ("unrefined/", "stitched, unrefined"),
                ("", "SCoTS-augmented"),
            ):
                table = client(
                    "results",
                    "table",
                    "--metric",
                    prefix + metric,
                    "--group-by",
                    "augment.seed",
                    "--kind",
                    "augment",
                    "--format",
                    "markdown",
                    env=env,
                )
                row = table.strip().splitlines()[-1]
                print(f"{label:20} {metric:32} {row}")
        arts = json.loads(httpx.get(f"{env['SCOTS_URL']}/v1/artifacts", params={"kind": "plot"}).text)
        print(
            f"\nplot artefact: {arts[-1]['id']} -> {data_dir / 'jobs' / arts[-1]['job_id'] / 'out' / arts[-1]['name']}"
        )
    finally:
        server.send_signal(signal.SIGTERM)
        try:
            rc = server.wait(timeout=60)
        except subprocess.TimeoutExpired:
            server.kill()
            raise SystemExit("server did not shut down within 60 s of SIGTERM") from None
        log.close()
    text = (data_dir / "server.log").read_text()
    if rc not in (0, -signal.SIGTERM) or "Application shutdown complete" not in text:
        raise SystemExit(f"server did not shut down cleanly (exit code {rc}); see {data_dir / 'server.log'}")
    print("server shut down cleanly (graceful shutdown after SIGTERM)")


if __name__ == "__main__":
    main()
