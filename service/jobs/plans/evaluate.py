"""The `evaluate` job: episode chunks, then the summary, eval.json and the rollout plot."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from sqlalchemy.orm import Session

from scots_core.evaluate import evaluation_plan
from service.db import repo
from service.db.models import Artifact, Job
from service.jobs import lineage
from service.jobs.plans.common import PlanError, Stage, chunk, job_dir


def plan_evaluate(
    session: Session, job: Job, data_dir: Path, stage: str | None, results: dict[str, list[dict]]
) -> Stage | None:
    """Episode chunks of the evaluation, then one summary chunk; None when done."""
    spec = job.spec
    ck = session.get(Artifact, spec["checkpoint_id"])
    if ck is None or not (data_dir / ck.path).is_file():
        raise PlanError(f"checkpoint artefact '{spec['checkpoint_id']}' is gone")
    ck_dir = str((data_dir / ck.path).resolve().parent)
    if stage not in (None, "episodes"):
        return None
    ev = evaluation_plan(
        Path(ck_dir),
        spec["env"],
        int(spec["seed"]),
        int(spec["max_steps"]),
        int(spec["episodes"]),
        spec["tasks"],
        spec.get("suite", "ogbench"),
        int(spec.get("pairs", 50)),
        int(spec.get("suite_seed", 0)),
    )
    if stage is None:
        plan = [[e.task_id, e.index] if e.pair is None else [e.task_id, e.index, e.pair] for e in ev.episodes]
        step = int(spec["chunk_episodes"])
        return "episodes", [
            chunk(
                "evaluate_chunk",
                checkpoint_dir=ck_dir,
                env=spec["env"],
                episodes=plan[k : k + step],
                seed=int(spec["seed"]),
                max_steps=int(spec["max_steps"]),
            )
            for k in range(0, len(plan), step)
        ]
    if stage == "episodes":
        return "summary", [
            chunk(
                "evaluate_summarize",
                parts=[r["episodes"] for r in results["episodes"]],
                env=spec["env"],
                title=f"{(ck.meta or {}).get('agent', 'agent')} {ck.job_id}",
                out_dir=str(job_dir(data_dir, job.id) / "out"),
                seed=int(spec["seed"]),
                max_steps=int(spec["max_steps"]),
                suite=ev.suite,
                fingerprint=ev.fingerprint,
            )
        ]
    return None


def finish_evaluate(session: Session, job: Job, data_dir: Path, results: dict[str, list[dict]]) -> dict[str, Any]:
    """Register the evaluation report and plot, and write `eval/*` metrics (per task and overall)."""
    out = results["summary"][0]
    summary = out["summary"]
    root = data_dir.resolve()
    ids = {}
    agent = session.get(Artifact, job.spec["checkpoint_id"])
    inputs = [lineage.input_entry(agent, "agent")] if agent is not None else []
    for entry, kind in zip(out["files"], ("eval", "plot"), strict=True):
        p = Path(entry["path"])
        meta = {"checkpoint_id": job.spec["checkpoint_id"], "config_hash": job.config_hash, "inputs": inputs}
        ids[kind] = repo.add_artifact(
            session, job.id, kind, p.name, str(p.relative_to(root)), entry["sha256"], entry["bytes"], meta
        ).id
    rows = [("eval/success", 0, summary["success"])]
    for task, t in summary["tasks"].items():
        rows += [(f"eval/task{task}/success", 0, t["success"]), (f"eval/task{task}/length_mean", 0, t["length_mean"])]
    repo.append_metrics(session, job.id, rows)
    ck = session.get(Artifact, job.spec["checkpoint_id"])
    train_params = repo.params_of(session, ck.job_id) if ck is not None and ck.job_id else {}
    params = {k: v for k, v in train_params.items() if not k.startswith("train.")} | {
        "checkpoint_id": job.spec["checkpoint_id"],
        "eval.env": job.spec["env"],
        "eval.episodes": job.spec["episodes"],
        "eval.tasks": job.spec["tasks"],
        "eval.seed": job.spec["seed"],
        "eval.max_steps": job.spec["max_steps"],
        "eval.suite": job.spec.get("suite", "ogbench"),
    }
    fingerprint = summary.get("fingerprint")
    if fingerprint is not None:  # tables put only runs of one fingerprint in a cell (service.jobs.results)
        params |= {"eval.fingerprint": fingerprint["hash"], "eval.fingerprint_fields": fingerprint["fields"]}
        if job.spec.get("suite") == "heldout":
            params |= {"eval.pairs": job.spec["pairs"], "eval.suite_seed": job.spec["suite_seed"]}
    if job.parent_id is not None:
        params["pipeline"] = job.parent_id
        parent = session.get(Job, job.parent_id)
        if parent is not None and parent.parent_id is not None:  # a pipeline of a sweep (the paper's table)
            params["sweep"] = parent.parent_id
    repo.write_params(session, job.id, params)
    return {"success": summary["success"], "tasks": summary["tasks"], "eval_id": ids["eval"], "plot_id": ids["plot"]}
