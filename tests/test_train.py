"""The trainer: learning, exact resume, interruption safety, DDP, configs and the CLI."""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from model import load_model
from model.cli import main as cli_main
from model.train import EMA_WEIGHTS, TrainConfig, get_lr, param_groups, train

FAST = dict(preset="tiny", steps=6, batch_size=2, crop=(64, 128), warmup_steps=2,
            ckpt_every=3, precision="fp32", val_scenes=2)


def read_log(run: Path) -> list[dict]:
    return [json.loads(line) for line in (run / "log.jsonl").read_text().splitlines()]


def test_forty_steps_of_tiny_lower_the_loss(tmp_path):
    # Fixed ratio and no gate, so every step optimises the same objective.
    cfg = TrainConfig(out=str(tmp_path), preset="tiny", steps=40, batch_size=4,
                      crop=(64, 128), lr=1e-3, warmup_steps=5, precision="bf16",
                      mask_mean=0.3, mask_std=0.0, mask_min=0.3, mask_max=0.3,
                      gate_threshold=1.0, val_scenes=4)
    train(cfg)
    log = read_log(tmp_path)
    assert [r["step"] for r in log] == list(range(1, 41))
    first = np.mean([r["loss"] for r in log[:8]])
    last = np.mean([r["loss"] for r in log[-8:]])
    assert last < 0.85 * first, (first, last)
    assert {"disparity", "reconstruction", "consistency", "lr", "pairs_per_s"} <= set(log[0])
    assert "val" in log[-1] and math.isfinite(log[-1]["val"]["epe"])


def test_resume_continues_with_the_same_next_loss(tmp_path):
    train(TrainConfig(out=str(tmp_path / "a"), **FAST))
    reference = read_log(tmp_path / "a")

    class Crash(Exception):
        pass

    def crash_at_step_4(record):
        if record["step"] == 4:
            raise Crash

    with pytest.raises(Crash):
        train(TrainConfig(out=str(tmp_path / "b"), **FAST), crash_at_step_4)
    state = torch.load(tmp_path / "b" / "checkpoint.pt", weights_only=True)
    assert state["step"] == 3  # the last checkpoint survived the crash intact
    train(TrainConfig(out=str(tmp_path / "b"), **FAST), resume=True)
    resumed = read_log(tmp_path / "b")
    assert [r["step"] for r in resumed] == [1, 2, 3, 4, 5, 6]
    for a, b in zip(reference, resumed, strict=True):
        assert a["loss"] == pytest.approx(b["loss"], rel=1e-5, abs=1e-6)


def test_written_checkpoint_loads_and_predicts(tmp_path):
    final = train(TrainConfig(out=str(tmp_path), **FAST))
    model = load_model(final)
    assert model.config.name == "tiny"
    assert "unitt train" in model.metadata["provenance"]
    state = load_model(tmp_path / "checkpoint.pt").state_dict()
    for k, v in model.state_dict().items():
        assert torch.equal(v, state[k]), k


def test_a_run_records_the_sha256_of_the_weights_it_started_from(tmp_path):
    from model.checkpoint import PROJECT_LICENCE, file_sha256, save_checkpoint

    start = train(TrainConfig(out=str(tmp_path / "scratch"), **{**FAST, "steps": 1}))
    scratch = torch.load(tmp_path / "scratch" / "checkpoint.pt", weights_only=True)
    assert scratch["init_sha256"] is None and load_model(start).metadata["init_sha256"] is None
    began = file_sha256(start)

    class Crash(Exception):
        pass

    def crash_at_step_4(record):
        if record["step"] == 4:
            raise Crash

    run = tmp_path / "run"
    with pytest.raises(Crash):
        train(TrainConfig(out=str(run), init=str(start), **FAST), crash_at_step_4)
    assert torch.load(run / "checkpoint.pt", weights_only=True)["init_sha256"] == began
    # the file at the --init path changes (as the shipped default does when a stage ships):
    # the resumed run still records the weights it began from, not the file's new hash
    torch.manual_seed(9)
    save_checkpoint(load_model("random:tiny"), start, provenance="test", licence=PROJECT_LICENCE)
    assert file_sha256(start) != began
    final = train(TrainConfig(out=str(run), init=str(start), **FAST), resume=True)
    assert load_model(final).metadata["init_sha256"] == began
    assert torch.load(run / "checkpoint.pt", weights_only=True)["init_sha256"] == began


