"""Inference speed of the presets on this machine's CPU, against its own matmul peak.

For each preset: GFLOP per 352x704 tile (torch.utils.flop_counter, CPU flash attention
included), seconds per tile in fp32 and bf16, the share of this machine's matmul peak
(the better of square 2048 and 4096 GEMMs, measured in the same run), seconds per 741x500
pair (Middlebury "Motorcycle" from scikit-image where installed) through the Predictor
(overlap 0.7, tiles of the preset's crop, plus 352x704 tiles for the small presets), the
bf16-fp32 disparity difference and the peak resident memory. Ends with one verdict line
per target.

    python bench/inference.py                       # every preset except `large`
    python bench/inference.py --presets base --repeats 5 --threads 2
    python bench/inference.py --presets all         # `large` too (several minutes)

Times are the minimum over --repeats runs (median in brackets): the machine may be shared,
and the minimum is the least disturbed run. Tiles run as the Predictor runs them (no_grad,
conv weights channels-last, bf16 autocast), once one at a time (the latency of a lone tile)
and once in the Predictor's batch of tiles (about 2k tokens per forward: 2 tiles of 352x704;
s/tile = s per batch / tiles). The targets are judged on the Predictor's batch, the way a
pair is processed. "bf16 cold" is a tile in a fresh autocast region, so it includes casting
the conv weights to bf16, which autocast does once per Predictor call (the transformer's
linears keep their bf16 copies across calls, model.layers.Linear). Networks are randomly
initialised unless --checkpoint is given.

The header names the malloc in use. The Docker image preloads jemalloc, which kept a ViT-B
bf16 tile about 6% faster here than glibc's malloc; to time it that way:
    LD_PRELOAD=/usr/lib/x86_64-linux-gnu/libjemalloc.so.2 \
    MALLOC_CONF=background_thread:false,dirty_decay_ms:-1,muzzy_decay_ms:-1,oversize_threshold:0 \
    python bench/inference.py --presets base

--compile adds "bf16 compiled": the batched tiles and the pair through the Predictor's
compile=True path (torch.compile with inductor weight freezing, model.predictor.
compile_tiles); the first call of each shape compiles (printed as "compile s") and is not
timed. With it the bf16 peak target is judged on the faster of the two, the other beside.
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import statistics
import sys
import time
from collections.abc import Callable
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from torch.utils.flop_counter import FlopCounterMode, sdpa_flop_count

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from model import PRESETS, Predictor, build_model, load_model  # noqa: E402
from model.data.evalsets import real_pairs_with_gt  # noqa: E402
from model.layers import FLOP_FORMULAS, emulated_precision  # noqa: E402
from model.predictor import compile_tiles, default_batch_size  # noqa: E402
from model.tiling import tile_windows  # noqa: E402

BASE_TILE = (352, 704)
PAIR_SIZE = (500, 741)  # (H, W) of the reference pair
PAIR_OVERLAP = 0.7
# Square GEMM sizes of the peak. On this CPU bf16 runs ~35% faster at 2048 than at 4096
# (the 4096 operands leave the caches), so the peak is the better of the two.
PEAK_SIZES = (2048, 4096)
# The same ViT-B/Base tile and pair in the original CroCo code, on this machine (the issue).
CROCO_REFERENCE = {"tile_fp32": 5.0, "tile_bf16": 1.8, "pair_fp32": 31.0, "gflop": 871}
TARGETS = {"fp32_peak": 0.70, "bf16_peak": 0.45, "bf16_px": 0.05, "small_pair_s": 1.0}
SLOW_PRESETS = ("large",)


@dataclass
class Timing:
    """Seconds of `repeats` runs."""

    runs: list[float]

    @property
    def best(self) -> float:
        return min(self.runs)

    def __str__(self) -> str:
        return f"{self.best:.3f} ({statistics.median(self.runs):.3f})"


@dataclass
class TileResult:
    preset: str
    size: tuple[int, int]
    batch: int  # tiles per forward; times are per tile
    gflop: float  # per tile
    fp32: Timing
    bf16: Timing
    bf16_cold: Timing
    peak: dict[str, float]  # matmul GFLOP/s right before and after the timings, the better
    bf16_compiled: Timing | None = None  # compile_tiles, bf16 (with --compile)
    compile_s: float = 0.0  # its first call

    def share(self, precision: str, peak: float | None = None) -> float:
        """Achieved GFLOP/s over the matmul peak (the adjacent one unless `peak` is given)."""
        return self.gflop / getattr(self, precision).best / (peak or self.peak[precision])


@dataclass
class PairResult:
    preset: str
    tile: tuple[int, int]
    tiles: int
    batch_size: int
    fp32: Timing
    bf16: Timing
    bf16_error_px: float  # mean |d_bf16 - d_fp32|
    mean_disparity_px: float  # mean |d_fp32|, for scale
    peak_mib: dict[str, float] = field(default_factory=dict)
    bf16_compiled: Timing | None = None  # Predictor(compile=True), bf16 (with --compile)
    compiled_error_px: float = float("nan")  # mean |d_compiled - d_fp32|


def timed(fn: Callable[[], object], repeats: int) -> Timing:
    return interleaved([fn], repeats)[0]


def interleaved(fns: list[Callable[[], object]], repeats: int) -> list[Timing]:
    """Timings of several functions run in turn, so that they share the host's load."""
    runs: list[list[float]] = [[] for _ in fns]
    for _ in range(repeats):
        for fn, out in zip(fns, runs, strict=True):
            start = time.perf_counter()
            fn()
            out.append(time.perf_counter() - start)
    return [Timing(r) for r in runs]


