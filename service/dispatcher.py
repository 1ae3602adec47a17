"""The dispatcher: turns job and chunk rows into Ray tasks and their results back into rows.

One loop (a thread in the API process) does, every `poll_seconds`:
  1. start PENDING jobs (plan their first stage; sweeps create their child jobs, pipelines their first);
  2. honour cancel requests (cancel the Ray tasks, CAS RUNNING -> CANCELLED);
  3. lease and submit PENDING chunks of RUNNING jobs (fractional CPUs), as many as the cluster has free CPUs;
  4. collect finished tasks: a result completes the chunk, an error (a raised exception or a dead worker)
     retries it until `max_attempts`, then fails the job; an expired lease counts as an error;
  5. advance jobs whose current stage is complete (plan the next stage, or finish the job); pipelines submit
     the child jobs of their next phase (service/pipeline.py).
Ray is the executor, the database the record: on start-up every chunk a previous server left RUNNING is put
back to PENDING, so a restart loses nothing, and since chunks are deterministic a re-run writes the same bytes.
"""

from __future__ import annotations

import logging
import threading
import traceback
from collections import defaultdict
from typing import Any

import ray
from sqlalchemy import select
from sqlalchemy.orm import Session, sessionmaker

from service import pipeline, plans, repo
from service.models import TERMINAL, Chunk, ChunkStatus, Job, JobStatus, utcnow
from service.schemas import SweepJob
from service.settings import Settings
from workers.ray_tasks import ensure_ray, submit

log = logging.getLogger(__name__)