def test_disparity_only_run_uses_no_mask(tmp_path):
    train(TrainConfig(out=str(tmp_path), reconstruction=False, consistency=False, **FAST))
    for record in read_log(tmp_path):
        assert record["mask_ratio"] == 0.0
        assert "reconstruction" not in record and "consistency" not in record


def test_lr_schedule_warms_up_then_decays_to_min():
    cfg = TrainConfig(steps=100, warmup_steps=10, lr=1e-3, min_lr=1e-5)
    lrs = [get_lr(s, cfg) for s in range(100)]
    assert lrs[0] == pytest.approx(1e-4) and lrs[9] == pytest.approx(1e-3)
    assert all(a >= b for a, b in zip(lrs[10:], lrs[11:], strict=False))
    assert lrs[-1] == pytest.approx(1e-5, rel=0.05)


def test_no_weight_decay_on_biases_and_norms():
    from model import build_model

    model = build_model("tiny")
    decay, no_decay = param_groups(model, 0.05)
    names = {id(p): n for n, p in model.named_parameters()}
    assert all(p.ndim >= 2 and not names[id(p)].endswith(".bias") for p in decay["params"])
    assert any(names[id(p)] == "enc_norm.weight" for p in no_decay["params"])
    assert no_decay["weight_decay"] == 0.0


@pytest.mark.parametrize("change, message", [
    (dict(crop=(100, 128)), "multiples of 32"),
    (dict(dataset="kitti2015"), "--data-root"),
    (dict(precision="int8"), "precision"),
    (dict(mask_min=0.6, mask_max=0.5), "r_min"),
    (dict(ema_decay=1.0), r"ema_decay must be in \[0, 1\)"),
    (dict(ema_decay=-0.1), r"ema_decay must be in \[0, 1\)"),
])
def test_bad_configs_say_what_to_fix(change, message):
    with pytest.raises(ValueError, match=message):
        TrainConfig(**{**FAST, **change})


@pytest.mark.parametrize("scenes, message", [
    ({"min_layer": 6}, r"unknown generator settings \['min_layer'\]; known: .*'min_layers'"),
    ({"width": 512}, r"cannot set \['width'\]: use the run's crop"),
    ({"thin_prob": 1.5}, "thin_prob is a probability"),
    ({"min_layers": "six"}, "min_layers must be a whole number, got 'six'"),
    ({"min_layers": 6.5}, "min_layers must be a whole number"),
    ({"photometric": 1}, "photometric must be true or false"),
    ({"thin_prob": True}, "thin_prob must be a number"),
    ([6], r"scenes\[0\]: scenes must be a mapping of generator settings"),
    ("busy", "mapping of generator settings, .*or a list of them"),
    ([], "an empty list mixes nothing"),
    ([{"min_layers": 6}, {"thin_prob": 2}], r"scenes\[1\]: .*thin_prob is a probability"),
    ([{}, {"width": 512}], r"scenes\[1\]: scenes cannot set \['width'\]"),
])
def test_bad_scene_settings_say_what_to_fix(scenes, message):
    with pytest.raises(ValueError, match=message):
        TrainConfig(**FAST, scenes=scenes)


def test_scene_settings_need_the_synthetic_generator():
    with pytest.raises(ValueError, match="scenes sets the synthetic generator"):
        TrainConfig(**FAST, dataset="folder", data_root="x", scenes={"min_layers": 6})


