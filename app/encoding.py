"""Array and image encodings the service returns: .npy, 8-bit and 16-bit PNG, PFM."""

from __future__ import annotations

import base64
import io

import numpy as np
from PIL import Image

from model.data.io import encode_kitti_disparity, encode_pfm


def npy_bytes(array: np.ndarray) -> bytes:
    """The bytes of a `.npy` file holding `array` (readable with `numpy.load`)."""
    buf = io.BytesIO()
    np.save(buf, np.ascontiguousarray(array), allow_pickle=False)
    return buf.getvalue()


def b64(data: bytes) -> str:
    return base64.b64encode(data).decode("ascii")


def png_bytes(rgb: np.ndarray, compress_level: int = 1) -> bytes:
    """An 8-bit PNG of an (H, W, 3) or (H, W) uint8 image; low compression: speed first."""
    buf = io.BytesIO()
    Image.fromarray(np.ascontiguousarray(rgb)).save(
        buf, format="PNG", compress_level=compress_level
    )
    return buf.getvalue()


def png16_bytes(disparity: np.ndarray) -> bytes:
    """KITTI-style 16-bit PNG of an (H, W) disparity in px: round(d * 256), 0 = invalid."""
    return encode_kitti_disparity(disparity)


def pfm_bytes(array: np.ndarray) -> bytes:
    """A PFM file (little-endian float32, rows stored bottom to top)."""
    return encode_pfm(array)


def finite_stats(array: np.ndarray) -> dict[str, float | None]:
    """min/max/mean over finite values; None when there are none (JSON has no NaN)."""
    finite = array[np.isfinite(array)]
    if finite.size == 0:
        return {"min": None, "max": None, "mean": None}
    return {"min": float(finite.min()), "max": float(finite.max()), "mean": float(finite.mean())}
