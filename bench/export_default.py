"""Ship a trained run as the embedded default: fp16 safetensors + a model card.

Checks that fp16 storage keeps the accuracy (EPE on held-out synthetic scenes within
0.01 px of fp32) and falls back to fp32 otherwise; writes model/weights/default.safetensors
atomically, model/weights/default.json (training summary for the model card) and
default_log_summary.jsonl (every 50th step and every validation of the log).

A run that continued the shipped default (`--init model/weights/default.safetensors`) is
exported with `--continues model/weights/default.json`: the summary then lists both stages
and counts steps, pairs and time over all of them, and the log summary keeps the earlier
stages' lines.

    python bench/export_default.py runs/default [--scenes 8]
    python bench/export_default.py runs/default2 --continues model/weights/default.json

`--blend W` (with `--continues`) ships a weight average of the two stages instead,
(1 - W) * the continued default + W * the run, for a run that improves some tuning sets and
not others; the stage's summary records the weight and the hash of the weights averaged in.
The continued default is the files beside its summary (X.json: X.safetensors and
X_log_summary.jsonl), and its weights must match the hash that summary records.

`--average-with RUN ...` (with `--continues`) ships, in the run's place, the mean of its
weights and those runs' (`average_weights`; with `--blend`, a share of that mean): runs
that continued the same default, on new streams of one scene mixture or of several. The
stage records each run averaged in under `average_of` (its log's summary and the sha256 of
its checkpoint), and the totals count their steps, pairs and time too. With `--continues`,
each run (the averaged ones too) whose checkpoint records the sha256 of its `--init` must
have started from the weights the continued summary records, or the export is refused; the
stage keeps that sha256 as `init_sha256`.

The stored licence is the project's, plus the credit that any stage's texture images ask
for (the CC BY entries of its texture folder's LICENSES.txt).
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
from model.data.io import atomic_write_bytes
from model.data.synthetic import scene_mixture
from model.data.textures import credits_asked, folder_digest
from model.metrics import MetricAccumulator
from model.train import EMA_WEIGHTS


def held_out_epe(model, scenes: int) -> float:
    predictor = Predictor(model, device="cpu", precision="fp32")
    acc = MetricAccumulator()
    for pair in synthetic_pairs(scenes, start=30_000):
        acc.add(predictor.predict(pair.left, pair.right).disparity, pair.disparity)
    return acc.aggregate("pixel")["epe"]


def summarise_log(run: Path) -> dict:
    records = [json.loads(line) for line in (run / "log.jsonl").read_text().splitlines()]
    vals = [r for r in records if "val" in r]
    vals_ema = [{"step": r["step"], **r["val_ema"]} for r in vals if "val_ema" in r]
    cfg = json.loads((run / "config.json").read_text())
    credits = folder_credits(cfg.get("texture_dir"))  # as the folder is at the export
    seconds = sum(cfg["batch_size"] * cfg.get("grad_accum", 1) / r["pairs_per_s"] for r in records)
    return {
        "steps": records[-1]["step"],
        "pairs_seen": records[-1]["step"] * cfg["batch_size"] * cfg.get("grad_accum", 1),
        "train_seconds": round(seconds),
        "final_loss_mean_last_100": float(np.mean([r["loss"] for r in records[-100:]])),
        "validation": [{"step": r["step"], **r["val"]} for r in vals],
        **({"validation_ema": vals_ema} if vals_ema else {}),
        "gate_share_last_500": float(np.mean([r["gate"] for r in records[-500:]])),
        "config": cfg,
        "texture_digest": folder_digest(cfg.get("texture_dir")),
        **({} if credits is None else {"texture_credits": credits}),
    }


LOG_SUMMARY = DEFAULT_CHECKPOINT.with_name("default_log_summary.jsonl")
LOG_EVERY = 50
STAGE_KEYS = (
    "steps",
    "pairs_seen",
    "train_seconds",
    "final_loss_mean_last_100",
    "validation",
    "validation_ema",
    "moving_average",
    "gate_share_last_500",
    "config",
    "texture_digest",
    "texture_credits",
    "wall_clock",
    "gate_threshold_history",
    "blend",
    "average_of",
)


def log_summary_lines(run: Path, stage: int, averaged: int = 0) -> list[str]:
    """Every LOG_EVERY-th record and every validation, numbers rounded, tagged by stage
    (and, for the k-th run averaged into it, `averaged`: k)."""
    tag = {"stage": stage, **({"averaged": averaged} if averaged else {})}
    lines = []
    for line in (run / "log.jsonl").read_text().splitlines():
        record = json.loads(line)
        if record["step"] % LOG_EVERY and "val" not in record:
            continue
        rounded = {k: round(v, 4) if isinstance(v, float) else v for k, v in record.items()}
        lines.append(json.dumps({**tag, **rounded}))
    return lines


def scene_stream(stage: dict) -> tuple:
    """What defines the sequence of training pairs of a stage: sample i of every stage with
    the same stream is the same pair (model.data.batches: the scene seed is a function of
    (seed, i); its pixels of the generator settings, `scenes` among them, and the
    textures). The textures are known by the content hash recorded at the stage's export,
    where there is one: the folder may have moved, changed or gone since."""
    config = stage.get("config", {})
    crop = tuple(config.get("crop") or ())
    max_disparity = config.get("max_disparity") or (crop[1] / 6 if crop else None)
    textures = stage.get("texture_digest") or folder_digest(config.get("texture_dir"))
    scenes = tuple(tuple(sorted(part.items())) for part in scene_mixture(config.get("scenes")))
    scenes = scenes[0] if len(scenes) == 1 else scenes  # one mapping: as recorded before lists
    return (config.get("dataset"), config.get("data_root"), config.get("seed", 0), crop,
            float(max_disparity) if max_disparity else None, textures, scenes)


def training_runs(stages: list[dict]) -> list[dict]:
    """Every training run of `stages`: each stage's own, then those averaged into it."""
    return [run for stage in stages for run in [stage, *stage.get("average_of", [])]]