class Dispatcher:
    def __init__(self, settings: Settings, factory: sessionmaker[Session]):
        self.settings = settings
        self.factory = factory
        self.data_dir = settings.data_dir.resolve()
        self.inflight: dict[int, ray.ObjectRef] = {}  # chunk id -> task
        self.inflight_cpus: dict[int, float] = {}  # chunk id -> CPUs it asked Ray for
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    # --- lifecycle -------------------------------------------------------------------------------
    def start(self) -> None:
        ensure_ray(self.settings.ray_address, self.settings.ray_num_cpus)
        with self.factory.begin() as s:
            n = repo.requeue_running_chunks(s)
            if n:
                log.info("reconciled %d chunks left running by a previous server", n)
        self._thread = threading.Thread(target=self._run, name="scots-dispatcher", daemon=True)
        self._thread.start()

    def stop(self, timeout: float = 10.0) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout)
        for ref in self.inflight.values():
            ray.cancel(ref, force=True)
        self.inflight.clear()
        self.inflight_cpus.clear()
        log.info("dispatcher stopped")

    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                self.tick()
            except Exception:  # the loop must survive anything; the failure is logged and retried
                log.exception("dispatcher tick failed")
            self._stop.wait(self.settings.poll_seconds)

    # --- one iteration ---------------------------------------------------------------------------
    def tick(self) -> None:
        self._start_pending_jobs()
        self._handle_cancels()
        self._submit_pending_chunks()
        self._collect()
        self._advance_jobs()

    def _forget(self, chunk_id: int) -> ray.ObjectRef | None:
        self.inflight_cpus.pop(chunk_id, None)
        return self.inflight.pop(chunk_id, None)

    def _log(self, s: Session, job_id: str, msg: str, level: str = "INFO") -> None:
        repo.add_log(s, job_id, msg, level)
        log.log(logging.getLevelName(level), "job %s: %s", job_id, msg)

    def _fail_job(self, s: Session, job: Job, msg: str) -> None:
        if repo.transition(s, job.id, [JobStatus.PENDING, JobStatus.RUNNING], JobStatus.FAILED, msg):
            self._log(s, job.id, msg, "ERROR")
            for chunk in repo.chunks_of(s, job.id):
                ref = self._forget(chunk.id)
                if ref is not None:
                    ray.cancel(ref, force=True)

    def _start_pending_jobs(self) -> None:
        with self.factory.begin() as s:
            for job in list(s.scalars(select(Job).where(Job.status == JobStatus.PENDING).order_by(Job.created_at))):
                if job.kind == "sweep":
                    self._expand_sweep(s, job)
                    continue
                if job.kind == "pipeline":
                    self._advance_pipeline(s, job)
                    continue
                try:
                    stage = plans.next_stage(s, job, self.data_dir, None, {})
                except Exception as exc:
                    self._fail_job(s, job, f"planning failed: {exc}")
                    continue
                assert stage is not None
                repo.add_chunks(s, job.id, stage[0], stage[1])
                if repo.transition(s, job.id, [JobStatus.PENDING], JobStatus.RUNNING, f"stage {stage[0]}"):
                    self._log(s, job.id, f"started: stage {stage[0]} with {len(stage[1])} chunks")

    def _expand_sweep(self, s: Session, job: Job) -> None:
        from service.api.jobs import submit_spec  # one code path for every job creation

        sweep = SweepJob.model_validate({k: v for k, v in job.spec.items() if k != "kind"} | {"kind": "sweep"})
        for i, child in enumerate(sweep.children()):
            submit_spec(s, child, f"{job.idempotency_key}/{i}", parent_id=job.id)
        repo.transition(s, job.id, [JobStatus.PENDING], JobStatus.RUNNING, "children submitted")
        self._log(s, job.id, f"expanded into {len(sweep.children())} child jobs")

    def _handle_cancels(self) -> None:
        with self.factory.begin() as s:
            q = select(Job).where(Job.cancel_requested.is_(True), Job.status == JobStatus.RUNNING)
            for job in s.scalars(q):
                for chunk in repo.chunks_of(s, job.id):
                    ref = self._forget(chunk.id)
                    if ref is not None:
                        ray.cancel(ref, force=True)
                for child in repo.children_of(s, job.id):
                    child.cancel_requested = True
                    repo.transition(s, child.id, [JobStatus.PENDING], JobStatus.CANCELLED, "cancelled with its sweep")
                if repo.transition(s, job.id, [JobStatus.RUNNING], JobStatus.CANCELLED, "cancelled by request"):
                    self._log(s, job.id, "cancelled while running")

    def cluster_cpus(self) -> tuple[float, float]:
        """(CPUs of all alive nodes, the most CPUs one node has): a task asking for more than the latter
        would never be scheduled."""
        nodes = [n["Resources"].get("CPU", 0.0) for n in ray.nodes() if n.get("Alive")]
        return float(sum(nodes)), (max(nodes, default=1.0) or 1.0)

    def lease_for(self, payload: dict[str, Any]) -> float:
        return self.settings.long_lease_seconds if payload.get("long") else self.settings.lease_seconds

    def _submit_pending_chunks(self) -> None:
        """Admission control: a chunk is submitted only when the cluster has the CPUs it asks for free, so a
        submitted task starts at once and its lease measures its run time, and a chunk waiting for CPUs stays
        PENDING in the record (the progress shows it as such) instead of queueing inside Ray."""
        with self.factory.begin() as s:
            q = (
                select(Chunk)
                .join(Job, Job.id == Chunk.job_id)
                .where(Chunk.status == ChunkStatus.PENDING, Job.status == JobStatus.RUNNING)
                .order_by(Chunk.id)
            )
            chunks = list(s.scalars(q))
            if not chunks:
                return
            total, largest = self.cluster_cpus()  # one cluster query per pass, not per chunk
            free = total - sum(self.inflight_cpus.values())
            for chunk in chunks:
                payload = chunk.payload
                cpus = min(payload.get("cpus") or self.settings.task_cpus, largest)
                if cpus > free + 1e-9:
                    continue  # a smaller chunk further down may still fit
                if repo.lease_chunk(s, chunk.id, self.lease_for(payload)):
                    self.inflight[chunk.id] = submit(payload["task"], payload["kwargs"], cpus)
                    self.inflight_cpus[chunk.id] = cpus
                    free -= cpus
                    s.refresh(chunk, ["attempts"])
                    self._log(
                        s, chunk.job_id, f"{chunk.stage}[{chunk.chunk_index}] submitted (attempt {chunk.attempts})"
                    )

    def _collect(self) -> None:
        if not self.inflight:
            return
        refs = list(self.inflight.values())
        ready, _ = ray.wait(refs, num_returns=len(refs), timeout=0)
        ready_set = set(ready)
        now = utcnow()
        with self.factory.begin() as s:
            for chunk_id, ref in list(self.inflight.items()):
                chunk = s.get(Chunk, chunk_id)
                if chunk is None:
                    self._forget(chunk_id)
                    continue
                if ref in ready_set:
                    self._forget(chunk_id)
                    try:
                        result = ray.get(ref, timeout=60)
                    except Exception as exc:
                        self._chunk_error(s, chunk, "".join(traceback.format_exception_only(exc)).strip())
                        continue
                    if repo.finish_chunk(s, chunk.id, result):
                        secs = result.get("seconds")
                        took = f" in {secs:.1f} s" if isinstance(secs, float) else ""
                        self._log(s, chunk.job_id, f"{chunk.stage}[{chunk.chunk_index}] done{took}")
                elif chunk.lease_expires_at is not None and _aware(chunk.lease_expires_at) < now:
                    self._forget(chunk_id)
                    ray.cancel(ref, force=True)
                    self._chunk_error(s, chunk, f"lease of {self.lease_for(chunk.payload):.0f} s expired")

    def _chunk_error(self, s: Session, chunk: Chunk, error: str) -> None:
        status = repo.fail_chunk(s, chunk.id, error, self.settings.max_attempts)
        job = s.get(Job, chunk.job_id)
        if status == ChunkStatus.FAILED and job is not None:
            self._fail_job(s, job, f"{chunk.stage}[{chunk.chunk_index}] failed {chunk.attempts} times: {error}")
        else:
            self._log(s, chunk.job_id, f"{chunk.stage}[{chunk.chunk_index}] failed, will retry: {error}", "WARNING")

    def _advance_jobs(self) -> None:
        with self.factory.begin() as s:
            for job in list(s.scalars(select(Job).where(Job.status == JobStatus.RUNNING))):
                if job.kind == "sweep":
                    self._advance_sweep(s, job)
                    continue
                if job.kind == "pipeline":
                    self._advance_pipeline(s, job)
                    continue
                chunks = repo.chunks_of(s, job.id)
                if not chunks or any(c.status != ChunkStatus.SUCCEEDED for c in chunks):
                    continue
                results: dict[str, list[dict[str, Any]]] = defaultdict(list)
                for c in chunks:
                    results[c.stage].append(c.result or {})
                current = chunks[-1].stage
                try:
                    nxt = plans.next_stage(s, job, self.data_dir, current, results)
                    if nxt is not None:
                        repo.add_chunks(s, job.id, nxt[0], nxt[1])
                        job.message = f"stage {nxt[0]}"
                        self._log(s, job.id, f"stage {nxt[0]} with {len(nxt[1])} chunks")
                        continue
                    result = plans.finish(s, job, self.data_dir, results)
                except Exception as exc:
                    self._fail_job(s, job, f"{type(exc).__name__}: {exc}")
                    continue
                job.result = result
                if repo.transition(s, job.id, [JobStatus.RUNNING], JobStatus.SUCCEEDED, "done"):
                    self._log(s, job.id, "succeeded")

    def _advance_pipeline(self, s: Session, job: Job) -> None:
        from service.api.jobs import submit_spec

        try:
            msg = pipeline.advance(s, job, lambda sess, spec, key, parent: submit_spec(sess, spec, key, parent))
        except Exception as exc:  # e.g. a child spec the API rejects: the pipeline fails, saying why
            detail = getattr(exc, "detail", None) or f"{type(exc).__name__}: {exc}"
            self._fail_job(s, job, f"pipeline: {detail}")
            return
        if msg:
            self._log(s, job.id, msg)

    def _advance_sweep(self, s: Session, job: Job) -> None:
        children = repo.children_of(s, job.id)
        if not children or any(JobStatus(c.status) not in TERMINAL for c in children):
            return
        failed = [c.id for c in children if c.status != JobStatus.SUCCEEDED]
        job.result = {"children": [c.id for c in children], "failed": failed}
        to = JobStatus.SUCCEEDED if not failed else JobStatus.FAILED
        msg = "all children succeeded" if not failed else f"{len(failed)} of {len(children)} children did not succeed"
        if repo.transition(s, job.id, [JobStatus.RUNNING], to, msg):
            self._log(s, job.id, msg)


def _aware(ts: Any) -> Any:
    """SQLite returns naive datetimes; the record is UTC."""
    from datetime import UTC

    return ts if ts.tzinfo is not None else ts.replace(tzinfo=UTC)
