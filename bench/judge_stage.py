"""Judge a trained stage against the shipped default, by the model card's rule.

A stage continues the shipped default (`--init model/weights/default.safetensors`) and can
ship alone or averaged with it (`bench/export_default.py RUN --continues
model/weights/default.json --blend W`). This script judges each candidate as the file that
would ship: for each --blend W, (1 - W) * the default + W * the run, and with --alone the
run's own weights (or the mean of --average-with), each stored in fp16 as the export stores
it (an fp32 file of the same weights can print another figure). Each runs on the tuning
sets of `bench/tune_refine.py` (never the benchmark's) for every --texture-dir, and is
compared with the shipped default figure by figure, as printed (EPE to 0.001 px, shares to
0.01 points):

    a candidate passes when no set's network EPE, refined EPE (the shipped refinement
    settings) or network bad@8 is higher than the default's.

A gain elsewhere does not buy a loss anywhere, and the decision is made here, before the
benchmark (`bench/default_model.py`) runs on anything. Each rise a verdict names also says
how large it is before rounding (a default just under a rounding boundary turns a rise of
0.0001 px into one of 0.001); the rule itself reads the printed figures. The synthetic set
does not depend on the texture folder, so it runs with the first folder only.

    python bench/judge_stage.py runs/NEW [--blend 0.1 0.2 0.3] [--alone]
                                [--average-with RUN [RUN ...]]
                                [--texture-dir DIR [DIR ...]] [--sets NAME ...]
                                [--ema] [--draw D] [--pairs N] [--cache-dir DIR]

--average-with puts in the run's place the mean of its weights and those runs' (each
floating-point tensor, `export_default.average_weights`): for runs that started from the
same weights, on new streams of one scene mixture or of several. The blends and --alone
then judge that average; the validation still draws the first run's scenes. Every run must
have started from the shipped default: one whose checkpoint records the sha256 of another
`--init` is refused, and one that records none (trained before runs recorded it) is named
as not checked.

Prints each candidate's validation on the run's own held-out scenes (the trainer's figures,
in fp32, with the run's texture folder as it is now; the run's log has them for the stage
alone, in its training precision), then, for each folder, a markdown table in the model
card's form (each cell: network EPE / bad@2 / bad@8, refined EPE / refined bad@2), then
each candidate's verdict. The validation is reported, not ruled on: its scenes are of the
kind the run trained on, not the tuning sets.
--ema judges the moving average of the weights that a run trained with `unitt train
--ema-decay` wrote (model-ema.safetensors) in the run's place; --alone then judges the run's
last weights as well, so the two can be compared.
--draw and --pairs pick the tuning sets' scenes as `tune_refine.py` does: the default
(draw 0, 8 pairs) is the fixed draw that chose every shipped file up to stage 56, so the
shipped file's figures there are selected low; a judgment on a draw no earlier one read
compares the candidates and the shipped file without that selection.
--cache-dir keeps every candidate's predictions (`tune_refine.py --cache`), so that a rerun
with other weights only runs the new ones.
"""

from __future__ import annotations

import argparse
import copy
import dataclasses
import json
import tempfile
from pathlib import Path

import torch
from export_default import (  # bench/ is on sys.path when run as a script
    average_weights,
    blend_weights,
    named_twice,
    start_problems,
    unchecked_note,
)
from tune_refine import (
    TEXTURES,
    draw_problem,
    pooled,
    predictions,
    sets_digest,
    tuning_sets,
)

from model import UniTT, load_model
from model.checkpoint import DEFAULT_CHECKPOINT, PROJECT_LICENCE, file_sha256, save_checkpoint
from model.data.batches import BatchPlan
from model.refine import RefineConfig
from model.train import EMA_WEIGHTS, TrainConfig, make_batches, validate

SET_LABELS = {"synthetic": "synthetic", "cluttered": "cluttered", "sharp": "sharp",
              "textures": "texture crops"}
# (figure, how the verdict names it): the figures that may not rise
RULE = (("epe", "network EPE"), ("refined_epe", "refined EPE"), ("bad8", "network bad@8"))

Figures = dict[str, dict[str, float]]  # set name -> figure -> value, rounded as printed
EXACT = "_exact"  # suffix of a figure's unrounded value (figures() keeps both)


def shipped_file(model: UniTT, out: Path, what: str) -> Path:
    """`model` stored in fp16 at `out`, as `export_default.py` ships weights."""
    return save_checkpoint(model, out, provenance=f"judge_stage: {what}",
                           licence=PROJECT_LICENCE, dtype=torch.float16)


def blend_file(run: UniTT, default: UniTT, weight: float, out: Path) -> Path:
    """The fp16 file that `export_default.py --blend weight` would ship, written to `out`
    (`run` itself is left as it is)."""
    model = copy.deepcopy(run)
    blend_weights(model, default, weight)
    return shipped_file(model, out, f"blend {weight:g}")


