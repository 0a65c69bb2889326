"""The photographic texture folder: licence-clean sources, kept apart from evaluation."""

from __future__ import annotations

import json
import re
from pathlib import Path

import cv2
import numpy as np
import pytest
from PIL import Image

from model.data import textures
from model.data.evalsets import EVAL_PHOTOS
from model.data.synthetic import SyntheticConfig, SyntheticStereo
from model.data.textures import TEXTURE_SOURCES, TILE, write_texture_folder

ROOT = Path(__file__).resolve().parents[2]


def test_sources_are_not_evaluation_images():
    assert not set(TEXTURE_SOURCES) & set(EVAL_PHOTOS)
    assert not [name for name in TEXTURE_SOURCES if "motorcycle" in name]


def _fake_sources(folder: Path) -> None:
    """Stand-ins for the packages' files: various sizes, grey and colour."""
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
    assert all(f"{name} ({package}): {lic}" in licences
               for name, (package, lic) in TEXTURE_SOURCES.items())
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


DEBIAN = "lomiri-wallpapers-16.04 (Debian)"


def test_missing_package_is_named(tmp_path, monkeypatch):
    monkeypatch.setattr(textures, "package_data_dir",
                        lambda package: None if package == "scikit-learn" else tmp_path)
    monkeypatch.setattr(textures, "DEBIAN_FOLDERS", {DEBIAN: tmp_path})
    with pytest.raises(ValueError, match=r"scikit-learn, which is not installed: pip install "
                       r"-e '\.\[bench\]' \(or give source_dir\)"):
        write_texture_folder(tmp_path / "out")
    assert not (tmp_path / "out").exists()


def test_missing_debian_package_says_what_to_apt_get(tmp_path, monkeypatch):
    monkeypatch.setattr(textures, "package_data_dir", lambda package: tmp_path)
    monkeypatch.setattr(textures, "DEBIAN_FOLDERS", {DEBIAN: tmp_path / "not-installed"})
    with pytest.raises(ValueError, match=r"16.04 \(Debian\), which is not installed: apt-get "
                       r"install lomiri-wallpapers-16.04 \(or give"):
        write_texture_folder(tmp_path / "out")
    monkeypatch.setattr(textures, "package_data_dir", lambda package: None)
    with pytest.raises(ValueError, match=r"are not installed: pip install .* and apt-get "):
        write_texture_folder(tmp_path / "out")
    assert not (tmp_path / "out").exists()


def test_each_source_is_read_from_its_package(tmp_path, monkeypatch):
    folders = {"scikit-image": tmp_path / "skimage", "scikit-learn": tmp_path / "sklearn",
               DEBIAN: tmp_path / "backgrounds"}
    assert set(folders) == {package for package, _ in TEXTURE_SOURCES.values()}
    for folder in folders.values():
        folder.mkdir()
    _fake_sources(tmp_path)
    for name, (package, _) in TEXTURE_SOURCES.items():
        (tmp_path / name).rename(folders[package] / name)
    monkeypatch.setattr(textures, "package_data_dir", folders.get)
    monkeypatch.setattr(textures, "DEBIAN_FOLDERS", {DEBIAN: folders[DEBIAN]})
    written = write_texture_folder(tmp_path / "out", crops_per_image=1)
    assert [p.stem for p in written] == [f"{Path(n).stem}-0" for n in TEXTURE_SOURCES]


def test_a_large_source_is_resized_before_it_is_cropped(tmp_path, monkeypatch):
    """A 4000 px photograph gives the crops of its copy resized to MAX_SOURCE_SIDE, and a
    source at or under that size is cropped as it is."""
    rng = np.random.default_rng(3)
    coarse = rng.integers(0, 256, (20, 30, 3), dtype=np.uint8)  # smooth: JPEG keeps it
    small = cv2.resize(coarse, (600, 400), interpolation=cv2.INTER_CUBIC)
    assert textures._capped(small) is small
    big = cv2.resize(small, (4000, 2667), interpolation=cv2.INTER_CUBIC)
    capped = textures._capped(big)
    assert capped.shape == (1067, textures.MAX_SOURCE_SIDE, 3)
    source = tmp_path / "src"
    source.mkdir()
    Image.fromarray(big).save(source / "big.png")
    monkeypatch.setattr(textures, "TEXTURE_SOURCES", {"big.png": ("somewhere", "CC0")})
    written = write_texture_folder(tmp_path / "out", source, crops_per_image=3)
    expected = textures._crops(capped, 3, np.random.default_rng(0))
    for path, crop in zip(written, expected, strict=True):
        with Image.open(path) as image:  # JPEG: close to the crop, not equal
            assert np.abs(np.asarray(image, dtype=np.float32) - crop).mean() < 3
    # and not the crops of the full-size image (a window a fraction the size)
    unscaled = textures._crops(big, 3, np.random.default_rng(0))
    with Image.open(written[1]) as image:
        assert np.abs(np.asarray(image, dtype=np.float32) - unscaled[1]).mean() > 10


