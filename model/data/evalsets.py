"""Evaluation-only stereo pairs available offline.

- Real photographs warped by a known smooth disparity field: the left view is the photo,
  the right view is rendered exactly from it (x_right = x_left - d), so real image
  statistics meet exact ground truth.
- Real stereo pairs with ground truth shipped inside installed packages (scikit-image's
  Middlebury "Motorcycle" pair, 741x500). These are public benchmark images: evaluate on
  them, never train or tune on them.
"""

from __future__ import annotations

import importlib.util
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import cv2
import numpy as np

if TYPE_CHECKING:
    from .synthetic import SyntheticConfig


@dataclass
class EvalPair:
    name: str
    left: np.ndarray  # (H, W, 3) uint8
    right: np.ndarray  # (H, W, 3) uint8
    disparity: np.ndarray  # (H, W) float32 px, +inf unknown
    noc: np.ndarray | None = None  # (H, W) bool


def synthetic_pairs(count: int, height: int = 256, width: int = 512, start: int = 0,
                    config: SyntheticConfig | None = None, name: str = "synthetic"
                    ) -> list[EvalPair]:
    """Held-out synthetic scenes (seeds HELD_OUT_SEED + start + i, never used in training).

    config: the scenes' generator settings (default: the generator's own at height x width;
    when given, its size wins). name: the pairs' name prefix.
    """
    from .batches import HELD_OUT_SEED, single_thread
    from .synthetic import SyntheticConfig, SyntheticStereo

    gen = SyntheticStereo(config or SyntheticConfig(height=height, width=width))
    def to_image(t):
        return (t[0].permute(1, 2, 0).numpy() * 255).round().astype(np.uint8)

    pairs = []
    for i in range(count):
        with single_thread():
            b = gen.generate([HELD_OUT_SEED + start + i])
        gt = np.where(b["valid"][0].numpy(), b["disparity"][0].numpy(), np.inf)
        pairs.append(EvalPair(f"{name}:{start + i}", to_image(b["left"]),
                              to_image(b["right"]), gt.astype(np.float32), b["noc"][0].numpy()))
    return pairs


def smooth_disparity_field(height: int, width: int, seed: int, max_disparity: float
                           ) -> np.ndarray:
    """A smooth positive field: a slanted plane plus a few wide bumps; |dd/dx| < 0.5."""
    rng = np.random.default_rng(seed)
    ys, xs = np.mgrid[0:height, 0:width].astype(np.float32)
    u, v = xs / width, ys / height
    field = rng.uniform(0.1, 0.3) + rng.uniform(-0.15, 0.15) * u + rng.uniform(0.0, 0.4) * v
    for _ in range(rng.integers(2, 5)):
        cx, cy = rng.uniform(0, 1, size=2)
        sigma = rng.uniform(0.12, 0.3)
        field += rng.uniform(-0.25, 0.35) * np.exp(-((u - cx) ** 2 + (v - cy) ** 2)
                                                    / (2 * sigma**2))
    field = np.clip(field, 0.02, 1.0) * max_disparity
    return field.astype(np.float32)


def warp_to_right(left: np.ndarray, disparity: np.ndarray, iterations: int = 12
                  ) -> tuple[np.ndarray, np.ndarray]:
    """Render the right view of a left image with left-view disparity d.

    A right pixel x_r sees the left point x_l with x_l - d(x_l) = x_r, found by the
    fixed-point iteration x_l <- x_r + d(x_l) (a contraction while |dd/dx| < 1). Returns
    the right view and the left-view validity (the match lies inside the right image).
    """
    h, w = disparity.shape
    xs = np.tile(np.arange(w, dtype=np.float32), (h, 1))
    ys = np.repeat(np.arange(h, dtype=np.float32)[:, None], w, axis=1)
    x_left = xs.copy()
    for _ in range(iterations):
        d = cv2.remap(disparity, x_left, ys, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        x_left = xs + d
    right = cv2.remap(left, x_left, ys, cv2.INTER_CUBIC, borderMode=cv2.BORDER_REFLECT)
    valid = (xs - disparity) >= 0
    return right, valid


def photo_pair(name: str, photo: np.ndarray, seed: int, width: int = 741,
               max_disparity: float = 48.0) -> EvalPair:
    """A photo (resized to `width`) and its exactly rendered right view."""
    h, w = photo.shape[:2]
    height = round(h * width / w)
    left = cv2.resize(photo, (width, height), interpolation=cv2.INTER_AREA)
    field = smooth_disparity_field(height, width, seed, max_disparity)
    right, valid = warp_to_right(left, field)
    return EvalPair(name, left, right, np.where(valid, field, np.inf).astype(np.float32))


# package -> (the module it installs, the folder inside it that holds its images)
_DATA_FOLDERS = {"scikit-image": ("skimage", "data"),
                 "scikit-learn": ("sklearn", "datasets/images"),
                 "matplotlib": ("matplotlib", "mpl-data/sample_data")}


def package_data_dir(package: str) -> Path | None:
    """The folder of `package`'s shipped images, None where it is not installed."""
    module, folder = _DATA_FOLDERS[package]
    spec = importlib.util.find_spec(module)
    if spec is None or spec.origin is None:
        return None
    return Path(spec.origin).parent / folder


# scikit-image photographs warped for evaluation (never textures: see data/textures.py)
EVAL_PHOTOS = ("astronaut.png", "coffee.png", "chelsea.png", "rocket.jpg")


def photographs() -> dict[str, np.ndarray]:
    """Real photographs shipped by installed packages (scikit-image, matplotlib)."""
    from .io import read_image

    found: dict[str, np.ndarray] = {}
    data = package_data_dir("scikit-image")
    if data is not None:
        for stem in EVAL_PHOTOS:
            if (data / stem).exists():
                found[stem.split(".")[0]] = read_image(data / stem)
    samples = package_data_dir("matplotlib")
    if samples is not None and (samples / "grace_hopper.jpg").exists():
        found["grace_hopper"] = read_image(samples / "grace_hopper.jpg")
    return found


def warped_photo_pairs(seed: int = 0) -> list[EvalPair]:
    return [photo_pair(f"photo:{name}", img, seed + i)
            for i, (name, img) in enumerate(sorted(photographs().items()))]


def real_pairs_with_gt() -> list[EvalPair]:
    """Real stereo pairs with GT found offline (evaluation only)."""
    data = package_data_dir("scikit-image")
    if data is None or not (data / "motorcycle_left.png").exists():
        return []
    from .io import read_image

    disparity = np.load(data / "motorcycle_disp.npz")["arr_0"].astype(np.float32)
    disparity[~np.isfinite(disparity) | (disparity <= 0)] = np.inf
    return [EvalPair("middlebury:motorcycle (scikit-image)",
                     read_image(data / "motorcycle_left.png"),
                     read_image(data / "motorcycle_right.png"), disparity)]
