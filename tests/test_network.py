"""The UniTT network: presets, outputs, masking path, DPT hooks, CroCo layout, init."""

from __future__ import annotations

import math

import pytest
import torch
from torch import nn

from model.config import PRESETS, ModelConfig, get_preset
from model.losses import bounded_log_scale
from model.masking import random_token_mask
from model.network import UniTT, count_parameters

H, W = 64, 128
GRID = (H // 16, W // 16)
N = GRID[0] * GRID[1]
FAST = {"tiny", "small"}


def _views(batch: int = 2) -> tuple[torch.Tensor, torch.Tensor]:
    return torch.randn(batch, 3, H, W), torch.randn(batch, 3, H, W)


def _mask(batch: int, ratio: float = 0.5, seed: int = 0) -> torch.Tensor:
    return random_token_mask(batch, N, ratio, torch.Generator().manual_seed(seed))


def _preset_params() -> list:
    return [pytest.param(name, marks=() if name in FAST else (pytest.mark.slow,), id=name)
            for name in PRESETS]


# ------------------------------------------------------------------ every preset
@pytest.mark.parametrize("name", _preset_params())
def test_preset_forward_backward(name: str) -> None:
    cfg = get_preset(name)
    model = UniTT(cfg)
    left, right = _views()
    mask = _mask(2)
    train = name in FAST  # the big presets: forward only, to stay affordable on a CPU
    with torch.set_grad_enabled(train):
        out = model(left, right, mask)
    assert out.disparity.shape == out.confidence.shape == (2, H, W)
    assert out.reconstruction.shape == (2, N, 16 * 16 * 3)
    assert out.grid == GRID
    for t in (out.disparity, out.confidence, out.reconstruction):
        assert torch.isfinite(t).all()
    if not train:
        return
    loss = out.disparity.abs().mean() + out.confidence.mean() + out.reconstruction.pow(2).mean()
    loss.backward()
    # The deepest fusion block has no skip input: its resConfUnit1 exists only for loading.
    unused = "head.dpt.scratch.refinenet4.resConfUnit1."
    for pname, p in model.named_parameters():
        if pname.startswith(unused):
            assert p.grad is None, pname
        else:
            assert p.grad is not None and torch.isfinite(p.grad).all(), pname
            assert p.grad.abs().sum() > 0, pname


# ------------------------------------------------------------------ outputs
def test_optional_outputs_only_when_asked(tiny_model) -> None:
    cfg = tiny_model.config
    left, right = _views()
    with torch.no_grad():
        plain = tiny_model(left, right)
        full = tiny_model(left, right, _mask(2), return_features=True, return_attention=True)
    assert plain.mask is None and plain.reconstruction is None
    assert plain.left_features is plain.right_features is plain.decoder_features is None
    assert plain.attention is None

    n_vis = N - math.floor(0.5 * N)
    assert full.mask.shape == (2, N) and full.reconstruction.shape == (2, N, 768)
    assert full.left_features.shape == full.right_features.shape == (2, N, cfg.enc_dim)
    assert len(full.decoder_features) == cfg.dec_depth
    assert all(f.shape == (2, N, cfg.dec_dim) for f in full.decoder_features)
    att = full.attention
    enc_shapes = [a.shape for a in att["encoder_self"]]
    assert enc_shapes == [(2, cfg.enc_heads, n_vis, n_vis)] * cfg.enc_depth
    for kind in ("decoder_self", "decoder_cross"):
        assert [a.shape for a in att[kind]] == [(2, cfg.dec_heads, N, N)] * cfg.dec_depth
    for maps in att.values():
        for a in maps:
            torch.testing.assert_close(a.sum(-1), torch.ones(a.shape[:-1]))


def test_uncertainty_is_the_bounded_laplacian_scale(tiny_model) -> None:
    with torch.no_grad():
        out = tiny_model(*_views(1))
    torch.testing.assert_close(out.uncertainty, bounded_log_scale(out.confidence).exp())
    assert (out.uncertainty > math.exp(-3) - 1e-6).all() and (out.uncertainty < math.exp(3)).all()


def test_forward_rejects_bad_shapes(tiny_model) -> None:
    with pytest.raises(ValueError, match="multiples of 32"):
        tiny_model(torch.zeros(1, 3, 64, 112), torch.zeros(1, 3, 64, 112))
    with pytest.raises(ValueError, match=r"\(1, 3, 64, 128\) and \(1, 3, 64, 160\)"):
        tiny_model(torch.zeros(1, 3, 64, 128), torch.zeros(1, 3, 64, 160))


# ------------------------------------------------------------------ masking path
def _patch_pixels(mask_row: torch.Tensor) -> torch.Tensor:
    """(N,) token mask -> (H, W) pixel mask."""
    return mask_row.view(GRID).repeat_interleave(16, 0).repeat_interleave(16, 1)


def test_masked_left_pixels_are_never_seen(tiny_model) -> None:
    left, right = _views(2)
    mask = _mask(2, 0.5, seed=3)
    noisy = left.clone()
    for b in range(2):
        hidden = _patch_pixels(mask[b])
        noisy[b][:, hidden] = torch.randn(3, int(hidden.sum())) * 5
    with torch.no_grad():
        a = tiny_model(left, right, mask, return_features=True)
        b = tiny_model(noisy, right, mask, return_features=True)
        visible_change = left.clone()
        visible_change[:, :, ~_patch_pixels(mask[0])] += 1.0
        c = tiny_model(visible_change, right, mask)
        d = tiny_model(left, right + 1.0, mask)  # the right view is never masked
    torch.testing.assert_close(a.disparity, b.disparity)
    torch.testing.assert_close(a.reconstruction, b.reconstruction)
    torch.testing.assert_close(a.left_features, b.left_features)
    assert (a.left_features[mask] == 0).all() and (a.left_features[~mask] != 0).any()
    assert not torch.allclose(a.disparity, c.disparity, atol=1e-5)
    assert not torch.allclose(a.disparity, d.disparity, atol=1e-5)


def test_batched_siamese_path_equals_separate_passes(tiny_model) -> None:
    left, right = _views(2)
    with torch.no_grad():
        batched = tiny_model(left, right, return_features=True)
        separate = tiny_model(left, right, return_features=True, return_attention=True)
        empty_mask = tiny_model(left, right, torch.zeros(2, N, dtype=torch.bool))
        same = tiny_model(left, left, return_features=True)
    for a, b in ((batched.disparity, separate.disparity), (batched.confidence, separate.confidence),
                 (batched.left_features, separate.left_features),
                 (batched.right_features, separate.right_features),
                 (batched.disparity, empty_mask.disparity)):
        torch.testing.assert_close(a, b, atol=1e-5, rtol=1e-4)
    assert empty_mask.reconstruction is None
    # One encoder for both views (Siamese).
    torch.testing.assert_close(same.left_features, same.right_features)


def test_batch_items_are_independent(tiny_model) -> None:
    left, right = _views(2)
    mask = _mask(2)
    with torch.no_grad():
        both = tiny_model(left, right, mask)
        one = tiny_model(left[1:], right[1:], mask[1:])
    torch.testing.assert_close(both.disparity[1:], one.disparity, atol=1e-5, rtol=1e-4)
    torch.testing.assert_close(both.reconstruction[1:], one.reconstruction, atol=1e-5, rtol=1e-4)


# ------------------------------------------------------------------ DPT hooks
def _small(enc_depth: int, dec_depth: int) -> ModelConfig:
    return ModelConfig("hook-test", 64, enc_depth, 2, 32, dec_depth, 2, hook_style="crocostereo",
                       dpt_layer_dims=(8, 8, 8, 16), dpt_feature_dim=8, dpt_head_dim=8,
                       dpt_last_dim=8, crop=(64, 128))


def _head_inputs(model: UniTT) -> list[torch.Tensor]:
    seen: list[torch.Tensor] = []
    model.head.register_forward_pre_hook(lambda mod, args: seen.extend(args[0]))
    return seen


def _as_map(tokens: torch.Tensor) -> torch.Tensor:
    return tokens.transpose(1, 2).unflatten(2, GRID)  # (B, C, h, w)


def test_hooks_read_enc_norm_decoder_blocks_and_dec_norm() -> None:
    model = UniTT(_small(2, 12)).eval()
    assert model.hooks == (1, 5, 9, 13)  # last encoder entry, decoder blocks 3, 7, 11
    maps = _head_inputs(model)
    with torch.no_grad():
        out = model(*_views(1), _mask(1), return_features=True)
    dec = out.decoder_features
    assert [m.shape[1] for m in maps] == [64, 32, 32, 32]
    torch.testing.assert_close(maps[0], _as_map(out.left_features))  # after enc_norm, 0 if masked
    torch.testing.assert_close(maps[1], _as_map(dec[3]))
    torch.testing.assert_close(maps[2], _as_map(dec[7]))
    torch.testing.assert_close(maps[3], _as_map(model.dec_norm(dec[11])))


def test_mid_encoder_hook_is_refilled_with_zeros_at_masked_tokens() -> None:
    model = UniTT(_small(3, 8)).eval()
    assert model.hooks == (1, 4, 7, 10)  # encoder block 1 (not the last), decoder 1, 4, 7
    block_out: list[torch.Tensor] = []
    model.enc_blocks[1].register_forward_hook(lambda mod, args, out: block_out.append(out[0]))
    maps = _head_inputs(model)
    mask = _mask(1, 0.4)
    with torch.no_grad():
        model(*_views(1), mask)
    visible = block_out[0]  # the first call is the masked left view: (1, N_vis, C)
    assert visible.shape == (1, int((~mask).sum()), 64)
    tokens = maps[0].flatten(2).transpose(1, 2)  # (1, N, C)
    assert (tokens[mask] == 0).all()
    torch.testing.assert_close(tokens[~mask], visible[0])


# ------------------------------------------------------------------ CroCo layout
def _lin(name: str, out: int, inp: int) -> dict:
    return {f"{name}.weight": (out, inp), f"{name}.bias": (out,)}


def _norm(name: str, dim: int = 768) -> dict:
    return {f"{name}.weight": (dim,), f"{name}.bias": (dim,)}


def _conv(name: str, out: int, inp: int, k: int, bias: bool = True) -> dict:
    return {f"{name}.weight": (out, inp, k, k), **({f"{name}.bias": (out,)} if bias else {})}


def croco_v2_base_layout() -> dict[str, tuple[int, ...]]:
    """CroCo v2 ViT-B encoder + Base decoder keys and shapes, written from reference.md."""
    keys = {"patch_embed.proj.weight": (768, 3, 16, 16), "patch_embed.proj.bias": (768,)}
    for i in range(12):
        b = f"enc_blocks.{i}"
        keys |= _norm(f"{b}.norm1") | _norm(f"{b}.norm2")
        keys |= _lin(f"{b}.attn.qkv", 2304, 768) | _lin(f"{b}.attn.proj", 768, 768)
        keys |= _lin(f"{b}.mlp.fc1", 3072, 768) | _lin(f"{b}.mlp.fc2", 768, 3072)
    keys |= _norm("enc_norm")
    keys["mask_token"] = (1, 1, 768)
    keys |= _lin("decoder_embed", 768, 768)
    for i in range(12):
        b = f"dec_blocks.{i}"
        for n in ("norm1", "norm2", "norm3", "norm_y"):
            keys |= _norm(f"{b}.{n}")
        keys |= _lin(f"{b}.attn.qkv", 2304, 768) | _lin(f"{b}.attn.proj", 768, 768)
        for n in ("projq", "projk", "projv", "proj"):
            keys |= _lin(f"{b}.cross_attn.{n}", 768, 768)
        keys |= _lin(f"{b}.mlp.fc1", 3072, 768) | _lin(f"{b}.mlp.fc2", 768, 3072)
    keys |= _norm("dec_norm")
    keys |= _lin("prediction_head", 768, 768)
    return keys


def crocostereo_dpt_layout() -> dict[str, tuple[int, ...]]:
    """CroCo-Stereo `head.dpt.*` for ViT-B / Base decoder (all hooks 768 channels)."""
    d = "head.dpt"
    keys = _conv(f"{d}.act_1_postprocess.0", 96, 768, 1)
    # ConvTranspose2d weights are (in, out, k, k)
    keys |= {f"{d}.act_1_postprocess.1.weight": (96, 96, 4, 4),
             f"{d}.act_1_postprocess.1.bias": (96,)}
    keys |= _conv(f"{d}.act_2_postprocess.0", 192, 768, 1)
    keys |= {f"{d}.act_2_postprocess.1.weight": (192, 192, 2, 2),
             f"{d}.act_2_postprocess.1.bias": (192,)}
    keys |= _conv(f"{d}.act_3_postprocess.0", 384, 768, 1)
    keys |= _conv(f"{d}.act_4_postprocess.0", 768, 768, 1)
    keys |= _conv(f"{d}.act_4_postprocess.1", 768, 768, 3)
    for k, dim in enumerate((96, 192, 384, 768), start=1):
        keys |= _conv(f"{d}.scratch.layer{k}_rn", 256, dim, 3, bias=False)
        keys |= _conv(f"{d}.scratch.refinenet{k}.out_conv", 256, 256, 1)
        for unit in (1, 2):
            for conv in (1, 2):
                keys |= _conv(f"{d}.scratch.refinenet{k}.resConfUnit{unit}.conv{conv}", 256, 256, 3)
    keys |= _conv(f"{d}.head.0", 128, 256, 3) | _conv(f"{d}.head.2", 32, 128, 3)
    keys |= _conv(f"{d}.head.4", 2, 32, 1)
    return keys


def _meta_model(cfg: ModelConfig) -> UniTT:
    with torch.device("meta"):
        return UniTT(cfg)


@pytest.mark.parametrize("style", ["unitt", "crocostereo"])
def test_base_state_dict_is_the_croco_layout(style: str) -> None:
    model = _meta_model(get_preset("base").replace(hook_style=style))
    got = {k: tuple(v.shape) for k, v in model.state_dict().items()}
    expected = croco_v2_base_layout() | crocostereo_dpt_layout()
    assert sorted(set(got) - set(expected)) == [] and sorted(set(expected) - set(got)) == []
    assert {k: s for k, s in got.items() if s != expected[k]} == {}


def test_parameter_counts_match_reference() -> None:
    def millions(shapes) -> float:
        return round(sum(math.prod(s) for s in shapes) / 1e6, 1)

    assert millions(croco_v2_base_layout().values()) == 200.3
    assert millions(crocostereo_dpt_layout().values()) == 20.1
    base, large = _meta_model(get_preset("base")), _meta_model(get_preset("large"))
    for model, body in ((base, 200.3), (large, 417.9)):
        head = count_parameters(model.head)
        assert round((count_parameters(model) - head) / 1e6, 1) == body
        assert round(head / 1e6, 1) == 20.1
    table = croco_v2_base_layout() | crocostereo_dpt_layout()
    assert count_parameters(base) == sum(math.prod(s) for s in table.values())


def test_rope_adds_no_state(tiny_model) -> None:
    assert not any("rope" in k or "pos_embed" in k for k in tiny_model.state_dict())


# ------------------------------------------------------------------ init
def test_from_scratch_init() -> None:
    model = UniTT(get_preset("tiny"))
    for name, m in model.named_modules():
        if isinstance(m, nn.Linear):
            bound = math.sqrt(6 / (m.in_features + m.out_features))
            assert m.weight.abs().max() <= bound and m.weight.abs().max() > 0.9 * bound, name
            assert abs(m.weight.std().item() - bound / math.sqrt(3)) < 0.1 * bound, name
            assert (m.bias == 0).all(), name
        elif isinstance(m, nn.LayerNorm):
            assert (m.weight == 1).all() and (m.bias == 0).all() and m.eps == 1e-6, name
    w = model.patch_embed.proj.weight  # xavier on the 2-D view: fan_in 3*16*16, fan_out C
    bound = math.sqrt(6 / (3 * 16 * 16 + w.shape[0]))
    assert w.abs().max() <= bound and w.abs().max() > 0.9 * bound
    assert (model.patch_embed.proj.bias == 0).all()
    assert 0.015 < model.mask_token.std().item() < 0.025
    assert not any(isinstance(m, nn.Dropout) for m in model.modules())


def test_unmasked_forward_traces_as_one_graph(tiny_model) -> None:
    """Predictor(compile=True) relies on this: no .item() syncs or lazy properties inside
    the forward, so torch.compile sees the whole network (backend="eager": tracing only)."""
    left, right = _views(2)
    compiled = torch.compile(tiny_model, fullgraph=True, dynamic=False, backend="eager")
    with torch.no_grad():
        eager, traced = tiny_model(left, right), compiled(left, right)
    torch.testing.assert_close(traced.disparity, eager.disparity)
    torch.testing.assert_close(traced.confidence, eager.confidence)


def test_compiled_forward_does_not_recompile_on_the_second_call() -> None:
    """The RoPE table cache is plain Python state: under compile it must stay out of the
    graph's guards, or the second call of a fresh model recompiles (a minute for ViT-B)."""
    torch._dynamo.reset()
    model = UniTT(get_preset("tiny")).eval()
    compiled = torch.compile(model, fullgraph=True, dynamic=False, backend="eager")
    left, right = _views(2)
    with torch.no_grad(), torch._dynamo.config.patch(error_on_recompile=True):
        compiled(left, right)
        compiled(left, right)
