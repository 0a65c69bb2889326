"""Round trips and error messages of model.data.io."""

from __future__ import annotations

import os
from pathlib import Path

import cv2
import numpy as np
import pytest
from PIL import Image

from model.data import io as dio


@pytest.fixture()
def rng() -> np.random.Generator:
    return np.random.default_rng(0)


# --------------------------------------------------------------------------- PFM
def test_pfm_grey_round_trip_keeps_inf_nan_and_sign(tmp_path: Path,
                                                    rng: np.random.Generator) -> None:
    array = rng.normal(size=(5, 7)).astype(np.float32) * 100
    array[0, 0], array[1, 2], array[4, 6] = np.inf, np.nan, -3.5
    path = tmp_path / "d.pfm"
    dio.write_pfm(path, array)
    back = dio.read_pfm(path)
    assert back.dtype == np.float32 and back.shape == (5, 7)
    np.testing.assert_array_equal(back, array)  # equal_nan by default for arrays


def test_pfm_colour_round_trip(tmp_path: Path, rng: np.random.Generator) -> None:
    array = rng.normal(size=(4, 6, 3)).astype(np.float32)
    path = tmp_path / "c.pfm"
    dio.write_pfm(path, array)
    assert path.read_bytes().startswith(b"PF\n")
    np.testing.assert_array_equal(dio.read_pfm(path), array)


def test_pfm_file_layout_is_bottom_to_top_little_endian(tmp_path: Path) -> None:
    array = np.arange(6, dtype=np.float32).reshape(2, 3)
    path = tmp_path / "a.pfm"
    dio.write_pfm(path, array)
    data = path.read_bytes()
    assert data.startswith(b"Pf\n3 2\n-1")
    body = np.frombuffer(data[-24:], "<f4")
    np.testing.assert_array_equal(body, [3, 4, 5, 0, 1, 2])


def test_pfm_big_endian_positive_scale(tmp_path: Path) -> None:
    rows_bottom_up = np.array([[3, 4, 5], [0, 1, 2]], ">f4")
    path = tmp_path / "be.pfm"
    path.write_bytes(b"Pf\n3 2\n1.0\n" + rows_bottom_up.tobytes())
    np.testing.assert_array_equal(dio.read_pfm(path), [[0, 1, 2], [3, 4, 5]])


def test_pfm_truncated_and_garbage_name_the_file(tmp_path: Path) -> None:
    path = tmp_path / "short.pfm"
    dio.write_pfm(path, np.zeros((8, 8), np.float32))
    path.write_bytes(path.read_bytes()[:-5])
    with pytest.raises(ValueError, match=r"short\.pfm.*truncated"):
        dio.read_pfm(path)
    bad = tmp_path / "bad.pfm"
    bad.write_bytes(b"P6\n1 1\n255\n\x00\x00\x00")
    with pytest.raises(ValueError, match=r"bad\.pfm"):
        dio.read_pfm(bad)
    with pytest.raises(FileNotFoundError, match="missing.pfm"):
        dio.read_pfm(tmp_path / "missing.pfm")


# --------------------------------------------------------------------------- KITTI
def test_kitti_round_trip_and_invalid_handling(tmp_path: Path) -> None:
    disparity = np.array([[1.5, 0.0, np.inf], [np.nan, -2.0, 300.0], [1e-4, 12.25, 255.0]],
                         np.float32)
    path = tmp_path / "k.png"
    dio.write_kitti_disparity(path, disparity)
    raw = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    assert raw.dtype == np.uint16
    np.testing.assert_array_equal(raw, [[384, 0, 0], [0, 0, 65535], [1, 3136, 65280]])
    back = dio.read_kitti_disparity(path)
    assert back.dtype == np.float32
    expected = np.array([[1.5, np.inf, np.inf], [np.inf, np.inf, 65535 / 256],
                         [1 / 256, 12.25, 255.0]], np.float32)
    np.testing.assert_array_equal(back, expected)


def test_kitti_rejects_8bit_and_truncated(tmp_path: Path) -> None:
    eight = tmp_path / "eight.png"
    Image.fromarray(np.full((4, 4), 7, np.uint8)).save(eight)
    with pytest.raises(ValueError, match=r"eight\.png.*16-bit"):
        dio.read_kitti_disparity(eight)
    cut = tmp_path / "cut.png"
    dio.write_kitti_disparity(cut, np.ones((64, 64), np.float32))
    cut.write_bytes(cut.read_bytes()[:40])
    with pytest.raises(ValueError, match=r"cut\.png"):
        dio.read_kitti_disparity(cut)


