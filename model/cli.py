"""The `unitt` command line: predict, import-croco, train, eval, analyze, serve."""

from __future__ import annotations

import argparse
import io
import sys
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np

Handler = Callable[[argparse.Namespace], int]
_SUBCOMMANDS: dict[str, Handler] = {}


def _crop(text: str) -> tuple[int, int]:
    try:
        h, w = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"crop must look like HxW, e.g. 192x384, got {text!r}") from None
    return h, w


def _json_scenes(text: str) -> dict | list:
    import json

    try:
        value = json.loads(text)
    except ValueError:
        value = None
    if not isinstance(value, dict | list):
        raise argparse.ArgumentTypeError(
            f'give a JSON object, e.g. \'{{"min_layers": 6}}\', or a list of them to mix, '
            f"got {text!r}")
    return value


def write_array_file(path: str | Path, values: np.ndarray, colorize: Callable) -> None:
    """.npy / .pfm: raw float32; .png: a colour preview. Written atomically."""
    from .data.io import atomic_write_bytes, write_pfm

    path = Path(path)
    suffix = path.suffix.lower()
    if suffix == ".npy":
        buf = io.BytesIO()
        np.save(buf, values.astype(np.float32), allow_pickle=False)
        atomic_write_bytes(path, buf.getvalue())
    elif suffix == ".pfm":
        write_pfm(path, values.astype(np.float32))
    elif suffix == ".png":
        from PIL import Image

        buf = io.BytesIO()
        Image.fromarray(colorize(values)).save(buf, format="PNG")
        atomic_write_bytes(path, buf.getvalue())
    else:
        raise ValueError(f"output {path} must end in .npy, .pfm (raw float32) or .png (preview)")


def cmd_predict(args: argparse.Namespace) -> int:
    from . import Predictor, load_model
    from .data.io import read_image
    from .visualize import colorize_disparity, colorize_uncertainty

    for out in (args.output, args.uncertainty):
        if out is not None and Path(out).suffix.lower() not in (".npy", ".pfm", ".png"):
            raise ValueError(f"output {out} must end in .npy, .pfm or .png")
    predictor = Predictor(load_model(args.checkpoint), device=args.device,
                          precision=args.precision, tile_overlap=args.tile_overlap,
                          max_side=args.max_side, compile=args.compile, refine=args.refine)
    result = predictor.predict(read_image(args.left), read_image(args.right))
    write_array_file(args.output, result.disparity, colorize_disparity)
    if args.uncertainty:
        write_array_file(args.uncertainty, result.uncertainty, colorize_uncertainty)
    d = result.disparity
    print(f"disparity {d.shape[1]}x{d.shape[0]}: min {d.min():.2f} max {d.max():.2f} "
          f"mean {d.mean():.2f} px in {result.elapsed_s:.2f} s -> {args.output}")
    return 0


def cmd_import_croco(args: argparse.Namespace) -> int:
    from .checkpoint import import_croco, save_checkpoint

    model = import_croco(args.input, trust_pickle=args.trust_pickle)
    meta = model.metadata
    save_checkpoint(model, args.output, provenance=meta["provenance"], licence=meta["licence"],
                    freshly_initialised=meta["freshly_initialised"])
    print(f"{args.input} -> {args.output}: preset {meta['preset']}, hooks {meta['hooks']}, "
          f"{meta['params'] / 1e6:.1f}M parameters; freshly initialised: "
          f"{meta['freshly_initialised'] or 'none'}. Licence: {meta['licence']}")
    return 0


def cmd_serve(args: argparse.Namespace) -> int:
    from app.main import serve

    serve(host=args.host, port=args.port, checkpoint=args.checkpoint)
    return 0


