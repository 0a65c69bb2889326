"""`unitt predict`: raw float32 outputs, previews, uncertainty, and error exits."""

from __future__ import annotations

import numpy as np
import pytest
from PIL import Image

import model as model_pkg
from model import Predictor
from model.cli import main
from model.data.io import read_image, read_pfm
from model.visualize import colorize_disparity, colorize_uncertainty


@pytest.fixture
def pair_files(tmp_path, stereo_pair) -> tuple[str, str]:
    left, right = tmp_path / "left.png", tmp_path / "right.png"
    Image.fromarray(stereo_pair[0]).save(left)
    Image.fromarray(stereo_pair[1]).save(right)
    return str(left), str(right)


@pytest.fixture
def used_models(monkeypatch: pytest.MonkeyPatch) -> list:
    """Every network `unitt predict` loads, so the test can rerun it through the Predictor."""
    loaded = []
    original = model_pkg.load_model

    def spy(*args, **kwargs):
        loaded.append(original(*args, **kwargs))
        return loaded[-1]

    monkeypatch.setattr(model_pkg, "load_model", spy)
    return loaded


def _expected(net, left: str, right: str, **settings):
    return Predictor(net, device="cpu", **settings).predict(read_image(left), read_image(right))


def test_predict_writes_raw_npy_and_pfm(tmp_path, pair_files, used_models, capsys) -> None:
    disp, unc = tmp_path / "disp.npy", tmp_path / "unc.pfm"
    args = ["predict", *pair_files, "-o", str(disp), "--uncertainty", str(unc),
            "--checkpoint", "random:tiny", "--device", "cpu", "--tile-overlap", "0.5"]
    assert main(args) == 0
    assert "disparity 128x64" in capsys.readouterr().out
    (net,) = used_models
    assert net.config.name == "tiny"
    ref = _expected(net, *pair_files, tile_overlap=0.5)
    written = np.load(disp)
    assert written.dtype == np.float32 and written.shape == (64, 128)
    np.testing.assert_allclose(written, ref.disparity, rtol=1e-5, atol=1e-6)
    unc_written = read_pfm(unc)
    assert unc_written.dtype == np.float32 and unc_written.shape == (64, 128)
    np.testing.assert_allclose(unc_written, ref.uncertainty, rtol=1e-5, atol=1e-6)


@pytest.fixture
def predictions(monkeypatch: pytest.MonkeyPatch) -> list:
    """Every Prediction that `unitt predict` computes (saves recomputing it in the test)."""
    results = []
    original = Predictor.predict

    def spy(self, *args, **kwargs):
        results.append(original(self, *args, **kwargs))
        return results[-1]

    monkeypatch.setattr(Predictor, "predict", spy)
    return results


def test_predict_pfm_disparity_and_png_previews(tmp_path, pair_files, predictions) -> None:
    disp, unc = tmp_path / "d.pfm", tmp_path / "u.png"
    assert main(["predict", *pair_files, "-o", str(disp), "--uncertainty", str(unc),
                 "--checkpoint", "random:tiny", "--device", "cpu"]) == 0
    (ref,) = predictions
    np.testing.assert_array_equal(read_pfm(disp), ref.disparity)
    img = np.asarray(Image.open(unc))
    assert img.dtype == np.uint8 and img.shape == (64, 128, 3)
    np.testing.assert_array_equal(img, colorize_uncertainty(ref.uncertainty))

    preview, raw = tmp_path / "d.png", tmp_path / "u.npy"
    assert main(["predict", *pair_files, "-o", str(preview), "--uncertainty", str(raw),
                 "--checkpoint", "random:tiny", "--device", "cpu"]) == 0
    ref = predictions[1]
    img = np.asarray(Image.open(preview))
    assert img.shape == (64, 128, 3)
    np.testing.assert_array_equal(img, colorize_disparity(ref.disparity))
    np.testing.assert_array_equal(np.load(raw), ref.uncertainty)


def test_bad_output_suffix_exits_2(tmp_path, pair_files, capsys) -> None:
    out = tmp_path / "disp.jpg"
    code = main(["predict", *pair_files, "-o", str(out), "--checkpoint", "random:tiny",
                 "--device", "cpu"])
    assert code == 2 and not out.exists()
    err = capsys.readouterr().err
    assert "disp.jpg" in err and ".npy" in err and ".pfm" in err and ".png" in err
    assert main(["predict", *pair_files, "-o", str(tmp_path / "d.npy"), "--uncertainty",
                 str(tmp_path / "u.tiff"), "--checkpoint", "random:tiny"]) == 2
    assert "u.tiff" in capsys.readouterr().err and not (tmp_path / "d.npy").exists()


def test_missing_input_and_bad_options_exit_2(tmp_path, pair_files, capsys) -> None:
    out = str(tmp_path / "d.npy")
    assert main(["predict", str(tmp_path / "nope.png"), pair_files[1], "-o", out,
                 "--checkpoint", "random:tiny"]) == 2
    assert "nope.png" in capsys.readouterr().err
    assert main(["predict", *pair_files, "-o", out, "--checkpoint", "random:tiny",
                 "--tile-overlap", "0.95"]) == 2
    assert "0.9" in capsys.readouterr().err
    with pytest.raises(SystemExit) as info:  # argparse: not one of the choices
        main(["predict", *pair_files, "-o", out, "--precision", "fp64"])
    assert info.value.code == 2


def test_compile_flag_compiles_the_tiles(tmp_path, pair_files, used_models, monkeypatch) -> None:
    compiled = []
    monkeypatch.setattr("torch.compile", lambda net, **kw: compiled.append(kw) or net)
    out = tmp_path / "disp.npy"
    assert main(["predict", *pair_files, "-o", str(out), "--checkpoint", "random:tiny",
                 "--device", "cpu", "--compile"]) == 0
    assert compiled == [{"dynamic": False, "options": {"freezing": True}}]
    np.testing.assert_allclose(np.load(out), _expected(used_models[0], *pair_files).disparity,
                               rtol=1e-5, atol=1e-6)


def test_refine_flag_writes_the_refined_disparity(tmp_path, pair_files, used_models) -> None:
    out = tmp_path / "disp.npy"
    assert main(["predict", *pair_files, "-o", str(out), "--checkpoint", "random:tiny",
                 "--device", "cpu", "--refine"]) == 0
    refined = _expected(used_models[0], *pair_files, refine=True)
    assert refined.refined.any()  # the test pair is textured: something was corrected
    np.testing.assert_allclose(np.load(out), refined.disparity, rtol=1e-5, atol=1e-6)
    assert not np.allclose(refined.disparity, _expected(used_models[0], *pair_files).disparity)
