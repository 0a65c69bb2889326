"""Photographic textures for the synthetic generator, from licence-clean images only.

The generator's procedural textures (band-limited noise, stripes, checkers) never look
quite like a photograph. `SyntheticConfig.texture_dir` mixes in crops of real images;
this module builds such a folder from the CC0 / public-domain images that scikit-image
ships, so the default's recipe can use real image statistics and still be shipped.

Kept apart from evaluation: the photographs that `evalsets.warped_photo_pairs` warps
(astronaut, coffee, chelsea, rocket, grace_hopper) and the Middlebury Motorcycle pair
are never used here (`tests/data/test_textures.py` checks it).

    python -m model.data.textures model/recipes/textures    # needs scikit-image (extra "bench")
"""

from __future__ import annotations

import argparse
import os
import tempfile
from pathlib import Path

import numpy as np

from .evalsets import skimage_data_dir
from .synthetic import TEXTURE_TILE as TILE  # crops are the atlas tile: no resampling there

# scikit-image file -> licence, as its data module documents each one.
TEXTURE_SOURCES: dict[str, str] = {
    "brick.png": "CC0 (CC0Textures, Bricks25)",
    "grass.png": "CC0",
    "gravel.png": "CC0 (CC0Textures, Gravel04)",
    "camera.png": "CC0 (photographer Lav Varshney)",
    "coins.png": "no known copyright restrictions",
    "cell.png": "CC0",
    "retina.jpg": "CC0 (Wikimedia Commons)",
    "hubble_deep_field.jpg": "public domain (NASA)",
    "text.png": "public domain",
    "ihc.png": "no known copyright restrictions",
}


def _crops(image: np.ndarray, count: int, rng: np.random.Generator) -> list[np.ndarray]:
    """`count` TILE-sized crops: first the whole image cover-resized, then random windows
    at a random scale in [1/2, 1] of the original (never below cover): different texel
    sizes, different places."""
    import cv2

    th, tw = TILE
    h, w = image.shape[:2]
    cover = max(th / h, tw / w)
    out = []
    for i in range(count):
        scale = cover if i == 0 else max(cover, float(rng.uniform(0.5, 1.0)))
        size = (max(tw, round(w * scale)), max(th, round(h * scale)))
        resized = cv2.resize(image, size, interpolation=cv2.INTER_AREA if scale < 1
                             else cv2.INTER_CUBIC)
        y0 = int(rng.integers(0, size[1] - th + 1)) if i else (size[1] - th) // 2
        x0 = int(rng.integers(0, size[0] - tw + 1)) if i else (size[0] - tw) // 2
        out.append(np.ascontiguousarray(resized[y0:y0 + th, x0:x0 + tw]))
    return out


def write_texture_folder(out: str | Path, source_dir: str | Path | None = None,
                         crops_per_image: int = 4, seed: int = 0) -> list[Path]:
    """Write `crops_per_image` JPEG crops of each source image into `out`, plus
    LICENSES.txt. Each file is written to a temporary name and renamed, so an interrupted
    run leaves no half-written file. Returns the image paths written."""
    from PIL import Image

    if crops_per_image < 1:
        raise ValueError(f"crops_per_image must be >= 1, got {crops_per_image}")
    source = Path(source_dir) if source_dir is not None else skimage_data_dir()
    if source is None:
        raise ValueError("the texture sources ship with scikit-image: "
                         "pip install -e '.[bench]' (or give source_dir)")
    missing = [name for name in TEXTURE_SOURCES if not (source / name).is_file()]
    if missing:
        raise ValueError(f"{source} lacks {', '.join(missing)}: point source_dir at "
                         "scikit-image's data folder")
    folder = Path(out)
    folder.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(seed)
    written, lines = [], ["Crops of these images (licence as scikit-image documents it):", ""]
    for name, licence in TEXTURE_SOURCES.items():
        with Image.open(source / name) as opened:
            image = np.asarray(opened.convert("RGB"))
        for i, crop in enumerate(_crops(image, crops_per_image, rng)):
            path = folder / f"{Path(name).stem}-{i}.jpg"
            _atomic(path, lambda tmp, crop=crop: Image.fromarray(crop).save(
                tmp, format="JPEG", quality=92))
            written.append(path)
        lines.append(f"- {name}: {licence}")
    _atomic(folder / "LICENSES.txt", lambda tmp: Path(tmp).write_text("\n".join(lines) + "\n"))
    return written


def _atomic(path: Path, write) -> None:
    """Call write(tmp_path) on a temporary file beside `path`, then rename it to `path`."""
    fd, tmp = tempfile.mkstemp(suffix=path.suffix, dir=path.parent)
    os.close(fd)
    os.chmod(tmp, 0o644)
    try:
        write(tmp)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("out", help="folder to write (then: texture_dir in a recipe)")
    parser.add_argument("--source-dir", help="default: scikit-image's data folder")
    parser.add_argument("--crops", type=int, default=4, help="crops per image")
    args = parser.parse_args(argv)
    paths = write_texture_folder(args.out, args.source_dir, args.crops)
    print(f"wrote {len(paths)} textures to {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
