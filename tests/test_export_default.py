"""bench/export_default.py: the summary of a continued run counts every stage."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import pytest
import torch

from model import load_model
from model.data.textures import folder_digest


def _run(tmp_path: Path, steps: int, batch: int) -> Path:
    run = tmp_path / f"run{steps}"
    run.mkdir()
    records = [
        {"step": s, "loss": 1.0 / s, "gate": 0.0, "pairs_per_s": 4.0} for s in range(1, steps + 1)
    ]
    records[-1]["val"] = {"epe": 2.5, "bad1": 50.0, "bad2": 30.0, "bad3": 20.0}
    (run / "log.jsonl").write_text("\n".join(json.dumps(r) for r in records))
    (run / "config.json").write_text(json.dumps({"batch_size": batch, "steps": steps}))
    return run


def _previous_default(tmp_path: Path) -> Path:
    """tmp_path/prev.json and its files: a one-stage default (random tiny weights, fp16)
    that runs continue with --init and export with --continues."""
    from model.checkpoint import PROJECT_LICENCE, file_sha256, save_checkpoint

    start = save_checkpoint(load_model("random:tiny"), tmp_path / "prev.safetensors",
                            provenance="test", licence=PROJECT_LICENCE, dtype=torch.float16)
    (tmp_path / "prev_log_summary.jsonl").write_text(json.dumps({"step": 50, "loss": 1.0}))
    (tmp_path / "prev.json").write_text(json.dumps(
        {"steps": 50, "pairs_seen": 400, "train_seconds": 10, "validation": [],
         "config": {"seed": 0}, "sha256": file_sha256(start)}))
    return start


def _export_to(tmp_path: Path, export, monkeypatch) -> Path:
    """Point the export's default checkpoint and log summary into tmp_path/out."""
    out = tmp_path / "out" / "default.safetensors"
    monkeypatch.setattr(export, "DEFAULT_CHECKPOINT", out)
    monkeypatch.setattr(export, "LOG_SUMMARY", out.with_name("default_log_summary.jsonl"))
    return out


def test_a_continued_run_sums_steps_pairs_and_time_over_its_stages(tmp_path, bench):
    export = bench("export_default")
    first = export.summarise_log(_run(tmp_path, 100, batch=8))
    first["wall_clock"] = "an hour"
    second = export.summarise_log(_run(tmp_path, 60, batch=4))
    chained = export.chain_stages(first, second)
    assert [s["steps"] for s in chained["stages"]] == [100, 60]
    assert chained["stages"][0]["wall_clock"] == "an hour"
    assert chained["steps"] == 160
    assert chained["pairs_seen"] == 100 * 8 + 60 * 4
    assert chained["train_seconds"] == first["train_seconds"] + second["train_seconds"] == 200 + 60
    assert chained["validation"] == second["validation"]
    third = export.chain_stages(chained, second)  # a third stage appends, never nests
    assert [s["steps"] for s in third["stages"]] == [100, 60, 60] and third["steps"] == 220


def test_runs_averaged_into_a_stage_count_in_the_totals_and_their_streams(tmp_path, bench):
    export = bench("export_default")
    first = export.summarise_log(_run(tmp_path, 100, batch=8))
    second = export.summarise_log(_run(tmp_path, 60, batch=4))
    other = {**export.summarise_log(_run(tmp_path, 50, batch=4)),
             "config": {"batch_size": 4, "steps": 50, "seed": 9}}
    chained = export.chain_stages(first, {**second, "average_of": [other]})
    assert chained["steps"] == 100 + 60 + 50
    assert chained["pairs_seen"] == 100 * 8 + 60 * 4 + 50 * 4
    assert chained["train_seconds"] == 200 + 60 + 50
    # the two stages share a stream (the longer one's 800 pairs); seed 9 is one of its own
    assert chained["unique_pairs"] == 800 + 200
    same_stream = {**other, "config": {"batch_size": 4, "steps": 50}}
    assert export.unique_pairs([first, {**second, "average_of": [same_stream]}]) == 800


