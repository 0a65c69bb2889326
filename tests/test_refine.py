"""Refinement: recovers a known shift, sharpens a blurred depth edge, fills occlusions from
the background, keeps the prior where it cannot match."""

from __future__ import annotations

import dataclasses

import cv2
import numpy as np
import pytest

from model.data.evalsets import smooth_disparity_field, warp_to_right
from model.refine import (
    RefineConfig,
    _fill_from_row,
    _harmonic_fill,
    _hidden,
    _semi_global,
    _warp_to_right,
    refine_disparity,
)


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


@pytest.fixture(scope="module")
def edge_pair():
    """A bright textured square at 18 px over a darker textured background at 6 px.

    Returns the pair, the true left disparity and the left pixels that the right view sees.
    """
    h, w, top, bottom, x0, x1, near, far = 96, 192, 28, 68, 80, 140, 18, 6
    background = (_textured(h, w + far, seed=1) * 0.45).astype(np.uint8)
    foreground = (96 + _textured(h, w + near, seed=2) * 0.6).astype(np.uint8)
    inside = np.zeros((h, w), bool)
    inside[top:bottom, x0:x1] = True
    left = np.where(inside[..., None], foreground[:, :w], background[:, :w])
    cols = np.arange(w)
    right = background[:, cols + far].copy()  # right x sees left x + d
    seen = (cols + near >= x0) & (cols + near < x1)
    right[top:bottom, seen] = foreground[top:bottom, cols[seen] + near]
    truth = np.where(inside, near, far).astype(np.float32)
    rows = (np.arange(h) >= top) & (np.arange(h) < bottom)
    behind = (cols - far + near >= x0) & (cols - far + near < x1)  # right x - 6 shows the square
    visible = (inside | ~(rows[:, None] & behind[None])) & (cols - truth >= 0)
    return left, right, truth, visible


def test_sharpens_a_blurred_depth_edge(edge_pair):
    left, right, truth, visible = edge_pair
    prior = cv2.blur(truth, (9, 9)) + 0.4  # the network's edge blur: ramps of 4 px either side
    edge = cv2.dilate((cv2.Laplacian(truth, cv2.CV_32F) != 0).astype(np.uint8),
                      np.ones((9, 9), np.uint8)).astype(bool) & visible
    fattened = edge & (truth < 10)  # the background beside the square, given its disparity
    prior_bad = np.abs(prior - truth) > 1
    assert prior_bad[edge].mean() > 0.3 and prior_bad[fattened].mean() > 0.5

    refined, _ = refine_disparity(left, right, prior)  # snaps to farther neighbours only
    refined_bad = np.abs(refined - truth) > 1
    assert refined_bad[fattened].mean() < prior_bad[fattened].mean() / 5
    assert np.abs(refined - truth)[visible].mean() < np.abs(prior - truth)[visible].mean() / 3

    both_ways, _ = refine_disparity(left, right, prior, RefineConfig(snap_farther=False))
    both_bad = np.abs(both_ways - truth) > 1  # nearer neighbours too: the square's ramp as well
    assert both_bad[edge].mean() < min(prior_bad[edge].mean(), refined_bad[edge].mean()) / 3


def test_fills_the_occluded_strip_from_the_background(edge_pair):
    left, right, truth, visible = edge_pair
    strip = ~visible & (np.arange(truth.shape[1]) - truth >= 0)  # hidden by the square
    assert strip[28:68, 68:80].all() and strip.sum() == 40 * 12
    prior = cv2.blur(truth, (9, 9)) + 0.4
    # snapping both ways first sharpens the square's own ramp, which the occlusion step
    # would otherwise take for more occlusion: this tests the fill, given a sharp edge
    cfg = RefineConfig(fuse=False, snap_farther=False)
    kept, _ = refine_disparity(left, right, prior, dataclasses.replace(cfg, occlusion=False))
    filled, _ = refine_disparity(left, right, prior, cfg)
    strip_error = np.abs(filled - truth)[strip].mean()
    assert strip_error < 0.85 * np.abs(kept - truth)[strip].mean()
    assert (np.abs(filled - truth)[strip] <= 1).mean() > 0.55
    assert np.abs(filled - truth)[visible].mean() <= np.abs(kept - truth)[visible].mean() + 1e-3
    changed = filled != kept  # only the background's values, and only where it is hidden
    assert changed.any() and np.isin(filled[changed], kept[~changed]).all()


def test_hidden_pixels_are_those_a_nearer_surface_covers():
    d = np.full((2, 40), 4.0, np.float32)
    d[:, 20:] = 12.0  # the near surface lands 8 px further left: it covers x 13..19 of the
    hidden = _hidden(d)  # far one (x = 12 lands on the same spot as x = 20: a tie)
    assert hidden[:, 13:20].all() and hidden.sum() == 2 * 7


