"""/v1/datasets (upload, list) and /v1/artifacts (list, manifest, download). Ids only: no client path ever
reaches the file system."""

from __future__ import annotations

import shutil
from typing import Any

from fastapi import APIRouter, Depends, HTTPException, Request
from fastapi.concurrency import run_in_threadpool
from fastapi.responses import FileResponse
from sqlalchemy import select

from scots_core.augment import sha256_file
from service.api import uploads
from service.api.deps import AuthDep, SessionDep, SettingsDep, require_read_token
from service.api.public import public_json
from service.db.models import Artifact
from service.jobs import lineage
from service.jobs.schemas import ArtifactOut, LineageOut

router = APIRouter(prefix="/v1", tags=["artifacts"], dependencies=[Depends(require_read_token)])

_UPLOAD_BODY: dict[str, Any] = {
    "requestBody": {
        "required": True,
        "content": {
            "multipart/form-data": {
                "schema": {
                    "type": "object",
                    "required": ["file"],
                    "properties": {
                        "file": {"type": "string", "format": "binary", "description": "An OGBench-format npz"},
                        "env": {"type": "string", "description": "Env id; default: from the file name"},
                    },
                }
            }
        },
    }
}


def to_out(a: Artifact) -> ArtifactOut:
    return ArtifactOut(
        id=a.id,
        job_id=a.job_id,
        kind=a.kind,
        name=a.name,
        sha256=a.sha256,
        size_bytes=a.size_bytes,
        meta=public_json(a.meta or {}),
        created_at=a.created_at,
    )


@router.post("/datasets", response_model=ArtifactOut, status_code=201, openapi_extra=_UPLOAD_BODY)
async def upload_dataset(request: Request, _: AuthDep, settings: SettingsDep, session: SessionDep) -> ArtifactOut:
    """Upload an OGBench npz (multipart: `file`, optional `env`). The token is checked before the body is read;
    the body is streamed to a staging folder and refused (413) past SCOTS_MAX_UPLOAD_BYTES; the npz is bounded
    from its zip and .npy headers (413 past SCOTS_MAX_DATASET_BYTES) and validated (422 naming the key) before
    it is stored. A refused file leaves nothing on disk."""
    staging = settings.data_dir.resolve() / "uploads"
    try:
        received = await uploads.receive_multipart(
            request.headers, request.stream(), staging, settings.upload_limit_bytes
        )
    except uploads.UploadError as exc:
        raise HTTPException(exc.status, str(exc)) from exc
    try:
        art = await run_in_threadpool(
            uploads.store_dataset,
            session,
            settings.data_dir,
            received,
            received.fields.get("env") or None,
            settings.max_dataset_bytes,
        )
    except uploads.UploadError as exc:
        raise HTTPException(exc.status, str(exc)) from exc
    finally:
        shutil.rmtree(received.staging, ignore_errors=True)
    return to_out(art)


@router.get("/datasets", response_model=list[ArtifactOut])
def list_datasets(session: SessionDep) -> list[ArtifactOut]:
    q = select(Artifact).where(Artifact.kind.in_(["dataset", "dataset-val"])).order_by(Artifact.created_at)
    return [to_out(a) for a in session.scalars(q)]


@router.get("/artifacts", response_model=list[ArtifactOut])
def list_artifacts(session: SessionDep, job_id: str | None = None, kind: str | None = None) -> list[ArtifactOut]:
    q = select(Artifact)
    if job_id:
        q = q.where(Artifact.job_id == job_id)
    if kind:
        q = q.where(Artifact.kind == kind)
    return [to_out(a) for a in session.scalars(q.order_by(Artifact.created_at))]


def _artifact(session: SessionDep, artifact_id: str) -> Artifact:
    art = session.get(Artifact, artifact_id)
    if art is None:
        raise HTTPException(404, f"no artifact '{artifact_id}'")
    return art


@router.get("/artifacts/{artifact_id}", response_model=ArtifactOut)
def get_artifact(artifact_id: str, session: SessionDep, settings: SettingsDep, verify: bool = False) -> ArtifactOut:
    """With `verify=true` the file's sha256 is recomputed and `verified` says whether it matches the record
    (false also when the file is gone)."""
    art = _artifact(session, artifact_id)
    out = to_out(art)
    if verify:
        root = settings.data_dir.resolve()
        path = (root / art.path).resolve()
        out.verified = path.is_file() and root in path.parents and sha256_file(path) == art.sha256
    return out


@router.get("/artifacts/{artifact_id}/lineage", response_model=LineageOut)
def artifact_lineage(artifact_id: str, session: SessionDep) -> LineageOut:
    """What the artefact was computed from: every upstream artefact (dataset, φ, stitcher, inverse dynamics,
    augmented dataset, agent, controller) with the job that made it, and each input's content hash when used."""
    return LineageOut.model_validate(lineage.lineage(session, [_artifact(session, artifact_id)]))


@router.get(
    "/artifacts/{artifact_id}/download",
    response_class=FileResponse,
    responses={200: {"content": {"application/octet-stream": {"schema": {"type": "string", "format": "binary"}}}}},
)
def download_artifact(artifact_id: str, session: SessionDep, settings: SettingsDep) -> FileResponse:
    art = _artifact(session, artifact_id)
    path = (settings.data_dir.resolve() / art.path).resolve()
    if not path.is_file() or settings.data_dir.resolve() not in path.parents:
        raise HTTPException(410, f"artifact {artifact_id}: its file is gone")
    return FileResponse(
        path, filename=art.name, media_type="application/octet-stream", headers={"X-Content-SHA256": art.sha256}
    )
