"""POST /disparity, /uncertainty, /reconstruct: a stereo pair in, arrays and previews out."""

from __future__ import annotations

import time
from typing import Annotated, Any, Literal, TypeVar

import numpy as np
from fastapi import APIRouter, Query, Request, Response
from pydantic import BaseModel, ValidationError

from app.deps import ServiceDep
from app.encoding import pfm_bytes, png16_bytes
from app.errors import ServiceError, describe_validation_errors
from app.images import decode_pair
from app.inference import ActiveModel
from app.payloads import disparity_response, reconstruct_response, uncertainty_response
from app.schemas import (
    DisparityResponse,
    ErrorResponse,
    PredictOptions,
    PredictQuery,
    ReconstructOptions,
    ReconstructQuery,
    ReconstructResponse,
    UncertaintyResponse,
)
from app.uploads import RawPair, pair_request_body, read_pair

router = APIRouter(tags=["inference"])
OptionsT = TypeVar("OptionsT", bound=BaseModel)

_ERRORS: dict[int | str, dict[str, Any]] = {
    400: {"model": ErrorResponse, "description": "An image (or the body) could not be decoded."},
    413: {"model": ErrorResponse, "description": "Too many bytes or pixels."},
    415: {"model": ErrorResponse, "description": "Unsupported content type or image format."},
    422: {
        "model": ErrorResponse,
        "description": "Invalid option, missing view or views of different sizes.",
    },
    503: {"model": ErrorResponse, "description": "Queue full or model not ready; see Retry-After."},
}
_FILES = {
    "content": {"image/png": {}, "application/octet-stream": {}},
    "description": "JSON, or a 16-bit PNG (d*256) with format=png16; PFM with format=pfm.",
}


class ArrayQuery(PredictQuery):
    format: Literal["json", "png16", "pfm"] = "json"


def _options(cls: type[OptionsT], query: BaseModel, fields: dict[str, Any]) -> OptionsT:
    given = {k: v for k, v in query.model_dump(exclude={"format"}).items() if v is not None}
    try:
        return cls(**(given | fields))
    except ValidationError as exc:
        raise ServiceError(
            422,
            describe_validation_errors([{**e, "loc": ("body", *e["loc"])} for e in exc.errors()]),
        ) from None


def _file(
    data: bytes, media_type: str, name: str, active: ActiveModel, elapsed_ms: float
) -> Response:
    return Response(
        data,
        media_type=media_type,
        headers={
            "Content-Disposition": f'attachment; filename="{name}"',
            "X-Model": active.id,
            "X-Elapsed-Ms": f"{elapsed_ms:.1f}",
        },
    )


def _array_answer(kind: str, array: np.ndarray, fmt: str, active: ActiveModel, t0: float) -> Any:
    elapsed = (time.perf_counter() - t0) * 1000
    if fmt == "png16":
        return _file(png16_bytes(array), "image/png", f"{kind}.png", active, elapsed)
    if fmt == "pfm":
        return _file(pfm_bytes(array), "application/octet-stream", f"{kind}.pfm", active, elapsed)
    build = disparity_response if kind == "disparity" else uncertainty_response
    return build(active.id, array, elapsed)


async def _predict(kind: str, request: Request, service: ServiceDep, query: ArrayQuery) -> Any:
    t0 = time.perf_counter()
    raw: RawPair = await read_pair(request, service.settings)
    opts = _options(PredictOptions, query, raw.fields)

    def work(active: ActiveModel) -> Any:
        left, right = decode_pair(raw, service.settings)
        result = service.predict(active, left, right, opts)
        return _array_answer(kind, getattr(result, kind), query.format, active, t0)

    return await service.run(work)


_PREDICT_BODY = {"requestBody": pair_request_body(PredictOptions.model_json_schema())}


@router.post(
    "/disparity",
    response_model=DisparityResponse,
    responses={**_ERRORS, 200: _FILES},
    openapi_extra=_PREDICT_BODY,
    summary="Disparity of a rectified stereo pair",
)
async def disparity(
    request: Request, service: ServiceDep, query: Annotated[ArrayQuery, Query()]
) -> Any:
    """Disparity in pixels of the uploaded images (x_right = x_left - d)."""
    return await _predict("disparity", request, service, query)


@router.post(
    "/uncertainty",
    response_model=UncertaintyResponse,
    responses={**_ERRORS, 200: _FILES},
    openapi_extra=_PREDICT_BODY,
    summary="Uncertainty (Laplacian scale, px) of the disparity",
)
async def uncertainty(
    request: Request, service: ServiceDep, query: Annotated[ArrayQuery, Query()]
) -> Any:
    return await _predict("uncertainty", request, service, query)


@router.post(
    "/reconstruct",
    response_model=ReconstructResponse,
    responses=_ERRORS,
    openapi_extra={"requestBody": pair_request_body(ReconstructOptions.model_json_schema())},
    summary="Mask left tokens and reconstruct them",
)
async def reconstruct(
    request: Request, service: ServiceDep, query: Annotated[ReconstructQuery, Query()]
) -> ReconstructResponse:
    """The masked left view, its reconstruction, the token mask and the masked-patch MSE."""
    t0 = time.perf_counter()
    raw = await read_pair(request, service.settings)
    opts = _options(ReconstructOptions, query, raw.fields)

    def work(active: ActiveModel) -> ReconstructResponse:
        left, right = decode_pair(raw, service.settings)
        rec = service.reconstruct(active, left, right, opts)
        return reconstruct_response(active.id, rec, opts, (time.perf_counter() - t0) * 1000)

    return await service.run(work)
