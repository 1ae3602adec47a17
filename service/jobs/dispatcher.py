"""The dispatcher: turns job and chunk rows into Ray tasks and their results back into rows.

One loop (a thread in the API process) does, every `poll_seconds`:
  1. honour cancel requests (cancel the Ray tasks, CAS RUNNING -> CANCELLED), and cancel the unfinished
     children of a cancelled or failed sweep or pipeline, however they came to outlive it;
  2. start PENDING jobs (plan their first stage; sweeps create their child jobs, pipelines their first);
  3. lease and submit PENDING chunks of RUNNING jobs (fractional CPUs), as many as the cluster has free CPUs;
  4. collect finished tasks: a result completes the chunk, an error (a raised exception or a dead worker)
     retries it until `max_attempts`, then fails the job; an expired lease counts as an error;
  5. advance jobs whose current stage is complete (plan the next stage, or finish the job); pipelines submit
     the child jobs of their next phase (service/jobs/pipeline.py).
Steps 1, 2 and 5 handle each job in its own transaction: an error while handling one job rolls back what was
done for it and fails that job with the error as its message; the other jobs and steps go on. A job moves out
of PENDING by a compare-and-set before anything is created for it, so a cancel that lands first wins and
nothing is started for the cancelled job.
Ray is the executor, the database the record: when a dispatcher takes the lock, every chunk an earlier holder
left RUNNING is put back to PENDING, so a restart loses nothing, and since chunks are deterministic a re-run
writes the same bytes.

One dispatcher per database: every tick starts by taking or renewing a lock row (`dispatcher_lock_seconds`); a
second server on the same database serves the API, and its dispatcher idles until the holder's lock expires.
A chunk is leased (and its attempt counted) in a committed transaction before its Ray task is submitted; its
result or error is accepted only from that attempt, and the task's handle is dropped only after the result is
committed. While a task is alive the dispatcher renews its chunk's lease every tick (the heartbeat): a slow
chunk is never stopped, and a chunk nobody hears from (its task lost, its dispatcher dead) is retried once its
lease (`lease_seconds`) runs out. A job's intermediate parts are removed only after it committed SUCCEEDED.
"""

from __future__ import annotations

import logging
import os
import shutil
import socket
import threading
import traceback
import uuid
from collections import defaultdict
from collections.abc import Callable
from typing import Any

import ray
from sqlalchemy import or_, select
from sqlalchemy.exc import OperationalError
from sqlalchemy.orm import Session, aliased, sessionmaker

from scots_core.device import device_name
from service.db import repo
from service.db.models import TERMINAL, Chunk, ChunkStatus, Job, JobStatus
from service.jobs import pipeline, plans, submission
from service.jobs.schemas import SweepJob
from service.settings import Settings
from workers.ray_tasks import ensure_ray, submit
from workers.tasks import GPU_TASKS

log = logging.getLogger(__name__)

JobStep = Callable[[Session, Job], None]


def describe(exc: BaseException) -> str:
    """One line for a job's message: the task's own exception for a Ray task error (its traceback goes to the
    server log, not the record), the message alone for the service's domain errors."""
    cause = getattr(exc, "cause", None)
    if isinstance(exc, ray.exceptions.RayTaskError) and isinstance(cause, BaseException):
        exc = cause
    if isinstance(exc, submission.InvalidSpec | repo.ConflictError | PipelineError):
        return str(exc)
    return "".join(traceback.format_exception_only(exc)).strip()


