"""With no checkpoint configured, the service serves the embedded default model."""

from __future__ import annotations

import base64
import io
import json

import numpy as np
from apphelpers import make_settings, wait_ready
from fastapi.testclient import TestClient

from app.main import create_app
from model.checkpoint import DEFAULT_CHECKPOINT


def test_service_defaults_to_the_embedded_model(tmp_path):
    settings = make_settings(tmp_path, checkpoint=None, tile_size=None)
    recorded = json.loads(DEFAULT_CHECKPOINT.with_suffix(".json").read_text())["sha256"]
    with TestClient(create_app(settings)) as client:
        wait_ready(client)
        models = client.get("/models").json()
        assert json.dumps(models).count(recorded) >= 1
        files = {"left": open(settings.static_dir / "examples" / "pair1_left.png", "rb"),
                 "right": open(settings.static_dir / "examples" / "pair1_right.png", "rb")}
        response = client.post("/disparity", files=files)
        assert response.status_code == 200, response.text
        body = response.json()
        disparity = np.load(io.BytesIO(base64.b64decode(body["disparity"]["npy_base64"])))
        assert disparity.shape == (256, 512) and np.isfinite(disparity).all()
