"""The FastAPI application: migrations first, then the dispatcher, then the routers."""

from __future__ import annotations

import gc
import logging
import threading
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager

from fastapi import Depends, FastAPI, Request
from fastapi.exception_handlers import http_exception_handler
from fastapi.responses import JSONResponse, Response
from starlette.exceptions import HTTPException

from service import dashboard
from service.api import artifacts, health, jobs
from service.api import results as results_api
from service.api.deps import require_read_token
from service.api.public import public_text
from service.db.engine import make_engine, refresh_statistics, session_factory
from service.db.migrate import upgrade_head
from service.jobs import results
from service.jobs.schemas import ERROR_RESPONSES
from service.settings import Settings, get_settings

log = logging.getLogger(__name__)

# API docs (the OpenAPI description)
DESCRIPTION = """Jobs (generate, augment, train, evaluate, pipeline, sweep), their artefacts and results.

Mutations need the bearer token; reads too when SCOTS_PUBLIC_READS is false (all but /v1/health).
Submissions are idempotent: the same Idempotency-Key returns the existing job (a different body under it is a
409). Without the header the key is kind + config hash, and resubmitting a spec whose job FAILED or was
CANCELLED starts a new attempt (a new job) instead of returning the ended one; an explicit Idempotency-Key
always returns the job it names.
"""


def create_app(settings: Settings | None = None) -> FastAPI:
    settings = settings or get_settings()

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        settings.data_dir.mkdir(parents=True, exist_ok=True)
        upgrade_head(settings.db_url)  # once, before serving
        engine = make_engine(settings.db_url)
        refresh_statistics(engine)
        app.state.settings = settings
        app.state.session_factory = session_factory(engine)
        app.state.table_cache = results.TableCache(factory=app.state.session_factory)
        warm_stop = threading.Event()  # the tables asked most recently, built before they are asked again
        warming = threading.Thread(
            target=app.state.table_cache.warm, args=(settings.warm_tables, warm_stop), name="table-warm", daemon=True
        )
        warming.start()
        app.state.token = settings.resolved_token()
        app.state.dispatcher = None
        if settings.start_dispatcher:
            from service.jobs.dispatcher import Dispatcher

            app.state.dispatcher = Dispatcher(settings, app.state.session_factory)
            app.state.dispatcher.start()
        # The process holds ~300k long-lived objects from its imports (torch, Ray, SQLAlchemy, pydantic): each
        # full garbage collection would scan them all (~0.2 s on one core, a stall of every request in flight).
        # Frozen, the collector only scans what requests allocate.
        gc.collect()
        gc.freeze()
        try:
            yield
        finally:
            warm_stop.set()
            warming.join(timeout=30)  # a table being built finishes; the rest are skipped
            app.state.table_cache.close()
            if app.state.dispatcher is not None:
                app.state.dispatcher.stop()
                if app.state.dispatcher.owns_ray:  # this server connected Ray: leave no processes behind
                    import ray

                    ray.shutdown()
            engine.dispose()

    # with private reads the schema needs the token too, and the browser docs pages (which fetch it without
    # one) are not served
    public = settings.public_reads
    app = FastAPI(
        title="SCoTS experiment service",
        description=DESCRIPTION,
        version="0.1.0",
        lifespan=lifespan,
        openapi_url="/openapi.json" if public else None,
        docs_url="/docs" if public else None,
        redoc_url="/redoc" if public else None,
    )
    app.include_router(health.router)
    for router in (jobs.router, artifacts.router, results_api.router):
        app.include_router(router, responses=ERROR_RESPONSES)
    dashboard.mount(app)  # the web dashboard at / (static files calling the routes above)
    if not public:

        @app.get("/openapi.json", include_in_schema=False, dependencies=[Depends(require_read_token)])
        def openapi() -> JSONResponse:
            return JSONResponse(app.openapi())

    @app.exception_handler(HTTPException)
    async def _http_error(request: Request, exc: HTTPException) -> Response:
        """Details may quote an exception's text: no server paths or traceback frames leave the server."""
        if isinstance(exc.detail, str):
            exc = HTTPException(exc.status_code, public_text(exc.detail, settings.data_dir), exc.headers)
        return await http_exception_handler(request, exc)

    @app.exception_handler(Exception)
    async def _internal_error(request: Request, exc: Exception) -> Response:
        # the exception is re-raised after this response, so the server logs its traceback; the client gets none
        return JSONResponse({"detail": "internal server error (the server's log has the details)"}, status_code=500)

    return app