# --------------------------------------------------------------------------- images
@pytest.mark.parametrize("suffix", [".png", ".ppm", ".bmp", ".tif", ".webp"])
def test_read_image_lossless_types_are_exact_rgb(tmp_path: Path, rng: np.random.Generator,
                                                 suffix: str) -> None:
    rgb = rng.integers(0, 256, (9, 13, 3), dtype=np.uint8)
    path = tmp_path / f"img{suffix}"
    Image.fromarray(rgb).save(path, **({"lossless": True} if suffix == ".webp" else {}))
    out = dio.read_image(path)
    assert out.dtype == np.uint8 and out.shape == (9, 13, 3)
    np.testing.assert_array_equal(out, rgb)


def test_read_image_jpeg_keeps_colour_order(tmp_path: Path) -> None:
    rgb = np.zeros((16, 16, 3), np.uint8)
    rgb[..., 0] = 250  # pure red: a BGR mix-up would give blue
    path = tmp_path / "red.jpg"
    Image.fromarray(rgb).save(path, quality=95)
    out = dio.read_image(path)
    assert out[..., 0].min() > 230 and out[..., 2].max() < 25


def test_read_image_grey_alpha_16bit_and_gif(tmp_path: Path, rng: np.random.Generator) -> None:
    grey = rng.integers(0, 256, (5, 6), dtype=np.uint8)
    Image.fromarray(grey).save(tmp_path / "g.png")
    np.testing.assert_array_equal(dio.read_image(tmp_path / "g.png"), np.stack([grey] * 3, -1))

    rgba = rng.integers(0, 256, (5, 6, 4), dtype=np.uint8)
    Image.fromarray(rgba, "RGBA").save(tmp_path / "a.png")
    np.testing.assert_array_equal(dio.read_image(tmp_path / "a.png"), rgba[..., :3])

    grey16 = np.array([[0, 257, 65535, 32896]], np.uint16)
    cv2.imwrite(str(tmp_path / "g16.png"), grey16)
    np.testing.assert_array_equal(dio.read_image(tmp_path / "g16.png")[..., 1], [[0, 1, 255, 128]])

    rgb16 = np.zeros((2, 2, 3), np.uint16)
    rgb16[..., 0] = 65535  # red, written as BGR by OpenCV
    cv2.imwrite(str(tmp_path / "c16.png"), rgb16[..., ::-1])
    out = dio.read_image(tmp_path / "c16.png")
    assert out.dtype == np.uint8 and (out[..., 0] == 255).all() and (out[..., 2] == 0).all()

    palette = Image.fromarray(rng.integers(0, 256, (4, 4, 3), dtype=np.uint8)).quantize(8)
    palette.save(tmp_path / "p.gif")
    np.testing.assert_array_equal(dio.read_image(tmp_path / "p.gif"),
                                  np.asarray(palette.convert("RGB")))


def test_read_image_truncated_and_missing(tmp_path: Path, rng: np.random.Generator) -> None:
    path = tmp_path / "cut.png"
    Image.fromarray(rng.integers(0, 256, (64, 64, 3), dtype=np.uint8)).save(path)
    path.write_bytes(path.read_bytes()[:200])
    with pytest.raises(ValueError, match=r"cut\.png"):
        dio.read_image(path)
    (tmp_path / "notes.png").write_text("not an image")
    with pytest.raises(ValueError, match=r"notes\.png"):
        dio.read_image(tmp_path / "notes.png")
    with pytest.raises(FileNotFoundError, match="nope.png"):
        dio.read_image(tmp_path / "nope.png")


# --------------------------------------------------------------------------- masks, calib
def test_read_mask_keeps_only_255(tmp_path: Path) -> None:
    raw = np.array([[255, 128, 0], [0, 255, 255]], np.uint8)
    Image.fromarray(raw).save(tmp_path / "mask0nocc.png")
    mask = dio.read_mask(tmp_path / "mask0nocc.png")
    assert mask.dtype == bool
    np.testing.assert_array_equal(mask, raw == 255)


