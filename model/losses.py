"""UniTT-Stereo training losses (reference.md section 3), as pure functions of tensors.

- Disparity: Laplacian negative log-likelihood with a bounded log-scale.
- Reconstruction: MSE of the masked left patches against per-patch normalised targets.
- Feature consistency: L1 between left encoder tokens and right tokens warped to the
  left with the ground-truth disparity (the paper's formulation, x-only bilinear warp).
- :func:`unitt_loss` combines them with the reconstruction gate.

Units: disparity in pixels (positive, x_right = x_left - d) unless a name says "tokens"
(pixels / patch size). Invalid ground truth is +inf; it is always ignored.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import torch
from torch import Tensor

from .metrics import disparity_metrics

NORM_EPS = 1e-6  # per-patch target normalisation: (t - mean) / sqrt(var + eps)


def _zero_like_graph(*tensors: Tensor) -> Tensor:
    """A scalar 0 connected to ``tensors``, so backward() and DDP still see them."""
    return sum((t.sum() * 0.0 for t in tensors), start=torch.zeros((), device=tensors[0].device))


def _usable(gt: Tensor, valid: Tensor | None) -> Tensor:
    """``valid`` restricted to finite ground truth (inf marks missing GT)."""
    finite = torch.isfinite(gt)
    return finite if valid is None else finite & valid.bool()


# --- disparity -----------------------------------------------------------------------


def bounded_log_scale(confidence: Tensor, a: float = 3.0, b: float = 3.0) -> Tensor:
    """Log of the Laplacian scale, c' = 2a (sigmoid(c / b) - 0.5), in (-a, a)."""
    return 2.0 * a * (torch.sigmoid(confidence / b) - 0.5)


def uncertainty_from_confidence(confidence: Tensor, a: float = 3.0, b: float = 3.0) -> Tensor:
    """Laplacian scale s = exp(c') in pixels, from the raw confidence logit c."""
    return torch.exp(bounded_log_scale(confidence, a, b))


def laplacian_nll(
    disparity: Tensor,
    confidence: Tensor,
    gt: Tensor,
    valid: Tensor | None,
    a: float = 3.0,
    b: float = 3.0,
) -> Tensor:
    """Mean over valid pixels of |gt - d| / exp(c') + c'.

    Args:
        disparity: (B, H, W) predicted disparity, px.
        confidence: (B, H, W) raw confidence logit c.
        gt: (B, H, W) ground-truth disparity, px; +inf where unknown.
        valid: (B, H, W) bool, or None (= finite GT).
    Returns: scalar; a graph-connected 0 when no pixel is valid.
    """
    if not disparity.shape == confidence.shape == gt.shape:
        raise ValueError(
            f"disparity {tuple(disparity.shape)}, confidence {tuple(confidence.shape)} "
            f"and gt {tuple(gt.shape)} must have the same (B, H, W) shape")
    keep = _usable(gt, valid)
    if not bool(keep.any()):
        return _zero_like_graph(disparity, confidence)
    # Index before subtracting: inf GT never enters the graph, so no NaN gradients.
    log_scale = bounded_log_scale(confidence[keep], a, b)
    error = (gt[keep] - disparity[keep]).abs()
    return (error / torch.exp(log_scale) + log_scale).mean()


# --- reconstruction ------------------------------------------------------------------


def patchify(images: Tensor, p: int) -> Tensor:
    """(B, C, H, W) -> (B, N, p*p*C), tokens row-major, values (row, column, channel)."""
    b, c, height, width = images.shape
    if height % p or width % p:
        raise ValueError(f"image size {height}x{width} is not a multiple of patch size {p}")
    h, w = height // p, width // p
    x = images.reshape(b, c, h, p, w, p)
    x = x.permute(0, 2, 4, 3, 5, 1)  # (B, h, w, p_row, p_col, C)
    return x.reshape(b, h * w, p * p * c)


