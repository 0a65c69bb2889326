"""`unitt eval` over a Middlebury-layout folder agrees with metrics of `unitt predict`."""

from __future__ import annotations

import json

import numpy as np
import pytest
from PIL import Image

from model.cli import main as cli_main
from model.data.io import read_pfm, write_pfm
from model.metrics import MetricAccumulator


@pytest.fixture
def middlebury(tmp_path):
    rng = np.random.default_rng(1)
    root = tmp_path / "mb"
    for i, shift in enumerate((3, 6)):
        scene = root / f"scene{i}"
        scene.mkdir(parents=True)
        base = rng.integers(0, 256, size=(64, 160 + shift, 3), dtype=np.uint8)
        Image.fromarray(base[:, :160]).save(scene / "im0.png")
        Image.fromarray(base[:, shift:160 + shift]).save(scene / "im1.png")
        gt = np.full((64, 160), float(shift), np.float32)
        gt[:, :shift] = np.inf
        write_pfm(scene / "disp0GT.pfm", gt)
        (scene / "calib.txt").write_text(
            "cam0=[100 0 80; 0 100 32; 0 0 1]\ncam1=[100 0 80; 0 100 32; 0 0 1]\n"
            "doffs=0\nbaseline=100\nwidth=160\nheight=64\nndisp=32\n")
    return root


def test_eval_matches_metrics_of_predict(middlebury, tmp_path, tiny_model):
    from model.checkpoint import save_checkpoint

    ckpt = str(save_checkpoint(tiny_model, tmp_path / "tiny.safetensors", provenance="test",
                               licence="MIT"))
    out_json = tmp_path / "eval.json"
    out_md = tmp_path / "eval.md"
    assert cli_main(["eval", "--dataset", "middlebury", "--root", str(middlebury),
                     "--checkpoint", ckpt, "--json", str(out_json),
                     "--markdown", str(out_md), "--baseline", "sgbm"]) == 0
    report = json.loads(out_json.read_text())
    assert [r["method"] for r in report] == ["unitt (tiny)", "sgbm"]
    acc = MetricAccumulator()
    for scene in sorted(middlebury.iterdir()):
        pred_path = tmp_path / f"{scene.name}.pfm"
        assert cli_main(["predict", str(scene / "im0.png"), str(scene / "im1.png"), "-o",
                         str(pred_path), "--checkpoint", ckpt]) == 0
        acc.add(read_pfm(pred_path), read_pfm(scene / "disp0GT.pfm"))
    expected = acc.aggregate("pixel")
    got = report[0]["aggregate_pixel_weighted"]
    for key in ("epe", "bad1", "bad3", "d1", "rmse"):
        assert got[key] == pytest.approx(expected[key], rel=1e-4, abs=1e-4), key
    assert len(report[0]["per_image"]) == 2
    assert "| sgbm |" in out_md.read_text()


def test_eval_unknown_dataset_lists_known(tmp_path, capsys):
    assert cli_main(["eval", "--dataset", "nope", "--root", str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert "middlebury" in err and "kitti2015" in err


def test_eval_wrong_layout_says_expected_and_found(tmp_path, capsys):
    (tmp_path / "junk").mkdir()
    assert cli_main(["eval", "--dataset", "middlebury", "--root", str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert "im0.png" in err and "junk" in err


def test_eval_refine_runs_the_refinement(middlebury, tmp_path, tiny_model, monkeypatch):
    import model.predictor as predictor_mod
    from model.checkpoint import save_checkpoint

    calls = []
    original = predictor_mod.refine_disparity

    def spy(left, right, disparity, config, uncertainty=None):
        calls.append(disparity.shape)
        assert uncertainty is not None and uncertainty.shape == disparity.shape
        return original(left, right, disparity, config, uncertainty=uncertainty)

    monkeypatch.setattr(predictor_mod, "refine_disparity", spy)
    ckpt = str(save_checkpoint(tiny_model, tmp_path / "tiny.safetensors", provenance="test",
                               licence="MIT"))
    out_json = tmp_path / "eval.json"
    assert cli_main(["eval", "--dataset", "middlebury", "--root", str(middlebury),
                     "--checkpoint", ckpt, "--json", str(out_json), "--refine"]) == 0
    (row,) = json.loads(out_json.read_text())
    assert row["method"] == "unitt (tiny) +refine"
    assert calls == [(64, 160)] * len(row["per_image"]) and len(calls) == 2
