"""Helpers shared by the service tests (import as `apphelpers`)."""

from __future__ import annotations

import base64
import io
import sys
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
from fastapi.testclient import TestClient
from PIL import Image

from app.settings import Settings

REPO = Path(__file__).resolve().parents[2]
TOKEN = "test-token"
FAKE_TRAINER = Path(__file__).with_name("fake_trainer.py")


def png(array: np.ndarray) -> bytes:
    buf = io.BytesIO()
    Image.fromarray(array).save(buf, format="PNG")
    return buf.getvalue()


def b64(data: bytes) -> str:
    return base64.b64encode(data).decode()


def npy(payload: dict) -> np.ndarray:
    return np.load(io.BytesIO(base64.b64decode(payload["npy_base64"])))


def make_pair(
    h: int = 64, w: int = 128, shift: int = 4, seed: int = 0
) -> tuple[np.ndarray, np.ndarray]:
    """A textured left view and its right view shifted by `shift` px (x_right = x_left - d)."""
    rng = np.random.default_rng(seed)
    wide = rng.integers(0, 256, size=(h, w + shift, 3), dtype=np.uint8)
    return wide[:, :w].copy(), wide[:, shift:].copy()


def files(left: bytes, right: bytes, ctype: str = "image/png") -> dict:
    return {"left": ("left.png", left, ctype), "right": ("right.png", right, ctype)}


def make_settings(root: Path, **overrides: object) -> Settings:
    values: dict[str, object] = {
        "checkpoint": "random:tiny",
        "device": "cpu",
        "jobs_dir": root / "jobs",
        "data_root": root / "data",
        "checkpoints_dir": root / "checkpoints",
        "api_token": TOKEN,
        "ui": False,
        "static_dir": REPO / "static",
        "cancel_grace_s": 10.0,
        "tile_size": (64, 128),
        "warmup": False,
    }
    values.update(overrides)
    (root / "data").mkdir(parents=True, exist_ok=True)
    return Settings(**values)


def wait_ready(client: TestClient, timeout: float = 120.0) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if client.get("/readyz").status_code == 200:
            return
        time.sleep(0.05)
    raise AssertionError(f"not ready after {timeout} s: {client.get('/readyz').json()}")


AUTH = {"Authorization": f"Bearer {TOKEN}"}


def wait_for(
    predicate: Callable[[], object], timeout: float = 30.0, what: str = "condition"
) -> object:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        value = predicate()
        if value:
            return value
        time.sleep(0.05)
    raise AssertionError(f"timed out after {timeout} s waiting for {what}")


def free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def serve_command() -> list[str]:
    """`unitt serve` (the console script when installed, else the same CLI as a module)."""
    import shutil

    unitt = shutil.which("unitt") or (
        str(Path(sys.executable).with_name("unitt"))
        if Path(sys.executable).with_name("unitt").exists()
        else None
    )
    return [unitt, "serve"] if unitt else [sys.executable, "-m", "model.cli", "serve"]


def start_server(root: Path, port: int, **env: str):
    """A real `unitt serve` process on 127.0.0.1:port with the tiny random model."""
    import os
    import subprocess

    (root / "data").mkdir(parents=True, exist_ok=True)
    environ = {
        **os.environ,
        "UNITT_DEVICE": "cpu",
        "UNITT_JOBS_DIR": str(root / "jobs"),
        "UNITT_DATA_ROOT": str(root / "data"),
        "UNITT_CHECKPOINTS_DIR": str(root / "ckpt"),
        "UNITT_TILE_SIZE": "[64, 128]",
        "UNITT_LOG_LEVEL": "warning",
        "PYTHONPATH": os.pathsep.join(p for p in (str(REPO), os.environ.get("PYTHONPATH")) if p),
        **env,
    }
    log = (root / "server.log").open("wb")
    cmd = [
        *serve_command(),
        "--host",
        "127.0.0.1",
        "--port",
        str(port),
        "--checkpoint",
        "random:tiny",
    ]
    return subprocess.Popen(cmd, cwd=REPO, env=environ, stdout=log, stderr=subprocess.STDOUT)


def wait_http_ready(base: str, proc, timeout: float = 180.0) -> None:
    import httpx

    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise AssertionError(f"the server exited with {proc.returncode}")
        try:
            if httpx.get(f"{base}/readyz", timeout=2).status_code == 200:
                return
        except httpx.HTTPError:
            pass
        time.sleep(0.2)
    raise AssertionError(f"{base} not ready after {timeout} s")


def stop_server(proc, timeout: float = 60.0) -> int:
    import signal

    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
    return proc.wait(timeout=timeout)
