"""Request options and response bodies of the HTTP API (pydantic models, shown in /docs)."""

from __future__ import annotations

from datetime import datetime
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, model_validator

SEED_MAX = 2**31 - 1
MAX_RATIO = 0.9
JobState = Literal["queued", "running", "succeeded", "failed", "cancelled", "interrupted"]
JOB_STATES: tuple[str, ...] = JobState.__args__  # type: ignore[attr-defined]


class ErrorResponse(BaseModel):
    detail: str = Field(description="What was wrong and how to fix it.")


# -- inference options -------------------------------------------------------------------------
class _Options(BaseModel):
    model_config = ConfigDict(extra="forbid")
    seed: int = Field(0, ge=0, le=SEED_MAX, description="Which tokens are masked.")


class PredictOptions(_Options):
    max_side: int | None = Field(
        None,
        ge=32,
        le=16384,
        description="Downscale so the long side is at most this many px "
        "first; disparity is scaled back to input pixels.",
    )
    tile_overlap: float | None = Field(
        None,
        ge=0.0,
        le=MAX_RATIO,
        description="Overlap of neighbouring tiles (server default 0.7).",
    )
    mask_ratio: float = Field(
        0.0, ge=0.0, le=MAX_RATIO, description="Share of left tokens masked before inference."
    )
    refine: bool | None = Field(
        None,
        description="Refine the disparity by edge-aware local matching at the input "
        "resolution (server default UNITT_REFINE, off); the uncertainty stays the network's.",
    )


class ReconstructOptions(_Options):
    mask_ratio: float = Field(0.5, ge=0.0, le=MAX_RATIO, description="Share of left tokens masked.")


class PredictQuery(BaseModel):
    """The same options as query parameters (a body field of the same name wins)."""

    max_side: int | None = Field(None, ge=32, le=16384)
    tile_overlap: float | None = Field(None, ge=0.0, le=MAX_RATIO)
    mask_ratio: float | None = Field(None, ge=0.0, le=MAX_RATIO)
    seed: int | None = Field(None, ge=0, le=SEED_MAX)
    refine: bool | None = None


class ReconstructQuery(BaseModel):
    mask_ratio: float | None = Field(None, ge=0.0, le=MAX_RATIO)
    seed: int | None = Field(None, ge=0, le=SEED_MAX)


# -- inference responses -----------------------------------------------------------------------
class ArrayPayload(BaseModel):
    dtype: str
    shape: list[int]
    npy_base64: str = Field(
        description="base64 of a .npy file: numpy.load(io.BytesIO(b64decode(s)))."
    )


class Stats(BaseModel):
    min: float | None
    max: float | None
    mean: float | None


class _Envelope(BaseModel):
    model: str = Field(description="Id of the model that answered (see /models).")
    width: int
    height: int
    elapsed_ms: float = Field(description="Server time from decoded images to encoded answer.")


class DisparityResponse(_Envelope):
    disparity: ArrayPayload = Field(description="(H, W) float32 px; x_right = x_left - d.")
    stats: Stats
    preview_png_base64: str = Field(description="Colour map of the disparity.")


class UncertaintyResponse(_Envelope):
    uncertainty: ArrayPayload = Field(description="(H, W) float32 Laplacian scale, px.")
    stats: Stats
    preview_png_base64: str


class ReconstructResponse(_Envelope):
    mask_ratio: float
    seed: int
    masked_left_png_base64: str
    reconstruction_png_base64: str
    token_mask: ArrayPayload = Field(description="(H/16, W/16) bool, True = masked.")
    masked_patches: int
    mse: float | None = Field(description="MSE over masked patches (None when none is masked).")


# -- health and models -------------------------------------------------------------------------
class Health(BaseModel):
    status: Literal["ok"] = "ok"


class Ready(BaseModel):
    status: Literal["ready"] = "ready"
    model: str


class ModelInfo(BaseModel):
    model_config = ConfigDict(protected_namespaces=())
    id: str
    preset: str | None
    params: int | None
    licence: str | None
    provenance: str | None
    path: str | None
    sha256: str | None
    device: str
    loaded_at: datetime
    metadata: dict[str, Any]


class CheckpointInfo(BaseModel):
    id: str
    source: str
    path: str | None
    size_bytes: int | None
    active: bool


class ModelsResponse(BaseModel):
    active: ModelInfo | None
    loading_error: str | None
    checkpoints: list[CheckpointInfo]
    presets: dict[str, dict[str, Any]]


class ActivateRequest(BaseModel):
    model_config = ConfigDict(extra="forbid", protected_namespaces=())
    model: str = Field(description="A checkpoint id from GET /models, e.g. 'job:<id>'.")


