"""Training jobs through the API, with tests/app/fake_trainer.py as the trainer (fast)."""

from __future__ import annotations

import json
import sys

import pytest
from apphelpers import AUTH, FAKE_TRAINER, TOKEN, wait_for, wait_ready

QUICK = {"preset": "tiny", "steps": 5, "batch_size": 1, "crop": [64, 128]}
SLOW_TRAINER = f"{sys.executable} {FAKE_TRAINER} --step-s 0.2"


def _job(client, job_id):
    return client.get(f"/jobs/{job_id}", headers=AUTH).json()


def _submit(client, **fields):
    r = client.post("/jobs", json={**QUICK, **fields}, headers=AUTH)
    assert r.status_code == 202, r.text
    assert r.headers["location"] == f"/jobs/{r.json()['id']}"
    return r.json()["id"]


def _state(client, job_id, *states, timeout=30):
    return wait_for(
        lambda: _job(client, job_id)["state"] in states and _job(client, job_id),
        timeout,
        f"job {job_id} to be {states}",
    )


def test_job_runs_to_success_and_activates(job_app):
    with job_app() as client:
        wait_ready(client)
        job_id = _submit(client)
        info = _state(client, job_id, "succeeded")
        assert (info["step"], info["total_steps"], info["progress"]) == (5, 5, 1.0)
        assert info["losses"]["loss"] == pytest.approx(0.2) and info["metrics"]["epe"] == 3.0
        assert info["model_id"] == f"job:{job_id}" and info["exit_code"] == 0
        assert info["config"]["steps"] == 5 and info["started_at"] and info["finished_at"]
        log = client.get(f"/jobs/{job_id}/log?tail=2", headers=AUTH).json()
        assert [e["step"] for e in log["entries"]] == [4, 5] and "done" in log["output"]
        assert any(j["id"] == job_id for j in client.get("/jobs", headers=AUTH).json()["jobs"])
        assert client.get("/jobs?state=succeeded", headers=AUTH).json()["jobs"][0]["id"] == job_id
        r = client.post(f"/jobs/{job_id}/activate", headers=AUTH)
        assert r.status_code == 200, r.text
        assert client.get("/readyz").json()["model"] == f"job:{job_id}"
        models = client.get("/models").json()
        assert any(c["id"] == f"job:{job_id}" and c["active"] for c in models["checkpoints"])
        assert 'unitt_jobs{state="succeeded"} 1.0' in client.get("/metrics").text
    with job_app(checkpoint=None) as client:  # the activation survives a restart
        wait_ready(client)
        assert client.get("/readyz").json()["model"] == f"job:{job_id}"


def test_a_job_with_a_moving_average_offers_it_as_a_model(job_app):
    with job_app() as client:
        wait_ready(client)
        plain = _submit(client)
        averaged = _submit(client, ema_decay=0.99)
        _state(client, plain, "succeeded")
        info = _state(client, averaged, "succeeded")
        assert info["config"]["ema_decay"] == 0.99
        assert info["validation"] == {"epe": 2.0} and info["validation_ema"] == {"epe": 1.5}
        assert _job(client, plain)["validation_ema"] is None
        ids = [c["id"] for c in client.get("/models").json()["checkpoints"]]
        assert f"job:{averaged}:ema" in ids and f"job:{averaged}" in ids
        assert f"job:{plain}:ema" not in ids
        r = client.post("/models/active", json={"model": f"job:{averaged}:ema"}, headers=AUTH)
        assert r.status_code == 200, r.text
        assert client.get("/readyz").json()["model"] == f"job:{averaged}:ema"
        r = client.post("/jobs", json={**QUICK, "ema_decay": 1.0}, headers=AUTH)
        assert r.status_code == 422 and "ema_decay" in r.text


def test_progress_rises_and_cancel(job_app):
    with job_app(train_command=SLOW_TRAINER) as client:
        job_id = _submit(client, steps=1000)
        first = wait_for(lambda: (_job(client, job_id)["step"] or 0) >= 1 and _job(client, job_id))
        later = wait_for(
            lambda: (_job(client, job_id)["step"] or 0) > first["step"] and _job(client, job_id)
        )
        assert 0 < first["progress"] < later["progress"] < 1
        r = client.delete(f"/jobs/{job_id}", headers=AUTH)
        assert r.status_code == 202 and r.json()["cancel_requested"]
        info = _state(client, job_id, "cancelled")
        assert info["resumable"] and info["error"] is None
        assert client.delete(f"/jobs/{job_id}", headers=AUTH).status_code == 202  # idempotent


