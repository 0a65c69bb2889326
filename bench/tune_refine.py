"""The tuning sets of the default model and its refinement, never the benchmark's.

Weights and refinement settings are chosen on these sets; `bench/default_model.py` only
reports. Four sets, all outside the training streams and the benchmark's scenes:
  synthetic  8 generator scenes at 384x768 (held-out seeds 20,000+; the benchmark uses
             10,000+ and training never reaches HELD_OUT_SEED);
  cluttered  8 scenes at 480x736 built to look more like a room: disparities up to 64 px,
             10 to 20 objects, half of them thin bars or poles and half with holes or
             lattices, 70% photo-textured (held-out seeds 30,000+);
  sharp      the same scenes without the per-view camera effects (noise, blur, gain);
  textures   the training textures' crops (`model/recipes/textures`) warped by a known
             smooth disparity field, as the benchmark warps its photographs.
The cluttered, sharp and texture sets take the recipe's texture folder, or --texture-dir: to
compare weights trained on a grown folder with earlier ones on the earlier sets, give a
copy of the folder as it was.
--draw D (default 0) shifts every set's seeds by D * 100,000 (the texture set's warps too)
and --pairs N (default 8) sets the generated sets' size: draw 0 with 8 pairs is the fixed
set every judgment read up to stage 60, whose figures the shipped weights were chosen on;
a new draw gives scenes that no choice has seen.
Each set prints EPE, bad@1, bad@2 and bad@8 (the share beyond the refinement's band) for
the network, each refinement setting and SGBM.

    python bench/tune_refine.py [--checkpoint PATH] [--cache preds.npz] [--precision fp32]
                                [--refine '{}' '{"filter_radius": 13}' ...] [--sets ...]
                                [--texture-dir DIR] [--draw D] [--pairs N] [--no-sgbm]

--refine takes RefineConfig overrides as JSON, one setting per argument (default: the
shipped settings; none: the network and SGBM only). --cache keeps the network's
predictions in an .npz, so that settings can be compared without running the network
again; a cache made from other weights, at another --precision or for other pairs (the
cluttered and texture sets change with the texture folder) is refused.
"""

from __future__ import annotations

import argparse
import dataclasses
import hashlib
import json
from pathlib import Path

import numpy as np

from model import Predictor, load_model
from model.baselines import sgbm
from model.data.evalsets import EvalPair, photo_pair, synthetic_pairs
from model.data.io import read_image
from model.data.synthetic import SyntheticConfig
from model.metrics import MetricAccumulator
from model.refine import RefineConfig, refine_disparity

TEXTURES = Path(__file__).resolve().parents[1] / "model" / "recipes" / "textures"
THRESHOLDS = (1.0, 2.0, 8.0)


def cluttered_pairs(count: int, sharp: bool, start: int = 30_000,
                    textures: Path = TEXTURES) -> list[EvalPair]:
    config = SyntheticConfig(height=480, width=736, max_disparity=64.0, min_layers=10,
                             max_layers=20, thin_prob=0.5, hole_prob=0.5,
                             texture_dir=str(textures), texture_image_prob=0.7,
                             photometric=not sharp)
    return synthetic_pairs(count, start=start, config=config,
                           name="sharp" if sharp else "cluttered")


def texture_pairs(textures: Path = TEXTURES, seed: int = 500) -> list[EvalPair]:
    files = sorted(p for p in textures.iterdir() if p.suffix == ".jpg")
    return [photo_pair(f"texture:{p.stem}", read_image(p), seed=seed + i, width=384,
                       max_disparity=24.0) for i, p in enumerate(files)]


# Draw d of the tuning sets shifts every seed by d * DRAW_STRIDE; a set holds at most
# MAX_PAIRS scenes, so no two draws (nor a draw and the benchmark's 10,000+) share one.
DRAW_STRIDE = 100_000
MAX_PAIRS = 1_000