MIDDLEBURY_CALIB = """cam0=[3997.684 0 1176.728; 0 3997.684 1011.728; 0 0 1]
cam1=[3997.684 0 1307.839; 0 3997.684 1011.728; 0 0 1]
doffs=131.111
baseline=193.001
width=2964
height=1988
ndisp=280
isint=0
vmin=31
vmax=257
dyavg=0.918
dymax=1.516
"""


def test_read_middlebury_calib_parses_matrices_and_numbers(tmp_path: Path) -> None:
    path = tmp_path / "calib.txt"
    path.write_text(MIDDLEBURY_CALIB)
    calib = dio.read_middlebury_calib(path)
    assert calib["cam0"].shape == (3, 3) and calib["cam1"][0, 2] == pytest.approx(1307.839)
    assert calib["doffs"] == pytest.approx(131.111) and calib["baseline"] == pytest.approx(193.001)
    assert (calib["width"], calib["height"], calib["ndisp"], calib["vmin"]) == (2964, 1988, 280, 31)
    assert isinstance(calib["width"], int) and calib["dymax"] == pytest.approx(1.516)


def test_middlebury_calib_round_trip(tmp_path: Path) -> None:
    calib = {"cam0": np.array([[1000.5, 0, 320], [0, 1000.5, 240], [0, 0, 1]]),
             "doffs": 12.25, "baseline": 176.252, "width": 640, "height": 480, "ndisp": 64}
    path = tmp_path / "calib.txt"
    dio.write_middlebury_calib(path, calib)
    back = dio.read_middlebury_calib(path)
    assert back.keys() == calib.keys()
    np.testing.assert_array_equal(back["cam0"], calib["cam0"])
    assert back["doffs"] == 12.25 and back["width"] == 640 and isinstance(back["ndisp"], int)


def test_calib_bad_line_names_file_and_line(tmp_path: Path) -> None:
    path = tmp_path / "calib.txt"
    path.write_text("doffs=1\ncam0=[1 2; 3]\n")
    with pytest.raises(ValueError, match=r"calib\.txt:2.*cam0"):
        dio.read_middlebury_calib(path)


# --------------------------------------------------------------------------- dispatch
@pytest.mark.parametrize("suffix", [".pfm", ".png", ".npy"])
def test_disparity_dispatch_round_trip(tmp_path: Path, suffix: str) -> None:
    disparity = (np.arange(12, dtype=np.float32).reshape(3, 4) + 1) * 0.25  # KITTI-exact
    disparity[1, 1] = np.inf
    path = tmp_path / f"d{suffix}"
    dio.write_disparity(path, disparity)
    back = dio.read_disparity(path)
    assert back.dtype == np.float32
    np.testing.assert_array_equal(back, disparity)


def test_disparity_dispatch_errors(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match=r"d\.txt.*\.pfm, \.png, \.npy"):
        dio.write_disparity(tmp_path / "d.txt", np.zeros((2, 2)))
    dio.write_pfm(tmp_path / "c.pfm", np.zeros((2, 2, 3), np.float32))
    with pytest.raises(ValueError, match=r"c\.pfm.*one channel"):
        dio.read_disparity(tmp_path / "c.pfm")
    np.save(tmp_path / "x.npy", np.array([[np.nan, 1.0]]))
    assert np.isposinf(dio.read_disparity(tmp_path / "x.npy")[0, 0])
    (tmp_path / "junk.npy").write_bytes(b"\x93NUMPY garbage")
    with pytest.raises(ValueError, match=r"junk\.npy"):
        dio.read_disparity(tmp_path / "junk.npy")


# --------------------------------------------------------------------------- atomicity
def test_failed_write_keeps_old_file_and_leaves_no_temp(tmp_path: Path,
                                                        monkeypatch: pytest.MonkeyPatch) -> None:
    path = tmp_path / "d.pfm"
    dio.write_pfm(path, np.ones((2, 2), np.float32))
    before = path.read_bytes()

    def broken_fsync(fd: int) -> None:
        raise OSError("disk full")

    monkeypatch.setattr(os, "fsync", broken_fsync)
    with pytest.raises(OSError, match="disk full"):
        dio.write_pfm(path, np.zeros((50, 50), np.float32))
    assert path.read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["d.pfm"]


def test_write_into_missing_folder_says_so(tmp_path: Path) -> None:
    with pytest.raises(FileNotFoundError, match="does not exist"):
        dio.write_kitti_disparity(tmp_path / "no" / "d.png", np.ones((2, 2)))