def figures(sets: dict, checkpoint: Path, cache: Path | None) -> Figures:
    """Pooled network and refined figures of `checkpoint` on every set, rounded as printed,
    with the rule's figures unrounded beside them (key + EXACT)."""
    preds = predictions(sets, str(checkpoint), "fp32", cache)
    out = {}
    for name, pairs in sets.items():
        net = pooled(pairs, preds[name], None).aggregate("pixel")
        ref = pooled(pairs, preds[name], RefineConfig()).aggregate("pixel")
        values = {"epe": net["epe"], "bad2": net["bad2"], "bad8": net["bad8"],
                  "refined_epe": ref["epe"], "refined_bad2": ref["bad2"]}
        out[name] = {key: round(value, 3 if key.endswith("epe") else 2)
                     for key, value in values.items()}
        out[name].update((key + EXACT, float(values[key])) for key, _ in RULE)
    return out


def validation(run: Path, checkpoints: dict[str, Path]) -> dict[str, dict[str, float]] | str:
    """Each checkpoint's EPE and bad@1/2/3 on the held-out scenes of the run's own
    config.json (the trainer's `validate`, in fp32), or why there are none to run."""
    try:
        cfg = TrainConfig.from_dict(json.loads((run / "config.json").read_text()))
    except (OSError, ValueError, TypeError) as err:
        return f"{run / 'config.json'} does not give a training config ({err})"
    if cfg.dataset != "synthetic":
        return f"the run trained on {cfg.dataset!r}, which has no held-out synthetic scenes"
    cfg = dataclasses.replace(cfg, precision="fp32")
    device = torch.device("cpu")
    try:
        batches = make_batches(cfg, BatchPlan(cfg.batch_size, cfg.seed), device)
    except (OSError, ValueError) as err:
        return f"the run's scenes cannot be drawn here ({err})"
    return {label: validate(load_model(path).eval(), batches, cfg, device)
            for label, path in checkpoints.items()}


def violations(default: Figures, candidate: Figures) -> list[str]:
    """Each figure of the rule that `candidate` raises above `default`, compared as printed,
    as 'set: what a -> b', with the rise before rounding where both hold it ('(+d
    unrounded)')."""
    found = []
    for name, base in default.items():
        for key, what in RULE:
            ours = candidate[name]
            if ours[key] > base[key]:
                rise = f"{base[key]:g} -> {ours[key]:g}"
                if key + EXACT in base and key + EXACT in ours:
                    rise += f" (+{ours[key + EXACT] - base[key + EXACT]:.5f} unrounded)"
                found.append(f"{name}: {what} {rise}")
    return found


