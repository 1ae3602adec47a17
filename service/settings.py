"""Service settings from the environment (`SCOTS_` prefix; Ray's own `RAY_ADDRESS` unprefixed)."""

from __future__ import annotations

import secrets
from functools import lru_cache
from pathlib import Path

from pydantic import AliasChoices, Field
from pydantic_settings import BaseSettings, SettingsConfigDict


class Settings(BaseSettings):
    model_config = SettingsConfigDict(env_prefix="SCOTS_", extra="ignore")

    data_dir: Path = Field(Path("scots-data"), description="Artefacts, uploads and (by default) the SQLite file")
    database_url: str | None = Field(None, description="SQLAlchemy URL; default sqlite:///<data_dir>/scots.db")
    token: str | None = Field(
        None, description="Bearer token for mutating endpoints (and reads unless public_reads); generated if unset"
    )
    ray_address: str | None = Field(
        None,
        validation_alias=AliasChoices("RAY_ADDRESS", "SCOTS_RAY_ADDRESS"),
        description="Ray cluster to join; unset = start a local Ray with this machine's CPUs",
    )
    ray_num_cpus: float | None = Field(None, description="CPUs of the local Ray (default: all)")
    ray_worker_niceness: int = Field(
        0,
        ge=0,
        le=19,
        description="Nice value of the local Ray's worker processes, where the stages run. Ray's own default "
        "(15) lets any other busy process on the machine starve the service's jobs; 0 shares the cores fairly",
    )
    host: str = Field("127.0.0.1", description="Bind address of `scots serve`")
    port: int = Field(8000, description="Port of `scots serve`")
    lease_seconds: float = Field(
        60.0,
        gt=0,
        description="A running chunk not heard of for this long is retried, in seconds. The dispatcher renews the "
        "lease of every chunk whose Ray task is alive each tick (its heartbeat), so a slow chunk is never stopped "
        "for being slow and a chunk whose task or dispatcher died is retried within this time",
    )
    long_lease_seconds: float = Field(
        172800.0,
        gt=0,
        description="Accepted for compatibility: model-training chunks heartbeat like every other chunk, so their "
        "lease is lease_seconds too",
    )
    dispatcher_lock_seconds: float = Field(
        30.0,
        gt=0,
        description="Lease of the single-dispatcher lock (a row in the database), renewed every tick: a second "
        "server on the same database serves the API but dispatches only after the holder's lock expired",
    )
    fault_inject: str | None = Field(
        None,
        description="Tests only: 'task:point[:attempt],...' passed to every chunk (workers.tasks.FAULT_ENV); unset "
        "in production",
    )
    max_attempts: int = Field(3, gt=0, description="Attempts per chunk before its job fails")
    poll_seconds: float = Field(0.5, gt=0, description="Dispatcher loop period")
    task_cpus: float = Field(0.5, gt=0, description="Ray CPUs requested per chunk task (fractional on purpose)")
    task_gpus: float = Field(
        0.25,
        gt=0,
        le=1,
        description="Ray GPU share of a chunk that trains or samples (workers.tasks.GPU_TASKS) when the device "
        "($SCOTS_DEVICE: auto | cpu | cuda) is CUDA; read by workers.ray_tasks.default_task_gpus too",
    )
    max_upload_mib: int = Field(2048, gt=0, description="Largest accepted dataset upload, in MiB")
    max_upload_bytes: int | None = Field(
        None,
        gt=0,
        description="Largest accepted upload body, in bytes (checked while it streams); unset = max_upload_mib",
    )
    max_dataset_bytes: int = Field(
        4 * 2**30,
        gt=0,
        description="Largest total uncompressed size of an uploaded npz's members, in bytes (read from the zip "
        "and .npy headers before any array is loaded)",
    )
    max_sweep_children: int = Field(1000, gt=0, description="Most child jobs (grid points x seeds) one sweep may have")
    public_reads: bool = Field(
        True, description="GET endpoints answer without the token; false: all but /v1/health need it"
    )
    start_dispatcher: bool = Field(True, description="Run the dispatcher inside the API process")
    warm_tables: int = Field(
        8,
        ge=0,
        description="Results tables built in the background at start-up: the most recently asked (0: none)",
    )

    @property
    def upload_limit_bytes(self) -> int:
        return self.max_upload_bytes or self.max_upload_mib * 2**20

    @property
    def db_url(self) -> str:
        return self.database_url or f"sqlite:///{(self.data_dir / 'scots.db').resolve()}"

    def resolved_token(self) -> str:
        """The configured token, or one generated on first start and kept in data_dir/token."""
        if self.token:
            return self.token
        path = self.data_dir / "token"
        if path.exists():
            return path.read_text().strip()
        self.data_dir.mkdir(parents=True, exist_ok=True)
        token = secrets.token_urlsafe(24)
        path.write_text(token)
        path.chmod(0o600)
        return token


@lru_cache
def get_settings() -> Settings:
    return Settings()
