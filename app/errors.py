"""One error envelope for the whole API: JSON `{"detail": "<what was wrong and how to fix it>"}`."""

from __future__ import annotations

import logging
from collections.abc import Mapping, Sequence
from typing import Any

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from starlette.exceptions import HTTPException as StarletteHTTPException

log = logging.getLogger(__name__)

_SOURCE = {
    "query": "query parameter",
    "path": "path parameter",
    "header": "header",
    "body": "field",
}


class ServiceError(Exception):
    """A client-facing failure: HTTP status, a sentence saying how to fix it, optional headers."""

    def __init__(self, status: int, detail: str, headers: Mapping[str, str] | None = None) -> None:
        super().__init__(detail)
        self.status = status
        self.detail = detail
        self.headers = dict(headers or {})


def _short(value: Any, limit: int = 60) -> str:
    text = repr(value)
    return text if len(text) <= limit else text[: limit - 3] + "..."


def describe_validation_errors(errors: Sequence[Mapping[str, Any]]) -> str:
    """Turn pydantic/FastAPI error dicts into one readable sentence per problem."""
    parts = []
    for err in errors:
        loc = [str(p) for p in err.get("loc", ())]
        source = _SOURCE.get(loc[0], "") if loc else ""
        name = ".".join(loc[1:] if source else loc) or "request body"
        msg = str(err.get("msg", "is invalid"))
        where = f"{source} `{name}`".strip() if source or name else "request"
        if err.get("type") == "missing":
            parts.append(f"{where} is required")
        elif err.get("type") == "extra_forbidden":
            parts.append(
                f"{where} is not a known field; remove it (see /docs for the accepted fields)"
            )
        else:
            got = (
                f" (got {_short(err['input'])})"
                if "input" in err and not isinstance(err["input"], dict)
                else ""
            )
            parts.append(f"{where}: {msg[:1].lower() + msg[1:]}{got}")
    return "; ".join(parts) + "."


def error_response(
    status: int, detail: str, headers: Mapping[str, str] | None = None
) -> JSONResponse:
    return JSONResponse({"detail": detail}, status_code=status, headers=dict(headers or {}))


def install_error_handlers(app: FastAPI) -> None:
    @app.exception_handler(ServiceError)
    async def _service(_: Request, exc: ServiceError) -> JSONResponse:
        return error_response(exc.status, exc.detail, exc.headers)

    @app.exception_handler(RequestValidationError)
    async def _validation(_: Request, exc: RequestValidationError) -> JSONResponse:
        return error_response(422, describe_validation_errors(exc.errors()))

    @app.exception_handler(StarletteHTTPException)
    async def _http(request: Request, exc: StarletteHTTPException) -> JSONResponse:
        detail = exc.detail if isinstance(exc.detail, str) else str(exc.detail)
        if exc.status_code == 404 and detail == "Not Found":
            detail = f"no route {request.method} {request.url.path}; see /docs for the API"
        elif exc.status_code == 405:
            detail = f"{request.method} is not allowed on {request.url.path}; see /docs for the API"
        return error_response(exc.status_code, detail, exc.headers)

    @app.exception_handler(Exception)
    async def _unexpected(request: Request, exc: Exception) -> JSONResponse:
        log.exception("unhandled error on %s %s", request.method, request.url.path)
        return error_response(
            500, f"internal error ({type(exc).__name__}); the server log has the details"
        )
