"""Stateful predictor: images in, disparity and uncertainty arrays out.

The network stays tensor-in/tensor-out; this object owns colour conversion, validation,
resizing, ImageNet normalisation, tiling and stitching, device, precision and no-grad.
"""

from __future__ import annotations

import logging
import shutil
import time
from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F
from PIL import Image
from torch import Tensor

from .layers import emulated_precision
from .losses import bounded_log_scale, patchify, reconstruction_loss, unpatchify
from .masking import random_token_mask
from .network import UniTT
from .refine import RefineConfig, refine_disparity
from .tiling import stitch, tile_weights, tile_windows

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)
MAX_PIXELS = 40_000_000
# Default tiles per forward: about this many tokens per tile batch. On this 2-core CPU a
# batch of ~2k tokens (2 ViT-B tiles of 352x704, 7 tiny tiles of 192x384) was as fast per
# tile in bf16 as any batch tried: ~10% faster than batch 1 for ViT-B, ~35% for tiny;
# bigger batches leave the caches and were slower again (bench/inference.py prints batch 1
# beside this one).
TOKENS_PER_BATCH = 2048
_DTYPES = {"fp32": torch.float32, "bf16": torch.bfloat16, "fp16": torch.float16}
log = logging.getLogger(__name__)


@dataclass
class Prediction:
    disparity: np.ndarray  # (H, W) float32, px of the input images, x_right = x_left - d
    uncertainty: np.ndarray  # (H, W) float32, Laplacian scale in px
    elapsed_s: float
    refined: np.ndarray | None = None  # (H, W) bool, pixels refinement corrected (None: off)


@dataclass
class Reconstruction:
    masked_left: np.ndarray  # (H, W, 3) uint8, masked patches greyed out
    reconstruction: np.ndarray  # (H, W, 3) uint8, visible patches + reconstructed ones
    token_mask: np.ndarray  # (h, w) bool on the processed token grid, True = masked
    mse: float  # over masked patches, on per-patch normalised targets (the training loss)
    disparity: np.ndarray  # (H, W) float32 px, predicted from the masked left view
    uncertainty: np.ndarray  # (H, W) float32 px
    elapsed_s: float


def as_rgb(image: np.ndarray | Image.Image, name: str = "image") -> np.ndarray:
    """HxWx3 uint8 from a PIL image or a grey/RGB uint8 array; clear errors otherwise."""
    if isinstance(image, Image.Image):
        return np.asarray(image.convert("RGB"))
    arr = np.asarray(image)
    if arr.dtype != np.uint8:
        raise ValueError(f"{name} must be uint8 (0-255), got {arr.dtype}; convert it first")
    if arr.ndim == 2 or (arr.ndim == 3 and arr.shape[2] == 1):
        arr = np.repeat(arr.reshape(arr.shape[0], arr.shape[1], 1), 3, axis=2)
    if arr.ndim != 3 or arr.shape[2] != 3:
        raise ValueError(f"{name} must be an RGB (H, W, 3) or grey (H, W) array, "
                         f"got shape {arr.shape}")
    return arr


def resize(t: Tensor, size: tuple[int, int]) -> Tensor:
    """Bilinear resize of (B, C, H, W), antialiased when shrinking."""
    if tuple(t.shape[-2:]) == tuple(size):
        return t
    shrink = size[0] < t.shape[-2] or size[1] < t.shape[-1]
    return F.interpolate(t, size=size, mode="bilinear", align_corners=False, antialias=shrink)