def test_the_left_map_warped_right_keeps_the_nearest_surface():
    d = np.full((1, 40), 4.0, np.float32)
    d[:, 20:30] = 12.0
    right = _warp_to_right(d)
    np.testing.assert_array_equal(right[0, 8:18], 12.0)  # the near surface, x - 12
    np.testing.assert_array_equal(right[0, 18:26], 4.0)  # uncovered: the background behind
    np.testing.assert_array_equal(right[0, :8], 4.0)
    far = np.concatenate([d, np.full((1, 40), 50.0, np.float32)])  # lands off the image
    np.testing.assert_array_equal(_warp_to_right(far), [right[0], far[1]])


def test_row_fill_takes_the_smaller_nearest_value():
    d = np.array([[3.0, 9.0, 9.0, 7.0, 5.0], [9.0, 9.0, 2.0, 9.0, 8.0]], np.float32)
    holes = np.array([[False, True, True, False, True], [True, True, True, True, True]])
    np.testing.assert_array_equal(_fill_from_row(d, holes), [[3, 3, 3, 7, 7], d[1]])


def _volume(best: np.ndarray, depth: float, labels: int = 9) -> np.ndarray:
    """(rows, columns, labels) costs of 1 with a dip of `depth` at each pixel's best label."""
    costs = np.ones(best.shape + (labels,), np.float32)
    np.put_along_axis(costs, best[..., None], 1.0 - depth, axis=-1)
    return costs


def test_semi_global_paths_overrule_a_short_weak_dip_but_keep_a_real_change():
    best = np.full((12, 60), 6)
    costs = _volume(best, 0.5)
    costs[:, 10:14, 2] = 0.45  # four pixels prefer label 2, weakly: noise
    costs[:, 10:14, 6] = 0.50
    best[:, 35:55] = 1  # twenty pixels are clearly on another surface
    costs[:, 35:55] = _volume(best[:, 35:55], 0.5)
    scores = _semi_global(costs, 0.1, 0.5)
    assert (costs.argmin(-1)[:, 10:14] == 2).all()
    assert (scores.argmin(-1)[:, 10:14] == 6).all()
    np.testing.assert_array_equal(scores.argmin(-1)[:, 36:54], 1)  # the edges stay
    np.testing.assert_array_equal(scores.argmin(-1)[:, 16:33], 6)


def test_semi_global_without_penalties_is_four_times_the_cost():
    costs = np.random.default_rng(0).random((7, 11, 5), dtype=np.float32)
    np.testing.assert_allclose(_semi_global(costs, 0.0, 0.0), 4 * costs, rtol=1e-6)


def test_keeps_the_prior_without_texture():
    flat = np.full((48, 96, 3), 128, np.uint8)
    prior = np.full((48, 96), 7.5, np.float32)
    refined, accepted = refine_disparity(flat, flat, prior)
    assert not accepted.any()
    np.testing.assert_array_equal(refined, prior)


def test_a_textureless_patch_is_interpolated_from_its_border(smooth_pair):
    left, _, field, _ = smooth_pair
    left = left.copy()
    left[30:70, 60:120] = 0  # saturated black on the surface: nothing of its own to match
    right, _ = warp_to_right(left, field)
    flat = np.zeros(field.shape, bool)
    flat[33:67, 63:117] = True  # whole 7x7 windows inside the patch
    yy, xx = np.mgrid[:96, :160]
    guess = 4.0 * np.exp(-((yy - 50) ** 2 + (xx - 90) ** 2) / 300.0)  # the network's guess
    prior = (field + 1.0 + guess).astype(np.float32)
    filled, _ = refine_disparity(left, right, prior)
    kept, _ = refine_disparity(left, right, prior, RefineConfig(flat_std=0.0))
    assert np.abs(kept - field)[flat].mean() > 1.0  # off, the band search cannot correct it
    assert np.abs(filled - field)[flat].mean() < 0.4  # on, the smooth field comes back
    np.testing.assert_array_equal(filled[~flat], kept[~flat])  # it touches nothing else


