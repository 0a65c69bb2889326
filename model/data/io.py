"""Readers and writers for stereo files: images, PFM, KITTI PNG, Middlebury calib, masks.

Conventions: images are (H, W, 3) uint8 RGB; disparity is (H, W) float32 in pixels,
positive, x_right = x_left - d, with +inf where it is unknown. Every writer is atomic
(temp file in the same folder, then ``os.replace``) so a crash never leaves a
half-written file behind. Every reader raises ``ValueError`` naming the file when the
content cannot be decoded, and ``FileNotFoundError`` when the file is missing.
"""

from __future__ import annotations

import io
import os
import re
import secrets
from pathlib import Path

import cv2
import numpy as np
from PIL import Image

PathLike = str | os.PathLike[str]

DISPARITY_SUFFIXES = (".pfm", ".png", ".npy")
KITTI_SCALE = 256.0
_UINT16_MAX = 65535


# --------------------------------------------------------------------------- helpers
def _read_bytes(path: PathLike) -> bytes:
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such file")
    return path.read_bytes()


def atomic_write_bytes(path: PathLike, data: bytes) -> None:
    """Write ``data`` to ``path`` so that readers see either the old or the new file."""
    path = Path(path)
    if not path.parent.is_dir():
        raise FileNotFoundError(f"cannot write {path}: folder {path.parent} does not exist")
    tmp = path.parent / f".{path.name}.{secrets.token_hex(6)}.tmp"
    # os.open with 0o666 honours the umask, unlike tempfile's private 0o600 files.
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666)
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def _decode_cv2(data: bytes, flags: int) -> np.ndarray | None:
    if not data:
        return None
    return cv2.imdecode(np.frombuffer(data, np.uint8), flags)


def _encode_png(array: np.ndarray, path: PathLike) -> bytes:
    ok, buf = cv2.imencode(".png", array)
    if not ok:
        raise ValueError(f"{path}: could not encode a PNG of shape {array.shape}")
    return buf.tobytes()


# --------------------------------------------------------------------------- PFM
def _pfm_header(data: bytes, path: PathLike) -> tuple[int, int, int, float, int]:
    """Parse 'PF|Pf', width, height, scale; return (channels, h, w, scale, data offset)."""
    match = re.match(rb"(P[Ff])\s+(\d+)\s+(\d+)\s+([-+0-9.eE]+)\s", data)
    if match is None:
        raise ValueError(f"{path}: not a PFM file (expected a 'PF' or 'Pf' header)")
    channels = 3 if match.group(1) == b"PF" else 1
    width, height = int(match.group(2)), int(match.group(3))
    try:
        scale = float(match.group(4))
    except ValueError as err:
        raise ValueError(f"{path}: bad PFM scale {match.group(4)!r}") from err
    if scale == 0 or width == 0 or height == 0:
        raise ValueError(f"{path}: bad PFM header (width {width}, height {height}, scale {scale})")
    return channels, height, width, scale, match.end()


def read_pfm(path: PathLike) -> np.ndarray:
    """Read a PFM file: (H, W) float32 for grey 'Pf', (H, W, 3) for colour 'PF'.

    The sign of the scale gives the byte order (negative = little-endian); rows are
    stored bottom to top and returned top to bottom.
    """
    data = _read_bytes(path)
    channels, height, width, scale, offset = _pfm_header(data, path)
    count = height * width * channels
    if len(data) - offset < 4 * count:
        raise ValueError(
            f"{path}: truncated PFM ({len(data) - offset} data bytes, "
            f"{4 * count} needed for {width}x{height}x{channels})"
        )
    dtype = np.dtype("<f4" if scale < 0 else ">f4")
    values = np.frombuffer(data, dtype, count, offset).astype(np.float32)
    shape = (height, width, 3) if channels == 3 else (height, width)
    return np.ascontiguousarray(np.flipud(values.reshape(shape)))


def encode_pfm(array: np.ndarray) -> bytes:
    """PFM bytes of (H, W) or (H, W, 1) as grey 'Pf', (H, W, 3) as colour 'PF', little-endian."""
    array = np.asarray(array, dtype=np.float32)
    if array.ndim == 3 and array.shape[2] == 1:
        array = array[:, :, 0]
    if array.ndim == 2:
        magic = b"Pf"
    elif array.ndim == 3 and array.shape[2] == 3:
        magic = b"PF"
    else:
        raise ValueError(f"PFM needs (H, W) or (H, W, 3), got {array.shape}")
    height, width = array.shape[:2]
    header = magic + f"\n{width} {height}\n-1.0\n".encode("ascii")
    return header + np.ascontiguousarray(np.flipud(array)).astype("<f4").tobytes()


def write_pfm(path: PathLike, array: np.ndarray) -> None:
    """Write a PFM file atomically (see `encode_pfm`)."""
    try:
        data = encode_pfm(array)
    except ValueError as err:
        raise ValueError(f"cannot write {path}: {err}") from err
    atomic_write_bytes(path, data)


