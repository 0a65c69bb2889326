"""Each dataset layout, built tiny in tmp_path, yields the right items and errors."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from model.data import io as dio
from model.data.datasets import (
    DATASETS,
    ETH3D,
    Kitti2012,
    Kitti2015,
    Middlebury,
    SceneFlow,
    StereoFolder,
    open_dataset,
)

H, W = 8, 12


def _image(path: Path, value: int) -> np.ndarray:
    """Write a (H, W, 3) image whose pixels all encode ``value`` and return it."""
    path.parent.mkdir(parents=True, exist_ok=True)
    rgb = np.full((H, W, 3), value % 256, np.uint8)
    rgb[0, 0] = (1, 2, 3)  # a colour-order witness
    Image.fromarray(rgb).save(path)
    return rgb


def _disparity(path: Path, value: float) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    disparity = np.full((H, W), value, np.float32)
    disparity[0, :2] = np.inf
    dio.write_disparity(path, disparity)


def _check_sample(sample: dict, name: str, disparity: float | None) -> None:
    assert sample["name"] == name
    assert sample["left"].shape == sample["right"].shape == (H, W, 3)
    assert sample["left"].dtype == np.uint8 and tuple(sample["left"][0, 0]) == (1, 2, 3)
    if disparity is None:
        assert sample["disparity"] is None
    else:
        assert sample["disparity"].dtype == np.float32
        assert np.isinf(sample["disparity"][0, 0]) and sample["disparity"][4, 4] == disparity


# --------------------------------------------------------------------------- SceneFlow
def _sceneflow_frame(subset: Path, relative: str, value: int) -> None:
    for render in ("frames_cleanpass", "frames_finalpass"):
        _image(subset / render / relative / "left" / f"{value:04d}.png", value)
        _image(subset / render / relative / "right" / f"{value:04d}.png", value + 1)
    _disparity(subset / "disparity" / relative / "left" / f"{value:04d}.pfm", value / 4)


@pytest.fixture()
def sceneflow_root(tmp_path: Path) -> Path:
    _sceneflow_frame(tmp_path / "FlyingThings3D", "TRAIN/A/0000", 7)
    _sceneflow_frame(tmp_path / "FlyingThings3D", "TRAIN/A/0000", 6)
    _sceneflow_frame(tmp_path / "FlyingThings3D", "TEST/B/0001", 8)
    _sceneflow_frame(tmp_path / "Monkaa", "a_rain_of_stones_x2", 9)
    return tmp_path


def test_sceneflow_all_subsets_sorted(sceneflow_root: Path) -> None:
    dataset = open_dataset("sceneflow", sceneflow_root)
    assert [item.name for item in dataset.items] == [
        "FlyingThings3D/TEST/B/0001/left/0008", "FlyingThings3D/TRAIN/A/0000/left/0006",
        "FlyingThings3D/TRAIN/A/0000/left/0007", "Monkaa/a_rain_of_stones_x2/left/0009"]
    sample = dataset[1]
    _check_sample(sample, "FlyingThings3D/TRAIN/A/0000/left/0006", 6 / 4)
    assert sample["left"][4, 4, 0] == 6 and sample["right"][4, 4, 0] == 7
    assert sample["noc_mask"] is None


def test_sceneflow_split_subset_and_single_root(sceneflow_root: Path) -> None:
    assert len(SceneFlow(sceneflow_root, split="test")) == 1
    assert len(SceneFlow(sceneflow_root, split="train")) == 3
    assert len(SceneFlow(sceneflow_root, subsets=["monkaa"], render_pass="final")) == 1
    assert len(SceneFlow(sceneflow_root / "FlyingThings3D")) == 3
    with pytest.raises(ValueError, match=r"\['driving'\] not found.*FlyingThings3D, Monkaa"):
        SceneFlow(sceneflow_root, subsets=["Driving"])


def test_sceneflow_wrong_layout_and_missing_files(sceneflow_root: Path, tmp_path: Path) -> None:
    (tmp_path / "elsewhere" / "junk").mkdir(parents=True)
    with pytest.raises(ValueError, match=r"expected frames_cleanpass/ and disparity/.*: junk/"):
        SceneFlow(tmp_path / "elsewhere")
    (sceneflow_root / "Monkaa" / "disparity/a_rain_of_stones_x2/left/0009.pfm").unlink()
    with pytest.raises(ValueError, match=r"1 of 4 pairs have no disparity .*0009\.pfm"):
        SceneFlow(sceneflow_root)


# --------------------------------------------------------------------------- KITTI
@pytest.mark.parametrize("cls, dirs", [
    (Kitti2012, ("colored_0", "colored_1", "disp_occ", "disp_noc")),
    (Kitti2015, ("image_2", "image_3", "disp_occ_0", "disp_noc_0")),
])
def test_kitti_layouts(tmp_path: Path, cls: type, dirs: tuple[str, ...]) -> None:
    left, right, occ, noc = (tmp_path / "training" / d for d in dirs)
    noc.mkdir(parents=True)
    for index in (1, 0):
        _image(left / f"00000{index}_10.png", 10 * index)
        _image(left / f"00000{index}_11.png", 99)  # no GT for _11: must be skipped
        _image(right / f"00000{index}_10.png", 10 * index + 1)
        _disparity(occ / f"00000{index}_10.png", 2.5 + index)
        noc_map = np.full((H, W), 2.5 + index, np.float32)
        noc_map[:, :3] = np.inf
        dio.write_kitti_disparity(noc / f"00000{index}_10.png", noc_map)
    _image(tmp_path / "testing" / dirs[0] / "000000_10.png", 1)
    _image(tmp_path / "testing" / dirs[1] / "000000_10.png", 2)

    dataset = cls(tmp_path)
    assert [item.name for item in dataset.items] == ["000000_10", "000001_10"]
    sample = dataset[1]
    _check_sample(sample, "000001_10", 3.5)
    assert sample["left"][4, 4, 0] == 10 and sample["right"][4, 4, 0] == 11
    assert sample["noc_mask"].dtype == bool
    assert not sample["noc_mask"][:, :3].any() and sample["noc_mask"][:, 3:].all()

    test_sample = cls(tmp_path, split="testing")[0]
    assert test_sample["disparity"] is None and test_sample["noc_mask"] is None
    assert len(cls(tmp_path / "training")) == 2  # the split folder itself also works


def test_kitti_wrong_root_says_what_was_expected(tmp_path: Path) -> None:
    _image(tmp_path / "training" / "image_2" / "000000_10.png", 0)
    _image(tmp_path / "training" / "image_3" / "000000_10.png", 0)
    with pytest.raises(ValueError, match=r"expected training/colored_0/ and training/colored_1/"
                                         r".*found: training/"):
        open_dataset("kitti2012", tmp_path)
    (tmp_path / "training" / "image_3" / "000000_10.png").unlink()
    _image(tmp_path / "training" / "image_3" / "000001_10.png", 0)
    with pytest.raises(ValueError, match=r"no right view.*image_3/000000_10\.png"):
        open_dataset("kitti2015", tmp_path)


# --------------------------------------------------------------------------- scene folders
def _scene(folder: Path, value: int, gt: str | None = "disp0GT.pfm", mask: bool = True) -> None:
    _image(folder / "im0.png", value)
    _image(folder / "im1.png", value + 1)
    if gt:
        _disparity(folder / gt, value / 2)
    if mask:
        raw = np.full((H, W), 255, np.uint8)
        raw[:, 0] = 128
        raw[:, 1] = 0
        Image.fromarray(raw).save(folder / "mask0nocc.png")


def test_eth3d_training_and_test_scenes(tmp_path: Path) -> None:
    _scene(tmp_path / "delivery_area_1l", 4)
    _scene(tmp_path / "lakeside_1l", 6, gt=None, mask=False)
    dataset = ETH3D(tmp_path)
    assert [item.name for item in dataset.items] == ["delivery_area_1l", "lakeside_1l"]
    first, second = dataset[0], dataset[1]
    _check_sample(first, "delivery_area_1l", 2.0)
    assert not first["noc_mask"][:, :2].any() and first["noc_mask"][:, 2:].all()
    _check_sample(second, "lakeside_1l", None)
    assert second["noc_mask"] is None


def test_eth3d_separate_gt_root(tmp_path: Path) -> None:
    _scene(tmp_path / "images" / "playground_1l", 4, gt=None, mask=False)
    _scene(tmp_path / "gt" / "playground_1l", 0, gt="disp0GT.pfm", mask=True)
    sample = ETH3D(tmp_path / "images", gt_root=tmp_path / "gt")[0]
    assert sample["disparity"][4, 4] == 0.0 and sample["noc_mask"] is not None


def test_middlebury_gt_fallback_mask_and_calib(tmp_path: Path) -> None:
    _scene(tmp_path / "Adirondack", 10, gt="disp0GT.pfm")
    _scene(tmp_path / "artroom1", 20, gt="disp0.pfm", mask=False)
    dio.write_middlebury_calib(tmp_path / "artroom1" / "calib.txt",
                               {"cam0": np.eye(3), "doffs": 0.0, "baseline": 100.0, "ndisp": 64})
    dataset = open_dataset("middlebury", tmp_path)
    _check_sample(dataset[0], "Adirondack", 5.0)
    _check_sample(dataset[1], "artroom1", 10.0)
    assert dataset[1]["noc_mask"] is None
    assert dataset.calibration(1)["ndisp"] == 64
    with pytest.raises(FileNotFoundError, match=r"Adirondack/calib\.txt"):
        dataset.calibration(0)
    assert len(Middlebury(tmp_path / "Adirondack")) == 1  # one scene folder as root


def test_scene_folders_wrong_layout_lists_what_was_found(tmp_path: Path) -> None:
    for name in ("a", "b", "c"):
        (tmp_path / name).mkdir()
    with pytest.raises(ValueError, match=r"expected scene folders containing im0\.png and "
                                         r"im1\.png under .*; found: a/, b/, c/"):
        open_dataset("eth3d", tmp_path)
    _image(tmp_path / "a" / "im0.png", 0)
    with pytest.raises(ValueError, match=r"no right view im1\.png.*a/im1\.png"):
        open_dataset("middlebury", tmp_path)


# --------------------------------------------------------------------------- plain folder
def test_folder_any_type_with_optional_disparity(tmp_path: Path) -> None:
    _image(tmp_path / "left" / "b.bmp", 3)
    _image(tmp_path / "right" / "b.tif", 4)
    _image(tmp_path / "left" / "a.png", 1)
    _image(tmp_path / "right" / "a.ppm", 2)
    (tmp_path / "left" / "README.txt").write_text("ignored")
    dataset = StereoFolder(tmp_path)
    assert [item.name for item in dataset.items] == ["a", "b"]
    _check_sample(dataset[1], "b", None)
    assert dataset[1]["right"][4, 4, 0] == 4

    _disparity(tmp_path / "disparity" / "a.npy", 1.5)
    _disparity(tmp_path / "disparity" / "b.pfm", 2.5)
    with_gt = open_dataset("folder", tmp_path)
    _check_sample(with_gt[0], "a", 1.5)
    _check_sample(with_gt[1], "b", 2.5)


def test_folder_errors(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match=r"expected left/ and right/.*found: nothing"):
        StereoFolder(tmp_path)
    (tmp_path / "left").mkdir()
    (tmp_path / "right").mkdir()
    with pytest.raises(ValueError, match=r"no stereo pairs found"):
        StereoFolder(tmp_path)
    _image(tmp_path / "left" / "x.png", 0)
    with pytest.raises(ValueError, match=r"1 left images have no match in right/.*x"):
        StereoFolder(tmp_path)
    _image(tmp_path / "right" / "x.png", 0)
    _image(tmp_path / "right" / "x.jpg", 0)
    with pytest.raises(ValueError, match=r"two files for 'x'"):
        StereoFolder(tmp_path)


def test_size_mismatch_is_reported_at_read(tmp_path: Path) -> None:
    _image(tmp_path / "left" / "x.png", 0)
    (tmp_path / "right").mkdir()
    Image.fromarray(np.zeros((H, W + 1, 3), np.uint8)).save(tmp_path / "right" / "x.png")
    dataset = StereoFolder(tmp_path)
    with pytest.raises(ValueError, match=r"x: right view is 13x8 but the left view"):
        dataset[0]


# --------------------------------------------------------------------------- registry
def test_registry_and_open_dataset_errors(tmp_path: Path) -> None:
    assert set(DATASETS) == {"sceneflow", "kitti2012", "kitti2015", "eth3d", "middlebury",
                             "folder"}
    with pytest.raises(ValueError, match=r"unknown dataset 'kitti'; known: sceneflow, kitti2012"):
        open_dataset("kitti", tmp_path)
    with pytest.raises(FileNotFoundError, match=r"nowhere does not exist"):
        open_dataset("folder", tmp_path / "nowhere")
