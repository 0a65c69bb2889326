"""Fixtures for the service tests: apps with the tiny random model on temp dirs."""

from __future__ import annotations

import sys
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest
from apphelpers import FAKE_TRAINER, make_pair, make_settings, png, wait_ready
from fastapi.testclient import TestClient

from app.main import create_app


@pytest.fixture(scope="session")
def pair_png() -> tuple[bytes, bytes]:
    left, right = make_pair()
    return png(left), png(right)


@pytest.fixture(scope="session")
def api(tmp_path_factory: pytest.TempPathFactory) -> Iterator[TestClient]:
    """One ready app for the read-only inference tests (tiny random model, no UI)."""
    app = create_app(make_settings(tmp_path_factory.mktemp("api"), warmup=True))
    with TestClient(app) as client:
        wait_ready(client)
        yield client


@pytest.fixture(scope="session")
def tiny_weights(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A real tiny .safetensors, copied by the fake trainer as its final model."""
    from model import build_model
    from model.checkpoint import PROJECT_LICENCE, save_checkpoint

    path = tmp_path_factory.mktemp("weights") / "tiny.safetensors"
    save_checkpoint(build_model("tiny"), path, provenance="test fixture", licence=PROJECT_LICENCE)
    return path


@pytest.fixture
def job_app(
    tmp_path: Path, tiny_weights: Path, monkeypatch: pytest.MonkeyPatch
) -> Callable[..., TestClient]:
    """Factory of apps whose jobs run tests/app/fake_trainer.py (fast, follows the protocol)."""
    monkeypatch.setenv("FAKE_TRAINER_WEIGHTS", str(tiny_weights))
    command = f"{sys.executable} {FAKE_TRAINER}"

    def build(**overrides: object) -> TestClient:
        values: dict[str, object] = {"train_command": command}
        values.update(overrides)
        return TestClient(create_app(make_settings(tmp_path, **values)))

    return build