def test_cancel_queued_job(job_app):
    with job_app(train_command=SLOW_TRAINER) as client:
        running = _submit(client, steps=1000)
        queued = _submit(client)
        assert _job(client, queued)["state"] == "queued"  # one job at a time by default
        assert client.delete(f"/jobs/{queued}", headers=AUTH).json()["state"] == "cancelled"
        client.delete(f"/jobs/{running}", headers=AUTH)
        _state(client, running, "cancelled")
        assert _job(client, queued)["started_at"] is None


def test_restart_marks_running_job_interrupted_and_resume_continues(job_app):
    with job_app(train_command=SLOW_TRAINER) as client:
        job_id = _submit(client, steps=15)
        wait_for(lambda: (_job(client, job_id)["step"] or 0) >= 2, what="two steps")
    # leaving the `with` shut the app down: the trainer was stopped and the job marked
    with job_app() as client:
        info = _job(client, job_id)
        assert info["state"] == "interrupted" and info["resumable"]
        assert "resume" in info["error"]
        stopped_at = info["step"]
        r = client.post(f"/jobs/{job_id}/resume", headers=AUTH)
        assert r.status_code == 202 and r.json()["state"] == "queued"
        info = _state(client, job_id, "succeeded")
        steps = [
            e["step"]
            for e in client.get(f"/jobs/{job_id}/log?tail=100", headers=AUTH).json()["entries"]
        ]
        assert steps == list(range(1, 16)) and info["attempts"] == 2 and stopped_at < 15


def test_crash_recovery_stops_the_orphan_trainer(job_app):
    """The service dies without shutdown: the next start stops the trainer it left behind."""
    crashed = job_app(train_command=SLOW_TRAINER)
    crashed.__enter__()
    job_id = _submit(crashed, steps=1000)
    wait_for(lambda: _job(crashed, job_id)["step"], what="a first step")
    manager = crashed.app.state.jobs
    manager._stopping.set()  # a crash: the supervisor stops, nothing is cleaned up
    manager._thread.join()
    trainer = manager._procs.pop(job_id)[0]
    try:
        with job_app() as fresh:
            assert _job(fresh, job_id)["state"] == "interrupted"
            assert trainer.wait(timeout=15) != 0  # it got SIGTERM, checkpointed and stopped
            assert _job(fresh, job_id)["resumable"]
    finally:
        crashed.__exit__(None, None, None)


def test_failed_job_reports_the_trainer_message(job_app):
    with job_app(train_command=f"{sys.executable} {FAKE_TRAINER} --mode fail") as client:
        job_id = _submit(client)
        info = _state(client, job_id, "failed")
        assert "dataset is broken" in info["error"] and info["exit_code"] == 1
        assert not info["resumable"]
        r = client.post(f"/jobs/{job_id}/resume", headers=AUTH)
        assert r.status_code == 409 and "checkpoint" in r.json()["detail"]
        r = client.post(f"/jobs/{job_id}/activate", headers=AUTH)
        assert r.status_code == 409 and "succeeded" in r.json()["detail"]
        assert client.delete(f"/jobs/{job_id}", headers=AUTH).status_code == 409


def test_unknown_job(job_app):
    with job_app() as client:
        for path in ("/jobs/0123456789ab", "/jobs/..%2F..%2Fetc", "/jobs/nope/log"):
            r = client.get(path, headers=AUTH)
            assert r.status_code == 404 and "GET /jobs" in r.json()["detail"], path