# --------------------------------------------------------------------------- KITTI PNG
def read_kitti_disparity(path: PathLike) -> np.ndarray:
    """Read a KITTI uint16 disparity PNG: (H, W) float32 px = value / 256, 0 -> +inf."""
    raw = _decode_cv2(_read_bytes(path), cv2.IMREAD_UNCHANGED)
    if raw is None:
        raise ValueError(f"{path}: cannot decode PNG (truncated or not an image)")
    if raw.dtype != np.uint16 or raw.ndim != 2:
        raise ValueError(
            f"{path}: a KITTI disparity PNG must be single-channel 16-bit, got "
            f"{raw.dtype} with shape {raw.shape}; convert it or save it as .pfm/.npy"
        )
    disparity = raw.astype(np.float32) / KITTI_SCALE
    disparity[raw == 0] = np.inf
    return disparity


def encode_kitti_disparity(disparity: np.ndarray) -> bytes:
    """KITTI uint16 PNG bytes of (H, W) disparity in px (d * 256).

    Non-finite or non-positive values become 0 (invalid); values above 255.996 px clip.
    """
    d = np.asarray(disparity, dtype=np.float64)
    if d.ndim != 2:
        raise ValueError(f"disparity must be (H, W), got {d.shape}")
    valid = np.isfinite(d) & (d > 0)
    scaled = np.rint(np.where(valid, d, 0.0) * KITTI_SCALE)
    # A tiny positive disparity must not round to 0, which KITTI reads as "invalid".
    scaled = np.where(valid, np.clip(scaled, 1, _UINT16_MAX), 0).astype(np.uint16)
    return _encode_png(scaled, "KITTI disparity")


def write_kitti_disparity(path: PathLike, disparity: np.ndarray) -> None:
    """Write a KITTI uint16 disparity PNG atomically (see `encode_kitti_disparity`)."""
    try:
        data = encode_kitti_disparity(disparity)
    except ValueError as err:
        raise ValueError(f"cannot write {path}: {err}") from err
    atomic_write_bytes(path, data)


