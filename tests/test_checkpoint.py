"""Weight handling: our safetensors format, CroCo v2 / CroCo-Stereo import, safe loading."""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import re
import stat

import pytest
import torch
from safetensors import safe_open
from safetensors.torch import save_file

from model import checkpoint as ckpt
from model.checkpoint import (
    CROCO_LICENCE,
    build_model,
    convert_croco_state_dict,
    import_croco,
    load_model,
    save_checkpoint,
)
from model.cli import main
from model.config import PRESETS, ModelConfig, get_preset
from model.network import UniTT

# A CroCo-Stereo-like layout small enough for the fast suite: an 8-block decoder, so the
# CroCo-Stereo hook rule applies (hooks 0, 3, 6, 9; hook 0 is an encoder block output).
MINI = ModelConfig("croco-mini", 64, 2, 2, 32, 8, 2, dpt_layer_dims=(8, 8, 16, 16),
                   dpt_feature_dim=16, dpt_head_dim=8, dpt_last_dim=8, crop=(64, 128))


@pytest.fixture
def mini_preset(monkeypatch: pytest.MonkeyPatch) -> ModelConfig:
    """Register MINI as a preset and its head counts as a known CroCo width."""
    monkeypatch.setitem(PRESETS, MINI.name, MINI)
    monkeypatch.setitem(ckpt._CROCO_HEADS["enc"], MINI.enc_dim, MINI.enc_heads)
    monkeypatch.setitem(ckpt._CROCO_HEADS["dec"], MINI.dec_dim, MINI.dec_heads)
    return MINI


def random_state(cfg: ModelConfig) -> dict[str, torch.Tensor]:
    """Random tensors in the layout of `cfg` (shapes read from a meta-device model)."""
    with torch.device("meta"):
        shapes = {k: v.shape for k, v in UniTT(cfg).state_dict().items()}
    gen = torch.Generator().manual_seed(123)
    return {k: torch.randn(s, generator=gen) for k, s in shapes.items()}