def test_harmonic_fill_solves_laplaces_equation():
    yy, xx = np.mgrid[:40, :60].astype(np.float32)
    plane = 3.0 + 0.25 * xx - 0.1 * yy  # a plane is harmonic: it must come back exactly
    holes = np.zeros(plane.shape, bool)
    holes[5:30, 10:50] = True
    filled = _harmonic_fill(np.where(holes, 0.0, plane).astype(np.float32), holes)
    np.testing.assert_allclose(filled, plane, atol=1e-4)
    holes[:, 55:] = True  # and a region reaching the image's edge, where the slope is 0
    bumpy = np.random.default_rng(0).normal(size=plane.shape).astype(np.float32)
    filled = _harmonic_fill(bumpy, holes)
    mean4 = (np.roll(filled, 1, 0) + np.roll(filled, -1, 0) + np.roll(filled, 1, 1)
             + np.roll(filled, -1, 1)) / 4
    np.testing.assert_allclose(filled[6:29, 11:49], mean4[6:29, 11:49], atol=1e-4)
    np.testing.assert_allclose(filled[1:-1, 56:-1], mean4[1:-1, 56:-1], atol=1e-4)
    np.testing.assert_allclose(filled[1:-1, -1], (filled[:-2, -1] + filled[2:, -1]  # the
                                                  + filled[1:-1, -2]) / 3, atol=1e-4)  # 3 it has
    np.testing.assert_array_equal(filled[~holes], bumpy[~holes])


def test_harmonic_fill_of_many_holes_goes_coarse_to_fine(monkeypatch):
    rng = np.random.default_rng(2)
    yy, xx = np.mgrid[:80, :120]
    d = (rng.normal(size=yy.shape) + 0.05 * xx).astype(np.float32)
    holes = np.zeros(d.shape, bool)
    holes[5:75, 10:110] = True
    holes[30:40, :60] = True  # a region reaching the image's edge
    direct = _harmonic_fill(d, holes)
    monkeypatch.setattr("model.refine._DIRECT_SOLVE_LIMIT", 500)  # 2 levels down, then up
    staged = _harmonic_fill(d, holes)
    assert np.abs(staged - direct).max() < 0.05 and np.abs(staged - direct).mean() < 0.01
    np.testing.assert_array_equal(staged[~holes], d[~holes])


def test_harmonic_fill_keeps_a_region_with_no_border():
    d = np.random.default_rng(1).normal(size=(20, 30)).astype(np.float32)
    np.testing.assert_array_equal(_harmonic_fill(d, np.ones(d.shape, bool)), d)


def test_the_band_search_stays_inside_the_band(smooth_pair):
    left, right, field, _ = smooth_pair
    cfg = RefineConfig(radius=2.0, snap=(), occlusion=False, fuse=False)
    prior = field + 6.0  # the truth lies outside the band: it is neither found nor faked
    refined, _ = refine_disparity(left, right, prior, cfg)
    assert np.abs(refined - prior).max() <= cfg.radius - cfg.step / 2 + 1e-5


def test_fusion_finds_the_matches_beyond_the_band(smooth_pair):
    left, right, field, valid = smooth_pair
    prior = field.copy()
    prior[20:70, 70:140] += 12.0  # a gross error, beyond the 8 px band
    inner = valid.copy()
    inner[:, :40] = False
    region = np.zeros(field.shape, bool)
    region[25:65, 75:135] = True
    fused, _ = refine_disparity(left, right, prior)
    banded, _ = refine_disparity(left, right, prior, RefineConfig(fuse=False))
    assert (np.abs(banded - field)[region] > 3).mean() > 0.6  # mostly beyond its reach
    assert (np.abs(fused - field)[region] < 1).mean() > 0.9  # SGBM's candidates reach it
    assert np.abs(fused - field)[inner & ~region].mean() <= (
        np.abs(banded - field)[inner & ~region].mean() + 0.02)  # and cost nothing elsewhere


def test_fusion_trusts_sgbm_more_where_the_network_is_unsure(monkeypatch):
    from model import refine

    h, w = 4, 6
    d0 = np.full((h, w), 10.0, np.float32)  # the network's disparity
    cost = np.full((h, w), 0.5, np.float32)  # the band search's cost around it
    candidate = np.full((h, w), 14.0, np.float32)  # SGBM's, 4 px away ...
    candidate[:, 3:] = 20.0  # ... and 10 px away on the right half
    monkeypatch.setattr(refine, "sgbm_raw", lambda *a: candidate.copy())
    # every candidate matches better by 0.15: under the margin of 0.2, over its half
    monkeypatch.setattr(refine, "_band_search", lambda L, R, d, cfg, t: (d, cost - 0.15))
    img = np.zeros((h, w), np.float32)
    cfg = RefineConfig()  # fuse_margin 0.2, fuse_uncertain 2 px, fuse_within 1.5

    def fused(uncertainty):
        u = None if uncertainty is None else np.full((h, w), uncertainty, np.float32)
        return refine._fuse_classical(img, img, img, img, d0, d0, cost, cfg, 1, u)

    np.testing.assert_array_equal(fused(None), d0)  # no uncertainty: the margin holds
    np.testing.assert_array_equal(fused(1.5), d0)  # sure enough: the margin holds
    unsure = fused(4.0)  # margin 0.2 * 2 / 4 = 0.1, for candidates within 1.5 * 4 = 6 px
    np.testing.assert_array_equal(unsure[:, :3], 14.0)
    np.testing.assert_array_equal(unsure[:, 3:], 10.0)  # 10 px: beyond what b allows
    off = dataclasses.replace(cfg, fuse_uncertain=0.0)
    np.testing.assert_array_equal(
        refine._fuse_classical(img, img, img, img, d0, d0, cost, off, 1,
                               np.full((h, w), 4.0, np.float32)), d0)


