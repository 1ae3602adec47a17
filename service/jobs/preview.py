"""A submission's preview (`POST /v1/jobs?dry_run=true`, `scots-client submit --dry-run`): the cells a spec
expands to, which of them an earlier job already answers, and what the rest would cost. It stores nothing.

- A sweep's cells are its grid points x seeds; any other spec is one cell.
- A cell is `reuse` when a SUCCEEDED job of its kind and config hash exists (the sweep links that job instead
  of running the cell; a plain submission returns it), `in_flight` when such a job is PENDING or RUNNING (a
  plain submission returns it; a sweep runs its own), else `run`.
- A cell to run is estimated from the measured chunk times of earlier SUCCEEDED jobs of the same kind and
  size: equal resolved specs once every `seed` field is set aside (the job's own chunks and, for sweeps and
  pipelines, their children's). Core-hours are the chunks' seconds (the time the task measured, else its
  start-to-finish time) x the CPUs each asked for, over 3600; the
  estimate is the median over up to `SAMPLE` such jobs, and null, with the reason, where there are none.
"""

from __future__ import annotations

import statistics
from collections import defaultdict
from datetime import datetime
from typing import Any

from sqlalchemy import select
from sqlalchemy.orm import Session

from scots_core.config import canonical_hash
from service.db.models import Chunk, Job, JobStatus
from service.jobs import submission
from service.jobs.schemas import SweepJob, spec_hash

SAMPLE = 20  # earlier jobs of one size an estimate takes the median over
SCAN = 5000  # newest jobs of a kind searched for ones of the same size


def size_key(resolved: dict[str, Any]) -> str:
    """The hash of a resolved spec with every `seed` field set aside: jobs equal in it differ only in seeds."""

    def strip(node: Any) -> Any:
        if isinstance(node, dict):
            return {k: strip(v) for k, v in node.items() if k != "seed"}
        if isinstance(node, list):
            return [strip(v) for v in node]
        return node

    return canonical_hash(strip(resolved))


def chunk_seconds(result: dict[str, Any] | None, started: datetime | None, finished: datetime | None) -> float | None:
    """A succeeded chunk's running time: the seconds its task measured, else from its start to its finish."""
    secs = (result or {}).get("seconds")
    if isinstance(secs, int | float):
        return float(secs)
    if started is not None and finished is not None:
        return max(0.0, (finished - started).total_seconds())
    return None


def measured_core_hours(session: Session, job_ids: list[str], default_cpus: float) -> dict[str, float]:
    """Core-hours each job's chunks took, its descendants' (sweep and pipeline children, theirs) included."""
    root_of = {j: j for j in job_ids}
    frontier = list(job_ids)
    while frontier:
        rows = session.execute(select(Job.id, Job.parent_id).where(Job.parent_id.in_(frontier))).all()
        for child, parent in rows:
            root_of[child] = root_of[str(parent)]
        frontier = [c for c, _ in rows]
    hours: dict[str, float] = defaultdict(float)
    q = select(Chunk.job_id, Chunk.payload, Chunk.result, Chunk.started_at, Chunk.finished_at).where(
        Chunk.job_id.in_(list(root_of)), Chunk.status == "SUCCEEDED"
    )
    for job_id, payload, result, started, finished in session.execute(q):
        secs = chunk_seconds(result, started, finished)
        if secs is not None:
            cpus = (payload or {}).get("cpus") or default_cpus
            hours[root_of[job_id]] += float(secs) * float(cpus) / 3600.0
    return {j: hours.get(j, 0.0) for j in job_ids}


