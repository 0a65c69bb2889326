import math

import numpy as np
import pytest
import torch

from model.metrics import METRIC_KEYS, MetricAccumulator, disparity_metrics

INF = float("inf")


def test_keys_are_fixed():
    m = disparity_metrics(np.ones((2, 2)), np.ones((2, 2)))
    assert set(m) == {"epe", "bad0.5", "bad1", "bad2", "bad3", "bad4", "bad5", "d1", "rmse",
                      "valid_pixels"}
    assert set(METRIC_KEYS) | {"valid_pixels"} == set(m)


def test_epe_rmse_known_values_and_inf_zero_gt_ignored():
    gt = np.array([[10.0, 20.0, INF, 0.0]])
    pred = np.array([[13.0, 16.0, 1e6, 1e6]])  # errors 3 and 4 on the two valid pixels
    m = disparity_metrics(pred, gt)
    assert m["valid_pixels"] == 2
    assert m["epe"] == pytest.approx(3.5)
    assert m["rmse"] == pytest.approx(math.sqrt((9 + 16) / 2))
    assert m["bad3"] == pytest.approx(50.0)  # 3 is not > 3, 4 is
    assert m["bad5"] == 0.0


def test_valid_mask_excludes_pixels():
    gt = np.array([[10.0, 10.0]])
    pred = np.array([[10.0, 99.0]])
    m = disparity_metrics(pred, gt, valid=np.array([[True, False]]))
    assert m["valid_pixels"] == 1 and m["epe"] == 0.0 and m["bad0.5"] == 0.0


def test_bad_thresholds_are_strict():
    thresholds = [0.5, 1.0, 2.0, 3.0, 4.0, 5.0]
    gt = np.full((1, 6), 10.0)
    pred = gt + np.array(thresholds)  # error exactly t on pixel i (exact in binary)
    m = disparity_metrics(pred, gt)
    for i, t in enumerate(thresholds):
        # pixels with error > t are those with index > i
        assert m[f"bad{t:g}"] == pytest.approx(100.0 * (5 - i) / 6), t


def test_d1_needs_both_conditions():
    def d1(err: float, gt: float) -> float:
        return disparity_metrics(np.array([[gt + err]]), np.array([[gt]]))["d1"]

    assert d1(4.0, 100.0) == 0.0  # > 3 px but only 4 % of GT
    assert d1(4.0, 50.0) == 100.0  # > 3 px and 8 % of GT
    assert d1(2.0, 10.0) == 0.0  # 20 % of GT but not > 3 px
    assert d1(3.0, 10.0) == 0.0  # exactly 3 px is not > 3 px


def test_empty_sets_give_nan_not_exception():
    gt = np.full((2, 3), INF)
    m = disparity_metrics(np.zeros((2, 3)), gt)
    assert m["valid_pixels"] == 0
    assert all(math.isnan(m[k]) for k in METRIC_KEYS)
    m = disparity_metrics(np.zeros((2, 3)), np.ones((2, 3)), valid=np.zeros((2, 3), bool),
                          noc=np.zeros((2, 3), bool))
    assert m["valid_pixels"] == 0 and m["valid_pixels_noc"] == 0 and math.isnan(m["epe_noc"])


def test_noc_subset():
    gt = np.array([[10.0, 10.0, 10.0, INF]])
    pred = np.array([[10.0, 12.0, 20.0, 0.0]])
    noc = np.array([[True, True, False, True]])
    m = disparity_metrics(pred, gt, noc=noc)
    assert m["valid_pixels"] == 3 and m["epe"] == pytest.approx(4.0)
    assert m["valid_pixels_noc"] == 2 and m["epe_noc"] == pytest.approx(1.0)
    assert m["bad1_noc"] == pytest.approx(50.0) and m["d1_noc"] == 0.0


