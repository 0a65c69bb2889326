"""Colour previews of disparity and uncertainty maps (HxW float -> HxWx3 uint8 RGB)."""

from __future__ import annotations

import cv2
import numpy as np


def value_range(values: np.ndarray) -> tuple[float, float]:
    """The 1st-99th percentile of the finite values: the default colour-map range."""
    finite = np.asarray(values, dtype=np.float32)
    finite = finite[np.isfinite(finite)]
    if finite.size == 0:
        return 0.0, 1.0
    lo, hi = np.percentile(finite, (1, 99))
    return float(lo), float(hi)


def _colorize(values: np.ndarray, colormap: int, vmin: float | None,
              vmax: float | None) -> np.ndarray:
    values = np.asarray(values, dtype=np.float32)
    if vmin is None or vmax is None:
        lo, hi = value_range(values)
        vmin = lo if vmin is None else vmin
        vmax = hi if vmax is None else vmax
    finite = np.isfinite(values)
    scaled = np.clip((np.where(finite, values, vmin) - vmin) / max(vmax - vmin, 1e-6), 0, 1)
    rgb = cv2.cvtColor(cv2.applyColorMap((scaled * 255).astype(np.uint8), colormap),
                       cv2.COLOR_BGR2RGB)
    rgb[~finite] = 0
    return rgb


def colorize_disparity(disparity: np.ndarray, vmin: float | None = None,
                       vmax: float | None = None) -> np.ndarray:
    """Turbo colour map (near = warm); non-finite pixels are black."""
    return _colorize(disparity, cv2.COLORMAP_TURBO, vmin, vmax)


def colorize_uncertainty(uncertainty: np.ndarray, vmin: float | None = None,
                         vmax: float | None = None) -> np.ndarray:
    """Inferno colour map of the Laplacian scale in px (bright = uncertain)."""
    return _colorize(uncertainty, cv2.COLORMAP_INFERNO, vmin, vmax)
