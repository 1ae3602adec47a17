"""Dataset uploads: stream a multipart body to disk under a size cap, bound the npz from its headers, validate
it with the core's loader, then store it as an artefact.

Nothing of a refused upload stays on disk: the body goes to a per-upload staging folder under
data_dir/uploads that is removed whatever happens, and only a validated file is renamed into place.
"""

from __future__ import annotations

import hashlib
import math
import shutil
import tempfile
import zipfile
from collections.abc import AsyncIterator, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any

import numpy as np
from python_multipart.multipart import MultipartParser, parse_options_header
from sqlalchemy.orm import Session

from scots_core.atomic import fsync_path
from scots_core.datasets import load_npz
from scots_core.envs import parse_env_id
from scots_core.errors import DatasetError, UnknownNameError
from service.db import repo
from service.db.models import Artifact

MAX_FIELD_BYTES = 4096  # a form field (env) is a short name
MAX_PARTS = 8
MAX_NPY_HEADER = 10000  # bytes; numpy's own default limit


class UploadError(Exception):
    """A refused upload; `status` is the HTTP code the router answers with."""

    status = 422


class UploadTooLarge(UploadError):
    status = 413


@dataclass
class ReceivedUpload:
    staging: Path  # the folder to remove when done
    path: Path | None = None  # the file part, as staging/<its file name>
    filename: str = ""
    size: int = 0
    sha256: str = ""
    fields: dict[str, str] = field(default_factory=dict)


class _Receiver:
    """python-multipart callbacks: the file part is written (and hashed) as it arrives, fields kept in memory."""

    def __init__(self, upload: ReceivedUpload, file_field: str):
        self.upload = upload
        self.file_field = file_field
        self.digest = hashlib.sha256()
        self.parts = 0
        self._header_name = b""
        self._header_value = b""
        self._disposition = b""
        self._name = ""
        self._buf = bytearray()
        self._out: IO[bytes] | None = None

    def on_part_begin(self) -> None:
        self.parts += 1
        if self.parts > MAX_PARTS:
            raise UploadError(f"body: more than {MAX_PARTS} multipart parts")
        self._disposition, self._name, self._buf = b"", "", bytearray()

    def on_header_field(self, data: bytes, start: int, end: int) -> None:
        self._header_name += data[start:end]

    def on_header_value(self, data: bytes, start: int, end: int) -> None:
        self._header_value += data[start:end]

    def on_header_end(self) -> None:
        if self._header_name.lower() == b"content-disposition":
            self._disposition = self._header_value
        self._header_name, self._header_value = b"", b""

    def on_headers_finished(self) -> None:
        _, options = parse_options_header(self._disposition)
        self._name = options.get(b"name", b"").decode("utf-8", "replace")
        if self._name == self.file_field and b"filename" in options:
            if self.upload.path is not None:
                raise UploadError(f"{self.file_field}: more than one file")
            # the client's name, reduced to a plain file name: no client path reaches the file system
            raw = options[b"filename"].decode("utf-8", "replace").replace("\\", "/")
            name = Path(raw).name if raw else "dataset.npz"
            if name in ("", ".", "..") or "\0" in name or len(name.encode()) > 200:
                raise UploadError(f"file: '{name[:60]}' is not a usable file name")
            self.upload.filename = name
            self.upload.path = self.upload.staging / name
            self._out = self.upload.path.open("wb")

    def on_part_data(self, data: bytes, start: int, end: int) -> None:
        if self._out is not None:
            block = data[start:end]
            self.digest.update(block)
            self._out.write(block)
            self.upload.size += len(block)
        else:
            self._buf += data[start:end]
            if len(self._buf) > MAX_FIELD_BYTES:
                raise UploadError(f"{self._name or 'body'}: a form field longer than {MAX_FIELD_BYTES} bytes")

    def on_part_end(self) -> None:
        if self._out is not None:
            self._out.close()
            self._out = None
        elif self._name:
            self.upload.fields[self._name] = self._buf.decode("utf-8", "replace")

    def close(self) -> None:
        if self._out is not None:
            self._out.close()


async def receive_multipart(
    headers: Mapping[str, str], body: AsyncIterator[bytes], uploads: Path, max_bytes: int, file_field: str = "file"
) -> ReceivedUpload:
    """Stream a multipart/form-data body into a fresh staging folder under `uploads`, refusing it (413) as soon
    as more than `max_bytes` arrived. The caller removes `staging` when done; on an error it is already gone."""
    ctype, options = parse_options_header(headers.get("content-type", ""))
    if ctype != b"multipart/form-data" or b"boundary" not in options:
        raise UploadError("body: expected multipart/form-data with a 'file' part")
    declared = headers.get("content-length")
    if declared is not None and declared.isdigit() and int(declared) > max_bytes:
        raise UploadTooLarge(f"body: {declared} bytes is more than the limit of {max_bytes} (SCOTS_MAX_UPLOAD_BYTES)")
    uploads.mkdir(parents=True, exist_ok=True)
    upload = ReceivedUpload(staging=Path(tempfile.mkdtemp(dir=uploads, prefix=".upload-")))
    receiver = _Receiver(upload, file_field)
    callbacks: Any = {
        name: getattr(receiver, name)
        for name in (
            "on_part_begin",
            "on_part_data",
            "on_part_end",
            "on_header_field",
            "on_header_value",
            "on_header_end",
            "on_headers_finished",
        )
    }
    parser = MultipartParser(options[b"boundary"], callbacks)
    received = 0
    try:
        async for chunk in body:
            received += len(chunk)
            if received > max_bytes:
                raise UploadTooLarge(f"body: more than the limit of {max_bytes} bytes (SCOTS_MAX_UPLOAD_BYTES)")
            parser.write(chunk)
        parser.finalize()
    except BaseException as exc:
        receiver.close()
        shutil.rmtree(upload.staging, ignore_errors=True)
        if isinstance(exc, UploadError | MemoryError | OSError) or not isinstance(exc, Exception):
            raise  # OSError: the server's disk (full, unwritable), not the client's body
        raise UploadError(f"body: not a readable multipart body ({type(exc).__name__})") from exc
    receiver.close()
    if upload.path is None:
        shutil.rmtree(upload.staging, ignore_errors=True)
        raise UploadError(f"{file_field}: the body has no file part named '{file_field}'")
    upload.sha256 = receiver.digest.hexdigest()
    return upload


