"""Run by test_cluster_topology.py in its own process: the docker-compose topology without Docker — a Ray head
with no CPUs (like the compose head), two worker nodes, and the API server joining through RAY_ADDRESS."""

from __future__ import annotations

import os
import subprocess
import sys
import time
from pathlib import Path

import ray
from fastapi.testclient import TestClient
from ray.cluster_utils import Cluster

from service.api.app import create_app
from service.db import repo
from service.settings import Settings


def main(data_dir: str) -> None:
    cluster = Cluster(initialize_head=True, head_node_args={"num_cpus": 0})
    for _ in range(2):
        cluster.add_node(num_cpus=1)
    cluster.wait_for_nodes()
    try:
        _a_local_server_ignores_the_cluster_file()
        _the_server_joins(cluster, data_dir)
    finally:
        ray.shutdown()  # the server leaves a cluster it joined running; the driver must leave before teardown
        cluster.shutdown()
        _forget_cluster_file(cluster.address)


def _a_local_server_ignores_the_cluster_file() -> None:
    """Cluster() records its address in /tmp/ray/ray_current_cluster, which a bare ray.init() joins: a server
    with no Ray address configured must still start its own local Ray (joining would also reject num_cpus)."""
    code = (
        "import ray; from workers.ray_tasks import ensure_ray; "
        "assert ensure_ray(None, num_cpus=1); print('CPUS', ray.cluster_resources().get('CPU')); ray.shutdown()"
    )
    env = {k: v for k, v in os.environ.items() if k != "RAY_ADDRESS"}
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, env=env)
    assert res.returncode == 0 and "CPUS 1.0" in res.stdout, res.stdout[-2000:] + res.stderr[-2000:]


def _forget_cluster_file(address: str) -> None:
    """Remove the pointer Cluster() left behind, so later bare ray.init() calls on this machine are not misled."""
    path = Path(ray._private.utils.get_ray_address_file(None))
    if path.exists() and path.read_text().strip() == address:
        path.unlink()


def _the_server_joins(cluster: Cluster, data_dir: str) -> None:
    settings = Settings(data_dir=Path(data_dir), token="t", ray_address=cluster.address, poll_seconds=0.1)
    with TestClient(create_app(settings)) as client:
        spec = {"kind": "generate", "dataset": "pointmaze-medium-stitch-v0", "episodes": 8, "chunk_episodes": 2}
        job = client.post("/v1/jobs", json={"spec": spec}, headers={"Authorization": "Bearer t"}).json()
        deadline = time.time() + 300
        while client.get(f"/v1/jobs/{job['id']}").json()["status"] not in ("SUCCEEDED", "FAILED"):
            assert time.time() < deadline, "job did not finish"
            time.sleep(0.2)
        done = client.get(f"/v1/jobs/{job['id']}").json()
        assert done["status"] == "SUCCEEDED", done["message"]
        with client.app.state.session_factory() as s:
            nodes = {c.result["node"] for c in repo.chunks_of(s, job["id"])}
        head = cluster.head_node.node_id
        assert head not in nodes, "a task ran on the CPU-less head"
        assert len(nodes) == 2, f"chunks ran on {len(nodes)} node(s), expected both workers"
        print(f"OK: 5 chunks on {len(nodes)} worker nodes")


if __name__ == "__main__":
    main(sys.argv[1])
