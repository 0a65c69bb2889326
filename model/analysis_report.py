"""`unitt analyze`: run an analysis over pairs for one or more checkpoints; plot + JSON."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import torch

from .analysis import analyse_pair
from .predictor import as_rgb, resize

IMAGENET = (torch.tensor((0.485, 0.456, 0.406)).view(1, 3, 1, 1),
            torch.tensor((0.229, 0.224, 0.225)).view(1, 3, 1, 1))


def load_pairs(left: str | None, right: str | None, dataset: str | None, root: str | None,
               limit: int) -> list[tuple[np.ndarray, np.ndarray]]:
    from .data.datasets import open_dataset
    from .data.io import read_image

    if left and right:
        return [(read_image(left), read_image(right))]
    if dataset and root:
        ds = open_dataset(dataset, root)
        return [(ds[i]["left"], ds[i]["right"]) for i in range(min(limit, len(ds)))]
    raise ValueError("give --left L --right R, or --dataset NAME --root DIR")


def _tensors(img: np.ndarray, size: tuple[int, int]) -> torch.Tensor:
    t = torch.from_numpy(as_rgb(img)).permute(2, 0, 1)[None].float() / 255
    return (resize(t, size) - IMAGENET[0]) / IMAGENET[1]


def analyse_checkpoint(checkpoint: str | None, pairs) -> tuple[str, dict]:
    """Per-layer numbers averaged over pairs, each pair resized to the model's tile."""
    from .checkpoint import load_model

    model = load_model(checkpoint)
    size = model.config.crop
    runs = [analyse_pair(model, _tensors(left, size), _tensors(right, size))
            for left, right in pairs]

    def mean(values: list) -> list:
        return np.mean(values, axis=0).tolist()

    summary = {
        "attention_distance": {k: mean([r["attention_distance"][k] for r in runs])
                               for k in runs[0]["attention_distance"]},
        "fourier_high_minus_low": mean([r["fourier_high_minus_low"] for r in runs]),
        "fourier_profiles": mean([r["fourier_profiles"] for r in runs]),
        "pairs": len(runs), "input_size": list(size), "preset": model.config.name,
    }
    label = Path(checkpoint).parent.name if checkpoint and "/" in str(checkpoint) else \
        (checkpoint or "default")
    return label, summary


def plot(kind: str, results: dict[str, dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.4, 4.0), dpi=120)
    for label, res in results.items():
        if kind == "attention-distance":
            values = res["attention_distance"]["decoder_cross"]
            ax.plot(range(1, len(values) + 1), values, marker="o", label=f"{label} (cross)")
            enc = res["attention_distance"]["encoder_self"]
            ax.plot(range(1, len(enc) + 1), enc, marker="x", ls="--", label=f"{label} (enc self)")
            ax.set(xlabel="layer", ylabel="mean attention distance (px)")
        else:
            values = res["fourier_high_minus_low"]
            ax.plot(range(1, len(values) + 1), values, marker="o", label=label)
            ax.set(xlabel="decoder block", ylabel="Δ log amplitude (f=π minus f=0)")
    from matplotlib.ticker import MaxNLocator

    ax.xaxis.set_major_locator(MaxNLocator(integer=True))
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def run_analysis(kind: str, checkpoints: list[str | None], out_dir: str, **pair_args) -> Path:
    pairs = load_pairs(**pair_args)
    results = dict(analyse_checkpoint(c, pairs) for c in checkpoints)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    stem = kind.replace("-", "_")
    key = "attention_distance" if kind == "attention-distance" else "fourier_high_minus_low"
    payload = {label: {key: r[key], **{k: r[k] for k in ("pairs", "input_size", "preset")},
                       **({"fourier_profiles": r["fourier_profiles"]} if kind == "fourier"
                          else {})}
               for label, r in results.items()}
    (out / f"{stem}.json").write_text(json.dumps(payload, indent=2))
    plot(kind, results, out / f"{stem}.png")
    print(f"wrote {out / (stem + '.png')} and {out / (stem + '.json')}")
    return out
