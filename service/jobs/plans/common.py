"""What every plan shares: payload and stage types, the job folder, the chunk payload, params flattening."""

from __future__ import annotations

from pathlib import Path
from typing import Any

Payload = dict[str, Any]
Stage = tuple[str, list[Payload]]


class PlanError(Exception):
    """The job cannot be planned (e.g. its input artefact is gone); the job fails with this message."""


def job_dir(data_dir: Path, job_id: str) -> Path:
    """A job's own folder under the data dir (staging, parts, outputs)."""
    return (data_dir / "jobs" / job_id).resolve()


def chunk(task: str, cpus: float | None = None, long: bool = False, **kwargs: Any) -> Payload:
    """A chunk payload; `cpus` asks Ray for as many CPUs as the task runs threads (None: the default share);
    `long` marks model training (kept in the record; every chunk's lease is renewed by heartbeats alike)."""
    return {"task": task, "kwargs": kwargs, "cpus": cpus, "long": long}


def flatten(prefix: str, value: Any, out: dict[str, Any]) -> dict[str, Any]:
    """Nested dicts as dotted keys (`augment.stitch.beta`) into `out`, for params rows."""
    if isinstance(value, dict):
        for k, v in value.items():
            flatten(f"{prefix}.{k}" if prefix else k, v, out)
    else:
        out[prefix] = value
    return out
