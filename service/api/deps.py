"""Annotated dependencies shared by the routers."""

from __future__ import annotations

import secrets
from collections.abc import Iterator
from typing import Annotated

from fastapi import Depends, HTTPException, Request, status
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer
from sqlalchemy.orm import Session

from service.settings import Settings


# The dependencies that do no I/O are `async def`: FastAPI runs a sync one in a worker thread, a hop per
# dependency per request.
async def get_settings_dep(request: Request) -> Settings:
    settings: Settings = request.app.state.settings
    return settings


def get_session(request: Request) -> Iterator[Session]:
    with request.app.state.session_factory() as session, session.begin():
        yield session


_bearer = HTTPBearer(auto_error=False)


def _token_matches(given: str, expected: str) -> bool:
    """Constant-time comparison of bytes: the header arrives latin-1 decoded, so any byte sequence (non-ASCII
    included) compares, where comparing the strings would raise on non-ASCII text."""
    try:
        raw = given.encode("latin-1")
    except UnicodeEncodeError:
        return False
    return secrets.compare_digest(raw, expected.encode("utf-8"))


async def require_token(
    request: Request, creds: Annotated[HTTPAuthorizationCredentials | None, Depends(_bearer)]
) -> None:
    expected: str = request.app.state.token
    if creds is None or not _token_matches(creds.credentials, expected):
        raise HTTPException(status.HTTP_401_UNAUTHORIZED, "missing or wrong bearer token (Authorization header)")


async def require_read_token(
    request: Request, creds: Annotated[HTTPAuthorizationCredentials | None, Depends(_bearer)]
) -> None:
    """Reads are open unless SCOTS_PUBLIC_READS is false; then they need the token too."""
    settings: Settings = request.app.state.settings
    if not settings.public_reads:
        await require_token(request, creds)


SettingsDep = Annotated[Settings, Depends(get_settings_dep)]
SessionDep = Annotated[Session, Depends(get_session)]
AuthDep = Annotated[None, Depends(require_token)]
