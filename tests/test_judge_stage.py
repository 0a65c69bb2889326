"""bench/judge_stage.py: the model card's rule, and blends judged as the files that would ship."""

from __future__ import annotations

import json
import sys

import pytest
import torch
from safetensors import safe_open

from model import load_model
from model.checkpoint import PROJECT_LICENCE, file_sha256, save_checkpoint
from model.data.evalsets import synthetic_pairs
from model.train import TrainConfig, train


def _figures(epe=1.0, refined_epe=0.8, bad8=3.0, bad2=6.0, refined_bad2=5.0):
    return {"epe": epe, "bad2": bad2, "bad8": bad8, "refined_epe": refined_epe,
            "refined_bad2": refined_bad2}


def _float_dtypes(path) -> set[torch.dtype]:
    """The dtypes a checkpoint file stores its floating-point tensors in."""
    with safe_open(str(path), "pt") as f:
        return {t.dtype for t in (f.get_tensor(k) for k in f.keys())  # noqa: SIM118
                if t.is_floating_point()}


def test_a_rise_anywhere_fails_however_much_is_gained_elsewhere(bench) -> None:
    judge = bench("judge_stage")
    default = {"synthetic": _figures(2.0, 1.5), "sharp": _figures(1.0, 0.689)}
    better = {"synthetic": _figures(1.9, 1.4, bad8=2.5), "sharp": _figures(0.99, 0.689)}
    assert judge.violations(default, better) == []  # level counts as kept
    one_rise = {"synthetic": _figures(1.9, 1.4), "sharp": _figures(0.99, 0.690)}
    assert judge.violations(default, one_rise) == ["sharp: refined EPE 0.689 -> 0.69"]
    bad8 = {"synthetic": _figures(1.9, 1.4, bad8=3.01), "sharp": _figures(1.0, 0.689)}
    assert judge.violations(default, bad8) == ["synthetic: network bad@8 3 -> 3.01"]
    # bad@2 is reported, not ruled on
    bad2 = {"synthetic": _figures(2.0, 1.5, bad2=7.0, refined_bad2=6.0),
            "sharp": _figures(1.0, 0.689)}
    assert judge.violations(default, bad2) == []


def test_a_rise_says_how_large_it_is_before_rounding_but_the_rule_reads_the_printed_figure(
        bench) -> None:
    judge = bench("judge_stage")
    default = {"textures": {**_figures(0.293, 0.066), "epe_exact": 0.29342,
                            "bad8_exact": 0.0, "refined_epe_exact": 0.06645}}
    # 0.06645 -> 0.06659 crosses the rounding boundary: a rise as printed, 0.00014 in fact
    crossed = {"textures": {**_figures(0.293, 0.067), "epe_exact": 0.29256,
                            "bad8_exact": 0.0, "refined_epe_exact": 0.06659}}
    assert judge.violations(default, crossed) == [
        "textures: refined EPE 0.066 -> 0.067 (+0.00014 unrounded)"]
    # a rise that stays under the boundary (0.00004) is level as printed, so it passes
    level = {"textures": {**_figures(0.293, 0.066), "epe_exact": 0.2934,
                          "bad8_exact": 0.0, "refined_epe_exact": 0.06649}}
    assert judge.violations(default, level) == []


def test_figures_keep_the_rules_figures_unrounded_beside_the_printed_ones(tmp_path,
                                                                          bench) -> None:
    judge = bench("judge_stage")
    torch.manual_seed(0)
    weights = save_checkpoint(load_model("random:tiny"), tmp_path / "w.safetensors",
                              provenance="test", licence=PROJECT_LICENCE)
    found = judge.figures({"synthetic": synthetic_pairs(2, 64, 128)}, weights, None)
    row = found["synthetic"]
    for key, places in (("epe", 3), ("bad8", 2), ("refined_epe", 3)):
        assert round(row[key + judge.EXACT], places) == row[key]
    assert row["epe"] > 0 and row["refined_epe"] > 0


def test_the_table_has_a_row_per_set_and_the_cards_cells(bench) -> None:
    judge = bench("judge_stage")
    columns = {"shipped": {"synthetic": _figures(2.0104, 1.571)},
               "blend 0.2 (fp16)": {"synthetic": _figures(1.977, 1.547)}}
    lines = judge.table(columns).splitlines()
    assert lines[0] == "| set | shipped | blend 0.2 (fp16) |"
    assert lines[2] == ("| synthetic | 2.010 / 6.00 / 3.00, 1.571 / 5.00 | "
                        "1.977 / 6.00 / 3.00, 1.547 / 5.00 |")