def draw_problem(draw: int, pairs: int) -> str | None:
    """What is wrong with a draw of the tuning sets (--draw, --pairs), or None."""
    if draw < 0:
        return f"--draw must be 0 (the fixed sets) or more, got {draw}"
    if not 1 <= pairs <= MAX_PAIRS:
        return f"--pairs must be 1 to {MAX_PAIRS}, got {pairs}"
    return None


def tuning_sets(textures: Path = TEXTURES, draw: int = 0,
                pairs: int = 8) -> dict[str, list[EvalPair]]:
    """The four tuning sets of `textures`, drawn `draw`, with `pairs` scenes in each
    generated set (the texture set has one pair per crop). Draw 0, 8 pairs, is the fixed
    one every judgment up to stage 60 read; a later draw gives scenes none of them saw."""
    if not textures.is_dir() or not any(p.suffix == ".jpg" for p in textures.iterdir()):
        raise ValueError(f"{textures} is not a folder of .jpg textures: give --texture-dir "
                         "a texture folder (as python -m model.data.textures writes one)")
    problem = draw_problem(draw, pairs)
    if problem:
        raise ValueError(problem)
    shift = draw * DRAW_STRIDE
    return {"synthetic": synthetic_pairs(pairs, 384, 768, start=20_000 + shift),
            "cluttered": cluttered_pairs(pairs, sharp=False, start=30_000 + shift,
                                         textures=textures),
            "sharp": cluttered_pairs(pairs, sharp=True, start=30_000 + shift,
                                     textures=textures),
            "textures": texture_pairs(textures, seed=500 + shift)}


def pooled_row(acc: MetricAccumulator) -> str:
    """Pixel-pooled EPE and bad@t of everything in `acc`, as one printed row."""
    m = acc.aggregate("pixel")
    return f"{m['epe']:7.3f}" + "".join(f"{m[f'bad{t:g}']:8.2f}" for t in acc.thresholds)


def pooled(pairs: list[EvalPair], preds: list[tuple[np.ndarray, np.ndarray]],
           refine: RefineConfig | None, use_sgbm: bool = False) -> MetricAccumulator:
    """The pairs' metrics, pooled: of the network's predictions `preds`, refined with
    `refine` where it is given, or of SGBM instead where `use_sgbm`."""
    pool = MetricAccumulator(THRESHOLDS)
    for pair, (pred, uncertainty) in zip(pairs, preds, strict=True):
        if use_sgbm:
            pred = sgbm(pair.left, pair.right,
                        float(pair.disparity[np.isfinite(pair.disparity)].max()))
        elif refine is not None:  # as Predictor.predict(refine=True) does
            pred = refine_disparity(pair.left, pair.right, pred, refine,
                                    uncertainty=uncertainty)[0]
        pool.add(pred, pair.disparity)
    return pool


def sets_digest(sets: dict[str, list[EvalPair]]) -> str:
    """Content hash of the pairs' views: a cache holds the predictions of these pairs only."""
    digest = hashlib.sha256()
    for name, pairs in sets.items():
        digest.update(name.encode())
        for pair in pairs:
            digest.update(np.ascontiguousarray(pair.left).tobytes())
            digest.update(np.ascontiguousarray(pair.right).tobytes())
    return digest.hexdigest()


