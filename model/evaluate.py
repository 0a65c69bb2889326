"""Benchmark-style evaluation of a predictor over a dataset layout.

Per image: EPE, bad@0.5..5, D1, RMSE over all valid pixels and over non-occluded ones
where the layout has a mask. Aggregates are given both pixel-weighted (every valid pixel
of every image counts once) and image-averaged (the mean of per-image values).
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .metrics import MetricAccumulator, disparity_metrics

Method = Callable[[np.ndarray, np.ndarray], np.ndarray]
TABLE_KEYS = ("epe", "bad0.5", "bad1", "bad2", "bad3", "d1", "rmse")


@dataclass
class EvalResult:
    method: str
    rows: list[dict] = field(default_factory=list)  # per image: name + metrics
    pixel: dict[str, float] = field(default_factory=dict)  # pixel-weighted aggregate
    image: dict[str, float] = field(default_factory=dict)  # image-averaged aggregate


def evaluate_method(name: str, method: Method, samples: Iterable[dict],
                    progress: Callable[[Iterable], Iterable] = lambda it: it) -> EvalResult:
    """Run `method(left, right) -> disparity` on dataset samples with GT."""
    acc = MetricAccumulator()
    result = EvalResult(name)
    for sample in progress(samples):
        if sample.get("disparity") is None:
            raise ValueError(f"{sample.get('name')}: this dataset split has no ground truth")
        pred = method(sample["left"], sample["right"])
        gt, noc = sample["disparity"], sample.get("noc_mask")
        acc.add(pred, gt, noc=noc)
        result.rows.append({"name": sample.get("name", ""), **disparity_metrics(pred, gt, noc=noc)})
    result.pixel = acc.aggregate("pixel")
    result.image = acc.aggregate("image")
    return result


def _fmt(value: float) -> str:
    return "-" if value is None or (isinstance(value, float) and math.isnan(value)) \
        else f"{value:.3f}"


def markdown_table(results: list[EvalResult], weighting: str = "pixel") -> str:
    keys = [k for k in TABLE_KEYS]
    noc = any(f"{k}_noc" in getattr(r, weighting) for r in results for k in keys)
    columns = keys + ([f"{k}_noc" for k in ("epe", "bad1", "bad2", "bad3")] if noc else [])
    lines = [f"| method ({weighting}-weighted) | " + " | ".join(columns) + " |",
             "|---" * (len(columns) + 1) + "|"]
    for r in results:
        agg = getattr(r, weighting)
        lines.append(f"| {r.method} | " + " | ".join(_fmt(agg.get(c)) for c in columns) + " |")
    return "\n".join(lines)


def write_reports(results: list[EvalResult], json_path: str | None,
                  markdown_path: str | None, header: str) -> None:
    from .data.io import atomic_write_bytes

    if json_path:
        payload = [{"method": r.method, "per_image": r.rows, "aggregate_pixel_weighted": r.pixel,
                    "aggregate_image_averaged": r.image} for r in results]
        atomic_write_bytes(Path(json_path), json.dumps(payload, indent=2,
                                                       default=float).encode())
    if markdown_path:
        text = (f"{header}\n\n{markdown_table(results, 'pixel')}\n\n"
                f"{markdown_table(results, 'image')}\n")
        atomic_write_bytes(Path(markdown_path), text.encode())