class Dispatcher:
    def __init__(self, settings: Settings, factory: sessionmaker[Session]):
        self.settings = settings
        self.factory = factory
        self.data_dir = settings.data_dir.resolve()
        self.inflight: dict[int, ray.ObjectRef] = {}  # chunk id -> task
        self.inflight_cpus: dict[int, float] = {}  # chunk id -> CPUs it asked Ray for
        self.inflight_gpus: dict[int, float] = {}  # chunk id -> GPU share it asked Ray for (GPU tasks on CUDA)
        self.inflight_attempt: dict[int, int] = {}  # chunk id -> the attempt its task runs
        self.owner = f"{socket.gethostname()}:{os.getpid()}:{uuid.uuid4().hex[:8]}"
        self.has_lock = False
        self._payloads: dict[int, dict[str, Any]] = {}  # chunk id -> payload, of the chunks waiting for CPUs
        self._succeeded: list[str] = []  # jobs whose SUCCEEDED commit is pending; their parts go after it
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.owns_ray = False

    # --- lifecycle -------------------------------------------------------------------------------
    def start(self) -> None:
        # whether this dispatcher connected Ray (and its server shuts Ray down), or found it initialised by the
        # process that embeds the app (a notebook, the test suite), which keeps it
        self.owns_ray = ensure_ray(
            self.settings.ray_address, self.settings.ray_num_cpus, self.settings.ray_worker_niceness
        )
        self._thread = threading.Thread(target=self._run, name="scots-dispatcher", daemon=True)
        self._thread.start()

    def stop(self, timeout: float = 10.0) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout)
        self._drop_tasks()
        if self.has_lock:
            try:
                with self.factory.begin() as s:
                    repo.release_lock(s, LOCK_NAME, self.owner)
            except Exception:  # the lock then expires by itself
                log.exception("could not release the dispatcher lock")
            self.has_lock = False
        log.info("dispatcher stopped")

    def _drop_tasks(self) -> None:
        for ref in self.inflight.values():
            ray.cancel(ref, force=True)
        self.inflight.clear()
        self.inflight_cpus.clear()
        self.inflight_gpus.clear()
        self.inflight_attempt.clear()

    def hold_lock(self) -> bool:
        """Take or renew the single-dispatcher lock. On taking it, chunks left RUNNING by an earlier holder are
        requeued (nobody can hear from their tasks); on losing it, this dispatcher's tasks are dropped (the
        new holder reruns their chunks)."""
        with self.factory.begin() as s:
            held = repo.hold_lock(s, LOCK_NAME, self.owner, self.settings.dispatcher_lock_seconds)
            if held and not self.has_lock:
                n = repo.requeue_running_chunks(s, exclude=list(self.inflight))
                log.info("dispatcher %s took the lock; requeued %d chunks left running", self.owner, n)
        if not held and self.has_lock:
            log.warning("dispatcher %s lost the lock; its %d tasks are dropped", self.owner, len(self.inflight))
            self._drop_tasks()
        self.has_lock = held
        return held

    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                self.tick()
            except Exception:  # the loop must survive anything; the failure is logged and retried
                log.exception("dispatcher tick failed")
            self._stop.wait(self.settings.poll_seconds)

    # --- one iteration ---------------------------------------------------------------------------
    def tick(self) -> None:
        """One pass, only while this dispatcher holds the lock."""
        try:
            if not self.hold_lock():
                return
        except Exception:  # e.g. the database is locked: no pass this tick
            log.exception("dispatcher lock check failed")
            return
        for step in (
            self._handle_cancels,
            self._start_pending_jobs,
            self._submit_pending_chunks,
            self._heartbeat,
            self._collect,
            self._expire_leases,
            self._advance_jobs,
        ):
            try:
                step()
            except Exception:  # e.g. Ray unreachable: the other steps still run; this one is retried next tick
                log.exception("dispatcher step %s failed", step.__name__)

    def _forget(self, chunk_id: int) -> ray.ObjectRef | None:
        self.inflight_cpus.pop(chunk_id, None)
        self.inflight_gpus.pop(chunk_id, None)
        self.inflight_attempt.pop(chunk_id, None)
        return self.inflight.pop(chunk_id, None)

    def _log(self, s: Session, job_id: str, msg: str, level: str = "INFO") -> None:
        repo.add_log(s, job_id, msg, level)
        log.log(logging.getLevelName(level), "job %s: %s", job_id, msg)

    def _cancel_tasks(self, s: Session, job_id: str) -> None:
        for chunk in repo.chunks_of(s, job_id):
            ref = self._forget(chunk.id)
            if ref is not None:
                ray.cancel(ref, force=True)

    def _fail_job(self, s: Session, job: Job, msg: str) -> None:
        """FAILED with `msg`; its tasks are stopped and its unfinished children (and theirs) cancelled."""
        if repo.transition(s, job.id, [JobStatus.PENDING, JobStatus.RUNNING], JobStatus.FAILED, msg):
            self._log(s, job.id, msg, "ERROR")
            self._cancel_tasks(s, job.id)
            for child in repo.children_of(s, job.id):
                if not JobStatus(child.status).is_terminal():
                    repo.request_cancel(s, child.id, f"cancelled: its {job.kind} failed")

    def _each_job(self, job_ids: list[str], step: JobStep, what: str) -> None:
        """`step` for each job in a transaction of its own. An error rolls that job's transaction back and fails
        the job ('<what>: <error>'); a database that is locked or unreachable only skips it until the next tick."""
        for job_id in job_ids:
            try:
                with self.factory.begin() as s:
                    job = s.get(Job, job_id)
                    if job is not None:
                        step(s, job)
            except OperationalError:
                log.exception("job %s: %s hit a database error; retried next tick", job_id, what)
            except Exception as exc:
                log.exception("job %s: %s; the job fails", job_id, what)
                try:
                    with self.factory.begin() as s:
                        job = s.get(Job, job_id)
                        if job is not None:
                            self._fail_job(s, job, f"{what}: {describe(exc)}")
                except Exception:
                    log.exception("job %s: could not record its failure; retried next tick", job_id)

    # --- 1. cancels ------------------------------------------------------------------------------
    def _handle_cancels(self) -> None:
        parent = aliased(Job)
        with self.factory() as s:
            requested = select(Job.id).where(
                Job.cancel_requested.is_(True), Job.status.in_([JobStatus.PENDING, JobStatus.RUNNING])
            )
            orphans = (
                select(Job.id)
                .join(parent, parent.id == Job.parent_id)
                .where(
                    Job.status.in_([JobStatus.PENDING, JobStatus.RUNNING]),
                    parent.status.in_([JobStatus.CANCELLED, JobStatus.FAILED]),
                )
            )
            ids = list(dict.fromkeys([*s.scalars(requested), *s.scalars(orphans)]))
        self._each_job(ids, self._cancel_job, "could not cancel")

    def _cancel_job(self, s: Session, job: Job) -> None:
        if JobStatus(job.status).is_terminal():
            return
        parent = s.get(Job, job.parent_id) if job.parent_id else None
        orphaned = parent is not None and parent.status in (JobStatus.CANCELLED, JobStatus.FAILED)
        reason = f"cancelled with its {parent.kind}" if orphaned and parent is not None else "cancelled by request"
        self._cancel_tasks(s, job.id)
        repo.request_cancel(s, job.id, reason)  # PENDING -> CANCELLED, and the same for its descendants
        if repo.transition(s, job.id, [JobStatus.RUNNING], JobStatus.CANCELLED, reason):
            self._log(s, job.id, f"{reason} while running")

    # --- 2. start --------------------------------------------------------------------------------
    def _start_pending_jobs(self) -> None:
        with self.factory() as s:
            q = select(Job.id).where(Job.status == JobStatus.PENDING).order_by(Job.created_at, Job.id)
            ids = list(s.scalars(q))
        self._each_job(ids, self._start_job, "planning failed")

    def _start_job(self, s: Session, job: Job) -> None:
        if job.status != JobStatus.PENDING or job.cancel_requested:
            return  # moved on since it was listed (e.g. cancelled)
        if job.kind == "sweep":
            self._expand_sweep(s, job)
            return
        if job.kind == "pipeline":
            self._advance_pipeline(s, job)
            return
        stage = plans.next_stage(s, job, self.data_dir, None, {})
        assert stage is not None
        if repo.transition(s, job.id, [JobStatus.PENDING], JobStatus.RUNNING, f"stage {stage[0]}"):
            repo.add_chunks(s, job.id, stage[0], stage[1])
            self._log(s, job.id, f"started: stage {stage[0]} with {len(stage[1])} chunks")

    def _expand_sweep(self, s: Session, job: Job) -> None:
        sweep = SweepJob.model_validate({k: v for k, v in job.spec.items() if k != "kind"} | {"kind": "sweep"})
        children = submission.sweep_children(sweep, self.settings.max_sweep_children)
        if not repo.transition(s, job.id, [JobStatus.PENDING], JobStatus.RUNNING, "children submitted"):
            return  # cancelled meanwhile: no children for it
        reused = 0
        for i, child in enumerate(children):
            _, was_reused = submission.submit_sweep_cell(s, child, f"{job.idempotency_key}/{i}", job.id, i)
            reused += was_reused
        runs = f"{len(children) - reused} to run, {reused} reused from earlier succeeded jobs" if reused else ""
        self._log(s, job.id, f"expanded into {len(children)} cells" + (f" ({runs})" if runs else ""))

    # --- 3. submit -------------------------------------------------------------------------------
    def cluster_resources(self) -> tuple[float, float, float]:
        """(CPUs of all alive nodes, the most CPUs one node has, GPUs of all alive nodes): a task asking for
        more CPUs than one node has would never be scheduled."""
        nodes = [n["Resources"] for n in ray.nodes() if n.get("Alive")]
        cpus = [r.get("CPU", 0.0) for r in nodes]
        return float(sum(cpus)), (max(cpus, default=1.0) or 1.0), float(sum(r.get("GPU", 0.0) for r in nodes))

    def gpu_share(self, task: str, cluster_gpus: float) -> float:
        """The GPU share chunk `task` asks Ray for: `task_gpus` for a GPU task when the service's device is not
        cpu and the cluster has GPUs (what `workers.ray_tasks.task_options` requests), else 0."""
        if task in GPU_TASKS and cluster_gpus > 0 and device_name() != "cpu":
            return self.settings.task_gpus
        return 0.0

    def lease_for(self, payload: dict[str, Any]) -> float:
        """Every chunk's lease: renewed by the heartbeat while its task is alive, so it bounds how long a chunk
        goes unheard, not how long it runs."""
        return self.settings.lease_seconds

    def _submit_pending_chunks(self) -> None:
        """Admission control: a chunk is submitted only when the cluster has the CPUs it asks for free (and,
        for a GPU task on a CUDA service, its share of a GPU), so a submitted task starts at once, and a chunk
        waiting for CPUs or a GPU stays PENDING in the record (the progress shows it as such) instead of
        queueing inside Ray. Each lease (and its attempt) is committed before its
        task is submitted: a task never runs for a lease the record does not hold."""
        with self.factory() as s:
            q = (
                select(Chunk.id, Chunk.job_id, Chunk.stage, Chunk.chunk_index)
                .join(Job, Job.id == Chunk.job_id)
                .where(Chunk.status == ChunkStatus.PENDING, Job.status == JobStatus.RUNNING)
                .order_by(Chunk.id)
            )
            pending = list(s.execute(q))
            # a payload never changes: each is read (and its JSON parsed) once, not every tick it waits
            self._payloads = {c.id: self._payloads[c.id] for c in pending if c.id in self._payloads}
            missing = [c.id for c in pending if c.id not in self._payloads]
            for start in range(0, len(missing), 500):
                ids = missing[start : start + 500]
                rows = s.execute(select(Chunk.id, Chunk.payload).where(Chunk.id.in_(ids)))
                self._payloads |= {chunk_id: payload for chunk_id, payload in rows}
        if not pending:
            return
        chunks = [(c.id, c.job_id, c.stage, c.chunk_index, self._payloads[c.id]) for c in pending]
        total, largest, gpus = self.cluster_resources()  # one cluster query per pass, not per chunk
        free = total - sum(self.inflight_cpus.values())
        free_gpus = gpus - sum(self.inflight_gpus.values())
        failed: set[str] = set()
        for chunk_id, job_id, stage, index, payload in chunks:
            if job_id in failed:
                continue
            cpus = min(payload.get("cpus") or self.settings.task_cpus, largest)
            if cpus > free + 1e-9:
                continue  # a smaller chunk further down may still fit
            share = self.gpu_share(payload["task"], gpus)
            if share > free_gpus + 1e-9:
                continue  # a CPU-only chunk further down may still run
            with self.factory.begin() as s:
                if not repo.lease_chunk(s, chunk_id, self.lease_for(payload)):
                    continue
                attempt = int(s.scalar(select(Chunk.attempts).where(Chunk.id == chunk_id)) or 1)
                self._log(s, job_id, f"{stage}[{index}] submitted (attempt {attempt})")
            try:
                ref = submit(
                    payload["task"],
                    payload["kwargs"],
                    cpus,
                    num_gpus=self.settings.task_gpus,
                    attempt=attempt,
                    fault=self.settings.fault_inject,
                )
            except Exception as exc:  # a payload Ray cannot run: its job fails, the others go on
                failed.add(job_id)
                with self.factory.begin() as s:
                    job = s.get(Job, job_id)
                    if job is not None:
                        self._fail_job(s, job, f"{stage}[{index}] not submitted: {describe(exc)}")
                continue
            self.inflight[chunk_id] = ref
            self.inflight_cpus[chunk_id] = cpus
            if share:
                self.inflight_gpus[chunk_id] = share
            self.inflight_attempt[chunk_id] = attempt
            free -= cpus
            free_gpus -= share

    def _heartbeat(self) -> None:
        """Renew the lease of every chunk whose task is alive (not finished: a finished one is collected next)."""
        if not self.inflight:
            return
        ready, _ = ray.wait(list(self.inflight.values()), num_returns=len(self.inflight), timeout=0)
        done = set(ready)
        with self.factory.begin() as s:
            for chunk_id, ref in self.inflight.items():
                if ref not in done:
                    repo.renew_lease(s, chunk_id, self.inflight_attempt[chunk_id], self.settings.lease_seconds)

    # --- 4. collect ------------------------------------------------------------------------------
    def _collect(self) -> None:
        """Each finished task's result (or error) is committed in a transaction of its own, and only then is its
        handle dropped: a failed commit leaves the handle for the next tick."""
        if not self.inflight:
            return
        refs = list(self.inflight.values())
        ready, _ = ray.wait(refs, num_returns=len(refs), timeout=0)
        ready_set = set(ready)
        for chunk_id, ref in list(self.inflight.items()):
            if ref not in ready_set:
                continue
            attempt = self.inflight_attempt.get(chunk_id)
            result: Any = None
            error = None
            try:
                result = ray.get(ref, timeout=60)
            except Exception as exc:
                log.warning("chunk %d (attempt %s) raised: %s", chunk_id, attempt, exc)
                error = describe(exc)
            try:
                with self.factory.begin() as s:
                    self._record_result(s, chunk_id, attempt, result, error)
            except Exception:
                log.exception("chunk %d: could not record its result; retried next tick", chunk_id)
                continue
            self._forget(chunk_id)

    def _record_result(self, s: Session, chunk_id: int, attempt: int | None, result: Any, error: str | None) -> None:
        chunk = s.get(Chunk, chunk_id)
        if chunk is None:
            return
        if error is None and not isinstance(result, dict):
            error = f"the task returned a {type(result).__name__}, not a manifest"
        if chunk.status != ChunkStatus.RUNNING or (attempt is not None and chunk.attempts != attempt):
            self._log(
                s,
                chunk.job_id,
                f"{chunk.stage}[{chunk.chunk_index}]: the outcome of attempt {attempt} is ignored "
                f"(the chunk is {chunk.status} at attempt {chunk.attempts})",
                "WARNING",
            )
            return
        if error is not None:
            self._chunk_error(s, chunk, error, attempt)
            return
        assert isinstance(result, dict)
        if repo.finish_chunk(s, chunk.id, result, attempt):
            secs = result.get("seconds")
            took = f" in {secs:.1f} s" if isinstance(secs, float) else ""
            self._log(s, chunk.job_id, f"{chunk.stage}[{chunk.chunk_index}] done{took}")

    def _expire_leases(self) -> None:
        """RUNNING chunks with no live task here whose lease ran out (a task submitted by a dispatcher that died,
        or lost): retried, or their job fails past max_attempts."""
        with self.factory.begin() as s:
            for chunk in repo.expired_chunks(s, exclude=list(self.inflight)):
                self._chunk_error(
                    s, chunk, f"lease of {self.lease_for(chunk.payload):.0f} s expired: no live task", chunk.attempts
                )

    def _chunk_error(self, s: Session, chunk: Chunk, error: str, attempt: int | None = None) -> None:
        status = repo.fail_chunk(s, chunk.id, error, self.settings.max_attempts, attempt)
        job = s.get(Job, chunk.job_id)
        if status == ChunkStatus.FAILED and job is not None:
            self._fail_job(s, job, f"{chunk.stage}[{chunk.chunk_index}] failed {chunk.attempts} times: {error}")
        elif status == ChunkStatus.PENDING:
            self._log(s, chunk.job_id, f"{chunk.stage}[{chunk.chunk_index}] failed, will retry: {error}", "WARNING")

    # --- 5. advance ------------------------------------------------------------------------------
    def _advance_jobs(self) -> None:
        unfinished = select(Chunk.id).where(Chunk.job_id == Job.id, Chunk.status != ChunkStatus.SUCCEEDED).exists()
        with self.factory() as s:
            q = select(Job.id).where(
                Job.status == JobStatus.RUNNING,
                or_(Job.kind.in_(["sweep", "pipeline"]), ~unfinished),  # a stage job waits while a chunk runs
            )
            ids = list(s.scalars(q.order_by(Job.created_at, Job.id)))
        self._each_job(ids, self._advance_job, "could not advance")
        self._clean_succeeded()

    def _clean_succeeded(self) -> None:
        """After a job's SUCCEEDED commit: its intermediate parts and staging folders go (its outputs stay)."""
        done, self._succeeded = self._succeeded, []
        if not done:
            return
        with self.factory() as s:
            ok = [j for j in done if (job := s.get(Job, j)) is not None and job.status == JobStatus.SUCCEEDED]
        for job_id in ok:
            root = plans.job_dir(self.data_dir, job_id)
            for sub in ("parts", ".staging"):
                shutil.rmtree(root / sub, ignore_errors=True)

    def _advance_job(self, s: Session, job: Job) -> None:
        if job.status != JobStatus.RUNNING or job.cancel_requested:
            return  # the cancel step owns it
        if job.kind == "sweep":
            self._advance_sweep(s, job)
            return
        if job.kind == "pipeline":
            self._advance_pipeline(s, job)
            return
        chunks = repo.chunks_of(s, job.id)
        if not chunks or any(c.status != ChunkStatus.SUCCEEDED for c in chunks):
            return
        results: dict[str, list[dict[str, Any]]] = defaultdict(list)
        for c in chunks:
            results[c.stage].append(c.result or {})
        current = chunks[-1].stage
        nxt = plans.next_stage(s, job, self.data_dir, current, results)
        if nxt is not None:
            repo.add_chunks(s, job.id, nxt[0], nxt[1])
            job.message = f"stage {nxt[0]}"
            self._log(s, job.id, f"stage {nxt[0]} with {len(nxt[1])} chunks")
            return
        job.result = plans.finish(s, job, self.data_dir, results)
        if repo.transition(s, job.id, [JobStatus.RUNNING], JobStatus.SUCCEEDED, "done"):
            self._log(s, job.id, "succeeded")
            self._succeeded.append(job.id)

    def _advance_pipeline(self, s: Session, job: Job) -> None:
        """Errors (e.g. a child spec that does not resolve) propagate: `_each_job` fails the pipeline with them."""
        try:
            msg = pipeline.advance(s, job, submission.submit_spec)
        except Exception as exc:
            raise PipelineError(describe(exc)) from exc
        if msg:
            self._log(s, job.id, msg)

    def _advance_sweep(self, s: Session, job: Job) -> None:
        # its cells; a sweep whose children were entered by parent alone (no member rows) owns those children
        members = repo.sweep_members(s, job.id) or [(c, False) for c in repo.children_of(s, job.id)]
        children = [c for c, _ in members]
        if not children or any(JobStatus(c.status) not in TERMINAL for c in children):
            return
        failed = [c.id for c in children if c.status != JobStatus.SUCCEEDED]
        reused = [c.id for c, was_reused in members if was_reused]
        job.result = {"children": [c.id for c in children], "failed": failed, "reused": reused}
        to = JobStatus.SUCCEEDED if not failed else JobStatus.FAILED
        msg = "all children succeeded" if not failed else f"{len(failed)} of {len(children)} children did not succeed"
        if repo.transition(s, job.id, [JobStatus.RUNNING], to, msg):
            self._log(s, job.id, msg)


LOCK_NAME = "dispatcher"


class PipelineError(Exception):
    """A pipeline phase that could not be taken; the message says which child and why."""

    def __str__(self) -> str:
        return f"pipeline: {self.args[0]}"
