import math
from types import SimpleNamespace

import pytest
import torch

from model.losses import (
    LossConfig,
    bounded_log_scale,
    consistency_loss,
    laplacian_nll,
    normalised_patch_targets,
    patchify,
    reconstruction_loss,
    token_disparity,
    uncertainty_from_confidence,
    unitt_loss,
    unpatchify,
    warp_right_to_left,
)

INF = float("inf")
GATE_SWITCH = math.atanh(0.4)  # 0.42365: L_recon where the gate flips


def _gen(seed: int = 0) -> torch.Generator:
    return torch.Generator().manual_seed(seed)


def _logit_for_log_scale(log_scale: float, a: float = 3.0, b: float = 3.0) -> float:
    q = log_scale / (2 * a) + 0.5
    return b * math.log(q / (1 - q))


# --- disparity -----------------------------------------------------------------------


def test_bounded_log_scale_values_and_bounds():
    c = torch.tensor([-1e4, -3.0, 0.0, 3.0, 1e4])
    got = bounded_log_scale(c)
    assert got[2] == 0.0
    assert got[3].item() == pytest.approx(6 * (1 / (1 + math.exp(-1)) - 0.5))
    assert got[0].item() == pytest.approx(-3.0) and got[-1].item() == pytest.approx(3.0)
    assert torch.allclose(uncertainty_from_confidence(c), torch.exp(got))
    assert bounded_log_scale(torch.tensor(2.0), a=1.0, b=2.0).item() == pytest.approx(
        2 * (1 / (1 + math.exp(-1)) - 0.5))


def test_nll_zero_error_is_mean_log_scale():
    gt = torch.rand(2, 4, 6, generator=_gen()) * 30
    conf = torch.randn(2, 4, 6, generator=_gen(1)) * 4
    valid = torch.ones_like(gt, dtype=torch.bool)
    loss = laplacian_nll(gt.clone(), conf, gt, valid)
    assert loss.item() == pytest.approx(bounded_log_scale(conf).mean().item(), abs=1e-6)


def test_nll_known_value():
    # error 2 px at scale exp(ln 2) = 2 px: 2 / 2 + ln 2
    conf = torch.full((1, 2, 2), _logit_for_log_scale(math.log(2.0)))
    gt = torch.full((1, 2, 2), 10.0)
    loss = laplacian_nll(gt + 2.0, conf, gt, torch.ones(1, 2, 2, dtype=torch.bool))
    assert loss.item() == pytest.approx(1.0 + math.log(2.0), rel=1e-5)


def test_nll_ignores_invalid_and_inf_gt():
    gt = torch.tensor([[[10.0, INF, 20.0, 30.0]]])
    valid = torch.tensor([[[True, True, True, False]]])  # inf pixel is "valid" but inf
    disp = torch.tensor([[[11.0, 5.0, 20.0, 1e5]]], requires_grad=True)
    conf = torch.zeros(1, 1, 4, requires_grad=True)
    loss = laplacian_nll(disp, conf, gt, valid)
    assert loss.item() == pytest.approx(0.5)  # errors 1 and 0 at c' = 0
    loss.backward()
    assert torch.isfinite(disp.grad).all() and torch.isfinite(conf.grad).all()
    assert disp.grad[0, 0, 1] == 0 and disp.grad[0, 0, 3] == 0 and disp.grad[0, 0, 0] != 0


def test_nll_without_valid_pixel_is_zero_with_graph():
    disp = torch.ones(1, 2, 2, requires_grad=True)
    conf = torch.zeros(1, 2, 2, requires_grad=True)
    loss = laplacian_nll(disp, conf, torch.full((1, 2, 2), INF), None)
    assert loss.item() == 0.0
    loss.backward()
    assert torch.equal(disp.grad, torch.zeros_like(disp))


# --- reconstruction ------------------------------------------------------------------


