"""The inference routes through httpx (TestClient) with the tiny random model."""

from __future__ import annotations

import base64
import io

import numpy as np
import pytest
from apphelpers import b64, files, make_pair, npy, png
from PIL import Image

from model.data.io import read_pfm


def test_disparity_multipart(api, pair_png):
    r = api.post("/disparity", files=files(*pair_png))
    assert r.status_code == 200, r.text
    body = r.json()
    assert (body["width"], body["height"]) == (128, 64)
    assert body["model"] == "random:tiny"
    d = npy(body["disparity"])
    assert d.shape == (64, 128) and d.dtype == np.float32
    assert body["disparity"] == {**body["disparity"], "dtype": "float32", "shape": [64, 128]}
    assert np.isfinite(d).all()
    assert body["stats"]["min"] == pytest.approx(float(d.min()))
    assert body["stats"]["mean"] == pytest.approx(float(d.mean()), rel=1e-5)
    preview = Image.open(io.BytesIO(base64.b64decode(body["preview_png_base64"])))
    assert preview.size == (128, 64)
    assert body["elapsed_ms"] > 0


def test_disparity_matches_predictor(api, pair_png):
    """The route returns what Predictor.predict gives for the same pair and options."""
    service = api.app.state.service
    left, right = make_pair()
    expected = service.active.predictor.predict(left, right, mask_ratio=0.3, seed=5).disparity
    r = api.post("/disparity?mask_ratio=0.3&seed=5", files=files(*pair_png))
    np.testing.assert_allclose(npy(r.json()["disparity"]), expected, rtol=1e-5, atol=1e-5)


def test_disparity_json_base64(api, pair_png):
    left, right = pair_png
    r = api.post(
        "/disparity",
        json={
            "left": b64(left),
            "right": "data:image/png;base64," + b64(right),
            "tile_overlap": 0.5,
            "max_side": 64,
        },
    )
    assert r.status_code == 200, r.text
    assert npy(r.json()["disparity"]).shape == (64, 128)


def test_options_as_form_fields(api, pair_png):
    r = api.post("/disparity", files=files(*pair_png), data={"mask_ratio": "0.5", "seed": "3"})
    assert r.status_code == 200, r.text


def test_refine_option(api, pair_png):
    """refine=true (query, form field or JSON) answers with the refined disparity."""
    predictor = api.app.state.service.active.predictor
    left, right = make_pair()
    plain = predictor.predict(left, right).disparity
    expected = predictor.predict(left, right, refine=True).disparity
    assert not np.allclose(plain, expected)  # the pair is textured: refinement changes it
    answers = [
        api.post("/disparity?refine=true", files=files(*pair_png)),
        api.post("/disparity", files=files(*pair_png), data={"refine": "true"}),
        api.post("/disparity", json={"left": b64(pair_png[0]), "right": b64(pair_png[1]),
                                     "refine": True}),
    ]
    for r in answers:
        assert r.status_code == 200, r.text
        np.testing.assert_allclose(npy(r.json()["disparity"]), expected, rtol=1e-5, atol=1e-5)
    r = api.post("/disparity?refine=false", files=files(*pair_png))
    np.testing.assert_allclose(npy(r.json()["disparity"]), plain, rtol=1e-5, atol=1e-5)


def test_disparity_png16(api, pair_png):
    r = api.post("/disparity?format=png16", files=files(*pair_png))
    assert r.status_code == 200
    assert r.headers["content-type"] == "image/png"
    assert "disparity.png" in r.headers["content-disposition"]
    coded = np.asarray(Image.open(io.BytesIO(r.content)))
    assert coded.dtype == np.uint16 and coded.shape == (64, 128)


def test_disparity_pfm_matches_json(api, pair_png, tmp_path):
    pfm = api.post("/disparity?format=pfm", files=files(*pair_png))
    assert pfm.status_code == 200
    (tmp_path / "d.pfm").write_bytes(pfm.content)
    from_json = npy(api.post("/disparity", files=files(*pair_png)).json()["disparity"])
    np.testing.assert_allclose(read_pfm(tmp_path / "d.pfm"), from_json, rtol=1e-6)


def test_uncertainty(api, pair_png):
    r = api.post("/uncertainty", files=files(*pair_png))
    assert r.status_code == 200, r.text
    u = npy(r.json()["uncertainty"])
    assert u.shape == (64, 128) and (u > 0).all()
    assert "disparity" not in r.json()


def test_reconstruct(api, pair_png):
    r = api.post("/reconstruct?mask_ratio=0.5&seed=1", files=files(*pair_png))
    assert r.status_code == 200, r.text
    body = r.json()
    mask = npy(body["token_mask"])
    assert mask.dtype == bool and mask.shape == (4, 8)
    assert body["masked_patches"] == int(mask.sum()) == 16
    assert body["mse"] is not None and body["mse"] >= 0
    assert (body["mask_ratio"], body["seed"]) == (0.5, 1)
    for key in ("masked_left_png_base64", "reconstruction_png_base64"):
        img = Image.open(io.BytesIO(base64.b64decode(body[key])))
        assert img.size == (128, 64)


def test_reconstruct_default_ratio_and_nothing_masked(api, pair_png):
    assert api.post("/reconstruct", files=files(*pair_png)).json()["mask_ratio"] == 0.5
    body = api.post("/reconstruct?mask_ratio=0", files=files(*pair_png)).json()
    assert body["masked_patches"] == 0 and body["mse"] is None


def test_seed_changes_the_mask(api, pair_png):
    masks = [
        npy(api.post(f"/reconstruct?seed={s}", files=files(*pair_png)).json()["token_mask"])
        for s in (0, 0, 1)
    ]
    assert (masks[0] == masks[1]).all() and not (masks[0] == masks[2]).all()


def test_grey_and_rgba_inputs(api):
    left, right = make_pair()
    grey = png(left[:, :, 0]), png(right[:, :, 0])
    rgba = (
        png(np.dstack([left, np.full(left.shape[:2], 255, np.uint8)])),
        png(np.dstack([right, np.full(right.shape[:2], 255, np.uint8)])),
    )
    for pair in (grey, rgba):
        assert api.post("/disparity", files=files(*pair)).status_code == 200


def test_jpeg_input(api):
    left, right = make_pair()

    def jpeg(a):
        buf = io.BytesIO()
        Image.fromarray(a).save(buf, format="JPEG")
        return buf.getvalue()

    r = api.post("/disparity", files=files(jpeg(left), jpeg(right), "image/jpeg"))
    assert r.status_code == 200
