"""The preset table and the DPT hook rules (reference.md section 1)."""

from __future__ import annotations

import pytest

from model.config import PRESETS, ModelConfig, crocostereo_hooks, get_preset, unitt_hooks

# (enc dim, depth, heads, dec dim, depth, heads) of the CroCo v2 layouts, from the reference.
CROCO_LAYOUTS = {
    "base": (768, 12, 12, 768, 12, 12),
    "large": (1024, 24, 16, 768, 12, 12),
    "base-small-dec": (768, 12, 12, 512, 8, 16),
}


@pytest.mark.parametrize("name", sorted(CROCO_LAYOUTS))
def test_croco_presets_match_reference_layout(name: str) -> None:
    cfg = get_preset(name)
    layout = (cfg.enc_dim, cfg.enc_depth, cfg.enc_heads, cfg.dec_dim, cfg.dec_depth, cfg.dec_heads)
    assert layout == CROCO_LAYOUTS[name]
    assert cfg.patch_size == 16 and cfg.mlp_ratio == 4.0 and cfg.rope_base == 100.0
    assert cfg.dpt_layer_dims == (96, 192, 384, 768)
    assert (cfg.dpt_feature_dim, cfg.dpt_head_dim, cfg.dpt_last_dim) == (256, 128, 32)
    assert cfg.crop == (352, 704)  # the paper's training crop, also the inference tile


def test_every_preset_is_keyed_by_its_name_and_valid() -> None:
    assert {"base", "large", "base-small-dec", "tiny", "small"} <= set(PRESETS)
    for name, cfg in PRESETS.items():
        assert cfg.name == name
        assert cfg.enc_dim % cfg.enc_heads == 0 and cfg.dec_dim % cfg.dec_heads == 0
        assert all(c % 32 == 0 for c in cfg.crop)
        assert len(cfg.hooks) == 4 and list(cfg.hooks) == sorted(set(cfg.hooks))
        assert max(cfg.hooks) == cfg.enc_depth + cfg.dec_depth - 1  # the dec_norm-ed output


@pytest.mark.parametrize(
    "name, style, expected",
    [
        ("base", "unitt", (13, 16, 19, 23)),
        ("large", "unitt", (25, 28, 31, 35)),
        ("base", "crocostereo", (11, 15, 19, 23)),
        ("large", "crocostereo", (23, 27, 31, 35)),
    ],
)
def test_hook_indices_match_reference(name: str, style: str, expected: tuple) -> None:
    assert get_preset(name).replace(hook_style=style).hooks == expected


def test_unitt_hooks_are_the_paper_decoder_layers() -> None:
    # Paper: decoder layers 2, 5, 8, 12 (1-based) of 12, offset by the encoder depth.
    for enc_depth in (4, 12, 24):
        assert unitt_hooks(enc_depth, 12) == tuple(enc_depth + layer - 1 for layer in (2, 5, 8, 12))


@pytest.mark.parametrize("dec_depth", [4, 5, 6, 8, 24])
def test_unitt_hooks_scale_to_other_decoder_depths(dec_depth: int) -> None:
    hooks = unitt_hooks(3, dec_depth)
    assert all(3 <= h <= 3 + dec_depth - 1 for h in hooks)  # all in the decoder
    assert all(b > a for a, b in zip(hooks, hooks[1:], strict=False))
    assert hooks[-1] == 3 + dec_depth - 1


def test_unitt_hooks_refuse_too_shallow_decoder() -> None:
    with pytest.raises(ValueError, match="depth 3"):
        unitt_hooks(12, 3)


@pytest.mark.parametrize("enc_depth", [2, 12, 24])
@pytest.mark.parametrize("dec_depth, step", [(8, 3), (12, 4), (24, 8)])
def test_crocostereo_hook_rule(enc_depth: int, dec_depth: int, step: int) -> None:
    last = enc_depth + dec_depth - 1
    assert crocostereo_hooks(enc_depth, dec_depth) == (last - 3 * step, last - 2 * step,
                                                       last - step, last)


def test_crocostereo_hooks_refuse_unknown_decoder_depth() -> None:
    with pytest.raises(ValueError, match=r"\[8, 12, 24\].*not 4"):
        crocostereo_hooks(12, 4)


def test_hook_dims_follow_encoder_or_decoder_width() -> None:
    cfg = get_preset("base-small-dec").replace(hook_style="crocostereo")
    assert cfg.hooks == (10, 13, 16, 19)
    assert cfg.hook_dims() == (768, 512, 512, 512)  # hook 10 is an encoder block output
    assert get_preset("base-small-dec").hook_dims() == (512, 512, 512, 512)


@pytest.mark.parametrize(
    "changes, message",
    [
        ({"enc_heads": 5}, "encoder dim 192 must split into 5 heads"),
        ({"dec_dim": 120, "dec_heads": 4}, "decoder dim 120"),  # head size 30, not a multiple of 4
        ({"crop": (200, 384)}, "multiple of 32"),
    ],
)
def test_config_validation(changes: dict, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        get_preset("tiny").replace(**changes)


def test_dict_round_trip_and_unknown_fields() -> None:
    for cfg in PRESETS.values():
        data = cfg.to_dict()
        data["crop"] = list(data["crop"])  # as JSON gives it back
        data["dpt_layer_dims"] = list(data["dpt_layer_dims"])
        assert ModelConfig.from_dict(data) == cfg
    with pytest.raises(ValueError, match="bogus"):
        ModelConfig.from_dict({**get_preset("tiny").to_dict(), "bogus": 1})


def test_get_preset_lists_known_names() -> None:
    with pytest.raises(ValueError, match="base-small-dec") as info:
        get_preset("huge")
    assert "'huge'" in str(info.value)


def test_configs_are_frozen() -> None:
    with pytest.raises(AttributeError):
        get_preset("tiny").enc_dim = 8  # type: ignore[misc]
