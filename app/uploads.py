"""Read a stereo pair from a request: multipart files or a JSON body with base64 strings.

Only bytes are read here (on the event loop, with a size cap); decoding happens on an
inference thread (see app/images.py).
"""

from __future__ import annotations

import base64
import binascii
import json
import re
from dataclasses import dataclass, field
from typing import Any

from fastapi import Request
from starlette.datastructures import UploadFile

from app.errors import ServiceError
from app.settings import Settings

VIEWS = ("left", "right")
_DATA_URL = re.compile(r"^data:[\w/+.-]*;base64,", re.IGNORECASE)
_HOW = (
    "send multipart/form-data with image files `left` and `right`, or application/json "
    "with base64 strings `left` and `right`"
)
_OK_PART_TYPES = ("image/", "application/octet-stream")


@dataclass
class RawPair:
    left: bytes
    right: bytes
    fields: dict[str, Any] = field(default_factory=dict)  # options sent in the body


def body_limit(settings: Settings) -> int:
    """Two files, base64-inflated, plus room for the envelope."""
    return int(2 * settings.max_upload_bytes * 4 / 3) + 256 * 1024


async def _read_body(request: Request, limit: int) -> bytes:
    declared = request.headers.get("content-length", "")
    if declared.isdigit() and int(declared) > limit:
        raise ServiceError(
            413,
            f"the request is {int(declared) / 2**20:.1f} MB; the limit is "
            f"{limit / 2**20:.1f} MB for a pair: send smaller images",
        )
    chunks, size = [], 0
    async for chunk in request.stream():
        size += len(chunk)
        if size > limit:
            raise ServiceError(
                413,
                f"the request is over the {limit / 2**20:.1f} MB limit for a pair: "
                "send smaller images",
            )
        chunks.append(chunk)
    return b"".join(chunks)


def _missing(names: list[str]) -> ServiceError:
    views = " and ".join(f"`{n}`" for n in names)
    return ServiceError(422, f"{views} {'is' if len(names) == 1 else 'are'} missing; {_HOW}")


async def _from_multipart(request: Request, body: bytes) -> RawPair:
    async def replay() -> dict[str, Any]:
        return {"type": "http.request", "body": body, "more_body": False}

    form = await Request(request.scope, replay).form(max_files=4, max_fields=32)
    try:
        files: dict[str, bytes] = {}
        for view in VIEWS:
            part = form.get(view)
            if part is None:
                continue
            if not isinstance(part, UploadFile):
                raise ServiceError(422, f"`{view}` must be a file part, not a text field; {_HOW}")
            ctype = (part.content_type or "application/octet-stream").lower()
            if not ctype.startswith(_OK_PART_TYPES):
                raise ServiceError(
                    415,
                    f"`{view}` was sent as {ctype}; upload it as an image "
                    "(image/png, image/jpeg, ...)",
                )
            files[view] = await part.read()
        missing = [v for v in VIEWS if v not in files]
        if missing:
            raise _missing(missing)
        fields = {k: v for k, v in form.multi_items() if k not in VIEWS and isinstance(v, str)}
        return RawPair(files["left"], files["right"], fields)
    finally:
        await form.close()


def _b64(value: Any, view: str) -> bytes:
    if not isinstance(value, str):
        raise ServiceError(422, f"`{view}` must be a base64 string, got {type(value).__name__}")
    text = _DATA_URL.sub("", value.strip())
    text = re.sub(r"\s+", "", text)
    try:
        return base64.b64decode(text, validate=True)
    except (binascii.Error, ValueError):
        raise ServiceError(
            400,
            f"`{view}` is not valid base64; encode the image file bytes with "
            "standard base64 (a data: URL prefix is fine)",
        ) from None


def _from_json(body: bytes) -> RawPair:
    try:
        data = json.loads(body)
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ServiceError(400, f"the body is not valid JSON ({exc}); {_HOW}") from None
    if not isinstance(data, dict):
        raise ServiceError(422, f"the JSON body must be an object; {_HOW}")
    missing = [v for v in VIEWS if data.get(v) is None]
    if missing:
        raise _missing(missing)
    fields = {k: v for k, v in data.items() if k not in VIEWS}
    return RawPair(_b64(data["left"], "left"), _b64(data["right"], "right"), fields)


async def read_pair(request: Request, settings: Settings) -> RawPair:
    ctype = request.headers.get("content-type", "").split(";")[0].strip().lower()
    if ctype not in ("multipart/form-data", "application/json"):
        raise ServiceError(415, f"unsupported content type {ctype or '(none)'!r}; {_HOW}")
    body = await _read_body(request, body_limit(settings))
    if ctype == "application/json":
        return _from_json(body)
    return await _from_multipart(request, body)


def pair_request_body(options_schema: dict[str, Any]) -> dict[str, Any]:
    """OpenAPI `requestBody` for a route that reads the pair itself (both content types)."""
    opts = options_schema.get("properties", {})
    image = {"type": "string", "format": "binary", "description": "An image file (PNG, JPEG, ...)."}
    b64 = {"type": "string", "description": "base64 of the image file (data: URL allowed)."}
    return {
        "required": True,
        "content": {
            "multipart/form-data": {
                "schema": {
                    "type": "object",
                    "required": list(VIEWS),
                    "properties": {"left": image, "right": image, **opts},
                }
            },
            "application/json": {
                "schema": {
                    "type": "object",
                    "required": list(VIEWS),
                    "additionalProperties": False,
                    "properties": {"left": b64, "right": b64, **opts},
                }
            },
        },
    }
