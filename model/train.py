"""Unified UniTT training: masked left view + full right view, three losses, one loop.

`train(cfg, on_progress)` reads top to bottom: set up (devices, DDP, data, model,
optimiser), resume if asked, then per step: masked forward, losses with the gate,
backward with accumulation, clipping, AdamW + warm-up/cosine, log, validate, checkpoint.
Everything random is derived from (seed, step), so `resume` continues exactly.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import logging
import math
import os
import signal
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

import torch
import torch.distributed as dist
from torch import nn
from torch.optim.swa_utils import AveragedModel, get_ema_multi_avg_fn

from .checkpoint import (
    DEFAULT_CHECKPOINT,
    PROJECT_LICENCE,
    build_model,
    file_sha256,
    load_model,
    save_checkpoint,
)
from .config import get_preset
from .data.batches import BatchPlan, DatasetBatches, SyntheticBatches
from .data.synthetic import check_scene_overrides
from .data.textures import folder_digest
from .layers import emulated_precision
from .losses import LossConfig, unitt_loss
from .masking import MaskingConfig, variable_ratio_mask
from .metrics import disparity_metrics
from .network import UniTT
from .predictor import IMAGENET_MEAN, IMAGENET_STD

logger = logging.getLogger(__name__)

Progress = Callable[[dict], None]


@dataclass
class TrainConfig:
    """Everything one training run depends on (saved inside every checkpoint)."""

    out: str = "runs/unitt"
    preset: str = "tiny"
    init: str | None = None  # CroCo v2 pretrained .pth or one of our checkpoints
    dataset: str = "synthetic"  # or a dataset layout name (model.data.datasets.DATASETS)
    data_root: str | None = None
    texture_dir: str | None = None  # extra textures for the synthetic generator
    max_disparity: float | None = None  # synthetic scenes; None: width / 6
    scenes: dict | list = field(default_factory=dict)  # SyntheticConfig settings, or a mixture
    steps: int = 1000
    batch_size: int = 8
    grad_accum: int = 1
    crop: tuple[int, int] | None = None  # None: the preset's crop
    lr: float = 3e-4
    min_lr: float = 1e-6
    weight_decay: float = 0.05
    betas: tuple[float, float] = (0.9, 0.95)
    warmup_steps: int = 100
    clip_grad: float | None = 1.0
    ema_decay: float = 0.0  # > 0: also keep an exponential moving average of the weights
    precision: str = "bf16"  # fp32 | bf16 | fp16 (CUDA only, with a grad scaler)
    mask_mean: float = 0.25
    mask_std: float = 1.0
    mask_min: float = 0.0
    mask_max: float = 0.5
    disparity: bool = True
    reconstruction: bool = True
    consistency: bool = True
    gate_threshold: float = 0.4  # drop L_disp while tanh(L_recon) > this; >= 1 disables
    seed: int = 0
    device: str = "auto"
    log_every: int = 1
    val_every: int = 0  # 0: validate only at the end
    val_scenes: int = 16
    ckpt_every: int = 100
    threads: int | None = None
    notes: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.crop = tuple(self.crop) if self.crop is not None else get_preset(self.preset).crop
        self.betas = tuple(self.betas)
        if any(c <= 0 or c % 32 for c in self.crop):
            raise ValueError(f"crop {self.crop[0]}x{self.crop[1]} must be positive multiples "
                             "of 32 (an even grid of 16-px tokens); e.g. --crop 192x384")
        if self.precision not in ("fp32", "bf16", "fp16"):
            raise ValueError(f"precision must be fp32, bf16 or fp16, got {self.precision!r}")
        if not 0.0 <= self.ema_decay < 1.0:
            raise ValueError(f"ema_decay must be in [0, 1) (0: no average; e.g. 0.999 averages "
                             f"about the last 1000 steps), got {self.ema_decay}")
        for name in ("steps", "batch_size", "grad_accum", "log_every", "ckpt_every"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        if self.dataset != "synthetic" and not self.data_root:
            raise ValueError(f"dataset {self.dataset!r} needs --data-root DIR")
        if self.scenes and self.dataset != "synthetic":
            raise ValueError(f"scenes sets the synthetic generator, which dataset "
                             f"{self.dataset!r} does not use: drop it or train on synthetic")
        check_scene_overrides(self.scenes)
        MaskingConfig(self.mask_mean, self.mask_std, self.mask_min, self.mask_max)  # validates

    @classmethod
    def from_dict(cls, data: dict) -> TrainConfig:
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(data) - known)
        if unknown:
            raise ValueError(f"unknown training config fields {unknown}; known: {sorted(known)}")
        return cls(**data)

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


def get_lr(step: int, cfg: TrainConfig) -> float:
    """Linear warm-up to cfg.lr, then a half-cycle cosine down to cfg.min_lr."""
    if step < cfg.warmup_steps:
        return cfg.lr * (step + 1) / cfg.warmup_steps
    progress = (step - cfg.warmup_steps) / max(1, cfg.steps - cfg.warmup_steps)
    return cfg.min_lr + (cfg.lr - cfg.min_lr) * 0.5 * (1 + math.cos(math.pi * min(1.0, progress)))


def param_groups(model: nn.Module, weight_decay: float) -> list[dict]:
    """AdamW groups: no weight decay on biases and 1-D parameters (norms)."""
    decay, no_decay = [], []
    for name, p in model.named_parameters():
        if p.requires_grad:
            (no_decay if p.ndim <= 1 or name.endswith(".bias") else decay).append(p)
    return [{"params": decay, "weight_decay": weight_decay},
            {"params": no_decay, "weight_decay": 0.0}]


# ------------------------------------------------------------------ infrastructure
@dataclass
class Dist:
    rank: int = 0
    world_size: int = 1
    local_rank: int = 0

    @property
    def main(self) -> bool:
        return self.rank == 0


def setup_distributed(device_type: str) -> Dist:
    """Join the torchrun process group when launched by torchrun (gloo on CPU, nccl on GPU)."""
    if "RANK" not in os.environ or int(os.environ.get("WORLD_SIZE", "1")) == 1:
        return Dist()
    if not dist.is_initialized():
        dist.init_process_group("nccl" if device_type == "cuda" else "gloo")
    return Dist(dist.get_rank(), dist.get_world_size(), int(os.environ.get("LOCAL_RANK", 0)))


def pick_device(name: str, local_rank: int) -> torch.device:
    if name == "auto":
        name = "cuda" if torch.cuda.is_available() else "cpu"
    if name == "cuda":
        return torch.device("cuda", local_rank)
    return torch.device(name)


class StopRequest:
    """SIGINT/SIGTERM set a flag; the loop saves a checkpoint at the next step boundary."""

    def __init__(self) -> None:
        self.requested = False

    @contextlib.contextmanager
    def installed(self) -> Iterator[StopRequest]:
        def handler(signum, frame):  # noqa: ARG001
            if self.requested:  # a second signal: stop now
                raise KeyboardInterrupt
            self.requested = True

        try:
            old = {s: signal.signal(s, handler) for s in (signal.SIGINT, signal.SIGTERM)}
        except ValueError:  # not the main thread: no signal handling, nothing to restore
            yield self
            return
        try:
            yield self
        finally:
            for s, h in old.items():
                signal.signal(s, h)


def atomic_torch_save(obj: dict, path: Path) -> None:
    tmp = path.with_name(f".{path.name}.tmp")
    torch.save(obj, tmp)
    os.replace(tmp, path)


class JsonlLog:
    """OUT/log.jsonl, one object per line; on resume, lines past the resumed step go."""

    def __init__(self, path: Path, resume_step: int | None) -> None:
        self.path = path
        if resume_step is None:
            path.write_text("")
        elif path.exists():
            keep = [line for line in path.read_text().splitlines()
                    if line.strip() and json.loads(line).get("step", 0) <= resume_step]
            path.write_text("".join(line + "\n" for line in keep))

    def write(self, record: dict) -> None:
        with self.path.open("a") as f:
            f.write(json.dumps(record) + "\n")


# ------------------------------------------------------------------ model and data
def make_model(cfg: TrainConfig) -> UniTT:
    if cfg.init is None:
        return build_model(cfg.preset)
    model = load_model(cfg.init)
    if model.config.name != cfg.preset:
        raise ValueError(f"--init {cfg.init} holds preset {model.config.name!r}, not "
                         f"{cfg.preset!r}; pass --preset {model.config.name}")
    return model


def init_sha256(init: str | None) -> str | None:
    """The sha256 of the file a run starts from (`--init`; None from scratch), which the run
    records so that runs averaged later can be checked to share their start (a path alone
    does not say: the shipped default's file changes with every stage that ships)."""
    if init is None or init.startswith("random:"):
        return None
    return file_sha256(DEFAULT_CHECKPOINT if init == "default" else init)


def make_batches(cfg: TrainConfig, plan: BatchPlan, device: torch.device):
    if cfg.dataset == "synthetic":
        return SyntheticBatches(cfg.crop, plan, device, cfg.texture_dir, cfg.max_disparity,
                                cfg.scenes)
    return DatasetBatches(cfg.dataset, cfg.data_root, cfg.crop, plan)


def normalise(images: torch.Tensor) -> torch.Tensor:
    mean = images.new_tensor(IMAGENET_MEAN).view(1, 3, 1, 1)
    std = images.new_tensor(IMAGENET_STD).view(1, 3, 1, 1)
    return (images - mean) / std


def autocast(device: torch.device, precision: str):
    dtype = {"fp32": None, "bf16": torch.bfloat16, "fp16": torch.float16}[precision]
    return torch.autocast(device.type, dtype=dtype, enabled=dtype is not None)


@torch.no_grad()
def validate(model: UniTT, batches, cfg: TrainConfig, device: torch.device) -> dict[str, float]:
    """Metrics on held-out synthetic scenes (unmasked, as at inference)."""
    model.eval()
    totals: dict[str, float] = {}
    for start in range(0, cfg.val_scenes, cfg.batch_size):
        count = min(cfg.batch_size, cfg.val_scenes - start)
        batch = batches.held_out(count, start)
        with autocast(device, cfg.precision):
            out = model(normalise(batch["left"]), normalise(batch["right"]))
        m = disparity_metrics(out.disparity.float(), batch["disparity"], batch["valid"])
        for k in ("epe", "bad1", "bad2", "bad3"):
            totals[k] = totals.get(k, 0.0) + m[k] * count
    model.train()
    return {k: v / cfg.val_scenes for k, v in totals.items()}


EMA_WEIGHTS = "model-ema.safetensors"


def make_ema(model: UniTT, decay: float) -> AveragedModel | None:
    """An exponential moving average of `model`'s weights (and buffers), or None at decay 0.

    Each step moves the average a (1 - decay) share of the way to the weights, so it spans
    about the last 1 / (1 - decay) steps: the noise of single batches averages out where a
    run's last weights keep it. Its first update copies the weights.
    """
    if not decay:
        return None
    return AveragedModel(model, multi_avg_fn=get_ema_multi_avg_fn(decay), use_buffers=True)


# ------------------------------------------------------------------ the loop
def train(cfg: TrainConfig, on_progress: Progress | None = None, resume: bool = False) -> Path:
    """Train and return the path of the final `model.safetensors` in cfg.out (with
    cfg.ema_decay, the moving average of the weights goes beside it, `model-ema.safetensors`).

    A SIGINT/SIGTERM, or an exception in a step, leaves the last checkpoint intact
    (`OUT/checkpoint.pt`, written atomically); `resume=True` continues from it exactly.
    """
    out_dir = Path(cfg.out)
    ckpt_path = out_dir / "checkpoint.pt"
    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    ddp = setup_distributed("cuda" if cfg.device in ("auto", "cuda") and
                            torch.cuda.is_available() else "cpu")
    device = pick_device(cfg.device, ddp.local_rank)
    if cfg.precision == "fp16" and device.type != "cuda":
        raise ValueError("fp16 training needs CUDA (it uses a grad scaler); on a CPU use bf16 "
                         "where it has bf16 instructions (AVX512-BF16 or AMX), else fp32")
    slow = emulated_precision(device, cfg.precision)
    if slow:
        logger.warning("training precision %s: %s (--precision fp32)", cfg.precision, slow)

    torch.manual_seed(cfg.seed)  # the from-scratch init
    model = make_model(cfg).to(device).train()
    optimizer = torch.optim.AdamW(param_groups(model, cfg.weight_decay), lr=cfg.lr,
                                  betas=cfg.betas)
    scaler = torch.amp.GradScaler("cuda", enabled=cfg.precision == "fp16")
    start_step = 0
    textures = folder_digest(cfg.texture_dir) if cfg.dataset == "synthetic" else None
    started_from = None if resume else init_sha256(cfg.init)  # resumed: the checkpoint's
    ema = make_ema(model, cfg.ema_decay)
    if resume:
        if not ckpt_path.exists():
            raise FileNotFoundError(f"--resume: no checkpoint at {ckpt_path}; start without "
                                    "--resume or point --out at the run to continue")
        state = torch.load(ckpt_path, map_location=device, weights_only=True)
        if state.get("texture_digest", textures) != textures:  # older checkpoints: unknown
            raise ValueError(f"--resume: the texture folder {cfg.texture_dir} is not the one "
                             f"the run in {out_dir} began with (its files have changed), so "
                             "the run would not continue its stream of scenes: restore the "
                             "folder as it was, or start a new run in another --out")
        began_with = state.get("config", {}).get("scenes", {})
        if began_with != cfg.scenes:
            raise ValueError(f"--resume: the run in {out_dir} began with scenes {began_with}, "
                             f"not {cfg.scenes}, so it would not continue its stream of "
                             "scenes: resume with the same scenes, or start a new run in "
                             "another --out")
        averaged = state.get("ema") is not None
        if averaged != (ema is not None):
            again = (f"--ema-decay {state['config']['ema_decay']}" if averaged
                     else "no --ema-decay")
            raise ValueError(f"--resume: the run in {out_dir} began "
                             f"{'with' if averaged else 'without'} an average of its weights "
                             f"and cannot continue {'without' if averaged else 'with'} one: "
                             f"resume with {again}, or start a new run in another --out")
        model.load_state_dict(state["model"])
        if ema is not None:
            ema.load_state_dict(state["ema"])
        optimizer.load_state_dict(state["optimizer"])
        scaler.load_state_dict(state["scaler"])
        start_step = state["step"]
        started_from = state.get("init_sha256")  # None: a run begun before it was recorded
    if ddp.main:
        out_dir.mkdir(parents=True, exist_ok=True)
        (out_dir / "config.json").write_text(json.dumps(cfg.to_dict(), indent=2))
    log = JsonlLog(out_dir / "log.jsonl", start_step if resume else None) if ddp.main else None
    net = (nn.parallel.DistributedDataParallel(model, find_unused_parameters=True)
           if ddp.world_size > 1 else model)  # unused: refinenet4.resConfUnit1, r == 0 heads

    plan = BatchPlan(cfg.batch_size * cfg.grad_accum, cfg.seed, ddp.rank, ddp.world_size)
    batches = make_batches(cfg, plan, device)
    masking = MaskingConfig(cfg.mask_mean, cfg.mask_std, cfg.mask_min, cfg.mask_max)
    losses = LossConfig(disparity=cfg.disparity, reconstruction=cfg.reconstruction,
                        consistency=cfg.consistency, gate_threshold=cfg.gate_threshold)
    use_mask = cfg.reconstruction or cfg.consistency  # (a) "disparity only": no masking

    def save(step: int) -> None:
        if ddp.main:
            atomic_torch_save({"model": model.state_dict(), "optimizer": optimizer.state_dict(),
                               "scaler": scaler.state_dict(), "step": step,
                               "config": cfg.to_dict(), "model_config": model.config.to_dict(),
                               "texture_digest": textures, "init_sha256": started_from,
                               "ema": None if ema is None else ema.state_dict(),
                               "rng": torch.get_rng_state()},
                              ckpt_path)

    step = start_step
    with StopRequest().installed() as stop:
        while step < cfg.steps and not stop.requested:
            tic = time.perf_counter()
            lr = get_lr(step, cfg)
            for group in optimizer.param_groups:
                group["lr"] = lr
            full = batches(step)  # (B * grad_accum) samples, derived from the step
            gen = torch.Generator().manual_seed(cfg.seed * 1_000_003 + step)
            parts_sum: dict[str, float] = {}
            for micro in range(cfg.grad_accum):
                sl = slice(micro * cfg.batch_size, (micro + 1) * cfg.batch_size)
                batch = {k: v[sl].to(device, non_blocking=True) for k, v in full.items()}
                left, right = normalise(batch["left"]), normalise(batch["right"])
                mask = ratio = None
                if use_mask:
                    mask, ratio = variable_ratio_mask(
                        left.shape[0], model.num_tokens(*cfg.crop), masking, gen, device)
                with autocast(device, cfg.precision):
                    out = net(left, right, mask, return_features=cfg.consistency)
                    loss, parts = unitt_loss(out, {**batch, "left": left}, losses,
                                             model.config.patch_size)
                scaler.scale(loss / cfg.grad_accum).backward()
                parts["mask_ratio"] = ratio or 0.0
                for k, v in parts.items():
                    parts_sum[k] = parts_sum.get(k, 0.0) + v / cfg.grad_accum
            if cfg.clip_grad:
                scaler.unscale_(optimizer)
                parts_sum["grad_norm"] = float(
                    nn.utils.clip_grad_norm_(model.parameters(), cfg.clip_grad))
            scaler.step(optimizer)
            scaler.update()
            optimizer.zero_grad(set_to_none=True)
            if ema is not None:
                ema.update_parameters(model)
            step += 1

            elapsed = time.perf_counter() - tic
            record = {"step": step, "total_steps": cfg.steps, **parts_sum, "lr": lr,
                      "pairs_per_s": plan.batch_size * ddp.world_size / elapsed}
            if (cfg.val_every and step % cfg.val_every == 0 or step == cfg.steps) and \
                    isinstance(batches, SyntheticBatches):
                record["val"] = validate(model, batches, cfg, device)
                if ema is not None:
                    record["val_ema"] = validate(ema.module, batches, cfg, device)
            if log is not None and (step % cfg.log_every == 0 or "val" in record):
                log.write(record)
            if on_progress is not None and ddp.main:
                on_progress(record)
            if step % cfg.ckpt_every == 0 or step == cfg.steps:
                save(step)
        if stop.requested and step < cfg.steps:
            save(step)
            raise KeyboardInterrupt(f"stopped at step {step}; resume with --resume")

    final = out_dir / "model.safetensors"
    if ddp.main:
        provenance = (f"unitt train: preset {cfg.preset}, dataset {cfg.dataset}, {cfg.steps} "
                      f"steps x {plan.batch_size * ddp.world_size} pairs, seed {cfg.seed}")
        save_checkpoint(model, final, provenance=provenance, licence=PROJECT_LICENCE,
                        train_config=cfg.to_dict(), init_sha256=started_from)
        if ema is not None:
            save_checkpoint(ema.module, out_dir / EMA_WEIGHTS,
                            provenance=f"{provenance}; moving average, decay {cfg.ema_decay}",
                            licence=PROJECT_LICENCE, train_config=cfg.to_dict(),
                            init_sha256=started_from)
    if ddp.world_size > 1:
        dist.barrier()
    return final
