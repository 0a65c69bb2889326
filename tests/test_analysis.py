"""The paper's analyses on constructed cases and on a tiny model."""

from __future__ import annotations

import json
import math

import pytest
import torch

from model.analysis import analyse_pair, attention_distance, high_minus_low, spectrum_profile
from model.cli import main as cli_main


def test_attention_on_own_token_has_distance_zero():
    grid = (4, 6)
    n = grid[0] * grid[1]
    attn = torch.eye(n).expand(2, 3, n, n)
    assert attention_distance(attn, grid, 16) == 0.0


def test_attention_one_token_to_the_right_is_one_patch_away():
    grid = (2, 4)
    n = 8
    attn = torch.zeros(1, 1, n, n)
    for q in range(n):
        y, x = divmod(q, 4)
        attn[0, 0, q, y * 4 + min(x + 1, 3) if x < 3 else y * 4 + x - 1] = 1.0
    assert attention_distance(attn, grid, 16) == pytest.approx(16.0)


def test_uniform_attention_distance_is_the_mean_pairwise_distance():
    grid = (2, 2)
    attn = torch.full((1, 1, 4, 4), 0.25)
    # Per query: distances 0, 16, 16, 16*sqrt(2) to the four tokens.
    expected = (0 + 16 + 16 + 16 * math.sqrt(2)) / 4
    assert attention_distance(attn, grid, 16) == pytest.approx(expected, rel=1e-6)


def _tokens(maps: torch.Tensor) -> torch.Tensor:
    return maps.flatten(2).transpose(1, 2)  # (B, C, h, w) -> (B, N, C)


def test_stripes_have_more_high_frequency_than_a_smooth_map():
    h, w = 8, 16
    ys, xs = torch.meshgrid(torch.arange(h), torch.arange(w), indexing="ij")
    stripes = ((-1.0) ** (xs + ys)).float() + 0.1  # checkerboard: energy at f = pi
    smooth = torch.cos(2 * math.pi * xs / w) * 0.1 + 1.0
    rng = torch.Generator().manual_seed(0)
    noise = 1e-3 * torch.randn(1, 4, h, w, generator=rng)
    hi = high_minus_low(_tokens(stripes.expand(1, 4, h, w) + noise), (h, w))
    lo = high_minus_low(_tokens(smooth.expand(1, 4, h, w) + noise), (h, w))
    assert hi > lo + 3


def test_spectrum_profile_starts_at_zero_and_spans_to_nyquist():
    f = torch.randn(2, 32, 5)
    profile = spectrum_profile(f, (4, 8))
    assert profile.shape == (3,) and profile[0] == 0.0


def test_analyse_pair_on_tiny_model(tiny_model):
    x = torch.randn(1, 3, 64, 128)
    res = analyse_pair(tiny_model, x, x.roll(2, dims=-1))
    cfg = tiny_model.config
    assert len(res["attention_distance"]["decoder_cross"]) == cfg.dec_depth
    assert len(res["attention_distance"]["encoder_self"]) == cfg.enc_depth
    assert len(res["fourier_high_minus_low"]) == cfg.dec_depth
    # The farthest two tokens of a 4x8 grid are sqrt(3^2 + 7^2) patches apart.
    bound = 16 * math.hypot(3, 7)
    assert all(0 < d < bound for d in res["attention_distance"]["decoder_cross"])


@pytest.mark.parametrize("kind, key", [("attention-distance", "attention_distance"),
                                       ("fourier", "fourier_high_minus_low")])
def test_cli_analyze_writes_plot_and_json_for_two_checkpoints(tmp_path, stereo_pair, kind, key):
    from PIL import Image

    left, right = stereo_pair
    Image.fromarray(left).save(tmp_path / "l.png")
    Image.fromarray(right).save(tmp_path / "r.png")
    rc = cli_main(["analyze", kind, "--left", str(tmp_path / "l.png"), "--right",
                   str(tmp_path / "r.png"), "--checkpoint", "random:tiny", "--checkpoint",
                   "random:small", "-o", str(tmp_path / "out")])
    assert rc == 0
    stem = kind.replace("-", "_")
    data = json.loads((tmp_path / "out" / f"{stem}.json").read_text())
    assert set(data) == {"random:tiny", "random:small"}
    assert all(key in v for v in data.values())
    png = (tmp_path / "out" / f"{stem}.png").read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n"


def test_cli_analyze_without_inputs_says_what_to_give(tmp_path, capsys):
    assert cli_main(["analyze", "fourier", "-o", str(tmp_path)]) == 2
    assert "--left L --right R" in capsys.readouterr().err
