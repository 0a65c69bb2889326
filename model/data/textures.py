"""Photographic textures for the synthetic generator, from licence-clean images only.

The generator's procedural textures (band-limited noise, stripes, checkers) never look
quite like a photograph. `SyntheticConfig.texture_dir` mixes in crops of real images;
this module builds such a folder from images that packages ship with a licence that allows
shipping and training: CC0 / public-domain ones from scikit-image, two CC BY 2.0
photographs from scikit-learn, and nine CC BY 4.0 / CC0 photographs of scenes from
Debian's lomiri-wallpapers-16.04, credited in the folder's LICENSES.txt. So the default's
recipe can use real image statistics and still be shipped.

Kept apart from evaluation: the photographs that `evalsets.warped_photo_pairs` warps
(astronaut, coffee, chelsea, rocket, grace_hopper) and the Middlebury Motorcycle pair
are never used here (`tests/data/test_textures.py` checks it).

    apt-get install lomiri-wallpapers-16.04                 # the Debian sources
    python -m model.data.textures model/recipes/textures    # needs extra "bench"
"""

from __future__ import annotations

import argparse
import hashlib
from collections.abc import Collection
from io import BytesIO
from pathlib import Path

import numpy as np

from .evalsets import package_data_dir
from .io import atomic_write_bytes
from .synthetic import TEXTURE_TILE as TILE  # crops are the atlas tile: no resampling there

_CC_BY_2 = "CC BY 2.0 (https://creativecommons.org/licenses/by/2.0/)"
_CC_BY_4 = "CC BY 4.0 (https://creativecommons.org/licenses/by/4.0/)"
_LOMIRI = "lomiri-wallpapers-16.04 (Debian)"
_LOMIRI_SOURCE = "https://gitlab.com/ubports/development/core/lomiri-wallpapers"


def _lomiri(author: str, licence: str = _CC_BY_4) -> tuple[str, str]:
    return _LOMIRI, f"{licence}, photograph by {author}, 2018, {_LOMIRI_SOURCE}"


# Debian package -> the folder its images install to (`apt-get install` the package)
DEBIAN_FOLDERS = {_LOMIRI: Path("/usr/share/backgrounds")}

# file -> (the package that ships it, its licence as that package documents it). The files
# are cropped in this order from one random stream, so a source added at the end leaves
# every earlier crop as it was (a folder's older stages stay reproducible from its files).
TEXTURE_SOURCES: dict[str, tuple[str, str]] = {
    "brick.png": ("scikit-image", "CC0 (CC0Textures, Bricks25)"),
    "grass.png": ("scikit-image", "CC0"),
    "gravel.png": ("scikit-image", "CC0 (CC0Textures, Gravel04)"),
    "camera.png": ("scikit-image", "CC0 (photographer Lav Varshney)"),
    "coins.png": ("scikit-image", "no known copyright restrictions"),
    "cell.png": ("scikit-image", "CC0"),
    "retina.jpg": ("scikit-image", "CC0 (Wikimedia Commons)"),
    "hubble_deep_field.jpg": ("scikit-image", "public domain (NASA)"),
    "text.png": ("scikit-image", "public domain"),
    "ihc.png": ("scikit-image", "no known copyright restrictions"),
    "china.jpg": ("scikit-learn", f"{_CC_BY_2}, photograph by danielbuechele, "
                  "https://www.flickr.com/photos/danielbuechele/6061409035/"),
    "flower.jpg": ("scikit-learn", f"{_CC_BY_2}, photograph by vultilion, "
                   "https://www.flickr.com/photos/vultilion/6056698931/ (scikit-learn's "
                   "README names danielbuechele as its author)"),
    # photographs of scenes (rooms, tables, wood, rock, plants) at their own scale: the
    # closest of these sources to the real images that the benchmark warps or matches
    "Wine_by_Jakkub_Mede.jpg": _lomiri("Jakub Mede"),
    "friends_by_Aitzol_Berasategi.jpg": _lomiri("Aitzol Berasategi"),
    "Picture_0B_by_freespace.jpg": _lomiri('Trevor "Freespace"'),
    "Picture_1A_by_freespace.jpg": _lomiri('Trevor "Freespace"'),
    "life_by_Aitzol_Berasategi.jpg": _lomiri("Aitzol Berasategi"),
    "seeding_by_Clements_Engelhardt.jpg": _lomiri("Clemens Engelhardt", "CC0 1.0"),
    "aitzgorri_by_Aitzol_Berasategi.jpg": _lomiri("Aitzol Berasategi"),
    "picosdeeuropa_by_Aitzol_Berasategi.jpg": _lomiri("Aitzol Berasategi"),
    "sunset_by_Aitzol_Berasategi.jpg": _lomiri("Aitzol Berasategi"),
}

