"""Turn predictor results into the API's response bodies (runs on an inference thread)."""

from __future__ import annotations

import numpy as np

from app.encoding import b64, finite_stats, npy_bytes, png_bytes
from app.schemas import (
    ArrayPayload,
    DisparityResponse,
    ReconstructOptions,
    ReconstructResponse,
    Stats,
    UncertaintyResponse,
)


def array_payload(array: np.ndarray) -> ArrayPayload:
    return ArrayPayload(
        dtype=str(array.dtype), shape=list(array.shape), npy_base64=b64(npy_bytes(array))
    )


def disparity_preview(disparity: np.ndarray) -> np.ndarray:
    from model.visualize import colorize_disparity

    return colorize_disparity(disparity)


def uncertainty_preview(uncertainty: np.ndarray) -> np.ndarray:
    from model.visualize import colorize_uncertainty

    return colorize_uncertainty(uncertainty)


def disparity_response(
    model_id: str, disparity: np.ndarray, elapsed_ms: float
) -> DisparityResponse:
    d = np.asarray(disparity, dtype=np.float32)
    return DisparityResponse(
        model=model_id,
        width=d.shape[1],
        height=d.shape[0],
        disparity=array_payload(d),
        stats=Stats(**finite_stats(d)),
        preview_png_base64=b64(png_bytes(disparity_preview(d))),
        elapsed_ms=elapsed_ms,
    )


def uncertainty_response(
    model_id: str, uncertainty: np.ndarray, elapsed_ms: float
) -> UncertaintyResponse:
    u = np.asarray(uncertainty, dtype=np.float32)
    return UncertaintyResponse(
        model=model_id,
        width=u.shape[1],
        height=u.shape[0],
        uncertainty=array_payload(u),
        stats=Stats(**finite_stats(u)),
        preview_png_base64=b64(png_bytes(uncertainty_preview(u))),
        elapsed_ms=elapsed_ms,
    )


def reconstruct_response(
    model_id: str, rec: object, opts: ReconstructOptions, elapsed_ms: float
) -> ReconstructResponse:
    masked_left = np.asarray(rec.masked_left)  # type: ignore[attr-defined]
    mask = np.asarray(rec.token_mask, dtype=bool)  # type: ignore[attr-defined]
    mse = float(rec.mse)  # type: ignore[attr-defined]
    return ReconstructResponse(
        model=model_id,
        width=masked_left.shape[1],
        height=masked_left.shape[0],
        mask_ratio=opts.mask_ratio,
        seed=opts.seed,
        masked_left_png_base64=b64(png_bytes(masked_left)),
        reconstruction_png_base64=b64(png_bytes(np.asarray(rec.reconstruction))),  # type: ignore[attr-defined]
        token_mask=array_payload(mask),
        masked_patches=int(mask.sum()),
        mse=mse if mask.any() and np.isfinite(mse) else None,
        elapsed_ms=elapsed_ms,
    )