def test_patchify_layout_and_inverse():
    p = 4
    img = torch.zeros(2, 3, 2 * p, 3 * p)
    img[1, 2, p + 3, 2 * p + 1] = 1.0  # token (1, 2) -> 1*3 + 2; in-patch row 3, column 1
    patches = patchify(img, p)
    assert patches.shape == (2, 6, p * p * 3)
    assert patches[1, 5, (3 * p + 1) * 3 + 2] == 1.0 and patches.sum() == 1.0
    x = torch.randn(2, 3, 2 * p, 3 * p, generator=_gen())
    assert torch.equal(unpatchify(patchify(x, p), p, (2, 3)), x)
    with pytest.raises(ValueError):
        patchify(torch.zeros(1, 3, 5, 8), 4)


def test_normalised_targets_use_unbiased_variance():
    p = 2  # 12 values per patch, so biased vs unbiased differ by 4 %
    x = torch.randn(1, 3, 4, 6, generator=_gen()) * 2 + 1
    t = normalised_patch_targets(x, p)
    assert torch.allclose(t.mean(-1), torch.zeros(1, 6), atol=1e-5)
    assert torch.allclose(t.std(-1, unbiased=True), torch.ones(1, 6), atol=1e-4)
    flat = patchify(x, p)[0, 3]
    expected = (flat - flat.mean()) / torch.sqrt(flat.var(unbiased=True) + 1e-6)
    assert torch.allclose(t[0, 3], expected, atol=1e-6)


def test_reconstruction_loss_counts_masked_patches_only():
    p = 2
    left = torch.randn(1, 3, 4, 6, generator=_gen())
    target = normalised_patch_targets(left, p)
    mask = torch.tensor([[True, False, True, False, False, True]])
    pred = target + 0.5  # squared error 0.25 everywhere
    pred[0, 1] += 10.0  # a visible patch: must not count
    assert reconstruction_loss(pred, left, mask, p).item() == pytest.approx(0.25)
    pred2 = pred.clone()
    pred2[0, 4] = -100.0  # another visible patch
    assert reconstruction_loss(pred2, left, mask, p) == reconstruction_loss(pred, left, mask, p)
    pred2[0, 5] += 1.0  # a masked patch does count
    assert reconstruction_loss(pred2, left, mask, p) > reconstruction_loss(pred, left, mask, p)


def test_reconstruction_loss_without_mask_is_zero_with_graph():
    pred = torch.randn(1, 6, 12, requires_grad=True)
    no_mask = torch.zeros(1, 6, dtype=torch.bool)
    loss = reconstruction_loss(pred, torch.randn(1, 3, 4, 6), no_mask, 2)
    loss.backward()
    assert loss.item() == 0.0 and pred.grad is not None


# --- consistency ---------------------------------------------------------------------


def test_token_disparity_means_valid_pixels_in_patch_units():
    p = 2
    gt = torch.tensor([[[2.0, 4.0, INF, INF], [INF, 9.0, INF, 7.0]]])
    valid = torch.tensor([[[True, True, True, True], [True, False, True, True]]])
    disp, ok = token_disparity(gt, valid, p)
    assert disp.shape == (1, 1, 2)
    assert disp[0, 0, 0].item() == pytest.approx(3.0 / p)  # 9 is not valid
    assert disp[0, 0, 1].item() == pytest.approx(7.0 / p)
    assert ok.tolist() == [[[True, True]]]
    _, ok = token_disparity(torch.full((1, 2, 2), INF), None, p)
    assert not ok.any()


def _shifted_views(k: int, b: int = 2, c: int = 5, h: int = 3, w: int = 8):
    left = torch.randn(b, c, h, w, generator=_gen())
    right = torch.roll(left, shifts=-k, dims=-1)  # right[x] = left[x + k]
    return left, right


def test_warp_integer_shift_recovers_left():
    k = 2
    left, right = _shifted_views(k)
    warped, inside = warp_right_to_left(right, torch.full((2, 3, 8), float(k)))
    assert inside[..., :k].logical_not().all() and inside[..., k:].all()
    assert torch.allclose(warped[..., k:], left[..., k:])
    assert (warped[..., :k] == 0).all()


