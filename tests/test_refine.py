"""Sub-pixel refinement: recovers a known shift, keeps the prior where it cannot match."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

import model.refine as refine_mod
from model.data.evalsets import smooth_disparity_field, warp_to_right
from model.refine import RefineConfig, refine_disparity


def _textured(h: int, w: int, seed: int = 0) -> np.ndarray:
    """Band-limited noise (blurred, so bicubic resampling is near exact), RGB uint8."""
    rng = np.random.default_rng(seed)
    noise = cv2.GaussianBlur(rng.uniform(0, 255, (h, w)).astype(np.float32), (0, 0), 1.2)
    noise = cv2.normalize(noise, None, 0, 255, cv2.NORM_MINMAX)
    return np.repeat(noise.round().astype(np.uint8)[..., None], 3, axis=2)


@pytest.fixture(scope="module")
def smooth_pair():
    """A textured left view, its right view rendered by a smooth field, and the field."""
    left = _textured(96, 160)
    field = smooth_disparity_field(96, 160, seed=3, max_disparity=20.0)
    right, valid = warp_to_right(left, field)
    return left, right, field, valid


def test_recovers_the_true_disparity_from_an_offset_prior(smooth_pair):
    left, right, field, valid = smooth_pair
    prior = field + 1.3  # a smooth error inside the search band
    refined, accepted = refine_disparity(left, right, prior)
    inner = valid.copy()
    inner[:, :40] = False  # leave out the left border, whose matches leave the right view
    error = np.abs(refined - field)[inner]
    assert np.abs(prior - field)[inner].mean() == pytest.approx(1.3, abs=1e-5)
    assert error.mean() < 0.1
    assert np.median(error) < 0.05
    assert accepted[inner].mean() > 0.95


def test_keeps_the_prior_without_texture():
    flat = np.full((48, 96, 3), 128, np.uint8)
    prior = np.full((48, 96), 7.5, np.float32)
    refined, accepted = refine_disparity(flat, flat, prior)
    assert not accepted.any()
    np.testing.assert_array_equal(refined, prior)


def test_corrections_stay_inside_the_band(smooth_pair):
    left, right, field, _ = smooth_pair
    cfg = RefineConfig(radius=2.0)
    prior = field + 6.0  # the truth lies outside the band: it is neither found nor faked
    refined, accepted = refine_disparity(left, right, prior, cfg)
    assert np.abs(refined - prior).max() <= cfg.radius - cfg.step / 2 + 1e-5
    assert accepted.mean() < 0.2  # band-edge optima and weak scores are refused


def test_bands_give_the_same_answer_as_one_pass(smooth_pair, monkeypatch):
    left, right, field, _ = smooth_pair
    prior = field + 0.8
    monkeypatch.setattr(refine_mod, "BAND_ROWS", 10_000)
    whole = refine_disparity(left, right, prior)
    monkeypatch.setattr(refine_mod, "BAND_ROWS", 17)
    banded = refine_disparity(left, right, prior)
    np.testing.assert_array_equal(whole[0], banded[0])
    np.testing.assert_array_equal(whole[1], banded[1])


def test_grey_inputs_match_rgb(smooth_pair):
    left, right, field, _ = smooth_pair
    rgb = refine_disparity(left, right, field + 1.0)
    grey = refine_disparity(left[..., 0], right[..., 0], field + 1.0)
    np.testing.assert_array_equal(rgb[0], grey[0])


@pytest.mark.parametrize("kwargs, message", [
    (dict(window=10), "odd number"),
    (dict(window=1), "odd number"),
    (dict(step=9.0), "step <= radius"),
    (dict(radius=0.0), "step <= radius"),
    (dict(min_score=1.5), "ZNCC"),
    (dict(uniqueness=1.0), "uniqueness"),
])
def test_bad_settings(kwargs, message):
    with pytest.raises(ValueError, match=message):
        RefineConfig(**kwargs)


def test_sizes_must_agree():
    img = np.zeros((32, 64, 3), np.uint8)
    with pytest.raises(ValueError, match="one size"):
        refine_disparity(img, img, np.zeros((32, 60), np.float32))


def test_offsets_cover_the_band_symmetrically():
    np.testing.assert_allclose(RefineConfig(radius=1.0, step=0.5).offsets, [-1, -0.5, 0, 0.5, 1])
    np.testing.assert_allclose(RefineConfig(radius=1.2, step=0.5).offsets, [-1, -0.5, 0, 0.5, 1])
