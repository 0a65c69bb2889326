"""The Gradio UI: mounted at /ui, offline, and its callbacks use the shared service."""

from __future__ import annotations

import re

import numpy as np
import pytest
from apphelpers import AUTH, make_pair, make_settings, wait_for, wait_ready
from fastapi.testclient import TestClient
from PIL import Image

from app.main import create_app
from app.ui import StereoUI, example_pairs

pytest.importorskip("gradio")


@pytest.fixture(scope="module")
def ui_client(tmp_path_factory):
    app = create_app(make_settings(tmp_path_factory.mktemp("ui"), ui=True))
    with TestClient(app) as client:
        wait_ready(client)
        yield client


def test_ui_is_mounted_and_offline(ui_client):
    page = ui_client.get("/ui/")
    assert page.status_code == 200 and "<html" in page.text
    config = ui_client.get("/ui/config").json()
    assert config["analytics_enabled"] is False
    css = ui_client.get("/ui/theme.css").text
    assert "fonts.googleapis" not in css and not re.search(r"@import\s+url\(https?:", css)
    assert "system-ui" in css
    assert "googleapis" not in page.text and "cdn." not in page.text


def test_example_pairs_come_from_static(ui_client):
    pairs = example_pairs(ui_client.app.state.settings)
    assert len(pairs) >= 2
    for left, right in pairs:
        assert Image.open(left).size == Image.open(right).size


def test_run_callback(ui_client):
    ui = StereoUI(
        ui_client.app.state.service, ui_client.app.state.jobs, ui_client.app.state.settings
    )
    left, right = make_pair()
    disparity, uncertainty, masked, recon, slider, timing, downloads = ui.run(left, right, 0.5, 3)
    assert disparity.value is not None and "px" in disparity.label
    assert "Uncertainty" in uncertainty.label
    assert masked.shape == recon.shape == (64, 128, 3)
    assert len(slider) == 2 and "tokens masked" in timing
    names = sorted(p.rsplit("/", 1)[1] for p in downloads)
    assert names == sorted(
        [
            "disparity.npy",
            "disparity.pfm",
            "disparity_16bit.png",
            "token_mask.npy",
            "uncertainty.npy",
            "uncertainty.pfm",
        ]
    )
    d = np.load(next(p for p in downloads if p.endswith("disparity.npy")))
    assert d.shape == (64, 128) and d.dtype == np.float32
    assert "refined" not in timing  # the server default: off
    *_, timing, downloads = ui.run(left, right, 0.0, 0, True)
    assert "px refined" in timing
    refined = np.load(next(p for p in downloads if p.endswith("disparity.npy")))
    expected = ui_client.app.state.service.active.predictor.predict(left, right, refine=True)
    np.testing.assert_allclose(refined, expected.disparity, rtol=1e-5, atol=1e-5)


def test_run_callback_errors_are_readable(ui_client):
    import gradio as gr

    ui = StereoUI(
        ui_client.app.state.service, ui_client.app.state.jobs, ui_client.app.state.settings
    )
    left, _ = make_pair()
    with pytest.raises(gr.Error, match="both"):
        ui.run(left, None, 0.0, 0)
    with pytest.raises(gr.Error, match="differ in size"):
        ui.run(left, left[:, :96], 0.0, 0)


def test_training_tab_callbacks(ui_client, monkeypatch, tiny_weights):
    import sys

    import gradio as gr
    from apphelpers import FAKE_TRAINER

    settings = ui_client.app.state.settings
    monkeypatch.setattr(settings, "train_command", f"{sys.executable} {FAKE_TRAINER}")
    monkeypatch.setenv("FAKE_TRAINER_WEIGHTS", str(tiny_weights))
    ui = StereoUI(ui_client.app.state.service, ui_client.app.state.jobs, settings)
    with pytest.raises(gr.Error, match="Bearer|token"):
        ui.start_job("", "tiny", 5, 1, "64x128 (quick CPU run)")
    job_id, status, _ = ui.start_job(
        AUTH["Authorization"].split()[1], "tiny", 5, 1, "64x128 (quick CPU run)"
    )
    assert job_id in status
    wait_for(lambda: "succeeded" in ui.poll(job_id)[0], 30, "the UI job to finish")
    assert "job:" in ui.poll(job_id)[0]
