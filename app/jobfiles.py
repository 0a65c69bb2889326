"""What a job leaves on disk: its config, the trainer's log.jsonl, output, checkpoints."""

from __future__ import annotations

import json
import math
import os
from pathlib import Path
from typing import Any

CONFIG = "job_config.json"  # ours; the trainer writes its effective config to config.json
LOG = "log.jsonl"
OUTPUT = "output.log"
CHECKPOINT = "checkpoint.pt"
WEIGHTS = "model.safetensors"

_LOSS_TERMS = ("loss", "disparity", "reconstruction", "consistency")
_NOT_METRICS = {"step", "total_steps", "lr", "pairs_per_s", "val"}


def clean(value: Any) -> Any:
    """JSON-safe copy: NaN/inf (a diverged loss) become None."""
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, dict):
        return {str(k): clean(v) for k, v in value.items()}
    if isinstance(value, list):
        return [clean(v) for v in value]
    return value


def _tail_bytes(path: Path, max_bytes: int) -> bytes:
    try:
        with path.open("rb") as f:
            f.seek(0, os.SEEK_END)
            size = f.tell()
            f.seek(max(size - max_bytes, 0))
            return f.read()
    except FileNotFoundError:
        return b""


def log_entries(job_dir: Path, tail: int = 200) -> list[dict[str, Any]]:
    """The last `tail` parseable lines of log.jsonl (a half-written last line is skipped)."""
    lines = (
        _tail_bytes(job_dir / LOG, 64 * 1024 + tail * 1024).decode("utf-8", "replace").splitlines()
    )
    entries = []
    for line in lines[-(tail + 1) :]:
        try:
            entry = json.loads(line)
        except json.JSONDecodeError:
            continue
        if isinstance(entry, dict):
            entries.append(clean(entry))
    return entries[-tail:]


def last_entry(job_dir: Path) -> dict[str, Any]:
    entries = log_entries(job_dir, tail=1)
    return entries[-1] if entries else {}


def split_entry(
    entry: dict[str, Any],
) -> tuple[dict[str, Any], dict[str, Any], dict[str, Any] | None]:
    """(losses, other numeric metrics, held-out validation) of one log.jsonl entry."""
    numeric = {
        k: v
        for k, v in entry.items()
        if k not in _NOT_METRICS
        and (v is None or (isinstance(v, (int, float)) and not isinstance(v, bool)))
    }
    losses = {k: v for k, v in numeric.items() if k in _LOSS_TERMS or k.startswith("loss")}
    metrics = {k: v for k, v in numeric.items() if k not in losses}
    val = entry.get("val")
    return losses, metrics, val if isinstance(val, dict) else None


def output_tail(job_dir: Path, max_chars: int = 8000) -> str:
    return _tail_bytes(job_dir / OUTPUT, max_chars).decode("utf-8", "replace")


def error_summary(job_dir: Path, max_chars: int = 1500) -> str:
    """The last lines the trainer printed, which is where its error message is."""
    lines = [ln for ln in output_tail(job_dir, 16000).splitlines() if ln.strip()]
    text = "\n".join(lines[-15:])
    return text[-max_chars:]