def test_the_log_summary_keeps_every_50th_step_and_every_validation(tmp_path, bench):
    export = bench("export_default")
    lines = [json.loads(x) for x in export.log_summary_lines(_run(tmp_path, 120, 8), stage=2)]
    assert [r["step"] for r in lines] == [50, 100, 120]
    assert all(r["stage"] == 2 for r in lines) and "val" in lines[-1]
    assert all("averaged" not in r for r in lines)
    tagged = [json.loads(x) for x in export.log_summary_lines(tmp_path / "run120", 2, 1)]
    assert all(r["stage"] == 2 and r["averaged"] == 1 for r in tagged)


def test_unique_pairs_count_a_repeated_pair_stream_once(tmp_path, bench):
    export = bench("export_default")
    a, b = tmp_path / "a", tmp_path / "b"
    for folder in (a, b):  # the same images under two paths
        folder.mkdir()
        (folder / "brick.jpg").write_bytes(b"pixels")
    base = {"dataset": "synthetic", "seed": 0, "crop": [192, 384], "max_disparity": 64}

    def stage(pairs: int, **config) -> dict:
        return {"steps": pairs, "pairs_seen": pairs, "train_seconds": 1, "validation": [],
                "config": {**base, **config}}

    same = [stage(100, texture_dir=str(a)), stage(300, texture_dir=str(b)),
            stage(200, texture_dir=str(a), max_disparity=None)]  # None = 384 / 6 = 64
    assert export.unique_pairs(same) == 300
    assert export.unique_pairs([*same, stage(50, texture_dir=str(a), seed=8)]) == 350
    (b / "brick.jpg").write_bytes(b"other pixels")
    assert export.unique_pairs(same) == 300 + 200  # b is its own stream; a: 200 of 100, 200
    chained = export.chain_stages({"stages": same[:1]}, same[1])
    assert chained["pairs_seen"] == 400 and chained["unique_pairs"] == 400  # now distinct
    busy = stage(100, texture_dir=str(a), scenes={"min_layers": 8})
    assert export.unique_pairs([same[0], busy]) == 200  # other scenes from the same seeds
    assert export.unique_pairs([same[0], {**busy, "config": {**busy["config"], "scenes": {}}}]) \
        == 100  # no settings: the stream as before the field existed
    mixed = {**busy, "config": {**busy["config"], "scenes": [{"min_layers": 8}, {}]}}
    assert export.unique_pairs([busy, mixed]) == 200  # a mixture is a stream of its own
    listed = {**busy, "config": {**busy["config"], "scenes": [{"min_layers": 8}]}}
    assert export.unique_pairs([busy, listed]) == 100  # a list of one: the mapping's stream


def test_a_recorded_texture_digest_outlives_its_folder(tmp_path, bench):
    export = bench("export_default")
    folder = tmp_path / "textures"
    folder.mkdir()
    (folder / "brick.jpg").write_bytes(b"pixels")
    run = _run(tmp_path, 40, batch=2)
    config = json.loads((run / "config.json").read_text())
    (run / "config.json").write_text(json.dumps({**config, "texture_dir": str(folder)}))
    first = export.summarise_log(run)
    assert first["texture_digest"] == folder_digest(str(folder)) != str(folder)
    moved = {**first, "config": {**first["config"], "texture_dir": str(tmp_path / "gone")}}
    assert export.unique_pairs([first, moved]) == 80  # the same images: one stream
    unrecorded = {k: v for k, v in moved.items() if k != "texture_digest"}
    assert export.unique_pairs([first, unrecorded]) == 160  # only the path is left to compare


def test_blend_averages_floating_tensors_and_rejects_bad_weights(bench):
    export = bench("export_default")
    torch.manual_seed(0)
    mine, other = load_model("random:tiny"), load_model("random:tiny")
    before = {k: v.clone() for k, v in mine.state_dict().items()}
    theirs = other.state_dict()
    export.blend_weights(mine, other, 0.25)
    after = mine.state_dict()
    floats = [k for k, v in before.items() if v.is_floating_point()]
    assert floats and any(not torch.equal(before[k], theirs[k]) for k in floats)
    for k in floats:
        torch.testing.assert_close(after[k], 0.75 * theirs[k] + 0.25 * before[k])
    for bad in (0.0, -0.5, 1.5):
        with pytest.raises(ValueError, match="blend weight"):
            export.blend_weights(mine, other, bad)
    with pytest.raises(ValueError, match="different configs"):
        export.blend_weights(mine, load_model("random:small"), 0.5)


