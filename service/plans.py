"""How each job kind becomes stages of chunks, and what a finished job leaves in the record.

A plan is pure bookkeeping: it names the worker task and the arguments (paths under the job's folder) of
every chunk of the next stage, given the results of the stages before. The dispatcher runs them.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from sqlalchemy.orm import Session

from scots_core.config import AugmentSpec
from scots_core.envs import parse_env_id
from scots_core.generate import GenerateConfig
from service import repo
from service.models import Artifact, Job

Payload = dict[str, Any]
Stage = tuple[str, list[Payload]]


class PlanError(Exception):
    """The job cannot be planned (e.g. its input artefact is gone); the job fails with this message."""


def job_dir(data_dir: Path, job_id: str) -> Path:
    """A job's own folder under the data dir (staging, parts, outputs)."""
    return (data_dir / "jobs" / job_id).resolve()


def _chunk(task: str, cpus: float | None = None, long: bool = False, **kwargs: Any) -> Payload:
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


# --- generate ------------------------------------------------------------------------------------------
def plan_generate(job: Job, data_dir: Path, stage: str | None, results: dict[str, list[dict]]) -> Stage | None:
    """The generate job's next stage: episode chunks per split, then one assemble chunk; None when done."""
    cfg = GenerateConfig.model_validate(job.spec["generate"])
    step = int(job.spec["chunk_episodes"])
    root = job_dir(data_dir, job.id)
    if stage is None:
        payloads = [
            _chunk(
                "generate_chunk",
                cfg=job.spec["generate"],
                split=split,
                first=first,
                count=min(step, total - first),
                out=str(root / "parts" / f"{split}-{first:07d}.npz"),
            )
            for split, total in (("train", cfg.episodes), ("val", cfg.val_episodes))
            for first in range(0, total, step)
        ]
        return "episodes", payloads
    if stage == "episodes":
        parts = [r["files"][0]["path"] for r in results["episodes"]]
        train = [p for p in parts if Path(p).name.startswith("train-")]
        val = [p for p in parts if Path(p).name.startswith("val-")]
        return "assemble", [
            _chunk(
                "generate_assemble",
                cfg=job.spec["generate"],
                train_parts=train,
                val_parts=val,
                out_dir=str(root / "out"),
            )
        ]
    return None


def finish_generate(session: Session, job: Job, data_dir: Path, results: dict[str, list[dict]]) -> dict[str, Any]:
    """Register the dataset artefacts and metrics of a finished generate job; returns its result."""
    out = results["assemble"][0]
    cfg = GenerateConfig.model_validate(job.spec["generate"])
    ids = []
    for entry, kind in zip(out["files"], ("dataset", "dataset-val"), strict=True):
        art = repo.add_artifact(
            session,
            job.id,
            kind,
            Path(entry["path"]).name,
            str(Path(entry["path"]).relative_to(data_dir.resolve())),
            entry["sha256"],
            entry["bytes"],
            {"dataset": cfg.dataset, "env": parse_env_id(cfg.dataset)[1], "config_hash": job.config_hash},
        )
        ids.append(art.id)
    repo.append_metrics(session, job.id, [(k, 0, v) for k, v in out["metrics"].items()])
    repo.write_params(session, job.id, flatten("", {"generate": job.spec["generate"]}, {}))
    return {"dataset_id": ids[0], "val_dataset_id": ids[1], "metrics": out["metrics"]}


# --- augment -------------------------------------------------------------------------------------------
def _input_dataset(session: Session, job: Job, data_dir: Path) -> tuple[Path, str, str]:
    """(path, name, env id) of the augment job's input dataset artefact."""
    art = session.get(Artifact, job.spec["dataset_id"])
    if art is None or art.kind != "dataset":
        raise PlanError(f"dataset_id '{job.spec['dataset_id']}' is not a dataset artefact")
    path = (data_dir / art.path).resolve()
    if not path.is_file():
        raise PlanError(f"dataset artefact {art.id} is missing its file")
    name = art.name.removesuffix(".npz")
    return path, name, (art.meta or {}).get("env") or parse_env_id(name)[1]


