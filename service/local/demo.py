"""`make demo`: the service end to end through its real entry points.

Starts `scots serve` (embedded SQLite + local Ray) in a temp data dir, submits the demo `pipeline` job
(examples/demo-pipeline.yaml: generate -> SCoTS augment -> train GCIQL and HD on original and on augmented
data -> MuJoCo evaluation) with `scots-client submit --follow`, prints the results tables (dataset metrics of
original vs augmented data, success per agent and data), and shuts the server down with SIGTERM, checking
that it exits cleanly. `--keep` (`make demo KEEP=1`) leaves the server and its dashboard up, with the demo's
jobs in them, until Ctrl-C.
"""

from __future__ import annotations

import argparse
import signal
import subprocess
import tempfile
import time
from pathlib import Path

import httpx

from service.local.server import BIN, ROOT, local_server

METRICS = [
    "data/coverage_per_traj_mean",
    "data/horizon_start_end_median",
    "data/horizon_max_reach_median",
    "data/cells_travelled_median",
    "data/tasks_reachable",
    "data/replay_error_mean",
]


def client(*args: str, env: dict[str, str]) -> str:
    out = subprocess.run([str(BIN / "scots-client"), *args], env=env, check=True, capture_output=True, text=True)
    return out.stdout


def _exit_on_sigterm(signum: int, frame: object) -> None:
    # SIGTERM (a timeout, `kill`) unwinds like Ctrl-C, so local_server's `finally` stops the server and its Ray
    raise SystemExit(128 + signum)


def main() -> None:
    signal.signal(signal.SIGTERM, _exit_on_sigterm)
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--data-dir", type=Path, default=None, help="default: a fresh temp dir")
    parser.add_argument("--spec", type=Path, default=ROOT / "examples" / "demo-pipeline.yaml")
    parser.add_argument(
        "--keep", action="store_true", help="leave the server and dashboard up with the demo's jobs until Ctrl-C"
    )
    args = parser.parse_args()
    data_dir = args.data_dir or Path(tempfile.mkdtemp(prefix="scots-demo-"))
    with local_server(data_dir, token="demo-token") as server:
        env, url = server.env, server.url
        print(f"server up on {url} (data: {data_dir})", flush=True)
        run = subprocess.run([str(BIN / "scots-client"), "submit", str(args.spec), "--follow"], env=env)
        jobs = httpx.get(f"{url}/v1/jobs", params={"kind": "pipeline"}).json()["jobs"]
        pipeline = jobs[0]
        if run.returncode != 0:
            raise SystemExit(f"pipeline {pipeline['id']} {pipeline['status']}: {pipeline['message']}")

        print("\nDataset metrics (GET /v1/results/table over the augment job; mean ± std over seeds, n):")
        for metric in METRICS:
            for prefix, label in (("original/", "original"), ("unrefined/", "stitched, unrefined"), ("", "SCoTS")):
                table = client(
                    "results", "table", "--metric", prefix + metric, "--group-by", "augment.seed",
                    "--kind", "augment", "--format", "markdown", env=env,
                )  # fmt: skip
                print(f"{label:20} {metric:32} {table.strip().splitlines()[-1]}")
        print(
            "\nSuccess on OGBench's evaluation tasks (GET /v1/results/table over the evaluate jobs). A plumbing check,"
            "\nnot a result: smoke-sized agents trained for seconds on one seed. What SCoTS does for the agents is"
            "\nin the README's results table (experiments/reproduce.py, docs/results/pointmaze-reproduction.md):"
        )
        success = client(
            "results", "table", "--metric", "eval/success", "--group-by", "agent,augmented",
            "--kind", "evaluate", "--filter", f"pipeline={pipeline['id']}", "--format", "markdown", env=env,
        )  # fmt: skip
        print(success)
        for kind in ("plot",):
            arts = httpx.get(f"{url}/v1/artifacts", params={"kind": kind}).json()
            for a in arts:
                print(f"{kind} artefact {a['id']}: {data_dir / 'jobs' / a['job_id'] / 'out' / a['name']}")
        print(f"dashboard (while the server runs): {url}/ ; the data and the plots stay in {data_dir}")
        if args.keep:
            print(
                f"\nthe server and its dashboard stay up at {url}/ with the demo's jobs; Ctrl-C stops them", flush=True
            )
            try:
                while server.proc.poll() is None:
                    time.sleep(1.0)
            except (KeyboardInterrupt, SystemExit):
                print("\nstopping the server")
            if server.proc.poll() is not None:
                raise SystemExit(
                    f"the server exited on its own (exit code {server.proc.returncode}); see {server.log_path}"
                )
        rc, log = server.stop()
    if not server.stopped_cleanly(rc, log):
        raise SystemExit(f"server did not shut down cleanly (exit code {rc}); see {server.log_path}")
    print("server shut down cleanly (graceful shutdown after SIGTERM)")


if __name__ == "__main__":
    main()
