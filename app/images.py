"""Decode and validate uploaded images: bytes in, (H, W, 3) uint8 RGB out, or a ServiceError."""

from __future__ import annotations

import io
import warnings

import numpy as np
from PIL import Image, UnidentifiedImageError

from app.errors import ServiceError
from app.settings import Settings
from app.uploads import RawPair

ALLOWED_FORMATS = ("PNG", "JPEG", "BMP", "TIFF", "WEBP", "PPM")
_HINT = "upload a PNG, JPEG, BMP, TIFF, WebP or PPM image"


def _to_rgb8(img: Image.Image) -> np.ndarray:
    """(H, W, 3) uint8; 16-bit and float greyscale are scaled by their own range, not clipped."""
    if img.mode in ("I;16", "I;16B", "I;16L", "I", "F"):
        a = np.asarray(img, dtype=np.float64)
        lo, hi = float(a.min()), float(a.max())
        a = (a - lo) * (255.0 / (hi - lo)) if hi > lo else np.zeros_like(a)
        grey = a.round().astype(np.uint8)
        return np.repeat(grey[:, :, None], 3, axis=2)
    return np.asarray(img.convert("RGB"), dtype=np.uint8)


def decode_image(data: bytes, view: str, *, max_bytes: int, max_pixels: int) -> np.ndarray:
    """Decode one view. 400 empty/undecodable/truncated, 413 too big, 415 unsupported format."""
    if not data:
        raise ServiceError(400, f"`{view}` is an empty file; {_HINT}")
    if len(data) > max_bytes:
        raise ServiceError(
            413,
            f"`{view}` is {len(data) / 2**20:.1f} MB; the limit is "
            f"{max_bytes / 2**20:.1f} MB (UNITT_MAX_UPLOAD_MB): send a smaller file",
        )
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", Image.DecompressionBombWarning)
            img = Image.open(io.BytesIO(data))
    except Image.DecompressionBombError:
        raise ServiceError(
            413,
            f"`{view}` has too many pixels; the limit is {max_pixels} "
            "(UNITT_MAX_PIXELS): downscale it",
        ) from None
    except (UnidentifiedImageError, OSError, ValueError, SyntaxError):
        raise ServiceError(400, f"`{view}` is not an image that can be decoded; {_HINT}") from None
    with img:
        if img.format not in ALLOWED_FORMATS:
            raise ServiceError(
                415, f"`{view}` is a {img.format} image, which is not supported; {_HINT}"
            )
        width, height = img.size
        if width * height > max_pixels:
            raise ServiceError(
                413,
                f"`{view}` is {width}x{height} = {width * height} pixels; the limit "
                f"is {max_pixels} (UNITT_MAX_PIXELS): downscale it or crop it",
            )
        try:
            img.load()
            return _to_rgb8(img)
        except (OSError, ValueError, SyntaxError, EOFError) as exc:
            raise ServiceError(
                400,
                f"`{view}` is truncated or corrupt ({exc}); re-export the "
                "image and upload the complete file",
            ) from None


def check_pair(left: np.ndarray, right: np.ndarray) -> None:
    """Both views must have the same size (the pair must be rectified and uncropped)."""
    if left.shape[:2] != right.shape[:2]:
        raise ServiceError(
            422,
            f"the views differ in size: left is {left.shape[1]}x{left.shape[0]}, "
            f"right is {right.shape[1]}x{right.shape[0]}; upload a rectified pair "
            "of the same width and height",
        )


def decode_pair(raw: RawPair, settings: Settings) -> tuple[np.ndarray, np.ndarray]:
    """Decode and check both views of an uploaded pair."""
    limits = {"max_bytes": settings.max_upload_bytes, "max_pixels": settings.max_pixels}
    left = decode_image(raw.left, "left", **limits)
    right = decode_image(raw.right, "right", **limits)
    check_pair(left, right)
    return left, right
