"""Tiled inference as pure functions: where the tiles go and how they are stitched.

Tiles have the model's training crop size. Per axis there are
n = 1 + ceil((total - win) / ((1 - overlap) * win)) offsets spread evenly from 0 to
total - win; each tile pixel votes with weight exp(-5 c') (c' the bounded log scale), so
confident tiles dominate where tiles overlap.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

CONFIDENCE_SHARPNESS = 5.0


def tile_offsets(total: int, window: int, overlap: float) -> list[int]:
    """Start offsets of windows of size `window` covering [0, total), overlap in [0, 1)."""
    if not 0.0 <= overlap < 1.0:
        raise ValueError(f"tile_overlap must be in [0, 1), got {overlap}")
    if total < window:
        raise ValueError(f"image side {total} is smaller than the tile {window}; upscale first")
    if total == window:
        return [0]
    n = 1 + math.ceil((total - window) / ((1 - overlap) * window))
    return [round(i * (total - window) / (n - 1)) for i in range(n)]


def tile_windows(height: int, width: int, tile: tuple[int, int],
                 overlap: float) -> list[tuple[int, int]]:
    """(y0, x0) of every tile, row-major, for an image of height x width."""
    ys = tile_offsets(height, tile[0], overlap)
    xs = tile_offsets(width, tile[1], overlap)
    return [(y, x) for y in ys for x in xs]


def tile_weights(log_scale: Tensor) -> Tensor:
    """Per-pixel stitching weight exp(-5 c') from the bounded log scale c'."""
    return torch.exp(-CONFIDENCE_SHARPNESS * log_scale)


def stitch(values: Tensor, weights: Tensor, windows: list[tuple[int, int]],
           shape: tuple[int, int]) -> Tensor:
    """Weighted average of tiles: values (T, C, th, tw), weights (T, th, tw) -> (C, H, W)."""
    T, C, th, tw = values.shape
    if len(windows) != T:
        raise ValueError(f"{len(windows)} windows for {T} tiles")
    acc = values.new_zeros(C, *shape)
    norm = values.new_zeros(1, *shape)
    for (y, x), v, w in zip(windows, values, weights, strict=True):
        acc[:, y:y + th, x:x + tw] += v * w
        norm[:, y:y + th, x:x + tw] += w
    if (norm == 0).any():
        raise ValueError("the tiles do not cover the whole image")
    return acc / norm