def table(columns: dict[str, Figures]) -> str:
    """The model card's table: a row per set, a column per candidate."""
    names = next(iter(columns.values())).keys()
    lines = ["| set | " + " | ".join(columns) + " |", "|---|" + "---|" * len(columns)]
    for name in names:
        cells = [f"{f[name]['epe']:.3f} / {f[name]['bad2']:.2f} / {f[name]['bad8']:.2f}, "
                 f"{f[name]['refined_epe']:.3f} / {f[name]['refined_bad2']:.2f}"
                 for f in columns.values()]
        lines.append(f"| {SET_LABELS.get(name, name)} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def run_weights(run: Path, ema: bool = False) -> Path | None:
    """The weights a run folder holds: the checkpoint first, as the export reads it (a
    finished run's model.safetensors is the same weights), or None. ema: the moving average
    of the weights a finished run trained with --ema-decay wrote instead."""
    names = (EMA_WEIGHTS,) if ema else ("checkpoint.pt", "model.safetensors")
    return next((run / f for f in names if (run / f).is_file()), None)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("run", type=Path, help="the stage's run folder (unitt train --out)")
    parser.add_argument("--blend", type=float, nargs="*", default=[0.1, 0.2, 0.3],
                        help="the run's shares to judge (default: 0.1 0.2 0.3)")
    parser.add_argument("--alone", action="store_true", help="judge the run's weights too")
    parser.add_argument("--ema", action="store_true",
                        help=f"judge each run's moving average ({EMA_WEIGHTS}, from --ema-decay)"
                        " in place of its last weights; with --alone, the last weights too")
    parser.add_argument("--average-with", type=Path, nargs="+", default=[], metavar="RUN",
                        help="judge the mean of the run's weights and these runs' instead")
    parser.add_argument("--texture-dir", type=Path, nargs="+", default=[TEXTURES],
                        help="texture folders of the cluttered, sharp and texture sets")
    parser.add_argument("--sets", nargs="*", default=None, help="default: all four")
    parser.add_argument("--draw", type=int, default=0,
                        help="which draw of the tuning sets' scenes (tune_refine.py --draw; "
                        "default 0: the fixed sets)")
    parser.add_argument("--pairs", type=int, default=8,
                        help="scenes in each generated tuning set (default 8)")
    parser.add_argument("--cache-dir", type=Path, default=None)
    args = parser.parse_args()
    problem = draw_problem(args.draw, args.pairs)
    if problem:
        parser.error(problem)
    bad = [w for w in args.blend if not 0.0 < w <= 1.0]
    if bad:
        parser.error(f"--blend weights must be in (0, 1] (the run's share), got {bad}")
    if not args.blend and not args.alone:
        parser.error("nothing to judge: give --blend weights or --alone")
    runs = [args.run, *args.average_with]
    twice = named_twice(runs)
    if twice:
        parser.error(f"--average-with: {', '.join(twice)} given twice; name each run once")
    default_model = load_model(DEFAULT_CHECKPOINT)
    loaded = []
    for run in runs:
        weights = run_weights(run, args.ema)
        if weights is None and args.ema:
            parser.error(f"{run} holds no {EMA_WEIGHTS}: --ema judges the moving average "
                         "that a finished run trained with `unitt train --ema-decay` writes")
        if weights is None:
            parser.error(f"{run} holds no checkpoint.pt or model.safetensors: give the "
                         "folder that `unitt train --out` wrote")
        try:
            model = load_model(weights)
        except Exception as err:  # noqa: BLE001 - whatever the loader says is the message
            parser.error(f"{weights} does not load as a model: {err}")
        if model.config != default_model.config:
            parser.error(f"{weights} is a {model.config.name!r} model, not the shipped "
                         "default's preset: a stage to judge continues the default (--init)")
        loaded.append((weights, model))
    starts = {run: model.metadata.get("init_sha256")
              for run, (_, model) in zip(runs, loaded, strict=True)}
    problems = start_problems(starts, default_model.metadata["sha256"])
    if problems:
        parser.error("; ".join(problems) + ": a stage to judge continues the shipped default "
                     f"(`unitt train --init {DEFAULT_CHECKPOINT}`)")
    note = unchecked_note(starts, "the shipped default")
    if note:
        print(note, flush=True)
    run_model, others = loaded[0][1], loaded[1:]
    if args.cache_dir is not None:
        args.cache_dir.mkdir(parents=True, exist_ok=True)

    folder_sets = []
    for i, folder in enumerate(args.texture_dir):
        try:
            sets = tuning_sets(folder, args.draw, args.pairs)
        except ValueError as err:
            parser.error(f"--texture-dir: {err}")
        wanted = set(args.sets or sets)
        if wanted - set(sets):
            parser.error(f"--sets: unknown {sorted(wanted - set(sets))}; choose from "
                         f"{sorted(sets)}")
        if i:
            wanted.discard("synthetic")  # the same pairs whatever the folder
        folder_sets.append((folder, {k: v for k, v in sets.items() if k in wanted}))

    print(f"tuning sets: draw {args.draw}, {args.pairs} pairs in each generated set",
          flush=True)
    with tempfile.TemporaryDirectory() as tmp:
        alone = "moving average alone" if args.ema else "stage alone"
        if others:
            average_weights(run_model, [model for _, model in others])
            names = ", ".join(str(run) for run in runs)
            alone = f"average of {len(runs)} runs"
            print(f"judging the average of {names}", flush=True)
        candidates = {f"blend {w:g} (fp16)": blend_file(run_model, default_model, w,
                                                        Path(tmp) / f"blend{i}.safetensors")
                      for i, w in enumerate(args.blend)}
        if args.alone:
            own = shipped_file(run_model, Path(tmp) / "alone.safetensors", alone)
            candidates = {f"{alone} (fp16)": own, **candidates}
            if args.ema and not others:
                last = shipped_file(load_model(run_weights(args.run)),
                                    Path(tmp) / "last.safetensors", "last weights alone")
                candidates = {"last weights alone (fp16)": last, **candidates}
        checkpoints = {"shipped default (fp16)": DEFAULT_CHECKPOINT, **candidates}
        verdicts: dict[str, list[str]] = {label: [] for label in candidates}
        held_out = validation(args.run, checkpoints)
        if isinstance(held_out, str):
            print(f"validation skipped: {held_out}", flush=True)
        else:
            print("validation on the run's held-out scenes (fp32, EPE / bad@2):", flush=True)
            for label, m in held_out.items():
                print(f"  {label}: {m['epe']:.2f} / {m['bad2']:.2f}", flush=True)
        for folder, sets in folder_sets:
            if not sets:
                continue
            columns, pairs_key = {}, sets_digest(sets)[:16]
            for label, path in checkpoints.items():
                cache = None if args.cache_dir is None else args.cache_dir / (
                    f"{file_sha256(path)[:16]}-{pairs_key}.npz")
                columns[label] = figures(sets, path, cache)
            default = columns["shipped default (fp16)"]
            for label in candidates:
                verdicts[label] += [f"[{folder}] {v}" for v in violations(default,
                                                                          columns[label])]
            print(f"\ntextures {folder}:\n{table(columns)}", flush=True)
    print()
    for label, found in verdicts.items():
        print(f"{label}: " + ("passes" if not found else "fails: " + "; ".join(found)))


if __name__ == "__main__":
    main()
