"""The procedural stereo generator: determinism, shapes, and that its ground truth is right."""

from __future__ import annotations

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from PIL import Image

from model.data.synthetic import SyntheticConfig, SyntheticDataset, SyntheticStereo

SEEDS = list(range(12))


def small(**overrides) -> SyntheticConfig:
    return SyntheticConfig(**{"height": 64, "width": 128, **overrides})


@pytest.fixture(scope="module", autouse=True)
def _one_thread():
    """Small tensors: one thread is faster, and kinder to a shared 2-core machine."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


@pytest.fixture(scope="module")
def clean() -> dict[str, torch.Tensor]:
    """Scenes without photometric differences, so the views differ only by geometry."""
    return SyntheticStereo(small(photometric=False)).generate(SEEDS)


def warp_right(right: torch.Tensor, disparity: torch.Tensor) -> torch.Tensor:
    """Sample the right view at (x - d, y), bilinear: the left view where d is right."""
    B, _, H, W = right.shape
    ys, xs = torch.meshgrid(torch.arange(H, dtype=torch.float32),
                            torch.arange(W, dtype=torch.float32), indexing="ij")
    gx, gy = 2 * (xs - disparity) / (W - 1) - 1, (2 * ys / (H - 1) - 1).expand(B, H, W)
    grid = torch.stack((gx, gy), -1)
    return F.grid_sample(right, grid, mode="bilinear", padding_mode="border", align_corners=True)


def interior(noc: torch.Tensor, disparity: torch.Tensor) -> torch.Tensor:
    """Non-occluded pixels whose row neighbours are non-occluded on the same smooth surface
    (bilinear sampling mixes neighbouring right pixels)."""
    mask = noc.clone()
    mask[..., 1:-1] &= noc[..., :-2] & noc[..., 2:]
    mask[..., 1:-1] &= (disparity[..., 2:] - disparity[..., :-2]).abs() < 1.5
    mask[..., [0, -1]] = False
    return mask


def test_same_seed_same_scene_whatever_the_batch() -> None:
    stereo = SyntheticStereo(small())
    a, b = stereo.generate([3, 5]), stereo.generate([5])
    again = SyntheticStereo(small()).generate([3, 5])
    for key in a:
        assert torch.equal(a[key][1], b[key][0]), key
        assert torch.equal(a[key], again[key]), key
    assert not torch.equal(a["left"][0], a["left"][1])
    assert not torch.equal(a["disparity"][0], a["disparity"][1])


def test_a_variant_shares_what_its_config_leaves_unchanged() -> None:
    stereo = SyntheticStereo(small())
    busy = stereo.variant(small(min_layers=10, max_layers=10, thin_prob=0.6))
    assert busy._pool is stereo._pool and busy._bank is stereo._bank  # shared, not rebuilt
    assert busy.config.min_layers == 10 and stereo.config.min_layers == 4  # own settings
    fresh = SyntheticStereo(small(min_layers=10, max_layers=10, thin_prob=0.6)).generate([7])
    for key, value in busy.generate([7]).items():
        assert torch.equal(value, fresh[key]), key  # the same scene as built from scratch
    other = stereo.variant(small(bank_seed=1))  # another noise bank: its own buffers
    assert other._bank is not stereo._bank
    assert not torch.equal(other._bank, stereo._bank)


def test_shapes_dtypes_and_ranges() -> None:
    config = small()
    out = SyntheticStereo(config).generate(SEEDS[:4])
    assert set(out) == {"left", "right", "disparity", "valid", "noc"}
    for key in ("left", "right"):
        assert out[key].shape == (4, 3, 64, 128) and out[key].dtype == torch.float32
        assert out[key].min() >= 0 and out[key].max() <= 1
        assert out[key].std() > 0.02  # textured, not blank
    d = out["disparity"]
    assert d.shape == (4, 64, 128) and d.dtype == torch.float32
    assert torch.isfinite(d).all() and d.min() >= 0 and d.max() <= config.disparity_limit + 1e-3
    assert config.disparity_limit == pytest.approx(128 / 6)
    for key in ("valid", "noc"):
        assert out[key].shape == (4, 64, 128) and out[key].dtype == torch.bool
    assert out["valid"].all()
    assert not (out["noc"] & ~out["valid"]).any()
    xs = torch.arange(128, dtype=torch.float32)
    assert not (out["noc"] & (xs - d < 0)).any()  # lands outside the right view
    # a mix of near and far, with sub-pixel values
    assert d.max() > 0.6 * config.disparity_limit and d.min() < 0.3 * config.disparity_limit
    assert ((d - d.round()).abs() > 0.1).float().mean() > 0.5


def test_warping_the_right_view_by_the_ground_truth_gives_the_left_view(clean) -> None:
    left, right, d = clean["left"], clean["right"], clean["disparity"]
    mask = interior(clean["noc"], d)
    assert mask.float().mean() > 0.5

    def error(disparity: torch.Tensor) -> torch.Tensor:
        diff = (warp_right(right, disparity) - left).abs().mean(1)
        return diff[mask].mean()

    exact = error(d)
    assert exact < 5e-3
    for wrong in (d + 2, d - 1, d * 1.1, torch.zeros_like(d)):
        assert error(wrong) > 3 * exact
    for wrong in (d + 0.5, d - 0.5):  # half-pixel convention slips show too
        assert error(wrong) > 2 * exact
    diff = (warp_right(right, d) - left).abs().mean(1)
    per_scene = [float(diff[i][mask[i]].mean()) for i in range(len(SEEDS))]
    assert max(per_scene) < 1e-2  # no scene is badly wrong


def test_curved_surfaces_with_holes_are_exact_too() -> None:
    config = small(photometric=False, curved_prob=1.0, hole_prob=1.0, thin_prob=0.0)
    out = SyntheticStereo(config).generate(SEEDS[:6])
    mask = interior(out["noc"], out["disparity"])
    diff = (warp_right(out["right"], out["disparity"]) - out["left"]).abs().mean(1)
    assert diff[mask].mean() < 1e-2
    wrong = (warp_right(out["right"], out["disparity"] + 2) - out["left"]).abs().mean(1)
    assert wrong[mask].mean() > 3 * diff[mask].mean()


def test_occlusions_are_real_and_sit_at_depth_discontinuities(clean) -> None:
    d, noc, left, right = clean["disparity"], clean["noc"], clean["left"], clean["right"]
    W, limit = d.shape[-1], small().disparity_limit
    xs = torch.arange(W, dtype=torch.float32)
    inside = xs - d >= 0
    occluded = ~noc & inside
    assert occluded.any(dim=(1, 2)).float().mean() > 0.8  # most scenes have occlusions
    assert occluded.float().mean() > 0.005
    # an occluded pixel x has a nearer surface to its right that lands on (or beyond)
    # its right-view position: some x' > x with x' - d(x') <= x - d(x) (+ rounding)
    landing = xs - d  # (B, H, W)
    gap = xs[None, :] - xs[:, None]  # (x, x') -> x' - x
    later = (gap > 0) & (gap <= limit + 1)
    blocked = ((landing[..., None, :] <= landing[..., :, None] + 0.8) & later).any(-1)
    # (near the right border the occluder may be outside the left view: seen by the right only)
    checkable = occluded & (xs + limit + 1 < W)
    assert checkable.sum() > 100 and blocked[checkable].float().mean() > 0.995
    assert blocked[noc].float().mean() < 0.5  # not the usual case for visible pixels
    # photometric check: occluded pixels do not match the right view at x - d
    diff = (warp_right(right, d) - left).abs().mean(1)
    assert diff[occluded].mean() > 5 * diff[interior(noc, d)].mean()


def test_photometric_differences_between_the_views() -> None:
    a = SyntheticStereo(small()).generate(SEEDS[:4])
    b = SyntheticStereo(small(photometric=False)).generate(SEEDS[:4])
    assert torch.equal(a["disparity"], b["disparity"]) and torch.equal(a["noc"], b["noc"])
    mask = interior(a["noc"], a["disparity"])
    photo = (warp_right(a["right"], a["disparity"]) - a["left"]).abs().mean(1)[mask].mean()
    plain = (warp_right(b["right"], b["disparity"]) - b["left"]).abs().mean(1)[mask].mean()
    assert photo > 2 * plain
    # still the same scene: the views correlate best at the true disparity
    wrong = (warp_right(a["right"], a["disparity"] + 3) - a["left"]).abs().mean(1)[mask].mean()
    assert wrong > photo


def test_low_contrast_prob_sets_the_share_of_faint_surfaces() -> None:
    def texture_strength(share: float) -> float:  # median |d/dx| of grey: surfaces, not edges
        config = small(low_contrast_prob=share, texture_image_prob=0.0, photometric=False)
        grey = SyntheticStereo(config).generate(SEEDS[:6])["left"].mean(1)
        return (grey[..., 1:] - grey[..., :-1]).abs().median().item()

    faint, usual, busy = texture_strength(1.0), texture_strength(0.12), texture_strength(0.0)
    assert faint < 0.35 * usual  # every surface faint (shading and colour drift remain)
    assert usual < busy  # the default's few faint surfaces already show
    with pytest.raises(ValueError, match="low_contrast_prob is a probability"):
        small(low_contrast_prob=1.2)


def test_texture_dir_images_become_textures(tmp_path) -> None:
    rng = np.random.default_rng(0)
    for i in range(3):  # red photographs-to-be in three formats
        array = np.zeros((80 + 10 * i, 120, 3), dtype=np.uint8)
        array[..., 0] = rng.integers(150, 256, size=array.shape[:2])
        Image.fromarray(array).save(tmp_path / f"red_{i}.{('png', 'jpg', 'bmp')[i]}")
    (tmp_path / "notes.txt").write_text("not an image")
    (tmp_path / "broken.png").write_bytes(b"not a png")
    config = small(texture_dir=str(tmp_path), texture_image_prob=1.0, photometric=False)
    out = SyntheticStereo(config).generate(SEEDS[:4])
    red, green = out["left"][:, 0].mean(), out["left"][:, 1].mean()
    assert red > green + 0.2  # the surfaces carry the red images
    plain = SyntheticStereo(small(photometric=False)).generate(SEEDS[:4])
    assert plain["left"][:, 0].mean() < plain["left"][:, 1].mean() + 0.1
    assert torch.equal(out["disparity"], plain["disparity"])  # same geometry
    again = SyntheticStereo(config).generate(SEEDS[:4])
    assert torch.equal(out["left"], again["left"])
    mask = interior(out["noc"], out["disparity"])
    diff = (warp_right(out["right"], out["disparity"]) - out["left"]).abs().mean(1)
    assert diff[mask].mean() < 1.5e-2


@pytest.mark.parametrize("overrides, words", [
    (dict(height=0), "height"), (dict(height=100), "multiple of 32"), (dict(width=-32), "width"),
    (dict(width=96.0), "width"), (dict(max_disparity=0.0), "max_disparity"),
    (dict(min_layers=5, max_layers=2), "min_layers"), (dict(ground_prob=1.5), "probability"),
    (dict(texture_dir="/nonexistent/textures"), "texture_dir"),
    (dict(min_layers=6.5), "min_layers must be a whole number"),
])
def test_bad_config_says_what_to_fix(overrides, words) -> None:
    with pytest.raises(ValueError, match=words):
        small(**overrides)


def test_texture_dir_without_images_is_rejected(tmp_path) -> None:
    (tmp_path / "readme.txt").write_text("nothing here")
    (tmp_path / "fake.jpg").write_bytes(b"\x00\x01 not a jpeg")
    with pytest.raises(ValueError, match="no readable image"):
        SyntheticStereo(small(texture_dir=str(tmp_path)))


def test_dataset_items_are_seeded_scenes() -> None:
    dataset = SyntheticDataset(small(), length=5, base_seed=100)
    assert len(dataset) == 5
    item = dataset[2]
    scene = dataset.stereo.generate([102])
    assert item["left"].shape == (3, 64, 128) and item["disparity"].shape == (64, 128)
    for key in item:
        assert torch.equal(item[key], scene[key][0])
    with pytest.raises(IndexError):
        dataset[5]


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_gpu_renders_the_same_scenes() -> None:
    cpu = SyntheticStereo(small()).generate(SEEDS[:3])
    gpu = SyntheticStereo(small(), device="cuda").generate(SEEDS[:3])
    assert (cpu["disparity"] - gpu["disparity"].cpu()).abs().max() < 1e-3
    assert (cpu["noc"] != gpu["noc"].cpu()).float().mean() < 1e-3
    assert (cpu["left"] - gpu["left"].cpu()).abs().mean() < 2e-3