def named_twice(runs: list[Path]) -> list[str]:
    """The run folders that `runs` names more than once (by their resolved paths)."""
    seen = [run.resolve() for run in runs]
    return sorted({str(run) for run, key in zip(runs, seen, strict=True) if seen.count(key) > 1})


def start_problems(starts: dict[Path, str | None], default_sha256: str | None) -> list[str]:
    """What is wrong with the recorded starts of runs (each loaded model's
    `metadata["init_sha256"]`, as `unitt train` recorded it) that are to be averaged with
    each other and with a default (`default_sha256`, the sha256 of its weights, where
    known): each run that records its start must have started from the default's weights,
    or, where those are not known, from the same weights as the others. Runs that record
    none are not checked (`unchecked_note` names them)."""
    known = {run: sha for run, sha in starts.items() if sha}
    if default_sha256:
        return [f"{run} started from weights {sha[:12]}..., not the default's "
                f"({default_sha256[:12]}...)" for run, sha in known.items()
                if sha != default_sha256]
    if len(set(known.values())) > 1:
        return ["the runs started from different weights: " + ", ".join(
            f"{run} from {sha[:12]}..." for run, sha in known.items())]
    return []


def unchecked_note(starts: dict[Path, str | None], against: str) -> str | None:
    """The line that names the runs whose start `start_problems` could not check."""
    unchecked = [str(run) for run, sha in starts.items() if sha is None]
    if not unchecked:
        return None
    return (f"note: {', '.join(unchecked)} record(s) no start (trained before runs recorded "
            f"their --init's sha256), so not checked against {against}")


def unique_pairs(stages: list[dict]) -> int:
    """Distinct training pairs over stages (and the runs averaged into them): runs on one
    stream all start at sample 0, so the stream contributes its longest run's pairs."""
    longest: dict[tuple, int] = {}
    for stage in training_runs(stages):
        key = scene_stream(stage)
        longest[key] = max(longest.get(key, 0), stage["pairs_seen"])
    return sum(longest.values())