def with_aliases(state: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """Add the released files' second names for the DPT reassemble / layer_rn tensors."""
    out = dict(state)
    for key, value in state.items():
        m = re.match(r"head\.dpt\.scratch\.layer(\d)_rn\.(.*)", key)
        if m:
            out[f"head.dpt.scratch.layer_rn.{int(m[1]) - 1}.{m[2]}"] = value
        m = re.match(r"head\.dpt\.act_(\d)_postprocess\.(.*)", key)
        if m:
            out[f"head.dpt.act_postprocess.{int(m[1]) - 1}.{m[2]}"] = value
    return out


def crocostereo_state(cfg: ModelConfig) -> dict[str, torch.Tensor]:
    """A CroCo-Stereo state dict: with aliases, without mask_token / prediction_head."""
    state = random_state(cfg.replace(hook_style="crocostereo"))
    state = {k: v for k, v in state.items() if not k.startswith(("mask_token", "prediction_head."))}
    return with_aliases(state)


def croco_v2_file(tmp_path, cfg: ModelConfig, **extra) -> tuple:
    """A CroCo v2 pretraining file (`model` + `croco_kwargs`): no DPT head."""
    state = {k: v for k, v in random_state(cfg).items() if not k.startswith("head.")}
    kwargs = {"enc_embed_dim": cfg.enc_dim, "enc_depth": cfg.enc_depth,
              "enc_num_heads": cfg.enc_heads, "dec_embed_dim": cfg.dec_dim,
              "dec_depth": cfg.dec_depth, "dec_num_heads": cfg.dec_heads, "pos_embed": "RoPE100"}
    path = tmp_path / "CroCo_V2_test.pth"
    torch.save({"model": state, "croco_kwargs": kwargs, **extra}, path)
    return path, state


def assert_same_weights(a: torch.nn.Module, b: torch.nn.Module) -> None:
    sa, sb = a.state_dict(), b.state_dict()
    assert sa.keys() == sb.keys()
    for k in sa:
        assert sa[k].dtype == sb[k].dtype and torch.equal(sa[k], sb[k]), k


# ------------------------------------------------------------------ our format
def test_safetensors_round_trip_is_bit_exact(tmp_path) -> None:
    model = build_model("tiny")
    path = save_checkpoint(model, tmp_path / "sub" / "tiny.safetensors", provenance="test run",
                           licence="MIT", step=42)
    loaded = load_model(path)
    assert not loaded.training and loaded.config == model.config
    assert_same_weights(model, loaded)
    meta = loaded.metadata
    assert meta["provenance"] == "test run" and meta["licence"] == "MIT" and meta["step"] == 42
    assert meta["sha256"] == hashlib.sha256(path.read_bytes()).hexdigest()
    assert meta["hooks"] == list(model.config.hooks) and meta["preset"] == "tiny"
    assert [p.name for p in path.parent.iterdir()] == ["tiny.safetensors"]  # no temp files left


def test_save_in_bf16(tmp_path) -> None:
    model = build_model("tiny")
    path = save_checkpoint(model, tmp_path / "half.safetensors", provenance="p", licence="l",
                           dtype=torch.bfloat16)
    with safe_open(str(path), framework="pt") as f:
        assert f.get_tensor("dec_norm.weight").dtype == torch.bfloat16
    loaded = load_model(path)
    w = model.state_dict()["enc_blocks.0.attn.qkv.weight"]
    assert torch.equal(loaded.state_dict()["enc_blocks.0.attn.qkv.weight"], w.bfloat16().float())


def test_saved_file_takes_the_umask_like_any_other(tmp_path) -> None:
    # tempfile's private 0o600 would hide a trained model from the service's own user
    old = os.umask(0o022)
    try:
        path = save_checkpoint(build_model("tiny"), tmp_path / "m.safetensors",
                               provenance="p", licence="l")
    finally:
        os.umask(old)
    assert stat.S_IMODE(path.stat().st_mode) == 0o644


def test_save_needs_the_safetensors_suffix(tmp_path) -> None:
    with pytest.raises(ValueError, match=r"\.safetensors"):
        save_checkpoint(build_model("tiny"), tmp_path / "x.pt", provenance="p", licence="l")


def _rewrite(path, out, edit) -> None:
    """Copy one of our checkpoints with its tensors edited, metadata kept."""
    with safe_open(str(path), framework="pt") as f:
        meta = f.metadata()
        state = {k: f.get_tensor(k) for k in f.keys()}
    edit(state)
    save_file(state, str(out), metadata=meta)


def test_missing_or_mis_shaped_keys_are_named(tmp_path) -> None:
    good = save_checkpoint(build_model("tiny"), tmp_path / "good.safetensors", provenance="p",
                           licence="l")
    missing = tmp_path / "missing.safetensors"
    _rewrite(good, missing, lambda s: s.pop("dec_blocks.2.cross_attn.projk.weight"))
    with pytest.raises(ValueError,
                       match=r"missing keys \[dec_blocks\.2\.cross_attn\.projk\.weight\]"):
        load_model(missing)

    shaped = tmp_path / "shaped.safetensors"
    _rewrite(good, shaped, lambda s: s.update({"enc_norm.weight": torch.ones(100)}))
    with pytest.raises(ValueError, match=r"enc_norm\.weight: file \(100,\) vs model \(192,\)"):
        load_model(shaped)

    extra = tmp_path / "extra.safetensors"
    _rewrite(good, extra, lambda s: s.update({"enc_pos_embed": torch.ones(3)}))
    with pytest.raises(ValueError, match=r"unexpected keys \[enc_pos_embed\]"):
        load_model(extra)


def test_foreign_safetensors_and_missing_files(tmp_path) -> None:
    bare = tmp_path / "bare.safetensors"
    save_file({"w": torch.ones(2)}, str(bare))
    with pytest.raises(ValueError, match="no UniTT metadata.*import-croco"):
        load_model(bare)
    with pytest.raises(FileNotFoundError, match="random:PRESET"):
        load_model(tmp_path / "nope.safetensors")


def test_random_presets_and_default(tmp_path, monkeypatch: pytest.MonkeyPatch) -> None:
    model = load_model("random:tiny")
    assert model.config == get_preset("tiny") and not model.training
    assert model.metadata["provenance"] == "random initialisation"
    with pytest.raises(ValueError, match="known presets: base"):
        load_model("random:huge")
    monkeypatch.setattr(ckpt, "DEFAULT_CHECKPOINT", tmp_path / "default.safetensors")
    with pytest.raises(FileNotFoundError, match="default checkpoint"):
        load_model()
    save_checkpoint(model, tmp_path / "default.safetensors", provenance="p", licence="l")
    assert_same_weights(load_model("default"), model)


def test_training_state_of_ours_loads_without_pickle(tmp_path) -> None:
    model = build_model("tiny")
    path = tmp_path / "state.pt"
    torch.save({"model": model.state_dict(), "model_config": model.config.to_dict(), "step": 9},
               path)
    loaded = load_model(path)  # weights_only=True suffices
    assert_same_weights(model, loaded)
    assert "step 9" in loaded.metadata["provenance"]


# ------------------------------------------------------------------ CroCo-Stereo
def test_crocostereo_file_loads_strictly_and_round_trips(tmp_path, mini_preset) -> None:
    state = crocostereo_state(mini_preset)
    assert "head.dpt.scratch.layer_rn.0.weight" in state
    assert "head.dpt.act_postprocess.3.1.bias" in state
    src = tmp_path / "crocostereo.pth"
    torch.save({"model": state}, src)

    model = import_croco(src)
    assert model.config == mini_preset.replace(hook_style="crocostereo")
    assert model.hooks == (0, 3, 6, 9)
    own = model.state_dict()
    for key in own:
        if key.startswith(("mask_token", "prediction_head.")):
            assert key not in state  # kept from the fresh init
        else:
            assert torch.equal(own[key], state[key]), key
    meta = model.metadata
    assert meta["licence"] == CROCO_LICENCE and "CC BY-NC-SA 4.0" in meta["licence"]
    assert meta["freshly_initialised"] == ["mask_token", "prediction_head"]
    assert "CroCo-Stereo" in meta["provenance"] and "crocostereo.pth" in meta["provenance"]

    out = save_checkpoint(model, tmp_path / "imported.safetensors", provenance=meta["provenance"],
                          licence=meta["licence"])
    loaded = load_model(out)
    assert loaded.config == model.config and loaded.metadata["licence"] == CROCO_LICENCE
    assert_same_weights(model, loaded)
    x = torch.randn(1, 3, 64, 128)
    with torch.no_grad():
        assert torch.equal(model.eval()(x, x).disparity, loaded(x, x).disparity)


def test_alias_only_files_load_and_mismatched_aliases_fail(tmp_path, mini_preset) -> None:
    state = crocostereo_state(mini_preset)
    canonical = [k for k in state
                 if re.match(r"head\.dpt\.(act_\d_postprocess|scratch\.layer\d_rn)\.", k)]
    alias_only = {k: v for k, v in state.items() if k not in canonical}
    src = tmp_path / "aliases.pth"
    torch.save({"model": alias_only}, src)
    own = import_croco(src).state_dict()
    for key in canonical:
        assert torch.equal(own[key], state[key]), key

    bad = dict(state)
    bad["head.dpt.scratch.layer_rn.1.weight"] = torch.zeros(1)
    with pytest.raises(ValueError, match=r"alias of head\.dpt\.scratch\.layer2_rn\.weight"):
        convert_croco_state_dict(bad)


def test_data_parallel_prefix_is_stripped(tmp_path, mini_preset) -> None:
    state = crocostereo_state(mini_preset)
    src = tmp_path / "dp.pth"
    torch.save({"model": {f"module.{k}": v for k, v in state.items()}}, src)
    own = import_croco(src).state_dict()
    assert torch.equal(own["dec_blocks.7.cross_attn.projv.weight"],
                       state["dec_blocks.7.cross_attn.projv.weight"])


def test_training_file_with_pickled_namespace_needs_trust(tmp_path, mini_preset) -> None:
    src = tmp_path / "train_checkpoint.pth"
    torch.save({"model": crocostereo_state(mini_preset), "optimizer": {}, "epoch": 3,
                "args": argparse.Namespace(lr=3e-5, crop="352x704")}, src)
    for load in (load_model, import_croco):
        with pytest.raises(ValueError, match="UNSAFE.*trust_pickle=True"):
            load(src)
    model = load_model(src, trust_pickle=True)
    assert model.config.hook_style == "crocostereo" and not model.training


@pytest.mark.parametrize("content", [b"", b"not a checkpoint at all" * 10])
def test_corrupt_files_are_not_blamed_on_pickle(tmp_path, content: bytes) -> None:
    path = tmp_path / "broken.pth"
    path.write_bytes(content)
    for trust in (False, True):
        with pytest.raises(ValueError, match="cannot read .*broken.pth") as info:
            load_model(path, trust_pickle=trust)
        assert "UNSAFE" not in str(info.value)  # --trust-pickle would not help


# ------------------------------------------------------------------ CroCo v2 pretrained
def test_croco_v2_pretrained_file_loads(tmp_path) -> None:
    tiny = get_preset("tiny")  # heads come from croco_kwargs, not the width table
    path, state = croco_v2_file(tmp_path, tiny)
    model = load_model(path)
    assert model.config == tiny and model.hooks == (4, 5, 6, 7)
    own = model.state_dict()
    for key, value in state.items():
        assert torch.equal(own[key], value), key
    assert model.metadata["freshly_initialised"] == ["head"]
    assert "CroCo v2 pretrained" in model.metadata["provenance"]


def test_croco_file_errors_name_the_key(tmp_path) -> None:
    tiny = get_preset("tiny")
    path, state = croco_v2_file(tmp_path, tiny)
    kwargs = torch.load(path, weights_only=True)["croco_kwargs"]

    def save(s, name="edited.pth", **extra):
        p = tmp_path / name
        torch.save({"model": s, "croco_kwargs": kwargs, **extra}, p)
        return p

    missing = {k: v for k, v in state.items() if k != "enc_blocks.1.attn.qkv.bias"}
    with pytest.raises(ValueError, match=r"missing keys \[enc_blocks\.1\.attn\.qkv\.bias\]"):
        import_croco(save(missing))
    shaped = {**state, "enc_blocks.0.mlp.fc1.weight": torch.zeros(10, 192)}
    with pytest.raises(ValueError, match=r"enc_blocks\.0\.mlp\.fc1\.weight: file \(10, 192\) "
                                         r"vs model \(768, 192\)"):
        import_croco(save(shaped))
    with pytest.raises(ValueError, match="matches no preset"):
        torch.save({"model": state}, tmp_path / "no_kwargs.pth")  # heads of width 192 unknown
        import_croco(tmp_path / "no_kwargs.pth")
    torch.save({"weights": state}, tmp_path / "other.pth")
    with pytest.raises(ValueError, match="not a CroCo checkpoint"):
        import_croco(tmp_path / "other.pth")
    torch.save({"model": {"backbone.conv.weight": torch.ones(2)}}, tmp_path / "foreign.pth")
    with pytest.raises(ValueError, match="not a CroCo state dict: no patch_embed.proj.weight"):
        import_croco(tmp_path / "foreign.pth")


# ------------------------------------------------------------------ CLI
def _unitt_meta(path) -> dict:
    with safe_open(str(path), framework="pt") as f:
        return json.loads(f.metadata()["unitt"])


def test_cli_import_croco_records_the_licence(tmp_path, mini_preset, capsys) -> None:
    src = tmp_path / "crocostereo.pth"
    state = crocostereo_state(mini_preset)
    torch.save({"model": state}, src)
    out = tmp_path / "converted.safetensors"
    assert main(["import-croco", str(src), "-o", str(out)]) == 0
    assert "CC BY-NC-SA 4.0" in capsys.readouterr().out
    meta = _unitt_meta(out)
    assert meta["licence"] == CROCO_LICENCE and "crocostereo.pth" in meta["provenance"]
    assert meta["hooks"] == [0, 3, 6, 9]
    assert meta["freshly_initialised"] == ["mask_token", "prediction_head"]
    converted = load_model(out).state_dict()
    assert converted.keys() == UniTT(MINI.replace(hook_style="crocostereo")).state_dict().keys()
    for key, value in converted.items():
        assert key.startswith(("mask_token", "prediction_head.")) or torch.equal(value, state[key])


def test_cli_import_croco_pickle_flag(tmp_path, mini_preset, capsys) -> None:
    src = tmp_path / "train.pth"
    torch.save({"model": crocostereo_state(mini_preset), "args": argparse.Namespace(a=1)}, src)
    out = tmp_path / "converted.safetensors"
    assert main(["import-croco", str(src), "-o", str(out)]) == 2
    assert "--trust-pickle" in capsys.readouterr().err and not out.exists()
    assert main(["import-croco", str(src), "-o", str(out), "--trust-pickle"]) == 0
    assert _unitt_meta(out)["licence"] == CROCO_LICENCE


# ------------------------------------------------------------------ the real ViT-B layout
@pytest.mark.slow
def test_real_base_crocostereo_layout_round_trips(tmp_path) -> None:
    state = crocostereo_state(get_preset("base"))
    src = tmp_path / "crocostereo.pth"
    torch.save({"model": state}, src)
    model = import_croco(src)
    assert model.config == get_preset("base").replace(hook_style="crocostereo")
    assert model.hooks == (11, 15, 19, 23)
    own = model.state_dict()
    for key, value in own.items():
        if key in state:
            assert torch.equal(value, state[key]), key
    del state
    out = save_checkpoint(model, tmp_path / "base.safetensors", provenance="p",
                          licence=CROCO_LICENCE)
    assert_same_weights(model, load_model(out))
