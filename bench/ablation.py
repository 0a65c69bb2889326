"""Ablation of UniTT's central claim at a budget that fits this machine.

Trains one `tiny` model per row with the same budget and seed, then evaluates each on
held-out synthetic scenes and on real pairs (photographs with a known disparity field,
and the Middlebury Motorcycle pair shipped by scikit-image: evaluation only):

  Table A (losses): (a) disparity loss only, no masking; (b) + variable masking +
  reconstruction; (c) + feature consistency (full UniTT).
  Table B (mask ratio, paper Table 6): (mu, sigma, r_max, r_min) in
  (0.5, 0.1, 0.9, 0.1), (0.5, 0.25, 0.9, 0.1), (0.5, 0.5, 0.9, 0.1), (0.25, 0.5, 0.5, 0.0),
  (0.25, 1.0, 0.5, 0.0) (the last is the default, i.e. row (c)).

Prints both tables, writes them to docs/ablation.md with the command, budget and machine,
and plots attention distance and Fourier spectra of plain (a) vs UniTT (c) beside them.

    python bench/ablation.py [--steps 300] [--batch-size 8] [--crop 128x256] [--force]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from pathlib import Path

import torch

from model import Predictor, load_model
from model.analysis_report import analyse_checkpoint, plot
from model.data.evalsets import EvalPair, real_pairs_with_gt, synthetic_pairs, warped_photo_pairs
from model.metrics import MetricAccumulator
from model.train import TrainConfig, train

LOSS_ROWS = [
    ("(a) disparity loss only", dict(reconstruction=False, consistency=False)),
    ("(b) + masking + reconstruction", dict(consistency=False)),
    ("(c) + consistency (UniTT)", dict()),
]
MASK_ROWS = [
    (0.5, 0.1, 0.9, 0.1),
    (0.5, 0.25, 0.9, 0.1),
    (0.5, 0.5, 0.9, 0.1),
    (0.25, 0.5, 0.5, 0.0),
    (0.25, 1.0, 0.5, 0.0),
]
DOCS = Path(__file__).resolve().parent.parent / "docs"


def run_row(name: str, changes: dict, args: argparse.Namespace) -> Path:
    """Train one row (or reuse a finished run with the same config)."""
    slug = name.split(")")[0].strip("(") if name.startswith("(") else name
    out = Path(args.runs) / slug.replace(" ", "_").replace(",", "")
    cfg = TrainConfig(
        out=str(out),
        preset="tiny",
        steps=args.steps,
        batch_size=args.batch_size,
        crop=args.crop,
        lr=args.lr,
        warmup_steps=max(1, args.steps // 10),
        precision="bf16",
        seed=args.seed,
        val_scenes=8,
        ckpt_every=args.steps,
        **changes,
    )
    final = out / "model.safetensors"
    saved = out / "config.json"
    if (
        not args.force
        and final.exists()
        and saved.exists()
        and json.loads(saved.read_text()) == json.loads(json.dumps(cfg.to_dict()))
    ):
        print(f"  {name}: reusing {final}")
        return final
    tic = time.perf_counter()
    train(cfg)
    print(f"  {name}: trained {args.steps} steps in {time.perf_counter() - tic:.0f} s")
    return final


def evaluate(checkpoint: Path, sets: dict[str, list[EvalPair]]) -> dict[str, dict]:
    predictor = Predictor(load_model(checkpoint), device="cpu", precision="bf16")
    results = {}
    for set_name, pairs in sets.items():
        acc = MetricAccumulator()
        for p in pairs:
            acc.add(predictor.predict(p.left, p.right).disparity, p.disparity)
        results[set_name] = acc.aggregate("pixel")
    return results


def table(title: str, rows: list[tuple[str, dict]], sets: list[str]) -> str:
    head = "| " + title + " | " + " | ".join(f"{s} EPE | {s} bad2" for s in sets) + " |"
    lines = [head, "|---" * (1 + 2 * len(sets)) + "|"]
    for name, res in rows:
        cells = " | ".join(f"{res[s]['epe']:.3f} | {res[s]['bad2']:.2f}" for s in sets)
        lines.append(f"| {name} | {cells} |")
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=300)
    parser.add_argument("--batch-size", type=int, default=8)
    parser.add_argument("--crop", default="128x256")
    parser.add_argument("--lr", type=float, default=6e-4)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--scenes", type=int, default=8)
    parser.add_argument("--runs", default="runs/ablation")
    parser.add_argument("--force", action="store_true", help="retrain finished rows")
    parser.add_argument("--threads", type=int, default=None, help="torch threads (default: all)")
    args = parser.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    args.crop = tuple(int(v) for v in args.crop.split("x"))
    tic = time.perf_counter()

    sets = {"synthetic": synthetic_pairs(args.scenes, start=20_000), "photos": warped_photo_pairs()}
    real = real_pairs_with_gt()
    if real:
        sets["motorcycle"] = real
    print("training the loss rows")
    loss_ckpts = {name: run_row(name, ch, args) for name, ch in LOSS_ROWS}
    print("training the mask-ratio rows")
    mask_ckpts = {}
    for mu, sigma, r_max, r_min in MASK_ROWS:
        name = f"mu {mu}, sigma {sigma}, r_max {r_max}, r_min {r_min}"
        if (mu, sigma, r_max, r_min) == (0.25, 1.0, 0.5, 0.0):
            mask_ckpts[name + " (= c)"] = loss_ckpts[LOSS_ROWS[2][0]]
            continue
        mask_ckpts[name] = run_row(
            name, dict(mask_mean=mu, mask_std=sigma, mask_max=r_max, mask_min=r_min), args
        )
    print("evaluating")
    results = {name: evaluate(c, sets) for name, c in {**loss_ckpts, **mask_ckpts}.items()}
    set_names = list(sets)
    table_a = table("losses", [(n, results[n]) for n in loss_ckpts], set_names)
    table_b = table(
        "mask ratio (mu, sigma, r_max, r_min)", [(n, results[n]) for n in mask_ckpts], set_names
    )
    print("\n" + table_a + "\n\n" + table_b)

    pairs = [(p.left, p.right) for p in sets["synthetic"][:4]]
    analyses = {
        label: analyse_checkpoint(str(loss_ckpts[name]), pairs)[1]
        for label, name in (("plain (a)", LOSS_ROWS[0][0]), ("UniTT (c)", LOSS_ROWS[2][0]))
    }
    DOCS.mkdir(exist_ok=True)
    plot("attention-distance", analyses, DOCS / "ablation_attention_distance.png")
    plot("fourier", analyses, DOCS / "ablation_fourier.png")
    write_doc(args, table_a, table_b, analyses, sets, time.perf_counter() - tic)


def write_doc(args, table_a: str, table_b: str, analyses: dict, sets: dict, seconds: float) -> None:
    command = "python bench/ablation.py " + " ".join(sys.argv[1:])
    counts = ", ".join(f"{k}: {len(v)} pairs" for k, v in sets.items())
    cross = {
        k: [round(v, 1) for v in a["attention_distance"]["decoder_cross"]]
        for k, a in analyses.items()
    }
    fourier = {k: [round(v, 2) for v in a["fourier_high_minus_low"]] for k, a in analyses.items()}
    text = f"""# Ablation: what masking, reconstruction and consistency do (tiny preset)