# ------------------------------------------------------------------ machine peak
def matmul_peak(dtype: torch.dtype, repeats: int, sizes: tuple[int, ...] = PEAK_SIZES
                ) -> tuple[float, Timing]:
    """Best GFLOP/s of n x n by n x n matmuls over `sizes` (one warm-up each), with the
    timings of the size that gave it."""
    best: tuple[float, Timing] = (0.0, Timing([]))
    for n in sizes:
        a, b = torch.randn(n, n).to(dtype), torch.randn(n, n).to(dtype)
        a @ b
        timing = timed(lambda a=a, b=b: a @ b, max(repeats, 3) * (max(sizes) // n) ** 2)
        best = max(best, (2 * n**3 / timing.best / 1e9, timing), key=lambda r: r[0])
    return best


# ------------------------------------------------------------------ resident memory
def reset_peak_rss() -> bool:
    """Reset the kernel's resident-set high-water mark (Linux); False where unsupported."""
    try:
        Path("/proc/self/clear_refs").write_text("5")
        return True
    except OSError:
        return False


def allocator() -> str:
    """jemalloc, tcmalloc or mimalloc when one is loaded (LD_PRELOAD), else the C library's."""
    maps = Path("/proc/self/maps")
    text = maps.read_text() if maps.exists() else ""
    return next((name for name in ("jemalloc", "tcmalloc", "mimalloc") if f"lib{name}" in text),
                "the C library's")


def peak_rss_mib() -> float:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmHWM:"):
            return int(line.split()[1]) / 1024
    import resource

    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


# ------------------------------------------------------------------ per tile
def _cpu_flash_flop(query_shape, key_shape, value_shape, *args, out_shape=None, **kwargs) -> int:
    return sdpa_flop_count(query_shape, key_shape, value_shape)


def tile_gflop(model: torch.nn.Module, size: tuple[int, int]) -> float:
    """GFLOP of one forward on a (1, 3, H, W) pair; counts the CPU flash-attention kernel."""
    # torch's table covers the CUDA attention kernels only; the CPU one has the same formula.
    # FLOP_FORMULAS: the fused linear of model.layers.Linear, counted as F.linear.
    mapping = {torch.ops.aten._scaled_dot_product_flash_attention_for_cpu: _cpu_flash_flop,
               **FLOP_FORMULAS}
    counter = FlopCounterMode(display=False, custom_mapping=mapping)
    left, right = torch.randn(1, 3, *size), torch.randn(1, 3, *size)
    with torch.no_grad(), counter:
        model(left, right)
    return counter.get_total_flops() / 1e9


def time_tile(model: torch.nn.Module, size: tuple[int, int], repeats: int,
              batch: int = 1, compile: bool = False) -> TileResult:
    """Per-tile timings of forwards of `batch` tiles, each bracketed by peak GEMMs (the
    machine may be shared, so the share of the peak compares with the peak of the same
    minutes). compile adds bf16 through compile_tiles."""
    left, right = torch.randn(batch, 3, *size), torch.randn(batch, 3, *size)

    def forward() -> None:
        model(left, right)

    peak = {}
    with torch.no_grad():
        forward()  # warm-up: oneDNN primitives, RoPE tables
        before = matmul_peak(torch.float32, repeats)[0]
        fp32 = timed(forward, repeats)
        peak["fp32"] = max(before, matmul_peak(torch.float32, repeats)[0])
        compile_s = 0.0
        with torch.autocast("cpu", dtype=torch.bfloat16):
            forward()  # warm-up, and the weights' bf16 copies for this region
            if compile:
                graph = compile_tiles(model)
                start = time.perf_counter()
                graph(left, right)
                compile_s = time.perf_counter() - start
            before = matmul_peak(torch.bfloat16, repeats)[0]
            # eager and compiled in turn: on a shared host they then see the same load
            runs = [forward] + ([lambda: graph(left, right)] if compile else [])
            bf16, *compiled = interleaved(runs, repeats)
            peak["bf16"] = max(before, matmul_peak(torch.bfloat16, repeats)[0])

        def cold() -> None:
            with torch.autocast("cpu", dtype=torch.bfloat16):
                forward()

        bf16_cold = timed(cold, repeats)
    fp32, bf16, bf16_cold, *compiled = [Timing([t / batch for t in timing.runs])
                                        for timing in (fp32, bf16, bf16_cold, *compiled)]
    return TileResult(model.config.name, size, batch, tile_gflop(model, size), fp32, bf16,
                      bf16_cold, peak, compiled[0] if compiled else None, compile_s)


# ------------------------------------------------------------------ per pair
def synthetic_pair(size: tuple[int, int], shift: int = 12) -> tuple[np.ndarray, np.ndarray]:
    """A textured left view and its right view shifted by `shift` px (x_right = x_left - d)."""
    h, w = size
    rng = np.random.default_rng(0)
    coarse = rng.integers(0, 256, (h // 8 + 2, (w + shift) // 8 + 2, 3), dtype=np.uint8)
    texture = np.kron(coarse, np.ones((8, 8, 1), dtype=np.uint8))[:h, :w + shift]
    noise = rng.integers(0, 32, texture.shape, dtype=np.uint8)
    image = np.clip(texture.astype(np.int16) + noise - 16, 0, 255).astype(np.uint8)
    return image[:, shift:].copy(), image[:, :-shift].copy()


def reference_pair() -> tuple[np.ndarray, np.ndarray, str]:
    """Middlebury "Motorcycle" (741x500, shipped by scikit-image) or a synthetic stand-in."""
    real = [p for p in real_pairs_with_gt() if p.left.shape[:2] == PAIR_SIZE]
    if real:
        return real[0].left, real[0].right, real[0].name
    return (*synthetic_pair(PAIR_SIZE), "synthetic texture shifted by 12 px")


def time_pair(model: torch.nn.Module, pair: tuple[np.ndarray, np.ndarray], repeats: int,
              batch_size: int | None, tile: tuple[int, int] | None = None,
              compile: bool = False) -> PairResult:
    """Predictor.predict on the pair, fp32 then bf16 (then bf16 compiled); tile None = the
    preset's crop."""
    left, right = pair
    results, timings, peaks = {}, {}, {}
    runs = [("fp32", False), ("bf16", False)] + [("bf16", True)] * compile
    for precision, compiled in runs:
        options = {} if batch_size is None else {"batch_size": batch_size}
        predictor = Predictor(model, device="cpu", precision=precision, tile_size=tile,
                              tile_overlap=PAIR_OVERLAP, compile=compiled, **options)
        predictor.predict(left, right)  # warm-up (and the compile)
        reset_peak_rss()
        key = precision + "_compiled" * compiled
        timings[key] = timed(lambda p=predictor, k=key: results.__setitem__(
            k, p.predict(left, right)), repeats)
        peaks[key] = peak_rss_mib()
    tile = predictor.tile_size
    d32 = results["fp32"].disparity
    error = {k: float(np.abs(r.disparity - d32).mean()) for k, r in results.items()}
    return PairResult(model.config.name, tile, len(tile_windows(*PAIR_SIZE, tile, PAIR_OVERLAP)),
                      predictor.batch_size, timings["fp32"], timings["bf16"], error["bf16"],
                      float(np.abs(d32).mean()), peaks, timings.get("bf16_compiled"),
                      error.get("bf16_compiled", float("nan")))


# ------------------------------------------------------------------ report
def _size(s: tuple[int, int]) -> str:
    return f"{s[0]}x{s[1]}"


def print_tiles(tiles: list[TileResult]) -> None:
    print("\nPer tile (batch = tiles per forward, 1 and the Predictor's; s = min (median) of "
          "the repeats, per tile; %peak = achieved GFLOP/s over the matmul peak measured right "
          "before and after, shown in the last column)")
    compiled = any(t.bf16_compiled for t in tiles)
    head = (f"{'preset':15s} {'tile HxW':>9s} {'batch':>5s} {'GFLOP':>7s} | {'fp32 s':>15s} "
            f"{'GFLOP/s':>7s} "
            f"{'%peak':>6s} | {'bf16 s':>15s} {'GFLOP/s':>7s} {'%peak':>6s} | "
            f"{'bf16 cold s':>15s} | {'peak fp32/bf16':>14s}")
    if compiled:
        head += f" | {'bf16 compiled s':>15s} {'%peak':>6s} {'compile s':>9s}"
    print(head + "\n" + "-" * len(head))
    for t in tiles:
        peaks = f"{t.peak['fp32']:.0f} / {t.peak['bf16']:.0f}"
        row = (f"{t.preset:15s} {_size(t.size):>9s} {t.batch:5d} {t.gflop:7.1f} | "
               f"{str(t.fp32):>15s} "
               f"{t.gflop / t.fp32.best:7.0f} {100 * t.share('fp32'):5.1f}% | {str(t.bf16):>15s} "
               f"{t.gflop / t.bf16.best:7.0f} {100 * t.share('bf16'):5.1f}% | "
               f"{str(t.bf16_cold):>15s} | {peaks:>14s}")
        if t.bf16_compiled is not None:
            share = t.share("bf16_compiled", t.peak["bf16"])
            row += f" | {str(t.bf16_compiled):>15s} {100 * share:5.1f}% {t.compile_s:9.0f}"
        print(row)


def print_pairs(pairs: list[PairResult]) -> None:
    print(f"\nPer {PAIR_SIZE[1]}x{PAIR_SIZE[0]} pair (Predictor.predict, overlap {PAIR_OVERLAP}, "
          "tiles of the preset's crop; peak = resident set high-water mark during the runs, "
          "weights included)")
    compiled = any(p.bf16_compiled for p in pairs)
    head = (f"{'preset':15s} {'tile HxW':>9s} {'tiles':>5s} {'batch':>5s} | {'fp32 s':>15s} "
            f"{'s/tile':>6s} | {'bf16 s':>15s} {'s/tile':>6s} | {'|bf16-fp32| px':>14s} "
            f"{'mean |d| px':>11s} | {'peak MiB fp32/bf16':>18s}")
    if compiled:
        head += f" | {'bf16 compiled s':>15s} {'|diff| px':>9s}"
    print(head + "\n" + "-" * len(head))
    for p in pairs:
        peaks = f"{p.peak_mib['fp32']:.0f} / {p.peak_mib['bf16']:.0f}"
        row = (f"{p.preset:15s} {_size(p.tile):>9s} {p.tiles:5d} {p.batch_size:5d} | "
               f"{str(p.fp32):>15s} {p.fp32.best / p.tiles:6.3f} | {str(p.bf16):>15s} "
               f"{p.bf16.best / p.tiles:6.3f} | {p.bf16_error_px:14.5f} "
               f"{p.mean_disparity_px:11.3f} | {peaks:>18s}")
        if p.bf16_compiled is not None:
            row += f" | {str(p.bf16_compiled):>15s} {p.compiled_error_px:9.5f}"
        print(row)


def verdicts(tiles: list[TileResult], pairs: list[PairResult], best_peak: dict[str, float],
             trained: tuple[str, ...] = ()) -> list[str]:
    """One line per target; `trained` names the presets that run real (not random) weights.

    The peak targets are judged on the base tile in the Predictor's batch (its largest
    batch); the lone tile's share is printed beside it."""
    def line(ok: bool, text: str) -> str:
        return f"[{'met' if ok else 'NOT met'}] {text}"

    out = []
    rows = [t for t in tiles if t.preset == "base" and t.size == BASE_TILE]
    base = max(rows, key=lambda t: t.batch, default=None)
    lone = min(rows, key=lambda t: t.batch, default=None)
    if base is None:
        out.append("[not measured] base targets: run with --presets including base")
    else:
        for precision in ("fp32", "bf16"):
            # The verdict divides by the best peak of the whole run (the conservative
            # denominator on a shared host); the peak of the same minutes is shown beside it.
            target, best = TARGETS[f"{precision}_peak"], best_peak[precision]
            kind = precision  # bf16: the faster of eager and compiled, when both ran
            if (precision == "bf16" and base.bf16_compiled is not None
                    and base.bf16_compiled.best < base.bf16.best):
                kind = "bf16_compiled"
            timing = getattr(base, kind)
            share = base.share(kind, best)
            adjacent = base.share(kind, base.peak[precision])
            how = " with Predictor(compile=True)" if kind == "bf16_compiled" else ""
            extra = ""
            if precision == "bf16":
                extra = f", {base.bf16_cold.best:.2f} s cold"
                if kind == "bf16_compiled":
                    extra = (f"; eager {base.bf16.best:.2f} s/tile = "
                             f"{base.share('bf16', best):.1%}")
                elif base.bf16_compiled is not None:
                    extra += (f"; compiled {base.bf16_compiled.best:.2f} s/tile = "
                              f"{base.share('bf16_compiled', best):.1%}")
            out.append(line(share >= target,
                            f"base {precision} >= {target:.0%} of the {precision} matmul "
                            f"peak{how}: {share:.1%} ({base.gflop / timing.best:.0f} of the "
                            f"run's best {best:.0f} GFLOP/s; {adjacent:.1%} of the "
                            f"{base.peak[precision]:.0f} measured beside it; "
                            f"{timing.best:.2f} s/tile in batches of {base.batch}{extra}; "
                            f"a lone eager tile {getattr(lone, precision).best:.2f} s = "
                            f"{lone.share(precision, best):.1%}; "
                            f"CroCo {CROCO_REFERENCE['tile_' + precision]} s)"))
    for p in pairs:
        if (p.preset != "base" and p.preset not in trained) or p.tile != PRESETS[p.preset].crop:
            continue
        note = "" if p.preset in trained else " (random weights: a weak check, see --checkpoint)"
        errors = [("bf16", p.bf16_error_px)]
        if p.bf16_compiled is not None:
            errors.append(("bf16 compiled", p.compiled_error_px))
        for what, error in errors:
            out.append(line(error <= TARGETS["bf16_px"],
                            f"{p.preset} {what} disparity within {TARGETS['bf16_px']} px mean "
                            f"of fp32: {error:.4f} px on the {PAIR_SIZE[1]}x{PAIR_SIZE[0]} "
                            f"pair, mean |d| {p.mean_disparity_px:.2f} px{note}"))
    base_pair = next((p for p in pairs if p.preset == "base"), None)
    if base_pair is not None:
        out.append(f"[info] base {PAIR_SIZE[1]}x{PAIR_SIZE[0]} pair: fp32 "
                   f"{base_pair.fp32.best:.1f} s (CroCo {CROCO_REFERENCE['pair_fp32']} s), "
                   f"bf16 {base_pair.bf16.best:.1f} s")
    for p in pairs:
        if p.preset in ("tiny", "small") and p.tile == PRESETS[p.preset].crop:
            fast = [name for name, t in (("fp32", p.fp32), ("bf16", p.bf16))
                    if t.best < TARGETS["small_pair_s"]]
            out.append(line(bool(fast),
                            f"{p.preset} {PAIR_SIZE[1]}x{PAIR_SIZE[0]} pair under "
                            f"{TARGETS['small_pair_s']:.0f} s ({' and '.join(fast) or 'neither'} "
                            f"precision): fp32 {p.fp32.best:.2f} s, bf16 {p.bf16.best:.2f} s, "
                            f"{p.tiles} tiles of {_size(p.tile)}"))
    return out


# ------------------------------------------------------------------ main
def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--presets", default=",".join(p for p in PRESETS if p not in SLOW_PRESETS),
                        help="comma-separated preset names, or 'all' (default: all but large)")
    parser.add_argument("--repeats", type=int, default=3, help="timed runs per measurement")
    parser.add_argument("--threads", type=int, default=None,
                        help="torch intra-op threads (default: torch's choice)")
    parser.add_argument("--batch-size", type=int, default=None,
                        help="tiles per forward, for the batched tiles and the pair "
                             "(default: the Predictor's)")
    parser.add_argument("--checkpoint", default=None,
                        help="weights for the preset they belong to (else random init)")
    parser.add_argument("--no-pairs", action="store_true", help="skip the 741x500 pairs")
    parser.add_argument("--compile", action="store_true",
                        help="also time bf16 through Predictor(compile=True) (torch.compile "
                             "with weight freezing; about a minute of compiling per shape)")
    return parser.parse_args(argv)


@dataclass
class PresetResult:
    tiles: list[TileResult]
    pairs: list[PairResult]


def measure_preset(name: str, args: argparse.Namespace) -> PresetResult:
    """Everything about one preset; runs in its own process so its peak memory is its own."""
    if args.threads:
        torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    model = build_model(name)
    if args.checkpoint:
        loaded = load_model(args.checkpoint)
        if loaded.config.name == name:
            model = loaded
    predictor = Predictor(model, device="cpu")  # the Predictor's layout (channels-last)
    sizes = [BASE_TILE] if model.config.crop == BASE_TILE else [model.config.crop, BASE_TILE]
    tiles, pairs = [], []
    for size in sizes:
        batch = args.batch_size or default_batch_size(size, model.config.patch_size)
        for b in sorted({1, batch}):
            tiles.append(time_tile(predictor.model, size, args.repeats, b,
                                   compile=args.compile and b == batch))
        print(f"  {name} {_size(size)} tile done", file=sys.stderr, flush=True)
    if not args.no_pairs:
        pair = reference_pair()
        for tile in sizes:  # the preset's own tiles first, then 352x704 tiles
            pairs.append(time_pair(predictor.model, pair[:2], args.repeats, args.batch_size,
                                   tile, args.compile))
            print(f"  {name} pair ({_size(tile)} tiles) done", file=sys.stderr, flush=True)
    return PresetResult(tiles, pairs)


def main(argv: list[str] | None = None) -> None:
    args = parse_args(argv)
    names = list(PRESETS) if args.presets == "all" else [p.strip() for p in args.presets.split(",")]
    unknown = [n for n in names if n not in PRESETS]
    if unknown:
        raise SystemExit(f"unknown presets {unknown}; known: {', '.join(PRESETS)}")
    emulated = emulated_precision("cpu", "bf16")
    if emulated:
        raise SystemExit(f"bench/inference.py times bf16 against this CPU's bf16 peak, but "
                         f"{emulated}. `python bench/default_model.py` times the default "
                         "model's pair in fp32.")
    if args.threads:
        torch.set_num_threads(args.threads)
    trained = (load_model(args.checkpoint).config.name,) if args.checkpoint else ()

    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads, CPU capability "
          f"{torch.backends.cpu.get_cpu_capability()}, repeats {args.repeats}, "
          f"malloc {allocator()}")
    peak32, t32 = matmul_peak(torch.float32, args.repeats)
    peak16, t16 = matmul_peak(torch.bfloat16, args.repeats)
    print(f"matmul peak at start (best of {PEAK_SIZES} squares): fp32 {peak32:.0f} "
          f"GFLOP/s, bf16 {peak16:.0f} GFLOP/s (s per GEMM, min (median): fp32 {t32}, bf16 {t16})")
    print(f"pair: {reference_pair()[2]}")
    skipped = [p for p in PRESETS if p not in names]
    if skipped:
        print(f"skipped presets: {', '.join(skipped)} (pass --presets all or name them; "
              "`large` takes several minutes)")

    tiles, pairs = [], []
    for name in names:  # a fresh process per preset, one after the other
        with ProcessPoolExecutor(max_workers=1, mp_context=mp.get_context("spawn")) as pool:
            result = pool.submit(measure_preset, name, args).result()
        tiles += result.tiles
        pairs += result.pairs
    best_peak = {"fp32": max([peak32] + [t.peak["fp32"] for t in tiles]),
                 "bf16": max([peak16] + [t.peak["bf16"] for t in tiles])}
    print(f"best matmul peak of the run: fp32 {best_peak['fp32']:.0f} GFLOP/s, bf16 "
          f"{best_peak['bf16']:.0f} GFLOP/s")

    print_tiles(tiles)
    if pairs:
        print_pairs(pairs)
    print()
    for text in verdicts(tiles, pairs, best_peak, trained):
        print(text)


if __name__ == "__main__":
    main()
