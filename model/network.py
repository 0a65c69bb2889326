"""UniTT-Stereo: Siamese ViT encoder, cross-attention decoder, DPT and reconstruction heads.

Tensor in, tensor out: inputs are ImageNet-normalised (B, 3, H, W) views with H and W
multiples of 32; the Predictor owns everything about images, sizes and devices.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import torch
from torch import Tensor, nn

from .config import ModelConfig
from .dpt import DPT, DisparityHead
from .layers import LN_EPS, DecoderAttention, DecoderBlock, EncoderBlock, Linear, RoPE2D
from .losses import uncertainty_from_confidence


@dataclass
class StereoOutput:
    """What `UniTT.forward` returns. N = h * w tokens on the (h, w) = (H/16, W/16) grid."""

    disparity: Tensor  # (B, H, W) px, positive: x_right = x_left - d
    confidence: Tensor  # (B, H, W) raw confidence logit c
    grid: tuple[int, int]  # (h, w)
    mask: Tensor | None = None  # (B, N) bool, True = masked left token
    reconstruction: Tensor | None = None  # (B, N, p*p*3) normalised-patch predictions
    left_features: Tensor | None = None  # (B, N, enc_dim) after enc_norm; 0 at masked tokens
    right_features: Tensor | None = None  # (B, N, enc_dim) after enc_norm
    decoder_features: list[Tensor] | None = None  # per decoder block (B, N, dec_dim)
    attention: dict[str, list[Tensor]] | None = field(default=None, repr=False)

    @property
    def uncertainty(self) -> Tensor:
        """Laplacian scale s = exp(c') in px, (B, H, W)."""
        return uncertainty_from_confidence(self.confidence)


class PatchEmbed(nn.Module):
    """Conv2d(3, C, p, stride p): (B, 3, H, W) -> (B, N, C) tokens in row-major order."""

    def __init__(self, dim: int, patch_size: int) -> None:
        super().__init__()
        self.patch_size = patch_size
        self.proj = nn.Conv2d(3, dim, patch_size, stride=patch_size)

    def forward(self, x: Tensor) -> Tensor:
        return self.proj(x).flatten(2).transpose(1, 2)


def grid_positions(h: int, w: int, device: torch.device) -> Tensor:
    """(N, 2) integer (y, x) positions of an h x w token grid, row-major, from 0."""
    ys, xs = torch.meshgrid(torch.arange(h, device=device), torch.arange(w, device=device),
                            indexing="ij")
    return torch.stack((ys.flatten(), xs.flatten()), dim=-1)


def keep_visible(x: Tensor, mask: Tensor) -> Tensor:
    """(B, N, ...) -> (B, N_visible, ...): rows where mask is False (same count per row)."""
    B = x.shape[0]
    return x[~mask].view(B, -1, *x.shape[2:])


def refill(visible: Tensor, mask: Tensor, fill: Tensor) -> Tensor:
    """Scatter (B, N_visible, C) back onto the full (B, N, C) grid, `fill` at masked places."""
    B, N = mask.shape
    full = visible.new_zeros(B, N, visible.shape[-1])
    full[~mask] = visible.flatten(0, 1)
    return torch.where(mask[..., None], fill.to(visible.dtype), full)


class UniTT(nn.Module):
    """The UniTT-Stereo network; parameter names match CroCo v2 / CroCo-Stereo checkpoints."""

    def __init__(self, config: ModelConfig) -> None:
        super().__init__()
        self.config = c = config
        p = c.patch_size
        self.patch_embed = PatchEmbed(c.enc_dim, p)
        self.rope = RoPE2D(c.rope_base)
        self.enc_blocks = nn.ModuleList(
            EncoderBlock(c.enc_dim, c.enc_heads, c.mlp_ratio) for _ in range(c.enc_depth))
        self.enc_norm = nn.LayerNorm(c.enc_dim, eps=LN_EPS)
        self.mask_token = nn.Parameter(torch.zeros(1, 1, c.dec_dim))
        self.decoder_embed = Linear(c.enc_dim, c.dec_dim)
        self.dec_blocks = nn.ModuleList(
            DecoderBlock(c.dec_dim, c.dec_heads, c.mlp_ratio) for _ in range(c.dec_depth))
        self.dec_norm = nn.LayerNorm(c.dec_dim, eps=LN_EPS)
        self.prediction_head = Linear(c.dec_dim, p * p * 3)
        self.head = DisparityHead(DPT(c.hook_dims(), c.dpt_layer_dims, c.dpt_feature_dim,
                                      c.dpt_head_dim, c.dpt_last_dim))
        self.hooks = c.hooks
        self.metadata: dict = {"preset": c.name}  # filled in by model.checkpoint
        self.reset_parameters()

    def reset_parameters(self) -> None:
        """From-scratch init: xavier-uniform Linear and patch conv, zero biases, LN (1, 0)."""
        for m in self.modules():
            if isinstance(m, nn.Linear):
                nn.init.xavier_uniform_(m.weight)
                nn.init.zeros_(m.bias)
            elif isinstance(m, nn.LayerNorm):
                nn.init.ones_(m.weight)
                nn.init.zeros_(m.bias)
        w = self.patch_embed.proj.weight
        nn.init.xavier_uniform_(w.view(w.shape[0], -1))
        nn.init.zeros_(self.patch_embed.proj.bias)
        nn.init.normal_(self.mask_token, std=0.02)

    def num_tokens(self, height: int, width: int) -> int:
        return (height // self.config.patch_size) * (width // self.config.patch_size)

    def _encode(self, img: Tensor, mask: Tensor | None, keep: set[int], return_attn: bool
                ) -> tuple[Tensor, dict[int, Tensor], list[Tensor]]:
        """(B, 3, H, W) -> visible tokens after enc_norm (B, N_vis, C), hooked outputs, attn."""
        p = self.config.patch_size
        x = self.patch_embed(img)
        grid = (img.shape[-2] // p, img.shape[-1] // p)
        pos = grid_positions(*grid, img.device)
        if mask is not None:
            x = keep_visible(x, mask)
            pos = keep_visible(pos.expand(img.shape[0], -1, -1), mask)
        rp = self.rope(pos, self.config.enc_dim // self.config.enc_heads, x.dtype, max(grid))
        hooked, attns = {}, []
        last = len(self.enc_blocks) - 1
        for i, blk in enumerate(self.enc_blocks):
            x, attn = blk(x, rp, return_attn)
            if attn is not None:
                attns.append(attn)
            if i in keep and i != last:
                hooked[i] = x
        x = self.enc_norm(x)
        if last in keep:
            hooked[last] = x
        return x, hooked, attns

    def _decode(self, left: Tensor, right: Tensor, mask: Tensor | None, grid: tuple[int, int],
                keep: set[int], return_attn: bool
                ) -> tuple[Tensor, dict[int, Tensor], list[Tensor], list[DecoderAttention]]:
        """Left tokens attend to the right memory. Returns dec_norm-ed output and hooks."""
        x = self.decoder_embed(left)
        y = self.decoder_embed(right)
        if mask is not None:
            x = refill(x, mask, self.mask_token)
        pos = grid_positions(*grid, left.device)
        rp = self.rope(pos, self.config.dec_dim // self.config.dec_heads, x.dtype, max(grid))
        offset, last = self.config.enc_depth, len(self.dec_blocks) - 1
        hooked, outputs, attns = {}, [], []
        for i, blk in enumerate(self.dec_blocks):
            x, attn = blk(x, y, rp, rp, return_attn)
            attns.append(attn)
            outputs.append(x)
            if offset + i in keep and i != last:
                hooked[offset + i] = x
        x = self.dec_norm(x)
        if offset + last in keep:
            hooked[offset + last] = x
        return x, hooked, outputs, attns

    def _token_maps(self, hooked: dict[int, Tensor], mask: Tensor | None,
                    grid: tuple[int, int]) -> list[Tensor]:
        """Hooked (B, N or N_vis, C) tokens -> four (B, C, h, w) maps for the DPT."""
        maps = []
        for idx in self.hooks:
            t = hooked[idx]
            if mask is not None and idx < self.config.enc_depth:  # masked encoder tokens: 0
                t = refill(t, mask, t.new_zeros(()))
            maps.append(t.transpose(1, 2).unflatten(2, grid))
        return maps

    def forward(self, left: Tensor, right: Tensor, mask: Tensor | None = None, *,
                return_features: bool = False, return_attention: bool = False) -> StereoOutput:
        """left, right: (B, 3, H, W) ImageNet-normalised; mask: (B, N) bool or None.

        return_features adds the encoder outputs of both views (consistency loss) and the
        decoder block outputs (Fourier analysis); return_attention adds attention maps.
        Neither costs anything when not asked for.
        """
        B, _, H, W = left.shape
        p = self.config.patch_size
        if H % (2 * p) or W % (2 * p) or right.shape != left.shape:
            raise ValueError(f"views must both be (B, 3, H, W) with H, W multiples of {2 * p}; "
                             f"got {tuple(left.shape)} and {tuple(right.shape)}")
        grid = (H // p, W // p)
        if mask is not None and not mask.any():
            mask = None  # nothing masked: the unmasked fast path is exactly equivalent
        keep = set(self.hooks)
        if mask is None and not return_attention:  # Siamese: both views in one batch
            enc, hooked_both, _ = self._encode(torch.cat((left, right)), None, keep, False)
            enc_left, enc_right = enc[:B], enc[B:]
            hooked = {i: t[:B] for i, t in hooked_both.items()}
            enc_attn: list[Tensor] = []
        else:
            enc_left, hooked, enc_attn = self._encode(left, mask, keep, return_attention)
            enc_right, _, _ = self._encode(right, None, set(), False)
        dec, dec_hooked, dec_outputs, dec_attn = self._decode(
            enc_left, enc_right, mask, grid, keep, return_attention)
        hooked.update(dec_hooked)
        disparity, confidence = self.head(self._token_maps(hooked, mask, grid))
        out = StereoOutput(disparity, confidence, grid, mask)
        if mask is not None:
            out.reconstruction = self.prediction_head(dec)
        if return_features:
            zero = enc_left.new_zeros(())
            out.left_features = enc_left if mask is None else refill(enc_left, mask, zero)
            out.right_features = enc_right
            out.decoder_features = dec_outputs
        if return_attention:
            out.attention = {
                "encoder_self": enc_attn,
                "decoder_self": [a.self_attn for a in dec_attn],
                "decoder_cross": [a.cross_attn for a in dec_attn],
            }
        return out


def count_parameters(model: nn.Module) -> int:
    return sum(p.numel() for p in model.parameters())

