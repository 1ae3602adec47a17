"""`make demo`: the service end to end through its real entry points.

Starts `scots serve` (embedded SQLite + local Ray) in a temp data dir, submits the demo generate and augment
jobs with `scots-client submit --follow`, prints the results tables (original vs SCoTS-augmented), and
shuts the server down with SIGTERM, checking that it exits cleanly.
"""

from __future__ import annotations

import argparse
import subprocess
import tempfile
from pathlib import Path

import httpx

from service.localserver import BIN, ROOT, local_server

METRICS = [
    "data/coverage_per_traj_mean",
    "data/horizon_start_end_median",
    "data/horizon_max_reach_median",
    "data/tasks_reachable",
    "data/replay_error_mean",
]


def client(*args: str, env: dict[str, str]) -> str:
    out = subprocess.run([str(BIN / "scots-client"), *args], env=env, check=True, capture_output=True, text=True)
    return out.stdout


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--data-dir", type=Path, default=None, help="default: a fresh temp dir")
    args = parser.parse_args()
    data_dir = args.data_dir or Path(tempfile.mkdtemp(prefix="scots-demo-"))
    with local_server(data_dir, token="demo-token") as server:
        env, url = server.env, server.url
        print(f"server up on {url} (data: {data_dir})", flush=True)
        gen = ROOT / "examples" / "demo-generate.yaml"
        subprocess.run([str(BIN / "scots-client"), "submit", str(gen), "--follow"], env=env, check=True)
        jobs = httpx.get(f"{url}/v1/jobs", params={"kind": "generate"}).json()["jobs"]
        dataset_id = jobs[0]["result"]["dataset_id"]

        spec = (ROOT / "examples" / "demo-augment.yaml").read_text().replace("DATASET_ID", dataset_id)
        aug = data_dir / "demo-augment.yaml"
        aug.write_text(spec)
        subprocess.run([str(BIN / "scots-client"), "submit", str(aug), "--follow"], env=env, check=True)

        print("\nResults (GET /v1/results/table, one augment run; mean ± std over seeds, n):")
        for metric in METRICS:
            for prefix, label in (("original/", "original"), ("unrefined/", "stitched, unrefined"), ("", "SCoTS")):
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
                print(f"{label:20} {metric:32} {table.strip().splitlines()[-1]}")
        plot = httpx.get(f"{url}/v1/artifacts", params={"kind": "plot"}).json()[-1]
        print(f"\nplot artefact {plot['id']}: {data_dir / 'jobs' / plot['job_id'] / 'out' / plot['name']}")
        rc, log = server.stop()
    if not server.stopped_cleanly(rc, log):
        raise SystemExit(f"server did not shut down cleanly (exit code {rc}); see {server.log_path}")
    print("server shut down cleanly (graceful shutdown after SIGTERM)")


if __name__ == "__main__":
    main()
