"""GET /healthz (process alive), /readyz (model loaded and warmed up), /metrics (Prometheus)."""

from __future__ import annotations

from fastapi import APIRouter, Request
from fastapi.responses import Response
from prometheus_client import CONTENT_TYPE_LATEST, generate_latest

from app.deps import ServiceDep
from app.errors import ServiceError
from app.schemas import ErrorResponse, Health, Ready

router = APIRouter(tags=["health"])


@router.get("/healthz", response_model=Health)
def healthz() -> Health:
    return Health()


@router.get("/readyz", response_model=Ready, responses={503: {"model": ErrorResponse}})
def readyz(service: ServiceDep) -> Ready:
    active = service.active
    if active is None:
        why = (
            f"the model failed to load: {service.error}"
            if service.error
            else "the model is loading"
        )
        raise ServiceError(
            503, f"not ready: {why}", {"Retry-After": str(service.settings.retry_after_s)}
        )
    return Ready(model=active.id)


@router.get(
    "/metrics",
    response_class=Response,
    responses={200: {"content": {CONTENT_TYPE_LATEST.split(";")[0]: {}}}},
)
def metrics(request: Request) -> Response:
    registry = request.app.state.metrics.registry
    return Response(generate_latest(registry), media_type=CONTENT_TYPE_LATEST)
