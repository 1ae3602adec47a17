"""The `scots` console script: the local commands of `scots_core.cli` plus `scots serve`."""

from __future__ import annotations

import logging
from typing import Annotated

import typer

from scots_core import cli_expert  # noqa: F401  (registers `scots expert`)
from scots_core.cli import app


@app.command()
def serve(
    host: Annotated[str | None, typer.Option(help="Bind address (default: SCOTS_HOST or 127.0.0.1)")] = None,
    port: Annotated[int | None, typer.Option(help="Port (default: SCOTS_PORT or 8000)")] = None,
) -> None:
    """Start the API server: migrations first, then the dispatcher (local Ray unless RAY_ADDRESS is set)."""
    import uvicorn

    from service.api.app import create_app
    from service.settings import Settings

    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    settings = Settings()
    token = settings.resolved_token()
    if not settings.token:
        typer.echo(f"SCOTS_TOKEN not set; using the generated token in {settings.data_dir / 'token'}: {token}")
    uvicorn.run(
        create_app(settings), host=host or settings.host, port=port or settings.port, log_level="info", access_log=False
    )


def main() -> None:
    app()