# A source whose long side is larger is first resized to this (INTER_AREA): a 3000-5000 px
# wallpaper's crops would otherwise each hold a few leaves or a patch of wall. Every earlier
# source is smaller (retina.jpg, 1411 px, the largest), so their crops are unchanged.
MAX_SOURCE_SIDE = 1600


_DRAWS_PER_CROP = 20  # draws allowed per crop asked for, in all, before an image is too small


def _crops(image: np.ndarray, count: int, rng: np.random.Generator) -> list[np.ndarray]:
    """`count` distinct TILE-sized crops: first the whole image cover-resized, then random
    windows at a random scale in [1/2, 1] of the original (never below cover): different
    texel sizes, different places. A window that repeats an earlier crop (an image of the
    tile's shape at a scale clamped to cover has only one) is drawn again."""
    import cv2

    th, tw = TILE
    h, w = image.shape[:2]
    cover = max(th / h, tw / w)
    out: list[np.ndarray] = []
    draws = 0
    while len(out) < count:
        i = len(out)
        if draws == _DRAWS_PER_CROP * count:
            raise ValueError(f"a {w}x{h} image gave only {i} distinct {tw}x{th} crops in "
                             f"{draws} draws: ask for fewer crops or use a larger image")
        draws += 1
        scale = cover if i == 0 else max(cover, float(rng.uniform(0.5, 1.0)))
        size = (max(tw, round(w * scale)), max(th, round(h * scale)))
        resized = cv2.resize(image, size, interpolation=cv2.INTER_AREA if scale < 1
                             else cv2.INTER_CUBIC)
        y0 = int(rng.integers(0, size[1] - th + 1)) if i else (size[1] - th) // 2
        x0 = int(rng.integers(0, size[0] - tw + 1)) if i else (size[0] - tw) // 2
        crop = np.ascontiguousarray(resized[y0:y0 + th, x0:x0 + tw])
        if not any(np.array_equal(crop, earlier) for earlier in out):
            out.append(crop)
    return out


def write_texture_folder(out: str | Path, source_dir: str | Path | None = None,
                         crops_per_image: int = 4, seed: int = 0,
                         hold_out: Collection[str] = (),
                         held_out_dir: str | Path | None = None) -> list[Path]:
    """Write `crops_per_image` JPEG crops of each source image into `out`, plus
    LICENSES.txt. source_dir: one folder that holds every source file (default: each from
    the data folder of the package that ships it). hold_out: source files (names as in
    TEXTURE_SOURCES) whose crops go to `held_out_dir` instead (a tuning set of images the
    training folder lacks; not written where held_out_dir is None). Every source is still
    cropped from the one stream, so each crop in either folder is the full folder's. Each
    file is written to a temporary name and renamed, so an interrupted run leaves no
    half-written file. Returns the image paths written into `out`."""
    from PIL import Image

    if crops_per_image < 1:
        raise ValueError(f"crops_per_image must be >= 1, got {crops_per_image}")
    unknown = sorted(set(hold_out) - set(TEXTURE_SOURCES))
    if unknown:
        raise ValueError(f"hold_out names {', '.join(unknown)}, not a texture source: name "
                         f"files of TEXTURE_SOURCES ({', '.join(TEXTURE_SOURCES)})")
    if len(set(hold_out)) == len(TEXTURE_SOURCES):
        raise ValueError("hold_out names every texture source: the training folder would "
                         "be empty")
    paths = _source_paths(source_dir)
    folders = {False: Path(out), True: None if held_out_dir is None else Path(held_out_dir)}
    if folders[True] is not None and folders[True].resolve() == folders[False].resolve():
        raise ValueError(f"held_out_dir is the training folder {out}: give another folder")
    for held, folder in folders.items():  # crops left from an earlier build would stay there
        stale = [] if folder is None or not folder.is_dir() else sorted(
            f.name for name in TEXTURE_SOURCES if (name in hold_out) != held
            for f in folder.glob(f"{Path(name).stem}-*.jpg"))
        if stale:
            raise ValueError(f"{folder} already holds crops of sources that "
                             f"{'are not held out' if held else 'are held out'} "
                             f"({', '.join(stale[:3])}{', ...' if len(stale) > 3 else ''}): "
                             "give a new folder or delete them")
    rng = np.random.default_rng(seed)
    written: dict[bool, list[Path]] = {False: [], True: []}
    header = ["Crops (resized) of these images: file (the package that ships it): its licence,",
              "as that package documents it.", ""]
    lines = {False: list(header), True: list(header)}
    for name, (package, licence) in TEXTURE_SOURCES.items():
        with Image.open(paths[name]) as opened:
            image = _capped(np.asarray(opened.convert("RGB")))
        crops = _crops(image, crops_per_image, rng)  # drawn even where not written
        held = name in hold_out
        folder = folders[held]
        if folder is None:
            continue
        folder.mkdir(parents=True, exist_ok=True)
        for i, crop in enumerate(crops):
            path = folder / f"{Path(name).stem}-{i}.jpg"
            encoded = BytesIO()
            Image.fromarray(crop).save(encoded, format="JPEG", quality=92)
            atomic_write_bytes(path, encoded.getvalue())
            written[held].append(path)
        lines[held].append(f"- {name} ({package}): {licence}")
    for held, folder in folders.items():
        if folder is not None and written[held]:
            atomic_write_bytes(folder / "LICENSES.txt", ("\n".join(lines[held]) + "\n").encode())
    return written[False]