def unpatchify(patches: Tensor, p: int, grid: tuple[int, int]) -> Tensor:
    """Inverse of :func:`patchify`: (B, N, p*p*C) on a (h, w) token grid -> (B, C, H, W)."""
    b, n, dim = patches.shape
    h, w = grid
    if n != h * w or dim % (p * p):
        raise ValueError(f"patches {tuple(patches.shape)} do not fit grid {grid}, patch {p}")
    c = dim // (p * p)
    x = patches.reshape(b, h, w, p, p, c)
    x = x.permute(0, 5, 1, 3, 2, 4)  # (B, C, h, p_row, w, p_col)
    return x.reshape(b, c, h * p, w * p)


def normalised_patch_targets(images: Tensor, p: int) -> Tensor:
    """Per-patch normalised pixels (B, N, p*p*3) of ImageNet-normalised images.

    Each patch is standardised over its p*p*3 values with the unbiased variance:
    (t - mean) / sqrt(var + 1e-6).
    """
    t = patchify(images, p)
    mean = t.mean(dim=-1, keepdim=True)
    var = t.var(dim=-1, unbiased=True, keepdim=True)
    return (t - mean) / torch.sqrt(var + NORM_EPS)


def reconstruction_loss(pred: Tensor, left: Tensor, mask: Tensor, p: int) -> Tensor:
    """MSE (mean over the p*p*3 values) averaged over masked patches only.

    Args:
        pred: (B, N, p*p*3) predicted (normalised) patches for every token.
        left: (B, 3, H, W) ImageNet-normalised left image.
        mask: (B, N) bool, True = masked (the tokens to reconstruct).
    Returns: scalar; a graph-connected 0 when no token is masked.
    """
    target = normalised_patch_targets(left, p).detach()
    if pred.shape != target.shape or mask.shape != target.shape[:2]:
        raise ValueError(f"pred {tuple(pred.shape)} and mask {tuple(mask.shape)} do not match "
                         f"the patchified left image {tuple(target.shape)}")
    mask = mask.bool()
    if not bool(mask.any()):
        return _zero_like_graph(pred)
    return ((pred[mask] - target[mask]) ** 2).mean()


# --- feature consistency -------------------------------------------------------------


def token_disparity(gt: Tensor, valid: Tensor | None, p: int) -> tuple[Tensor, Tensor]:
    """Ground truth on the token grid.

    Args:
        gt: (B, H, W) disparity in px, +inf where unknown.
        valid: (B, H, W) bool, or None (= finite GT).
    Returns:
        disp_tokens (B, h, w): mean of the valid GT in each patch, in token units (px / p);
        0 where invalid. valid_tokens (B, h, w) bool: the patch has a valid pixel.
    """
    b, height, width = gt.shape
    if height % p or width % p:
        raise ValueError(f"GT size {height}x{width} is not a multiple of patch size {p}")
    keep = _usable(gt, valid)
    h, w = height // p, width // p
    total = torch.where(keep, gt, torch.zeros_like(gt)).reshape(b, h, p, w, p).sum(dim=(2, 4))
    count = keep.reshape(b, h, p, w, p).sum(dim=(2, 4))
    disp_tokens = total / count.clamp(min=1).to(gt.dtype) / p
    return disp_tokens, count > 0