class _Estimator:
    """Median measured core-hours of earlier jobs of one (kind, size), looked up once per size."""

    def __init__(self, session: Session, default_cpus: float) -> None:
        self.session = session
        self.default_cpus = default_cpus
        self.sizes: dict[str, dict[str, list[str]]] = {}  # kind -> size key -> succeeded job ids, newest first
        self.cache: dict[tuple[str, str], tuple[float | None, int]] = {}

    def _sizes_of(self, kind: str) -> dict[str, list[str]]:
        if kind not in self.sizes:
            q = (
                select(Job.id, Job.spec)
                .where(Job.kind == kind, Job.status == JobStatus.SUCCEEDED)
                .order_by(Job.created_at.desc(), Job.id.desc())
                .limit(SCAN)
            )
            by_size: dict[str, list[str]] = defaultdict(list)
            for jid, spec in self.session.execute(q):
                by_size[size_key(spec)].append(jid)
            self.sizes[kind] = by_size
        return self.sizes[kind]

    def __call__(self, kind: str, resolved: dict[str, Any]) -> tuple[float | None, int]:
        """(median core-hours or None, how many earlier jobs it comes from)."""
        key = (kind, size_key(resolved))
        if key not in self.cache:
            ids = self._sizes_of(kind).get(key[1], [])[:SAMPLE]
            hours = [h for h in measured_core_hours(self.session, ids, self.default_cpus).values() if h > 0]
            self.cache[key] = (statistics.median(hours) if hours else None, len(hours))
        return self.cache[key]


def _existing(session: Session, kind: str, chash: str) -> tuple[Job | None, Job | None]:
    """(newest SUCCEEDED, newest PENDING/RUNNING) job of this kind and config hash."""
    q = select(Job).where(Job.kind == kind, Job.config_hash == chash).order_by(Job.created_at.desc(), Job.id.desc())
    done = live = None
    for job in session.scalars(q.limit(50)):
        if job.status == JobStatus.SUCCEEDED and done is None:
            done = job
        elif job.status in (JobStatus.PENDING, JobStatus.RUNNING) and live is None and not job.cancel_requested:
            live = job
    return done, live


def preview(session: Session, spec: submission.AnySpec, max_sweep_children: int, default_cpus: float) -> dict[str, Any]:
    """The dry run of a submission: validated exactly as the submission would be (`InvalidSpec` otherwise)."""
    if isinstance(spec, SweepJob):
        submission.check_sweep(session, spec, max_sweep_children)
        labelled = list(zip(spec.points(), submission.sweep_children(spec, max_sweep_children), strict=True))
        cells_in = [(point | {"seed": seed}, child) for (point, seed), child in labelled]
    else:
        cells_in = [({}, spec)]
    resolved_top = submission.resolve_spec(session, spec)
    estimate = _Estimator(session, default_cpus)
    cells: list[dict[str, Any]] = []
    for position, (point, child) in enumerate(cells_in):
        resolved = submission.resolve_spec(session, child)
        chash = spec_hash(resolved)
        done, live = _existing(session, child.kind, chash)
        action = "reuse" if done is not None else "in_flight" if live is not None and spec is child else "run"
        hours, basis = (None, 0) if action != "run" else estimate(child.kind, resolved)
        cells.append(
            {
                "position": position,
                "kind": child.kind,
                "point": point,
                "config_hash": chash,
                "action": action,
                "job_id": (done or live).id if action != "run" else None,  # type: ignore[union-attr]
                "estimate_core_hours": hours,
                "estimate_from_jobs": basis,
            }
        )
    to_run = [c for c in cells if c["action"] == "run"]
    unknown = [c["position"] for c in to_run if c["estimate_core_hours"] is None]
    total = sum(float(c["estimate_core_hours"] or 0.0) for c in to_run)
    note = (
        "no earlier job of the same kind and size for every cell to run"
        if to_run and len(unknown) == len(to_run)
        else f"{len(unknown)} of {len(to_run)} cells to run have no earlier job of the same kind and size"
        if unknown
        else ""
    )
    return {
        "dry_run": True,
        "kind": spec.kind,
        "config_hash": spec_hash(resolved_top),
        "cells": cells,
        "reuse": sum(c["action"] == "reuse" for c in cells),
        "in_flight": sum(c["action"] == "in_flight" for c in cells),
        "run": len(to_run),
        "estimate_core_hours": None if to_run and len(unknown) == len(to_run) else total,
        "estimate_note": note,
    }