def _capped(image: np.ndarray) -> np.ndarray:
    """`image`, resized so that its long side is at most MAX_SOURCE_SIDE."""
    import cv2

    h, w = image.shape[:2]
    if max(h, w) <= MAX_SOURCE_SIDE:
        return image
    scale = MAX_SOURCE_SIDE / max(h, w)
    return cv2.resize(image, (round(w * scale), round(h * scale)), interpolation=cv2.INTER_AREA)


def credits_asked(listing: str | Path) -> list[str]:
    """The entries of a LICENSES.txt (as written above) whose licence asks for credit (CC BY)."""
    entries = (line.removeprefix("- ").strip() for line in Path(listing).read_text().splitlines())
    return [entry for entry in entries if ": CC BY" in entry]


def folder_digest(folder: str | Path | None) -> str | None:
    """Content hash of a texture folder: names and bytes of every file under it, so the
    same images under another path hash alike and a grown folder does not; the path itself
    where the folder is gone (None for None)."""
    if folder is None or not Path(folder).is_dir():
        return None if folder is None else str(folder)
    digest = hashlib.sha256()
    for f in sorted(p for p in Path(folder).rglob("*") if p.is_file()):
        digest.update(f.relative_to(folder).as_posix().encode() + f.read_bytes())
    return digest.hexdigest()


def _source_paths(source_dir: str | Path | None) -> dict[str, Path]:
    """Each source file's path, or a ValueError that says what to install or where to look."""
    if source_dir is not None:
        paths = {name: Path(source_dir) / name for name in TEXTURE_SOURCES}
        where = str(source_dir)
    else:
        folders = {package: _package_folder(package) for package, _ in TEXTURE_SOURCES.values()}
        absent = sorted(package for package, folder in folders.items() if folder is None)
        if absent:
            raise ValueError(f"the texture sources ship with {' and '.join(absent)}, which "
                             f"{'is' if len(absent) == 1 else 'are'} not installed: "
                             f"{_install_hint(absent)} (or give source_dir)")
        paths = {name: folders[package] / name for name, (package, _) in TEXTURE_SOURCES.items()}
        where = "the installed packages"
    missing = [name for name, path in paths.items() if not path.is_file()]
    if missing:
        raise ValueError(f"{where} lack {', '.join(missing)}: give source_dir, a folder "
                         "that holds every source file")
    return paths


def _package_folder(package: str) -> Path | None:
    """Where `package` (a pip or a Debian one) put its images, None where it is not installed."""
    if package in DEBIAN_FOLDERS:
        folder = DEBIAN_FOLDERS[package]
        return folder if folder.is_dir() else None
    return package_data_dir(package)


def _install_hint(packages: list[str]) -> str:
    debian = [p.removesuffix(" (Debian)") for p in packages if p in DEBIAN_FOLDERS]
    hints = ["pip install -e '.[bench]'"] if len(debian) < len(packages) else []
    if debian:
        hints.append(f"apt-get install {' '.join(debian)}")
    return " and ".join(hints)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("out", help="folder to write (then: texture_dir in a recipe)")
    parser.add_argument("--source-dir", help="one folder holding every source file "
                        "(default: the data folders of the packages that ship them)")
    parser.add_argument("--crops", type=int, default=4, help="crops per image")
    parser.add_argument("--hold-out", nargs="+", default=[], metavar="FILE",
                        help="source files (as listed in LICENSES.txt) to leave out of OUT")
    parser.add_argument("--held-out-dir", help="folder for the --hold-out sources' crops "
                        "(a tuning set: bench/judge_stage.py --texture-dir)")
    args = parser.parse_args(argv)
    if args.held_out_dir and not args.hold_out:
        parser.error("--held-out-dir needs --hold-out: name the source files to hold out")
    try:
        paths = write_texture_folder(args.out, args.source_dir, args.crops,
                                     hold_out=args.hold_out, held_out_dir=args.held_out_dir)
    except ValueError as err:
        parser.error(str(err))
    print(f"wrote {len(paths)} textures to {args.out}")
    if args.held_out_dir:
        held = len(set(args.hold_out)) * args.crops
        print(f"wrote {held} held-out textures to {args.held_out_dir}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