def _add_predict(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("predict", help="disparity (and uncertainty) of one rectified pair")
    p.add_argument("left")
    p.add_argument("right")
    p.add_argument("-o", "--output", required=True, help=".npy/.pfm raw float32 or .png preview")
    p.add_argument("--uncertainty", help="also write the uncertainty (.npy/.pfm/.png)")
    p.add_argument("--checkpoint", help="default: the embedded model")
    p.add_argument("--device", default="auto")
    p.add_argument("--precision", default="fp32", choices=["fp32", "bf16", "fp16"])
    p.add_argument("--tile-overlap", type=float, default=0.7)
    p.add_argument("--max-side", type=int, default=None)
    p.add_argument("--refine", action="store_true",
                   help="refine the disparity by edge-aware local matching (model.refine)")
    p.add_argument("--compile", action="store_true",
                   help="torch.compile the tiles (faster bf16 after a compile of up to a "
                        "minute; worth it for many pairs, needs a C++ compiler)")
    p.set_defaults(handler=cmd_predict)


def _add_import(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("import-croco", help="convert a CroCo v2 / CroCo-Stereo .pth once")
    p.add_argument("input")
    p.add_argument("-o", "--output", required=True, help="OUT.safetensors")
    p.add_argument("--trust-pickle", action="store_true",
                   help="UNSAFE: allow files with pickled objects (upstream training files); "
                        "only for files you trust, it can run arbitrary code")
    p.set_defaults(handler=cmd_import_croco)


def _add_serve(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("serve", help="HTTP API + Gradio UI on one port")
    p.add_argument("--host", default=None)
    p.add_argument("--port", type=int, default=None)
    p.add_argument("--checkpoint", default=None)
    p.set_defaults(handler=cmd_serve)


def _load_config_file(path: str) -> dict:
    import json
    import tomllib

    text = Path(path).read_text()
    try:
        return tomllib.loads(text) if path.endswith(".toml") else json.loads(text)
    except (ValueError, tomllib.TOMLDecodeError) as exc:
        raise ValueError(f"cannot parse training config {path}: {exc}") from exc


_TRAIN_FLAGS = ("preset", "init", "dataset", "data_root", "texture_dir", "scenes", "steps",
                "batch_size", "grad_accum", "crop", "lr", "warmup_steps", "ema_decay", "precision",
                "mask_mean", "mask_std", "mask_min", "mask_max", "disparity", "reconstruction",
                "consistency", "gate_threshold", "seed", "device", "val_every", "ckpt_every",
                "log_every", "threads", "out")


def cmd_train(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    from .train import EMA_WEIGHTS, TrainConfig, train

    values = _load_config_file(args.config) if args.config else {}
    values.update({k: getattr(args, k) for k in _TRAIN_FLAGS if getattr(args, k) is not None})
    cfg = TrainConfig.from_dict(values)
    bar = tqdm(total=cfg.steps, desc="train", unit="step", disable=None)

    def on_progress(record: dict) -> None:
        bar.n = record["step"]
        bar.set_postfix(loss=f"{record['loss']:.3f}", epe=f"{record.get('epe', 0):.2f}",
                        pairs_s=f"{record['pairs_per_s']:.1f}", refresh=False)
        bar.refresh()

    try:
        final = train(cfg, on_progress, resume=args.resume)
    finally:
        bar.close()
    print(f"done: {final} (load it with load_model or --checkpoint)")
    if cfg.ema_decay:
        print(f"      {final.with_name(EMA_WEIGHTS)}: the moving average of its weights")
    return 0


def _add_train(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("train", help="UniTT training (masked reconstruction + disparity)")
    p.add_argument("--config", help="JSON or TOML file of TrainConfig fields; flags override it")
    p.add_argument("--out", help="run folder: log.jsonl, checkpoint.pt, model.safetensors")
    p.add_argument("--resume", action="store_true", help="continue from OUT/checkpoint.pt")
    p.add_argument("--preset")
    p.add_argument("--init", help="start from a CroCo v2 .pth or one of our checkpoints")
    p.add_argument("--dataset", help="synthetic (default) or a layout: sceneflow, kitti2012, "
                   "kitti2015, eth3d, middlebury, folder")
    p.add_argument("--data-root", dest="data_root")
    p.add_argument("--texture-dir", dest="texture_dir", help="images for synthetic textures")
    p.add_argument("--scenes", type=_json_scenes,
                   help='synthetic generator settings as JSON, e.g. \'{"min_layers": 6}\' '
                   "(model.data.synthetic.SyntheticConfig), or a list of them: sample i "
                   "comes from entry i mod the list's length")
    p.add_argument("--steps", type=int)
    p.add_argument("--batch-size", dest="batch_size", type=int)
    p.add_argument("--grad-accum", dest="grad_accum", type=int)
    p.add_argument("--crop", type=_crop, help="HxW, multiples of 32 (default: the preset's)")
    p.add_argument("--lr", type=float)
    p.add_argument("--warmup-steps", dest="warmup_steps", type=int)
    p.add_argument("--ema-decay", dest="ema_decay", type=float,
                   help="also keep a moving average of the weights, written to "
                   "OUT/model-ema.safetensors (e.g. 0.999: about the last 1000 steps)")
    p.add_argument("--precision", choices=["fp32", "bf16", "fp16"])
    p.add_argument("--mask-mean", dest="mask_mean", type=float)
    p.add_argument("--mask-std", dest="mask_std", type=float)
    p.add_argument("--mask-min", dest="mask_min", type=float)
    p.add_argument("--mask-max", dest="mask_max", type=float)
    for term in ("disparity", "reconstruction", "consistency"):
        p.add_argument(f"--{term}", dest=term, action=argparse.BooleanOptionalAction,
                       default=None, help=f"switch the {term} loss on/off")
    p.add_argument("--gate-threshold", dest="gate_threshold", type=float,
                   help="drop the disparity loss while tanh(L_recon) > this (paper 0.4)")
    p.add_argument("--seed", type=int)
    p.add_argument("--device")
    p.add_argument("--val-every", dest="val_every", type=int)
    p.add_argument("--ckpt-every", dest="ckpt_every", type=int)
    p.add_argument("--log-every", dest="log_every", type=int)
    p.add_argument("--threads", type=int)
    p.set_defaults(handler=cmd_train)


def cmd_eval(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    from . import Predictor, load_model
    from .baselines import sgbm
    from .data.datasets import open_dataset
    from .evaluate import evaluate_method, markdown_table, write_reports

    dataset = open_dataset(args.dataset, args.root)
    model = load_model(args.checkpoint)
    predictor = Predictor(model, device=args.device, precision=args.precision,
                          tile_overlap=args.tile_overlap, max_side=args.max_side,
                          refine=args.refine)

    def bar(items):
        return tqdm(items, total=len(dataset), desc=args.dataset, unit="pair", disable=None)

    def samples():  # read lazily, once per method
        return (dataset[i] for i in range(len(dataset)))

    def unitt(left, right):
        return predictor.predict(left, right).disparity

    def classical(left, right):
        return sgbm(left, right, args.sgbm_max_disparity)

    name = f"unitt ({model.config.name})" + (" +refine" if args.refine else "")
    results = [evaluate_method(name, unitt, samples(), bar)]
    if args.baseline == "sgbm":
        results.append(evaluate_method("sgbm", classical, samples(), bar))
    header = (f"`unitt eval --dataset {args.dataset}` on {len(dataset)} pairs from {args.root}; "
              f"checkpoint {model.metadata.get('path') or model.metadata['provenance']}")
    print(markdown_table(results, "pixel"))
    print()
    print(markdown_table(results, "image"))
    write_reports(results, args.json, args.markdown, header)
    return 0


def cmd_analyze(args: argparse.Namespace) -> int:
    from .analysis_report import run_analysis

    run_analysis(args.kind, args.checkpoint or [None], args.output, left=args.left,
                 right=args.right, dataset=args.dataset, root=args.root, limit=args.limit)
    return 0


def _add_eval(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("eval", help="benchmark metrics over a dataset layout")
    p.add_argument("--dataset", required=True,
                   help="sceneflow, kitti2012, kitti2015, eth3d, middlebury, folder")
    p.add_argument("--root", required=True)
    p.add_argument("--checkpoint", default=None)
    p.add_argument("--json", help="write per-image rows and aggregates here")
    p.add_argument("--markdown", help="write the tables here")
    p.add_argument("--baseline", choices=["sgbm"], help="add OpenCV SGBM as a reference row")
    p.add_argument("--refine", action="store_true",
                   help="refine the disparity by edge-aware local matching (model.refine)")
    p.add_argument("--sgbm-max-disparity", type=float, default=256.0)
    p.add_argument("--max-side", type=int, default=None)
    p.add_argument("--tile-overlap", type=float, default=0.7)
    p.add_argument("--device", default="auto")
    p.add_argument("--precision", default="fp32", choices=["fp32", "bf16", "fp16"])
    p.set_defaults(handler=cmd_eval)


def _add_analyze(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("analyze", help="attention distance / Fourier analyses (plots + JSON)")
    p.add_argument("kind", choices=["attention-distance", "fourier"])
    p.add_argument("--left")
    p.add_argument("--right")
    p.add_argument("--dataset")
    p.add_argument("--root")
    p.add_argument("--limit", type=int, default=8, help="pairs taken from --dataset")
    p.add_argument("--checkpoint", action="append",
                   help="repeat to compare models on one plot (default: the embedded model)")
    p.add_argument("-o", "--output", required=True, help="folder for the PNG plot and JSON")
    p.set_defaults(handler=cmd_analyze)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="unitt", description="UniTT-Stereo: unified "
                                     "transformer stereo matching")
    sub = parser.add_subparsers(dest="command", required=True)
    for add in (_add_predict, _add_import, _add_train, _add_eval, _add_analyze, _add_serve):
        add(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return args.handler(args)
    except (ValueError, FileNotFoundError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt as exc:
        print(f"interrupted{': ' + str(exc) if str(exc) else ''}", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
