"""The embedded default model against OpenCV SGBM, on data never used for training.

Prints EPE and bad@1/2/3 for the default model (or --checkpoint) and for SGBM at its best
settings (3-way, block 3, P1 = 8*3*9, P2 = 32*3*9, uniqueness 10, speckle window 100 /
range 2, holes filled from the nearest valid neighbours on the row) on:
  1. held-out synthetic scenes (seeds >= HELD_OUT_SEED, never used in training);
  2. real photographs warped by a known smooth disparity field;
  3. real stereo pairs with ground truth found offline (scikit-image's Middlebury
     Motorcycle, evaluation only).
Each set also has a row for the default with refinement (model.refine, the
`refine` option of the Predictor, the API and the CLI). Then the seconds per 741x500 pair on
this CPU (fp32, bf16 where the CPU has bf16 instructions, and with refinement) and the
model's size on disk.

    python bench/default_model.py [--checkpoint PATH] [--scenes 16] [--precision fp32]
                                  [--tile-size H W] [--pad-rows N]
"""

from __future__ import annotations

import argparse
import platform
import time
from pathlib import Path

import cv2
import numpy as np
import torch

from model import Predictor, load_model
from model.baselines import sgbm
from model.data.evalsets import EvalPair, real_pairs_with_gt, synthetic_pairs, warped_photo_pairs
from model.layers import CPU_BF16, emulated_precision
from model.metrics import MetricAccumulator
from model.refine import refine_disparity

KEYS = ("epe", "bad1", "bad2", "bad3")
METHODS = ("default", "+refine", "sgbm")


def evaluate(pairs: list[EvalPair], predictor: Predictor) -> dict[str, dict[str, float]]:
    acc = {m: MetricAccumulator() for m in METHODS}
    for pair in pairs:
        finite = pair.disparity[np.isfinite(pair.disparity)]
        max_d = float(finite.max()) if finite.size else 64.0
        out = predictor.predict(pair.left, pair.right)
        pred = out.disparity
        # as Predictor.predict(refine=True) does, on the same prediction: one network run
        refined, _ = refine_disparity(pair.left, pair.right, pred, predictor.refine_config,
                                      uncertainty=out.uncertainty)
        acc["default"].add(pred, pair.disparity)
        acc["+refine"].add(refined, pair.disparity)
        acc["sgbm"].add(sgbm(pair.left, pair.right, max_d), pair.disparity)
    return {k: a.aggregate("pixel") for k, a in acc.items()}


def cpu_name() -> str:
    """The CPU's model name (Linux), else the machine type."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.machine()


def print_table(title: str, results: dict[str, dict[str, float]], count: int
                ) -> dict[str, bool]:
    """The table, and for the default with and without refinement whether it beats SGBM."""
    print(f"\n{title} ({count} pairs, pixel-weighted)")
    print(f"  {'method':10}" + "".join(f"{k:>9}" for k in KEYS))
    for method, m in results.items():
        print(f"  {method:10}" + "".join(f"{m[k]:9.3f}" for k in KEYS))
    wins = {method: all(results[method][k] < results["sgbm"][k] for k in ("epe", "bad2"))
            for method in METHODS[:2]}
    for method, won in wins.items():
        print(f"  {method} beats SGBM on EPE and bad@2: {'yes' if won else 'NO'}")
    return wins


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--checkpoint", default=None, help="default: the embedded model")
    parser.add_argument("--scenes", type=int, default=16)
    parser.add_argument("--precision", default="fp32", choices=["fp32", "bf16"])
    parser.add_argument("--tile-overlap", type=float, default=0.7)
    parser.add_argument("--tile-size", type=int, nargs=2, default=None, metavar=("H", "W"),
                        help="inference tile (default: the model's training crop)")
    parser.add_argument("--pad-rows", type=int, default=0,
                        help="rows mirrored above and below before tiling (default 0)")
    args = parser.parse_args()
    tiling = dict(tile_overlap=args.tile_overlap, tile_size=args.tile_size,
                  pad_rows=args.pad_rows)

    model = load_model(args.checkpoint)
    predictor = Predictor(model, device="cpu", precision=args.precision, **tiling)
    meta = model.metadata
    print(f"CPU: {cpu_name()}, torch kernels "
          f"{torch.backends.cpu.get_cpu_capability()}, bf16 instructions "
          f"{'yes' if CPU_BF16 else 'no'}, {torch.get_num_threads()} threads")
    print(f"model: preset {meta['preset']}, {meta['params'] / 1e6:.2f}M params, "
          f"{meta.get('provenance', '')}; tiles {predictor.tile_size}, "
          f"{predictor.pad_rows} rows mirrored above and below")
    verdicts = []
    sets = [("held-out synthetic scenes", synthetic_pairs(args.scenes, 384, 768, start=10_000)),
            ("real photographs, known smooth disparity", warped_photo_pairs()),
            ("real stereo pairs with GT (evaluation only)", real_pairs_with_gt())]
    for title, pairs in sets:
        if not pairs:
            print(f"\n{title}: none available offline (install scikit-image for Motorcycle)")
            continue
        verdicts.append(print_table(title, evaluate(pairs, predictor), len(pairs)))

    pair = real_pairs_with_gt() or warped_photo_pairs()
    left = cv2.resize(pair[0].left, (741, 500))
    right = cv2.resize(pair[0].right, (741, 500))
    emulated = emulated_precision("cpu", "bf16")
    modes = [("fp32", False), ("fp32", True)] if emulated else [
        ("fp32", False), ("bf16", False), ("bf16", True)]
    if emulated:
        print(f"\nbf16 not timed: {emulated}")
    for precision, refine in modes:
        timer = Predictor(model, device="cpu", precision=precision, refine=refine, **tiling)
        timer.predict(left, right)  # warm-up
        times = []
        for _ in range(3):
            t = time.perf_counter()
            timer.predict(left, right)
            times.append(time.perf_counter() - t)
        mode = precision + (" + refine" if refine else "")
        print(f"\nseconds per 741x500 pair ({mode}, overlap {args.tile_overlap}, "
              f"{torch.get_num_threads()} threads): {min(times):.3f} "
              f"(target < 1 s: {'met' if min(times) < 1 else 'NOT met'})")
    path = meta.get("path")
    size = Path(path).stat().st_size / 1e6 if path else float("nan")
    print(f"size on disk: {size:.1f} MB ({path})")
    for method in METHODS[:2]:
        won = all(v[method] for v in verdicts)
        print(f"{method} beats SGBM on all evaluated sets: {'yes' if won else 'NO'}")


if __name__ == "__main__":
    main()
