"""The paper's analyses: attention distance per layer and the Fourier spectrum of features.

- Attention distance: for each layer, the mean distance in pixels between a query token
  and the tokens it attends to, weighted by the attention, averaged over queries, heads
  and images. Decoder cross attention (left queries -> right keys at the same grid),
  decoder self attention and encoder self attention (of the left view).
- Fourier: for each decoder block output (B, N, C) viewed as (B, C, h, w), the log
  amplitude of its 2-D spectrum averaged over channels and images; the relative log
  amplitude at the highest frequency (f = pi on both axes) minus that at f = 0 per block,
  as in the paper's Fig. 4(a) (after Park & Kim, "How do vision transformers work?").
"""

from __future__ import annotations

import torch
from torch import Tensor

from .network import UniTT, grid_positions


def attention_distance(attn: Tensor, grid: tuple[int, int], patch_size: int) -> float:
    """Mean attended distance in px for attention weights (B, heads, N, N) on one grid."""
    pos = grid_positions(*grid, attn.device).float() * patch_size  # (N, 2) token origins, px
    dist = torch.cdist(pos, pos)  # (N, N): query i to key j
    weighted = (attn.float() * dist).sum(dim=-1)  # (B, heads, N): per-query mean distance
    return float(weighted.mean())


def spectrum_profile(features: Tensor, grid: tuple[int, int]) -> Tensor:
    """Log amplitude along the spectrum's diagonal from f = 0 to f = pi.

    features: (B, N, C) tokens on `grid`. Returns (K,) values relative to f = 0, where
    K = min(h, w) // 2 + 1 samples at f = t * pi on both axes (t from 0 to 1).
    """
    h, w = grid
    maps = features.float().transpose(1, 2).unflatten(2, grid)  # (B, C, h, w)
    log_amp = torch.fft.fft2(maps).abs().clamp_min(1e-8).log().mean(dim=(0, 1))  # (h, w)
    steps = min(h, w) // 2
    ts = torch.linspace(0, 1, steps + 1)
    iy = (ts * (h // 2)).round().long()
    ix = (ts * (w // 2)).round().long()
    profile = log_amp[iy, ix]
    return profile - profile[0]


def high_minus_low(features: Tensor, grid: tuple[int, int]) -> float:
    """Relative log amplitude at f = pi minus f = 0 (larger = more high-frequency)."""
    return float(spectrum_profile(features, grid)[-1])


@torch.inference_mode()
def analyse_pair(model: UniTT, left: Tensor, right: Tensor) -> dict:
    """Both analyses for ImageNet-normalised views (B, 3, H, W), H and W multiples of 32."""
    out = model(left, right, return_features=True, return_attention=True)
    p = model.config.patch_size
    attn = out.attention
    return {
        "attention_distance": {
            name: [attention_distance(a, out.grid, p) for a in maps]
            for name, maps in attn.items()
        },
        "fourier_high_minus_low": [high_minus_low(f, out.grid) for f in out.decoder_features],
        "fourier_profiles": [spectrum_profile(f, out.grid).tolist()
                             for f in out.decoder_features],
    }
