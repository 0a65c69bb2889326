"""Stereo datasets on disk: one small class per folder layout, and a registry.

Every dataset yields dicts::

    {"left": (H, W, 3) uint8 RGB, "right": (H, W, 3) uint8 RGB,
     "disparity": (H, W) float32 px with +inf where unknown, or None without GT,
     "noc_mask": (H, W) bool (True = valid and not occluded), or None,
     "name": str}

Items are sorted by name so that indices are the same on every machine.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, ClassVar

import numpy as np
from torch.utils.data import Dataset

from model.data.io import (
    DISPARITY_SUFFIXES,
    read_disparity,
    read_image,
    read_kitti_disparity,
    read_mask,
    read_middlebury_calib,
)

PathLike = str | os.PathLike[str]

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".ppm", ".pgm", ".webp", ".bmp", ".tif", ".tiff")


class DatasetLayoutError(ValueError):
    """The folder does not look like the layout the dataset class reads."""


@dataclass(frozen=True)
class StereoItem:
    """Where one stereo pair and its optional ground truth live on disk."""

    name: str
    left: Path
    right: Path
    disparity: Path | None = None
    noc: Path | None = None


def _listing(folder: Path, limit: int = 10) -> str:
    """A short 'found: ...' list of what a folder holds, for error messages."""
    names = sorted(p.name + ("/" if p.is_dir() else "") for p in folder.iterdir())
    if not names:
        return "nothing (the folder is empty)"
    more = f", ... ({len(names) - limit} more)" if len(names) > limit else ""
    return ", ".join(names[:limit]) + more


def _missing_error(what: str, missing: list[Path], total: int) -> DatasetLayoutError:
    return DatasetLayoutError(
        f"{len(missing)} of {total} pairs have no {what}, e.g. {missing[0]}; "
        "complete the download or remove those frames"
    )


class StereoDataset(Dataset[dict[str, Any]]):
    """Base class: subclasses only find their files (``_scan``); reading is shared."""

    layout: ClassVar[str] = "stereo pairs"

    def __init__(self, root: PathLike) -> None:
        self.root = Path(root)
        if not self.root.is_dir():
            raise FileNotFoundError(
                f"dataset root {self.root} does not exist or is not a folder; "
                f"expected {self.layout}"
            )
        self.items: list[StereoItem] = sorted(self._scan(), key=lambda item: item.name)
        if not self.items:
            raise DatasetLayoutError(
                f"no stereo pairs found under {self.root}; expected {self.layout}; "
                f"found: {_listing(self.root)}"
            )

    def _scan(self) -> list[StereoItem]:
        raise NotImplementedError

    def _read_noc(self, path: Path) -> np.ndarray:
        return read_mask(path)

    def __len__(self) -> int:
        return len(self.items)

    def __getitem__(self, index: int) -> dict[str, Any]:
        item = self.items[index]
        left, right = read_image(item.left), read_image(item.right)
        disparity = read_disparity(item.disparity) if item.disparity else None
        noc = self._read_noc(item.noc) if item.noc else None
        for label, array in (("right view", right), ("disparity", disparity), ("mask", noc)):
            if array is not None and array.shape[:2] != left.shape[:2]:
                raise ValueError(
                    f"{item.name}: {label} is {array.shape[1]}x{array.shape[0]} but the left "
                    f"view {item.left} is {left.shape[1]}x{left.shape[0]}; the files must match"
                )
        return {"left": left, "right": right, "disparity": disparity,
                "noc_mask": noc, "name": item.name}


# --------------------------------------------------------------------------- SceneFlow
class SceneFlow(StereoDataset):
    """FlyingThings3D, Driving and Monkaa: ``frames_<pass>/**/left|right/*.png`` with
    ``disparity/**/left/*.pfm``, either directly under ``root`` or in its sub-folders.

    ``split`` ("train"/"test") keeps FlyingThings3D's TRAIN or TEST tree; Driving and
    Monkaa have no split and are kept for None and "train" only.
    """

    layout = ("SceneFlow folders frames_cleanpass/ (or frames_finalpass/) and disparity/, "
              "directly or inside FlyingThings3D/, Driving/, Monkaa/")

    def __init__(self, root: PathLike, render_pass: str = "clean",
                 subsets: Sequence[str] | None = None, split: str | None = None) -> None:
        self.render_pass = render_pass.lower().removesuffix("pass")
        if self.render_pass not in ("clean", "final"):
            raise ValueError(f"render_pass must be 'clean' or 'final', got {render_pass!r}")
        if split is not None and split.lower() not in ("train", "test"):
            raise ValueError(f"split must be 'train', 'test' or None, got {split!r}")
        self.split = None if split is None else split.lower()
        self.subsets = None if subsets is None else {s.lower() for s in subsets}
        super().__init__(root)

    def _subset_roots(self) -> list[Path]:
        frames = f"frames_{self.render_pass}pass"
        if (self.root / frames).is_dir():
            found = [self.root]
        else:
            found = [d for d in sorted(self.root.iterdir()) if (d / frames).is_dir()]
        if not found:
            raise DatasetLayoutError(
                f"expected {frames}/ and disparity/ under {self.root} or under its "
                f"FlyingThings3D/, Driving/, Monkaa/ folders; found: {_listing(self.root)}"
            )
        if self.subsets is not None:
            names = {d.name.lower() for d in found}
            if unknown := self.subsets - names:
                raise DatasetLayoutError(
                    f"SceneFlow subsets {sorted(unknown)} not found under {self.root}; "
                    f"present: {', '.join(d.name for d in found)}"
                )
            found = [d for d in found if d.name.lower() in self.subsets]
        return found

    def _keep(self, relative: Path) -> bool:
        top = relative.parts[0].lower()
        if top in ("train", "test"):
            return self.split is None or top == self.split
        return self.split in (None, "train")

    def _scan(self) -> list[StereoItem]:
        items: list[StereoItem] = []
        for subset in self._subset_roots():
            frames = subset / f"frames_{self.render_pass}pass"
            if not (subset / "disparity").is_dir():
                raise DatasetLayoutError(
                    f"{subset} has {frames.name}/ but no disparity/; found: {_listing(subset)}"
                )
            for left in sorted(frames.rglob("left/*")):
                relative = left.relative_to(frames)
                if left.suffix.lower() in IMAGE_SUFFIXES and self._keep(relative):
                    items.append(StereoItem(
                        name=f"{subset.name}/{relative.with_suffix('').as_posix()}",
                        left=left,
                        right=left.parent.parent / "right" / left.name,
                        disparity=subset / "disparity" / relative.with_suffix(".pfm"),
                    ))
        for what, attr in (("right view", "right"), ("disparity .pfm", "disparity")):
            if missing := [getattr(i, attr) for i in items if not getattr(i, attr).is_file()]:
                raise _missing_error(what, missing, len(items))
        return items


# --------------------------------------------------------------------------- KITTI
class _Kitti(StereoDataset):
    """KITTI: ``<split>/<left>/*_10.png`` (frames with GT), right view and GT alike.

    ``root`` is the KITTI folder holding ``training/`` and ``testing/`` (or one of them).
    The disparity is the "occ" map (all pixels with GT); noc_mask is where the "noc"
    map is valid. Without GT folders (e.g. ``testing``) disparity and noc_mask are None.
    """

    LEFT: ClassVar[str]
    RIGHT: ClassVar[str]
    DISP_OCC: ClassVar[str]
    DISP_NOC: ClassVar[str]

    def __init__(self, root: PathLike, split: str = "training") -> None:
        if split not in ("training", "testing"):
            raise ValueError(f"split must be 'training' or 'testing', got {split!r}")
        self.split = split
        super().__init__(root)

    @property
    def layout(self) -> str:  # type: ignore[override]
        return f"{self.split}/{self.LEFT}/, {self.split}/{self.RIGHT}/ and {self.DISP_OCC}/"

    def _read_noc(self, path: Path) -> np.ndarray:
        return np.isfinite(read_kitti_disparity(path))

    def _split_dir(self) -> Path:
        for folder in (self.root / self.split, self.root):
            if (folder / self.LEFT).is_dir() and (folder / self.RIGHT).is_dir():
                return folder
        raise DatasetLayoutError(
            f"expected {self.split}/{self.LEFT}/ and {self.split}/{self.RIGHT}/ under "
            f"{self.root}; found: {_listing(self.root)}"
        )

    def _scan(self) -> list[StereoItem]:
        folder = self._split_dir()
        occ, noc = folder / self.DISP_OCC, folder / self.DISP_NOC
        items = [
            StereoItem(
                name=left.stem,
                left=left,
                right=folder / self.RIGHT / left.name,
                disparity=occ / left.name if occ.is_dir() else None,
                noc=noc / left.name if noc.is_dir() else None,
            )
            for left in sorted((folder / self.LEFT).glob("*_10.png"))
        ]
        for what, attr in (("right view", "right"), (self.DISP_OCC, "disparity"),
                           (self.DISP_NOC, "noc")):
            paths = [getattr(i, attr) for i in items if getattr(i, attr) is not None]
            if missing := [p for p in paths if not p.is_file()]:
                raise _missing_error(what, missing, len(items))
        return items


class Kitti2012(_Kitti):
    """KITTI 2012: ``training/colored_0``, ``colored_1``, ``disp_occ``, ``disp_noc``."""

    LEFT, RIGHT, DISP_OCC, DISP_NOC = "colored_0", "colored_1", "disp_occ", "disp_noc"


class Kitti2015(_Kitti):
    """KITTI 2015: ``training/image_2``, ``image_3``, ``disp_occ_0``, ``disp_noc_0``."""

    LEFT, RIGHT, DISP_OCC, DISP_NOC = "image_2", "image_3", "disp_occ_0", "disp_noc_0"


# --------------------------------------------------------------------------- scene folders
class _SceneFolders(StereoDataset):
    """Scene folders with ``im0.png``/``im1.png`` (or ``root`` itself is one scene)."""

    layout = "scene folders containing im0.png and im1.png"
    DISPARITY_NAMES: ClassVar[tuple[str, ...]] = ("disp0GT.pfm",)
    MASK_NAME: ClassVar[str] = "mask0nocc.png"

    def _scenes(self) -> list[Path]:
        if (self.root / "im0.png").is_file():
            candidates = [self.root]
        else:
            candidates = [d for d in sorted(self.root.iterdir()) if (d / "im0.png").is_file()]
        if not candidates:
            raise DatasetLayoutError(
                f"expected {self.layout} under {self.root}; found: {_listing(self.root)}"
            )
        if missing := [d / "im1.png" for d in candidates if not (d / "im1.png").is_file()]:
            raise _missing_error("right view im1.png", missing, len(candidates))
        return candidates

    def _gt_dir(self, scene: Path) -> Path:
        return scene

    def _item(self, scene: Path) -> StereoItem:
        gt = self._gt_dir(scene)
        disparity = next((gt / n for n in self.DISPARITY_NAMES if (gt / n).is_file()), None)
        mask = gt / self.MASK_NAME
        return StereoItem(name=scene.name, left=scene / "im0.png", right=scene / "im1.png",
                          disparity=disparity, noc=mask if mask.is_file() else None)

    def _scan(self) -> list[StereoItem]:
        return [self._item(scene) for scene in self._scenes()]


class ETH3D(_SceneFolders):
    """ETH3D two-view: scene folders with ``im0.png``, ``im1.png`` and, for training
    scenes, ``disp0GT.pfm`` and ``mask0nocc.png``. ETH3D ships GT in a separate archive:
    pass its folder as ``gt_root`` (``gt_root/<scene>/disp0GT.pfm``) or merge the trees.
    """

    def __init__(self, root: PathLike, gt_root: PathLike | None = None) -> None:
        self.gt_root = None if gt_root is None else Path(gt_root)
        if self.gt_root is not None and not self.gt_root.is_dir():
            raise FileNotFoundError(f"ETH3D gt_root {self.gt_root} does not exist")
        super().__init__(root)

    def _gt_dir(self, scene: Path) -> Path:
        return scene if self.gt_root is None else self.gt_root / scene.name


class Middlebury(_SceneFolders):
    """Middlebury 2014 / 2021 / MiddEval3 (pass ``trainingQ`` etc.): scene folders with
    ``im0.png``, ``im1.png``, ``disp0GT.pfm`` or ``disp0.pfm``, ``calib.txt`` and
    optionally ``mask0nocc.png``.
    """

    DISPARITY_NAMES = ("disp0GT.pfm", "disp0.pfm")

    def calibration(self, index: int) -> dict[str, float | int | np.ndarray]:
        """The scene's ``calib.txt`` (cam0/cam1 3x3, doffs px, baseline mm, ndisp, ...)."""
        return read_middlebury_calib(self.items[index].left.parent / "calib.txt")


# --------------------------------------------------------------------------- plain folder
def _by_stem(folder: Path, suffixes: Sequence[str]) -> dict[str, Path]:
    files: dict[str, Path] = {}
    for path in sorted(folder.iterdir()):
        if path.is_file() and not path.name.startswith(".") and path.suffix.lower() in suffixes:
            if path.stem in files:
                raise DatasetLayoutError(
                    f"{folder} has two files for {path.stem!r}: {files[path.stem].name} and "
                    f"{path.name}; keep one"
                )
            files[path.stem] = path
    return files


class StereoFolder(StereoDataset):
    """A plain folder: ``left/`` and ``right/`` images with matching stems (any image
    type), optional ``disparity/`` (.pfm, .png = KITTI uint16, .npy) with the same stems.
    """

    layout = "left/ and right/ folders of images with matching names (optional disparity/)"

    def _scan(self) -> list[StereoItem]:
        left_dir, right_dir, disp_dir = (self.root / n for n in ("left", "right", "disparity"))
        if not (left_dir.is_dir() and right_dir.is_dir()):
            raise DatasetLayoutError(
                f"expected {self.layout} under {self.root}; found: {_listing(self.root)}"
            )
        lefts, rights = _by_stem(left_dir, IMAGE_SUFFIXES), _by_stem(right_dir, IMAGE_SUFFIXES)
        disps = _by_stem(disp_dir, DISPARITY_SUFFIXES) if disp_dir.is_dir() else None
        for what, table in (("right/", rights), ("disparity/", disps)):
            if table is not None and (missing := sorted(set(lefts) - set(table))):
                raise DatasetLayoutError(
                    f"{len(missing)} left images have no match in {what} of {self.root} "
                    f"(same name, any suffix), e.g. {', '.join(missing[:5])}"
                )
        return [StereoItem(name=stem, left=path, right=rights[stem],
                           disparity=None if disps is None else disps[stem])
                for stem, path in lefts.items()]


DATASETS: dict[str, type[StereoDataset]] = {
    "sceneflow": SceneFlow,
    "kitti2012": Kitti2012,
    "kitti2015": Kitti2015,
    "eth3d": ETH3D,
    "middlebury": Middlebury,
    "folder": StereoFolder,
}


def open_dataset(name: str, root: PathLike, **kwargs: Any) -> StereoDataset:
    """Open the dataset ``name`` (a key of ``DATASETS``) at ``root``; ``kwargs`` go to
    its class (e.g. ``render_pass="final"`` for SceneFlow, ``split="testing"`` for KITTI).
    """
    cls = DATASETS.get(name.lower())
    if cls is None:
        raise ValueError(f"unknown dataset {name!r}; known: {', '.join(DATASETS)}")
    return cls(root, **kwargs)