def test_the_uncertainty_must_match_the_disparity():
    img = np.zeros((32, 64, 3), np.uint8)
    with pytest.raises(ValueError, match="uncertainty at the disparity's size"):
        refine_disparity(img, img, np.zeros((32, 64), np.float32),
                         uncertainty=np.ones((32, 60), np.float32))


@pytest.mark.parametrize("shape", [(8, 12), (40, 1), (3, 3), (1, 40)])
def test_refines_images_smaller_than_its_windows(shape):
    left = np.random.default_rng(0).integers(0, 256, shape + (3,), dtype=np.uint8)
    prior = np.full(shape, 2.0, np.float32)
    refined, _ = refine_disparity(left, np.roll(left, -2, axis=1), prior)
    assert refined.shape == shape and np.isfinite(refined).all()


def test_snapping_only_takes_a_neighbours_disparity(edge_pair):
    left, right, truth, _ = edge_pair
    prior = cv2.blur(truth, (9, 9))
    searched, _ = refine_disparity(left, right, prior, RefineConfig(snap=(), occlusion=False))
    cfg = RefineConfig(snap=(4, 8), snap_farther=False, occlusion=False)
    snapped, changed = refine_disparity(left, right, prior, cfg)
    h, w = truth.shape
    ys, xs = np.mgrid[:h, :w]
    options = [searched] + [searched[np.clip(ys + dy, 0, h - 1), np.clip(xs + dx, 0, w - 1)]
                            for s in cfg.snap for dy, dx in ((0, -s), (0, s), (-s, 0), (s, 0))]
    assert (snapped != searched).any()  # it did snap somewhere
    assert np.any([snapped == o for o in options], axis=0).all()
    assert np.abs(snapped - searched).max() <= cfg.snap_limit
    np.testing.assert_array_equal(changed, snapped != prior)
    assert (snapped > searched).any()  # both ways, some pixels moved nearer
    farther, _ = refine_disparity(left, right, prior, dataclasses.replace(cfg, snap_farther=True))
    assert (farther < searched).any() and (farther <= searched).all()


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
    (dict(filter_radius=0), "filter_radius"),
    (dict(filter_eps=0.0), "filter_eps"),
    (dict(snap=(2.5,)), "whole px"),
    (dict(snap_margin=-0.1), "snap_margin"),
    (dict(flat_std=-1.0), "flat_std"),
    (dict(occlusion_tol=0.0), "occlusion_tol"),
    (dict(fuse_margin=-0.1), "fuse_margin"),
    (dict(fuse_uncertain=-1.0), "fuse_uncertain and fuse_within"),
    (dict(fuse_within=-1.0), "fuse_uncertain and fuse_within"),
    (dict(smooth_p1=0.6, smooth_p2=0.5), "smooth_p1 <= smooth_p2"),
    (dict(smooth_p1=-0.1), "smooth_p1 <= smooth_p2"),
])
def test_bad_settings(kwargs, message):
    with pytest.raises(ValueError, match=message):
        RefineConfig(**kwargs)


def test_sizes_must_agree():
    img = np.zeros((32, 64, 3), np.uint8)
    with pytest.raises(ValueError, match="one size"):
        refine_disparity(img, img, np.zeros((32, 60), np.float32))


def test_views_must_be_uint8():
    img = np.zeros((32, 64, 3), np.uint8)
    with pytest.raises(ValueError, match="uint8 views"):
        refine_disparity(img.astype(np.float32), img, np.zeros((32, 64), np.float32))


def test_offsets_cover_the_band_symmetrically():
    np.testing.assert_allclose(RefineConfig(radius=1.0, step=0.5).offsets, [-1, -0.5, 0, 0.5, 1])
    np.testing.assert_allclose(RefineConfig(radius=1.2, step=0.5).offsets, [-1, -0.5, 0, 0.5, 1])


def test_bands_in_threads_give_the_answer_of_one_pass(edge_pair):
    left, right, truth, _ = edge_pair
    prior = cv2.blur(truth, (9, 9)) + 0.3
    one, one_changed = refine_disparity(left, right, prior, threads=1)
    bands, bands_changed = refine_disparity(left, right, prior, threads=2)
    np.testing.assert_allclose(bands, one, atol=1e-4)
    assert (bands_changed == one_changed).mean() > 0.999