# -- training jobs -----------------------------------------------------------------------------
class JobRequest(BaseModel):
    """A training run. The fields are the trainer's config (`model.train.TrainConfig`); a field
    left out (null) takes the trainer's default. Paths are relative to the server's data root."""

    model_config = ConfigDict(extra="forbid")
    preset: str | None = Field(
        None,
        description="Preset to train (see /models); default: the "
        "init checkpoint's, else the trainer's.",
    )
    init: str | None = Field(None, description="Checkpoint id from GET /models to start from.")
    dataset: str = Field(
        "synthetic",
        description="'synthetic' or a dataset layout (sceneflow, "
        "kitti2012, kitti2015, eth3d, middlebury, folder).",
    )
    data_root: str | None = Field(
        None,
        description="The dataset's folder, under the server's "
        "data root (UNITT_DATA_ROOT); needed unless synthetic.",
    )
    texture_dir: str | None = Field(
        None, description="Images for synthetic textures, under the data root."
    )
    scenes: dict[str, bool | int | float] | list[dict[str, bool | int | float]] | None = Field(
        None,
        description="Synthetic generator settings (model.data.synthetic.SyntheticConfig), "
        'e.g. {"min_layers": 6, "thin_prob": 0.35}, or a list of them to mix: sample i '
        "comes from entry i mod the list's length.",
    )
    steps: int | None = Field(None, ge=1, le=10_000_000)
    batch_size: int | None = Field(None, ge=1, le=1024)
    grad_accum: int | None = Field(None, ge=1, le=1024)
    crop: tuple[int, int] | None = Field(None, description="Training crop [H, W], multiples of 32.")
    lr: float | None = Field(None, gt=0.0, le=1.0)
    warmup_steps: int | None = Field(None, ge=0, le=10_000_000)
    ema_decay: float | None = Field(
        None,
        ge=0.0,
        lt=1.0,
        description="Keep a moving average of the weights too (e.g. 0.999: about the last "
        "1000 steps); /models then offers it as job:<id>:ema.",
    )
    precision: Literal["fp32", "bf16", "fp16"] | None = None
    mask_mean: float | None = Field(None, ge=0.0, le=1.0)
    mask_std: float | None = Field(None, ge=0.0, le=10.0)
    mask_min: float | None = Field(None, ge=0.0, le=MAX_RATIO)
    mask_max: float | None = Field(None, ge=0.0, le=MAX_RATIO)
    disparity: bool | None = Field(None, description="Disparity loss on/off.")
    reconstruction: bool | None = Field(None, description="Reconstruction loss on/off.")
    consistency: bool | None = Field(None, description="Feature-consistency loss on/off.")
    gate_threshold: float | None = Field(None, ge=0.0, le=10.0)
    seed: int | None = Field(None, ge=0, le=SEED_MAX)
    log_every: int | None = Field(None, ge=1, le=1_000_000)
    val_every: int | None = Field(None, ge=0, le=1_000_000)
    ckpt_every: int | None = Field(None, ge=1, le=1_000_000)
    threads: int | None = Field(None, ge=1, le=512, description="CPU threads of the trainer.")
    gpus: int = Field(1, ge=1, le=64, description="More than 1 runs the trainer under torchrun.")

    @model_validator(mode="after")
    def _check(self) -> JobRequest:
        for side in self.crop or ():
            if side < 32 or side > 4096 or side % 32:
                raise ValueError(
                    f"crop sides must be multiples of 32 from 32 to 4096, got {list(self.crop)}"
                )
        if (
            self.mask_min is not None
            and self.mask_max is not None
            and self.mask_min > self.mask_max
        ):
            raise ValueError(
                f"mask_min ({self.mask_min}) must not exceed mask_max ({self.mask_max})"
            )
        if (self.disparity, self.reconstruction, self.consistency) == (False, False, False):
            raise ValueError(
                "switch on at least one loss: disparity, reconstruction or consistency"
            )
        return self


class JobCreated(BaseModel):
    id: str


class JobInfo(BaseModel):
    id: str
    state: JobState
    config: dict[str, Any]
    step: int | None
    total_steps: int | None
    progress: float = Field(description="step / total_steps, 0 to 1.")
    losses: dict[str, float | None] = Field(description="Latest total loss and its terms.")
    metrics: dict[str, float | None] = Field(
        description="Latest training metrics (epe, bad1, ...)."
    )
    validation: dict[str, Any] | None = Field(description="Latest held-out metrics, if any.")
    validation_ema: dict[str, Any] | None = Field(
        None, description="The same for the moving average of the weights (ema_decay), if any."
    )
    lr: float | None
    pairs_per_s: float | None
    created_at: datetime
    started_at: datetime | None
    finished_at: datetime | None
    error: str | None
    exit_code: int | None
    attempts: int
    cancel_requested: bool
    resumable: bool
    model_id: str | None = Field(description="Checkpoint id to activate once succeeded.")


class JobList(BaseModel):
    jobs: list[JobInfo]


class JobLog(BaseModel):
    id: str
    entries: list[dict[str, Any]] = Field(description="The last logged training steps (log.jsonl).")
    output: str = Field(description="The tail of the trainer's stdout and stderr.")
