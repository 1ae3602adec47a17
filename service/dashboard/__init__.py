"""The web dashboard: static HTML/JS/CSS (no build step) served at `/`, calling the `/v1` API with fetch.

One helper route for the page: `POST /dashboard/spec` turns a YAML (or JSON) job spec into the JSON body of
`POST /v1/jobs`, the same way `scots-client submit` reads a file; the page then submits through the API itself,
so validation, idempotency and the token check are the API's own."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import yaml
from fastapi import APIRouter, Depends, FastAPI, HTTPException, Request
from fastapi.responses import FileResponse
from fastapi.staticfiles import StaticFiles

from service.api.deps import require_read_token
from service.jobs.schemas import ERROR_RESPONSES

STATIC = Path(__file__).resolve().parent / "static"
MAX_SPEC_BYTES = 1 << 20

router = APIRouter(tags=["dashboard"])


@router.get("/", include_in_schema=False)
def index() -> FileResponse:
    # the page itself holds no data: it is served without the token; its reads send the token when they need it
    return FileResponse(STATIC / "index.html", headers={"Cache-Control": "no-cache"})


@router.post("/dashboard/spec", dependencies=[Depends(require_read_token)])
async def spec_from_text(request: Request) -> dict[str, Any]:
    """A YAML or JSON job spec (`kind: ...`, optionally under `spec:`) as the JSON body of POST /v1/jobs."""
    raw = await request.body()
    if len(raw) > MAX_SPEC_BYTES:
        raise HTTPException(413, f"spec text is larger than {MAX_SPEC_BYTES} bytes")
    try:
        body = yaml.safe_load(raw.decode("utf-8"))  # JSON is YAML
    except (UnicodeDecodeError, yaml.YAMLError) as exc:
        raise HTTPException(422, f"spec is not valid YAML/JSON: {exc}") from exc
    if not isinstance(body, dict):
        raise HTTPException(422, "spec: expected a mapping with a `kind`")
    return body if "spec" in body else {"spec": body}


def mount(app: FastAPI) -> None:
    app.include_router(router, responses=ERROR_RESPONSES)
    app.mount("/dashboard/static", StaticFiles(directory=STATIC), name="dashboard-static")
