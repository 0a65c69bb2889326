"""The photographic texture folder: licence-clean sources, kept apart from evaluation."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from model.data.evalsets import EVAL_PHOTOS
from model.data.synthetic import SyntheticConfig, SyntheticStereo
from model.data.textures import TEXTURE_SOURCES, TILE, write_texture_folder

ROOT = Path(__file__).resolve().parents[2]


def test_sources_are_not_evaluation_images():
    assert not set(TEXTURE_SOURCES) & set(EVAL_PHOTOS)
    assert not [name for name in TEXTURE_SOURCES if "motorcycle" in name]


def _fake_sources(folder: Path) -> None:
    """Stand-ins for the scikit-image files: various sizes, grey and colour."""
    rng = np.random.default_rng(0)
    for i, name in enumerate(TEXTURE_SOURCES):
        h, w = (300 + 40 * i, 500 - 20 * i)
        shape = (h, w) if i % 2 else (h, w, 3)
        Image.fromarray(rng.integers(0, 256, shape, dtype=np.uint8)).save(folder / name)


def test_write_texture_folder_crops_every_source(tmp_path):
    source, out = tmp_path / "src", tmp_path / "out"
    source.mkdir()
    _fake_sources(source)
    written = write_texture_folder(out, source, crops_per_image=2)

    assert len(written) == 2 * len(TEXTURE_SOURCES)
    for path in written:
        with Image.open(path) as image:
            assert (image.height, image.width) == TILE and image.mode == "RGB"
    assert sorted(p.name for p in out.iterdir()) == sorted(
        [p.name for p in written] + ["LICENSES.txt"])  # no temporary files left
    licences = (out / "LICENSES.txt").read_text()
    assert all(f"{name}: {lic}" in licences for name, lic in TEXTURE_SOURCES.items())
    # the generator takes the folder as is
    gen = SyntheticStereo(SyntheticConfig(height=64, width=128, texture_dir=str(out)))
    assert gen._images == len(written)


def test_missing_source_is_named(tmp_path):
    source = tmp_path / "src"
    source.mkdir()
    _fake_sources(source)
    (source / "gravel.png").unlink()
    with pytest.raises(ValueError, match="gravel.png"):
        write_texture_folder(tmp_path / "out", source)
    assert not (tmp_path / "out").exists()


def test_shipped_folder_holds_only_listed_sources():
    folder = ROOT / "model" / "recipes" / "textures"
    stems = {Path(name).stem for name in TEXTURE_SOURCES}
    images = [p for p in folder.iterdir() if p.suffix == ".jpg"]
    assert images and all(p.stem.rsplit("-", 1)[0] in stems for p in images)
    assert (folder / "LICENSES.txt").is_file()
    recipe = json.loads((ROOT / "model" / "recipes" / "default-stage4.json").read_text())
    assert recipe["texture_dir"] == "model/recipes/textures"
