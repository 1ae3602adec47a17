from __future__ import annotations

from typing import Any

from fastapi import APIRouter, Request
from sqlalchemy import text

from scots_core import __version__

router = APIRouter(prefix="/v1", tags=["health"])


@router.get("/health")
def health(request: Request) -> dict[str, Any]:
    with request.app.state.session_factory() as s:
        s.execute(text("SELECT 1"))
    dispatcher = request.app.state.dispatcher
    return {
        "status": "ok",
        "version": __version__,
        "dispatcher": dispatcher is not None,
        # the results tables asked most recently before the start are built (SCOTS_WARM_TABLES)
        "tables_warm": request.app.state.table_cache.warmed.is_set(),
        # the column store the tables are aggregated from (read without its lock: a snapshot of three counts)
        "table_store": request.app.state.table_cache.columns.summary(),
    }