def _npy_header(fh: IO[bytes], member: str) -> tuple[tuple[int, ...], np.dtype]:
    version = np.lib.format.read_magic(fh)
    if version == (1, 0):
        shape, _, dtype = np.lib.format.read_array_header_1_0(fh, max_header_size=MAX_NPY_HEADER)
    elif version == (2, 0):
        shape, _, dtype = np.lib.format.read_array_header_2_0(fh, max_header_size=MAX_NPY_HEADER)
    else:
        raise UploadError(f"file: key '{member}': .npy format version {version} is not supported")
    return shape, dtype


def check_npz_bounds(path: Path, max_bytes: int) -> None:
    """Bound what loading the npz would read and allocate, from headers alone: the zip's declared uncompressed
    member sizes (zipfile never returns more than these) must total at most `max_bytes` (413), and each .npy
    header's shape x itemsize must fit in its member (422), since numpy allocates the declared shape before it
    reads. Files that are not zip archives are left to `load_npz`, which says what they are."""
    with path.open("rb") as fh:
        if fh.read(6) == b"\x93NUMPY":
            raise UploadError(f"file: {path.name}: not an npz archive (a bare .npy array)")
    if not zipfile.is_zipfile(path):
        return
    try:
        with zipfile.ZipFile(path) as zf:
            infos = zf.infolist()
            total = sum(i.file_size for i in infos)
            if total > max_bytes:
                raise UploadTooLarge(
                    f"file: its members hold {total} bytes uncompressed, more than the limit of {max_bytes} "
                    "(SCOTS_MAX_DATASET_BYTES)"
                )
            for info in infos:
                if not info.filename.endswith(".npy"):
                    continue
                key = info.filename.removesuffix(".npy")
                with zf.open(info) as member:
                    shape, dtype = _npy_header(member, key)
                    data_bytes = info.file_size - member.tell()
                need = math.prod(shape) * dtype.itemsize
                if need > data_bytes:
                    raise UploadError(
                        f"file: key '{key}': its header declares shape {shape} of {dtype} ({need} bytes), "
                        f"but the member holds {data_bytes} bytes"
                    )
    except UploadError:
        raise
    except (zipfile.BadZipFile, ValueError, OSError, EOFError, NotImplementedError, RuntimeError) as exc:
        raise UploadError(f"file: {path.name}: not a readable npz archive: {exc}") from exc


def store_dataset(
    session: Session, data_dir: Path, upload: ReceivedUpload, env: str | None, max_dataset_bytes: int
) -> Artifact:
    """Validate the received npz (name, env, bounds, the core's loader) and record it as a dataset artefact."""
    assert upload.path is not None
    name = upload.filename
    if not name.endswith(".npz"):
        raise UploadError(f"file: '{name}' is not an .npz file")
    try:
        env_id = parse_env_id(env or name.removesuffix(".npz"))[1]
    except UnknownNameError as exc:
        raise UploadError(f"env: {exc}") from exc
    check_npz_bounds(upload.path, max_dataset_bytes)
    try:
        dataset = load_npz(upload.path)
    except DatasetError as exc:
        raise UploadError(f"file: {exc}") from exc
    except MemoryError as exc:
        raise UploadTooLarge("file: too large to load into this server's memory") from exc
    art_id = repo.new_id()
    root = data_dir.resolve()
    dest = root / "uploads" / art_id / name
    dest.parent.mkdir(parents=True)
    shutil.move(upload.path, dest)
    try:
        # durable before its row is committed: the file, then the folder entries that name it
        for p in (dest, dest.parent, dest.parent.parent):
            fsync_path(p)
        return _record(session, art_id, name, dest, root, upload, env_id, dataset)
    except BaseException:
        shutil.rmtree(dest.parent, ignore_errors=True)
        raise


def _record(
    session: Session, art_id: str, name: str, dest: Path, root: Path, upload: ReceivedUpload, env_id: str, dataset: Any
) -> Artifact:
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
        path=str(dest.relative_to(root)),
        sha256=upload.sha256,
        size_bytes=upload.size,
        meta=meta,
    )
    session.add(art)
    session.flush()
    return art