def test_warp_fractional_shift_interpolates_along_x():
    right = torch.arange(8.0).view(1, 1, 1, 8).expand(1, 2, 3, 8).contiguous()
    right[:, 1] *= 10
    warped, inside = warp_right_to_left(right, torch.full((1, 3, 8), 1.25))
    # column x samples x - 1.25: value x - 1.25 for channel 0, 10x that for channel 1
    assert inside[0, 0].tolist() == [False, False] + [True] * 6
    expected = torch.arange(8.0) - 1.25
    assert torch.allclose(warped[0, 0, 1, 2:], expected[2:])
    assert torch.allclose(warped[0, 1, 2, 2:], 10 * expected[2:])
    _, inside = warp_right_to_left(right, torch.full((1, 3, 8), -0.5))  # x + 0.5 > w - 1
    assert not inside[0, 0, 7] and inside[0, 0, 6]


def _tokens(m: torch.Tensor) -> torch.Tensor:
    b, c, h, w = m.shape
    return m.reshape(b, c, h * w).transpose(1, 2)  # (B, N, C)


def test_consistency_zero_for_right_disparity_positive_for_wrong():
    p, k, h, w = 4, 2, 3, 8
    left, right = _shifted_views(k, h=h, w=w)
    left[..., :k] = 1e3  # these tokens land outside the right view: must be excluded
    gt = torch.full((2, h * p, w * p), float(k * p))
    valid = torch.ones_like(gt, dtype=torch.bool)
    lf, rf = _tokens(left), _tokens(right)
    assert consistency_loss(lf, rf, gt, valid, None, (h, w), p).item() == pytest.approx(0, abs=1e-6)
    wrong = consistency_loss(lf, rf, gt + p, valid, None, (h, w), p)
    assert wrong.item() > 0.1


def test_consistency_excludes_masked_and_invalid_tokens():
    p, k, h, w = 4, 1, 2, 4
    left, right = _shifted_views(k, b=1, h=h, w=w)
    gt = torch.full((1, h * p, w * p), float(k * p))
    valid = torch.ones_like(gt, dtype=torch.bool)
    left[0, :, 0, 2] = 0.0  # masked token (0, 2): encoder output zeros
    mask = torch.zeros(1, h * w, dtype=torch.bool)
    mask[0, 2] = True
    left[0, :, 1, 3] = 50.0  # token (1, 3) has no valid GT
    valid[0, p:, 3 * p:] = False
    lf, rf = _tokens(left), _tokens(right)
    assert consistency_loss(lf, rf, gt, valid, mask, (h, w), p).item() == pytest.approx(0, abs=1e-6)
    assert consistency_loss(lf, rf, gt, valid, None, (h, w), p).item() > 0.1


def test_consistency_with_no_token_is_zero_with_graph():
    lf = torch.randn(1, 8, 3, requires_grad=True)
    rf = torch.randn(1, 8, 3, requires_grad=True)
    gt = torch.full((1, 4, 8), 100.0)  # everything lands outside the right view
    loss = consistency_loss(lf, rf, gt, None, None, (2, 4), 2)
    loss.backward()
    assert loss.item() == 0.0 and lf.grad is not None and rf.grad is not None


# --- total ---------------------------------------------------------------------------

P, H, W = 4, 8, 16  # grid (2, 4)


def _case(recon_value: float = 0.1, mask_tokens: tuple[int, ...] = (1, 6), seed: int = 0):
    """An out/batch pair whose reconstruction loss is exactly ``recon_value``."""
    g = _gen(seed)
    left = torch.randn(1, 3, H, W, generator=g)
    gt = torch.rand(1, H, W, generator=g) * 4 + 1
    gt[0, 0, 0] = INF
    valid = torch.isfinite(gt)
    mask = torch.zeros(1, 8, dtype=torch.bool)
    mask[0, list(mask_tokens)] = True
    recon = normalised_patch_targets(left, P) + math.sqrt(recon_value)
    feats = torch.randn(1, 8, 6, generator=g)
    out = SimpleNamespace(
        disparity=(gt.nan_to_num(posinf=0) + 0.5).requires_grad_(),
        confidence=torch.zeros(1, H, W, requires_grad=True),
        reconstruction=recon.requires_grad_(),
        mask=mask,
        left_features=(feats * ~mask[..., None]).requires_grad_(),
        right_features=torch.randn(1, 8, 6, generator=g).requires_grad_(),
        grid=(2, 4),
    )
    return out, {"left": left, "disparity": gt, "valid": valid}


