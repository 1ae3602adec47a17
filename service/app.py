"""The FastAPI application: migrations first, then the dispatcher, then the routers."""

from __future__ import annotations

import logging
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager

from fastapi import FastAPI

from service.api import artifacts, health, jobs
from service.api import results as results_api
from service.db import make_engine, session_factory
from service.migrate import upgrade_head
from service.settings import Settings, get_settings

log = logging.getLogger(__name__)


def create_app(settings: Settings | None = None) -> FastAPI:
    settings = settings or get_settings()

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        settings.data_dir.mkdir(parents=True, exist_ok=True)
        upgrade_head(settings.db_url)  # once, before serving
        engine = make_engine(settings.db_url)
        app.state.settings = settings
        app.state.session_factory = session_factory(engine)
        app.state.token = settings.resolved_token()
        app.state.dispatcher = None
        if settings.start_dispatcher:
            from service.dispatcher import Dispatcher

            app.state.dispatcher = Dispatcher(settings, app.state.session_factory)
            app.state.dispatcher.start()
        try:
            yield
        finally:
            if app.state.dispatcher is not None:
                app.state.dispatcher.stop()
                if not settings.ray_address:  # we started this Ray: do not leave its processes behind
                    import ray

                    ray.shutdown()
            engine.dispose()

    app = FastAPI(title="SCoTS experiment service", version="0.1.0", lifespan=lifespan)
    for router in (health.router, jobs.router, artifacts.router, results_api.router):
        app.include_router(router)
    return app
