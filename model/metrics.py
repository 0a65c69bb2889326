"""Stereo disparity metrics: EPE, bad@t, KITTI D1 and RMSE, per image and aggregated.

All errors are in pixels. A pixel counts when its ground truth is finite and > 0 and,
if given, the ``valid`` mask is True (invalid GT is stored as +inf, see reference.md).
With a ``noc`` (non-occluded) mask the same metrics are also computed over
``valid & noc`` and returned with the suffix ``_noc``.

Inputs may be numpy arrays or torch tensors, shaped (H, W) or (B, H, W); a batch is
treated as one pool of pixels (pixel-weighted). Use :class:`MetricAccumulator` to
choose between pixel-weighted and image-averaged aggregates over a data set. Both take
other ``thresholds`` for bad@t (default :data:`BAD_THRESHOLDS`).

An empty pixel set is not an error: every metric is NaN and ``valid_pixels`` is 0.
A NaN prediction on a counted pixel makes EPE/RMSE NaN and counts as bad / D1.
"""

from __future__ import annotations

import math
from typing import Literal

import numpy as np
import torch

BAD_THRESHOLDS: tuple[float, ...] = (0.5, 1.0, 2.0, 3.0, 4.0, 5.0)
D1_ABS_PX = 3.0  # KITTI D1: error > 3 px ...
D1_REL = 0.05  # ... and > 5 % of |GT|

ArrayLike = np.ndarray | torch.Tensor


def _bad_key(t: float) -> str:
    return f"bad{t:g}"  # 0.5 -> "bad0.5", 1.0 -> "bad1"


def metric_keys(thresholds: tuple[float, ...] = BAD_THRESHOLDS) -> tuple[str, ...]:
    """The keys of a metrics dict with these bad@t thresholds, in order."""
    return ("epe", *(_bad_key(t) for t in thresholds), "d1", "rmse")


METRIC_KEYS: tuple[str, ...] = metric_keys()


def _check_thresholds(thresholds: tuple[float, ...]) -> tuple[float, ...]:
    thresholds = tuple(float(t) for t in thresholds)
    if not thresholds or any(not t > 0 for t in thresholds):
        raise ValueError(f"bad@t thresholds must be positive pixels, got {thresholds}")
    return thresholds


def _to_numpy(x: ArrayLike) -> np.ndarray:
    if isinstance(x, torch.Tensor):
        x = x.detach().cpu()
        x = x.double() if x.is_floating_point() else x
        return x.numpy()
    return np.asarray(x)


def _region_sums(err: np.ndarray, gt: np.ndarray, region: np.ndarray,
                 thresholds: tuple[float, ...]) -> dict[str, float]:
    """Sufficient statistics of one pixel set; summing them pools pixels exactly."""
    e, g = err[region], gt[region]
    sums = {"n": float(e.size), "abs": float(e.sum()), "sq": float((e * e).sum())}
    for t in thresholds:
        # "not <= t" rather than "> t": strict threshold, and a NaN error counts as bad.
        sums[_bad_key(t)] = float(np.count_nonzero(~(e <= t)))
    d1_ok = (e <= D1_ABS_PX) | (e <= D1_REL * np.abs(g))
    sums["d1"] = float(np.count_nonzero(~d1_ok))
    return sums


def _metrics_from_sums(s: dict[str, float], thresholds: tuple[float, ...]) -> dict[str, float]:
    n = s["n"]
    if n == 0:
        return {k: math.nan for k in metric_keys(thresholds)}
    out = {"epe": s["abs"] / n}
    for t in thresholds:
        out[_bad_key(t)] = 100.0 * s[_bad_key(t)] / n
    out["d1"] = 100.0 * s["d1"] / n
    out["rmse"] = math.sqrt(s["sq"] / n)
    return out


def _suffixed(metrics: dict[str, float], suffix: str) -> dict[str, float]:
    return {f"{k}{suffix}": v for k, v in metrics.items()}


def _image_sums(
    pred: ArrayLike, gt: ArrayLike, valid: ArrayLike | None, noc: ArrayLike | None,
    thresholds: tuple[float, ...],
) -> tuple[dict[str, float], dict[str, float] | None]:
    """Sums over all valid pixels and (if ``noc`` is given) over non-occluded ones."""
    p, g = _to_numpy(pred).astype(np.float64), _to_numpy(gt).astype(np.float64)
    if p.shape != g.shape or p.ndim not in (2, 3):
        raise ValueError(f"pred {p.shape} and gt {g.shape} must both be (H, W) or (B, H, W)")
    with np.errstate(invalid="ignore"):  # inf GT and NaN are masked out below
        region = np.isfinite(g) & (g > 0)
        err = np.abs(p - g)
    for name, m in (("valid", valid), ("noc", noc)):
        if m is not None and _to_numpy(m).shape != g.shape:
            raise ValueError(f"{name} mask {_to_numpy(m).shape} must match gt {g.shape}")
    if valid is not None:
        region &= _to_numpy(valid).astype(bool)
    all_sums = _region_sums(err, g, region, thresholds)
    noc_sums = None
    if noc is not None:
        noc_sums = _region_sums(err, g, region & _to_numpy(noc).astype(bool), thresholds)
    return all_sums, noc_sums