def test_sources_added_at_the_end_leave_earlier_crops_unchanged(tmp_path, monkeypatch):
    source = tmp_path / "src"
    source.mkdir()
    _fake_sources(source)
    full = write_texture_folder(tmp_path / "full", source, crops_per_image=2)
    monkeypatch.setattr(textures, "TEXTURE_SOURCES", dict(list(TEXTURE_SOURCES.items())[:-2]))
    fewer = write_texture_folder(tmp_path / "fewer", source, crops_per_image=2)
    assert len(fewer) == len(full) - 4
    assert all(p.read_bytes() == (tmp_path / "full" / p.name).read_bytes() for p in fewer)


def test_crops_of_an_image_are_distinct():
    # 1.25x the tile's shape: a random scale below 0.8 clamps to cover, and that window is
    # the first crop again (scikit-learn's flower.jpg, 1.67x, gave one before the redraw)
    image = np.random.default_rng(1).integers(0, 256, (320, 480, 3), dtype=np.uint8)
    crops = textures._crops(image, 4, np.random.default_rng(0))
    assert len(crops) == 4 and all(c.shape == (*TILE, 3) for c in crops)
    assert not any(np.array_equal(crops[i], crops[j]) for i in range(4) for j in range(i))


def test_an_image_with_too_few_distinct_crops_is_named():
    image = np.zeros((*TILE, 3), dtype=np.uint8)  # the tile itself: one crop only
    with pytest.raises(ValueError, match=r"384x256 image gave only 1 distinct .* fewer crops"):
        textures._crops(image, 2, np.random.default_rng(0))


def test_attribution_licences_name_their_author_and_source():
    for name, (_, licence) in TEXTURE_SOURCES.items():
        if licence.startswith("CC BY"):
            assert "creativecommons.org/licenses/by/" in licence, name
            assert re.search(r"photograph by [^,]+, .*https://(?!creativecommons)", licence), name


def test_shipped_folder_holds_only_listed_sources():
    folder = ROOT / "model" / "recipes" / "textures"
    stems = {Path(name).stem for name in TEXTURE_SOURCES}
    images = [p for p in folder.iterdir() if p.suffix == ".jpg"]
    assert images and {p.stem.rsplit("-", 1)[0] for p in images} == stems
    assert len({p.read_bytes() for p in images}) == len(images)  # no crop twice
    assert (folder / "LICENSES.txt").is_file()
    recipe = json.loads((ROOT / "model" / "recipes" / "default-stage4.json").read_text())
    assert recipe["texture_dir"] == "model/recipes/textures"


def test_held_out_sources_keep_their_crops_and_leave_the_training_folder(tmp_path):
    """Holding sources out moves their crops, byte for byte the full folder's, into the
    held-out folder, each with a LICENSES.txt of its own sources; the rest stay as they were."""
    source = tmp_path / "src"
    source.mkdir()
    _fake_sources(source)
    full = write_texture_folder(tmp_path / "full", source, crops_per_image=2)
    names = list(TEXTURE_SOURCES)
    held = [names[2], names[-3]]  # one early: later sources' crops must not shift
    train = write_texture_folder(tmp_path / "train", source, crops_per_image=2,
                                 hold_out=held, held_out_dir=tmp_path / "held")
    held_stems = {Path(name).stem for name in held}
    assert [p.name for p in train] == [p.name for p in full
                                       if p.stem.rsplit("-", 1)[0] not in held_stems]
    held_files = sorted((tmp_path / "held").glob("*.jpg"))
    assert len(held_files) == 4 and {p.stem.rsplit("-", 1)[0] for p in held_files} == held_stems
    for path in [*train, *held_files]:
        assert path.read_bytes() == (tmp_path / "full" / path.name).read_bytes()
    train_licences = (tmp_path / "train" / "LICENSES.txt").read_text()
    held_licences = (tmp_path / "held" / "LICENSES.txt").read_text()
    for name in names:
        assert (f"- {name} (" in held_licences) == (name in held)
        assert (f"- {name} (" in train_licences) == (name not in held)
    # without a held-out folder the held-out crops are not written anywhere
    only = write_texture_folder(tmp_path / "only", source, crops_per_image=2, hold_out=held)
    assert [p.name for p in only] == [p.name for p in train]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["full", "held", "only", "src", "train"]


