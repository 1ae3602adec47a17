"""The `pipeline` job: the paper's experiment as a chain of child jobs.

    generate (unless a dataset_id is given) -> augment -> train (agents x {original, augmented} x seeds)
    -> evaluate (one per train job, submitted as soon as its train job succeeds)

HD's controller is by default the dataset's SCoTS controller (CRL on antmaze stitch, GCIQL elsewhere) trained
on the original data with the same seed (SCoTS's setup), so HD's train jobs are submitted once that train job
has succeeded; HD is evaluated with the SCoTS code's step budget for the dataset unless `hd_max_steps` is set.

The phase is read off the children every tick (nothing else is stored), and every child is submitted with a
key derived from the pipeline's idempotency key, so a restarted server or a repeated tick never creates a
child twice. A failed or cancelled child fails the pipeline and cancels the rest. When every evaluation has
succeeded the pipeline's result is the success table (agent x augmented, mean ± std over seeds).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

from sqlalchemy.orm import Session

from scots_core.config import _merge
from scots_core.experiment import eval_seed
from scots_core.hyperparams import dataset_kind, hd_controller, hd_step_budget
from service import repo, results
from service.models import Job, JobStatus
from service.schemas import AgentName, AugmentJob, ChildSpec, EvaluateJob, GenerateJob, PipelineJob, TrainJob

Submit = Callable[[Session, ChildSpec, str, str], tuple[Job, bool]]


def _fail(session: Session, job: Job, children: list[Job], message: str) -> None:
    for child in children:
        if not JobStatus(child.status).is_terminal():
            child.cancel_requested = True
            repo.transition(session, child.id, [JobStatus.PENDING], JobStatus.CANCELLED, "cancelled with its pipeline")
    repo.transition(session, job.id, [JobStatus.PENDING, JobStatus.RUNNING], JobStatus.FAILED, message)


def success_table(session: Session, pipeline_id: str) -> list[dict[str, Any]]:
    """A pipeline's result: evaluation success grouped by agent × augmented (mean, std, n over seeds)."""
    conditions = results.parse_filter(f"pipeline={pipeline_id}")
    return results.table_rows(session, "evaluate", conditions, "eval/success", ["agent", "augmented"], "last")


def advance(session: Session, job: Job, submit: Submit) -> str | None:
    """Move the pipeline one phase on; returns a log message when something changed."""
    spec = PipelineJob.model_validate(job.spec)
    children = repo.children_of(session, job.id)
    by_key = {c.idempotency_key: c for c in children}

    def key(suffix: str) -> str:
        return f"{job.idempotency_key}/{suffix}"

    def child(suffix: str, body: ChildSpec) -> Job | None:
        """The child under `suffix`, submitted now if missing (then None: wait for it)."""
        if key(suffix) in by_key:
            return by_key[key(suffix)]
        submit(session, body, key(suffix), job.id)
        return None

    bad = [c for c in children if c.status in (JobStatus.FAILED, JobStatus.CANCELLED)]
    if bad:
        msg = f"child {bad[0].kind} job {bad[0].id} {bad[0].status}: {bad[0].message}"
        _fail(session, job, children, msg)
        return msg
    if job.status == JobStatus.PENDING:
        # the compare-and-set comes before any child is created: a cancel that landed first wins
        if not repo.transition(session, job.id, [JobStatus.PENDING], JobStatus.RUNNING, "started"):
            return None

    dataset_id = spec.dataset_id
    if dataset_id is None:
        gen = child("generate", GenerateJob(dataset=spec.dataset, episodes=spec.episodes, seed=spec.seed))
        if gen is None or gen.status != JobStatus.SUCCEEDED:
            job.message = "phase generate"
            return "submitted generate" if gen is None else None
        dataset_id = str(gen.result["dataset_id"])  # type: ignore[index]
    aug_body = AugmentJob(
        dataset_id=dataset_id, profile=spec.augment_profile, seed=spec.seed, overrides=spec.augment_overrides
    )
    aug = child("augment", aug_body)
    if aug is None or aug.status != JobStatus.SUCCEEDED:
        job.message = "phase augment"
        return "submitted augment" if aug is None else None
    aug_id = str(aug.result["dataset_id"])  # type: ignore[index]

    cells = [(a, d, s) for a in spec.agents for d in ("original", "augmented") for s in spec.seeds]
    submitted = []
    evaluations: list[Job | None] = []

    def train_body(agent: AgentName, data: str, seed: int, controller_id: str | None = None) -> TrainJob:
        ids = [dataset_id] if data == "original" else ([aug_id] if spec.aug_only else [dataset_id, aug_id])
        overrides = spec.train_overrides.get(agent, {})
        return TrainJob(
            agent=agent,
            dataset_ids=ids,
            profile=spec.train_profile,
            seed=seed,
            overrides=overrides,
            controller_id=controller_id,
        )

    kind = dataset_kind(f"{spec.dataset}.npz")
    ctrl_agent = hd_controller(kind) if spec.hd_controller == "original" else spec.hd_controller.split("-")[0]
    for agent, data, seed in cells:
        controller_id = None
        body = train_body(agent, data, seed)
        if agent == "hd" and spec.hd_controller != "own":
            ctrl = child(f"train/{ctrl_agent}/original/s{seed}", train_body(ctrl_agent, "original", seed))  # type: ignore[arg-type]
            if ctrl is None or ctrl.status != JobStatus.SUCCEEDED:
                evaluations.append(None)  # HD waits for its controller
                continue
            controller_id = str(ctrl.result["checkpoint_id"])  # type: ignore[index]
            # the HD config records (and tracks subgoals as) the controller it is given
            over = _merge(spec.train_overrides.get("hd", {}), {"controller": {"agent": ctrl_agent}})
            body = body.model_copy(update={"overrides": over, "controller_id": controller_id})
        train = child(f"train/{agent}/{data}/s{seed}", body)
        if train is None:
            submitted.append(f"train {agent}/{data}/s{seed}")
            evaluations.append(None)
            continue
        if train.status != JobStatus.SUCCEEDED:
            evaluations.append(None)
            continue
        ev_body = EvaluateJob(
            checkpoint_id=str(train.result["checkpoint_id"]),  # type: ignore[index]
            episodes=spec.eval_episodes,
            tasks=spec.eval_tasks,
            seed=eval_seed(seed),  # the cell's evaluation seed, as `scots evaluate` and the reproduction use
            max_steps=(spec.hd_max_steps or hd_step_budget(kind)) if agent == "hd" else spec.max_steps,
            chunk_episodes=spec.chunk_episodes,
        )
        ev = child(f"evaluate/{agent}/{data}/s{seed}", ev_body)
        if ev is None:
            submitted.append(f"evaluate {agent}/{data}/s{seed}")
        evaluations.append(ev)
    done = sum(1 for e in evaluations if e is not None and e.status == JobStatus.SUCCEEDED)
    job.message = f"phase train/evaluate: {done} of {len(cells)} evaluations done"
    if done < len(cells):
        return f"submitted {', '.join(submitted)}" if submitted else None
    table = success_table(session, job.id)
    job.result = {
        "table": table,
        "dataset_id": dataset_id,
        "augmented_dataset_id": aug_id,
        "evaluations": [e.id for e in evaluations if e is not None],
    }
    repo.transition(session, job.id, [JobStatus.RUNNING], JobStatus.SUCCEEDED, "done")
    return "succeeded: " + "; ".join(
        f"{r['agent']} augmented={r['augmented']}: {r['mean']:.2f} ± {r['std']:.2f} (n={r['n']})" for r in table
    )
