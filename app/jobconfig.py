"""A job request -> the trainer's config: paths kept under the data root, checkpoint ids
resolved, and everything checked by the trainer's own `TrainConfig` (so errors are 422s)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from app.catalog import checkpoint_preset, resolve
from app.errors import ServiceError
from app.schemas import JobRequest
from app.settings import Settings


def trainer_config(settings: Settings, request: JobRequest, job_dir: Path) -> dict[str, Any]:
    """The trainer's config for `request`, checked by the trainer's own TrainConfig (422)."""
    from model.data.datasets import DATASETS
    from model.train import TrainConfig

    config = request.model_dump(mode="json", exclude={"gpus"}, exclude_none=True)
    if request.dataset != "synthetic" and request.dataset not in DATASETS:
        raise ServiceError(
            422,
            f"unknown dataset {request.dataset!r}; use 'synthetic' or one "
            f"of {sorted(DATASETS)} with data_root",
        )
    if request.dataset != "synthetic" and request.data_root is None:
        raise ServiceError(
            422,
            f"dataset {request.dataset!r} needs data_root: its folder under "
            f"the server's data root ({settings.data_root.resolve()})",
        )
    for key in ("data_root", "texture_dir"):
        given = getattr(request, key)
        if given is not None:
            config[key] = _under_data_root(settings, key, given)
    if request.init is not None:
        config.update(_init_fields(settings, request.init, request.preset))
    if request.gpus > 1:
        import torch

        available = torch.cuda.device_count()
        if request.gpus > available:
            raise ServiceError(422, f"gpus={request.gpus} but this server has {available} GPU(s)")
    try:
        TrainConfig.from_dict({**config, "out": str(job_dir)})
    except (ValueError, TypeError, KeyError) as exc:
        raise ServiceError(422, f"invalid training config: {exc}") from None
    return config


def _init_fields(settings: Settings, init: str, preset: str | None) -> dict[str, Any]:
    """`init` is a checkpoint id; the trainer gets its path (and its preset if none given)."""
    try:
        entry = resolve(settings, init)
    except ServiceError as exc:  # a bad field value, not a missing resource
        raise ServiceError(422, f"init: {exc.detail}") from None
    if entry.spec is not None and entry.spec.startswith("random:"):
        return {"init": None, "preset": preset or entry.spec.split(":", 1)[1]}
    if entry.path is None:
        raise ServiceError(422, f"init {init!r}: the embedded default checkpoint is missing")
    fields: dict[str, Any] = {"init": entry.path}
    preset = preset or checkpoint_preset(entry.path)
    if preset:
        fields["preset"] = preset
    return fields


def _under_data_root(settings: Settings, key: str, given: str) -> str:
    """`given` resolved inside the data root; 422 for '..', absolute escapes, symlinks out."""
    root = settings.data_root.resolve()
    path = Path(given)
    if "\x00" in given or ".." in path.parts:
        raise ServiceError(
            422,
            f"{key} {given!r} must not contain '..'; give a folder "
            f"relative to the data root ({root})",
        )
    full = (root / path).resolve()
    if not full.is_relative_to(root):
        raise ServiceError(
            422,
            f"{key} {given!r} is outside the data root; give a folder "
            f"relative to the data root ({root})",
        )
    if not full.is_dir():
        raise ServiceError(422, f"{key} {given!r} is not a folder under the data root ({root})")
    return str(full)
