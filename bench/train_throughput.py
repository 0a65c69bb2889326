"""Training throughput (pairs/s) of the small presets on this machine, fp32 and bf16.

Runs the real training step (synthetic batch, variable masking, all three losses,
backward, AdamW) at each preset's training crop and reports the share of the machine's
matmul peak reached, measured in the same run.

    python bench/train_throughput.py [--presets tiny small] [--batch-size 8] [--steps 6]
"""

from __future__ import annotations

import argparse
import time

import torch
from inference import matmul_peak  # the same peak as bench/inference.py (bench/ is on sys.path)
from torch.utils.flop_counter import FlopCounterMode

from model import build_model
from model.data.synthetic import SyntheticConfig, SyntheticStereo
from model.layers import emulated_precision
from model.losses import LossConfig, unitt_loss
from model.masking import MaskingConfig, variable_ratio_mask
from model.train import normalise, param_groups


def step_fn(model, optimizer, batch, mask, precision):
    left, right = normalise(batch["left"]), normalise(batch["right"])
    with torch.autocast("cpu", dtype=torch.bfloat16, enabled=precision == "bf16"):
        out = model(left, right, mask, return_features=True)
        loss, _ = unitt_loss(out, {**batch, "left": left}, LossConfig(gate_threshold=1.0))
    loss.backward()
    optimizer.step()
    optimizer.zero_grad(set_to_none=True)


def measure(preset: str, precision: str, batch_size: int, steps: int) -> tuple[float, float]:
    """(pairs/s, GFLOP per training step) at the preset's crop."""
    model = build_model(preset).train()
    crop = model.config.crop
    optimizer = torch.optim.AdamW(param_groups(model, 0.05), lr=1e-4)
    batch = SyntheticStereo(SyntheticConfig(*crop)).generate(list(range(batch_size)))
    gen = torch.Generator().manual_seed(0)
    mask, _ = variable_ratio_mask(batch_size, model.num_tokens(*crop),
                                  MaskingConfig(0.3, 0.0, 0.3, 0.3), gen)
    with FlopCounterMode(display=False) as counter:
        step_fn(model, optimizer, batch, mask, "fp32")
    times = []
    for _ in range(steps):
        t = time.perf_counter()
        step_fn(model, optimizer, batch, mask, precision)
        times.append(time.perf_counter() - t)
    best = min(times[1:]) if len(times) > 1 else times[0]
    return batch_size / best, counter.get_total_flops() / 1e9


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--presets", nargs="+", default=["tiny", "small"])
    parser.add_argument("--batch-size", type=int, default=8)
    parser.add_argument("--steps", type=int, default=6)
    args = parser.parse_args()
    dtypes = {"fp32": torch.float32, "bf16": torch.bfloat16}
    emulated = emulated_precision("cpu", "bf16")
    if emulated:  # its steps take about 11x fp32's, its 4096^2 peak GEMMs minutes
        del dtypes["bf16"]
        print(f"bf16 not measured: {emulated}")
    peaks = {p: matmul_peak(dtype, repeats=5)[0] for p, dtype in dtypes.items()}
    print(f"threads {torch.get_num_threads()}; matmul peak "
          + ", ".join(f"{p} {peak:.0f} GFLOP/s" for p, peak in peaks.items()))
    print(f"{'preset':8} {'crop':>9} {'GFLOP/step':>11} {'precision':>9} {'pairs/s':>8} "
          f"{'% peak':>7}")
    results = {}
    for preset in args.presets:
        for precision in dtypes:
            pairs_s, gflop = measure(preset, precision, args.batch_size, args.steps)
            crop = "x".join(map(str, build_model(preset).config.crop))
            share = 100 * gflop * pairs_s / args.batch_size / peaks[precision]
            results[preset, precision] = (pairs_s, crop)
            print(f"{preset:8} {crop:>9} {gflop:11.1f} {precision:>9} {pairs_s:8.1f} "
                  f"{share:6.1f}%")
    if "tiny" in args.presets:
        pairs_s, crop = max(results["tiny", p] for p in dtypes)
        verdict = "met" if pairs_s >= 10 else "NOT met"
        print(f"target tiny >= 10 pairs/s at 192x384 or larger: {verdict} "
              f"({pairs_s:.1f} pairs/s at {crop})")


if __name__ == "__main__":
    main()