def plan_augment(
    session: Session, job: Job, data_dir: Path, stage: str | None, results: dict[str, list[dict]]
) -> Stage | None:
    """The augment job's next stage: train, stitch chunks, refine chunks, finalize; None when done."""
    from scots_core.augment import chunk_ranges

    spec = AugmentSpec.model_validate(job.spec["augment"])
    dataset, name, env_id = _input_dataset(session, job, data_dir)
    root = job_dir(data_dir, job.id)
    ck = str(root / "out" / "checkpoints")
    ranges = chunk_ranges(spec)
    if stage is None:  # φ, inverse dynamics and stitcher are independent: three parallel chunks
        return "train", [
            _chunk(
                "augment_train",
                cpus=spec.threads,
                long=True,
                dataset=str(dataset),
                spec=job.spec["augment"],
                ck_dir=ck,
                checkpoints={},
                only=[part],
            )
            for part in ("stitcher", "phi", "invdyn")
        ]
    if stage == "train":
        return "stitch", [
            _chunk(
                "augment_stitch",
                cpus=spec.threads,
                dataset=str(dataset),
                spec=job.spec["augment"],
                ck_dir=ck,
                first=first,
                count=count,
                out=str(root / "parts" / f"stitched-{first:07d}.npy"),
            )
            for first, count in ranges
        ]
    if stage == "stitch":
        return "refine", [
            _chunk(
                "augment_refine",
                cpus=spec.threads,
                spec=job.spec["augment"],
                ck_dir=ck,
                first=first,
                stitched=r["files"][0]["path"],
                out=str(root / "parts" / f"refined-{first:07d}.npy"),
            )
            for (first, _), r in zip(ranges, results["stitch"], strict=True)
        ]
    if stage == "refine":
        return "finalize", [
            _chunk(
                "augment_finalize",
                cpus=spec.threads,
                dataset=str(dataset),
                name=name,
                env_id=env_id,
                spec=job.spec["augment"],
                ck_dir=ck,
                stitched_parts=[r["files"][0]["path"] for r in results["stitch"]],
                refined_parts=[r["files"][0]["path"] for r in results["refine"]],
                out_dir=str(root / "out"),
                replay_samples=int(job.spec["replay_samples"]),
            )
        ]
    return None


def finish_augment(session: Session, job: Job, data_dir: Path, results: dict[str, list[dict]]) -> dict[str, Any]:
    """Register the augmented datasets, plot, manifest and checkpoints, and write params + metrics."""
    out = results["finalize"][0]
    root = data_dir.resolve()
    kinds = ("dataset", "dataset-val", "plot", "manifest")
    ids: dict[str, str] = {}
    for entry, kind in zip(out["files"], kinds, strict=True):
        p = Path(entry["path"])
        meta = {"config_hash": job.config_hash, "source_dataset_id": job.spec["dataset_id"]}
        art = repo.add_artifact(
            session, job.id, kind, p.name, str(p.relative_to(root)), entry["sha256"], entry["bytes"], meta
        )
        ids[kind] = art.id
    for entry in (e for r in results["train"] for e in r["files"]):
        p = Path(entry["path"])
        repo.add_artifact(
            session,
            job.id,
            "checkpoint",
            p.name,
            str(p.relative_to(root)),
            entry["sha256"],
            entry["bytes"],
            {"config_hash": job.config_hash},
        )
    rows = [
        (key, step, value)
        for r in results["train"]
        for _stage, step, info in r["history"]
        for key, value in info.items()
    ]
    for label, prefix in (("augmented", ""), ("original", "original/"), ("stitched (unrefined)", "unrefined/")):
        rows += [(prefix + k, 0, v) for k, v in out["metrics"][label].items()]
    repo.append_metrics(session, job.id, rows)
    repo.write_params(
        session, job.id, flatten("", {"augment": job.spec["augment"]}, {}) | {"dataset_id": job.spec["dataset_id"]}
    )
    return {
        "dataset_id": ids["dataset"],
        "val_dataset_id": ids["dataset-val"],
        "plot_id": ids["plot"],
        "manifest_id": ids["manifest"],
        "metrics": out["metrics"]["augmented"],
    }


# --- train ---------------------------------------------------------------------------------------------
def _dataset_paths(session: Session, ids: list[str], data_dir: Path) -> list[Artifact]:
    arts = []
    for i in ids:
        art = session.get(Artifact, i)
        if art is None or art.kind != "dataset" or not (data_dir / art.path).is_file():
            raise PlanError(f"dataset artefact '{i}' is gone")
        arts.append(art)
    return arts


def _env_of(art: Artifact) -> str | None:
    from scots_core.agents import dataset_kind

    env = (art.meta or {}).get("env")
    if env:
        return str(env)
    kind = dataset_kind(art.name)
    return kind.env_id if kind is not None else None


def plan_train(session: Session, job: Job, data_dir: Path, stage: str | None) -> Stage | None:
    """One agent-training chunk on the dataset artefacts (with a controller checkpoint for HD)."""
    if stage is not None:
        return None
    arts = _dataset_paths(session, job.spec["dataset_ids"], data_dir)
    controller = None
    if job.spec.get("controller_id"):
        ck = session.get(Artifact, job.spec["controller_id"])
        if ck is None:
            raise PlanError(f"controller artefact '{job.spec['controller_id']}' is gone")
        controller = str((data_dir / ck.path).resolve())
    cfg = job.spec["train"]
    return "train", [
        _chunk(
            "agent_train",
            cpus=cfg.get("threads", 2),
            long=True,
            cfg=cfg,
            datasets=[str((data_dir / a.path).resolve()) for a in arts],
            seed=int(job.spec["seed"]),
            out_dir=str(job_dir(data_dir, job.id) / "out" / "checkpoint"),
            controller=controller,
        )
    ]


