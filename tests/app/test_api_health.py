"""/healthz, /readyz, /metrics, /models, /models/active, the page at / and /static."""

from __future__ import annotations

import re

from apphelpers import AUTH, files, make_settings, wait_ready
from fastapi.testclient import TestClient

from app.main import create_app


def test_healthz_readyz(api):
    assert api.get("/healthz").json() == {"status": "ok"}
    assert api.get("/readyz").json() == {"status": "ready", "model": "random:tiny"}


def test_metrics(api, pair_png):
    api.post("/disparity", files=files(*pair_png))
    api.post("/disparity", files={"left": ("l.png", b"", "image/png")})
    text = api.get("/metrics").text
    assert api.get("/metrics").headers["content-type"].startswith("text/plain")
    for needle in (
        'unitt_http_requests_total{method="POST",route="/disparity",status="200"}',
        'unitt_http_requests_total{method="POST",route="/disparity",status="422"}',
        'unitt_http_request_duration_seconds_bucket{le="0.005",method="POST",route="/disparity"}',
        "unitt_inference_queue_depth 0.0",
        "unitt_inference_in_flight",
        'unitt_inference_seconds_count{kind="disparity"}',
        'unitt_jobs{state="running"} 0.0',
        "unitt_model_ready 1.0",
    ):
        assert needle in text, needle


def test_models(api):
    body = api.get("/models").json()
    active = body["active"]
    assert active["id"] == "random:tiny" and active["preset"] == "tiny"
    assert active["params"] > 0 and active["licence"] and active["provenance"]
    assert active["device"] == "cpu"
    ids = {c["id"]: c for c in body["checkpoints"]}
    assert ids["random:tiny"]["active"] and "default" in ids
    assert "tiny" in body["presets"] and body["presets"]["tiny"]["patch_size"] == 16


def test_activate_a_checkpoint_file(tmp_path, tiny_weights):
    settings = make_settings(tmp_path)
    settings.checkpoints_dir.mkdir()
    (settings.checkpoints_dir / "mine.safetensors").write_bytes(tiny_weights.read_bytes())
    with TestClient(create_app(settings)) as client:
        wait_ready(client)
        assert (
            client.post("/models/active", json={"model": "file:mine.safetensors"}).status_code
            == 401
        )
        r = client.post("/models/active", json={"model": "file:mine.safetensors"}, headers=AUTH)
        assert r.status_code == 200, r.text
        assert r.json()["id"] == "file:mine.safetensors" and r.json()["sha256"]
        assert client.get("/readyz").json()["model"] == "file:mine.safetensors"
        r = client.post("/models/active", json={"model": "nope"}, headers=AUTH)
        assert r.status_code == 404 and "GET /models" in r.json()["detail"]
        r = client.post("/models/active", json={"model": "x", "extra": 1}, headers=AUTH)
        assert r.status_code == 422


def test_index_page_and_static(api):
    page = api.get("/")
    assert page.status_code == 200 and page.headers["content-type"].startswith("text/html")
    for link in ('href="/ui"', 'href="/docs"', 'action="/disparity"'):
        assert link in page.text
    assert "<script src=" not in page.text  # dependency-free
    sample = api.get("/static/examples/pair1_left.png")
    assert sample.status_code == 200 and sample.headers["content-type"] == "image/png"


def test_openapi_documents_the_routes(api):
    spec = api.get("/openapi.json").json()
    paths = spec["paths"]
    for path in (
        "/disparity",
        "/uncertainty",
        "/reconstruct",
        "/healthz",
        "/readyz",
        "/metrics",
        "/models",
        "/jobs",
        "/jobs/{job_id}",
        "/jobs/{job_id}/log",
    ):
        assert path in paths, path
    body = paths["/disparity"]["post"]["requestBody"]["content"]
    assert {"multipart/form-data", "application/json"} <= set(body)
    assert api.get("/docs").status_code == 200


def test_docs_page_uses_local_swagger_assets(api):
    page = api.get("/docs")
    assert page.status_code == 200
    sources = re.findall(r'(?:src|href)="([^"]+)"', page.text)
    assert sources and all(s.startswith("/static-offline-docs/") for s in sources), sources
    for source in sources:
        asset = api.get(source)
        assert asset.status_code == 200 and len(asset.content) > 100, source
    assert "url: '/openapi.json'" in page.text
    redoc = api.get("/redoc")
    assert redoc.status_code == 200 and "cdn." not in redoc.text


def test_compile_setting_reaches_the_predictor(tmp_path, monkeypatch):
    """UNITT_COMPILE=1: the served Predictor compiles its tiles (torch.compile stubbed)."""
    from app.inference import InferenceService
    from app.metrics import Metrics

    compiled = []
    monkeypatch.setattr("torch.compile", lambda net, **kw: compiled.append(net) or net)
    monkeypatch.setenv("UNITT_COMPILE", "1")
    settings = make_settings(tmp_path)
    assert settings.compile
    active = InferenceService(settings, Metrics()).load("default", "random:tiny")
    assert active.predictor.compiled and compiled == [active.predictor.model]