def test_average_is_the_mean_of_every_runs_floating_tensors(bench):
    export = bench("export_default")
    torch.manual_seed(0)
    runs = [load_model("random:tiny") for _ in range(3)]
    states = [{k: v.clone() for k, v in run.state_dict().items()} for run in runs]
    export.average_weights(runs[0], runs[1:])
    after = runs[0].state_dict()
    floats = [k for k, v in states[0].items() if v.is_floating_point()]
    assert floats and any(not torch.equal(states[0][k], states[2][k]) for k in floats)
    for k in floats:
        torch.testing.assert_close(after[k], (states[0][k] + states[1][k] + states[2][k]) / 3)
    # the others are read, not changed
    assert all(torch.equal(runs[2].state_dict()[k], states[2][k]) for k in floats)
    with pytest.raises(ValueError, match="different configs"):
        export.average_weights(runs[0], [runs[1], load_model("random:small")])


def test_continued_default_is_the_files_beside_its_summary_and_must_match_its_hash(tmp_path, bench):
    export = bench("export_default")
    summary = tmp_path / "mine.json"
    weights, log = tmp_path / "mine.safetensors", tmp_path / "mine_log_summary.jsonl"
    with pytest.raises(ValueError, match="no such file"):
        export.continued_default(summary, blend=False)
    summary.write_text("{not json")
    with pytest.raises(ValueError, match="not valid JSON"):
        export.continued_default(summary, blend=False)
    weights.write_bytes(b"weights")
    summary.write_text(json.dumps({"sha256": export.file_sha256(weights)}))
    with pytest.raises(ValueError, match="mine_log_summary.jsonl"):
        export.continued_default(summary, blend=False)
    log.write_text("{}\n")
    previous, got_weights, got_log = export.continued_default(summary, blend=True)
    assert (got_weights, got_log) == (weights, log) and previous["sha256"]
    weights.write_bytes(b"other weights")  # no longer the file the summary describes
    assert export.continued_default(summary, blend=False)[1] == weights  # hash only for --blend
    with pytest.raises(ValueError, match="does not match the sha256"):
        export.continued_default(summary, blend=True)
    weights.unlink()
    with pytest.raises(ValueError, match="missing .*mine.safetensors"):
        export.continued_default(summary, blend=True)


def test_the_licence_carries_the_credit_that_texture_images_ask_for(tmp_path, capsys,
                                                                    monkeypatch, bench):
    export = bench("export_default")
    folder = tmp_path / "textures"
    folder.mkdir()
    (folder / "LICENSES.txt").write_text(
        "Crops of these images:\n\n"
        "- brick.png (scikit-image): CC0\n"
        "- china.jpg (scikit-learn): CC BY 2.0 (https://creativecommons.org/licenses/by/2.0/),"
        " photograph by someone, https://www.flickr.com/photos/someone/1/\n")
    plain = {"config": {"texture_dir": None}}
    textured = {"config": {"texture_dir": str(folder)}}
    assert export.licence_with_credits([plain]) == export.PROJECT_LICENCE
    licence = export.licence_with_credits([plain, textured, textured])
    assert licence.startswith(export.PROJECT_LICENCE)
    assert licence.count("china.jpg (scikit-learn): CC BY 2.0") == 1  # once, however many stages
    assert "photograph by someone, https://www.flickr.com/photos/someone/1/" in licence
    assert "brick.png" not in licence  # CC0 asks for no credit
    averaged_in = export.licence_with_credits([plain, {**plain, "average_of": [textured]}])
    assert "china.jpg (scikit-learn): CC BY 2.0" in averaged_in  # a run averaged in counts
    gone = {"config": {"texture_dir": str(tmp_path / "gone")}}
    assert export.licence_with_credits([gone]) == export.PROJECT_LICENCE
    assert "cannot credit" in capsys.readouterr().out  # and says so
    recipe = {"config": {"texture_dir": "model/recipes/textures"}}  # as the recipes name it
    monkeypatch.chdir(tmp_path)  # found from the repository root, wherever this runs
    assert "china.jpg (scikit-learn): CC BY 2.0" in export.licence_with_credits([recipe])