def test_total_combines_terms_and_reports_parts():
    out, batch = _case(0.1)
    loss, parts = unitt_loss(out, batch, LossConfig(), patch_size=P)
    assert parts["reconstruction"] == pytest.approx(0.1, rel=1e-5)
    expected = 3 * parts["disparity"] + parts["reconstruction"] + parts["consistency"]
    assert loss.item() == pytest.approx(expected, rel=1e-6) and parts["loss"] == loss.item()
    assert parts["disparity"] == pytest.approx(0.5)  # error 0.5 px at c' = 0
    assert parts["gate"] == 0.0
    assert parts["epe"] == pytest.approx(0.5) and parts["bad1"] == 0.0 and parts["bad3"] == 0.0
    assert all(isinstance(v, float) for v in parts.values())


@pytest.mark.parametrize("recon_value,dropped", [(GATE_SWITCH - 1e-3, False),
                                                 (GATE_SWITCH + 1e-3, True)])
def test_gate_switches_at_atanh_0_4(recon_value, dropped):
    out, batch = _case(recon_value)
    loss, parts = unitt_loss(out, batch, LossConfig(), patch_size=P)
    loss.backward()
    assert parts["gate"] == (1.0 if dropped else 0.0)
    assert "disparity" in parts  # still computed and logged
    assert out.disparity.grad is not None  # kept in the graph either way (DDP)
    rest = parts["reconstruction"] + parts["consistency"]
    if dropped:
        assert loss.item() == pytest.approx(rest, rel=1e-6)
        assert (out.disparity.grad == 0).all() and (out.confidence.grad == 0).all()
    else:
        assert loss.item() == pytest.approx(3 * parts["disparity"] + rest, rel=1e-6)
        assert out.disparity.grad.abs().sum() > 0


@pytest.mark.parametrize("mask", [None, "empty"])
def test_no_masked_token_gives_disparity_only(mask):
    out, batch = _case(0.1)
    out.mask = None if mask is None else torch.zeros(1, 8, dtype=torch.bool)
    loss, parts = unitt_loss(out, batch, LossConfig(), patch_size=P)
    assert loss.item() == pytest.approx(parts["disparity"])  # unweighted
    assert "reconstruction" not in parts and "consistency" not in parts
    loss.backward()
    assert out.reconstruction.grad is not None and (out.reconstruction.grad == 0).all()


def test_no_mask_does_not_need_reconstruction_or_features():
    out, batch = _case()
    out.mask, out.reconstruction, out.left_features, out.right_features = None, None, None, None
    loss, parts = unitt_loss(out, batch, LossConfig(), patch_size=P)
    assert loss.item() == pytest.approx(parts["disparity"])


def test_switched_off_terms_are_absent():
    out, batch = _case(0.1)
    loss, parts = unitt_loss(out, batch, LossConfig(consistency=False), patch_size=P)
    assert "consistency" not in parts
    assert loss.item() == pytest.approx(3 * parts["disparity"] + parts["reconstruction"], rel=1e-6)
    loss, parts = unitt_loss(out, batch, LossConfig(disparity=False, consistency=False),
                             patch_size=P)
    assert "disparity" not in parts and "consistency" not in parts
    assert loss.item() == pytest.approx(parts["reconstruction"], rel=1e-6)
    assert "epe" in parts  # metrics of the prediction are still reported


def test_missing_outputs_raise_clear_errors():
    out, batch = _case()
    out.left_features = None
    with pytest.raises(ValueError, match="return_features=True"):
        unitt_loss(out, batch, LossConfig(), patch_size=P)
    out, batch = _case()
    out.reconstruction = None
    with pytest.raises(ValueError, match="reconstruction"):
        unitt_loss(out, batch, LossConfig(), patch_size=P)
