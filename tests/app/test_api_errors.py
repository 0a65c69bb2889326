"""Bad input: each gets its status from design.md and a JSON detail saying what to fix."""

from __future__ import annotations

import io
import struct
import zlib

import numpy as np
import pytest
from apphelpers import b64, files, make_pair, make_settings, png, wait_ready
from fastapi.testclient import TestClient
from PIL import Image

from app.main import create_app


def _png_declaring(width: int, height: int) -> bytes:
    """A small valid PNG whose header says width x height."""
    data = bytearray(png(np.zeros((4, 4), np.uint8)))
    data[16:24] = struct.pack(">II", width, height)  # IHDR payload starts at byte 16
    data[29:33] = struct.pack(">I", zlib.crc32(bytes(data[12:29])))
    return bytes(data)


def _assert_error(r, status: int, *words: str) -> None:
    assert r.status_code == status, r.text
    assert r.headers["content-type"].startswith("application/json")
    detail = r.json()["detail"]
    assert isinstance(detail, str) and len(detail) > 15
    for word in words:
        assert word.lower() in detail.lower(), detail


@pytest.fixture(autouse=True)
def _nothing_left_behind(api):
    yield
    queue = api.app.state.service.queue
    assert (queue.waiting, queue.running) == (0, 0)
    assert api.get("/readyz").status_code == 200


@pytest.fixture(scope="module", autouse=True)
def _still_serves_after_all(api, pair_png):
    """After all the bad requests the server still answers a good one."""
    yield
    assert api.post("/disparity", files=files(*pair_png)).status_code == 200


def test_not_an_image(api, pair_png):
    _assert_error(
        api.post("/disparity", files=files(b"hello, I am text" * 10, pair_png[1])),
        400,
        "left",
        "not an image",
    )


