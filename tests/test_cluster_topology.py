"""The multi-node topology of docker-compose.yml, tested with ray.cluster_utils.Cluster (no Docker engine here).
Runs in a subprocess: the rest of the suite holds a session-wide local Ray in this process."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path


def test_api_server_joins_a_cluster_and_spreads_chunks_over_worker_nodes(tmp_path):
    script = Path(__file__).with_name("cluster_topology.py")
    res = subprocess.run(
        [sys.executable, str(script), str(tmp_path / "data")], capture_output=True, text=True, timeout=600
    )
    assert res.returncode == 0 and "OK: 5 chunks on 2 worker nodes" in res.stdout, (
        res.stdout[-3000:] + res.stderr[-3000:]
    )