def test_a_blend_is_judged_as_the_fp16_file_the_export_would_ship(tmp_path, bench) -> None:
    judge = bench("judge_stage")
    torch.manual_seed(0)
    run, default = load_model("random:tiny"), load_model("random:tiny")
    run_path = save_checkpoint(run, tmp_path / "run.safetensors", provenance="test",
                               licence=PROJECT_LICENCE)
    default_path = save_checkpoint(default, tmp_path / "default.safetensors",
                                   provenance="test", licence=PROJECT_LICENCE,
                                   dtype=torch.float16)
    out = judge.blend_file(load_model(run_path), load_model(default_path), 0.3,
                           tmp_path / "blend.safetensors")
    blended = load_model(out).state_dict()
    ours, theirs = run.state_dict(), load_model(default_path).state_dict()
    assert _float_dtypes(out) == {torch.float16}
    floats = [k for k, v in ours.items() if v.is_floating_point()]
    for k in floats:
        expected = (0.7 * theirs[k].float() + 0.3 * ours[k].float()).half().float()
        torch.testing.assert_close(blended[k].float(), expected, rtol=0, atol=1e-3)


def test_bad_arguments_are_refused_before_any_work(tmp_path, monkeypatch, capsys, bench) -> None:
    judge = bench("judge_stage")
    (tmp_path / "broken").mkdir()
    (tmp_path / "broken" / "checkpoint.pt").write_bytes(b"")
    for preset in ("tiny", "small"):
        save_checkpoint(load_model(f"random:{preset}"), tmp_path / preset / "model.safetensors",
                        provenance="test", licence=PROJECT_LICENCE)
    cases = [
        ([str(tmp_path), "--blend", "0.2", "1.5"], "must be in (0, 1]"),
        ([str(tmp_path), "--blend"], "nothing to judge"),
        ([str(tmp_path)], "holds no checkpoint.pt or model.safetensors"),
        ([str(tmp_path / "missing"), "--alone"], "holds no checkpoint.pt"),
        ([str(tmp_path / "broken")], "checkpoint.pt does not load as a model"),
        ([str(tmp_path / "small")], "is a 'small' model, not the shipped default's preset"),
        ([str(tmp_path / "tiny"), "--texture-dir", str(tmp_path / "none")],
         "is not a folder of .jpg textures"),
        ([str(tmp_path / "tiny"), "--average-with", str(tmp_path / "missing")],
         "missing holds no checkpoint.pt"),
        ([str(tmp_path / "tiny"), "--average-with", str(tmp_path / "small")],
         "is a 'small' model"),
        ([str(tmp_path / "tiny"), "--average-with", str(tmp_path / "tiny" / ".")],
         "given twice; name each run once"),
        ([str(tmp_path / "tiny"), "--draw", "-1"], "--draw must be 0 (the fixed sets) or more"),
        ([str(tmp_path / "tiny"), "--pairs", "0"], "--pairs must be 1 to 1000"),
    ]
    for argv, message in cases:
        monkeypatch.setattr(sys, "argv", ["judge_stage.py", *argv])
        with pytest.raises(SystemExit) as exit_info:
            judge.main()
        assert exit_info.value.code == 2
        assert message in capsys.readouterr().err


def test_validation_gives_the_trainers_figures_on_the_runs_own_scenes(tmp_path, bench) -> None:
    judge = bench("judge_stage")
    run = tmp_path / "run"
    train(TrainConfig(out=str(run), preset="tiny", steps=2, batch_size=2, crop=(64, 128),
                      warmup_steps=1, precision="fp32", val_scenes=2,
                      scenes=[{}, {"min_layers": 0, "max_layers": 1}]))
    logged = [json.loads(line) for line in (run / "log.jsonl").read_text().splitlines()][-1]
    torch.manual_seed(1)
    other = save_checkpoint(load_model("random:tiny"), tmp_path / "other.safetensors",
                            provenance="test", licence=PROJECT_LICENCE)
    found = judge.validation(run, {"run": run / "model.safetensors", "other": other})
    for key in ("epe", "bad1", "bad2", "bad3"):
        assert found["run"][key] == pytest.approx(logged["val"][key], rel=1e-4, abs=1e-4)
    assert found["other"]["epe"] != pytest.approx(found["run"]["epe"], rel=1e-3)
    # a folder without a training config says why instead of validating
    assert "does not give a training config" in judge.validation(tmp_path, {"other": other})


