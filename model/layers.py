"""Transformer building blocks: 2-D RoPE, attention, MLP, encoder and decoder blocks.

Parameter names follow the CroCo v2 layout (`attn.qkv`, `cross_attn.projq`, `norm_y`, ...)
so that released checkpoints load strictly.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor, nn

LN_EPS = 1e-6
# oneDNN's fused linear (bias and activation in the GEMM epilogue), in CPU builds of torch.
_ONEDNN_LINEAR = torch.backends.mkldnn.is_available() and hasattr(torch.ops.mkldnn,
                                                                   "_linear_pointwise")
# Whether this CPU computes bf16 / fp16 in hardware (AVX512-BF16 or AMX; AVX512-FP16 or
# AMX-FP16). Elsewhere (an AVX2-only CPU) autocast emulates them, and oneDNN has no bf16
# inner product at all: the fused linear below raises there.
CPU_BF16 = torch.backends.mkldnn.is_available() and torch.ops.mkldnn._is_mkldnn_bf16_supported()
CPU_FP16 = torch.backends.mkldnn.is_available() and torch.ops.mkldnn._is_mkldnn_fp16_supported()
_ONEDNN_BF16 = _ONEDNN_LINEAR and CPU_BF16


def emulated_precision(device: torch.device | str, precision: str) -> str | None:
    """Why autocast in `precision` ("fp32", "bf16" or "fp16") would run far slower than
    fp32 on `device`, or None where it would not.

    On an AVX2-only CPU (an AMD EPYC host) the default model's 741x500 pair took 27.9 s in
    bf16 against 3.2 s in fp32, and a tiny training step 31 s against 2.8 s.
    """
    if torch.device(device).type != "cpu" or precision == "fp32":
        return None
    native = {"bf16": CPU_BF16, "fp16": CPU_FP16}.get(precision, True)
    if native:
        return None
    need = "AVX512-BF16 or AMX" if precision == "bf16" else "AVX512-FP16 or AMX-FP16"
    return (f"this CPU has no {precision} instructions ({need}), so {precision} is emulated, "
            f"about 9x slower than fp32 on an AVX2 host: use fp32 here")


class Linear(nn.Linear):
    """nn.Linear, optionally followed by the exact (erf) GELU, with a fused CPU inference path.

    On CPU, F.linear first writes the broadcast bias into the output and then accumulates
    the GEMM onto it, and a GELU after it is one more pass: in bf16 about a third of the
    time of a ViT-B MLP's first layer on this machine. oneDNN's linear applies the bias
    and the GELU in the GEMM's epilogue instead: a ViT-B 352x704 tile ran about 7% faster
    in bf16 and 9% in fp32 (fp32 results equal to 2e-7). That path is taken only for
    inference (no gradient recorded) on CPU in bf16 (autocast or bf16 weights, where the
    CPU has bf16 instructions) or fp32, outside torch.compile (inductor fuses on its own);
    everything else is exactly nn.Linear. Under bf16 autocast the bf16 copy of the weights
    is cached on the module (half the fp32 weights' memory, kept while they are unchanged)
    instead of being cast again on every forward.
    """

    def __init__(self, in_features: int, out_features: int, bias: bool = True,
                 activation: str | None = None) -> None:
        if activation not in (None, "gelu"):
            raise ValueError(f"activation must be None or 'gelu', got {activation!r}")
        super().__init__(in_features, out_features, bias=bias)
        self.activation = activation
        # (key, weight, bias) in one attribute, so that threads sharing the module never
        # see a key beside the tensors of another
        self._cast: tuple[tuple, Tensor, Tensor | None] | None = None

    def extra_repr(self) -> str:
        act = "" if self.activation is None else f", activation={self.activation}"
        return super().extra_repr() + act

    def forward(self, x: Tensor) -> Tensor:
        dtype = self._fused_dtype(x)
        if dtype is None:
            out = F.linear(x, self.weight, self.bias)
            return out if self.activation is None else F.gelu(out)
        weight, bias = self._weights_as(dtype)
        attr = "none" if self.activation is None else self.activation
        return torch.ops.mkldnn._linear_pointwise(x.to(dtype), weight, bias, attr, [], "none")

    def _fused_dtype(self, x: Tensor) -> torch.dtype | None:
        if (not _ONEDNN_LINEAR or torch.is_grad_enabled() or x.device.type != "cpu"
                or torch.compiler.is_compiling()):
            return None
        if torch.is_autocast_enabled("cpu"):
            dtype = torch.get_autocast_dtype("cpu")
        elif x.dtype == self.weight.dtype:
            dtype = x.dtype
        else:
            return None  # F.linear's own dtype error
        if dtype == torch.bfloat16:
            return dtype if _ONEDNN_BF16 else None
        return dtype if dtype == torch.float32 else None

    def _weights_as(self, dtype: torch.dtype) -> tuple[Tensor, Tensor | None]:
        weight, bias = self.weight, self.bias
        if weight.dtype == dtype and (bias is None or bias.dtype == dtype):
            return weight, bias
        key = (dtype, weight.data_ptr(), weight._version,
               None if bias is None else (bias.data_ptr(), bias._version))
        cast = self._cast
        if cast is None or cast[0] != key:
            cast = (key, weight.detach().to(dtype),
                    None if bias is None else bias.detach().to(dtype))
            self._cast = cast
        return cast[1], cast[2]


def _fused_linear_flop(x_shape, w_shape, *args, out_shape=None, **kwargs) -> int:
    return 2 * math.prod(x_shape[:-1]) * w_shape[0] * w_shape[1]  # as torch counts addmm


# torch.utils.flop_counter's table has aten's matmuls only: pass this as its custom_mapping
# so that Linear's fused inference path is counted like F.linear.
FLOP_FORMULAS = {torch.ops.mkldnn._linear_pointwise: _fused_linear_flop} if _ONEDNN_LINEAR else {}


@dataclass(frozen=True)
class RotaryPositions:
    """cos/sin factors of 2-D RoPE for one token sequence.

    `cos`, `sin`: (B or 1, 1, N, head_dim), for head-major `apply_rope`. `token_cos`,
    `token_sin`: (B or 1, N, 1, head_dim) views for `rope_tokens`, the sin sign-folded:
    rotate_half(t) * sin == swap_halves_2d(t) * token_sin with token_sin = sin times
    (-1, +1) per quarter, which saves the negation and one pass over t. Plain fields
    (no lazy properties) so that torch.compile traces the model in one graph.
    """

    cos: Tensor
    sin: Tensor
    token_cos: Tensor
    token_sin: Tensor

    @classmethod
    def from_tables(cls, cos: Tensor, sin: Tensor) -> RotaryPositions:
        quarters = sin.unflatten(-1, (2, 2, sin.shape[-1] // 4))  # (..., axis, half, D/2)
        signed = torch.stack((-quarters[..., 0, :], quarters[..., 1, :]), dim=-2).flatten(-3)
        return cls(cos, sin, cos.transpose(1, 2), signed.transpose(1, 2))


def swap_halves_2d(t: Tensor) -> Tensor:
    """[t1, t2] -> [t2, t1] within the y half and the x half of the last axis (no sign)."""
    t4 = t.unflatten(-1, (2, 2, t.shape[-1] // 4))  # (..., axis, half, D/2)
    # cat of slices: 3x faster than stacking the selected halves (ViT-B bf16 q and k here)
    return torch.cat((t4[..., 1:, :], t4[..., :1, :]), dim=-2).flatten(-3)


def rope_tokens(t: Tensor, rp: RotaryPositions) -> Tensor:
    """`apply_rope` for token-major t (B, N, heads, head_dim) or (B, N, G, heads, head_dim).

    Token-major is the layout the projections produce, so q and k are rotated straight
    from the qkv output (one pass for both), and attention then reads them as strided
    (B, heads, N, head_dim) views; its output comes back token-major too, so merging the
    heads needs no copy. Same numbers as `apply_rope` up to float rounding.
    """
    cos, signed_sin = rp.token_cos, rp.token_sin  # (B or 1, N, 1, head_dim)
    if t.dim() == 5:
        cos, signed_sin = cos[:, :, None], signed_sin[:, :, None]
    out = t * cos
    return out.addcmul_(swap_halves_2d(t), signed_sin)


def rotate_half_2d(t: Tensor) -> Tensor:
    """rotate_half applied to the y half and the x half of the last axis separately."""
    t4 = t.unflatten(-1, (2, 2, t.shape[-1] // 4))  # (..., axis, half, D/2)
    return torch.cat((-t4[..., 1:, :], t4[..., :1, :]), dim=-2).flatten(-3)


def apply_rope(t: Tensor, rp: RotaryPositions) -> Tensor:
    """Rotate queries or keys t (B, heads, N, head_dim) by their token positions."""
    return t * rp.cos + rotate_half_2d(t) * rp.sin


class RoPE2D(nn.Module):
    """2-D rotary position embedding with base frequency `base` ("RoPE100"). No parameters.

    The first half of each head vector is rotated by the token's y, the second by its x;
    within a half of size D there are D/2 frequencies 1 / base^(2i/D), duplicated to D
    ("rotate-half" pairing: element j pairs with j + D/2). Tables are cached per size.
    """

    def __init__(self, base: float = 100.0) -> None:
        super().__init__()
        self.base = base
        self._tables: dict[tuple, tuple[Tensor, Tensor]] = {}

    def _table(self, dim: int, max_pos: int, device: torch.device) -> tuple[Tensor, Tensor]:
        if torch.compiler.is_compiling():  # a graph computes it (no Python state to guard)
            return self._compute(dim, max_pos, device)
        key = (dim, max_pos, device)
        if key not in self._tables:
            self._tables[key] = self._compute(dim, max_pos, device)
        return self._tables[key]

    def _compute(self, dim: int, max_pos: int, device: torch.device) -> tuple[Tensor, Tensor]:
        inv_freq = 1.0 / self.base ** (torch.arange(0, dim, 2, device=device).float() / dim)
        angles = torch.arange(max_pos, device=device).float()[:, None] * inv_freq[None]
        angles = torch.cat((angles, angles), dim=-1)  # (max_pos, dim)
        return angles.cos(), angles.sin()

    def forward(self, positions: Tensor, head_dim: int, dtype: torch.dtype,
                max_pos: int | None = None) -> RotaryPositions:
        """positions: (N, 2) or (B, N, 2) integer (y, x) token coordinates, all below
        `max_pos` (default: read from the positions, which costs a device sync and a
        torch.compile graph break; the model passes its grid size instead)."""
        half = head_dim // 2
        if max_pos is None:
            max_pos = int(positions.max()) + 1
        max_pos = max(max_pos, 1)
        # Round the table size up so that tiles of varying size share one cached table.
        cos, sin = self._table(half, 64 * ((max_pos + 63) // 64), positions.device)
        y, x = positions[..., 0], positions[..., 1]
        cos = torch.cat((cos[y], cos[x]), dim=-1)  # (B?, N, head_dim)
        sin = torch.cat((sin[y], sin[x]), dim=-1)
        if cos.dim() == 2:
            cos, sin = cos[None], sin[None]
        return RotaryPositions.from_tables(cos[:, None].to(dtype), sin[:, None].to(dtype))


def _attend(q: Tensor, k: Tensor, v: Tensor, return_attn: bool) -> tuple[Tensor, Tensor | None]:
    """Scaled dot-product attention on (B, heads, N, head_dim); optionally the weights."""
    if not return_attn:
        return F.scaled_dot_product_attention(q, k, v), None
    attn = (q @ k.transpose(-2, -1) * q.shape[-1] ** -0.5).softmax(dim=-1)  # (B, h, Nq, Nk)
    return attn @ v, attn


class Attention(nn.Module):
    """Multi-head self attention with one fused qkv projection and RoPE on q and k."""

    def __init__(self, dim: int, heads: int) -> None:
        super().__init__()
        self.heads = heads
        self.qkv = Linear(dim, 3 * dim)
        self.proj = Linear(dim, dim)

    def forward(self, x: Tensor, rp: RotaryPositions,
                return_attn: bool = False) -> tuple[Tensor, Tensor | None]:
        B, N, C = x.shape
        qkv = self.qkv(x).view(B, N, 3, self.heads, C // self.heads)
        q, k = rope_tokens(qkv[:, :, :2], rp).transpose(1, 3).unbind(2)  # (B, heads, N, hd)
        v = qkv[:, :, 2].transpose(1, 2)
        out, attn = _attend(q, k, v, return_attn)
        return self.proj(out.transpose(1, 2).reshape(B, N, C)), attn


class CrossAttention(nn.Module):
    """Queries from x, keys and values from the memory y; RoPE by each side's positions."""

    def __init__(self, dim: int, heads: int) -> None:
        super().__init__()
        self.heads = heads
        self.projq = Linear(dim, dim)
        self.projk = Linear(dim, dim)
        self.projv = Linear(dim, dim)
        self.proj = Linear(dim, dim)

    def _split(self, t: Tensor) -> Tensor:
        B, N, C = t.shape
        return t.view(B, N, self.heads, C // self.heads)  # (B, N, heads, hd)

    def forward(self, x: Tensor, y: Tensor, rp_x: RotaryPositions, rp_y: RotaryPositions,
                return_attn: bool = False) -> tuple[Tensor, Tensor | None]:
        B, N, C = x.shape
        q = rope_tokens(self._split(self.projq(x)), rp_x).transpose(1, 2)  # (B, heads, N, hd)
        k = rope_tokens(self._split(self.projk(y)), rp_y).transpose(1, 2)
        out, attn = _attend(q, k, self._split(self.projv(y)).transpose(1, 2), return_attn)
        return self.proj(out.transpose(1, 2).reshape(B, N, C)), attn


class Mlp(nn.Module):
    def __init__(self, dim: int, hidden: int) -> None:
        super().__init__()
        self.fc1 = Linear(dim, hidden, activation="gelu")  # exact GELU, as in CroCo
        self.fc2 = Linear(hidden, dim)

    def forward(self, x: Tensor) -> Tensor:
        return self.fc2(self.fc1(x))


class EncoderBlock(nn.Module):
    """Pre-norm ViT block: x += attn(norm1(x)); x += mlp(norm2(x))."""

    def __init__(self, dim: int, heads: int, mlp_ratio: float = 4.0) -> None:
        super().__init__()
        self.norm1 = nn.LayerNorm(dim, eps=LN_EPS)
        self.attn = Attention(dim, heads)
        self.norm2 = nn.LayerNorm(dim, eps=LN_EPS)
        self.mlp = Mlp(dim, int(dim * mlp_ratio))

    def forward(self, x: Tensor, rp: RotaryPositions,
                return_attn: bool = False) -> tuple[Tensor, Tensor | None]:
        out, attn = self.attn(self.norm1(x), rp, return_attn)
        x = x + out
        return x + self.mlp(self.norm2(x)), attn


@dataclass
class DecoderAttention:
    """Attention maps of one decoder block, (B, heads, N_query, N_key) each."""

    self_attn: Tensor | None
    cross_attn: Tensor | None


class DecoderBlock(nn.Module):
    """Self attention on x, then cross attention from x to the (unchanged) memory y, then MLP."""

    def __init__(self, dim: int, heads: int, mlp_ratio: float = 4.0) -> None:
        super().__init__()
        self.norm1 = nn.LayerNorm(dim, eps=LN_EPS)
        self.attn = Attention(dim, heads)
        self.norm2 = nn.LayerNorm(dim, eps=LN_EPS)
        self.norm_y = nn.LayerNorm(dim, eps=LN_EPS)
        self.cross_attn = CrossAttention(dim, heads)
        self.norm3 = nn.LayerNorm(dim, eps=LN_EPS)
        self.mlp = Mlp(dim, int(dim * mlp_ratio))

    def forward(self, x: Tensor, y: Tensor, rp_x: RotaryPositions, rp_y: RotaryPositions,
                return_attn: bool = False) -> tuple[Tensor, DecoderAttention]:
        out, self_attn = self.attn(self.norm1(x), rp_x, return_attn)
        x = x + out
        out, cross_attn = self.cross_attn(self.norm2(x), self.norm_y(y), rp_x, rp_y, return_attn)
        x = x + out
        return x + self.mlp(self.norm3(x)), DecoderAttention(self_attn, cross_attn)
