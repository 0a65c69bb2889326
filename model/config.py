"""The one preset table: every network variant is a row here.

The CroCo layouts (`base`, `large`, `base-small-dec`) match the released CroCo v2 /
CroCo-Stereo checkpoints exactly, so those files load strictly. `tiny` and `small` are our
own, sized by measurement (see `bench/inference.py`, `bench/train_throughput.py`) to train
and run on a 2-core CPU; they slim the DPT head too.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Literal

HookStyle = Literal["unitt", "crocostereo"]

# Paper: the DPT head reads decoder layers 2, 5, 8 and 12 (1-based) of a 12-layer decoder.
_UNITT_DECODER_LAYERS = (2, 5, 8, 12)
# CroCo-Stereo: hook spacing by decoder depth.
_CROCOSTEREO_STEP = {8: 3, 12: 4, 24: 8}


def unitt_hooks(enc_depth: int, dec_depth: int) -> tuple[int, ...]:
    """UniTT DPT hooks as indices into [encoder outputs] + [decoder outputs] (0-based).

    The paper's decoder layers (2, 5, 8, 12 of 12) are scaled to other decoder depths,
    so enc_depth 12 / dec_depth 12 gives (13, 16, 19, 23).
    """
    layers = [max(1, round(layer * dec_depth / 12)) for layer in _UNITT_DECODER_LAYERS]
    for i in range(1, len(layers)):  # keep them strictly increasing for shallow decoders
        layers[i] = max(layers[i], layers[i - 1] + 1)
    if layers[-1] > dec_depth:
        raise ValueError(f"a decoder of depth {dec_depth} is too shallow for 4 DPT hooks")
    return tuple(enc_depth + layer - 1 for layer in layers)


def crocostereo_hooks(enc_depth: int, dec_depth: int) -> tuple[int, ...]:
    """CroCo-Stereo DPT hooks: ViT-B/Base-dec (11, 15, 19, 23), ViT-L/Base-dec (23, 27, 31, 35)."""
    if dec_depth not in _CROCOSTEREO_STEP:
        raise ValueError(
            f"CroCo-Stereo hooks are defined for decoder depths {sorted(_CROCOSTEREO_STEP)}, "
            f"not {dec_depth}"
        )
    step = _CROCOSTEREO_STEP[dec_depth]
    return tuple(enc_depth + dec_depth - 1 - i * step for i in (3, 2, 1, 0))


@dataclass(frozen=True)
class ModelConfig:
    """Hyper-parameters of one UniTT-Stereo network (tokens are patch_size x patch_size)."""

    name: str
    enc_dim: int
    enc_depth: int
    enc_heads: int
    dec_dim: int
    dec_depth: int
    dec_heads: int
    patch_size: int = 16
    mlp_ratio: float = 4.0
    rope_base: float = 100.0
    hook_style: HookStyle = "unitt"
    dpt_layer_dims: tuple[int, int, int, int] = (96, 192, 384, 768)
    dpt_feature_dim: int = 256
    dpt_head_dim: int = 128  # width of the first output conv (head.0)
    dpt_last_dim: int = 32  # width of the second output conv (head.2)
    crop: tuple[int, int] = (352, 704)  # training crop and inference tile (H, W)

    def __post_init__(self) -> None:
        for dim, heads, part in ((self.enc_dim, self.enc_heads, "encoder"),
                                 (self.dec_dim, self.dec_heads, "decoder")):
            if dim % heads or (dim // heads) % 4:
                raise ValueError(f"{part} dim {dim} must split into {heads} heads whose size "
                                 "is a multiple of 4 (2-D RoPE rotates pairs in two halves)")
        if any(c % (2 * self.patch_size) for c in self.crop):
            raise ValueError(f"crop {self.crop} must be a multiple of {2 * self.patch_size}")

    @property
    def hooks(self) -> tuple[int, ...]:
        if self.hook_style == "crocostereo":
            return crocostereo_hooks(self.enc_depth, self.dec_depth)
        return unitt_hooks(self.enc_depth, self.dec_depth)

    def hook_dims(self) -> tuple[int, ...]:
        """Channel count of each hooked token map (encoder outputs have enc_dim)."""
        return tuple(self.enc_dim if h < self.enc_depth else self.dec_dim for h in self.hooks)

    def replace(self, **changes: object) -> ModelConfig:
        return dataclasses.replace(self, **changes)

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, data: dict) -> ModelConfig:
        fields = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(data) - fields)
        if unknown:
            raise ValueError(f"unknown model config fields {unknown}; known: {sorted(fields)}")
        values = dict(data)
        for key in ("dpt_layer_dims", "crop"):
            if key in values:
                values[key] = tuple(values[key])
        return cls(**values)


PRESETS: dict[str, ModelConfig] = {
    cfg.name: cfg
    for cfg in (
        ModelConfig("base", 768, 12, 12, 768, 12, 12),
        ModelConfig("large", 1024, 24, 16, 768, 12, 12),
        ModelConfig("base-small-dec", 768, 12, 12, 512, 8, 16),
        ModelConfig("small", 256, 6, 4, 256, 4, 4, dpt_layer_dims=(48, 96, 192, 384),
                    dpt_feature_dim=96, dpt_head_dim=48, dpt_last_dim=24, crop=(256, 512)),
        ModelConfig("tiny", 192, 4, 3, 128, 4, 4, dpt_layer_dims=(32, 64, 96, 192),
                    dpt_feature_dim=64, dpt_head_dim=32, dpt_last_dim=16, crop=(192, 384)),
    )
}


def get_preset(name: str) -> ModelConfig:
    """The preset called `name`; unknown names list the known ones."""
    try:
        return PRESETS[name]
    except KeyError:
        raise ValueError(f"unknown preset {name!r}; known presets: {', '.join(PRESETS)}") from None
