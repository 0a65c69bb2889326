"""Variable-ratio masking (paper Algorithm 1, reference.md section 2)."""

from __future__ import annotations

import math
from collections import Counter
from fractions import Fraction

import pytest
import torch

from model.masking import MaskingConfig, random_token_mask, sample_mask_ratio, variable_ratio_mask


@pytest.mark.parametrize("ratio", [0.0, 0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.9])
@pytest.mark.parametrize("num_tokens", [10, 37, 70, 128, 1001])
def test_mask_count_is_floor_of_ratio_times_tokens(ratio: float, num_tokens: int) -> None:
    expected = math.floor(Fraction(str(ratio)) * num_tokens)  # exact decimal arithmetic
    mask = random_token_mask(3, num_tokens, ratio, torch.Generator().manual_seed(1))
    assert mask.dtype == torch.bool and mask.shape == (3, num_tokens)
    assert mask.sum(dim=1).tolist() == [expected] * 3


def test_positions_differ_across_samples_and_cover_all_tokens() -> None:
    mask = random_token_mask(2000, 64, 0.5, torch.Generator().manual_seed(0))
    assert len({tuple(row.tolist()) for row in mask[:8]}) == 8
    # Each position is masked with probability 0.5 (std of the frequency ~0.011).
    freq = mask.float().mean(dim=0)
    assert (freq - 0.5).abs().max() < 0.06


def test_seeded_masks_are_reproducible() -> None:
    a = variable_ratio_mask(4, 50, MaskingConfig(), torch.Generator().manual_seed(7))
    b = variable_ratio_mask(4, 50, MaskingConfig(), torch.Generator().manual_seed(7))
    assert a[1] == b[1] and torch.equal(a[0], b[0])
    masks = [random_token_mask(4, 50, 0.4, torch.Generator().manual_seed(s)) for s in (1, 2)]
    assert not torch.equal(*masks)


def test_variable_ratio_mask_uses_one_ratio_per_batch() -> None:
    gen = torch.Generator().manual_seed(3)
    seen = set()
    for _ in range(30):
        mask, ratio = variable_ratio_mask(6, 88, MaskingConfig(), gen)
        assert mask.sum(dim=1).tolist() == [math.floor(Fraction(str(ratio)) * 88)] * 6
        seen.add(ratio)
    assert len(seen) > 1  # the ratio varies between batches


@pytest.mark.parametrize(
    "mean, expected",
    [(0.32, 0.3), (0.36, 0.4), (0.04, 0.0), (0.47, 0.5), (0.9, 0.5), (-0.2, 0.0)],
)
def test_ratio_rounds_to_one_decimal_within_bounds(mean: float, expected: float) -> None:
    assert sample_mask_ratio(MaskingConfig(mean=mean, std=0.0)) == expected


def _truncnorm_rounded_probabilities(cfg: MaskingConfig) -> dict[float, float]:
    """P(round(r, 1) = v) for r ~ N(mean, std) truncated to [r_min, r_max], via math.erf."""
    def cdf(x: float) -> float:
        return 0.5 * (1.0 + math.erf((x - cfg.mean) / (cfg.std * math.sqrt(2.0))))

    total = cdf(cfg.r_max) - cdf(cfg.r_min)
    probs = {}
    for tenth in range(round(cfg.r_min * 10), round(cfg.r_max * 10) + 1):
        v = tenth / 10
        lo, hi = max(v - 0.05, cfg.r_min), min(v + 0.05, cfg.r_max)
        probs[v] = (cdf(hi) - cdf(lo)) / total
    return probs


@pytest.mark.parametrize(
    "cfg, draws",
    [
        (MaskingConfig(), 20_000),  # paper: mean 0.25, std 1.0 on [0, 0.5]
        # narrower ones, where the shape of the truncated normal shows
        (MaskingConfig(mean=0.1, std=0.15, r_min=0.0, r_max=0.5), 10_000),
        (MaskingConfig(mean=0.5, std=0.1, r_min=0.2, r_max=0.7), 10_000),
    ],
)
def test_ratio_distribution_matches_truncated_normal(cfg: MaskingConfig, draws: int) -> None:
    gen = torch.Generator().manual_seed(0)
    counts = Counter(sample_mask_ratio(cfg, gen) for _ in range(draws))
    expected = _truncnorm_rounded_probabilities(cfg)
    assert set(counts) <= set(expected)
    for value, p in expected.items():
        # 5 standard deviations of a binomial frequency, at least 0.005
        tol = max(5 * math.sqrt(p * (1 - p) / draws), 0.005)
        assert abs(counts[value] / draws - p) < tol, (value, counts[value] / draws, p)


def test_paper_default_values() -> None:
    assert MaskingConfig() == MaskingConfig(mean=0.25, std=1.0, r_min=0.0, r_max=0.5)


@pytest.mark.parametrize(
    "kwargs, message",
    [({"r_min": 0.6, "r_max": 0.5}, "r_min"), ({"r_max": 1.0}, "r_max=1.0"),
     ({"r_min": -0.1}, "r_min=-0.1"), ({"std": -1.0}, "std")],
)
def test_config_validation(kwargs: dict, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        MaskingConfig(**kwargs)


@pytest.mark.parametrize("ratio", [-0.1, 1.0, 1.5])
def test_mask_ratio_out_of_range(ratio: float) -> None:
    with pytest.raises(ValueError, match=r"\[0, 1\)"):
        random_token_mask(1, 10, ratio)


def test_mask_goes_to_the_requested_device() -> None:
    assert random_token_mask(1, 10, 0.5, device="meta").device.type == "meta"