def test_scene_settings_reach_the_generator():
    from model.data.batches import BatchPlan, SyntheticBatches

    plan = BatchPlan(batch_size=2, seed=3)
    plain = SyntheticBatches((64, 128), plan, torch.device("cpu"))
    busy = SyntheticBatches((64, 128), plan, torch.device("cpu"),
                            scenes={"min_layers": 10, "max_layers": 10, "photometric": False})
    (generator,) = busy.generators
    assert generator.config.min_layers == 10 and not generator.config.photometric
    assert plain.generators[0].config.min_layers == 4
    assert not torch.equal(busy(0)["left"], plain(0)["left"])  # other scenes, same seeds


def test_a_scene_mixture_draws_sample_i_from_entry_i_mod_its_length():
    from model.data.batches import BatchPlan, SyntheticBatches

    plan, cpu = BatchPlan(batch_size=4, seed=5), torch.device("cpu")
    sparse, busy = {"min_layers": 0, "max_layers": 0}, {"min_layers": 12, "max_layers": 12}
    mixed = SyntheticBatches((64, 128), plan, cpu, scenes=[sparse, busy])
    alone = [SyntheticBatches((64, 128), plan, cpu, scenes=part) for part in (sparse, busy)]
    for step in (0, 3):  # sample ids 0-3 and 12-15: even ones sparse, odd ones busy
        got, want = mixed(step), [batches(step) for batches in alone]
        for key in ("left", "right", "disparity", "valid"):
            for j in range(4):
                assert torch.equal(got[key][j], want[j % 2][key][j]), (step, key, j)
    held = mixed.held_out(3, start=1)  # held-out scene 1 + j, from entry (1 + j) mod 2
    for j in range(3):
        assert torch.equal(held["left"][j], alone[(1 + j) % 2].held_out(3, start=1)["left"][j])
    assert not torch.equal(want[0]["left"], want[1]["left"])  # the entries differ
    assert mixed.generators[1]._pool is mixed.generators[0]._pool  # shared, not rebuilt
    one = SyntheticBatches((64, 128), plan, cpu, scenes=[busy])
    assert torch.equal(one(2)["left"], alone[1](2)["left"])  # a list of one = the mapping


def test_resume_refuses_other_scene_settings(tmp_path):
    run = tmp_path / "run"
    cfg = dict(FAST, out=str(run), scenes={"min_layers": 6, "max_layers": 14})
    train(TrainConfig(**{**cfg, "steps": 3}))
    kept = {name: (run / name).read_bytes() for name in ("checkpoint.pt", "config.json",
                                                          "log.jsonl")}
    with pytest.raises(ValueError, match="began with scenes .*'min_layers': 6.*not \\{\\}"):
        train(TrainConfig(**{**cfg, "scenes": {}}), resume=True)
    assert {name: (run / name).read_bytes() for name in kept} == kept  # nothing rewritten
    train(TrainConfig(**cfg), resume=True)
    assert [r["step"] for r in read_log(run)] == [1, 2, 3, 4, 5, 6]
    assert json.loads((run / "config.json").read_text())["scenes"]["max_layers"] == 14


def test_the_moving_average_follows_the_weights_step_by_step(tmp_path):
    """model-ema.safetensors is avg_1 = w_1, avg_k = d avg_(k-1) + (1 - d) w_k over the
    weights w_k after each step, read from the checkpoint each step writes."""
    run, decay = tmp_path / "run", 0.6
    seen = []

    def read_last_step(record):  # called before step k's checkpoint: it holds step k - 1
        if record["step"] > 1:
            seen.append(torch.load(run / "checkpoint.pt", weights_only=True)["model"])

    final = train(TrainConfig(out=str(run), ema_decay=decay, **{**FAST, "ckpt_every": 1}),
                  read_last_step)
    weights = [*seen, load_model(final).state_dict()]
    assert len(weights) == FAST["steps"]
    expected = {k: v.clone() for k, v in weights[0].items()}
    for w in weights[1:]:
        for k in expected:
            if expected[k].is_floating_point():
                expected[k] = decay * expected[k] + (1 - decay) * w[k]
    average = load_model(run / EMA_WEIGHTS).state_dict()
    assert average.keys() == expected.keys()
    for k in expected:
        torch.testing.assert_close(average[k], expected[k], rtol=1e-5, atol=1e-6)
    moved = [k for k in expected if not torch.equal(average[k], weights[-1][k])]
    assert moved, "the average is just the last weights"
    last = read_log(run)[-1]
    assert math.isfinite(last["val_ema"]["epe"]) and last["val_ema"] != last["val"]


