"""Job submission: validate and resolve a spec, then create the job idempotently.

The API (a client's submission) and the dispatcher (the children of sweeps and pipelines) both create jobs
here. Errors are domain errors that the router maps to HTTP: `InvalidSpec` (422, its message names the field)
and `repo.ConflictError` (409, the same Idempotency-Key with a different body).
"""

from __future__ import annotations

from typing import Any

from pydantic import ValidationError
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session

from service.db import repo
from service.db.models import Artifact, Job
from service.jobs.schemas import (
    AugmentJob,
    ChildSpec,
    EvaluateJob,
    GenerateJob,
    PipelineJob,
    SweepJob,
    TrainJob,
    spec_hash,
)

AnySpec = GenerateJob | AugmentJob | TrainJob | EvaluateJob | PipelineJob | SweepJob


class InvalidSpec(ValueError):
    """A spec the service cannot run; `field` is the dotted path of the offending field."""

    def __init__(self, field: str, problem: str) -> None:
        self.field = field
        self.problem = problem
        super().__init__(f"{field}: {problem}")


def _dataset_artifact(session: Session, artifact_id: str, field: str) -> Artifact:
    art = session.get(Artifact, artifact_id)
    if art is None or art.kind != "dataset":
        raise InvalidSpec(field, f"no dataset artefact '{artifact_id}'")
    return art


def resolve_spec(session: Session, spec: AnySpec) -> dict[str, Any]:
    """The fully resolved spec stored with the job (profiles applied), or `InvalidSpec` naming the field."""
    try:
        if isinstance(spec, AugmentJob):
            return spec.resolved(_dataset_artifact(session, spec.dataset_id, "spec.dataset_id").name)
        if isinstance(spec, TrainJob):
            arts = [_dataset_artifact(session, i, "spec.dataset_ids") for i in spec.dataset_ids]
            if spec.controller_id is not None:
                ctrl = session.get(Artifact, spec.controller_id)
                if ctrl is None or ctrl.kind != "checkpoint" or (ctrl.meta or {}).get("agent") not in ("gciql", "crl"):
                    raise InvalidSpec("spec.controller_id", f"no GCIQL/CRL checkpoint '{spec.controller_id}'")
            return spec.resolved([a.name for a in arts])
        if isinstance(spec, EvaluateJob):
            ck = session.get(Artifact, spec.checkpoint_id)
            if ck is None or ck.kind != "checkpoint" or "agent" not in (ck.meta or {}):
                raise InvalidSpec("spec.checkpoint_id", f"no agent checkpoint artefact '{spec.checkpoint_id}'")
            env = spec.env or (ck.meta or {}).get("env")
            if env is None:
                raise InvalidSpec("spec.env", "the checkpoint's training data names no env; give one")
            return spec.resolved(env)
        if isinstance(spec, PipelineJob) and spec.dataset_id is not None:
            _dataset_artifact(session, spec.dataset_id, "spec.dataset_id")
        return spec.resolved()
    except InvalidSpec:
        raise
    except (ValidationError, ValueError) as exc:
        raise InvalidSpec("spec", str(exc)) from exc


def sweep_children(sweep: SweepJob, max_children: int) -> list[ChildSpec]:
    """The sweep's child specs, after checking their number against `max_children` (before building any)."""
    n = sweep.size()
    if n == 0:
        raise InvalidSpec("spec.grid", "the sweep has no points (a grid value list or the seeds list is empty)")
    if n > max_children:
        raise InvalidSpec(
            "spec.grid",
            f"{n} child jobs (grid points x seeds) is more than the limit of {max_children} "
            "(setting SCOTS_MAX_SWEEP_CHILDREN)",
        )
    children = []
    for point, seed in sweep.points():
        try:
            children.append(sweep.child(point, seed))
        except ValueError as exc:  # pydantic's ValidationError included
            raise InvalidSpec(f"spec.grid (point {point}, seed {seed})", str(exc)) from exc
    return children


def check_sweep(session: Session, sweep: SweepJob, max_children: int) -> None:
    """Every child of the sweep resolves as its own submission would (referenced artefacts included)."""
    for (point, seed), child in zip(sweep.points(), sweep_children(sweep, max_children), strict=True):
        try:
            resolve_spec(session, child)
        except InvalidSpec as exc:
            raise InvalidSpec(f"spec.grid (point {point}, seed {seed})", str(exc)) from exc


def submit_spec(session: Session, spec: AnySpec, key: str | None, parent_id: str | None = None) -> tuple[Job, bool]:
    """Resolve `spec` and create its job, or return the job already under `key` (default: kind + config hash).
    The dispatcher's entry for sweep and pipeline children, whose keys derive from their parent's."""
    resolved = resolve_spec(session, spec)
    chash = spec_hash(resolved)
    return repo.create_job(session, spec.kind, resolved, chash, key or f"{spec.kind}:{chash}", parent_id)


def submit_sweep_cell(session: Session, spec: ChildSpec, key: str, sweep_id: str, position: int) -> tuple[Job, bool]:
    """Answer one cell of a sweep: the job already under `key` (a repeated expansion), else the newest
    SUCCEEDED job of equal kind and config hash (reused: `True`), else a new child. The cell is recorded as
    a sweep member, so a resubmitted sweep re-runs only the cells whose earlier jobs failed or were cancelled."""
    resolved = resolve_spec(session, spec)
    chash = spec_hash(resolved)
    job = repo.job_by_key(session, key)
    reused = False
    if job is None:
        found = repo.newest_succeeded(session, spec.kind, chash)
        if found is not None:
            job, reused = found, True
        else:
            job, _ = repo.create_job(session, spec.kind, resolved, chash, key, sweep_id)
    repo.add_sweep_member(session, sweep_id, position, job.id, reused)
    return job, reused


def submit_request(session: Session, spec: AnySpec, key: str | None, max_sweep_children: int) -> tuple[Job, bool]:
    """A client's submission: the job and whether it was created (False: an idempotent repeat).

    - An explicit `key` always returns the job it names, whatever its state (a different body: ConflictError).
    - The default key (kind + config hash, seed included) returns the existing job unless that job FAILED or was
      CANCELLED: then the spec runs again as a new attempt (a new job; the old one stays as it ended).
    - A sweep is checked whole before anything is stored: its size against `max_sweep_children`, and every child
      spec as if submitted alone.
    - Two identical requests racing: the loser's insert hits the unique key and it returns the winner's job."""
    if isinstance(spec, SweepJob):
        check_sweep(session, spec, max_sweep_children)
    resolved = resolve_spec(session, spec)
    chash = spec_hash(resolved)
    for last_try in (False, True):
        try:  # a lost race rolls back only the insert; the second lookup then finds the winner's job
            return repo.create_job(
                session,
                spec.kind,
                resolved,
                chash,
                key or f"{spec.kind}:{chash}",
                retry_failed=key is None,
                insert_savepoint=True,
            )
        except IntegrityError:
            if last_try:
                raise
    raise AssertionError("unreachable")