def warp_right_to_left(right_feats: Tensor, disp_tokens: Tensor) -> tuple[Tensor, Tensor]:
    """Sample right features at x - d along each row (linear interpolation in x only).

    Args:
        right_feats: (B, C, h, w) right-view token features.
        disp_tokens: (B, h, w) disparity of the LEFT tokens, in token units.
    Returns:
        warped (B, C, h, w), zero where the sample falls outside; inside (B, h, w) bool,
        True where x - d lies in [0, w - 1].
    """
    b, c, h, w = right_feats.shape
    if disp_tokens.shape != (b, h, w):
        raise ValueError(f"disp_tokens {tuple(disp_tokens.shape)} must be {(b, h, w)}")
    columns = torch.arange(w, device=right_feats.device, dtype=right_feats.dtype)
    x = columns.view(1, 1, w) - disp_tokens.to(right_feats.dtype)  # (B, h, w)
    inside = torch.isfinite(x) & (x >= 0) & (x <= w - 1)
    x = torch.where(inside, x, torch.zeros_like(x))  # any in-range value; zeroed below
    x0 = x.floor()
    frac = (x - x0).unsqueeze(1)  # (B, 1, h, w)
    i0 = x0.long().clamp(0, w - 1)
    i1 = (i0 + 1).clamp(max=w - 1)  # at x = w - 1, frac is 0: i1 unused
    f0 = right_feats.gather(3, i0.unsqueeze(1).expand(b, c, h, w))
    f1 = right_feats.gather(3, i1.unsqueeze(1).expand(b, c, h, w))
    warped = (1.0 - frac) * f0 + frac * f1
    return warped * inside.unsqueeze(1).to(warped.dtype), inside


def consistency_loss(
    left_feats: Tensor,
    right_feats: Tensor,
    gt: Tensor,
    valid: Tensor | None,
    mask: Tensor | None,
    grid: tuple[int, int],
    p: int,
) -> Tensor:
    """L1 (mean over channels) between left tokens and GT-warped right tokens.

    Averaged over tokens that are visible (not masked), have valid GT and land inside
    the right image. Gradients reach both views' features.

    Args:
        left_feats, right_feats: (B, N, C) encoder outputs on the full (h, w) grid.
        gt: (B, H, W) GT disparity in px (+inf unknown); valid: (B, H, W) bool or None.
        mask: (B, N) bool, True = masked, or None (all visible).
    Returns: scalar; a graph-connected 0 when no token qualifies.
    """
    b, n, c = left_feats.shape
    h, w = grid
    if right_feats.shape != left_feats.shape or n != h * w:
        raise ValueError(f"features {tuple(left_feats.shape)} / {tuple(right_feats.shape)} "
                         f"do not fit grid {grid}")
    disp_tokens, keep = token_disparity(gt, valid, p)
    if disp_tokens.shape != (b, h, w):
        raise ValueError(f"GT token grid {tuple(disp_tokens.shape[1:])} != feature grid {grid}")
    left_map = left_feats.transpose(1, 2).reshape(b, c, h, w)
    right_map = right_feats.transpose(1, 2).reshape(b, c, h, w)
    warped, inside = warp_right_to_left(right_map, disp_tokens)
    keep = keep & inside
    if mask is not None:
        keep = keep & ~mask.bool().reshape(b, h, w)
    if not bool(keep.any()):
        return _zero_like_graph(left_feats, right_feats)
    l1 = (left_map - warped).abs().mean(dim=1)  # (B, h, w)
    return l1[keep].mean()


# --- total ---------------------------------------------------------------------------


@dataclass(frozen=True)
class LossConfig:
    """Which terms are on, and the hyper-parameters of reference.md section 3."""

    disparity: bool = True
    reconstruction: bool = True
    consistency: bool = True
    disparity_weight: float = 3.0
    gate_threshold: float = 0.4  # drop L_disp while tanh(L_recon) > this (L_recon > 0.4236)
    a: float = 3.0  # bound of the log-scale c'
    b: float = 3.0  # temperature of the confidence logit


def _require(out: Any, names: tuple[str, ...], term: str, hint: str) -> None:
    missing = [n for n in names if getattr(out, n, None) is None]
    if missing:
        raise ValueError(f"the {term} loss is switched on but the model output has no "
                         f"{', '.join(missing)}: {hint}")


