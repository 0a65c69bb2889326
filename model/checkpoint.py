"""All weight handling: our safetensors format, CroCo v2 / CroCo-Stereo import, loading.

Our format: a `.safetensors` file whose metadata holds one JSON document under "unitt":
{"format": 1, "config": ModelConfig fields, "hooks": [...], "provenance": str,
"licence": str, ...}. Foreign `.pth` files are read with `weights_only=True`; files that
hold pickled Python objects load only when the caller passes `trust_pickle=True`.
"""

from __future__ import annotations

import hashlib
import json
import pickle
import re
from pathlib import Path

import torch
from safetensors import safe_open
from safetensors.torch import save as safetensors_bytes
from torch import Tensor

from .config import PRESETS, ModelConfig, get_preset
from .data.io import atomic_write_bytes
from .network import UniTT

FORMAT_VERSION = 1
WEIGHTS_DIR = Path(__file__).parent / "weights"
DEFAULT_CHECKPOINT = WEIGHTS_DIR / "default.safetensors"
CROCO_LICENCE = ("CC BY-NC-SA 4.0 (CroCo v2 / CroCo-Stereo weights by NAVER LABS Europe; "
                 "non-commercial)")
PROJECT_LICENCE = "MIT (trained from scratch by this project)"

# Released CroCo-Stereo state dicts hold each of these tensors twice, under two names.
_ALIASES = [
    (re.compile(r"^head\.dpt\.scratch\.layer_rn\.(\d)\.(.*)$"),
     lambda m: f"head.dpt.scratch.layer{int(m[1]) + 1}_rn.{m[2]}"),
    (re.compile(r"^head\.dpt\.act_postprocess\.(\d)\.(.*)$"),
     lambda m: f"head.dpt.act_{int(m[1]) + 1}_postprocess.{m[2]}"),
]
# Heads per width in the released CroCo v2 models (shapes do not tell the head count).
_CROCO_HEADS = {"enc": {768: 12, 1024: 16}, "dec": {512: 16, 768: 12}}


def build_model(preset: str | ModelConfig) -> UniTT:
    """A randomly initialised network of a preset name or an explicit config."""
    config = get_preset(preset) if isinstance(preset, str) else preset
    model = UniTT(config)
    model.metadata = _metadata(model, provenance="random initialisation", licence=PROJECT_LICENCE)
    return model


def _metadata(model: UniTT, **info: object) -> dict:
    return {"preset": model.config.name, "hooks": list(model.config.hooks),
            "params": sum(p.numel() for p in model.parameters()),
            "config": model.config.to_dict(), **info}


