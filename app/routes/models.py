"""GET /models (checkpoints, the active one and its provenance); POST /models/active (switch)."""

from __future__ import annotations

import asyncio
import dataclasses
from typing import Any

from fastapi import APIRouter

from app.catalog import list_checkpoints, resolve
from app.deps import AuthDep, ServiceDep, StoreDep
from app.inference import ActiveModel, InferenceService
from app.jobstore import JobStore
from app.schemas import ActivateRequest, CheckpointInfo, ErrorResponse, ModelInfo, ModelsResponse

router = APIRouter(tags=["models"])
ACTIVE_KEY = "active_model"


def model_info(active: ActiveModel) -> ModelInfo:
    meta = active.metadata
    return ModelInfo(
        id=active.id,
        preset=meta.get("preset"),
        params=meta.get("params"),
        licence=meta.get("licence"),
        provenance=meta.get("provenance"),
        path=meta.get("path"),
        sha256=meta.get("sha256"),
        device=active.device,
        loaded_at=active.loaded_at,
        metadata=_jsonable(meta),
    )


def _jsonable(value: Any) -> Any:
    if isinstance(value, dict):
        return {str(k): _jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_jsonable(v) for v in value]
    if isinstance(value, float) and value != value:  # NaN
        return None
    return value if isinstance(value, (str, int, float, bool, type(None))) else str(value)


def _presets() -> dict[str, dict[str, Any]]:
    from model import PRESETS

    return {
        name: _jsonable(dataclasses.asdict(p) if dataclasses.is_dataclass(p) else dict(vars(p)))
        for name, p in PRESETS.items()
    }


@router.get("/models", response_model=ModelsResponse)
def models(service: ServiceDep) -> ModelsResponse:
    active = service.active
    checkpoints = [
        CheckpointInfo(
            id=e.id,
            source=e.source,
            path=e.path,
            size_bytes=e.size_bytes,
            active=active is not None and e.id == active.id,
        )
        for e in list_checkpoints(service.settings)
    ]
    return ModelsResponse(
        active=model_info(active) if active else None,
        loading_error=service.error,
        checkpoints=checkpoints,
        presets=_presets(),
    )


async def activate(service: InferenceService, store: JobStore, model_id: str) -> ModelInfo:
    """Load `model_id` off the event loop, swap it in and remember it across restarts."""
    entry = resolve(service.settings, model_id)
    active = await asyncio.to_thread(service.activate, entry.id, entry.spec)
    store.set_value(ACTIVE_KEY, entry.id)
    return model_info(active)


@router.post(
    "/models/active",
    response_model=ModelInfo,
    dependencies=[AuthDep],
    responses={
        401: {"model": ErrorResponse},
        403: {"model": ErrorResponse},
        404: {"model": ErrorResponse},
        422: {"model": ErrorResponse},
    },
)
async def set_active(body: ActivateRequest, service: ServiceDep, store: StoreDep) -> ModelInfo:
    """Serve another checkpoint (an id from GET /models); needs the bearer token."""
    return await activate(service, store, body.model)
