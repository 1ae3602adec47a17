"""Lineage: what an artefact or a result was computed from, as a graph of artefacts and the jobs that made them.

Every artefact registered by a job records its inputs in `meta["inputs"]`: `{id, sha256, role}` per input, the
sha256 being the input's content hash at the time it was used. The chain runs

    dataset (generated or uploaded) -> φ, stitcher, inverse dynamics (augment's checkpoints)
    -> augmented dataset -> agent checkpoint (HD: and its controller checkpoint) -> evaluation report

Artefacts registered before inputs were recorded get theirs derived from what the record already holds (an
augmented dataset's `source_dataset_id` and its job's checkpoints, a checkpoint's train job's `dataset_ids`
and `controller_id`, an evaluation's `checkpoint_id`); such edges carry no recorded sha256.
"""

from __future__ import annotations

from typing import Any

from sqlalchemy import select
from sqlalchemy.orm import Session

from scots_core.augment import CHECKPOINT_FILES
from service.db.models import Artifact, Job

MAX_NODES = 500  # a lineage larger than this is cut (the answer says so)
ROLE_OF_FILE = {name: role for role, name in CHECKPOINT_FILES.items()}  # phi.pt -> phi, ...


def input_entry(art: Artifact, role: str) -> dict[str, Any]:
    """The record of `art` used as an input in `role`, with its content hash at the time of use."""
    return {"id": art.id, "sha256": art.sha256, "role": role}


def augment_checkpoint_role(name: str) -> str:
    return ROLE_OF_FILE.get(name, "checkpoint")


def _derived_inputs(session: Session, art: Artifact) -> list[dict[str, Any]]:
    meta = art.meta or {}
    out: list[dict[str, Any]] = []
    if "source_dataset_id" in meta:
        out.append({"id": meta["source_dataset_id"], "sha256": None, "role": "source"})
        if art.job_id is not None:
            q = select(Artifact).where(Artifact.job_id == art.job_id, Artifact.kind == "checkpoint")
            out += [
                {"id": c.id, "sha256": None, "role": augment_checkpoint_role(c.name)}
                for c in session.scalars(q.order_by(Artifact.created_at))
            ]
    elif "checkpoint_id" in meta:
        out.append({"id": meta["checkpoint_id"], "sha256": None, "role": "agent"})
    elif art.kind in ("checkpoint", "checkpoint-file") and art.job_id is not None:
        job = session.get(Job, art.job_id)
        spec = job.spec if job is not None else {}
        out += [{"id": i, "sha256": None, "role": "data"} for i in spec.get("dataset_ids") or []]
        if spec.get("controller_id"):
            out.append({"id": spec["controller_id"], "sha256": None, "role": "controller"})
        if job is not None and job.kind == "augment":
            out.append({"id": spec.get("dataset_id"), "sha256": None, "role": "data"})
    return [e for e in out if e["id"]]


def inputs_of(session: Session, art: Artifact) -> list[dict[str, Any]]:
    """The recorded inputs of `art`, else the ones derived from older records."""
    recorded = (art.meta or {}).get("inputs")
    return list(recorded) if isinstance(recorded, list) else _derived_inputs(session, art)


def _node(art: Artifact | None, art_id: str, jobs: dict[str, Job]) -> dict[str, Any]:
    if art is None:
        return {"id": art_id, "missing": True}
    job = jobs.get(art.job_id) if art.job_id else None
    return {
        "id": art.id,
        "kind": art.kind,
        "name": art.name,
        "sha256": art.sha256,
        "job_id": art.job_id,
        "job_kind": job.kind if job is not None else None,
        "job_status": job.status if job is not None else None,
        "config_hash": (art.meta or {}).get("config_hash"),
        "missing": False,
    }


def lineage(session: Session, roots: list[Artifact]) -> dict[str, Any]:
    """The graph upstream of `roots`: nodes (artefacts, with the job that made each) and edges input -> output.

    An edge's `sha256_matches` is False when the input's content hash now differs from the one recorded when it
    was used (the file was replaced since), None when no hash was recorded."""
    arts: dict[str, Artifact | None] = {a.id: a for a in roots}
    edges: list[dict[str, Any]] = []
    frontier = list(roots)
    truncated = False
    while frontier:
        nxt: list[Artifact] = []
        for art in frontier:
            for entry in inputs_of(session, art):
                src_id = str(entry["id"])
                if src_id not in arts:
                    if len(arts) >= MAX_NODES:
                        truncated = True
                        continue
                    found = session.get(Artifact, src_id)
                    arts[src_id] = found
                    if found is not None:
                        nxt.append(found)
                src = arts.get(src_id)
                recorded = entry.get("sha256")
                edges.append(
                    {
                        "source": src_id,
                        "target": art.id,
                        "role": entry.get("role", "input"),
                        "recorded_sha256": recorded,
                        "sha256_matches": None if recorded is None or src is None else src.sha256 == recorded,
                    }
                )
        frontier = nxt
    job_ids = {a.job_id for a in arts.values() if a is not None and a.job_id}
    jobs = {j.id: j for j in session.scalars(select(Job).where(Job.id.in_(job_ids)))} if job_ids else {}
    return {
        "roots": [a.id for a in roots],
        "nodes": [_node(a, i, jobs) for i, a in arts.items()],
        "edges": edges,
        "truncated": truncated,
    }
