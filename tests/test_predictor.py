"""The Predictor: input checks, resizing, tiling, precision and the reconstruction view."""

from __future__ import annotations

import math
from types import SimpleNamespace

import cv2
import numpy as np
import pytest
import torch
from PIL import Image
from torch import nn

from model import build_model, layers
from model.config import get_preset
from model.data.evalsets import warp_to_right
from model.predictor import IMAGENET_MEAN, Predictor, default_batch_size
from model.tiling import tile_offsets

TILE = (64, 128)


class ConstantModel(nn.Module):
    """Stands in for UniTT: disparity `value` px everywhere, confidence logit 0.

    Records the shape of every batch of tiles it sees.
    """

    def __init__(self, value: float) -> None:
        super().__init__()
        self.config = get_preset("tiny").replace(crop=TILE)
        self.value = value
        self.seen: list[tuple[int, ...]] = []

    def num_tokens(self, height: int, width: int) -> int:
        return (height // 16) * (width // 16)

    def forward(self, left, right, mask=None):
        assert left.shape == right.shape
        self.seen.append(tuple(left.shape))
        B, _, H, W = left.shape
        return SimpleNamespace(disparity=torch.full((B, H, W), self.value),
                               confidence=torch.zeros(B, H, W))


def _pair(h: int, w: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    return (rng.integers(0, 256, (h, w, 3), dtype=np.uint8),
            rng.integers(0, 256, (h, w, 3), dtype=np.uint8))


@pytest.fixture(scope="module")
def predictor(tiny_model) -> Predictor:
    return Predictor(tiny_model, device="cpu", tile_size=TILE)


# ------------------------------------------------------------------ sizes and scaling
@pytest.mark.parametrize("size", [(32, 64), (48, 64), (40, 80), (16, 48), (64, 64)])
def test_small_images_are_upscaled_and_disparity_scaled_back(size: tuple[int, int]) -> None:
    h, w = size
    stub = ConstantModel(12.0)
    pred = Predictor(stub, device="cpu").predict(*_pair(h, w))
    upscale = max(TILE[0] / h, TILE[1] / w)  # aspect kept, at least one tile in both axes
    assert pred.disparity.shape == pred.uncertainty.shape == size
    assert pred.disparity.dtype == np.float32
    assert all(s[2:] == TILE for s in stub.seen)
    # px measured on the upscaled image shrink back by the x ratio
    np.testing.assert_allclose(pred.disparity, 12.0 / upscale, rtol=1e-5)
    np.testing.assert_allclose(pred.uncertainty, 1.0 / upscale, rtol=1e-5)  # exp(c'(0)) = 1 px


def test_large_images_are_tiled_at_native_scale() -> None:
    stub = ConstantModel(7.5)
    pred = Predictor(stub, device="cpu", tile_overlap=0.7, batch_size=3).predict(*_pair(100, 300))
    assert pred.disparity.shape == (100, 300)
    np.testing.assert_allclose(pred.disparity, 7.5, rtol=1e-6)
    n_tiles = len(tile_offsets(100, TILE[0], 0.7)) * len(tile_offsets(300, TILE[1], 0.7))
    assert n_tiles == 3 * 6  # 1 + ceil(36 / 19.2), 1 + ceil(172 / 38.4)
    assert sum(s[0] for s in stub.seen) == n_tiles and max(s[0] for s in stub.seen) <= 3


class RecordingModel(ConstantModel):
    """A ConstantModel that keeps the tiles it was given."""

    def __init__(self, value: float) -> None:
        super().__init__(value)
        self.tiles: list[torch.Tensor] = []

    def forward(self, left, right, mask=None):
        self.tiles.append(left.clone())
        return super().forward(left, right, mask)


def test_rows_are_mirrored_above_and_below_before_tiling() -> None:
    stub = RecordingModel(6.0)
    assert Predictor(stub, device="cpu").pad_rows == 0  # off by default
    predictor = Predictor(stub, device="cpu", tile_overlap=0.5, batch_size=100, pad_rows=16)
    left, right = _pair(100, 128)
    pred = predictor.predict(left, right)
    assert pred.disparity.shape == (100, 128)
    np.testing.assert_allclose(pred.disparity, 6.0, rtol=1e-6)
    (tiles,) = stub.tiles  # (tiles, 3, 64, 128) over 100 + 2 * 16 rows
    assert len(tiles) == len(tile_offsets(132, TILE[0], 0.5))
    image = (torch.from_numpy(left).permute(2, 0, 1).float() / 255 - predictor._mean[0].cpu()
             ) / predictor._std[0].cpu()
    top, bottom = tiles[0], tiles[-1]
    torch.testing.assert_close(top[:, 16:], image[:, :48])  # the image starts 16 rows down
    torch.testing.assert_close(top[:, :16], image[:, 1:17].flip(1))  # mirrored about row 0
    torch.testing.assert_close(bottom[:, -16:], image[:, -17:-1].flip(1))  # and about the last


@pytest.mark.parametrize("rows", [-1, 17])
def test_pad_rows_is_bounded(rows: int) -> None:
    with pytest.raises(ValueError, match="pad_rows must be 0 to a quarter of the tile height"):
        Predictor(ConstantModel(1.0), device="cpu", pad_rows=rows)


@pytest.mark.parametrize("tile, batch", [((64, 128), 64), ((192, 384), 7), ((352, 704), 2)])
def test_default_batch_holds_about_2k_tokens(tile: tuple[int, int], batch: int) -> None:
    stub = ConstantModel(1.0)
    assert Predictor(stub, device="cpu", tile_size=tile).batch_size == batch
    assert Predictor(stub, device="cpu", tile_size=tile, batch_size=3).batch_size == 3
    assert default_batch_size(tile, 16) == batch  # what bench/inference.py times


def test_default_batch_is_what_predict_runs() -> None:
    stub = ConstantModel(1.0)
    predictor = Predictor(stub, device="cpu", tile_size=(192, 384), tile_overlap=0.7)
    predictor.predict(*_pair(500, 741))
    assert [s[0] for s in stub.seen] == [7] * 5  # 35 tiles of 192x384 in batches of 7


def test_compiled_batches_are_padded_to_one_shape(monkeypatch) -> None:
    """Under compile every forward has the full batch (one graph per tile size); the
    padding tiles are dropped, so the pair comes out as without compile."""
    monkeypatch.setattr(torch, "compile", lambda model, **kwargs: model)  # no inductor here
    pair = _pair(100, 300)  # 18 tiles: 4 batches of 4 and one of 2
    plain, padded = ConstantModel(2.0), ConstantModel(2.0)
    expected = Predictor(plain, device="cpu", batch_size=4).predict(*pair)
    got = Predictor(padded, device="cpu", batch_size=4, compile=True).predict(*pair)
    assert plain.seen[-1][0] < 4 and len(plain.seen) == len(padded.seen)  # a partial batch
    assert {s[0] for s in padded.seen} == {4}
    np.testing.assert_array_equal(got.disparity, expected.disparity)
    # A masked prediction runs the eager network on the real batch.
    Predictor(padded, device="cpu", batch_size=4, compile=True).predict(*pair, mask_ratio=0.5)
    assert padded.seen[-1][0] == plain.seen[-1][0]


def test_compile_needs_a_cpp_compiler(monkeypatch) -> None:
    monkeypatch.setattr("model.predictor.shutil.which", lambda name: None)
    with pytest.raises(ValueError, match="C\\+\\+ compiler"):
        Predictor(ConstantModel(1.0), device="cpu", compile=True)


@pytest.mark.slow
def test_compiled_predictor_matches_eager(stereo_pair) -> None:
    """Real inductor with weight freezing, bf16, on the tiny preset (compiles ~30 s)."""
    torch.manual_seed(0)
    model = build_model("tiny").eval()
    eager = Predictor(model, device="cpu", tile_size=TILE, precision="bf16", batch_size=2)
    compiled = Predictor(model, device="cpu", tile_size=TILE, precision="bf16", batch_size=2,
                         compile=True)
    a, b = eager.predict(*stereo_pair), compiled.predict(*stereo_pair)
    spread = float(a.disparity.max() - a.disparity.min())
    assert np.abs(b.disparity - a.disparity).mean() < 0.03 * spread
    assert np.corrcoef(a.disparity.ravel(), b.disparity.ravel())[0, 1] > 0.98
    np.testing.assert_allclose(b.uncertainty, a.uncertainty, rtol=0.02)


@pytest.mark.parametrize("batch", [0, -2])
def test_batch_size_must_be_positive(batch: int) -> None:
    with pytest.raises(ValueError, match="batch_size must be at least 1"):
        Predictor(ConstantModel(1.0), device="cpu", batch_size=batch)


@pytest.mark.parametrize("where", ["constructor", "call"])
def test_max_side_downscales_and_scales_disparity_up(where: str) -> None:
    stub = ConstantModel(5.0)
    if where == "constructor":
        pred = Predictor(stub, device="cpu", max_side=128).predict(*_pair(128, 256))
    else:
        pred = Predictor(stub, device="cpu").predict(*_pair(128, 256), max_side=128)
    assert stub.seen == [(1, 3, *TILE)]  # 256 -> 128: exactly one tile
    assert pred.disparity.shape == (128, 256)
    np.testing.assert_allclose(pred.disparity, 10.0, rtol=1e-6)


@pytest.mark.parametrize("size", [(65, 131), (37, 150), (90, 77), (64, 128)])
def test_outputs_have_the_input_size(predictor: Predictor, size: tuple[int, int]) -> None:
    pred = predictor.predict(*_pair(*size))
    assert pred.disparity.shape == pred.uncertainty.shape == size
    assert np.isfinite(pred.disparity).all() and (pred.uncertainty > 0).all()
    assert pred.elapsed_s > 0


# ------------------------------------------------------------------ input kinds
def test_pil_and_grey_inputs(predictor: Predictor, stereo_pair) -> None:
    left, right = stereo_pair
    ref = predictor.predict(left, right).disparity
    pil = predictor.predict(Image.fromarray(left), Image.fromarray(right)).disparity
    np.testing.assert_array_equal(pil, ref)

    grey_l, grey_r = left[..., 0], right[..., 0]
    as_rgb = predictor.predict(np.repeat(grey_l[..., None], 3, 2),
                               np.repeat(grey_r[..., None], 3, 2))
    np.testing.assert_array_equal(predictor.predict(grey_l, grey_r).disparity, as_rgb.disparity)
    np.testing.assert_array_equal(predictor.predict(grey_l[..., None], grey_r[..., None]).disparity,
                                  as_rgb.disparity)
    pil_grey = predictor.predict(Image.fromarray(grey_l), Image.fromarray(grey_r)).disparity
    np.testing.assert_array_equal(pil_grey, as_rgb.disparity)


def test_bf16_is_close_to_fp32(tiny_model, stereo_pair) -> None:
    fp32 = Predictor(tiny_model, device="cpu", tile_size=TILE).predict(*stereo_pair)
    bf16 = Predictor(tiny_model, device="cpu", tile_size=TILE,
                     precision="bf16").predict(*stereo_pair)
    assert bf16.disparity.dtype == np.float32
    # A random-init network predicts an almost flat map, so compare with its spread.
    spread = float(fp32.disparity.max() - fp32.disparity.min())
    err = np.abs(bf16.disparity - fp32.disparity)
    assert err.max() < 0.1 * spread and err.mean() < 0.03 * spread
    assert np.corrcoef(bf16.disparity.ravel(), fp32.disparity.ravel())[0, 1] > 0.98
    assert not np.array_equal(bf16.disparity, fp32.disparity)  # it did run in bf16
    np.testing.assert_allclose(bf16.uncertainty, fp32.uncertainty, rtol=0.01)


@pytest.mark.parametrize("native", [True, False])
def test_predictor_warns_where_the_cpu_emulates_bf16(
        native: bool, monkeypatch: pytest.MonkeyPatch, caplog: pytest.LogCaptureFixture) -> None:
    monkeypatch.setattr(layers, "CPU_BF16", native)
    with caplog.at_level("WARNING", logger="model.predictor"):
        Predictor(ConstantModel(3.0), device="cpu", precision="bf16")
        Predictor(ConstantModel(3.0), device="cpu", precision="fp32")
    warned = [r.getMessage() for r in caplog.records]
    if native:
        assert warned == []
    else:
        assert len(warned) == 1 and "bf16 is emulated" in warned[0] and "fp32" in warned[0]


def test_mask_ratio_in_predict_is_seeded(predictor: Predictor, stereo_pair) -> None:
    plain = predictor.predict(*stereo_pair).disparity
    a = predictor.predict(*stereo_pair, mask_ratio=0.5, seed=3).disparity
    b = predictor.predict(*stereo_pair, mask_ratio=0.5, seed=3).disparity
    c = predictor.predict(*stereo_pair, mask_ratio=0.5, seed=4).disparity
    np.testing.assert_array_equal(a, b)
    assert not np.allclose(a, plain) and not np.allclose(a, c)


def test_refine_corrects_the_network_below_a_pixel() -> None:
    """A network 0.6 px off on a textured pair: refinement finds the true shift."""
    rng = np.random.default_rng(5)
    texture = rng.integers(0, 256, (64, 140), dtype=np.uint8)
    texture = cv2.GaussianBlur(texture, (0, 0), 1.0)
    left = np.repeat(texture[..., None], 3, axis=2)
    true = np.full(texture.shape, 4.6, np.float32)
    right, _ = warp_to_right(left, true)
    left, right = left[:, 12:], right[:, 12:]  # every left pixel has its match in view
    predictor = Predictor(ConstantModel(4.0), device="cpu", tile_size=TILE)
    plain = predictor.predict(left, right)
    assert plain.refined is None and np.allclose(plain.disparity, 4.0)
    refined = predictor.predict(left, right, refine=True)
    assert refined.refined.shape == left.shape[:2] and refined.refined.mean() > 0.9
    assert np.median(np.abs(refined.disparity - 4.6)) < 0.05
    np.testing.assert_array_equal(refined.uncertainty, plain.uncertainty)
    on_by_default = Predictor(ConstantModel(4.0), device="cpu", tile_size=TILE, refine=True)
    np.testing.assert_array_equal(on_by_default.predict(left, right).disparity,
                                  refined.disparity)
    assert on_by_default.predict(left, right, refine=False).refined is None


def test_refine_gets_the_networks_uncertainty(monkeypatch: pytest.MonkeyPatch, stereo_pair
                                              ) -> None:
    import model.predictor as predictor_module

    seen = []

    def spy(left, right, disparity, config, uncertainty=None):
        seen.append(uncertainty)
        return disparity, np.zeros(disparity.shape, bool)

    monkeypatch.setattr(predictor_module, "refine_disparity", spy)
    out = Predictor(ConstantModel(3.0), device="cpu", tile_size=TILE).predict(
        *stereo_pair, refine=True)
    assert len(seen) == 1 and seen[0] is out.uncertainty


# ------------------------------------------------------------------ errors
@pytest.mark.parametrize(
    "left, right, message",
    [
        (np.zeros((64, 128, 3), np.uint8), np.zeros((64, 120, 3), np.uint8),
         "differ in size: 128x64 vs 120x64"),
        (np.zeros((64, 128, 4), np.uint8), np.zeros((64, 128, 4), np.uint8),
         r"RGB \(H, W, 3\) or grey \(H, W\) array, got shape \(64, 128, 4\)"),
        (np.zeros((64, 128, 3), np.float32), np.zeros((64, 128, 3), np.float32),
         r"uint8 \(0-255\), got float32"),
        (np.zeros((10, 128, 3), np.uint8), np.zeros((10, 128, 3), np.uint8),
         "128x10 are smaller than one 16x16 patch"),
    ],
)
def test_bad_inputs(predictor: Predictor, left, right, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        predictor.predict(left, right)


def test_too_many_pixels(tiny_model) -> None:
    small_limit = Predictor(tiny_model, device="cpu", tile_size=TILE, max_pixels=5000)
    with pytest.raises(ValueError, match="8192 pixels exceed the limit of 5000"):
        small_limit.predict(*_pair(64, 128))


def test_bad_settings(tiny_model, predictor: Predictor, stereo_pair) -> None:
    with pytest.raises(ValueError, match=r"\['fp32', 'bf16', 'fp16'\], got 'fp64'"):
        Predictor(tiny_model, device="cpu", precision="fp64")
    for overlap in (-0.1, 0.95, 1.0):
        with pytest.raises(ValueError, match=f"between 0 and 0.9, got {overlap}"):
            Predictor(tiny_model, device="cpu", tile_overlap=overlap)
        with pytest.raises(ValueError, match="between 0 and 0.9"):
            predictor.predict(*stereo_pair, tile_overlap=overlap)
    with pytest.raises(ValueError, match="multiple of 32"):
        Predictor(tiny_model, device="cpu", tile_size=(48, 128))


# ------------------------------------------------------------------ reconstruction
MEAN_COLOUR = np.round(np.array(IMAGENET_MEAN) * 255)


def _patches(image: np.ndarray, p: int = 16) -> np.ndarray:
    h, w = image.shape[0] // p, image.shape[1] // p
    return image.reshape(h, p, w, p, 3).transpose(0, 2, 1, 3, 4).astype(int)  # (h, w, p, p, 3)


@pytest.mark.parametrize("ratio", [0.5, 0.3])
def test_reconstruct(predictor: Predictor, stereo_pair, ratio: float) -> None:
    left, right = stereo_pair  # 64x128: processed at its own size, 4x8 tokens
    rec = predictor.reconstruct(left, right, mask_ratio=ratio, seed=1)
    assert rec.masked_left.shape == rec.reconstruction.shape == (64, 128, 3)
    assert rec.masked_left.dtype == rec.reconstruction.dtype == np.uint8
    assert rec.disparity.shape == rec.uncertainty.shape == (64, 128)
    assert rec.token_mask.shape == (4, 8) and rec.token_mask.dtype == bool
    assert rec.token_mask.sum() == math.floor(ratio * 32 + 1e-9)
    assert math.isfinite(rec.mse) and rec.mse > 0

    mask = rec.token_mask
    grey, recon, src = _patches(rec.masked_left), _patches(rec.reconstruction), _patches(left)
    assert np.abs(grey[mask] - MEAN_COLOUR).max() <= 1  # masked patches: the mean colour
    assert np.abs(grey[~mask] - src[~mask]).max() <= 1  # visible patches: the input
    assert np.abs(recon[~mask] - src[~mask]).max() <= 1
    assert np.abs(recon[mask] - src[mask]).mean() > 1  # the network had to guess these

    again = predictor.reconstruct(left, right, mask_ratio=ratio, seed=1)
    np.testing.assert_array_equal(again.token_mask, rec.token_mask)


def test_reconstruct_without_masking(predictor: Predictor, stereo_pair) -> None:
    rec = predictor.reconstruct(*stereo_pair, mask_ratio=0.0)
    assert not rec.token_mask.any() and rec.mse == 0.0
    assert np.abs(rec.reconstruction.astype(int) - stereo_pair[0]).max() <= 1


def test_reconstruct_resizes_large_inputs(predictor: Predictor) -> None:
    rec = predictor.reconstruct(*_pair(100, 900), mask_ratio=0.5, max_side=256)
    assert rec.masked_left.shape == rec.reconstruction.shape == (100, 900, 3)
    assert rec.disparity.shape == (100, 900)
    h, w = rec.token_mask.shape
    assert h % 2 == 0 and w % 2 == 0 and 16 * max(h, w) <= 256 + 16
    assert abs(w / h - 9) < 9 * 0.5  # the aspect ratio survives roughly