@pytest.mark.parametrize(("kwargs", "message"), [
    ({"hold_out": ["nope.png"]}, r"hold_out names nope.png, not a texture source: name files "
                                 r"of TEXTURE_SOURCES \(brick.png, "),
    ({"hold_out": list(TEXTURE_SOURCES)}, "names every texture source: the training folder "
                                          "would be empty"),
    ({"hold_out": ["brick.png"], "held_out_dir": "SAME"}, "held_out_dir is the training "
                                                          "folder .*: give another folder"),
])
def test_bad_hold_out_is_named_before_anything_is_written(tmp_path, kwargs, message):
    source = tmp_path / "src"
    source.mkdir()
    _fake_sources(source)
    out = tmp_path / "out"
    if kwargs.get("held_out_dir") == "SAME":
        kwargs = {**kwargs, "held_out_dir": out}
    with pytest.raises(ValueError, match=message):
        write_texture_folder(out, source, **kwargs)
    assert not out.exists()


def test_cli_holds_out_sources_and_names_bad_arguments(tmp_path, capsys):
    source = tmp_path / "src"
    source.mkdir()
    _fake_sources(source)
    held = list(TEXTURE_SOURCES)[-1]
    code = textures.main([str(tmp_path / "train"), "--source-dir", str(source), "--crops", "1",
                          "--hold-out", held, "--held-out-dir", str(tmp_path / "held")])
    assert code == 0
    printed = capsys.readouterr().out
    assert f"wrote {len(TEXTURE_SOURCES) - 1} textures to" in printed
    assert "wrote 1 held-out textures to" in printed
    assert [p.stem for p in (tmp_path / "held").glob("*.jpg")] == [f"{Path(held).stem}-0"]
    with pytest.raises(SystemExit) as exit_:
        textures.main([str(tmp_path / "x"), "--held-out-dir", str(tmp_path / "y")])
    assert exit_.value.code == 2
    assert "--held-out-dir needs --hold-out" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        textures.main([str(tmp_path / "x"), "--source-dir", str(source), "--hold-out", "a.png"])
    assert "hold_out names a.png, not a texture source" in capsys.readouterr().err
    assert not (tmp_path / "x").exists()


def test_crops_left_in_a_folder_by_an_earlier_build_are_refused_with_a_hold_out(tmp_path):
    """Rebuilding a full folder with sources held out would leave their old crops in it, and
    the run would still train on them: refused, naming the files."""
    source = tmp_path / "src"
    source.mkdir()
    _fake_sources(source)
    write_texture_folder(tmp_path / "full", source, crops_per_image=1)
    held = list(TEXTURE_SOURCES)[0]
    before = sorted(p.name for p in (tmp_path / "full").iterdir())
    with pytest.raises(ValueError, match=rf"full already holds crops of sources that are held "
                       rf"out \({Path(held).stem}-0.jpg\): give a new folder or delete them"):
        write_texture_folder(tmp_path / "full", source, crops_per_image=1, hold_out=[held])
    assert sorted(p.name for p in (tmp_path / "full").iterdir()) == before
    with pytest.raises(ValueError, match=r"full already holds crops of sources that are not "
                       r"held out \(.*, \.\.\.\)"):
        write_texture_folder(tmp_path / "train", source, crops_per_image=1, hold_out=[held],
                             held_out_dir=tmp_path / "full")
    assert not (tmp_path / "train").exists()
