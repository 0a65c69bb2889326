"""The bounded inference queue: over capacity -> 503 + Retry-After; not ready -> 503."""

from __future__ import annotations

import threading

import pytest
from apphelpers import files, make_settings, wait_ready
from fastapi.testclient import TestClient

from app.main import create_app
from app.queue import InferenceQueue, QueueFull


def test_queue_admits_up_to_capacity_then_refuses():
    queue = InferenceQueue(threads=1, queue_size=1)
    release = threading.Event()
    first = queue.submit(release.wait)
    second = queue.submit(lambda: "queued")
    with pytest.raises(QueueFull):
        queue.submit(lambda: "over")
    release.set()
    assert first.result(5) is True and second.result(5) == "queued"
    queue.submit(lambda: None).result(5)  # slots come back
    queue.shutdown()


def test_cancelled_waiting_work_frees_its_slot():
    queue = InferenceQueue(threads=1, queue_size=1)
    release = threading.Event()
    running = queue.submit(release.wait)
    waiting = queue.submit(lambda: None)
    assert waiting.cancel()  # e.g. the client went away while it waited
    again = queue.submit(lambda: "again")  # the cancelled one's slot is free
    release.set()
    assert running.result(5) and again.result(5) == "again"
    queue.shutdown()


def test_full_queue_answers_503_with_retry_after(tmp_path, pair_png):
    app = create_app(make_settings(tmp_path, queue_size=0, inference_threads=1, retry_after_s=7))
    with TestClient(app) as client:
        wait_ready(client)
        service = app.state.service
        release = threading.Event()
        blocker = service.queue.submit(release.wait)  # occupy the only slot
        try:
            r = client.post("/disparity", files=files(*pair_png))
            assert r.status_code == 503
            assert r.headers["retry-after"] == "7"
            assert "queue is full" in r.json()["detail"]
            assert "unitt_inference_rejected_total 1.0" in client.get("/metrics").text
        finally:
            release.set()
            blocker.result(5)
        assert client.post("/disparity", files=files(*pair_png)).status_code == 200


def test_not_ready_answers_503(tmp_path, pair_png, monkeypatch):
    gate = threading.Event()
    app = create_app(make_settings(tmp_path))
    original = app.state.service.load

    def slow_load(*args):
        gate.wait(30)
        return original(*args)

    monkeypatch.setattr(app.state.service, "load", slow_load)
    with TestClient(app) as client:
        r = client.get("/readyz")
        assert r.status_code == 503 and "loading" in r.json()["detail"] and r.headers["retry-after"]
        r = client.post("/disparity", files=files(*pair_png))
        assert r.status_code == 503 and "loading" in r.json()["detail"]
        assert client.get("/healthz").json() == {"status": "ok"}
        gate.set()
        wait_ready(client)


def test_failed_load_is_reported(tmp_path, pair_png):
    app = create_app(make_settings(tmp_path, checkpoint=str(tmp_path / "missing.safetensors")))
    with TestClient(app) as client:
        for _ in range(200):
            if app.state.service.error:
                break
            threading.Event().wait(0.05)
        r = client.get("/readyz")
        assert r.status_code == 503 and "missing.safetensors" in r.json()["detail"]
        assert client.get("/models").json()["loading_error"]
        assert client.post("/disparity", files=files(*pair_png)).status_code == 503
