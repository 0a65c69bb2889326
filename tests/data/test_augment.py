"""Augmentation keeps the ground truth consistent with both views."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from model.data.augment import (
    AugmentConfig,
    Augmentor,
    check_crop,
    stretch_x,
    to_tensors,
    warp_right,
)

H, W = 96, 160
OFF = dict(stretch_prob=0.0, vflip_prob=0.0, right_warp_prob=0.0, jitter_prob=0.0)


def _row_disparity(y: int) -> int:
    return 4 + y % 5


def _shifted_pair(seed: int = 0) -> dict:
    """A pair with x_right = x_left - d(y): right[y, x - d] = left[y, x].

    Channel 0 of the left view encodes the row, so a vertical flip is visible.
    """
    rng = np.random.default_rng(seed)
    left = rng.integers(0, 256, (H, W, 3), dtype=np.uint8)
    left[..., 0] = np.arange(H, dtype=np.uint8)[:, None] * 2
    right = rng.integers(0, 256, (H, W, 3), dtype=np.uint8)
    disparity = np.full((H, W), np.inf, np.float32)
    noc = np.zeros((H, W), bool)
    for y in range(H):
        d = _row_disparity(y)
        right[y, : W - d] = left[y, d:]
        disparity[y, d:] = d
        noc[y, d:] = y % 7 != 0  # some rows "occluded"
    return {"left": left, "right": right, "disparity": disparity, "noc_mask": noc, "name": "pair"}


def _assert_consistent(out: dict) -> None:
    """Every valid GT pixel's left colour appears at x - d in the right view."""
    left, right, disparity = out["left"], out["right"], out["disparity"]
    ys, xs = np.nonzero(np.isfinite(disparity))
    target = xs - disparity[ys, xs].astype(int)
    inside = target >= 0
    assert inside.sum() > 1000
    np.testing.assert_array_equal(right[ys[inside], target[inside]], left[ys[inside], xs[inside]])


def test_vertical_flip_and_crop_keep_views_and_gt_aligned() -> None:
    sample = _shifted_pair()
    config = AugmentConfig(crop=(64, 96), **{**OFF, "vflip_prob": 1.0})
    out = Augmentor(config)(sample, np.random.default_rng(3))
    assert out["left"].shape == (64, 96, 3) and out["disparity"].shape == (64, 96)
    rows = out["left"][:, 0, 0].astype(int) // 2
    assert (np.diff(rows) == -1).all(), "rows must be reversed by the flip"
    _assert_consistent(out)
    # GT and mask travelled with their rows.
    finite_d = np.nanmax(np.where(np.isfinite(out["disparity"]), out["disparity"], np.nan), axis=1)
    np.testing.assert_array_equal(finite_d, [_row_disparity(y) for y in rows])
    np.testing.assert_array_equal(out["noc_mask"].any(axis=1), rows % 7 != 0)


def test_without_flip_rows_keep_their_order() -> None:
    out = Augmentor(AugmentConfig(crop=(64, 96), **OFF))(_shifted_pair(), np.random.default_rng(3))
    assert (np.diff(out["left"][:, 0, 0].astype(int)) == 2).all()
    _assert_consistent(out)


def test_x_stretch_scales_disparity_and_keeps_inf_out() -> None:
    sample = _shifted_pair()
    sample["disparity"][:] = np.inf
    sample["disparity"][:, 8:] = 8.0  # constant d = 8 -> 10 after a x1.25 stretch
    for y in range(H):
        sample["right"][y, : W - 8] = sample["left"][y, 8:]
    config = AugmentConfig(crop=(96, 160), **{**OFF, "stretch_prob": 1.0,
                                               "stretch_range": (1.25, 1.25)})
    out = Augmentor(config)(sample, np.random.default_rng(0))
    finite = np.isfinite(out["disparity"])
    assert finite.sum() > 0.8 * finite.size
    np.testing.assert_allclose(out["disparity"][finite], 10.0, rtol=1e-6)
    ys, xs = np.nonzero(finite)
    inside = (xs >= 10) & (xs < 159)
    ys, xs = ys[inside], xs[inside]
    diff = out["right"][ys, xs - 10].astype(int) - out["left"][ys, xs]
    assert np.abs(diff).max() <= 1


def test_stretch_x_valid_region_does_not_grow_or_mix_with_inf() -> None:
    sample = _shifted_pair()
    sample["disparity"][:] = np.inf
    sample["disparity"][:, 8:] = 8.0
    sample["noc_mask"][:] = True
    _, _, disparity, noc = stretch_x(sample, 200)
    # Source x = (x' + 0.5) / 1.25 - 0.5: columns from 10 on draw >= half their weight
    # from valid pixels (x >= 8); column 9 does not.
    expected = np.zeros((H, 200), bool)
    expected[:, 10:] = True
    np.testing.assert_array_equal(np.isfinite(disparity), expected)
    np.testing.assert_array_equal(disparity[expected], 10.0)
    np.testing.assert_array_equal(noc, expected)


