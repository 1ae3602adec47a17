"""A throwaway PostgreSQL cluster from Debian's `postgresql` binaries (for the tests and bench/bench_service.py).

`initdb` into a fresh folder, `pg_ctl start` listening on a Unix socket in that folder only (no TCP port), trust
authentication for the `postgres` role. PostgreSQL refuses to run as root, so as root the cluster's folder
belongs to, and the server runs as, an unprivileged user (`nobody`, through `runuser`).
"""

from __future__ import annotations

import glob
import os
import pwd
import shutil
import subprocess
import tempfile
import uuid
from dataclasses import dataclass, field
from pathlib import Path

PORT = 5432  # only names the socket file (.s.PGSQL.5432): the cluster listens on no TCP port


def pg_bin_dir() -> Path | None:
    """The folder with initdb and pg_ctl: on PATH, else Debian's /usr/lib/postgresql/<version>/bin (newest)."""
    found = shutil.which("initdb")
    if found and shutil.which("pg_ctl"):
        return Path(os.path.realpath(found)).parent
    candidates = sorted(glob.glob("/usr/lib/postgresql/*/bin/initdb"), key=lambda p: int(p.split("/")[4]))
    return Path(candidates[-1]).parent if candidates else None


@dataclass
class LocalPostgres:
    root: Path  # the cluster's data folder is root/data, its socket root/
    bin_dir: Path
    run_as: str | None
    databases: list[str] = field(default_factory=list)

    def _cmd(self, *args: str) -> list[str]:
        cmd = [str(self.bin_dir / args[0]), *args[1:]]
        return ["runuser", "-u", self.run_as, "--", *cmd] if self.run_as else cmd

    def url(self, database: str = "postgres") -> str:
        return f"postgresql+psycopg://postgres@/{database}?host={self.root}&port={PORT}"

    def create_database(self, name: str | None = None) -> str:
        """A new empty database; returns its SQLAlchemy URL."""
        import psycopg

        name = name or f"scots_{uuid.uuid4().hex[:12]}"
        with psycopg.connect(host=str(self.root), port=PORT, user="postgres", dbname="postgres", autocommit=True) as c:
            c.execute(f'CREATE DATABASE "{name}"')
        self.databases.append(name)
        return self.url(name)

    def stop(self) -> None:
        subprocess.run(
            self._cmd("pg_ctl", "stop", "-D", str(self.root / "data"), "-m", "immediate", "-s"),
            check=False,
            capture_output=True,
        )
        shutil.rmtree(self.root, ignore_errors=True)


def start_local_postgres(durable: bool = False) -> LocalPostgres:
    """initdb + start; `durable=False` turns fsync off (tests: the data is thrown away anyway)."""
    bin_dir = pg_bin_dir()
    if bin_dir is None:
        raise FileNotFoundError("PostgreSQL's initdb/pg_ctl not found (Debian: apt-get install postgresql)")
    root = Path(tempfile.mkdtemp(prefix="scots-pg-"))
    run_as = None
    if os.geteuid() == 0:
        run_as = "nobody"
        user = pwd.getpwnam(run_as)
        os.chown(root, user.pw_uid, user.pw_gid)
    pg = LocalPostgres(root, bin_dir, run_as)
    data = root / "data"
    subprocess.run(
        pg._cmd("initdb", "-D", str(data), "-U", "postgres", "--auth=trust", "-E", "UTF8", "--no-sync"),
        check=True,
        capture_output=True,
    )
    opts = f"-c listen_addresses='' -c unix_socket_directories={root} -c port={PORT} -c max_connections=200"
    if not durable:
        opts += " -c fsync=off -c synchronous_commit=off -c full_page_writes=off"
    res = subprocess.run(
        pg._cmd("pg_ctl", "start", "-D", str(data), "-w", "-t", "60", "-s", "-o", opts, "-l", str(root / "log")),
        capture_output=True,
        text=True,
    )
    if res.returncode != 0:
        log = (root / "log").read_text() if (root / "log").exists() else ""
        shutil.rmtree(root, ignore_errors=True)
        raise RuntimeError(f"pg_ctl start failed: {res.stderr}\n{log[-2000:]}")
    return pg