def test_credits_recorded_at_an_export_stand_for_a_folder_gone_since(tmp_path, capsys, bench):
    export = bench("export_default")
    run, folder = tmp_path / "run", tmp_path / "textures"
    run.mkdir()
    folder.mkdir()
    (folder / "LICENSES.txt").write_text(
        "- china.jpg (scikit-learn): CC BY 2.0, photograph by someone\n- brick.png: CC0\n")
    (run / "config.json").write_text(json.dumps({"batch_size": 2, "texture_dir": str(folder)}))
    (run / "log.jsonl").write_text(json.dumps(
        {"step": 1, "loss": 1.0, "gate": 0.0, "pairs_per_s": 2.0}) + "\n")
    stage = export.summarise_log(run)
    assert stage["texture_credits"] == ["china.jpg (scikit-learn): CC BY 2.0, photograph by "
                                        "someone"]  # the CC0 image asks for none
    (folder / "LICENSES.txt").unlink()  # the folder changed after the export
    assert "photograph by someone" in export.licence_with_credits([stage])
    untextured = {"config": {"texture_dir": str(folder)}, "texture_credits": []}
    assert export.licence_with_credits([untextured]) == export.PROJECT_LICENCE
    assert "cannot credit" not in capsys.readouterr().out  # recorded: nothing to warn about
    assert "texture_credits" not in export.summarise_log(run)  # no listing: none recorded


def test_a_folder_changed_since_a_stage_without_recorded_credits_is_warned_of(tmp_path, capsys,
                                                                             bench):
    """A stage that recorded no texture_credits is credited with its folder as it is now;
    where that folder's content is not the one the stage trained on, the export says so."""
    export = bench("export_default")
    folder = tmp_path / "textures"
    folder.mkdir()
    (folder / "LICENSES.txt").write_text("- china.jpg (scikit-learn): CC BY 2.0, by someone\n")
    stage = {"config": {"texture_dir": str(folder)}, "texture_digest": folder_digest(folder)}
    assert "by someone" in export.licence_with_credits([stage])
    assert "has changed" not in capsys.readouterr().out  # the very folder: nothing to say
    (folder / "new-0.jpg").write_bytes(b"a crop added since")
    licence = export.licence_with_credits([stage, stage])
    assert "by someone" in licence  # still credited: the safe side
    warned = capsys.readouterr().out
    assert warned.count(f"texture folder {folder} has changed since a stage trained") == 1
    assert "record the stage's texture_credits" in warned
    recorded = {**stage, "texture_credits": ["china.jpg (scikit-learn): CC BY 2.0, by someone"]}
    assert export.licence_with_credits([recorded]) == licence
    assert "has changed" not in capsys.readouterr().out  # recorded: the folder is not read


