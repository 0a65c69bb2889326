"""2-D RoPE, attention and the encoder/decoder blocks against the formulas of reference.md."""

from __future__ import annotations

import pytest
import torch
from torch import nn

from model import layers
from model.layers import (
    _ONEDNN_BF16,
    _ONEDNN_LINEAR,
    FLOP_FORMULAS,
    Attention,
    CrossAttention,
    DecoderBlock,
    EncoderBlock,
    Linear,
    RoPE2D,
    apply_rope,
)

HEAD_DIM = 16
# The cos/sin tables are float32 (as upstream), so even float64 inputs agree to ~1e-6 only.
TOL = {"atol": 2e-5, "rtol": 1e-5}


def rope_by_formula(t: torch.Tensor, pos: torch.Tensor, base: float = 100.0) -> torch.Tensor:
    """Reference RoPE written from the text: halves by (y, x), rotate-half pairing j <-> j + D/2."""
    out = []
    half = t.shape[-1] // 2
    for axis in (0, 1):
        part = t[..., axis * half:(axis + 1) * half].double()
        inv_freq = torch.tensor([1.0 / base ** (2 * i / half) for i in range(half // 2)],
                                dtype=torch.float64)
        angle = pos[..., axis].double()[..., None] * inv_freq  # (..., N, D/2)
        angle = torch.cat((angle, angle), dim=-1)
        t1, t2 = part[..., :half // 2], part[..., half // 2:]
        out.append(part * angle.cos() + torch.cat((-t2, t1), dim=-1) * angle.sin())
    return torch.cat(out, dim=-1).to(t.dtype)


def rotated(t: torch.Tensor, pos: torch.Tensor) -> torch.Tensor:
    return apply_rope(t, RoPE2D(100.0)(pos, t.shape[-1], t.dtype))


def random_positions(n: int, high: int = 20) -> torch.Tensor:
    return torch.randint(0, high, (n, 2))


def scores(q: torch.Tensor, k: torch.Tensor, pos_q: torch.Tensor,
           pos_k: torch.Tensor) -> torch.Tensor:
    return rotated(q, pos_q) @ rotated(k, pos_k).transpose(-2, -1)


def test_rope_matches_the_formula() -> None:
    t = torch.randn(2, 3, 10, HEAD_DIM, dtype=torch.float64)
    pos = random_positions(10, high=70)  # beyond one 64-row table chunk
    torch.testing.assert_close(rotated(t, pos), rope_by_formula(t, pos), **TOL)
    batched = torch.stack((pos, random_positions(10)))  # (B, N, 2): per-sample positions
    expected = torch.stack([rope_by_formula(t[b], batched[b]) for b in range(2)])
    torch.testing.assert_close(rotated(t, batched), expected, **TOL)


def test_rope_smallest_head_rotates_y_then_x() -> None:
    # head_dim 4: one frequency (1.0) per half; elements (0, 1) turn by y, (2, 3) by x.
    t = torch.tensor([[1.0, 0.0, 1.0, 0.0]], dtype=torch.float64)
    y, x = 2, 5
    out = rotated(t[None, None], torch.tensor([[y, x]]))[0, 0, 0]
    expected = torch.tensor([torch.cos(torch.tensor(y)), torch.sin(torch.tensor(y)),
                             torch.cos(torch.tensor(x)), torch.sin(torch.tensor(x))],
                            dtype=torch.float64)
    torch.testing.assert_close(out, expected, **TOL)


def test_rope_table_bound_given_or_read_gives_the_same_factors() -> None:
    pos = random_positions(6)
    read = RoPE2D()(pos, 16, torch.float64)
    given = RoPE2D()(pos, 16, torch.float64, max_pos=int(pos.max()) + 40)
    for a, b in ((read.cos, given.cos), (read.sin, given.sin),
                 (read.token_cos, given.token_cos), (read.token_sin, given.token_sin)):
        torch.testing.assert_close(a, b)


def test_rope_has_no_parameters_or_state() -> None:
    rope = RoPE2D(100.0)
    rope(random_positions(5), HEAD_DIM, torch.float32)
    assert list(rope.parameters()) == [] and rope.state_dict() == {}


def test_rope_preserves_norms_and_identity_at_origin() -> None:
    t = torch.randn(1, 2, 6, HEAD_DIM, dtype=torch.float64)
    pos = random_positions(6)
    torch.testing.assert_close(rotated(t, pos).norm(dim=-1), t.norm(dim=-1), **TOL)
    torch.testing.assert_close(rotated(t, torch.zeros(6, 2, dtype=torch.long)), t)


@pytest.mark.parametrize("shift", [(3, 0), (0, 7), (4, 9)])
def test_scores_are_invariant_to_a_common_shift(shift: tuple[int, int]) -> None:
    q = torch.randn(1, 2, 12, HEAD_DIM, dtype=torch.float64)
    k = torch.randn(1, 2, 9, HEAD_DIM, dtype=torch.float64)
    pq, pk = random_positions(12), random_positions(9)
    d = torch.tensor(shift)
    torch.testing.assert_close(scores(q, k, pq + d, pk + d), scores(q, k, pq, pk), **TOL)
    # ... but not to a shift of the queries alone: RoPE encodes relative position.
    assert not torch.allclose(scores(q, k, pq + d, pk), scores(q, k, pq, pk), atol=1e-3)


def test_moving_one_token_changes_only_its_scores() -> None:
    q = torch.randn(1, 2, 8, HEAD_DIM, dtype=torch.float64)
    k = torch.randn(1, 2, 8, HEAD_DIM, dtype=torch.float64)
    pos = random_positions(8)
    moved = pos.clone()
    moved[3] += torch.tensor([2, 1])
    before, after = scores(q, k, pos, pos), scores(q, k, moved, moved)
    changed = ~torch.isclose(before, after, atol=1e-4)
    assert changed[..., 3, :].any() and changed[..., :, 3].any()
    others = [i for i in range(8) if i != 3]
    assert not changed[..., others, :][..., others].any()


def test_y_and_x_halves_are_separate() -> None:
    half = HEAD_DIM // 2
    q = torch.randn(1, 1, 10, HEAD_DIM, dtype=torch.float64)
    k = torch.randn(1, 1, 10, HEAD_DIM, dtype=torch.float64)
    pq, pk = random_positions(10), random_positions(10)
    y_shift, x_shift = torch.tensor([5, 0]), torch.tensor([0, 5])

    def half_scores(pos_q: torch.Tensor, sl: slice) -> torch.Tensor:
        return rotated(q, pos_q)[..., sl] @ rotated(k, pk)[..., sl].transpose(-2, -1)

    y_half, x_half = slice(0, half), slice(half, HEAD_DIM)
    # A pure y shift of the queries leaves every x-half dot product (and vector) unchanged.
    torch.testing.assert_close(half_scores(pq + y_shift, x_half), half_scores(pq, x_half), **TOL)
    torch.testing.assert_close(rotated(q, pq + y_shift)[..., x_half], rotated(q, pq)[..., x_half],
                               **TOL)
    assert not torch.allclose(half_scores(pq + y_shift, y_half), half_scores(pq, y_half))
    # ... and a pure x shift leaves the y half alone.
    torch.testing.assert_close(half_scores(pq + x_shift, y_half), half_scores(pq, y_half), **TOL)
    assert not torch.allclose(half_scores(pq + x_shift, x_half), half_scores(pq, x_half))


def test_attention_layers_see_only_relative_positions() -> None:
    """The same property through the real self / cross attention paths."""
    dim, heads = 32, 2
    rope = RoPE2D()
    x = torch.randn(1, 8, dim, dtype=torch.float64)
    y = torch.randn(1, 6, dim, dtype=torch.float64)
    px, py, shift = random_positions(8), random_positions(6), torch.tensor([3, 11])

    def rp(pos):
        return rope(pos, dim // heads, torch.float64)

    self_attn, cross_attn = Attention(dim, heads).double(), CrossAttention(dim, heads).double()
    base = self_attn(x, rp(px), True)[1]
    torch.testing.assert_close(self_attn(x, rp(px + shift), True)[1], base, **TOL)
    moved = px.clone()
    moved[0, 1] += 1
    assert not torch.allclose(self_attn(x, rp(moved), True)[1], base, atol=1e-4)
    base = cross_attn(x, y, rp(px), rp(py), True)[1]
    shifted = cross_attn(x, y, rp(px + shift), rp(py + shift), True)[1]
    torch.testing.assert_close(shifted, base, **TOL)
    assert not torch.allclose(cross_attn(x, y, rp(px + shift), rp(py), True)[1], base, atol=1e-4)


def _manual_attention(q, k, v):
    attn = (q @ k.transpose(-2, -1) * q.shape[-1] ** -0.5).softmax(-1)
    return attn @ v, attn


def _heads(t: torch.Tensor, heads: int) -> torch.Tensor:
    B, N, C = t.shape
    return t.view(B, N, heads, C // heads).transpose(1, 2)


def _merge(t: torch.Tensor) -> torch.Tensor:
    return t.transpose(1, 2).flatten(2)


def test_self_attention_formula() -> None:
    dim, heads, N = 32, 2, 7
    layer = Attention(dim, heads).double()
    x = torch.randn(2, N, dim, dtype=torch.float64)
    pos = random_positions(N)
    rp = RoPE2D()(pos, dim // heads, torch.float64)
    qkv = layer.qkv(x).view(2, N, 3, heads, dim // heads)  # split as [3, heads, head_dim]
    q, k, v = (qkv[:, :, i].transpose(1, 2) for i in range(3))
    # RoPE on q and k, never on v
    out, attn = _manual_attention(rope_by_formula(q, pos), rope_by_formula(k, pos), v)
    for return_attn in (False, True):
        got, got_attn = layer(x, rp, return_attn)
        torch.testing.assert_close(got, layer.proj(_merge(out)), **TOL)
        if return_attn:
            torch.testing.assert_close(got_attn, attn, **TOL)
            torch.testing.assert_close(got_attn.sum(-1),
                                       torch.ones(2, heads, N, dtype=torch.float64))
        else:
            assert got_attn is None


def test_cross_attention_uses_each_sides_positions() -> None:
    dim, heads = 32, 4
    layer = CrossAttention(dim, heads).double()
    x = torch.randn(1, 5, dim, dtype=torch.float64)
    y = torch.randn(1, 9, dim, dtype=torch.float64)
    px, py = random_positions(5), random_positions(9)
    rope = RoPE2D()
    q = rope_by_formula(_heads(layer.projq(x), heads), px)
    k = rope_by_formula(_heads(layer.projk(y), heads), py)
    out, attn = _manual_attention(q, k, _heads(layer.projv(y), heads))
    got, got_attn = layer(x, y, rope(px, dim // heads, torch.float64),
                          rope(py, dim // heads, torch.float64), True)
    torch.testing.assert_close(got, layer.proj(_merge(out)), **TOL)
    assert got_attn.shape == (1, heads, 5, 9)
    torch.testing.assert_close(got_attn, attn, **TOL)


def test_encoder_block_is_pre_norm() -> None:
    dim = 32
    blk = EncoderBlock(dim, 2).double()
    x = torch.randn(1, 6, dim, dtype=torch.float64)
    rp = RoPE2D()(random_positions(6), dim // 2, torch.float64)
    h = x + blk.attn(blk.norm1(x), rp)[0]
    fc1 = blk.mlp.fc1
    hidden = nn.functional.gelu(nn.functional.linear(blk.norm2(h), fc1.weight, fc1.bias))
    expected = h + blk.mlp.fc2(hidden)
    torch.testing.assert_close(blk(x, rp)[0], expected)
    assert blk.mlp.fc1.out_features == 4 * dim


def test_decoder_block_formula() -> None:
    dim = 32
    blk = DecoderBlock(dim, 2).double()
    for p in blk.parameters():  # non-trivial norms, so that norm_y vs norm2 matters
        nn.init.normal_(p, std=0.5)
    x = torch.randn(1, 6, dim, dtype=torch.float64)
    y = torch.randn(1, 6, dim, dtype=torch.float64)
    rp = RoPE2D()(random_positions(6), dim // 2, torch.float64)
    h = x + blk.attn(blk.norm1(x), rp)[0]
    h = h + blk.cross_attn(blk.norm2(h), blk.norm_y(y), rp, rp)[0]
    expected = h + blk.mlp(blk.norm3(h))
    got, attn = blk(x, y, rp, rp, return_attn=True)
    torch.testing.assert_close(got, expected)
    assert attn.self_attn.shape == attn.cross_attn.shape == (1, 2, 6, 6)
    assert blk(x, y, rp, rp)[1].self_attn is None


def test_blocks_use_reference_norms_activation_and_no_dropout() -> None:
    blk = DecoderBlock(32, 2)
    norms = [m for m in blk.modules() if isinstance(m, nn.LayerNorm)]
    assert len(norms) == 4 and all(m.eps == 1e-6 for m in norms)
    assert not any(isinstance(m, nn.GELU) for m in blk.modules())  # fused into fc1
    assert blk.mlp.fc1.activation == "gelu" and blk.mlp.fc2.activation is None
    assert not any(isinstance(m, nn.Dropout) for m in blk.modules())
    linears = {n: m for n, m in blk.named_modules() if isinstance(m, nn.Linear)}
    assert all(m.bias is not None for m in linears.values())
    assert set(linears) == {"attn.qkv", "attn.proj", "cross_attn.projq", "cross_attn.projk",
                            "cross_attn.projv", "cross_attn.proj", "mlp.fc1", "mlp.fc2"}


def _fused_calls(monkeypatch: pytest.MonkeyPatch) -> list[str]:
    calls: list[str] = []
    fused = torch.ops.mkldnn._linear_pointwise

    def spy(x, w, b, attr, scalars, algorithm):
        calls.append(attr)
        return fused(x, w, b, attr, scalars, algorithm)

    monkeypatch.setattr(torch.ops.mkldnn, "_linear_pointwise", spy)
    return calls


@pytest.mark.skipif(not _ONEDNN_BF16, reason="no oneDNN bf16 linear on this CPU or build")
@pytest.mark.parametrize("activation", [None, "gelu"])
def test_linear_fused_bf16_path_matches_autocast_linear(
        activation: str | None, monkeypatch: pytest.MonkeyPatch) -> None:
    torch.manual_seed(0)
    lin = Linear(64, 96, activation=activation)
    x = torch.randn(2, 10, 64)
    calls = _fused_calls(monkeypatch)
    with torch.no_grad(), torch.autocast("cpu", dtype=torch.bfloat16):
        got = lin(x)
        plain = nn.functional.linear(x, lin.weight, lin.bias)
        expected = plain if activation is None else nn.functional.gelu(plain.float())
    assert calls == ["none" if activation is None else "gelu"]
    assert got.dtype == torch.bfloat16 and got.shape == (2, 10, 96)
    # bf16 rounding of the output (and, unfused, of the pre-activation): a few ulp
    torch.testing.assert_close(got.float(), expected.float(), atol=0.03, rtol=0.02)


@pytest.mark.skipif(not _ONEDNN_BF16, reason="no oneDNN bf16 linear on this CPU or build")
def test_linear_fused_path_recasts_changed_weights() -> None:
    lin = Linear(8, 4)
    x = torch.randn(3, 8)
    with torch.no_grad(), torch.autocast("cpu", dtype=torch.bfloat16):
        lin(x)
        cached = lin._cast[1]
        lin(x)
        assert lin._cast[1] is cached  # no second cast
        lin.weight.mul_(2)  # in place, as load_state_dict does
        got = lin(x)
    assert lin._cast[1] is not cached
    torch.testing.assert_close(got.float(), nn.functional.linear(x, lin.weight, lin.bias),
                               atol=0.05, rtol=0.02)


@pytest.mark.skipif(not _ONEDNN_LINEAR, reason="this torch build has no oneDNN linear")
@pytest.mark.parametrize("activation", [None, "gelu"])
def test_linear_bf16_without_cpu_support_takes_the_autocast_path(
        activation: str | None, monkeypatch: pytest.MonkeyPatch) -> None:
    # an AVX2-only CPU: oneDNN's bf16 inner product would raise there
    monkeypatch.setattr(layers, "_ONEDNN_BF16", False)
    lin = Linear(16, 24, activation=activation)
    x = torch.randn(5, 16)
    calls = _fused_calls(monkeypatch)
    with torch.no_grad(), torch.autocast("cpu", dtype=torch.bfloat16):
        got = lin(x)
        plain = nn.functional.linear(x, lin.weight, lin.bias)
        expected = plain if activation is None else nn.functional.gelu(plain)
    assert calls == [] and lin._cast is None
    assert got.dtype == torch.bfloat16
    torch.testing.assert_close(got, expected)


@pytest.mark.skipif(not _ONEDNN_LINEAR, reason="this torch build has no oneDNN linear")
def test_linear_fused_fp32_inference_equals_f_linear(monkeypatch: pytest.MonkeyPatch) -> None:
    lin = Linear(32, 48, activation="gelu")
    x = torch.randn(4, 32)
    calls = _fused_calls(monkeypatch)
    with torch.no_grad():
        got = lin(x)
    assert calls == ["gelu"]
    torch.testing.assert_close(got, nn.functional.gelu(nn.functional.linear(
        x, lin.weight, lin.bias)), atol=1e-5, rtol=1e-5)


@pytest.mark.skipif(not _ONEDNN_LINEAR, reason="this torch build has no oneDNN linear")
def test_linear_takes_the_plain_path_for_training_and_mixed_dtypes(
        monkeypatch: pytest.MonkeyPatch) -> None:
    lin = Linear(8, 4, activation="gelu")
    x = torch.randn(3, 8, requires_grad=True)
    calls = _fused_calls(monkeypatch)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        lin(x).float().sum().backward()  # gradients: autocast F.linear
    lin(x).sum().backward()  # fp32 with gradients
    assert lin.weight.grad is not None
    with torch.no_grad(), pytest.raises(RuntimeError):
        lin(x.bfloat16())  # bf16 input, fp32 weights: F.linear's own error
    assert calls == []


def test_emulated_precision_names_the_missing_instructions(
        monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(layers, "CPU_BF16", False)
    monkeypatch.setattr(layers, "CPU_FP16", True)
    note = layers.emulated_precision("cpu", "bf16")
    assert note is not None and "AVX512-BF16 or AMX" in note and "use fp32" in note
    assert layers.emulated_precision("cpu", "fp16") is None
    assert layers.emulated_precision("cpu", "fp32") is None
    assert layers.emulated_precision(torch.device("cuda"), "bf16") is None  # not a CPU
    monkeypatch.setattr(layers, "CPU_BF16", True)
    assert layers.emulated_precision("cpu", "bf16") is None


def test_linear_rejects_unknown_activation() -> None:
    with pytest.raises(ValueError, match="activation must be None or 'gelu'"):
        Linear(4, 4, activation="relu")


@pytest.mark.skipif(not _ONEDNN_LINEAR, reason="this torch build has no oneDNN linear")
def test_flop_formulas_count_the_fused_path_like_f_linear() -> None:
    from torch.utils.flop_counter import FlopCounterMode

    blk = EncoderBlock(32, 2)
    x, rp = torch.randn(2, 6, 32), RoPE2D()(random_positions(6), 16, torch.float32)
    counts = []
    for grad, mapping in ((True, FLOP_FORMULAS), (False, FLOP_FORMULAS), (False, {})):
        counter = FlopCounterMode(display=False, custom_mapping=mapping)
        with torch.set_grad_enabled(grad), counter:  # F.linear, then the fused path
            blk(x, rp)
        counts.append(counter.get_total_flops())
    linear_flops = 2 * 2 * 6 * (32 * 96 + 32 * 32 + 2 * 32 * 128)
    assert counts[0] == counts[1] and counts[0] >= linear_flops
    assert counts[2] < counts[1]  # the fused path ran, and torch's table alone misses it
