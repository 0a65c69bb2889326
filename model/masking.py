"""Variable-ratio masking of the left view's tokens (paper Algorithm 1).

One ratio per batch, drawn from a normal(mean, std) truncated to [r_min, r_max] and rounded
to one decimal; floor(r * N) tokens are masked, at positions drawn per sample. Masks are
(B, N) bool, True = masked (hidden from the encoder, refilled with the mask token).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import Tensor


@dataclass(frozen=True)
class MaskingConfig:
    """Truncated-normal ratio distribution; paper defaults."""

    mean: float = 0.25
    std: float = 1.0
    r_min: float = 0.0
    r_max: float = 0.5

    def __post_init__(self) -> None:
        if not 0.0 <= self.r_min <= self.r_max < 1.0:
            raise ValueError(f"mask ratios need 0 <= r_min <= r_max < 1, got "
                             f"r_min={self.r_min}, r_max={self.r_max}")
        if self.std < 0:
            raise ValueError(f"mask ratio std must be >= 0, got {self.std}")


def sample_mask_ratio(cfg: MaskingConfig, generator: torch.Generator | None = None) -> float:
    """One ratio r ~ truncated normal on [r_min, r_max], rounded to one decimal."""
    if cfg.std == 0 or cfg.r_min == cfg.r_max:
        r = min(max(cfg.mean, cfg.r_min), cfg.r_max)
    else:
        # Inverse-CDF sampling: u uniform between the CDF values of the two bounds.
        lo = torch.special.ndtr(torch.tensor((cfg.r_min - cfg.mean) / cfg.std, dtype=torch.float64))
        hi = torch.special.ndtr(torch.tensor((cfg.r_max - cfg.mean) / cfg.std, dtype=torch.float64))
        u = torch.rand((), generator=generator, dtype=torch.float64)
        z = torch.special.ndtri(lo + (hi - lo) * u)
        r = float(min(max(cfg.mean + cfg.std * z, cfg.r_min), cfg.r_max))
    return round(r, 1)


def random_token_mask(batch: int, num_tokens: int, ratio: float,
                      generator: torch.Generator | None = None,
                      device: torch.device | str = "cpu") -> Tensor:
    """(B, N) bool mask with floor(ratio * N) True entries per row, positions per sample."""
    if not 0.0 <= ratio < 1.0:
        raise ValueError(f"mask_ratio must be in [0, 1), got {ratio}")
    num_masked = math.floor(ratio * num_tokens + 1e-9)  # 0.3 * 10 must give 3, not 2
    noise = torch.rand(batch, num_tokens, generator=generator)
    ranks = noise.argsort(dim=1).argsort(dim=1)  # each token's rank in a random order
    return (ranks < num_masked).to(device)


def variable_ratio_mask(batch: int, num_tokens: int, cfg: MaskingConfig,
                        generator: torch.Generator | None = None,
                        device: torch.device | str = "cpu") -> tuple[Tensor, float]:
    """Algorithm 1: a batch ratio from `cfg`, then per-sample positions. Returns (mask, r)."""
    ratio = sample_mask_ratio(cfg, generator)
    return random_token_mask(batch, num_tokens, ratio, generator, device), ratio
