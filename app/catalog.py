"""Which checkpoints this server can serve, and how a model id maps to a `load_model` argument."""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

from app.errors import ServiceError
from app.settings import Settings

DEFAULT_ID = "default"
_FILE_SUFFIXES = (".safetensors", ".pth")


@dataclass(frozen=True)
class CheckpointEntry:
    id: str
    source: str  # embedded | configured | job | checkpoints_dir
    path: str | None  # None for the embedded default before it exists, and for random:<preset>
    spec: str | None  # what load_model receives (None = embedded default)
    size_bytes: int | None = None


def embedded_default_path() -> Path:
    from model.checkpoint import DEFAULT_CHECKPOINT

    return Path(DEFAULT_CHECKPOINT)


def checkpoint_preset(path: str) -> str | None:
    """The preset recorded in one of our .safetensors (header only); None for other files."""
    if not path.endswith(".safetensors"):
        return None
    try:
        from safetensors import safe_open

        with safe_open(path, framework="pt") as f:
            meta = json.loads((f.metadata() or {}).get("unitt", "{}"))
        return meta.get("config", {}).get("name")
    except (OSError, ValueError):
        return None


def _entry(id_: str, source: str, path: Path | None, spec: str | None) -> CheckpointEntry:
    size = path.stat().st_size if path is not None and path.is_file() else None
    return CheckpointEntry(id_, source, str(path) if path is not None else None, spec, size)


def list_checkpoints(settings: Settings) -> list[CheckpointEntry]:
    """The embedded default, the configured checkpoint, finished jobs, checkpoints_dir files."""
    default = embedded_default_path()
    entries = [_entry(DEFAULT_ID, "embedded", default if default.is_file() else None, None)]
    if settings.checkpoint:
        path = None if settings.checkpoint.startswith("random:") else Path(settings.checkpoint)
        entries.append(_entry(settings.checkpoint, "configured", path, settings.checkpoint))
    if settings.jobs_dir.is_dir():
        from model.train import EMA_WEIGHTS

        for weights in sorted(settings.jobs_dir.glob("*/model.safetensors")):
            job_id = weights.parent.name
            entries.append(_entry(f"job:{job_id}", "job", weights, str(weights)))
            average = weights.with_name(EMA_WEIGHTS)  # trained with ema_decay
            if average.is_file():
                entries.append(_entry(f"job:{job_id}:ema", "job", average, str(average)))
    if settings.checkpoints_dir.is_dir():
        for path in sorted(settings.checkpoints_dir.iterdir()):
            if path.suffix in _FILE_SUFFIXES and path.is_file():
                entries.append(_entry(f"file:{path.name}", "checkpoints_dir", path, str(path)))
    return entries


def resolve(settings: Settings, model_id: str) -> CheckpointEntry:
    """The entry for `model_id`; 404 naming the valid ids when it is unknown."""
    entries = list_checkpoints(settings)
    for entry in entries:
        if entry.id == model_id:
            return entry
    known = ", ".join(e.id for e in entries)
    raise ServiceError(404, f"unknown model id {model_id!r}; GET /models lists the ids: {known}")