def chain_stages(previous: dict, current: dict) -> dict:
    """The summary of a run that continued `previous`: its stages, then totals over them."""
    stages = previous.get("stages") or [{k: previous[k] for k in STAGE_KEYS if k in previous}]
    stages = [*stages, current]
    runs = training_runs(stages)
    return {
        "stages": stages,
        "steps": sum(r["steps"] for r in runs),
        "pairs_seen": sum(r["pairs_seen"] for r in runs),
        "unique_pairs": unique_pairs(stages),
        "train_seconds": sum(r["train_seconds"] for r in runs),
        "validation": current["validation"],
        "config": current["config"],
    }


def folder_credits(folder: str | None) -> list[str] | None:
    """The attribution (CC BY) entries of a texture folder's LICENSES.txt as it is now (a
    relative folder is looked up from here, then from the repository root); [] for no
    folder, None where the folder has no LICENSES.txt."""
    if not folder:
        return []
    listing = _here_or_root(folder) / "LICENSES.txt"
    return credits_asked(listing) if listing.is_file() else None


def _here_or_root(folder: str) -> Path:
    """`folder` from here, or else (a relative one) from the repository root."""
    path = Path(folder)
    if path.exists() or path.is_absolute():
        return path
    return Path(__file__).resolve().parent.parent / path


def licence_with_credits(stages: list[dict]) -> str:
    """The weights' licence, with the credit that their training textures ask for: each
    stage's (and each run averaged into one's) `texture_credits`, recorded at its export,
    or else its texture folder's as it is now (`folder_credits`), with a warning where the
    folder's content is not the one the stage recorded training on (`texture_digest`): it
    may credit images the stage never saw, and miss some it did."""
    credits: list[str] = []
    looked_up: dict[str, list[str] | None] = {}
    digests: dict[str, str | None] = {}  # each folder's content hash, taken once
    changed: set[str] = set()
    for stage in training_runs(stages):
        asked = stage.get("texture_credits")
        if asked is None:
            folder = stage.get("config", {}).get("texture_dir")
            if folder not in looked_up:
                looked_up[folder] = folder_credits(folder)
                if looked_up[folder] is None:
                    print(f"warning: texture folder {folder} has no LICENSES.txt here: the "
                          "stored licence cannot credit its images; add their credit by hand")
                elif looked_up[folder]:
                    digests[folder] = folder_digest(_here_or_root(folder))
            recorded = stage.get("texture_digest")
            if (looked_up[folder] and recorded and folder not in changed
                    and recorded != digests[folder]):
                changed.add(folder)
                print(f"warning: texture folder {folder} has changed since a stage trained on "
                      "it and that stage recorded no texture_credits: the licence credits the "
                      "folder as it is now; record the stage's texture_credits in its summary")
            asked = looked_up[folder] or []
        credits += [entry for entry in asked if entry not in credits]
    if not credits:
        return PROJECT_LICENCE
    return (f"{PROJECT_LICENCE}; its training textures include crops of images that ask "
            "for credit: " + "; ".join(credits))


def continued_default(summary_path: Path, blend: bool) -> tuple[dict, Path, Path]:
    """The summary of the default a run continued, with the weights and log summary beside
    it (X.json -> X.safetensors, X_log_summary.jsonl); ValueError saying what is missing or
    does not match, before anything heavy loads."""
    if not summary_path.is_file():
        raise ValueError(f"--continues {summary_path}: no such file (give the default.json "
                         "of the model the run started from)")
    try:
        previous = json.loads(summary_path.read_text())
    except json.JSONDecodeError as err:
        raise ValueError(f"--continues {summary_path} is not valid JSON: {err}") from None
    weights = summary_path.with_suffix(".safetensors")
    log_summary = summary_path.with_name(f"{summary_path.stem}_log_summary.jsonl")
    needed = [log_summary] + ([weights] if blend else [])
    missing = [str(p) for p in needed if not p.is_file()]
    if missing:
        raise ValueError(f"--continues {summary_path}: missing {', '.join(missing)} beside it")
    if blend and previous.get("sha256") and file_sha256(weights) != previous["sha256"]:
        raise ValueError(f"--blend: {weights} does not match the sha256 that {summary_path} "
                         f"records ({previous['sha256'][:12]}...): those are not the weights "
                         "the summary describes")
    return previous, weights, log_summary


