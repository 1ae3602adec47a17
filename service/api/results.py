"""/v1/results: runs with params and metrics, and the paper's table in one call."""

from __future__ import annotations

from typing import Annotated, Any, Literal

from fastapi import APIRouter, HTTPException, Query
from fastapi.responses import JSONResponse, PlainTextResponse, Response

from service import results
from service.api.deps import SessionDep

router = APIRouter(prefix="/v1/results", tags=["results"])


@router.get("")
def list_results(
    session: SessionDep,
    kind: str | None = None,
    filter_: Annotated[str | None, Query(alias="filter", description="key=value,key!=value (AND)")] = None,
    metric: str | None = None,
) -> list[dict[str, Any]]:
    try:
        return results.load_runs(session, kind, results.parse_filter(filter_), metric)
    except ValueError as exc:
        raise HTTPException(422, f"filter: {exc}") from exc


@router.get("/table")
def results_table(
    session: SessionDep,
    metric: Annotated[str, Query(description="Metric key, e.g. data/coverage")],
    group_by: Annotated[str, Query(description="Comma-separated param keys")] = "",
    filter_: Annotated[str | None, Query(alias="filter", description="key=value,key!=value (AND)")] = None,
    reduce: Literal["last", "best", "mean"] = "last",
    format_: Annotated[Literal["json", "csv", "markdown", "latex"], Query(alias="format")] = "json",
    kind: str | None = None,
) -> Response:
    keys = [g.strip() for g in group_by.split(",") if g.strip()]
    try:
        runs = results.load_runs(session, kind, results.parse_filter(filter_), metric)
    except ValueError as exc:
        raise HTTPException(422, f"filter: {exc}") from exc
    rows = results.table(runs, keys, metric, reduce)
    if format_ == "json":
        return JSONResponse(rows)
    media = {"csv": "text/csv", "markdown": "text/markdown", "latex": "text/x-latex"}[format_]
    return PlainTextResponse(results.render(rows, keys, format_), media_type=media)
