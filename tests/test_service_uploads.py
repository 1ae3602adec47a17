"""Dataset uploads under hostile input: auth before the body, a streamed size cap, zip bombs and forged .npy
headers refused from their headers, and nothing left on disk by a refused upload."""

from __future__ import annotations

import asyncio
import io
import zipfile

import numpy as np
import pytest
from fastapi.testclient import TestClient
from service_helpers import AUTH, TOKEN, settings_for

from service.api.app import create_app

NAME = "pointmaze-medium-stitch-v0.npz"
BOUNDARY = b"scotsboundary"


def _leftovers(tmp_path) -> list[str]:
    uploads = tmp_path / "data" / "uploads"
    return sorted(p.name for p in uploads.iterdir()) if uploads.exists() else []


def _asgi_upload(app, headers: list[tuple[bytes, bytes]], blocks: int, block: bytes = b"\0" * 65536):
    """POST a multipart upload of `blocks` file blocks straight to the ASGI app; returns (status, blocks pulled)."""
    head = (
        b"--" + BOUNDARY + b'\r\nContent-Disposition: form-data; name="file"; filename="' + NAME.encode() + b'"\r\n'
        b"Content-Type: application/octet-stream\r\n\r\n"
    )
    parts = [head, *([block] * blocks), b"\r\n--" + BOUNDARY + b"--\r\n"]
    pulled = 0
    sent: list[dict] = []

    async def receive() -> dict:
        nonlocal pulled
        pulled += 1
        if pulled > len(parts):
            return {"type": "http.disconnect"}
        return {"type": "http.request", "body": parts[pulled - 1], "more_body": pulled < len(parts)}

    async def send(message: dict) -> None:
        sent.append(message)

    scope = {
        "type": "http",
        "asgi": {"version": "3.0"},
        "http_version": "1.1",
        "method": "POST",
        "scheme": "http",
        "path": "/v1/datasets",
        "raw_path": b"/v1/datasets",
        "query_string": b"",
        "root_path": "",
        "headers": [(b"host", b"test"), (b"content-type", b"multipart/form-data; boundary=" + BOUNDARY), *headers],
        "client": ("127.0.0.1", 1),
        "server": ("test", 80),
    }
    asyncio.run(app(scope, receive, send))
    status = next(m["status"] for m in sent if m["type"] == "http.response.start")
    return status, pulled


def test_upload_checks_the_token_before_reading_the_body(tmp_path):
    with TestClient(create_app(settings_for(tmp_path))) as c:
        status, pulled = _asgi_upload(c.app, [], blocks=40)
        assert status == 401 and pulled == 0  # nothing of the 2.5 MB body was read
        status, pulled = _asgi_upload(c.app, [(b"authorization", b"Bearer wrong")], blocks=40)
        assert status == 401 and pulled == 0
        assert _leftovers(tmp_path) == []


def test_an_upload_over_the_body_limit_is_413_while_it_streams_and_leaves_nothing(tmp_path):
    with TestClient(create_app(settings_for(tmp_path, max_upload_bytes=256 * 1024))) as c:
        auth = [(b"authorization", f"Bearer {TOKEN}".encode())]
        status, pulled = _asgi_upload(c.app, auth, blocks=40)  # no Content-Length: chunked
        assert status == 413 and pulled <= 6  # refused after ~256 KiB of 2.5 MB
        assert _leftovers(tmp_path) == []
        r = c.post("/v1/datasets", files={"file": (NAME, b"\0" * 300_000)}, headers=AUTH)  # with Content-Length
        assert r.status_code == 413 and "SCOTS_MAX_UPLOAD_BYTES" in r.json()["detail"]
        assert _leftovers(tmp_path) == []


def _forged_npz(shape: tuple[int, ...]) -> bytes:
    """An npz whose observations.npy header declares `shape` (float32) but holds 64 bytes of data."""
    member = io.BytesIO()
    np.lib.format.write_array_header_1_0(member, {"descr": "<f4", "fortran_order": False, "shape": shape})
    member.write(b"\0" * 64)
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w") as zf:
        zf.writestr("observations.npy", member.getvalue())
    return buf.getvalue()


def test_zip_bombs_and_forged_headers_are_refused_before_loading(tmp_path):
    with TestClient(create_app(settings_for(tmp_path, max_dataset_bytes=16 * 2**20))) as c:
        bomb = io.BytesIO()
        np.savez_compressed(bomb, observations=np.zeros(2**24, np.float32))  # 64 MiB of zeros in ~65 KB
        assert len(bomb.getvalue()) < 200_000
        r = c.post("/v1/datasets", files={"file": (NAME, bomb.getvalue())}, headers=AUTH)
        assert r.status_code == 413, r.text
        assert "67108" in r.json()["detail"] and "SCOTS_MAX_DATASET_BYTES" in r.json()["detail"]

        r = c.post("/v1/datasets", files={"file": (NAME, _forged_npz((10**12, 2)))}, headers=AUTH)
        assert r.status_code == 422, r.text  # numpy would allocate 8 TB before reading a byte
        assert "key 'observations'" in r.json()["detail"] and "declares shape (1000000000000, 2)" in r.json()["detail"]

        bare = io.BytesIO()
        np.save(bare, np.zeros((10**6,), np.float32)[:1])
        r = c.post("/v1/datasets", files={"file": (NAME, bare.getvalue())}, headers=AUTH)
        assert r.status_code == 422 and "bare .npy" in r.json()["detail"]
        assert _leftovers(tmp_path) == []


def test_out_of_memory_while_loading_is_a_413(tmp_path, monkeypatch, stitch_small):
    from scots_core.datasets import save_npz
    from service.api import uploads

    def no_memory(path):
        raise MemoryError

    monkeypatch.setattr(uploads, "load_npz", no_memory)
    data = save_npz(tmp_path / NAME, stitch_small[1]).read_bytes()
    with TestClient(create_app(settings_for(tmp_path))) as c:
        r = c.post("/v1/datasets", files={"file": (NAME, data)}, headers=AUTH)
        assert r.status_code == 413 and "memory" in r.json()["detail"]
        assert _leftovers(tmp_path) == []


@pytest.mark.parametrize("filename", ["../../escape.npz", "/etc/pointmaze-medium-stitch-v0.npz"])
def test_client_file_names_are_reduced_to_a_name(tmp_path, filename, stitch_small):
    from scots_core.datasets import save_npz

    data = save_npz(tmp_path / NAME, stitch_small[1]).read_bytes()
    with TestClient(create_app(settings_for(tmp_path))) as c:
        r = c.post("/v1/datasets", files={"file": (filename, data)}, data={"env": "pointmaze-medium-v0"}, headers=AUTH)
        assert r.status_code == 201, r.text
        art = r.json()
        assert art["name"] == filename.rsplit("/", 1)[-1]
        assert _leftovers(tmp_path) == [art["id"]]
        assert not (tmp_path / "escape.npz").exists()