def blend_weights(model, other, weight: float) -> None:
    """In place: each floating-point tensor of `model` becomes (1 - weight) * other's +
    weight * its own (fp32 arithmetic, whatever either stores); other tensors stay."""
    if not 0.0 < weight <= 1.0:
        raise ValueError(f"blend weight must be in (0, 1], got {weight}")
    if model.config != other.config:
        raise ValueError("blend: the two models have different configs")
    theirs = other.state_dict()
    blended = {
        k: (theirs[k].float() * (1.0 - weight) + v.float() * weight).to(v.dtype)
        if v.is_floating_point() else v
        for k, v in model.state_dict().items()
    }
    model.load_state_dict(blended)


def average_weights(model, others) -> None:
    """In place: each floating-point tensor of `model` becomes the mean of its own and
    every one of `others`' (fp32 arithmetic, stored back in `model`'s dtype); other tensors
    stay. For runs that started from the same weights (a mean of unrelated weights is not a
    model)."""
    others = list(others)
    if any(other.config != model.config for other in others):
        raise ValueError("average: the models have different configs")
    states = [other.state_dict() for other in others]
    averaged = {
        k: (sum((s[k].float() for s in states), v.float()) / (len(states) + 1)).to(v.dtype)
        if v.is_floating_point() else v
        for k, v in model.state_dict().items()
    }
    model.load_state_dict(averaged)