def unitt_loss(
    out: Any, batch: dict[str, Tensor], cfg: LossConfig, patch_size: int = 16
) -> tuple[Tensor, dict[str, float]]:
    """Total UniTT loss ``3 L_disp + L_recon + L_consist`` and its parts.

    Args:
        out: model output with ``disparity``, ``confidence`` (B, H, W), ``reconstruction``
            (B, N, p*p*3) | None, ``mask`` (B, N) bool | None, ``left_features`` /
            ``right_features`` (B, N, C) | None, ``grid`` (h, w).
        batch: ``left`` (B, 3, H, W) ImageNet-normalised, ``disparity`` (B, H, W) GT px
            (+inf invalid), ``valid`` (B, H, W) bool.
        cfg: term switches and weights.
    Returns:
        (loss, parts). ``parts`` holds floats: ``loss``, each computed term, ``gate`` (1.0
        when the disparity term was dropped by the gate) and ``epe``/``bad1``/``bad3`` of
        the prediction on valid pixels. Switched-off terms are in neither.

    Without masked tokens (mask None or ratio 0) the loss is ``L_disp`` alone, unweighted,
    as in the paper. With masking, the gate drops the disparity term while
    tanh(L_recon) > ``cfg.gate_threshold``.
    """
    gt, valid = batch["disparity"], batch.get("valid")
    mask = getattr(out, "mask", None)
    masked = mask is not None and bool(mask.any())
    terms: dict[str, Tensor] = {}
    if cfg.disparity:
        _require(out, ("disparity", "confidence"), "disparity", "the model has no disparity head")
        terms["disparity"] = laplacian_nll(out.disparity, out.confidence, gt, valid, cfg.a, cfg.b)
    if masked and cfg.reconstruction:
        _require(out, ("reconstruction",), "reconstruction",
                 "call the model with a mask and its reconstruction head")
        terms["reconstruction"] = reconstruction_loss(
            out.reconstruction, batch["left"], mask, patch_size)
    if masked and cfg.consistency:
        _require(out, ("left_features", "right_features", "grid"), "consistency",
                 "call the model with return_features=True")
        terms["consistency"] = consistency_loss(
            out.left_features, out.right_features, gt, valid, mask, tuple(out.grid), patch_size)

    gate = "reconstruction" in terms and (
        torch.tanh(terms["reconstruction"].detach()).item() > cfg.gate_threshold)
    total = _combine(terms, masked, gate, cfg.disparity_weight)
    if total is None:  # no term on for this step (e.g. recon only at ratio 0): loss 0
        total = torch.zeros((), device=gt.device)
    total = total + _unused_anchor(out, terms)

    parts = {"loss": total.item(), **{k: v.item() for k, v in terms.items()},
             "gate": 1.0 if gate else 0.0}
    if getattr(out, "disparity", None) is not None:
        m = disparity_metrics(out.disparity.detach(), gt, valid)
        parts.update(epe=m["epe"], bad1=m["bad1"], bad3=m["bad3"])
    return total, parts


def _combine(terms: dict[str, Tensor], masked: bool, gate: bool, weight: float) -> Tensor | None:
    if not masked:
        return terms.get("disparity")
    total: Tensor | None = None
    for name, value in terms.items():
        if name == "disparity":
            # A gated-off term stays in the graph times 0.0 instead of being removed:
            # DistributedDataParallel (find_unused_parameters=False) expects a gradient for
            # every parameter that took part in the forward pass, here the disparity head.
            value = value * (0.0 if gate else weight)
        total = value if total is None else total + value
    return total


def _unused_anchor(out: Any, terms: dict[str, Tensor]) -> Tensor | float:
    """0 * (outputs no term used), for DDP: same reason as the gate's 0.0 multiplier.

    Leaves the loss value unchanged; e.g. a reconstruction produced at mask ratio 0.
    """
    used = {"disparity": ("disparity", "confidence"), "reconstruction": ("reconstruction",),
            "consistency": ("left_features", "right_features")}
    used_names = {n for term in terms for n in used[term]}
    unused = [getattr(out, n, None) for names in used.values() for n in names
              if n not in used_names]
    unused = [t for t in unused if isinstance(t, Tensor) and t.requires_grad]
    return _zero_like_graph(*unused) if unused else 0.0
