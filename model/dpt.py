"""DPT head with RefineNet fusion: four token maps -> disparity + confidence logit.

Module names follow CroCo-Stereo's `head.dpt.*` layout (`act_K_postprocess`,
`scratch.layerK_rn`, `scratch.refinenetK`, `head`), so its checkpoints load strictly.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
import torch.nn.functional as F
from torch import Tensor, nn


class ResidualConvUnit(nn.Module):
    """ReLU -> conv3x3 -> ReLU -> conv3x3, plus identity. No BatchNorm."""

    def __init__(self, dim: int) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(dim, dim, 3, padding=1)
        self.conv2 = nn.Conv2d(dim, dim, 3, padding=1)

    def forward(self, x: Tensor) -> Tensor:
        return x + self.conv2(F.relu(self.conv1(F.relu(x))))


class FusionBlock(nn.Module):
    """RefineNet fusion: (+ RCU(skip)) -> RCU -> bilinear x2 -> 1x1 out_conv.

    The deepest block has no skip input, so its `resConfUnit1` is unused; it exists so
    that CroCo-Stereo state dicts (which hold it) load strictly.
    """

    def __init__(self, dim: int) -> None:
        super().__init__()
        self.resConfUnit1 = ResidualConvUnit(dim)
        self.resConfUnit2 = ResidualConvUnit(dim)
        self.out_conv = nn.Conv2d(dim, dim, 1)

    def forward(self, x: Tensor, skip: Tensor | None = None) -> Tensor:
        if skip is not None:
            x = x + self.resConfUnit1(skip)
        x = self.resConfUnit2(x)
        x = F.interpolate(x, scale_factor=2, mode="bilinear", align_corners=True)
        return self.out_conv(x)


class Scratch(nn.Module):
    def __init__(self, layer_dims: Sequence[int], feature_dim: int) -> None:
        super().__init__()
        for k, dim in enumerate(layer_dims, start=1):
            setattr(self, f"layer{k}_rn", nn.Conv2d(dim, feature_dim, 3, padding=1, bias=False))
            setattr(self, f"refinenet{k}", FusionBlock(feature_dim))


class Upsample2x(nn.Module):
    def forward(self, x: Tensor) -> Tensor:
        return F.interpolate(x, scale_factor=2, mode="bilinear", align_corners=True)


class DPT(nn.Module):
    """Token maps at 1/16 -> reassembled to 1/4, 1/8, 1/16, 1/32 -> fused -> 2 channels at 1/1."""

    def __init__(self, in_dims: Sequence[int], layer_dims: Sequence[int] = (96, 192, 384, 768),
                 feature_dim: int = 256, head_dim: int = 128, last_dim: int = 32) -> None:
        super().__init__()
        d1, d2, d3, d4 = layer_dims
        c1, c2, c3, c4 = in_dims
        self.act_1_postprocess = nn.Sequential(nn.Conv2d(c1, d1, 1),
                                               nn.ConvTranspose2d(d1, d1, 4, stride=4))
        self.act_2_postprocess = nn.Sequential(nn.Conv2d(c2, d2, 1),
                                               nn.ConvTranspose2d(d2, d2, 2, stride=2))
        self.act_3_postprocess = nn.Sequential(nn.Conv2d(c3, d3, 1))
        self.act_4_postprocess = nn.Sequential(nn.Conv2d(c4, d4, 1),
                                               nn.Conv2d(d4, d4, 3, stride=2, padding=1))
        self.scratch = Scratch(layer_dims, feature_dim)
        self.head = nn.Sequential(
            nn.Conv2d(feature_dim, head_dim, 3, padding=1),
            Upsample2x(),
            nn.Conv2d(head_dim, last_dim, 3, padding=1),
            nn.ReLU(),
            nn.Conv2d(last_dim, 2, 1),
        )

    def forward(self, maps: Sequence[Tensor]) -> Tensor:
        """maps: four (B, C_k, H/16, W/16) token maps, shallow to deep -> (B, 2, H, W)."""
        s = self.scratch
        l1 = s.layer1_rn(self.act_1_postprocess(maps[0]))  # (B, F, H/4, W/4)
        l2 = s.layer2_rn(self.act_2_postprocess(maps[1]))  # (B, F, H/8, W/8)
        l3 = s.layer3_rn(self.act_3_postprocess(maps[2]))  # (B, F, H/16, W/16)
        l4 = s.layer4_rn(self.act_4_postprocess(maps[3]))  # (B, F, H/32, W/32)
        path = s.refinenet4(l4)
        path = s.refinenet3(path, l3)
        path = s.refinenet2(path, l2)
        path = s.refinenet1(path, l1)  # (B, F, H/2, W/2)
        features = self.head[:-1](path)  # (B, last_dim, H, W)
        # The last 1x1 conv runs in the weights' precision (fp32) even under autocast: bf16
        # would round disparities of 16-32 px to steps of 0.125 px. It is tiny (-> 2 channels).
        last = self.head[-1]
        with torch.autocast(features.device.type, enabled=False):
            return last(features.to(last.weight.dtype))


class DisparityHead(nn.Module):
    """Wraps the DPT so parameters sit under `head.dpt.*`; splits disparity and confidence."""

    def __init__(self, dpt: DPT) -> None:
        super().__init__()
        self.dpt = dpt

    def forward(self, maps: Sequence[Tensor]) -> tuple[Tensor, Tensor]:
        out = self.dpt(maps).float()  # the two output channels stay fp32 under autocast
        return out[:, 0], out[:, 1]  # disparity px, confidence logit; each (B, H, W)
