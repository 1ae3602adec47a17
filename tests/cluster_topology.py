"""Run by test_cluster_topology.py in its own process: the docker-compose topology without Docker — a Ray head
with no CPUs (like the compose head), two worker nodes, and the API server joining through RAY_ADDRESS."""

from __future__ import annotations

import sys
import time
from pathlib import Path

import ray
from fastapi.testclient import TestClient
from ray.cluster_utils import Cluster

from service import repo
from service.app import create_app
from service.settings import Settings


def main(data_dir: str) -> None:
    cluster = Cluster(initialize_head=True, head_node_args={"num_cpus": 0})
    for _ in range(2):
        cluster.add_node(num_cpus=1)
    cluster.wait_for_nodes()
    settings = Settings(data_dir=Path(data_dir), token="t", ray_address=cluster.address, poll_seconds=0.1)
    try:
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
    finally:
        ray.shutdown()  # the server leaves a cluster it joined running; the driver must leave before teardown
        cluster.shutdown()


if __name__ == "__main__":
    main(sys.argv[1])
