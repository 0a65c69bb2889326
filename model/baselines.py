"""Classical reference: OpenCV semi-global block matching at its best settings."""

from __future__ import annotations

import cv2
import numpy as np


def fill_row_holes(disparity: np.ndarray) -> np.ndarray:
    """Fill NaNs with the smaller (farther) of the nearest valid values on the same row."""
    h, w = disparity.shape
    idx = np.arange(w)
    out = disparity.copy()
    for y in range(h):
        row = disparity[y]
        ok = np.isfinite(row)
        if not ok.any():
            out[y] = 0.0
            continue
        left_pos = np.maximum.accumulate(np.where(ok, idx, -1))
        right_pos = np.minimum.accumulate(np.where(ok, idx, w)[::-1])[::-1]
        left_val = np.where(left_pos >= 0, row[np.clip(left_pos, 0, w - 1)], np.inf)
        right_val = np.where(right_pos < w, row[np.clip(right_pos, 0, w - 1)], np.inf)
        out[y] = np.where(ok, row, np.minimum(left_val, right_val))
    return out


def sgbm_raw(left: np.ndarray, right: np.ndarray, max_disparity: float = 128.0) -> np.ndarray:
    """SGBM 3-way, block 3, P1 = 8*3*9, P2 = 32*3*9, uniqueness 10, speckle 100 / 2.

    left, right: (H, W, 3) uint8 RGB or (H, W) uint8 grey. Returns (H, W) float32 px, NaN
    where SGBM found no unique match (everywhere on an image 16 px wide or less, narrower
    than SGBM's smallest search range).
    """
    if left.shape[1] <= 16:
        return np.full(left.shape[:2], np.nan, dtype=np.float32)
    num = int(16 * np.ceil(max(16.0, max_disparity * 1.1) / 16))
    num = min(num, 16 * ((left.shape[1] - 1) // 16))  # must stay below the width
    matcher = cv2.StereoSGBM_create(
        minDisparity=0, numDisparities=num, blockSize=3, P1=8 * 3 * 9, P2=32 * 3 * 9,
        uniquenessRatio=10, speckleWindowSize=100, speckleRange=2,
        mode=cv2.STEREO_SGBM_MODE_SGBM_3WAY)
    if left.ndim == 3:
        left, right = (cv2.cvtColor(v, cv2.COLOR_RGB2BGR) for v in (left, right))
    raw = matcher.compute(left, right).astype(np.float32) / 16
    return np.where(raw > 0, raw, np.nan).astype(np.float32)


def sgbm(left: np.ndarray, right: np.ndarray, max_disparity: float = 128.0) -> np.ndarray:
    """sgbm_raw with its holes filled from the nearest valid neighbours on the row."""
    return fill_row_holes(sgbm_raw(left, right, max_disparity)).astype(np.float32)
