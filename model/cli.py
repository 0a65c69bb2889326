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
        raise argparse.ArgumentTypeError(f"crop must look like HxW, e.g. 192x384, got {text!r}")
    return h, w


def write_array_file(path: str | Path, values: np.ndarray, colorize: Callable) -> None:
    """.npy / .pfm: raw float32; .png: a colour preview. Written atomically."""
    from .data.io import atomic_write_bytes, write_pfm

    path = Path(path)
    suffix = path.suffix.lower()
    if suffix == ".npy":
        buf = io.BytesIO()
        np.save(buf, values.astype(np.float32))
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
                          max_side=args.max_side)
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


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="unitt", description="UniTT-Stereo: unified "
                                     "transformer stereo matching")
    sub = parser.add_subparsers(dest="command", required=True)
    for add in (_add_predict, _add_import, _add_serve, *_EXTRA_PARSERS):
        add(sub)
    return parser


_EXTRA_PARSERS: list[Callable[[argparse._SubParsersAction], None]] = []


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return args.handler(args)
    except (ValueError, FileNotFoundError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