class Predictor:
    """Runs a UniTT network on stereo pairs of any size.

    Args:
        model: the network (its config gives the tile size unless `tile_size` is set).
        device: "auto" (CUDA when available), "cpu", "cuda" or a torch.device.
        precision: "fp32", "bf16" or "fp16" autocast; the DPT output stays fp32.
        tile_overlap: overlap of neighbouring tiles, 0 to 0.9.
        max_side: downscale so the long side is at most this before inference (None: off).
        batch_size: tiles per forward pass (None: about TOKENS_PER_BATCH tokens' worth).
        compile: run unmasked tile batches through `torch.compile` with inductor's weight
            freezing (the casts to the autocast dtype, the oneDNN weight packing and the
            bias/GELU epilogues are folded in once). On this 2-core CPU in bf16 it made the
            default (tiny) model's 741x500 pair 10-20% faster (0.62 s against 0.76 s in one
            run of bench/inference.py, eager with its fused linears), but not ViT-B tiles
            (1.05-1.18 s against 0.94-1.02 s eager, before eager fused its linears): the
            fused elementwise work matters for small widths. The first batch of each tile
            size compiles (10-60 s), which needs a C++ compiler. Partial last batches are
            padded to the full batch so that one compiled graph serves every pair. The
            weights are frozen at that first call: build a new Predictor after changing them.
        refine: correct the network's disparity by edge-aware local matching at the input
            resolution (`model.refine`: a guided-filter search of +-8 px around it along
            semi-global paths, fusion with SGBM's full-range matches, edge snapping,
            occlusion and textureless filling; about 1 s per 741x500 pair on 2 cores).
            With the default model it cuts the error on warped real photographs by two
            thirds and Motorcycle's bad@2 by half (`bench/default_model.py`); the
            uncertainty stays the network's. Off by default: the output is then UniTT's
            own.
        refine_config: the refinement's band, windows, filters, paths, fusion, snapping,
            occlusion test and textureless filling.
        pad_rows: rows mirrored above and below the image before tiling (0: off, 16 is one
            patch). Epipolar rows stay rows, so the mirror is a valid stereo continuation,
            and the image's top and bottom rows no longer sit on a tile's edge, where the
            network has no context. With 16 rows the default model's EPE fell by 5% on
            held-out synthetic scenes (3.51 -> 3.34 px), but bad@2 rose on both real sets
            (warped photos 0.88 -> 0.98%, Motorcycle 22.98 -> 24.05%; `bench/default_model.py
            --pad-rows 16`), so it is off by default. Images smaller than a tile are
            upscaled to at least its width and its height less the padding. Columns are
            not padded: a mirror there reverses disparity.

    On CPU the constructor stores the model's conv weights channels-last (a layout change
    only; values, names and shapes stay): oneDNN then runs the DPT head and the patch
    embedding without reordering every activation, about 2x faster there in bf16 and up to
    1.2x in fp32 (the ViT-B head on a 352x704 tile). It sets no global torch flags.
    """

    def __init__(self, model: UniTT, device: str | torch.device = "auto",
                 precision: str = "fp32", tile_overlap: float = 0.7,
                 max_side: int | None = None, tile_size: tuple[int, int] | None = None,
                 batch_size: int | None = None, max_pixels: int = MAX_PIXELS,
                 compile: bool = False, refine: bool = False,
                 refine_config: RefineConfig | None = None, pad_rows: int = 0) -> None:
        if precision not in _DTYPES:
            raise ValueError(f"precision must be one of {list(_DTYPES)}, got {precision!r}")
        if device == "auto":
            device = "cuda" if torch.cuda.is_available() else "cpu"
        self.device = torch.device(device)
        slow = emulated_precision(self.device, precision)
        if slow:
            log.warning("Predictor precision %s: %s", precision, slow)
        self.model = model.eval().to(self.device)
        if self.device.type == "cpu":
            self.model.to(memory_format=torch.channels_last)
        self.precision = precision
        self.tile_overlap = _check_overlap(tile_overlap)
        self.max_side = max_side
        self.refine = refine
        self.refine_config = refine_config or RefineConfig()
        self.tile_size = tuple(tile_size or model.config.crop)
        self.max_pixels = max_pixels
        p = model.config.patch_size
        self.batch_size = (default_batch_size(self.tile_size, p) if batch_size is None
                           else batch_size)
        if self.batch_size < 1:
            raise ValueError(f"batch_size must be at least 1, got {batch_size}")
        self._mean = torch.tensor(IMAGENET_MEAN, device=self.device).view(1, 3, 1, 1)
        self._std = torch.tensor(IMAGENET_STD, device=self.device).view(1, 3, 1, 1)
        if any(s % (2 * p) for s in self.tile_size):
            raise ValueError(f"tile size {self.tile_size} must be a multiple of {2 * p}")
        self.pad_rows = pad_rows
        if not 0 <= self.pad_rows <= self.tile_size[0] // 4:
            raise ValueError(f"pad_rows must be 0 to a quarter of the tile height "
                             f"({self.tile_size[0] // 4}), got {pad_rows}")
        self.compiled = compile
        self._tiles = self.model
        if compile:
            if self.device.type == "cpu" and not any(map(shutil.which, ("c++", "g++", "clang++"))):
                raise ValueError("compile=True needs a C++ compiler on PATH (g++ or clang++) "
                                 "for inductor's CPU kernels: install one or leave compile off")
            self._tiles = compile_tiles(self.model)

    # ---------------------------------------------------------------- helpers
    def _autocast(self):
        dtype = _DTYPES[self.precision]
        return torch.autocast(self.device.type, dtype=dtype, enabled=dtype != torch.float32)

    def _to_tensors(self, left, right) -> tuple[Tensor, Tensor]:
        """Validated (1, 3, H, W) float tensors in [0, 1] on the device."""
        left, right = as_rgb(left, "left image"), as_rgb(right, "right image")
        if left.shape != right.shape:
            raise ValueError(f"left and right images differ in size: {left.shape[1]}x"
                             f"{left.shape[0]} vs {right.shape[1]}x{right.shape[0]}; "
                             "give a rectified pair of equal size")
        h, w = left.shape[:2]
        p = self.model.config.patch_size
        if min(h, w) < p:
            raise ValueError(f"images of {w}x{h} are smaller than one {p}x{p} patch; "
                             f"both sides must be at least {p} px")
        if h * w > self.max_pixels:
            raise ValueError(f"images of {w}x{h} = {h * w} pixels exceed the limit of "
                             f"{self.max_pixels}; downscale them first")
        pair = torch.from_numpy(np.stack((left, right))).to(self.device)
        pair = pair.permute(0, 3, 1, 2).float().div_(255)  # (2, 3, H, W)
        return pair[:1], pair[1:]

    def _normalise(self, t: Tensor) -> Tensor:
        return (t - self._mean) / self._std

    def _working_size(self, h: int, w: int, max_side: int | None) -> tuple[int, int]:
        """Size to run at: downscaled to max_side, then upscaled to at least one tile
        (less the rows padded above and below)."""
        scale = min(1.0, max_side / max(h, w)) if max_side else 1.0
        th, tw = self.tile_size
        th -= 2 * self.pad_rows
        scale = max(scale, th / h, tw / w)  # smaller than a tile: upscale
        return max(th, round(h * scale)), max(tw, round(w * scale))

    # ---------------------------------------------------------------- inference
    @torch.no_grad()  # not inference_mode: under it autocast re-casts the weights every batch
    def predict(self, left, right, *, tile_overlap: float | None = None,
                max_side: int | None = None, mask_ratio: float = 0.0,
                seed: int = 0, refine: bool | None = None) -> Prediction:
        """Disparity and uncertainty of a rectified pair (HxWx3 uint8 arrays or PIL images).

        mask_ratio > 0 masks that share of left tokens in every tile (seeded by `seed`),
        as in training, to show how the outputs respond. refine=None takes the
        Predictor's setting.
        """
        start = time.perf_counter()
        overlap = _check_overlap(self.tile_overlap if tile_overlap is None else tile_overlap)
        refine = self.refine if refine is None else refine
        left, right = as_rgb(left, "left image"), as_rgb(right, "right image")  # once
        left_t, right_t = self._to_tensors(left, right)
        h, w = left_t.shape[-2:]
        size = self._working_size(h, w, max_side or self.max_side)
        left_t, right_t = (self._normalise(resize(t, size)) for t in (left_t, right_t))
        pad = self.pad_rows
        if pad:
            left_t, right_t = (F.pad(t, (0, 0, pad, pad), mode="reflect")
                               for t in (left_t, right_t))
        padded = (size[0] + 2 * pad, size[1])
        windows = tile_windows(*padded, self.tile_size, overlap)
        generator = torch.Generator().manual_seed(seed)
        disparity, log_scale = [], []
        th, tw = self.tile_size
        with self._autocast():  # one region for all tiles: weights are cast once per call
            for i in range(0, len(windows), self.batch_size):
                batch = windows[i:i + self.batch_size]
                lt = torch.cat([left_t[..., y:y + th, x:x + tw] for y, x in batch])
                rt = torch.cat([right_t[..., y:y + th, x:x + tw] for y, x in batch])
                if mask_ratio > 0:  # eager: the masked path is not worth a compiled graph
                    mask = random_token_mask(len(batch), self.model.num_tokens(th, tw),
                                             mask_ratio, generator, self.device)
                    out = self.model(lt, rt, mask)
                else:
                    out = self._run_tiles(lt, rt)
                disparity.append(out.disparity[:len(batch)].float())
                log_scale.append(bounded_log_scale(out.confidence[:len(batch)].float()))
        disparity_t, log_scale_t = torch.cat(disparity), torch.cat(log_scale)
        fields = torch.stack((disparity_t, log_scale_t.exp()), dim=1)  # (T, 2, th, tw)
        fused = stitch(fields, tile_weights(log_scale_t), windows, padded)
        pred = self._finish(fused[:, pad:pad + size[0]], (h, w), start)
        if refine:
            pred.disparity, pred.refined = refine_disparity(
                left, right, pred.disparity, self.refine_config, uncertainty=pred.uncertainty)
            pred.elapsed_s = time.perf_counter() - start
        return pred

    def _run_tiles(self, left: Tensor, right: Tensor):
        """One unmasked forward; compiled batches are padded to the full batch size."""
        short = self.batch_size - len(left)
        if self.compiled and short > 0:
            left, right = (torch.cat((t, t[-1:].expand(short, -1, -1, -1))) for t in (left, right))
        return self._tiles(left, right)

    def _finish(self, fields: Tensor, shape: tuple[int, int], start: float) -> Prediction:
        """Back to the input size; px values scale with the x resize ratio."""
        scale_x = shape[1] / fields.shape[-1]
        fields = resize(fields[None], shape)[0] * scale_x
        disparity, uncertainty = fields.cpu().numpy().astype(np.float32)
        return Prediction(disparity, uncertainty, time.perf_counter() - start)

    @torch.inference_mode()
    def reconstruct(self, left, right, *, mask_ratio: float = 0.5, seed: int = 0,
                    max_side: int = 768) -> Reconstruction:
        """Mask `mask_ratio` of the left tokens and show what the network makes of them.

        Runs one untiled pass at a size near the input (long side <= max_side, both sides
        multiples of 32). Reconstructed patches are shown with the true patch mean and
        variance (the network predicts normalised patches, as in MAE).
        """
        start = time.perf_counter()
        left_t, right_t = self._to_tensors(left, right)
        h, w = left_t.shape[-2:]
        p = self.model.config.patch_size
        scale = min(1.0, max_side / max(h, w))
        size = tuple(max(2 * p, round(s * scale / (2 * p)) * 2 * p) for s in (h, w))
        left_n, right_n = (self._normalise(resize(t, size)) for t in (left_t, right_t))
        grid = (size[0] // p, size[1] // p)
        generator = torch.Generator().manual_seed(seed)
        mask = random_token_mask(1, grid[0] * grid[1], mask_ratio, generator, self.device)
        with self._autocast():
            out = self.model(left_n, right_n, mask)
        fields = torch.stack((out.disparity.float(),
                              bounded_log_scale(out.confidence.float()).exp()), dim=1)[0]
        pred = self._finish(fields, (h, w), start)
        if out.reconstruction is None:  # mask_ratio too small to mask a single token
            recon_img, mse = left_n, 0.0
        else:
            recon = out.reconstruction.float()
            mse = float(reconstruction_loss(recon, left_n, mask, p))
            recon_img = self._recon_image(recon, left_n, mask, p)
        keep = (~mask).view(1, 1, *grid).float()
        keep = F.interpolate(keep, scale_factor=p, mode="nearest")
        grey = torch.zeros_like(left_n)  # ImageNet-normalised 0 = the mean colour
        return Reconstruction(
            masked_left=self._to_uint8(left_n * keep + grey * (1 - keep), (h, w)),
            reconstruction=self._to_uint8(recon_img, (h, w)),
            token_mask=mask.view(*grid).cpu().numpy(),
            mse=mse, disparity=pred.disparity, uncertainty=pred.uncertainty,
            elapsed_s=time.perf_counter() - start)

    def _recon_image(self, recon: Tensor, left_n: Tensor, mask: Tensor, p: int) -> Tensor:
        """Normalised-patch predictions -> image; visible patches are the input's."""
        target = patchify(left_n, p)  # (1, N, p*p*3)
        mean = target.mean(dim=-1, keepdim=True)
        std = (target.var(dim=-1, keepdim=True) + 1e-6).sqrt()
        patches = torch.where(mask[..., None], recon * std + mean, target)
        return unpatchify(patches, p, (left_n.shape[-2] // p, left_n.shape[-1] // p))

    def _to_uint8(self, normalised: Tensor, shape: tuple[int, int]) -> np.ndarray:
        img = resize(normalised * self._std + self._mean, shape)[0].clamp(0, 1)
        return (img.permute(1, 2, 0) * 255).round().byte().cpu().numpy()


def compile_tiles(model: torch.nn.Module) -> torch.nn.Module:
    """`model` under torch.compile for inference: one graph per input shape (dynamic=False)
    and inductor's weight freezing (weights become constants; call under no_grad)."""
    return torch.compile(model, dynamic=False, options={"freezing": True})


def default_batch_size(tile_size: tuple[int, int], patch_size: int) -> int:
    """Tiles per forward that hold about TOKENS_PER_BATCH tokens (at least one tile)."""
    tokens = (tile_size[0] // patch_size) * (tile_size[1] // patch_size)
    return max(1, TOKENS_PER_BATCH // tokens)


def _check_overlap(overlap: float) -> float:
    if not 0.0 <= overlap <= 0.9:
        raise ValueError(f"tile_overlap must be between 0 and 0.9, got {overlap}")
    return float(overlap)


__all__ = ["Predictor", "Prediction", "Reconstruction", "as_rgb", "default_batch_size"]
