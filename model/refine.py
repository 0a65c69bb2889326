"""Sub-pixel refinement of a predicted disparity by local matching at full resolution.

The network reads 16x16 patches and its DPT head upsamples their features, so a small
model's disparity is right to a pixel or two but loose below that: on real photographs the
embedded default's median error is two to four times a classical matcher's. Refinement
keeps the network's answer as a prior and only corrects it locally:

1. The right view is sampled at x - d0(x) - k for offsets k in [-radius, radius] (bicubic),
   so every candidate is the network's own disparity field shifted by a constant.
2. Each candidate is scored by zero-mean normalised cross-correlation (ZNCC) of grey
   values over a `window` x `window` box. Because the field d0 itself is followed inside
   the box, slanted surfaces match as well as fronto-parallel ones.
3. The best offset is refined to sub-step precision by a parabola through its neighbours.
4. A pixel takes the correction only where the match is trustworthy: the best score is at
   least `min_score`, it is not on the edge of the band (the true match may lie outside),
   it beats every offset more than one step away by `uniqueness` (in 1 - ZNCC, as SGBM's
   uniqueness ratio), the left window has contrast (grey std >= `min_contrast`) and the
   match lies inside the right image. Elsewhere the network's disparity is kept.

Corrections are bounded by `radius`: errors of the network beyond it are neither fixed
nor made worse by more than that. The uncertainty output stays the network's own. The
defaults (+-8 px in 1 px steps, a 15 px window; 17 candidates, about 0.2-0.3 s per
741x500 pair on 2 cores) were chosen on warped texture photographs of the training set
and on synthetic scenes outside both the training and the benchmark seeds; +-3 px in
0.5 px steps with an 11 px window did less there. bench/default_model.py prints the
effect on its sets.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

# Rows per band: the (offsets, rows, W) score stack stays a few tens of MB at any width.
BAND_ROWS = 128


@dataclass(frozen=True)
class RefineConfig:
    radius: float = 8.0  # px searched either side of the network's disparity
    step: float = 1.0  # px between candidate offsets
    window: int = 15  # odd box side for ZNCC, px
    min_score: float = 0.5  # ZNCC of the best offset
    uniqueness: float = 0.1  # (1 - ZNCC) margin over offsets more than one step away
    min_contrast: float = 0.01  # grey std (0-1 scale) of the left window

    def __post_init__(self) -> None:
        if not self.radius > 0 or not self.step > 0 or self.step > self.radius:
            raise ValueError(f"refinement needs 0 < step <= radius, got step {self.step}, "
                             f"radius {self.radius}")
        if self.window < 3 or self.window % 2 == 0:
            raise ValueError(f"refinement window must be an odd number >= 3, got {self.window}")
        if not -1.0 <= self.min_score <= 1.0:
            raise ValueError(f"min_score is a ZNCC in [-1, 1], got {self.min_score}")
        if not 0.0 <= self.uniqueness < 1.0:
            raise ValueError(f"uniqueness must be in [0, 1), got {self.uniqueness}")

    @property
    def offsets(self) -> np.ndarray:
        count = int(np.floor(self.radius / self.step + 1e-6))
        return (np.arange(-count, count + 1) * self.step).astype(np.float32)


def grey(image: np.ndarray) -> np.ndarray:
    """(H, W) float32 luma in [0, 1] of an (H, W, 3) RGB or (H, W) uint8 image."""
    image = np.asarray(image)
    if image.ndim == 3:
        image = cv2.cvtColor(image, cv2.COLOR_RGB2GRAY)
    return image.astype(np.float32) / 255.0


def refine_disparity(left: np.ndarray, right: np.ndarray, disparity: np.ndarray,
                     config: RefineConfig = RefineConfig()) -> tuple[np.ndarray, np.ndarray]:
    """Refined (H, W) float32 disparity and the (H, W) bool mask of corrected pixels.

    left/right: the rectified pair at the disparity's size (RGB or grey uint8).
    """
    L, R = grey(left), grey(right)
    d0 = np.asarray(disparity, dtype=np.float32)
    if L.shape != R.shape or L.shape != d0.shape:
        raise ValueError(f"refinement needs the pair and the disparity at one size, got "
                         f"{L.shape}, {R.shape} and {d0.shape}")
    out = d0.copy()
    accepted = np.zeros(d0.shape, dtype=bool)
    halo = config.window // 2
    h = d0.shape[0]
    for top in range(0, h, BAND_ROWS):
        bottom = min(h, top + BAND_ROWS)
        lo, hi = max(0, top - halo), min(h, bottom + halo)
        d, ok = _refine_band(L[lo:hi], R, d0[lo:hi], lo, config)
        out[top:bottom], accepted[top:bottom] = d[top - lo:bottom - lo], ok[top - lo:bottom - lo]
    return out, accepted


def _refine_band(L: np.ndarray, R: np.ndarray, d0: np.ndarray, row0: int,
                 cfg: RefineConfig) -> tuple[np.ndarray, np.ndarray]:
    """Refine rows row0 .. row0 + len(L) of the image (L and d0 are those rows)."""
    rows, w = L.shape
    size = (cfg.window, cfg.window)

    def box(a: np.ndarray) -> np.ndarray:
        return cv2.boxFilter(a, -1, size, borderType=cv2.BORDER_REFLECT)

    xs = np.broadcast_to(np.arange(w, dtype=np.float32), (rows, w))
    ys = np.repeat(np.arange(row0, row0 + rows, dtype=np.float32)[:, None], w, axis=1)
    base = xs - d0  # where the network's own disparity lands in the right view
    mean_l = box(L)
    var_l = np.maximum(box(L * L) - mean_l * mean_l, 0.0)
    offsets = cfg.offsets
    scores = np.empty((len(offsets), rows, w), dtype=np.float32)
    for i, k in enumerate(offsets):  # in place: the loop is most of the time
        shifted = cv2.remap(R, base - k, ys, cv2.INTER_CUBIC, borderMode=cv2.BORDER_REPLICATE)
        mean_r = box(shifted)
        cov = box(L * shifted)
        cov -= mean_l * mean_r
        norm = box(shifted * shifted)
        norm -= mean_r * mean_r
        np.maximum(norm, 0.0, out=norm)
        norm *= var_l
        norm += 1e-8
        np.sqrt(norm, out=norm)
        np.divide(cov, norm, out=scores[i])

    best = scores.argmax(axis=0)
    centre = np.clip(best, 1, len(offsets) - 2)
    s_minus, s_best, s_plus = (np.take_along_axis(scores, (centre + j)[None], 0)[0]
                               for j in (-1, 0, 1))
    curvature = s_minus - 2 * s_best + s_plus  # < 0 at a proper maximum
    peaked = curvature < -1e-6
    delta = np.where(peaked, 0.5 * (s_minus - s_plus) / np.where(peaked, curvature, -1.0), 0.0)
    refined = d0 + offsets[centre] + np.clip(delta, -0.5, 0.5) * cfg.step

    for j in (-1, 0, 1):  # the best offset and its neighbours out: the runner-up is the rest
        near = np.clip(best + j, 0, len(offsets) - 1)[None]
        np.put_along_axis(scores, near, -1.0, axis=0)
    runner_up = scores.max(axis=0)
    accepted = ((best > 0) & (best < len(offsets) - 1) & peaked
                & (s_best >= cfg.min_score)
                & ((1.0 - runner_up) * (1.0 - cfg.uniqueness) > 1.0 - s_best)
                & (np.sqrt(var_l) >= cfg.min_contrast)
                & (xs - refined >= 0))
    return np.where(accepted, refined, d0).astype(np.float32), accepted