@pytest.mark.parametrize(
    "body, words",
    [
        ({"steps": 5, "colour": "red"}, ["colour", "not a known field"]),
        ({"steps": 0}, ["steps"]),
        ({"crop": [60, 128]}, ["multiples of 32"]),
        ({"mask_min": 0.6, "mask_max": 0.2}, ["mask_min"]),
        (
            {"disparity": False, "reconstruction": False, "consistency": False},
            ["at least one loss"],
        ),
        ({"dataset": "imagenet"}, ["unknown dataset", "kitti2015"]),
        ({"dataset": "kitti2015"}, ["data_root"]),
        ({"dataset": "kitti2015", "data_root": "../../etc"}, ["'..'"]),
        ({"dataset": "kitti2015", "data_root": "/etc"}, ["outside the data root"]),
        ({"dataset": "folder", "data_root": "missing"}, ["not a folder"]),
        ({"texture_dir": "/tmp"}, ["outside the data root"]),
        ({"scenes": {"min_layer": 6}}, ["unknown generator settings", "min_layers"]),
        ({"scenes": {"hole_prob": 2}}, ["hole_prob is a probability"]),
        ({"scenes": [{}, {"hole_prob": 2}]}, ["scenes[1]", "hole_prob is a probability"]),
        ({"scenes": []}, ["empty list"]),
        ({"preset": "huge"}, ["huge"]),
        ({"init": "job:doesnotexist"}, ["unknown model id"]),
        ({"precision": "fp64"}, ["precision"]),
        ({"gpus": 4}, ["gpu"]),
    ],
)
def test_invalid_job_configs(job_app, body, words):
    with job_app() as client:
        r = client.post("/jobs", json=body, headers=AUTH)
        assert r.status_code == 422, r.text
        detail = r.json()["detail"]
        for word in words:
            assert word.lower() in detail.lower(), detail
        assert client.get("/jobs", headers=AUTH).json()["jobs"] == []


def test_scene_settings_reach_the_trainer_config(job_app):
    with job_app() as client:
        job_id = _submit(client, scenes={"min_layers": 8, "photometric": False})
        config = client.app.state.jobs.job_dir(job_id) / "job_config.json"
        assert json.loads(config.read_text())["scenes"] == {"min_layers": 8, "photometric": False}
        mixed = _submit(client, scenes=[{}, {"min_layers": 8}])
        config = client.app.state.jobs.job_dir(mixed) / "job_config.json"
        assert json.loads(config.read_text())["scenes"] == [{}, {"min_layers": 8}]


def test_dataset_symlink_escaping_the_data_root(job_app, tmp_path):
    with job_app() as client:
        root = client.app.state.settings.data_root
        (root / "escape").symlink_to("/etc")
        (root / "kitti").mkdir()
        r = client.post("/jobs", json={"dataset": "kitti2015", "data_root": "escape"}, headers=AUTH)
        assert r.status_code == 422 and "outside the data root" in r.json()["detail"]
        r = client.post(
            "/jobs", json={**QUICK, "dataset": "kitti2015", "data_root": "kitti"}, headers=AUTH
        )
        assert r.status_code == 202, r.text  # inside the root is fine (the folder may be empty)
        config = client.app.state.jobs.job_dir(r.json()["id"]) / "job_config.json"
        assert str(root.resolve() / "kitti") in config.read_text()


@pytest.mark.parametrize(
    "headers, status, words",
    [
        ({}, 401, ["Authorization: Bearer"]),
        ({"Authorization": "Bearer wrong"}, 401, ["wrong"]),
        ({"Authorization": f"Basic {TOKEN}"}, 401, ["Bearer"]),
    ],
)
def test_token_missing_or_wrong(job_app, headers, status, words):
    with job_app() as client:
        for method, path in (
            ("post", "/jobs"),
            ("get", "/jobs"),
            ("get", "/jobs/0123456789ab"),
            ("delete", "/jobs/0123456789ab"),
            ("get", "/jobs/0123456789ab/log"),
        ):
            r = getattr(client, method)(
                path, headers=headers, **({"json": QUICK} if method == "post" else {})
            )
            assert r.status_code == status, (path, r.text)
            assert r.headers["www-authenticate"].startswith("Bearer")
            for word in words:
                assert word in r.json()["detail"]


def test_no_token_configured_disables_jobs(job_app):
    with job_app(api_token=None) as client:
        r = client.post("/jobs", json=QUICK, headers=AUTH)
        assert r.status_code == 403 and "UNITT_API_TOKEN" in r.json()["detail"]
        assert client.get("/jobs").status_code == 403