def test_an_average_of_runs_ships_their_mean_and_records_every_run(tmp_path, monkeypatch,
                                                                   capsys, bench):
    export = bench("export_default")
    from model.checkpoint import file_sha256
    from model.train import TrainConfig, train

    torch.manual_seed(3)
    start = _previous_default(tmp_path)
    runs = []
    for seed in (4, 5):
        run = tmp_path / f"run{seed}"
        train(TrainConfig(out=str(run), preset="tiny", init=str(start), steps=2, batch_size=2,
                          crop=(64, 128), warmup_steps=1, lr=0.05, precision="fp32",
                          val_scenes=1, seed=seed))
        runs.append(run)
    out = _export_to(tmp_path, export, monkeypatch)
    argv = ["export_default.py", str(runs[0]), "--continues", str(tmp_path / "prev.json"),
            "--scenes", "1"]

    for extra, message in ((["--average-with", str(runs[0])], "given twice"),
                           (["--average-with", str(tmp_path)], "no checkpoint.pt")):
        monkeypatch.setattr(sys, "argv", [*argv, *extra])
        with pytest.raises(SystemExit):
            export.main()
        assert message in capsys.readouterr().err and not out.exists()

    # a default that records other weights than the runs started from is not theirs
    (tmp_path / "other_log_summary.jsonl").write_text(json.dumps({"step": 50, "loss": 1.0}))
    (tmp_path / "other.json").write_text(json.dumps(
        {"steps": 50, "pairs_seen": 400, "train_seconds": 10, "validation": [],
         "config": {"seed": 0}, "sha256": "f" * 64}))
    monkeypatch.setattr(sys, "argv", [*argv[:2], "--continues", str(tmp_path / "other.json"),
                                      "--average-with", str(runs[1])])
    with pytest.raises(SystemExit):
        export.main()
    err = capsys.readouterr().err
    assert f"{runs[0]} started from weights {file_sha256(start)[:12]}" in err
    assert f"{runs[1]} started from" in err and "ffffffffffff" in err and not out.exists()

    monkeypatch.setattr(sys, "argv", [*argv, "--average-with", str(runs[1]), "--blend", "0.5"])
    export.main()
    summary = json.loads(out.with_suffix(".json").read_text())
    stage = summary["stages"][-1]
    assert stage["init_sha256"] == stage["average_of"][0]["init_sha256"] == file_sha256(start)
    assert [r["config"]["seed"] for r in stage["average_of"]] == [5]
    assert stage["average_of"][0]["weights_sha256"] == file_sha256(runs[1] / "checkpoint.pt")
    assert summary["steps"] == 50 + 2 + 2 and summary["pairs_seen"] == 400 + 4 + 4
    shipped = load_model(out).state_dict()
    a, b = (load_model(r / "checkpoint.pt").state_dict() for r in runs)
    prev = load_model(start).state_dict()
    # far enough apart that shipping either run alone would fail the comparison below
    assert max((a[k] - b[k]).abs().max().item() for k in a if a[k].is_floating_point()) > 0.05
    for k, v in shipped.items():
        if v.is_floating_point():
            expected = 0.5 * prev[k].float() + 0.5 * (a[k] + b[k]).float() / 2
            torch.testing.assert_close(v.float(), expected, rtol=0, atol=2e-3)
    logged = [json.loads(x) for x in export.LOG_SUMMARY.read_text().splitlines()]
    assert {r.get("averaged", 0) for r in logged if r["stage"] == 2} == {0, 1}


def test_ema_ships_the_moving_average_and_records_its_decay_and_validation(tmp_path,
                                                                           monkeypatch,
                                                                           capsys, bench):
    export = bench("export_default")
    from model.checkpoint import file_sha256
    from model.train import EMA_WEIGHTS, TrainConfig, train

    torch.manual_seed(4)
    start = _previous_default(tmp_path)
    out = _export_to(tmp_path, export, monkeypatch)
    cfg = dict(preset="tiny", init=str(start), steps=3, batch_size=2, crop=(64, 128),
               warmup_steps=1, lr=0.05, precision="fp32", val_scenes=1, seed=6)
    plain, averaged = tmp_path / "plain", tmp_path / "averaged"
    train(TrainConfig(out=str(plain), **cfg))
    train(TrainConfig(out=str(averaged), ema_decay=0.5, **cfg))
    argv = ["export_default.py", "--continues", str(tmp_path / "prev.json"), "--scenes", "1",
            "--ema"]
    monkeypatch.setattr(sys, "argv", [argv[0], str(plain), *argv[1:]])
    with pytest.raises(SystemExit):  # trained without an average: nothing to ship
        export.main()
    assert f"no {EMA_WEIGHTS}" in capsys.readouterr().err and not out.exists()

    monkeypatch.setattr(sys, "argv", [argv[0], str(averaged), *argv[1:]])
    export.main()
    stage = json.loads(out.with_suffix(".json").read_text())["stages"][-1]
    assert stage["moving_average"] == {"decay": 0.5,
                                       "weights_sha256": file_sha256(averaged / EMA_WEIGHTS)}
    assert stage["validation_ema"][-1]["step"] == 3 and "epe" in stage["validation_ema"][-1]
    shipped, average = load_model(out).state_dict(), load_model(averaged / EMA_WEIGHTS)
    last = load_model(averaged / "checkpoint.pt").state_dict()
    floats = [k for k, v in shipped.items() if v.is_floating_point()]
    assert any(not torch.allclose(average.state_dict()[k], last[k], atol=1e-3) for k in floats)
    for k in floats:
        torch.testing.assert_close(shipped[k].float(), average.state_dict()[k], rtol=0,
                                   atol=2e-3)
