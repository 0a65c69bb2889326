"""Training augmentation for stereo samples (reference.md section 4), numpy + OpenCV.

Geometry is applied to both views and the ground truth together so that
x_right = x_left - d keeps holding: an x-only stretch (disparity times the x factor),
one random crop at the same place in both views, and a vertical flip. Two deliberate
imperfections touch the right view only (a tiny rotation and vertical shift, so the
network tolerates imperfect rectification) and colour jitter may differ per view. There
is no horizontal flip: mirroring alone would turn disparities negative.

Every random draw comes from the caller's ``numpy.random.Generator``, so a sample is
reproducible from the generator's state.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np
import torch

TOKEN_MULTIPLE = 32  # the DPT head needs an even grid of 16-px tokens


@dataclass(frozen=True)
class AugmentConfig:
    """Augmentation settings. Sizes in pixels, angles in degrees, probabilities in [0, 1].

    ``stretch_range`` bounds the x factor (drawn log-uniformly); ``hue`` is a fraction of
    the hue circle; ``brightness``/``contrast``/``saturation`` draw a factor in
    [1 - v, 1 + v]; ``asymmetric_prob`` is the chance that the two views get
    independent colour jitter instead of the same one.
    """

    crop: tuple[int, int] = (352, 704)  # (height, width)
    stretch_prob: float = 0.5
    stretch_range: tuple[float, float] = (2.0**-0.2, 2.0**0.2)
    vflip_prob: float = 0.5
    right_warp_prob: float = 0.5
    max_rotation_deg: float = 0.1
    max_shift_px: float = 2.0
    jitter_prob: float = 1.0
    asymmetric_prob: float = 0.2
    brightness: float = 0.4
    contrast: float = 0.4
    saturation: float = 0.4
    hue: float = 0.05
    gamma: tuple[float, float] = (0.8, 1.2)

    def __post_init__(self) -> None:
        _check_crop_multiple(self.crop)
        _check_ranges(self)


def _check_crop_multiple(crop: tuple[int, int]) -> None:
    height, width = crop
    if height <= 0 or width <= 0 or height % TOKEN_MULTIPLE or width % TOKEN_MULTIPLE:
        fix_h = max(TOKEN_MULTIPLE, height // TOKEN_MULTIPLE * TOKEN_MULTIPLE)
        fix_w = max(TOKEN_MULTIPLE, width // TOKEN_MULTIPLE * TOKEN_MULTIPLE)
        raise ValueError(
            f"crop {height}x{width} must be positive multiples of {TOKEN_MULTIPLE} "
            f"(the network works on an even grid of 16-px tokens); use e.g. --crop "
            f"{fix_h}x{fix_w}"
        )


def _check_ranges(config: AugmentConfig) -> None:
    for name in ("stretch_prob", "vflip_prob", "right_warp_prob", "jitter_prob",
                 "asymmetric_prob"):
        if not 0.0 <= getattr(config, name) <= 1.0:
            raise ValueError(f"{name} must be in [0, 1], got {getattr(config, name)}")
    for name in ("stretch_range", "gamma"):
        low, high = getattr(config, name)
        if not 0.0 < low <= high:
            raise ValueError(f"{name} must be (low, high) with 0 < low <= high, "
                             f"got {(low, high)}")
    for name in ("brightness", "contrast", "saturation", "max_rotation_deg", "max_shift_px"):
        if getattr(config, name) < 0:
            raise ValueError(f"{name} must be >= 0, got {getattr(config, name)}")
    if not 0.0 <= config.hue <= 0.5:
        raise ValueError(f"hue must be in [0, 0.5] (a fraction of the hue circle), "
                         f"got {config.hue}")


# --------------------------------------------------------------------------- geometry
def stretch_x(
    sample: dict[str, Any], new_width: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray | None, np.ndarray | None]:
    """Resize both views, GT and mask along x only to ``new_width`` px.

    The disparity is multiplied by the x factor. It is resampled with weights from its
    valid (finite) pixels only, so +inf never bleeds into valid pixels; a new pixel is
    valid when at least half of its interpolation weight came from valid pixels.
    Returns (left, right, disparity, noc_mask), each with width ``new_width``.
    """
    height, width = sample["left"].shape[:2]
    size = (new_width, height)
    left = cv2.resize(sample["left"], size, interpolation=cv2.INTER_LINEAR)
    right = cv2.resize(sample["right"], size, interpolation=cv2.INTER_LINEAR)
    disparity, noc = sample.get("disparity"), sample.get("noc_mask")
    if disparity is not None:
        finite = np.isfinite(disparity)
        weight = cv2.resize(finite.astype(np.float32), size, interpolation=cv2.INTER_LINEAR)
        total = cv2.resize(np.where(finite, disparity, 0).astype(np.float32), size,
                           interpolation=cv2.INTER_LINEAR)
        keep = weight >= 0.5 - 1e-6
        disparity = np.full((height, new_width), np.inf, np.float32)
        disparity[keep] = total[keep] / weight[keep] * (new_width / width)
    if noc is not None:
        noc = cv2.resize(noc.astype(np.uint8), size, interpolation=cv2.INTER_NEAREST_EXACT) > 0
        if disparity is not None:
            noc &= np.isfinite(disparity)
    return left, right, disparity, noc


def warp_right(right: np.ndarray, angle_deg: float, shift_px: float) -> np.ndarray:
    """Rotate the (H, W, 3) right view by ``angle_deg`` about its centre, then shift it
    down by ``shift_px`` (both small: this imitates imperfect rectification)."""
    height, width = right.shape[:2]
    matrix = cv2.getRotationMatrix2D(((width - 1) / 2.0, (height - 1) / 2.0), angle_deg, 1.0)
    matrix[1, 2] += shift_px
    return cv2.warpAffine(right, matrix, (width, height), flags=cv2.INTER_LINEAR,
                          borderMode=cv2.BORDER_REFLECT_101)


def check_crop(crop: tuple[int, int], image_shape: tuple[int, ...], name: str) -> None:
    """Raise ValueError when the (h, w) crop does not fit an image of ``image_shape``."""
    (crop_h, crop_w), (height, width) = crop, image_shape[:2]
    if crop_h > height or crop_w > width:
        raise ValueError(
            f"crop {crop_h}x{crop_w} is larger than image {height}x{width} of {name}; "
            "use a smaller --crop"
        )


# --------------------------------------------------------------------------- colour
@dataclass(frozen=True)
class JitterParams:
    """One draw of colour jitter factors (see ``AugmentConfig`` for the ranges)."""

    brightness: float
    contrast: float
    saturation: float
    hue: float  # fraction of the circle
    gamma: float


def _draw_jitter(config: AugmentConfig, rng: np.random.Generator) -> JitterParams:
    def factor(spread: float) -> float:
        return float(rng.uniform(max(0.0, 1.0 - spread), 1.0 + spread))

    return JitterParams(
        brightness=factor(config.brightness),
        contrast=factor(config.contrast),
        saturation=factor(config.saturation),
        hue=float(rng.uniform(-config.hue, config.hue)),
        gamma=float(math.exp(rng.uniform(*np.log(config.gamma)))),
    )


def apply_jitter(image: np.ndarray, jitter: JitterParams) -> np.ndarray:
    """Brightness, contrast (about the mean luma), saturation and hue (in HSV), then
    gamma on an (H, W, 3) uint8 RGB image; returns uint8."""
    x = image.astype(np.float32) / 255.0 * jitter.brightness
    luma = float((x @ np.array([0.299, 0.587, 0.114], np.float32)).mean())
    x = np.clip((x - luma) * jitter.contrast + luma, 0.0, 1.0)
    hsv = cv2.cvtColor(x, cv2.COLOR_RGB2HSV)  # float32: H in degrees, S and V in [0, 1]
    hsv[..., 0] = np.mod(hsv[..., 0] + 360.0 * jitter.hue, 360.0)
    hsv[..., 1] = np.clip(hsv[..., 1] * jitter.saturation, 0.0, 1.0)
    x = np.clip(cv2.cvtColor(hsv, cv2.COLOR_HSV2RGB), 0.0, 1.0) ** jitter.gamma
    return (x * 255.0 + 0.5).astype(np.uint8)


# --------------------------------------------------------------------------- pipeline
class Augmentor:
    """Apply the training augmentation to a dataset sample (see ``model.data.datasets``).

    ``augmentor(sample, rng)`` returns a new dict with the same keys; arrays are cropped
    to ``config.crop``. ``disparity`` and ``noc_mask`` may be None.
    """

    def __init__(self, config: AugmentConfig | None = None) -> None:
        self.config = config or AugmentConfig()

    def _stretch_width(self, width: int, rng: np.random.Generator) -> int:
        low, high = np.log(self.config.stretch_range)
        factor = math.exp(rng.uniform(low, high))
        # Never shrink below the crop: the crop check was made on the input size.
        return max(self.config.crop[1], round(width * factor))

    def _geometry(self, sample: dict[str, Any], rng: np.random.Generator) -> list[Any]:
        cfg = self.config
        views = [sample["left"], sample["right"], sample.get("disparity"), sample.get("noc_mask")]
        if rng.random() < cfg.stretch_prob:
            views = list(stretch_x(sample, self._stretch_width(views[0].shape[1], rng)))
        if rng.random() < cfg.right_warp_prob:
            angle = rng.uniform(-cfg.max_rotation_deg, cfg.max_rotation_deg)
            shift = rng.uniform(-cfg.max_shift_px, cfg.max_shift_px)
            views[1] = warp_right(views[1], float(angle), float(shift))
        height, width = views[0].shape[:2]
        top = int(rng.integers(0, height - cfg.crop[0] + 1))
        left = int(rng.integers(0, width - cfg.crop[1] + 1))
        window = (slice(top, top + cfg.crop[0]), slice(left, left + cfg.crop[1]))
        flip = rng.random() < cfg.vflip_prob
        # Flipping rows keeps every row's x relation, so the GT stays valid.
        return [None if v is None else np.ascontiguousarray(v[window][::-1] if flip else v[window])
                for v in views]

    def _colour(self, left: np.ndarray, right: np.ndarray,
                rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        if rng.random() >= self.config.jitter_prob:
            return left, right
        jitter_left = _draw_jitter(self.config, rng)
        asymmetric = rng.random() < self.config.asymmetric_prob
        jitter_right = _draw_jitter(self.config, rng) if asymmetric else jitter_left
        return apply_jitter(left, jitter_left), apply_jitter(right, jitter_right)

    def __call__(self, sample: dict[str, Any], rng: np.random.Generator) -> dict[str, Any]:
        name = str(sample.get("name", "sample"))
        if sample["left"].shape != sample["right"].shape:
            raise ValueError(f"{name}: left {sample['left'].shape} and right "
                             f"{sample['right'].shape} views differ in size")
        check_crop(self.config.crop, sample["left"].shape, name)
        left, right, disparity, noc = self._geometry(sample, rng)
        left, right = self._colour(left, right, rng)
        return {**sample, "left": left, "right": right, "disparity": disparity,
                "noc_mask": noc}


def to_tensors(sample: dict[str, Any]) -> dict[str, Any]:
    """Turn a numpy sample into tensors for the network and the losses.

    Returns left/right (3, H, W) float32 in [0, 1], disparity (H, W) float32 px (+inf
    where unknown, all +inf without GT), valid (H, W) bool (finite and > 0), noc (H, W)
    bool (valid and not occluded; equal to valid when the sample has no mask), name.
    """
    def image(array: np.ndarray) -> torch.Tensor:
        tensor = torch.from_numpy(np.ascontiguousarray(array)).permute(2, 0, 1)
        return tensor.to(torch.float32).div_(255.0).contiguous()

    height, width = sample["left"].shape[:2]
    disparity = sample.get("disparity")
    if disparity is None:
        disparity = np.full((height, width), np.inf, np.float32)
    disparity_t = torch.from_numpy(np.ascontiguousarray(disparity, dtype=np.float32)).clone()
    valid = torch.isfinite(disparity_t) & (disparity_t > 0)
    mask = sample.get("noc_mask")
    noc = valid.clone() if mask is None else valid & torch.from_numpy(np.ascontiguousarray(mask))
    return {"left": image(sample["left"]), "right": image(sample["right"]),
            "disparity": disparity_t, "valid": valid, "noc": noc,
            "name": sample.get("name", "")}