def moving_average(run: Path) -> dict:
    """What a stage shipped from the run's moving average records: its decay and file."""
    decay = json.loads((run / "config.json").read_text()).get("ema_decay", 0.0)
    return {"decay": decay, "weights_sha256": file_sha256(run / EMA_WEIGHTS)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("run", type=Path)
    parser.add_argument("--scenes", type=int, default=8)
    parser.add_argument(
        "--continues",
        type=Path,
        default=None,
        help="default.json of the model this run started from (--init)",
    )
    parser.add_argument(
        "--blend",
        type=float,
        default=None,
        help="ship (1 - W) * the continued default + W * this run's weights",
    )
    parser.add_argument(
        "--average-with",
        type=Path,
        nargs="+",
        default=[],
        metavar="RUN",
        help="ship the mean of this run's weights and these runs' (with --blend, a share of it)",
    )
    parser.add_argument(
        "--ema",
        action="store_true",
        help=f"ship each run's moving average of its weights ({EMA_WEIGHTS}, written by "
        "`unitt train --ema-decay`) in place of its last weights",
    )
    args = parser.parse_args()
    if args.blend is not None and args.continues is None:
        parser.error("--blend needs --continues (the default whose weights are averaged in)")
    if args.blend is not None and not 0.0 < args.blend <= 1.0:
        parser.error(f"--blend must be in (0, 1] (the run's share), got {args.blend}")
    if args.average_with and args.continues is None:
        parser.error("--average-with needs --continues (the default the runs all continued)")
    runs = [args.run, *args.average_with]
    weights_name = EMA_WEIGHTS if args.ema else "checkpoint.pt"
    for run in runs:
        missing = [name for name in (weights_name, "log.jsonl", "config.json")
                   if not (run / name).is_file()]
        if missing:
            parser.error(f"{run}: no {', '.join(missing)} (give the folder that `unitt "
                         "train --out` wrote)")
    twice = named_twice(runs)
    if twice:
        parser.error(f"--average-with: {', '.join(twice)} given twice; name each run once")
    if args.continues is not None:
        try:
            previous, continued_weights, continued_log = continued_default(
                args.continues, blend=args.blend is not None)
        except ValueError as err:
            parser.error(str(err))
    models = {}
    for run in runs:
        try:
            models[run] = load_model(run / weights_name)
        except Exception as err:  # noqa: BLE001 - whatever the loader says is the message
            parser.error(f"{run / weights_name} does not load as a model: {err}")
    starts = {run: m.metadata.get("init_sha256") for run, m in models.items()}
    if args.continues is not None:
        problems = start_problems(starts, previous.get("sha256"))
        if problems:
            parser.error("; ".join(problems) + f": export with --continues {args.continues} "
                         "only runs that started from the weights it describes (`unitt train "
                         "--init` those weights)")
        note = unchecked_note(starts, str(args.continues))
        if note:
            print(note)
    model = models[args.run]
    summary = summarise_log(args.run)
    if args.ema:
        summary["moving_average"] = moving_average(args.run)
    if starts[args.run]:
        summary["init_sha256"] = starts[args.run]
    earlier, stage = [], 1
    if args.continues is not None:
        stage = len(previous.get("stages", [None])) + 1
        # lines without a stage come from the first run, logged before stages existed
        earlier = [json.dumps({"stage": 1, **json.loads(x)})
                   for x in continued_log.read_text().splitlines()]
        if args.average_with:
            try:
                average_weights(model, [models[r] for r in args.average_with])
            except ValueError as err:
                parser.error(str(err))
            summary["average_of"] = [
                {**summarise_log(r),
                 **({"moving_average": moving_average(r)} if args.ema
                    else {"weights_sha256": file_sha256(r / weights_name)}),
                 **({"init_sha256": starts[r]} if starts[r] else {})}
                for r in args.average_with]
        if args.blend is not None:
            try:
                blend_weights(model, load_model(continued_weights), args.blend)
            except ValueError as err:
                parser.error(str(err))
            # continued_default checked the file against the summary's hash, where it has one
            summary["blend"] = {"weight": args.blend,
                                "with_sha256": previous.get("sha256")
                                or file_sha256(continued_weights)}
        summary = chain_stages(previous, summary)
        stream = scene_stream(summary["stages"][-1])
        repeats = [i + 1 for i, st in enumerate(summary["stages"][:-1])
                   if scene_stream(st) == stream]
        if repeats:
            print(f"warning: stage {stage} trains on the same pair stream as stage(s) "
                  f"{repeats} (same seed, generator settings and textures): pass a new "
                  "--seed to `unitt train` for new scenes")
    log_lines = earlier + log_summary_lines(args.run, stage=stage)
    for k, run in enumerate(args.average_with, start=1):
        log_lines += log_summary_lines(run, stage=stage, averaged=k)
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
    licence = licence_with_credits(summary.get("stages") or [summary])
    summary["licence"] = licence
    recipe = "`unitt train --config model/recipes/default.json`"
    if "stages" in summary:
        recipe += f" then {len(summary['stages']) - 1} continued stage(s)"
    save_checkpoint(
        model,
        DEFAULT_CHECKPOINT,
        dtype=dtype,
        licence=licence,
        provenance=f"embedded default: {recipe}, {summary['steps']} steps, "
        f"{summary['pairs_seen']} synthetic pairs",
        training=json.dumps({k: v for k, v in summary.items() if k != "config"}),
    )
    summary["sha256"] = file_sha256(DEFAULT_CHECKPOINT)
    atomic_write_bytes(DEFAULT_CHECKPOINT.with_suffix(".json"),
                       (json.dumps(summary, indent=2) + "\n").encode())
    atomic_write_bytes(LOG_SUMMARY, ("\n".join(log_lines) + "\n").encode())
    print(
        f"held-out EPE fp32 weights {epe32:.3f}, fp16 weights {epe16:.3f} -> stored "
        f"{summary['stored_dtype']}; {DEFAULT_CHECKPOINT} "
        f"({DEFAULT_CHECKPOINT.stat().st_size / 1e6:.1f} MB, sha256 {summary['sha256'][:12]})"
    )


if __name__ == "__main__":
    main()