def test_torch_and_batched_inputs_match_numpy():
    g = torch.Generator().manual_seed(0)
    gt = torch.rand(2, 4, 5, generator=g) * 50 + 1
    gt[0, 0, 0] = INF
    pred = gt.nan_to_num(posinf=0.0) + torch.randn(2, 4, 5, generator=g) * 3
    valid = torch.rand(2, 4, 5, generator=g) > 0.2
    mt = disparity_metrics(pred, gt, valid)
    mn = disparity_metrics(pred.numpy(), gt.numpy(), valid.numpy())
    assert mt == pytest.approx(mn)
    assert mt["valid_pixels"] == int((valid & gt.isfinite()).sum())


def test_shape_mismatch_raises():
    with pytest.raises(ValueError):
        disparity_metrics(np.zeros((2, 3)), np.zeros((3, 2)))


def test_pixel_and_image_aggregation_differ():
    acc = MetricAccumulator()
    acc.add(np.array([[20.0]]), np.array([[10.0]]))  # 1 pixel, error 10
    acc.add(np.full((1, 3), 5.0), np.full((1, 3), 5.0))  # 3 pixels, error 0
    acc.add(np.zeros((1, 2)), np.full((1, 2), INF))  # no valid pixel: NaN, skipped
    pixel, image = acc.aggregate("pixel"), acc.aggregate(weighting="image")
    assert pixel["epe"] == pytest.approx(10.0 / 4) and image["epe"] == pytest.approx(5.0)
    assert pixel["bad1"] == pytest.approx(25.0) and image["bad1"] == pytest.approx(50.0)
    assert pixel["rmse"] == pytest.approx(math.sqrt(100 / 4))
    assert image["rmse"] == pytest.approx(5.0)
    assert pixel["valid_pixels"] == image["valid_pixels"] == 4
    assert pixel["images"] == len(acc) == 3


def test_accumulator_splits_batches_and_tracks_noc():
    acc = MetricAccumulator()
    gt = np.stack([np.full((2, 2), 10.0), np.full((2, 2), 10.0)])
    pred = gt.copy()
    pred[0, 0, 0] = 14.0
    noc = np.ones_like(gt, bool)
    noc[0, 0, 0] = False
    acc.add(torch.from_numpy(pred), torch.from_numpy(gt), noc=torch.from_numpy(noc))
    agg = acc.aggregate("image")
    assert len(acc) == 2
    assert agg["epe"] == pytest.approx((1.0 + 0.0) / 2)
    assert agg["epe_noc"] == 0.0 and agg["valid_pixels_noc"] == 7


def test_aggregate_empty_and_bad_weighting():
    acc = MetricAccumulator()
    assert math.isnan(acc.aggregate("pixel")["epe"]) and acc.aggregate("image")["images"] == 0
    with pytest.raises(ValueError):
        acc.aggregate("median")  # type: ignore[arg-type]


def test_other_thresholds_replace_the_bad_keys_in_both_aggregates():
    gt = np.full((1, 4), 10.0)
    acc = MetricAccumulator(thresholds=(2, 8))
    acc.add(gt + np.array([[0.0, 3.0, 9.0, 20.0]]), gt)  # errors 0, 3, 9, 20
    acc.add(np.array([[10.0]]), np.array([[1.0]]))  # error 9
    for weighting, bad2, bad8 in (("pixel", 80.0, 60.0), ("image", 87.5, 75.0)):
        m = acc.aggregate(weighting)
        assert {"bad2", "bad8"} <= set(m) and "bad1" not in m and "bad0.5" not in m
        assert m["bad2"] == pytest.approx(bad2) and m["bad8"] == pytest.approx(bad8)
    single = disparity_metrics(gt + 9.0, gt, thresholds=(8,))
    assert single["bad8"] == 100.0 and "bad2" not in single


@pytest.mark.parametrize("thresholds", [(), (0.0,), (-1.0, 2.0), (float("nan"),)])
def test_thresholds_must_be_positive(thresholds):
    with pytest.raises(ValueError, match="positive"):
        MetricAccumulator(thresholds=thresholds)
