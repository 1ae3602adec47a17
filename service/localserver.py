"""Run `scots serve` as a child process on a free loopback port (for `make demo`, benchmarks and tests)."""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import httpx

BIN = Path(sys.executable).parent
ROOT = Path(__file__).resolve().parent.parent


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@dataclass
class LocalServer:
    url: str
    env: dict[str, str]  # SCOTS_URL / SCOTS_TOKEN / SCOTS_DATA_DIR set, for child `scots-client` calls
    proc: subprocess.Popen[bytes]
    log_path: Path

    def stop(self, timeout: float = 60.0) -> tuple[int, str]:
        """SIGTERM, wait; returns (exit code, server log). uvicorn re-raises SIGTERM after a graceful shutdown."""
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(timeout=timeout)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        return int(self.proc.returncode), self.log_path.read_text()

    def stopped_cleanly(self, rc: int, log: str) -> bool:
        return rc in (0, -signal.SIGTERM) and "Application shutdown complete" in log


@contextmanager
def local_server(
    data_dir: Path, token: str, extra_env: dict[str, str] | None = None, log_name: str = "server.log"
) -> Iterator[LocalServer]:
    """A server on `data_dir`, logging to data_dir/`log_name` (two servers on one data dir need two names)."""
    data_dir.mkdir(parents=True, exist_ok=True)
    port = free_port()
    url = f"http://127.0.0.1:{port}"
    # a Ray driver in this process exports RAY_ADDRESS: the server starts its own local Ray unless told otherwise
    inherited = {k: v for k, v in os.environ.items() if k != "RAY_ADDRESS"}
    env = {**inherited, "SCOTS_DATA_DIR": str(data_dir), "SCOTS_TOKEN": token, "SCOTS_URL": url, **(extra_env or {})}
    log_path = data_dir / log_name
    with log_path.open("w") as log:
        proc = subprocess.Popen(
            [str(BIN / "scots"), "serve", "--port", str(port)], env=env, stdout=log, stderr=subprocess.STDOUT, cwd=ROOT
        )
    server = LocalServer(url, env, proc, log_path)
    try:
        deadline = time.time() + 120
        while True:
            try:
                if httpx.get(f"{url}/v1/health", timeout=1).status_code == 200:
                    break
            except httpx.HTTPError:
                pass
            if proc.poll() is not None or time.time() > deadline:
                raise RuntimeError(f"server did not come up:\n{log_path.read_text()[-3000:]}")
            time.sleep(0.3)
        yield server
    finally:
        server.stop()
