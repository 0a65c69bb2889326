"""FastAPI dependencies: the app's shared objects and bearer-token auth for /jobs."""

from __future__ import annotations

import hmac
from typing import Annotated

from fastapi import Depends, Request
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer

from app.errors import ServiceError
from app.inference import InferenceService
from app.jobs import JobManager
from app.jobstore import JobStore
from app.settings import Settings

_bearer = HTTPBearer(auto_error=False, description="The server's UNITT_API_TOKEN.")


def get_settings(request: Request) -> Settings:
    return request.app.state.settings


def get_service(request: Request) -> InferenceService:
    return request.app.state.service


def get_jobs(request: Request) -> JobManager:
    return request.app.state.jobs


def get_store(request: Request) -> JobStore:
    return request.app.state.store


SettingsDep = Annotated[Settings, Depends(get_settings)]
ServiceDep = Annotated[InferenceService, Depends(get_service)]
JobsDep = Annotated[JobManager, Depends(get_jobs)]
StoreDep = Annotated[JobStore, Depends(get_store)]


def check_token(settings: Settings, given: str | None) -> None:
    """403 when the server has no token (jobs disabled), 401 when `given` is missing or wrong."""
    expected = settings.token
    if expected is None:
        raise ServiceError(
            403,
            "training jobs are disabled on this server: start it with "
            "UNITT_API_TOKEN=<a secret> and send `Authorization: Bearer <the secret>`",
        )
    if not given:
        raise ServiceError(
            401,
            "this route needs `Authorization: Bearer <token>` with the server's UNITT_API_TOKEN",
            {"WWW-Authenticate": "Bearer"},
        )
    if not hmac.compare_digest(given.encode(), expected.encode()):
        raise ServiceError(
            401,
            "the bearer token is wrong; send the server's UNITT_API_TOKEN",
            {"WWW-Authenticate": 'Bearer error="invalid_token"'},
        )


def require_token(
    settings: SettingsDep,
    credentials: Annotated[HTTPAuthorizationCredentials | None, Depends(_bearer)],
) -> None:
    check_token(settings, credentials.credentials if credentials else None)


AuthDep = Depends(require_token)