def test_truncated_png(api, pair_png):
    left = pair_png[0][: len(pair_png[0]) // 2]
    _assert_error(api.post("/disparity", files=files(left, pair_png[1])), 400, "left", "truncated")


def test_empty_file(api, pair_png):
    _assert_error(api.post("/disparity", files=files(pair_png[0], b"")), 400, "right", "empty")


@pytest.mark.parametrize("route", ["/disparity", "/uncertainty", "/reconstruct"])
def test_one_view_missing(api, pair_png, route):
    r = api.post(route, files={"left": ("l.png", pair_png[0], "image/png")})
    _assert_error(r, 422, "`right`", "missing")


def test_both_views_missing_json(api):
    _assert_error(api.post("/disparity", json={"seed": 1}), 422, "`left` and `right`")


def test_views_of_different_sizes(api, pair_png):
    other = png(make_pair(64, 96)[0])
    _assert_error(api.post("/disparity", files=files(pair_png[0], other)), 422, "128x64", "96x64")


def test_too_many_bytes(tmp_path, pair_png):
    app = create_app(make_settings(tmp_path, max_upload_mb=0.01))
    big = png(np.random.default_rng(0).integers(0, 256, (128, 256, 3), dtype=np.uint8))
    with TestClient(app) as client:
        wait_ready(client)
        _assert_error(client.post("/disparity", files=files(big, big)), 413, "limit")
        r = client.post("/disparity", files=files(big, big), headers={"content-length": "99999999"})
        assert r.status_code in (400, 413)


def test_too_many_pixels(tmp_path):
    app = create_app(make_settings(tmp_path, max_pixels=4000))
    left, right = make_pair()  # 8192 pixels
    with TestClient(app) as client:
        wait_ready(client)
        _assert_error(
            client.post("/disparity", files=files(png(left), png(right))),
            413,
            "pixels",
            "UNITT_MAX_PIXELS",
        )


def test_pixel_bomb_header(api):
    """A tiny file declaring a huge image is refused from its header, before decoding."""
    bomb = _png_declaring(40000, 40000)
    _assert_error(api.post("/disparity", files=files(bomb, bomb)), 413, "pixels")


@pytest.mark.parametrize(
    "query",
    [
        "mask_ratio=0.95",
        "mask_ratio=-0.1",
        "mask_ratio=abc",
        "tile_overlap=0.91",
        "tile_overlap=-1",
        "seed=-3",
        "max_side=8",
        "refine=maybe",
    ],
)
def test_out_of_range_query_options(api, pair_png, query):
    name = query.split("=")[0]
    _assert_error(api.post(f"/disparity?{query}", files=files(*pair_png)), 422, name)


@pytest.mark.parametrize(
    "field, value",
    [("mask_ratio", 2), ("tile_overlap", 0.99), ("seed", "x"), ("refine", "sometimes")],
)
def test_out_of_range_body_options(api, pair_png, field, value):
    left, right = pair_png
    r = api.post("/disparity", json={"left": b64(left), "right": b64(right), field: value})
    _assert_error(r, 422, field)


def test_out_of_range_mask_ratio_reconstruct(api, pair_png):
    _assert_error(
        api.post("/reconstruct?mask_ratio=1.5", files=files(*pair_png)), 422, "mask_ratio"
    )
    _assert_error(
        api.post("/reconstruct", files=files(*pair_png), data={"mask_ratio": "1"}),
        422,
        "mask_ratio",
    )


def test_unknown_body_field(api, pair_png):
    r = api.post("/disparity", json={"left": b64(pair_png[0]), "right": b64(pair_png[1]), "foo": 1})
    _assert_error(r, 422, "foo", "not a known field")


@pytest.mark.parametrize("ctype", ["text/plain", "application/xml", "image/png"])
def test_wrong_request_content_type(api, pair_png, ctype):
    r = api.post("/disparity", content=pair_png[0], headers={"content-type": ctype})
    _assert_error(r, 415, "multipart/form-data", "application/json")


def test_no_content_type(api):
    _assert_error(api.post("/disparity"), 415, "content type")


def test_wrong_part_content_type(api, pair_png):
    _assert_error(
        api.post("/disparity", files=files(*pair_png, ctype="text/plain")), 415, "text/plain"
    )


def test_unsupported_image_format(api):
    buf = io.BytesIO()
    Image.fromarray(make_pair()[0]).save(buf, format="GIF")
    _assert_error(
        api.post("/disparity", files=files(buf.getvalue(), buf.getvalue(), "image/gif")), 415, "GIF"
    )


def test_text_field_instead_of_file(api, pair_png):
    r = api.post(
        "/disparity",
        files={"right": ("r.png", pair_png[1], "image/png")},
        data={"left": "not a file"},
    )
    _assert_error(r, 422, "file part")


@pytest.mark.parametrize("body", [b"{not json", b"\xff\xfe", b"[1, 2]", b'"x"'])
def test_malformed_json_body(api, body):
    r = api.post("/disparity", content=body, headers={"content-type": "application/json"})
    assert r.status_code in (400, 422), r.text
    assert "json" in r.json()["detail"].lower()


@pytest.mark.parametrize("value", ["%%%not-base64%%%", "abc", 42, ["x"]])
def test_malformed_base64(api, pair_png, value):
    r = api.post("/disparity", json={"left": value, "right": b64(pair_png[1])})
    assert r.status_code in (400, 422), r.text
    assert "left" in r.json()["detail"] and "base64" in r.json()["detail"]


def test_valid_base64_of_garbage(api, pair_png):
    r = api.post("/disparity", json={"left": b64(b"garbage" * 20), "right": b64(pair_png[1])})
    _assert_error(r, 400, "left", "not an image")


def test_malformed_multipart(api):
    r = api.post(
        "/disparity",
        content=b"--xx\r\nnonsense",
        headers={"content-type": "multipart/form-data; boundary=xx"},
    )
    assert r.status_code in (400, 422), r.text
    assert r.json()["detail"]


def test_image_smaller_than_a_patch(api):
    tiny = png(np.zeros((8, 8, 3), np.uint8))
    _assert_error(api.post("/disparity", files=files(tiny, tiny)), 422, "patch")


def test_unknown_route_and_method(api):
    _assert_error(api.get("/nope"), 404, "/docs")
    _assert_error(api.get("/disparity"), 405, "not allowed")