def file_sha256(path: str | Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def save_checkpoint(model: UniTT, path: str | Path, *, provenance: str, licence: str,
                    dtype: torch.dtype | None = None, **extra: object) -> Path:
    """Write weights + metadata atomically (temp file in the same folder, then rename)."""
    path = Path(path)
    if path.suffix != ".safetensors":
        raise ValueError(f"checkpoint path must end in .safetensors, got {path}")
    state = {k: (v.to(dtype) if dtype is not None and v.is_floating_point() else v)
             .detach().contiguous().cpu() for k, v in model.state_dict().items()}
    meta = {"format": FORMAT_VERSION, "config": model.config.to_dict(),
            "hooks": list(model.config.hooks), "provenance": provenance, "licence": licence,
            **extra}
    path.parent.mkdir(parents=True, exist_ok=True)
    # in memory, then written like every other file (the umask's mode, not safetensors' 0600)
    atomic_write_bytes(path, safetensors_bytes(state, metadata={"unitt": json.dumps(meta)}))
    return path


def load_state_strict(model: UniTT, state: dict[str, Tensor], allow_missing: tuple[str, ...] = ()
                      ) -> list[str]:
    """Copy `state` into `model` key by key with shape checks; say exactly what is wrong.

    Keys starting with one of `allow_missing` may be absent (they keep their fresh init);
    returns the list of such keys.
    """
    own = model.state_dict()
    missing = sorted(k for k in own if k not in state)
    unexpected = sorted(k for k in state if k not in own)
    mis_shaped = sorted(f"{k}: file {tuple(state[k].shape)} vs model {tuple(own[k].shape)}"
                        for k in own if k in state and state[k].shape != own[k].shape)
    not_allowed = [k for k in missing if not k.startswith(allow_missing)]
    problems = []
    if not_allowed:
        problems.append(f"missing keys {_abbrev(not_allowed)}")
    if unexpected:
        problems.append(f"unexpected keys {_abbrev(unexpected)}")
    if mis_shaped:
        problems.append(f"mis-shaped keys {_abbrev(mis_shaped)}")
    if problems:
        raise ValueError(f"checkpoint does not fit preset {model.config.name!r}: "
                         + "; ".join(problems))
    with torch.no_grad():
        for k, v in state.items():
            own[k].copy_(v)
    return missing


def _abbrev(items: list[str], limit: int = 8) -> str:
    more = f" ... and {len(items) - limit} more" if len(items) > limit else ""
    return "[" + ", ".join(items[:limit]) + "]" + more


def read_safetensors(path: str | Path) -> UniTT:
    """Load one of our `.safetensors` checkpoints (strict)."""
    path = Path(path)
    with safe_open(str(path), framework="pt") as f:
        raw = (f.metadata() or {}).get("unitt")
        if raw is None:
            raise ValueError(f"{path} has no UniTT metadata; convert foreign weights with "
                             "`unitt import-croco`")
        meta = json.loads(raw)
        state = {k: f.get_tensor(k) for k in f.keys()}
    model = UniTT(ModelConfig.from_dict(meta["config"]))
    load_state_strict(model, {k: v.float() for k, v in state.items()})
    model.metadata = _metadata(model, provenance=meta.get("provenance", ""),
                               licence=meta.get("licence", ""), path=str(path),
                               sha256=file_sha256(path),
                               **{k: v for k, v in meta.items()
                                  if k not in ("config", "hooks", "provenance", "licence")})
    return model


def read_torch_file(path: str | Path, trust_pickle: bool = False) -> dict:
    """torch.load with weights_only=True unless the caller explicitly trusts the file."""
    try:
        return torch.load(path, map_location="cpu", weights_only=not trust_pickle)
    except (pickle.UnpicklingError, RuntimeError, AttributeError, EOFError) as exc:
        # Only the weights-only unpickler refusing a class means "pickled objects"; anything
        # else is a corrupt or foreign file, and --trust-pickle would not help.
        text = str(exc).lower()
        refused = "weights only load failed" in text and ("global" in text or "class" in text)
        if trust_pickle or not refused:
            raise ValueError(f"cannot read {path} as a PyTorch checkpoint: {exc}") from exc
        raise ValueError(
            f"{path} holds pickled Python objects (e.g. an upstream training `args` Namespace), "
            "which torch.load can only read with weights_only=False. That is UNSAFE: it can run "
            "arbitrary code from the file. If you trust this file, pass trust_pickle=True "
            "(CLI: --trust-pickle)."
        ) from exc


def _infer_croco_config(state: dict[str, Tensor], kwargs: dict | None) -> ModelConfig:
    """Match a CroCo state dict (and its croco_kwargs, if any) to a preset row."""
    needed = ("patch_embed.proj.weight", "decoder_embed.weight", "enc_blocks.0.", "dec_blocks.0.")
    absent = [k for k in needed if not any(key.startswith(k) for key in state)]
    if absent:
        raise ValueError(f"not a CroCo state dict: no {', '.join(absent)} keys")
    enc_dim = state["patch_embed.proj.weight"].shape[0]
    dec_dim = state["decoder_embed.weight"].shape[0]
    enc_depth = 1 + max(int(k.split(".")[1]) for k in state if k.startswith("enc_blocks."))
    dec_depth = 1 + max(int(k.split(".")[1]) for k in state if k.startswith("dec_blocks."))
    kwargs = kwargs or {}
    enc_heads = kwargs.get("enc_num_heads", _CROCO_HEADS["enc"].get(enc_dim))
    dec_heads = kwargs.get("dec_num_heads", _CROCO_HEADS["dec"].get(dec_dim))
    layout = (enc_dim, enc_depth, enc_heads, dec_dim, dec_depth, dec_heads)
    for cfg in PRESETS.values():
        if (cfg.enc_dim, cfg.enc_depth, cfg.enc_heads, cfg.dec_dim, cfg.dec_depth,
                cfg.dec_heads) == layout:
            stereo = any(k.startswith("head.dpt.") for k in state)
            return cfg.replace(hook_style="crocostereo" if stereo else "unitt")
    raise ValueError(f"CroCo layout (enc dim/depth/heads, dec dim/depth/heads) = {layout} "
                     f"matches no preset; known: {', '.join(PRESETS)}")


def convert_croco_state_dict(state: dict[str, Tensor]) -> dict[str, Tensor]:
    """Map a CroCo v2 / CroCo-Stereo state dict onto our key names.

    Strips DataParallel `module.` prefixes and folds the alias keys of released
    CroCo-Stereo files into their canonical names, asserting both copies agree in shape.
    """
    out: dict[str, Tensor] = {}
    aliases: dict[str, Tensor] = {}
    for key, value in state.items():
        key = key.removeprefix("module.")
        for pattern, canonical in _ALIASES:
            m = pattern.match(key)
            if m:
                aliases[canonical(m)] = value
                break
        else:
            out[key] = value
    for key, value in aliases.items():
        if key in out:
            if out[key].shape != value.shape:
                raise ValueError(f"alias of {key} has shape {tuple(value.shape)}, "
                                 f"canonical copy {tuple(out[key].shape)}")
        else:
            out[key] = value
    return out


def import_croco(path: str | Path, trust_pickle: bool = False) -> UniTT:
    """Load a released CroCo v2 pretrained or CroCo-Stereo `.pth` file strictly.

    CroCo v2 pretraining files carry no DPT head (it keeps its fresh init); CroCo-Stereo
    files carry no mask token or reconstruction head (those keep theirs).
    """
    raw = read_torch_file(path, trust_pickle)
    if not isinstance(raw, dict) or "model" not in raw:
        raise ValueError(f"{path} is not a CroCo checkpoint: expected a dict with a 'model' "
                         "state dict (and 'croco_kwargs' for pretraining files)")
    state = convert_croco_state_dict(raw["model"])
    config = _infer_croco_config(state, raw.get("croco_kwargs"))
    model = UniTT(config)
    fresh = load_state_strict(model, state, allow_missing=("head.", "mask_token",
                                                           "prediction_head."))
    kind = "CroCo-Stereo" if config.hook_style == "crocostereo" else "CroCo v2 pretrained"
    model.metadata = _metadata(model, provenance=f"{kind} weights imported from {Path(path).name}",
                               licence=CROCO_LICENCE, path=str(path),
                               freshly_initialised=sorted({k.split(".")[0] for k in fresh}))
    return model


def load_model(path_or_name: str | Path | None = None, trust_pickle: bool = False) -> UniTT:
    """The network for a checkpoint path or name, in eval mode.

    - None or "default": the embedded default model shipped in `model/weights/`;
    - "random:PRESET": a randomly initialised preset (tests, training from scratch);
    - a `.safetensors` file of ours; a training state `.pt` written by `unitt train`;
    - a CroCo v2 / CroCo-Stereo `.pth` (CC BY-NC-SA 4.0 weights, non-commercial).
    """
    if path_or_name is None or str(path_or_name) == "default":
        if not DEFAULT_CHECKPOINT.exists():
            raise FileNotFoundError(f"the embedded default checkpoint {DEFAULT_CHECKPOINT} is "
                                    "missing; reinstall the package or pass a checkpoint path")
        model = read_safetensors(DEFAULT_CHECKPOINT)
    elif str(path_or_name).startswith("random:"):
        model = build_model(str(path_or_name).split(":", 1)[1])
    else:
        path = Path(path_or_name)
        if not path.is_file():
            raise FileNotFoundError(f"checkpoint {path} does not exist; give a .safetensors, "
                                    "a .pt from `unitt train`, a CroCo .pth, 'default' or "
                                    f"'random:PRESET' (presets: {', '.join(PRESETS)})")
        if path.suffix == ".safetensors":
            model = read_safetensors(path)
        else:
            model = _load_torch_checkpoint(path, trust_pickle)
    return model.eval()


def _load_torch_checkpoint(path: Path, trust_pickle: bool) -> UniTT:
    raw = read_torch_file(path, trust_pickle)
    if isinstance(raw, dict) and "model_config" in raw:  # a training state of ours
        model = UniTT(ModelConfig.from_dict(raw["model_config"]))
        load_state_strict(model, raw["model"])
        model.metadata = _metadata(model, provenance=f"training state {path} (step "
                                   f"{raw.get('step')})", licence=PROJECT_LICENCE, path=str(path),
                                   init_sha256=raw.get("init_sha256"))
        return model
    return import_croco(path, trust_pickle)
