"""/v1/results: runs with params and metrics, and the paper's table in one call."""

from __future__ import annotations

from typing import Annotated, Any, Literal

from fastapi import APIRouter, Depends, HTTPException, Query, Request
from fastapi.responses import JSONResponse, PlainTextResponse, Response

from service.api.deps import SessionDep, require_read_token
from service.jobs import results
from service.jobs.schemas import RunList

router = APIRouter(prefix="/v1/results", tags=["results"], dependencies=[Depends(require_read_token)])


@router.get("", response_model=RunList)
def list_results(
    session: SessionDep,
    kind: str | None = None,
    filter_: Annotated[str | None, Query(alias="filter", description="key=value,key!=value (AND)")] = None,
    metric: Annotated[str | None, Query(description="Only this metric's series (default: all)")] = None,
    limit: Annotated[int, Query(ge=1, le=500)] = 50,
    page_token: Annotated[str | None, Query(description="next_page_token of the previous page")] = None,
) -> RunList:
    """Succeeded runs with their params and metric series, newest first, paged like GET /v1/jobs."""
    try:
        conditions = results.parse_filter(filter_)
    except ValueError as exc:
        raise HTTPException(422, f"filter: {exc}") from exc
    try:
        runs, token = results.page_runs(session, kind, conditions, metric, limit, page_token)
    except ValueError as exc:
        raise HTTPException(422, str(exc)) from exc
    return RunList(runs=runs, next_page_token=token)


@router.get("/compare")
def compare(
    session: SessionDep,
    ids: Annotated[str, Query(description="Comma-separated job ids (at most 50)")],
) -> dict[str, Any]:
    """Runs side by side: the config fields that differ, per-task success with every run's value, the training
    curves and the evaluation fingerprints' differing fields."""
    wanted = list(dict.fromkeys(i.strip() for i in ids.split(",") if i.strip()))
    if not wanted:
        raise HTTPException(422, "ids: give at least one job id")
    if len(wanted) > results.MAX_COMPARE:
        raise HTTPException(422, f"ids: {len(wanted)} runs is more than the {results.MAX_COMPARE} one comparison takes")
    try:
        return results.compare_runs(session, wanted)
    except KeyError as exc:
        raise HTTPException(404, f"ids: no job '{exc.args[0]}'") from exc


@router.get(
    "/table",
    responses={
        200: {
            "description": "One row per group: the group's param values, metric, mean, std, n and seeds",
            "content": {
                "application/json": {"schema": {"type": "array", "items": {"type": "object"}}},
                **{media: {"schema": {"type": "string"}} for media in ("text/csv", "text/markdown", "text/x-latex")},
            },
        }
    },
)
def results_table(
    request: Request,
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
        conditions = results.parse_filter(filter_)
    except ValueError as exc:
        raise HTTPException(422, f"filter: {exc}") from exc
    rows = request.app.state.table_cache.rows(session, kind, conditions, metric, keys, reduce)
    if format_ == "json":
        return JSONResponse(rows)
    media = {"csv": "text/csv", "markdown": "text/markdown", "latex": "text/x-latex"}[format_]
    return PlainTextResponse(results.render(rows, keys, format_), media_type=media)
