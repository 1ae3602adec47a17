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
ROOT = Path(__file__).resolve().parents[2]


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
    # a Ray driver in this process exports RAY_ADDRESS: the server starts its own local Ray unless told otherwise
    inherited = {k: v for k, v in os.environ.items() if k != "RAY_ADDRESS"}
    log_path = data_dir / log_name
    server: LocalServer | None = None
    try:
        # The port is free when picked, but the server binds it only after its start-up (migrations, Ray:
        # seconds), and Ray's own processes take random ports meanwhile: a server that lost its port to one
        # exits with "address already in use" and is started again on another.
        for attempt in range(5):
            port = free_port()
            url = f"http://127.0.0.1:{port}"
            env = {
                **inherited, "SCOTS_DATA_DIR": str(data_dir), "SCOTS_TOKEN": token, "SCOTS_URL": url,
                **(extra_env or {}),
            }  # fmt: skip
            with log_path.open("w") as log:
                proc = subprocess.Popen(
                    [str(BIN / "scots"), "serve", "--port", str(port)],
                    env=env, stdout=log, stderr=subprocess.STDOUT, cwd=ROOT,
                )  # fmt: skip
            server = LocalServer(url, env, proc, log_path)
            if _wait_up(server):
                break
            text = log_path.read_text()
            if "address already in use" not in text or attempt == 4:
                raise RuntimeError(f"server did not come up:\n{text[-3000:]}")
            server.stop()
        assert server is not None
        yield server
    finally:
        if server is not None:
            server.stop()


def _wait_up(server: LocalServer, timeout: float = 120.0) -> bool:
    """True once the server answers /v1/health; False when its process exited first. Raises after `timeout`."""
    deadline = time.time() + timeout
    while True:
        try:
            if httpx.get(f"{server.url}/v1/health", timeout=1).status_code == 200:
                return True
        except httpx.HTTPError:
            pass
        if server.proc.poll() is not None:
            return False
        if time.time() > deadline:
            raise RuntimeError(f"server did not come up in {timeout:.0f} s:\n{server.log_path.read_text()[-3000:]}")
        time.sleep(0.3)