# --------------------------------------------------------------------------- images
def _to_uint8(array: np.ndarray, path: PathLike) -> np.ndarray:
    if array.dtype == np.uint8:
        return array
    if array.dtype == np.uint16:
        return ((array.astype(np.uint32) * 255 + 32767) // 65535).astype(np.uint8)
    if np.issubdtype(array.dtype, np.floating):
        # Float images (TIFF, EXR) are taken as linear values in [0, 1].
        return (np.clip(np.nan_to_num(array), 0.0, 1.0) * 255.0 + 0.5).astype(np.uint8)
    raise ValueError(f"{path}: unsupported image sample type {array.dtype}")


def _bgr_to_rgb(array: np.ndarray, path: PathLike) -> np.ndarray:
    if array.ndim == 3 and array.shape[2] == 1:
        array = array[:, :, 0]
    if array.ndim == 2:
        return np.repeat(array[:, :, None], 3, axis=2)
    if array.ndim == 3 and array.shape[2] in (3, 4):
        return np.ascontiguousarray(array[:, :, 2::-1])  # drop alpha, BGR -> RGB
    raise ValueError(f"{path}: unsupported image layout {array.shape}")


def _decode_pil(data: bytes, path: PathLike) -> np.ndarray:
    """Fallback for formats OpenCV lacks (GIF, odd palettes); returns RGB uint8."""
    try:
        with Image.open(io.BytesIO(data)) as image:
            image.load()
            return np.asarray(image.convert("RGB"))
    except Exception as err:  # PIL raises many types for bad files
        raise ValueError(f"{path}: cannot decode image (truncated or unsupported): {err}") from err


def read_image(path: PathLike) -> np.ndarray:
    """Read any common image file as (H, W, 3) uint8 RGB.

    Grey is replicated to three channels, alpha dropped, 16-bit scaled to 8-bit.
    EXIF orientation is ignored: stereo pairs must keep their rectified pixel grid.
    """
    data = _read_bytes(path)
    decoded = _decode_cv2(data, cv2.IMREAD_UNCHANGED)
    if decoded is None:
        return _decode_pil(data, path)
    return _bgr_to_rgb(_to_uint8(decoded, path), path)


# --------------------------------------------------------------------------- masks
def read_mask(path: PathLike) -> np.ndarray:
    """Read a Middlebury/ETH3D ``mask0nocc.png``: (H, W) bool, True where value is 255.

    In these files 255 = valid and not occluded, 128 = occluded, 0 = no ground truth.
    """
    raw = _decode_cv2(_read_bytes(path), cv2.IMREAD_UNCHANGED)
    if raw is None:
        raise ValueError(f"{path}: cannot decode mask PNG (truncated or not an image)")
    if raw.ndim == 3:
        raw = raw[:, :, 0]
    if raw.dtype != np.uint8:
        raise ValueError(f"{path}: a mask must be 8-bit (255/128/0), got {raw.dtype}")
    return raw == 255


# --------------------------------------------------------------------------- calib
def _parse_calib_value(text: str) -> float | int | np.ndarray:
    text = text.strip()
    if text.startswith("["):
        if not text.endswith("]"):
            raise ValueError("matrix is missing its closing ']'")
        rows = [r.split() for r in text[1:-1].split(";")]
        if len({len(r) for r in rows}) != 1:
            raise ValueError("matrix rows have different lengths")
        return np.array([[float(v) for v in r] for r in rows], dtype=np.float64)
    if re.fullmatch(r"[-+]?\d+", text):
        return int(text)
    return float(text)


def read_middlebury_calib(path: PathLike) -> dict[str, float | int | np.ndarray]:
    """Read a Middlebury/ETH3D ``calib.txt`` of ``key=value`` lines.

    Matrices such as ``cam0=[f 0 cx; 0 f cy; 0 0 1]`` become float64 arrays (3x3 for
    cameras); integer values (width, height, ndisp, vmin, ...) become int, others float.
    Units are those of the file: pixels for focal lengths, doffs and ndisp; mm for the
    baseline in Middlebury.
    """
    text = _read_bytes(path).decode("utf-8", errors="replace")
    calib: dict[str, float | int | np.ndarray] = {}
    for number, line in enumerate(text.splitlines(), start=1):
        if not line.strip() or line.lstrip().startswith("#"):
            continue
        key, sep, value = line.partition("=")
        if not sep or not key.strip():
            raise ValueError(f"{path}:{number}: expected 'key=value', got {line!r}")
        try:
            calib[key.strip()] = _parse_calib_value(value)
        except ValueError as err:
            raise ValueError(f"{path}:{number}: bad value for {key.strip()!r}: {err}") from err
    if not calib:
        raise ValueError(f"{path}: empty calibration file (expected key=value lines)")
    return calib


def _format_calib_value(value: float | int | np.ndarray) -> str:
    if isinstance(value, np.ndarray):
        matrix = np.atleast_2d(value)
        return "[" + "; ".join(" ".join(repr(float(v)) for v in row) for row in matrix) + "]"
    if isinstance(value, (int, np.integer)) and not isinstance(value, bool):
        return str(int(value))
    return repr(float(value))


def write_middlebury_calib(path: PathLike, calib: dict[str, float | int | np.ndarray]) -> None:
    """Write ``calib`` as Middlebury ``key=value`` lines (inverse of the reader)."""
    lines = [f"{key}={_format_calib_value(value)}" for key, value in calib.items()]
    atomic_write_bytes(path, ("\n".join(lines) + "\n").encode("utf-8"))


# --------------------------------------------------------------------------- dispatch
def _suffix(path: PathLike) -> str:
    suffix = Path(path).suffix.lower()
    if suffix not in DISPARITY_SUFFIXES:
        raise ValueError(
            f"{path}: unknown disparity file type {suffix!r}; use one of "
            f"{', '.join(DISPARITY_SUFFIXES)}"
        )
    return suffix


def _read_npy(path: PathLike) -> np.ndarray:
    if not Path(path).is_file():
        raise FileNotFoundError(f"{path}: no such file")
    try:
        return np.load(path, allow_pickle=False)
    except (ValueError, OSError, EOFError) as err:
        raise ValueError(f"{path}: cannot read .npy (truncated or not numpy): {err}") from err


def read_disparity(path: PathLike) -> np.ndarray:
    """Read disparity (H, W) float32 px from .pfm, .png (KITTI uint16) or .npy.

    NaN becomes +inf so that "unknown" has one spelling.
    """
    suffix = _suffix(path)
    if suffix == ".png":
        return read_kitti_disparity(path)
    disparity = read_pfm(path) if suffix == ".pfm" else _read_npy(path)
    if disparity.ndim != 2:
        raise ValueError(f"{path}: disparity must be one channel (H, W), got {disparity.shape}")
    disparity = disparity.astype(np.float32, copy=True)
    disparity[np.isnan(disparity)] = np.inf
    return disparity


def write_disparity(path: PathLike, disparity: np.ndarray) -> None:
    """Write (H, W) disparity in px as .pfm, .png (KITTI uint16, lossy) or .npy."""
    suffix = _suffix(path)
    disparity = np.asarray(disparity, dtype=np.float32)
    if disparity.ndim != 2:
        raise ValueError(f"cannot write {path}: disparity must be (H, W), got {disparity.shape}")
    if suffix == ".pfm":
        write_pfm(path, disparity)
    elif suffix == ".png":
        write_kitti_disparity(path, disparity)
    else:
        buffer = io.BytesIO()
        np.save(buffer, disparity, allow_pickle=False)
        atomic_write_bytes(path, buffer.getvalue())