def test_a_resumed_run_continues_its_moving_average_exactly(tmp_path):
    cfg = dict(FAST, ema_decay=0.7)
    train(TrainConfig(out=str(tmp_path / "a"), **cfg))

    def crash_at_step_4(record):
        if record["step"] == 4:
            raise RuntimeError("crash")

    with pytest.raises(RuntimeError):
        train(TrainConfig(out=str(tmp_path / "b"), **cfg), crash_at_step_4)
    train(TrainConfig(out=str(tmp_path / "b"), **cfg), resume=True)
    a, b = (load_model(tmp_path / r / EMA_WEIGHTS).state_dict() for r in "ab")
    for k in a:
        torch.testing.assert_close(a[k], b[k], rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize("began, resumed, message", [
    (0.0, 0.9, "began without an average of its weights"),
    (0.9, 0.0, "began with an average of its weights.*--ema-decay 0.9"),
])
def test_resume_refuses_to_start_or_drop_the_moving_average(tmp_path, began, resumed, message):
    run = tmp_path / "run"
    train(TrainConfig(out=str(run), ema_decay=began, **{**FAST, "steps": 3}))
    kept = {name: (run / name).read_bytes() for name in ("checkpoint.pt", "config.json",
                                                          "log.jsonl")}
    with pytest.raises(ValueError, match=message):
        train(TrainConfig(out=str(run), ema_decay=resumed, **FAST), resume=True)
    assert {name: (run / name).read_bytes() for name in kept} == kept  # nothing rewritten


def test_unknown_config_fields_are_listed():
    with pytest.raises(ValueError, match="unknown training config fields \\['bogus'\\]"):
        TrainConfig.from_dict({"bogus": 1})


def test_wrong_data_root_names_the_folder(tmp_path):
    cfg = TrainConfig(out=str(tmp_path / "run"), dataset="folder",
                      data_root=str(tmp_path / "missing"), **{k: v for k, v in FAST.items()})
    with pytest.raises(FileNotFoundError, match="missing"):
        train(cfg)


def test_crop_larger_than_the_images_is_refused(tmp_path):
    from PIL import Image

    for side in ("left", "right"):
        (tmp_path / "data" / side).mkdir(parents=True)
        Image.new("RGB", (96, 48)).save(tmp_path / "data" / side / "a.png")
    cfg = TrainConfig(out=str(tmp_path / "run"), dataset="folder",
                      data_root=str(tmp_path / "data"), **FAST)
    with pytest.raises(ValueError, match="crop"):
        train(cfg)


def test_resume_without_checkpoint_says_so(tmp_path):
    with pytest.raises(FileNotFoundError, match="--resume"):
        train(TrainConfig(out=str(tmp_path), **FAST), resume=True)


def test_resume_refuses_a_changed_texture_folder(tmp_path):
    textures = tmp_path / "textures"
    textures.mkdir()
    shipped = Path(__file__).resolve().parents[1] / "model" / "recipes" / "textures"
    for name in ("brick-0.jpg", "text-1.jpg"):
        (textures / name).write_bytes((shipped / name).read_bytes())
    run = tmp_path / "run"
    cfg = dict(FAST, out=str(run), texture_dir=str(textures))
    train(TrainConfig(**{**cfg, "steps": 3}))
    checkpoint, log = (run / "checkpoint.pt").read_bytes(), (run / "log.jsonl").read_text()

    (textures / "grass-0.jpg").write_bytes((shipped / "grass-0.jpg").read_bytes())
    with pytest.raises(ValueError, match="texture folder .* is not the one the run"):
        train(TrainConfig(**cfg), resume=True)
    assert (run / "checkpoint.pt").read_bytes() == checkpoint  # nothing lost or rewritten
    assert (run / "log.jsonl").read_text() == log

    (textures / "grass-0.jpg").unlink()  # the folder as it was: the run continues
    train(TrainConfig(**cfg), resume=True)
    assert [r["step"] for r in read_log(run)] == [1, 2, 3, 4, 5, 6]


def test_fp16_on_cpu_is_refused_before_any_work(tmp_path):
    with pytest.raises(ValueError, match="fp16 training needs CUDA.*else fp32"):
        train(TrainConfig(out=str(tmp_path / "run"), device="cpu", **{**FAST, "precision": "fp16"}))
    assert not (tmp_path / "run").exists()


def test_bf16_where_the_cpu_emulates_it_warns_once(tmp_path, monkeypatch, caplog):
    from model import layers

    monkeypatch.setattr(layers, "CPU_BF16", False)
    with caplog.at_level("WARNING", logger="model.train"):
        train(TrainConfig(out=str(tmp_path), device="cpu", **{**FAST, "steps": 1,
                                                              "precision": "bf16"}))
    warned = [r.getMessage() for r in caplog.records if r.name == "model.train"]
    assert len(warned) == 1 and "bf16 is emulated" in warned[0] and "--precision fp32" in warned[0]


def test_cli_train_with_config_file_and_flags(tmp_path, capsys):
    config = tmp_path / "cfg.json"
    config.write_text(json.dumps({"preset": "tiny", "steps": 50, "batch_size": 2,
                                  "crop": [64, 128], "precision": "fp32"}))
    rc = cli_main(["train", "--config", str(config), "--steps", "3", "--out",
                   str(tmp_path / "run"), "--no-consistency", "--warmup-steps", "1"])
    assert rc == 0
    log = read_log(tmp_path / "run")
    assert len(log) == 3 and "consistency" not in log[0]
    assert (tmp_path / "run" / "model.safetensors").exists()


def test_cli_train_scenes_flag(tmp_path, capsys):
    run = tmp_path / "run"
    args = ["train", "--preset", "tiny", "--steps", "1", "--batch-size", "1", "--crop",
            "64x128", "--precision", "fp32", "--out", str(run)]
    assert cli_main([*args, "--scenes", '{"thin_prob": 0.5}']) == 0
    assert json.loads((run / "config.json").read_text())["scenes"] == {"thin_prob": 0.5}
    with pytest.raises(SystemExit) as exit_info:
        cli_main([*args, "--scenes", "thin_prob=0.5"])
    assert exit_info.value.code == 2
    assert "give a JSON object" in capsys.readouterr().err
    mix = '[{"thin_prob": 0.5}, {"min_layers": 8}]'
    assert cli_main([*args, "--out", str(tmp_path / "mix"), "--scenes", mix]) == 0
    assert json.loads((tmp_path / "mix" / "config.json").read_text())["scenes"] == \
        [{"thin_prob": 0.5}, {"min_layers": 8}]


def test_cli_train_bad_config_file_exits_2(tmp_path, capsys):
    config = tmp_path / "cfg.json"
    config.write_text('{"steps": 3, "typo_field": 1}')
    assert cli_main(["train", "--config", str(config), "--out", str(tmp_path / "r")]) == 2
    assert "typo_field" in capsys.readouterr().err


@pytest.mark.e2e
def test_two_process_gloo_torchrun(tmp_path):
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node=2",
           "-m", "model.cli", "train", "--preset", "tiny", "--steps", "3", "--batch-size", "2",
           "--crop", "64x128", "--precision", "fp32", "--warmup-steps", "1", "--threads", "1",
           "--out", str(tmp_path / "ddp")]
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    result = subprocess.run(cmd, capture_output=True, text=True, timeout=300, env=env)
    assert result.returncode == 0, result.stderr[-3000:]
    log = read_log(tmp_path / "ddp")
    assert [r["step"] for r in log] == [1, 2, 3]
    assert load_model(tmp_path / "ddp" / "model.safetensors").config.name == "tiny"
