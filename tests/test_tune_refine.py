"""bench/tune_refine.py: the tuning sets' definitions and the pooled metrics it prints."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest


def test_rows_pool_pixels_and_include_the_band_share(bench) -> None:
    tune = bench("tune_refine")
    acc = tune.MetricAccumulator(tune.THRESHOLDS)
    gt = np.array([[1.0, 2.0, np.inf, 0.0]], dtype=np.float32)  # inf and 0: not counted
    acc.add(np.array([[1.5, 12.0, 5.0, 9.0]], dtype=np.float32), gt)  # errors 0.5, 10
    acc.add(np.array([[4.0]], dtype=np.float32), np.array([[1.0]], dtype=np.float32))  # 3
    # pooled over 3 pixels: EPE 13.5 / 3; > 1 px and > 2 px: 2 of 3; > 8 px: 1 of 3
    assert tune.pooled_row(acc).split() == ["4.500", "66.67", "66.67", "33.33"]


def test_sharp_scenes_are_the_cluttered_ones_without_camera_effects(bench) -> None:
    tune = bench("tune_refine")
    (cluttered,), (sharp,) = tune.cluttered_pairs(1, sharp=False), tune.cluttered_pairs(1, True)
    assert cluttered.left.shape == (480, 736, 3)
    np.testing.assert_array_equal(cluttered.disparity, sharp.disparity)  # same geometry
    assert not np.array_equal(cluttered.left, sharp.left)  # other photometry
    finite = cluttered.disparity[np.isfinite(cluttered.disparity)]
    assert finite.size and finite.max() <= 64.0


def test_texture_pairs_warp_the_training_textures_only(bench) -> None:
    from model.data.textures import TEXTURE_SOURCES

    pairs = bench("tune_refine").texture_pairs()
    names = {p.name.split(":")[1].rsplit("-", 1)[0] for p in pairs}
    assert names == {Path(source).stem for source in TEXTURE_SOURCES}
    assert len(pairs) == 4 * len(TEXTURE_SOURCES)  # the folder's 4 crops of each
    assert all(p.left.shape == (256, 384, 3) for p in pairs)


def test_cache_serves_its_own_pairs_only(tmp_path, bench) -> None:
    tune = bench("tune_refine")
    pairs = tune.synthetic_pairs(2, 64, 128, start=20_000)
    cache = tmp_path / "preds.npz"
    made = tune.predictions({"synthetic": pairs[:1]}, None, "fp32", cache)
    again = tune.predictions({"synthetic": pairs[:1]}, None, "fp32", cache)
    np.testing.assert_array_equal(made["synthetic"][0][0], again["synthetic"][0][0])
    assert made["synthetic"][0][0].shape == (64, 128)
    # same set name and size, other views (as a changed texture folder gives): refused
    with pytest.raises(SystemExit, match="other pairs"):
        tune.predictions({"synthetic": pairs[1:]}, None, "fp32", cache)
    with pytest.raises(SystemExit, match="other weights or another precision"):
        tune.predictions({"synthetic": pairs[:1]}, None, "bf16", cache)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["preds.npz"]  # no partial file


def test_texture_dir_picks_the_folder_of_the_texture_sets(tmp_path, bench) -> None:
    tune = bench("tune_refine")
    for name in ("brick-0.jpg", "text-1.jpg"):
        (tmp_path / name).write_bytes((tune.TEXTURES / name).read_bytes())
    pairs = tune.texture_pairs(tmp_path)
    assert [p.name for p in pairs] == ["texture:brick-0", "texture:text-1"]
    (tmp_path / "empty").mkdir()
    with pytest.raises(ValueError, match="not a folder of .jpg textures"):
        tune.tuning_sets(tmp_path / "empty")


def test_a_later_draw_gives_other_scenes_and_warps_of_the_same_crops(tmp_path, bench) -> None:
    tune = bench("tune_refine")
    for name in ("brick-0.jpg", "text-1.jpg"):
        (tmp_path / name).write_bytes((tune.TEXTURES / name).read_bytes())
    fixed, fresh = tune.tuning_sets(tmp_path, pairs=1), tune.tuning_sets(tmp_path, 1, pairs=2)
    # draw 0 is the fixed sets' seeds, as every judgment up to stage 60 read them
    assert [p.name for p in fixed["synthetic"]] == ["synthetic:20000"]
    assert [p.name for p in fixed["cluttered"]] == ["cluttered:30000"]
    assert [p.name for p in fresh["synthetic"]] == ["synthetic:120000", "synthetic:120001"]
    assert [p.name for p in fresh["sharp"]] == ["sharp:130000", "sharp:130001"]
    assert fresh["synthetic"][0].left.shape == (384, 768, 3)
    assert not np.array_equal(fixed["cluttered"][0].disparity, fresh["cluttered"][0].disparity)
    np.testing.assert_array_equal(fresh["cluttered"][0].disparity, fresh["sharp"][0].disparity)
    assert [p.name for p in fresh["textures"]] == [p.name for p in fixed["textures"]]
    assert not np.array_equal(fixed["textures"][0].disparity, fresh["textures"][0].disparity)
    for draw, pairs, message in ((-1, 8, "--draw must be 0"), (0, 0, "--pairs must be 1 to 1000"),
                                 (0, 1001, "--pairs must be 1 to 1000")):
        with pytest.raises(ValueError, match=message):
            tune.tuning_sets(tmp_path, draw, pairs)