def test_average_with_judges_the_mean_of_the_runs_and_its_blends(tmp_path, monkeypatch, capsys,
                                                                 bench) -> None:
    judge = bench("judge_stage")
    torch.manual_seed(2)
    runs = {name: load_model("random:tiny") for name in ("a", "b", "c")}
    for name, model in runs.items():
        save_checkpoint(model, tmp_path / name / "model.safetensors", provenance="test",
                        licence=PROJECT_LICENCE)
    judged, stored = [], []  # each judged checkpoint's weights and float dtypes, in order

    def fake_figures(sets, checkpoint, cache):
        judged.append(load_model(checkpoint).state_dict())
        stored.append(_float_dtypes(checkpoint))
        return {name: _figures() for name in sets}

    monkeypatch.setattr(judge, "tuning_sets", lambda folder, *_: {"textures": []})
    monkeypatch.setattr(judge, "sets_digest", lambda sets: "0" * 64)
    monkeypatch.setattr(judge, "figures", fake_figures)
    monkeypatch.setattr(judge, "validation", lambda run, checkpoints: "not in this test")
    monkeypatch.setattr(sys, "argv", ["judge_stage.py", str(tmp_path / "a"), "--alone",
                                      "--blend", "0.5", "--average-with",
                                      str(tmp_path / "b"), str(tmp_path / "c")])
    judge.main()
    out = capsys.readouterr().out
    assert "average of 3 runs (fp16): passes" in out and "blend 0.5 (fp16): passes" in out
    assert f"{tmp_path / 'a'}, {tmp_path / 'b'}, {tmp_path / 'c'} record(s) no start" in out
    default, average, blend = judged
    # the mean alone is judged as the export ships it, in fp16, like the blends
    assert stored[1] == stored[2] == {torch.float16}
    states = [model.state_dict() for model in runs.values()]
    floats = [k for k, v in states[0].items() if v.is_floating_point()]
    for k in floats:
        mean = (states[0][k] + states[1][k] + states[2][k]) / 3
        torch.testing.assert_close(average[k].float(), mean.half().float(), rtol=0, atol=0)
        expected = (0.5 * default[k].float() + 0.5 * mean).half().float()
        torch.testing.assert_close(blend[k].float(), expected, rtol=0, atol=1e-3)


def test_ema_judges_the_moving_average_and_alone_the_last_weights_too(tmp_path, monkeypatch,
                                                                      capsys, bench) -> None:
    judge = bench("judge_stage")
    torch.manual_seed(3)
    last, average = load_model("random:tiny"), load_model("random:tiny")
    run = tmp_path / "run"
    save_checkpoint(last, run / "model.safetensors", provenance="test", licence=PROJECT_LICENCE)
    monkeypatch.setattr(sys, "argv", ["judge_stage.py", str(run), "--ema", "--alone"])
    with pytest.raises(SystemExit):  # no average written: the run trained without one
        judge.main()
    assert "holds no model-ema.safetensors: --ema judges the moving average" in \
        capsys.readouterr().err
    save_checkpoint(average, run / "model-ema.safetensors", provenance="test",
                    licence=PROJECT_LICENCE)
    judged, stored = {}, []

    def fake_figures(sets, checkpoint, cache):
        judged[len(judged)] = load_model(checkpoint).state_dict()
        stored.append(_float_dtypes(checkpoint))
        return {name: _figures() for name in sets}

    monkeypatch.setattr(judge, "tuning_sets", lambda folder, *_: {"textures": []})
    monkeypatch.setattr(judge, "sets_digest", lambda sets: "0" * 64)
    monkeypatch.setattr(judge, "figures", fake_figures)
    monkeypatch.setattr(judge, "validation", lambda run, checkpoints: "not in this test")
    monkeypatch.setattr(sys, "argv", ["judge_stage.py", str(run), "--ema", "--alone",
                                      "--blend", "0.5"])
    judge.main()
    out = capsys.readouterr().out
    for label in ("last weights alone (fp16)", "moving average alone (fp16)",
                  "blend 0.5 (fp16)"):
        assert f"{label}: passes" in out
    assert stored[1:] == [{torch.float16}] * 3
    default, judged_last, judged_average, blend = judged.values()
    for k, v in average.state_dict().items():
        if v.is_floating_point():
            torch.testing.assert_close(judged_last[k].float(), last.state_dict()[k].half().float(),
                                       rtol=0, atol=0)
            torch.testing.assert_close(judged_average[k].float(), v.half().float(), rtol=0, atol=0)
            expected = (0.5 * default[k].float() + 0.5 * v).half().float()
            torch.testing.assert_close(blend[k].float(), expected, rtol=0, atol=1e-3)


def test_runs_that_did_not_start_from_the_shipped_default_are_refused(tmp_path, monkeypatch,
                                                                      capsys, bench) -> None:
    judge = bench("judge_stage")
    from model.checkpoint import DEFAULT_CHECKPOINT

    shipped = file_sha256(DEFAULT_CHECKPOINT)
    for name, start in (("ours", shipped), ("theirs", "e" * 64)):
        save_checkpoint(load_model("default"), tmp_path / name / "model.safetensors",
                        provenance="test", licence=PROJECT_LICENCE, init_sha256=start)
    monkeypatch.setattr(judge, "tuning_sets", lambda folder, *_: {"textures": []})
    monkeypatch.setattr(judge, "figures", lambda *a: pytest.fail("judged a refused run"))
    monkeypatch.setattr(sys, "argv", ["judge_stage.py", str(tmp_path / "ours"), "--alone",
                                      "--average-with", str(tmp_path / "theirs")])
    with pytest.raises(SystemExit):
        judge.main()
    err = capsys.readouterr().err
    assert f"{tmp_path / 'theirs'} started from weights eeeeeeeeeeee..., not the default's " \
           f"({shipped[:12]}...)" in err
    assert f"{tmp_path / 'ours'} started" not in err
