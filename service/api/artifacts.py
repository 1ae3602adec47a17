"""/v1/datasets (upload, list) and /v1/artifacts (list, manifest, download). Ids only: no client path ever
reaches the file system."""

from __future__ import annotations

import hashlib
import os
import shutil
import tempfile
from pathlib import Path
from typing import Annotated

from fastapi import APIRouter, File, Form, HTTPException, UploadFile
from fastapi.responses import FileResponse
from sqlalchemy import select

from scots_core.datasets import load_npz
from scots_core.envs import parse_env_id
from scots_core.errors import DatasetError, UnknownNameError
from service import repo
from service.api.deps import AuthDep, SessionDep, SettingsDep
from service.models import Artifact
from service.schemas import ArtifactOut

router = APIRouter(prefix="/v1", tags=["artifacts"])


def to_out(a: Artifact) -> ArtifactOut:
    return ArtifactOut(
        id=a.id,
        job_id=a.job_id,
        kind=a.kind,
        name=a.name,
        sha256=a.sha256,
        size_bytes=a.size_bytes,
        meta=a.meta,
        created_at=a.created_at,
    )


@router.post("/datasets", response_model=ArtifactOut, status_code=201)
def upload_dataset(
    session: SessionDep,
    settings: SettingsDep,
    _: AuthDep,
    file: Annotated[UploadFile, File(description="An OGBench-format npz")],
    env: Annotated[str | None, Form(description="Env id; default: from the file name")] = None,
) -> ArtifactOut:
    """Validated before anything is stored: a bad file is a 422 naming the key, and nothing is kept."""
    name = Path(file.filename or "dataset.npz").name
    if not name.endswith(".npz"):
        raise HTTPException(422, f"file: '{name}' is not an .npz file")
    try:
        env_id = parse_env_id(env or name.removesuffix(".npz"))[1]
    except UnknownNameError as exc:
        raise HTTPException(422, f"env: {exc}") from exc
    uploads = settings.data_dir.resolve() / "uploads"
    uploads.mkdir(parents=True, exist_ok=True)
    fd, tmp_name = tempfile.mkstemp(dir=uploads, prefix=".upload-", suffix=".npz")
    tmp = Path(tmp_name)
    try:
        digest = hashlib.sha256()
        size = 0
        with os.fdopen(fd, "wb") as out:
            while block := file.file.read(1 << 20):
                size += len(block)
                if size > settings.max_upload_mib * 2**20:
                    raise HTTPException(413, f"file: larger than {settings.max_upload_mib} MiB")
                digest.update(block)
                out.write(block)
        try:
            dataset = load_npz(tmp)
        except DatasetError as exc:
            raise HTTPException(422, f"file: {exc}") from exc
        art_id = repo.new_id()
        dest = uploads / art_id / name
        dest.parent.mkdir(parents=True)
        shutil.move(tmp, dest)
        meta = {
            "env": env_id,
            "shapes": {k: list(v.shape) for k, v in dataset.arrays().items()},
            "episodes": dataset.num_episodes,
            "uploaded": True,
        }
        art = Artifact(
            id=art_id,
            job_id=None,
            kind="dataset",
            name=name,
            path=str(dest.relative_to(settings.data_dir.resolve())),
            sha256=digest.hexdigest(),
            size_bytes=size,
            meta=meta,
        )
        session.add(art)
        session.flush()
        return to_out(art)
    finally:
        tmp.unlink(missing_ok=True)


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
def get_artifact(artifact_id: str, session: SessionDep) -> ArtifactOut:
    return to_out(_artifact(session, artifact_id))


@router.get("/artifacts/{artifact_id}/download")
def download_artifact(artifact_id: str, session: SessionDep, settings: SettingsDep) -> FileResponse:
    art = _artifact(session, artifact_id)
    path = (settings.data_dir.resolve() / art.path).resolve()
    if not path.is_file() or settings.data_dir.resolve() not in path.parents:
        raise HTTPException(410, f"artifact {artifact_id}: its file is gone")
    return FileResponse(path, filename=art.name, headers={"X-Content-SHA256": art.sha256})
