"""Ship a trained run as the embedded default: fp16 safetensors + a model card.

Checks that fp16 storage keeps the accuracy (EPE on held-out synthetic scenes within
0.01 px of fp32) and falls back to fp32 otherwise; writes model/weights/default.safetensors
atomically and model/weights/default.json (training summary for the model card).

    python bench/export_default.py runs/default [--scenes 8]
"""

from __future__ import annotations

import argparse
import json
import platform
import tempfile
from pathlib import Path

import numpy as np
import torch

from model import Predictor, load_model
from model.checkpoint import DEFAULT_CHECKPOINT, PROJECT_LICENCE, file_sha256, save_checkpoint
from model.data.evalsets import synthetic_pairs
from model.metrics import MetricAccumulator


def held_out_epe(model, scenes: int) -> float:
    predictor = Predictor(model, device="cpu", precision="fp32")
    acc = MetricAccumulator()
    for pair in synthetic_pairs(scenes, start=30_000):
        acc.add(predictor.predict(pair.left, pair.right).disparity, pair.disparity)
    return acc.aggregate("pixel")["epe"]


def summarise_log(run: Path) -> dict:
    records = [json.loads(line) for line in (run / "log.jsonl").read_text().splitlines()]
    vals = [r for r in records if "val" in r]
    cfg = json.loads((run / "config.json").read_text())
    seconds = sum(cfg["batch_size"] * cfg.get("grad_accum", 1) / r["pairs_per_s"] for r in records)
    return {
        "steps": records[-1]["step"],
        "pairs_seen": records[-1]["step"] * cfg["batch_size"] * cfg.get("grad_accum", 1),
        "train_seconds": round(seconds),
        "final_loss_mean_last_100": float(np.mean([r["loss"] for r in records[-100:]])),
        "validation": [{"step": r["step"], **r["val"]} for r in vals],
        "gate_share_last_500": float(np.mean([r["gate"] for r in records[-500:]])),
        "config": cfg,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("run", type=Path)
    parser.add_argument("--scenes", type=int, default=8)
    args = parser.parse_args()
    model = load_model(args.run / "checkpoint.pt")
    summary = summarise_log(args.run)
    epe32 = held_out_epe(model, args.scenes)
    with tempfile.TemporaryDirectory() as tmp:
        half = save_checkpoint(
            model,
            Path(tmp) / "half.safetensors",
            provenance="probe",
            licence=PROJECT_LICENCE,
            dtype=torch.float16,
        )
        epe16 = held_out_epe(load_model(half), args.scenes)
    dtype = torch.float16 if abs(epe16 - epe32) <= 0.01 else torch.float32
    summary.update(
        epe_fp32_weights=epe32,
        epe_fp16_weights=epe16,
        stored_dtype=str(dtype).removeprefix("torch."),
        machine=f"{platform.machine()} {torch.get_num_threads()} threads, CPU only",
    )
    save_checkpoint(
        model,
        DEFAULT_CHECKPOINT,
        dtype=dtype,
        licence=PROJECT_LICENCE,
        provenance=f"embedded default: `unitt train --config model/recipes/"
        f"default.json`, {summary['steps']} steps, "
        f"{summary['pairs_seen']} synthetic pairs",
        training=json.dumps({k: v for k, v in summary.items() if k != "config"}),
    )
    summary["sha256"] = file_sha256(DEFAULT_CHECKPOINT)
    DEFAULT_CHECKPOINT.with_suffix(".json").write_text(json.dumps(summary, indent=2))
    print(
        f"held-out EPE fp32 weights {epe32:.3f}, fp16 weights {epe16:.3f} -> stored "
        f"{summary['stored_dtype']}; {DEFAULT_CHECKPOINT} "
        f"({DEFAULT_CHECKPOINT.stat().st_size / 1e6:.1f} MB, sha256 {summary['sha256'][:12]})"
    )


if __name__ == "__main__":
    main()
