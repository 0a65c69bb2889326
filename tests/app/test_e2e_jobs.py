"""Training jobs with the real trainer (`python -m model.cli train`): progress, cancel, restart."""

from __future__ import annotations

import pytest
from apphelpers import AUTH, make_settings, wait_for, wait_ready
from fastapi.testclient import TestClient

from app.main import create_app

pytestmark = pytest.mark.e2e
TINY = {
    "preset": "tiny",
    "dataset": "synthetic",
    "batch_size": 1,
    "crop": [64, 128],
    "precision": "fp32",
    "threads": 1,
    "warmup_steps": 1,
}


def _job(client, job_id):
    return client.get(f"/jobs/{job_id}", headers=AUTH).json()


def _submit(client, steps):
    r = client.post("/jobs", json={**TINY, "steps": steps, "ckpt_every": 5}, headers=AUTH)
    assert r.status_code == 202, r.text
    return r.json()["id"]


def test_real_trainer_progress_cancel_and_restart(tmp_path):
    settings = make_settings(tmp_path, checkpoint="random:tiny")
    with TestClient(create_app(settings)) as client:
        wait_ready(client)
        done = _submit(client, steps=25)
        first = wait_for(
            lambda: (_job(client, done)["step"] or 0) >= 1 and _job(client, done),
            180,
            "the first logged step",
        )
        later = wait_for(
            lambda: _job(client, done)["step"] > first["step"] and _job(client, done),
            120,
            "progress",
        )
        assert first["progress"] < later["progress"] and later["losses"]["loss"] is not None
        finished = wait_for(
            lambda: _job(client, done)["state"] in ("succeeded", "failed") and _job(client, done),
            300,
            "the job to finish",
        )
        assert finished["state"] == "succeeded", finished["error"]
        assert finished["progress"] == 1.0 and finished["model_id"] == f"job:{done}"

        cancelled = _submit(client, steps=100_000)
        wait_for(lambda: (_job(client, cancelled)["step"] or 0) >= 1, 180, "the second job to run")
        assert client.delete(f"/jobs/{cancelled}", headers=AUTH).status_code == 202
        info = wait_for(
            lambda: _job(client, cancelled)["state"] == "cancelled" and _job(client, cancelled),
            120,
            "the cancel",
        )
        assert info["resumable"]  # the trainer wrote a checkpoint on SIGTERM

    with TestClient(create_app(make_settings(tmp_path, checkpoint="random:tiny"))) as client:
        states = {j["id"]: j["state"] for j in client.get("/jobs", headers=AUTH).json()["jobs"]}
        assert states == {done: "succeeded", cancelled: "cancelled"}
        wait_ready(client)
        r = client.post(f"/jobs/{done}/activate", headers=AUTH)
        assert r.status_code == 200, r.text
        assert r.json()["preset"] == "tiny" and "unitt train" in r.json()["provenance"]
