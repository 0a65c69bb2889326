"""Service settings, read from `UNITT_*` environment variables (pydantic-settings)."""

from __future__ import annotations

import shlex
from pathlib import Path
from typing import Literal

from pydantic import Field, SecretStr, field_validator
from pydantic_settings import BaseSettings, SettingsConfigDict

_REPO_ROOT = Path(__file__).resolve().parents[1]


def _default_static_dir() -> Path:
    """`static/` next to the `app` package (source checkout, Docker), else under the cwd."""
    beside = _REPO_ROOT / "static"
    return beside if beside.is_dir() else Path.cwd() / "static"


class Settings(BaseSettings):
    """Everything an operator can tune. Each field `foo` is read from `UNITT_FOO`."""

    model_config = SettingsConfigDict(env_prefix="UNITT_", extra="ignore")

    checkpoint: str | None = Field(
        None,
        description="Checkpoint to serve: a .safetensors/.pth path or 'random:<preset>'; "
        "None = the embedded default model.",
    )
    device: Literal["auto", "cpu", "cuda"] = "auto"
    precision: Literal["fp32", "fp16", "bf16"] = "fp32"
    compile: bool = Field(
        False,
        description="torch.compile the tile batches with weight freezing (model.Predictor "
        "compile=True): the default model's pair 10-20% faster in bf16 on CPU, after a "
        "compile at load time of 10-60 s; needs a C++ compiler (not in the Docker image).",
    )
    tile_overlap: float = Field(0.7, ge=0.0, le=0.9, description="Default tile overlap.")
    refine: bool = Field(
        False,
        description="Default for the refine option: refine the disparity by edge-aware "
        "local matching (model.refine; ~1 s per 741x500 pair on 2 CPU cores).",
    )
    max_side: int | None = Field(None, ge=32, description="Default cap on the long image side.")
    tile_size: tuple[int, int] | None = Field(
        None,
        description="Inference tile [H, W], multiples of 32; None = the model's training crop.",
    )
    max_upload_mb: float = Field(20.0, gt=0, description="Largest accepted image file, in MB.")
    max_pixels: int = Field(4_000_000, gt=0, description="Largest accepted image, in pixels (W*H).")
    queue_size: int = Field(
        8, ge=0, description="Requests that may wait for a free inference thread."
    )
    inference_threads: int = Field(1, ge=1, description="Requests computed at the same time.")
    retry_after_s: int = Field(
        2, ge=1, description="Retry-After sent with 503 when the queue is full."
    )
    warmup: bool = Field(True, description="Run one small inference before reporting ready.")
    data_root: Path = Field(
        Path("data"), description="Training datasets must lie under this folder."
    )
    jobs_dir: Path = Field(
        Path("jobs"), description="Job state (SQLite), logs and job checkpoints."
    )
    checkpoints_dir: Path = Field(
        Path("checkpoints"), description="Extra .safetensors offered by /models."
    )
    api_token: SecretStr | None = Field(
        None, description="Bearer token for /jobs; None disables jobs."
    )
    train_command: str | None = Field(
        None,
        description="Command a job runs, followed by --config/--out [--resume]; default: this "
        "Python's `-m model.cli train` (under torch.distributed.run when a job has gpus > 1).",
    )
    max_running_jobs: int = Field(1, ge=1, description="Jobs that may train at the same time.")
    cancel_grace_s: float = Field(30.0, gt=0, description="SIGTERM-to-SIGKILL delay on cancel.")
    host: str = "127.0.0.1"
    port: int = Field(7860, ge=1, le=65535)
    ui: bool = Field(True, description="Mount the Gradio UI at /ui.")
    static_dir: Path = Field(default_factory=_default_static_dir)
    log_level: Literal["critical", "error", "warning", "info", "debug"] = "info"

    @field_validator("checkpoint", "api_token", "train_command", mode="before")
    @classmethod
    def _empty_is_none(cls, value: object) -> object:
        return None if isinstance(value, str) and not value.strip() else value

    @property
    def max_upload_bytes(self) -> int:
        return int(self.max_upload_mb * 1024 * 1024)

    @property
    def token(self) -> str | None:
        return self.api_token.get_secret_value() if self.api_token else None

    def train_argv(self) -> list[str]:
        return shlex.split(self.train_command or "")