def predictions(sets: dict[str, list[EvalPair]], checkpoint: str | None, precision: str,
                cache: Path | None) -> dict[str, list[tuple[np.ndarray, np.ndarray]]]:
    """The network's (disparity, uncertainty) of every pair, from `cache` where it holds them."""
    model = load_model(checkpoint)
    digest = model.metadata.get("sha256") or hashlib.sha256(
        b"".join(p.detach().float().numpy().tobytes() for p in model.parameters())).hexdigest()
    digest = f"{digest} {precision}"
    keys = {name: [f"{name}/{i}" for i in range(len(pairs))] for name, pairs in sets.items()}
    pairs_digest = sets_digest(sets)
    if cache is not None and cache.exists():
        stored = np.load(cache)
        if str(stored["digest"]) != digest:
            raise SystemExit(f"{cache} holds predictions of other weights or another "
                             "precision: delete it or give another --cache")
        if "sets" not in stored.files or str(stored["sets"]) != pairs_digest:
            raise SystemExit(f"{cache} holds predictions of other pairs (the texture folder "
                             "or the sets' definitions have changed since, or an older "
                             "version made it): delete it or give another --cache")
        return {name: [(stored[k], stored[f"{k}/u"]) for k in ks] for name, ks in keys.items()}
    predictor = Predictor(model, device="cpu", precision=precision)
    preds = {}
    for name, pairs in sets.items():
        outs = [predictor.predict(p.left, p.right) for p in pairs]
        preds[name] = [(out.disparity, out.uncertainty) for out in outs]
    if cache is not None:
        arrays = {}
        for name, ks in keys.items():
            for k, (d, u) in zip(ks, preds[name], strict=True):
                arrays[k], arrays[f"{k}/u"] = d, u
        tmp = cache.with_name(cache.name + ".part.npz")
        np.savez_compressed(tmp, digest=np.array(digest), sets=np.array(pairs_digest), **arrays)
        tmp.replace(cache)
    return preds


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--checkpoint", default=None, help="default: the embedded model")
    parser.add_argument("--cache", type=Path, default=None,
                        help=".npz of the network's predictions, made on first use")
    parser.add_argument("--refine", nargs="*", default=["{}"],
                        help="RefineConfig overrides as JSON, one setting each")
    parser.add_argument("--sets", nargs="*", default=None, help="default: all four")
    parser.add_argument("--precision", default="fp32", choices=["fp32", "bf16"],
                        help="the network's (the cache records it)")
    parser.add_argument("--texture-dir", type=Path, default=TEXTURES,
                        help="texture folder of the cluttered, sharp and texture sets "
                        "(default: the recipe's, model/recipes/textures)")
    parser.add_argument("--draw", type=int, default=0,
                        help="which draw of the sets' scenes (default 0: the fixed sets)")
    parser.add_argument("--pairs", type=int, default=8,
                        help="scenes in each generated set (default 8)")
    parser.add_argument("--no-sgbm", action="store_true")
    args = parser.parse_args()

    fields = {f.name for f in dataclasses.fields(RefineConfig)}
    configs = []
    for text in args.refine:
        try:
            overrides = json.loads(text)
        except json.JSONDecodeError as err:
            raise SystemExit(f"--refine {text!r} is not JSON: {err}") from None
        unknown = set(overrides) - fields
        if unknown:
            raise SystemExit(f"--refine: unknown settings {sorted(unknown)}; RefineConfig has "
                             f"{sorted(fields)}")
        overrides = {k: tuple(v) if isinstance(v, list) else v for k, v in overrides.items()}
        configs.append((text, RefineConfig(**overrides)))

    problem = draw_problem(args.draw, args.pairs)
    if problem:
        parser.error(problem)
    try:
        sets = tuning_sets(args.texture_dir, args.draw, args.pairs)
    except ValueError as err:
        raise SystemExit(f"--texture-dir: {err}") from None
    if args.sets:
        missing = set(args.sets) - set(sets)
        if missing:
            raise SystemExit(f"--sets: unknown {sorted(missing)}; choose from {sorted(sets)}")
    preds = predictions(sets, args.checkpoint, args.precision, args.cache)
    for name, pairs in sets.items():
        if args.sets and name not in args.sets:
            continue
        print(f"\n{name} ({len(pairs)} pairs): EPE, bad@1, bad@2, bad@8")
        rows: list[tuple[str, RefineConfig | None]] = [("network", None), *(
            (f"refine {text}", cfg) for text, cfg in configs)]
        if not args.no_sgbm:
            rows.append(("sgbm", None))
        for label, cfg in rows:
            pool = pooled(pairs, preds[name], cfg, use_sgbm=label == "sgbm")
            print(f"  {label:40.40}{pooled_row(pool)}", flush=True)


if __name__ == "__main__":
    main()
