"""`unitt serve` as a real process on a loopback port: ready, a pair in, the array out."""

from __future__ import annotations

import base64
import io

import httpx
import numpy as np
import pytest
from apphelpers import files, free_port, start_server, stop_server, wait_http_ready

pytestmark = pytest.mark.e2e


def test_serve_answers_a_pair(tmp_path, pair_png):
    port = free_port()
    proc = start_server(tmp_path, port, UNITT_LOG_LEVEL="info")
    base = f"http://127.0.0.1:{port}"
    try:
        wait_http_ready(base, proc)
        assert httpx.get(f"{base}/healthz").json() == {"status": "ok"}
        r = httpx.post(f"{base}/disparity", files=files(*pair_png), timeout=120)
        assert r.status_code == 200, r.text
        body = r.json()
        d = np.load(io.BytesIO(base64.b64decode(body["disparity"]["npy_base64"])))
        assert d.shape == (64, 128) and d.dtype == np.float32 and np.isfinite(d).all()
        assert body["model"] == "random:tiny"
        assert httpx.get(f"{base}/ui/").status_code == 200  # one process, one port: UI too
        assert "UniTT-Stereo" in httpx.get(f"{base}/").text
    finally:
        code = stop_server(proc)
    log = (tmp_path / "server.log").read_text()
    # uvicorn shuts down gracefully, then re-raises SIGTERM: the exit status is -15
    assert code in (0, -15) and "Application shutdown complete" in log, log[-3000:]