def test_stretch_never_shrinks_below_the_crop() -> None:
    config = AugmentConfig(crop=(64, 160), **{**OFF, "stretch_prob": 1.0,
                                               "stretch_range": (0.8, 0.8)})
    out = Augmentor(config)(_shifted_pair(), np.random.default_rng(0))
    assert out["left"].shape == (64, 160, 3)


def test_right_warp_touches_only_the_right_view() -> None:
    sample = _shifted_pair()
    config = AugmentConfig(crop=(96, 160), **{**OFF, "right_warp_prob": 1.0})
    out = Augmentor(config)(sample, np.random.default_rng(1))
    np.testing.assert_array_equal(out["left"], sample["left"])
    np.testing.assert_array_equal(out["disparity"], sample["disparity"])
    assert not np.array_equal(out["right"], sample["right"])
    shifted = warp_right(sample["right"], 0.0, 2.0)
    np.testing.assert_array_equal(shifted[2:], sample["right"][:-2])


def test_colour_jitter_symmetric_or_asymmetric() -> None:
    image = np.random.default_rng(0).integers(0, 256, (64, 96, 3), dtype=np.uint8)
    sample = {"left": image, "right": image.copy(), "disparity": None, "noc_mask": None}
    same = AugmentConfig(crop=(64, 96), **{**OFF, "jitter_prob": 1.0, "asymmetric_prob": 0.0})
    out = Augmentor(same)(sample, np.random.default_rng(5))
    assert not np.array_equal(out["left"], image)
    np.testing.assert_array_equal(out["left"], out["right"])
    assert out["disparity"] is None and out["noc_mask"] is None
    different = dataclasses.replace(same, asymmetric_prob=1.0)
    out = Augmentor(different)(sample, np.random.default_rng(5))
    assert not np.array_equal(out["left"], out["right"])


def test_deterministic_given_the_generator() -> None:
    augment = Augmentor(AugmentConfig(crop=(64, 96)))
    first = augment(_shifted_pair(), np.random.default_rng(42))
    again = augment(_shifted_pair(), np.random.default_rng(42))
    other = augment(_shifted_pair(), np.random.default_rng(43))
    for key in ("left", "right", "disparity", "noc_mask"):
        np.testing.assert_array_equal(first[key], again[key])
    assert not np.array_equal(first["left"], other["left"])


def test_crop_errors_name_sizes_and_fix() -> None:
    with pytest.raises(ValueError, match=r"crop 384x768 is larger than image 375x1242 of "
                                         r"000000_10; use a smaller --crop"):
        check_crop((384, 768), (375, 1242, 3), "000000_10")
    sample = {"left": np.zeros((60, 200, 3), np.uint8), "right": np.zeros((60, 200, 3), np.uint8),
              "disparity": None, "noc_mask": None, "name": "small"}
    with pytest.raises(ValueError, match=r"crop 64x96 is larger than image 60x200 of small"):
        Augmentor(AugmentConfig(crop=(64, 96)))(sample, np.random.default_rng(0))
    with pytest.raises(ValueError, match=r"crop 350x700 .*multiples of 32.*--crop 320x672"):
        AugmentConfig(crop=(350, 700))
    with pytest.raises(ValueError, match=r"vflip_prob must be in \[0, 1\]"):
        AugmentConfig(vflip_prob=1.5)


def test_to_tensors_shapes_ranges_and_masks() -> None:
    sample = _shifted_pair()
    sample["disparity"][0, 50] = 0.0  # zero is not a valid disparity
    tensors = to_tensors(sample)
    assert tensors["left"].shape == (3, H, W) and tensors["left"].dtype == torch.float32
    assert 0.0 <= float(tensors["right"].min()) and float(tensors["right"].max()) <= 1.0
    assert torch.equal(tensors["left"][0, :, 0] * 255, torch.arange(H, dtype=torch.float32) * 2)
    valid = np.isfinite(sample["disparity"]) & (sample["disparity"] > 0)
    np.testing.assert_array_equal(tensors["valid"].numpy(), valid)
    np.testing.assert_array_equal(tensors["noc"].numpy(), valid & sample["noc_mask"])
    assert tensors["disparity"].dtype == torch.float32 and tensors["name"] == "pair"
    no_gt = to_tensors({**sample, "disparity": None, "noc_mask": None})
    assert not no_gt["valid"].any() and torch.isinf(no_gt["disparity"]).all()
    flipped = to_tensors({**sample, "left": sample["left"][::-1]})  # negative strides are fine
    assert torch.equal(flipped["left"][0, :, 0] * 255, torch.arange(H - 1, -1, -1.0) * 2)