def _summary(all_sums: dict[str, float], noc_sums: dict[str, float] | None,
             thresholds: tuple[float, ...]) -> dict[str, float]:
    out: dict[str, float] = {**_metrics_from_sums(all_sums, thresholds),
                             "valid_pixels": int(all_sums["n"])}
    if noc_sums is not None:
        out.update(_suffixed(_metrics_from_sums(noc_sums, thresholds), "_noc"))
        out["valid_pixels_noc"] = int(noc_sums["n"])
    return out


def disparity_metrics(
    pred: ArrayLike,
    gt: ArrayLike,
    valid: ArrayLike | None = None,
    noc: ArrayLike | None = None,
    thresholds: tuple[float, ...] = BAD_THRESHOLDS,
) -> dict[str, float]:
    """Metrics of a predicted disparity against ground truth, both in pixels.

    Args:
        pred: (H, W) or (B, H, W) predicted disparity.
        gt: same shape; +inf, NaN or <= 0 marks a pixel without ground truth.
        valid: optional bool mask, same shape; False pixels are ignored.
        noc: optional bool mask of non-occluded pixels; adds the ``*_noc`` keys.
        thresholds: the t of the bad@t shares, in px.

    Returns:
        ``epe`` (px), ``bad0.5`` .. ``bad5`` (% with error > t px; one key per threshold),
        ``d1`` (% with error > 3 px and > 5 % of |GT|), ``rmse`` (px), ``valid_pixels``
        (count); with ``noc`` also ``epe_noc`` .. ``rmse_noc`` and ``valid_pixels_noc``.
        NaN metrics (and a 0 count) when no pixel qualifies.
    """
    thresholds = _check_thresholds(thresholds)
    return _summary(*_image_sums(pred, gt, valid, noc, thresholds), thresholds)


class MetricAccumulator:
    """Collects per-image metrics and aggregates them two ways.

    ``aggregate("pixel")`` pools the pixels of all images (every pixel weighs the same,
    so large images dominate); ``aggregate("image")`` averages the per-image metrics
    (every image weighs the same; images without valid pixels are skipped). Both add
    ``valid_pixels`` (total) and ``images`` (number of images added). ``thresholds`` are
    the t of the bad@t shares.
    """

    def __init__(self, thresholds: tuple[float, ...] = BAD_THRESHOLDS) -> None:
        self.thresholds = _check_thresholds(thresholds)
        self._all: list[dict[str, float]] = []
        self._noc: list[dict[str, float]] = []

    def __len__(self) -> int:
        return len(self._all)

    def add(
        self,
        pred: ArrayLike,
        gt: ArrayLike,
        valid: ArrayLike | None = None,
        noc: ArrayLike | None = None,
    ) -> None:
        """Add one (H, W) image, or each image of a (B, H, W) batch."""
        if _to_numpy(gt).ndim == 3:
            for i in range(_to_numpy(gt).shape[0]):
                self.add(pred[i], gt[i],
                         None if valid is None else valid[i],
                         None if noc is None else noc[i])
            return
        all_sums, noc_sums = _image_sums(pred, gt, valid, noc, self.thresholds)
        self._all.append(all_sums)
        if noc_sums is not None:
            self._noc.append(noc_sums)

    def aggregate(self, weighting: Literal["pixel", "image"] = "pixel") -> dict[str, float]:
        """Aggregate of everything added; see the class docstring for ``weighting``."""
        if weighting not in ("pixel", "image"):
            raise ValueError(f"weighting must be 'pixel' or 'image', got {weighting!r}")
        reduce = _pool if weighting == "pixel" else _image_mean
        t = self.thresholds
        out = {**reduce(self._all, t), "valid_pixels": int(sum(s["n"] for s in self._all))}
        if self._noc:
            out.update(_suffixed(reduce(self._noc, t), "_noc"))
            out["valid_pixels_noc"] = int(sum(s["n"] for s in self._noc))
        out["images"] = len(self._all)
        return out


def _pool(sums: list[dict[str, float]], thresholds: tuple[float, ...]) -> dict[str, float]:
    keys = ("n", "abs", "sq", *(_bad_key(t) for t in thresholds), "d1")
    return _metrics_from_sums({k: sum(s[k] for s in sums) for k in keys}, thresholds)


def _image_mean(sums: list[dict[str, float]], thresholds: tuple[float, ...]
                ) -> dict[str, float]:
    keys = metric_keys(thresholds)
    per_image = [_metrics_from_sums(s, thresholds) for s in sums if s["n"] > 0]
    if not per_image:
        return {k: math.nan for k in keys}
    return {k: float(np.mean([m[k] for m in per_image])) for k in keys}