Command: `{command.strip()}`

Budget per row: {args.steps} steps x {args.batch_size} pairs at {args.crop[0]}x{args.crop[1]}
(= {args.steps * args.batch_size} synthetic pairs), lr {args.lr}, seed {args.seed}, bf16, from
scratch. Machine: {platform.processor() or platform.machine()}, {os.cpu_count()} cores, torch
{torch.__version__}, CPU only. Wall time for the whole script: {seconds / 60:.1f} min.

Evaluation (pixel-weighted EPE in px and bad@2 in %): {counts}. "synthetic" = held-out
scenes (seeds never used in training); "photos" = real photographs warped by a known smooth
disparity field; "motorcycle" = Middlebury Motorcycle from scikit-image (evaluation only).

## Table A: losses (paper: KITTI15 L1 1.756 -> 1.323 -> 1.179)

{table_a}

## Table B: mask ratio distribution (paper Table 6)

{table_b}

## Analyses (plain (a) vs UniTT (c), on 4 held-out synthetic pairs)

Mean cross-attention distance per decoder layer (px): {cross}

Fourier high-minus-low log amplitude per decoder block: {fourier}

![attention distance](ablation_attention_distance.png)
![fourier](ablation_fourier.png)

## Reading

At this budget each row sees {args.steps * args.batch_size} pairs, orders of magnitude less
than the paper (32 epochs of SceneFlow from CroCo v2 pretraining), so differences between
rows are small next to seed noise; treat the tables as a check that every switch works
and as a starting point for a larger budget (`--steps`), not as a reproduction.
"""
    (DOCS / "ablation.md").write_text(text)
    print(f"wrote {DOCS / 'ablation.md'}")


if __name__ == "__main__":
    main()
