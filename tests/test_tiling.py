"""Tile placement and confidence-weighted stitching (reference.md section 4)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from model.losses import bounded_log_scale
from model.predictor import IMAGENET_MEAN, IMAGENET_STD, Predictor
from model.tiling import stitch, tile_offsets, tile_weights, tile_windows

CASES = [(352, 352, 0.7), (375, 352, 0.7), (1242, 704, 0.7), (1242, 704, 0.9), (2000, 704, 0.0),
         (705, 704, 0.5), (100, 64, 0.3), (1000, 300, 0.9)]


@pytest.mark.parametrize("total, window, overlap", CASES)
def test_offsets_follow_the_reference_rule(total: int, window: int, overlap: float) -> None:
    offsets = tile_offsets(total, window, overlap)
    n = 1 + math.ceil((total - window) / ((1 - overlap) * window))
    assert len(offsets) == n
    assert offsets[0] == 0 and offsets[-1] == total - window
    if n > 1:  # evenly spread: each step is (total - win) / (n - 1), rounded
        step = (total - window) / (n - 1)
        for i, off in enumerate(offsets):
            assert abs(off - i * step) <= 0.5
        # ... which never exceeds the step the overlap allows
        steps = [b - a for a, b in zip(offsets, offsets[1:], strict=False)]
        assert max(steps) <= (1 - overlap) * window + 1


@pytest.mark.parametrize("total, window, overlap", CASES)
def test_windows_cover_every_pixel(total: int, window: int, overlap: float) -> None:
    height, tile_h = 96 + total % 50, 64
    covered = np.zeros((height, total), dtype=int)
    windows = tile_windows(height, total, (tile_h, window), overlap)
    for y, x in windows:
        assert 0 <= y <= height - tile_h and 0 <= x <= total - window
        covered[y:y + tile_h, x:x + window] += 1
    assert covered.min() >= 1
    ys = tile_offsets(height, tile_h, overlap)
    xs = tile_offsets(total, window, overlap)
    assert windows == [(y, x) for y in ys for x in xs]  # row-major


def test_offset_errors() -> None:
    with pytest.raises(ValueError, match=r"\[0, 1\)"):
        tile_offsets(800, 704, 1.0)
    with pytest.raises(ValueError, match=r"\[0, 1\)"):
        tile_offsets(800, 704, -0.1)
    with pytest.raises(ValueError, match="smaller than the tile 704"):
        tile_offsets(700, 704, 0.7)


def test_weights_are_exp_minus_five_log_scale() -> None:
    c = torch.linspace(-3, 3, 13)
    expected = torch.tensor([math.exp(-5 * v) for v in c.tolist()])
    torch.testing.assert_close(tile_weights(c), expected)


def test_constant_field_stitches_to_the_constant() -> None:
    shape, tile = (100, 150), (64, 96)
    windows = tile_windows(*shape, tile, 0.7)
    values = torch.full((len(windows), 2, *tile), 3.25)
    values[:, 1] = -1.5
    weights = tile_weights(torch.empty(len(windows), *tile).uniform_(-3, 3))
    out = stitch(values, weights, windows, shape)
    assert out.shape == (2, *shape)
    torch.testing.assert_close(out[0], torch.full(shape, 3.25))
    torch.testing.assert_close(out[1], torch.full(shape, -1.5))


def test_stitch_is_the_weighted_average() -> None:
    # Two 4x6 tiles on a 4x8 image, overlapping in columns 2..5.
    windows = [(0, 0), (0, 2)]
    values = torch.stack((torch.full((1, 4, 6), 2.0), torch.full((1, 4, 6), 8.0)))
    log_scale = torch.stack((torch.full((4, 6), 0.1), torch.full((4, 6), -0.2)))
    out = stitch(values, tile_weights(log_scale), windows, (4, 8))[0]
    w1, w2 = math.exp(-0.5), math.exp(1.0)
    torch.testing.assert_close(out[:, :2], torch.full((4, 2), 2.0))
    torch.testing.assert_close(out[:, 2:6], torch.full((4, 4), (2 * w1 + 8 * w2) / (w1 + w2)))
    torch.testing.assert_close(out[:, 6:], torch.full((4, 2), 8.0))


def test_confident_tile_dominates() -> None:
    windows = [(0, 0), (0, 4)]
    values = torch.stack((torch.full((1, 8, 8), 1.0), torch.full((1, 8, 8), 10.0)))
    log_scale = torch.stack((torch.full((8, 8), -3.0), torch.full((8, 8), 3.0)))  # first: sure
    out = stitch(values, tile_weights(log_scale), windows, (8, 12))[0]
    torch.testing.assert_close(out[:, :8], torch.ones(8, 8), atol=1e-8, rtol=1e-6)
    torch.testing.assert_close(out[:, 8:], torch.full((8, 4), 10.0))


def test_stitch_errors() -> None:
    values, weights = torch.ones(1, 1, 4, 4), torch.ones(1, 4, 4)
    with pytest.raises(ValueError, match="do not cover"):
        stitch(values, weights, [(0, 0)], (4, 8))
    with pytest.raises(ValueError, match="2 windows for 1 tiles"):
        stitch(values, weights, [(0, 0), (0, 4)], (4, 8))


def _normalised(image: np.ndarray) -> torch.Tensor:
    t = torch.from_numpy(image).permute(2, 0, 1)[None].float() / 255
    mean, std = torch.tensor(IMAGENET_MEAN), torch.tensor(IMAGENET_STD)
    return (t - mean.view(1, 3, 1, 1)) / std.view(1, 3, 1, 1)


def test_one_tile_pair_equals_a_direct_model_call(tiny_model, stereo_pair) -> None:
    left, right = stereo_pair  # 64x128: exactly one tile
    pred = Predictor(tiny_model, device="cpu", tile_size=(64, 128)).predict(left, right)
    with torch.no_grad():
        out = tiny_model(_normalised(left), _normalised(right))
    np.testing.assert_allclose(pred.disparity, out.disparity[0].numpy(), rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(pred.uncertainty, bounded_log_scale(out.confidence[0]).exp().numpy(),
                               rtol=1e-5, atol=1e-6)


def test_tiled_prediction_equals_manual_stitching(tiny_model) -> None:
    rng = np.random.default_rng(1)
    left = rng.integers(0, 256, (64, 192, 3), dtype=np.uint8)
    right = rng.integers(0, 256, (64, 192, 3), dtype=np.uint8)
    pred = Predictor(tiny_model, device="cpu", tile_size=(64, 128), tile_overlap=0.5
                     ).predict(left, right)
    # overlap 0.5 on 192 px: n = 1 + ceil(64 / 64) = 2 tiles at x = 0 and 64
    acc, norm = np.zeros((64, 192)), np.zeros((64, 192))
    for x in (0, 64):
        with torch.no_grad():
            out = tiny_model(_normalised(left[:, x:x + 128]), _normalised(right[:, x:x + 128]))
        w = np.exp(-5 * bounded_log_scale(out.confidence[0]).double().numpy())
        acc[:, x:x + 128] += w * out.disparity[0].double().numpy()
        norm[:, x:x + 128] += w
    np.testing.assert_allclose(pred.disparity, acc / norm, rtol=1e-4, atol=1e-4)