def finish_train(session: Session, job: Job, data_dir: Path, results: dict[str, list[dict]]) -> dict[str, Any]:
    """Register the checkpoint artefact and write the train params and losses."""
    out = results["train"][0]
    root = data_dir.resolve()
    arts = _dataset_paths(session, job.spec["dataset_ids"], data_dir)
    augmented = any("source_dataset_id" in (a.meta or {}) for a in arts)
    env = _env_of(arts[0])
    meta = {"agent": job.spec["agent"], "env": env, "config_hash": job.config_hash, "train_job_id": job.id}
    ids = []
    for entry in out["files"]:
        p = Path(entry["path"])
        kind = "checkpoint" if p.name == "agent.pt" else "checkpoint-file"
        art = repo.add_artifact(
            session, job.id, kind, p.name, str(p.relative_to(root)), entry["sha256"], entry["bytes"], meta
        )
        ids.append(art.id)
    rows = [(f"train/{k}" if "/" not in k else k, step, v) for step, info in out["history"] for k, v in info.items()]
    repo.append_metrics(session, job.id, rows)
    params = {
        "agent": job.spec["agent"],
        "profile": job.spec["profile"],
        "seed": job.spec["seed"],
        "dataset": [a.name.removesuffix(".npz") for a in arts],
        "dataset_ids": job.spec["dataset_ids"],
        "augmented": augmented,
        "env": env,
    }
    repo.write_params(session, job.id, params | flatten("train", out["config"], {}))
    return {"checkpoint_id": ids[0], "seconds": out["seconds"], "augmented": augmented, "env": env}


# --- evaluate ------------------------------------------------------------------------------------------
def plan_evaluate(
    session: Session, job: Job, data_dir: Path, stage: str | None, results: dict[str, list[dict]]
) -> Stage | None:
    """Episode chunks of the evaluation, then one summary chunk; None when done."""
    spec = job.spec
    ck = session.get(Artifact, spec["checkpoint_id"])
    if ck is None or not (data_dir / ck.path).is_file():
        raise PlanError(f"checkpoint artefact '{spec['checkpoint_id']}' is gone")
    ck_dir = str((data_dir / ck.path).resolve().parent)
    if stage is None:
        plan = [[t, i] for t in spec["tasks"] for i in range(int(spec["episodes"]))]
        step = int(spec["chunk_episodes"])
        return "episodes", [
            _chunk(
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
            _chunk(
                "evaluate_summarize",
                parts=[r["episodes"] for r in results["episodes"]],
                env=spec["env"],
                title=f"{(ck.meta or {}).get('agent', 'agent')} {ck.job_id}",
                out_dir=str(job_dir(data_dir, job.id) / "out"),
            )
        ]
    return None


def finish_evaluate(session: Session, job: Job, data_dir: Path, results: dict[str, list[dict]]) -> dict[str, Any]:
    """Register the evaluation report and plot, and write `eval/*` metrics (per task and overall)."""
    out = results["summary"][0]
    summary = out["summary"]
    root = data_dir.resolve()
    ids = {}
    for entry, kind in zip(out["files"], ("eval", "plot"), strict=True):
        p = Path(entry["path"])
        meta = {"checkpoint_id": job.spec["checkpoint_id"], "config_hash": job.config_hash}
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
    }
    if job.parent_id is not None:
        params["pipeline"] = job.parent_id
    repo.write_params(session, job.id, params)
    return {"success": summary["success"], "tasks": summary["tasks"], "eval_id": ids["eval"], "plot_id": ids["plot"]}


def next_stage(
    session: Session, job: Job, data_dir: Path, stage: str | None, results: dict[str, list[dict]]
) -> Stage | None:
    """Dispatch to the job kind's `plan_*`: the next stage's chunk payloads, or None when none is left."""
    if job.kind == "generate":
        return plan_generate(job, data_dir, stage, results)
    if job.kind == "augment":
        return plan_augment(session, job, data_dir, stage, results)
    if job.kind == "train":
        return plan_train(session, job, data_dir, stage)
    if job.kind == "evaluate":
        return plan_evaluate(session, job, data_dir, stage, results)
    raise PlanError(f"job kind '{job.kind}' has no stages")


def finish(session: Session, job: Job, data_dir: Path, results: dict[str, list[dict]]) -> dict[str, Any]:
    """Dispatch to the job kind's `finish_*` after its last stage; returns the job's result."""
    if job.kind == "generate":
        return finish_generate(session, job, data_dir, results)
    if job.kind == "train":
        return finish_train(session, job, data_dir, results)
    if job.kind == "evaluate":
        return finish_evaluate(session, job, data_dir, results)
    return finish_augment(session, job, data_dir, results)
