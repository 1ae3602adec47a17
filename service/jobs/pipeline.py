"""The `pipeline` job: the paper's experiment as a chain of child jobs.

    generate (unless a dataset_id is given) -> augment -> train (agents x {original, augmented} x seeds)
    -> evaluate (one per train job and goal suite, submitted as soon as its train job succeeds)

The cells, their controllers and their evaluations are `scots_core.experiment.plan_cells`'s, as
`experiments/reproduce.py` runs them; the pipeline is their database executor.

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

from scots_core.experiment import plan_cells
from scots_core.profiles import merge
from service.db import repo
from service.db.models import Job, JobStatus
from service.jobs import results
from service.jobs.schemas import AugmentJob, ChildSpec, EvaluateJob, GenerateJob, PipelineJob, TrainJob

# the pipeline's HD controller choice as `plan_cells` names it, and its data variants as its child keys name them
CONTROLLERS = {"original": "original", "gciql-original": "gciql", "crl-original": "crl", "own": "own"}
DATA_KEYS = {"original": "original", "scots": "augmented"}
Submit = Callable[[Session, ChildSpec, str, str], tuple[Job, bool]]


def _fail(session: Session, job: Job, children: list[Job], message: str) -> None:
    for child in children:
        if not JobStatus(child.status).is_terminal():
            child.cancel_requested = True
            repo.transition(session, child.id, [JobStatus.PENDING], JobStatus.CANCELLED, "cancelled with its pipeline")
    repo.transition(session, job.id, [JobStatus.PENDING, JobStatus.RUNNING], JobStatus.FAILED, message)


def success_table(session: Session, pipeline_id: str, by_suite: bool = False) -> list[dict[str, Any]]:
    """A pipeline's result: evaluation success grouped by agent × augmented (× goal suite when it evaluates on
    more than one) (mean, std, n over seeds)."""
    conditions = results.parse_filter(f"pipeline={pipeline_id}")
    group = ["agent", "augmented", *(["eval.suite"] if by_suite else [])]
    return results.table_rows(session, "evaluate", conditions, "eval/success", group, "last")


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

    cells = plan_cells(
        [spec.dataset],
        spec.agents,
        ("original", "scots"),
        spec.seeds,
        spec.protocol,
        spec.suites,
        spec.eval_episodes,
        spec.max_steps,
        spec.hd_max_steps,
        CONTROLLERS[spec.hd_controller],
    )
    submitted = []
    evaluations: list[Job | None] = []

    def train_body(agent: str, data: str, seed: int) -> TrainJob:
        ids = [dataset_id] if data == "original" else ([aug_id] if spec.aug_only else [dataset_id, aug_id])
        return TrainJob(
            agent=agent,
            dataset_ids=ids,
            profile=spec.train_profile,
            seed=seed,
            overrides=spec.train_overrides.get(agent, {}),
        )

    for cell in cells:
        data = DATA_KEYS[cell.data]
        body = train_body(cell.agent, cell.data, cell.seed)
        if cell.controller is not None:
            ctrl_cell = cell.controller
            ctrl_key = f"train/{ctrl_cell.agent}/{DATA_KEYS[ctrl_cell.data]}/s{ctrl_cell.seed}"
            ctrl = child(ctrl_key, train_body(ctrl_cell.agent, ctrl_cell.data, ctrl_cell.seed))
            if ctrl is None or ctrl.status != JobStatus.SUCCEEDED:
                evaluations += [None] * len(cell.evaluations)  # HD waits for its controller
                continue
            controller_id = str(ctrl.result["checkpoint_id"])  # type: ignore[index]
            # the HD config records (and tracks subgoals as) the controller it is given
            over = merge(spec.train_overrides.get("hd", {}), {"controller": {"agent": ctrl_cell.agent}})
            body = body.model_copy(update={"overrides": over, "controller_id": controller_id})
        name = f"{cell.agent}/{data}/s{cell.seed}"
        train = child(f"train/{name}", body)
        if train is None:
            submitted.append(f"train {name}")
        if train is None or train.status != JobStatus.SUCCEEDED:
            evaluations += [None] * len(cell.evaluations)
            continue
        for ev in cell.evaluations:
            ev_body = EvaluateJob(
                checkpoint_id=str(train.result["checkpoint_id"]),  # type: ignore[index]
                episodes=ev.episodes,
                tasks=spec.eval_tasks,
                seed=ev.seed,  # the cell's evaluation seed, as `scots evaluate` and the reproduction use
                max_steps=ev.max_steps,
                chunk_episodes=spec.chunk_episodes,
                suite=ev.suite,
                pairs=ev.pairs,
                suite_seed=ev.suite_seed,
            )
            suffix = "" if (ev.protocol, ev.suite) == ("validation", "ogbench") else f"/{ev.protocol}-{ev.suite}"
            evaluation = child(f"evaluate/{name}{suffix}", ev_body)
            if evaluation is None:
                submitted.append(f"evaluate {name}{suffix}")
            evaluations.append(evaluation)
    total = sum(len(c.evaluations) for c in cells)
    done = sum(1 for e in evaluations if e is not None and e.status == JobStatus.SUCCEEDED)
    job.message = f"phase train/evaluate: {done} of {total} evaluations done"
    if done < total:
        return f"submitted {', '.join(submitted)}" if submitted else None
    table = success_table(session, job.id, len(cells[0].evaluations) > 1)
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
