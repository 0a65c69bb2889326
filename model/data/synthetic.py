"""Procedural stereo scenes with exact ground truth: the project's built-in dataset.

A scene is a stack of surfaces described in left-view pixel coordinates (x, y): a
background plane that covers everything, optional ground, skyline and wall planes, and
foreground shapes (ellipses, superellipses, boxes, star polygons, blobs, thin bars and
poles, some with holes or fence-like lattices, some standing on the ground). Surface k has
the disparity

    d_k(x, y) = a + b*X + c*Y - alpha*X^2 + e*(1 - (Y/r)^2),   X = x - cx, Y = y - cy,

a plane with an optional mild curvature, positive, with x_right = x_left - d. A right pixel
x_r sees surface k at the x_l solving x_l = x_r + d_k(x_l, y), a quadratic solved in
closed form (unique because |dd/dx| < 1 on the surface). In each view the covering surface
with the largest disparity (the closest) wins, so occlusions are real. Shapes are sets of
left-view pixel cells and textures are continuous functions of (x_l, y), so both views
show the same surface point and the ground truth is exact.

Textures: band-limited noise octaves from a fixed periodic bank (natural 1/f-like spectra,
contrast from near-flat to strong), shading gradients, colour patches, stripes (optionally
wavy), checkers, and crops of user images (`texture_dir`). Then each view gets its own
camera: gain and white balance, gamma, vignetting, slight blur, sensor noise, 8 bits, and
sometimes a highlight that moves over a surface between the views.

Every scene is a pure function of (config, seed): all its random draws come from its own
torch.Generator, so held-out scenes are simply seeds never used for training.
"""

from __future__ import annotations

import colorsys
import copy
import math
from collections.abc import Sequence
from dataclasses import dataclass, field, fields
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".webp", ".ppm", ".pgm")
_BANK_SIZE = 512  # texels per side of the periodic noise bank
_BAND_WAVELENGTHS = (64.0, 20.0, 7.0, 3.2)  # texels; the four fBm octaves
TEXTURE_TILE = (256, 384)  # (height, width) of each texture_dir image in the atlas
_BIG = 1.0e4  # penalty that removes a surface from the max where it does not cover
_SLOPE_MAX = 0.45  # bound on |dd/dx| over a surface (keeps the right-view solve unique)


@dataclass(frozen=True)
class SyntheticConfig:
    """What scenes look like. Sizes in pixels; disparities in pixels of the left view."""

    height: int = 192
    width: int = 384
    max_disparity: float | None = None  # None: width / 6
    min_layers: int = 4  # foreground surfaces per scene (background, ground, walls extra)
    max_layers: int = 12
    texture_dir: str | None = None  # folder of images; random crops become textures
    texture_image_prob: float = 0.5  # share of surfaces textured from texture_dir
    max_texture_images: int = 48  # images kept from texture_dir (first in name order)
    photometric: bool = True  # per-view gain/gamma/colour/blur/noise/highlights
    ground_prob: float = 0.55  # a ground plane rising towards the bottom
    wall_prob: float = 0.25  # per side: a strongly slanted side wall
    skyline_prob: float = 0.35  # far buildings, hills or trees against the background
    curved_prob: float = 0.3  # foreground surfaces with curvature
    hole_prob: float = 0.2  # foreground shapes with a hole or a lattice of holes
    thin_prob: float = 0.2  # foreground shapes that are thin bars or poles
    standing_prob: float = 0.55  # foreground shapes standing on the ground (if any)
    specular_prob: float = 0.3  # scenes with a view-dependent highlight
    low_contrast_prob: float = 0.12  # surfaces whose procedural texture is faint
    max_noise: float = 0.02  # largest sensor read-noise std
    bank_seed: int = 0  # seed of the shared noise bank (part of a scene's definition)

    def __post_init__(self) -> None:
        for name in ("height", "width"):
            value = getattr(self, name)
            if not isinstance(value, int) or value <= 0 or value % 32:
                raise ValueError(f"SyntheticConfig.{name} must be a positive multiple of 32 "
                                 f"(the network works on 32-pixel blocks), got {value!r}")
        for f in fields(self):  # the kinds the generator computes with ("int", "float", "bool")
            value = getattr(self, f.name)
            number = isinstance(value, int | float) and not isinstance(value, bool)
            ok, wanted = {"bool": (isinstance(value, bool), "true or false"),
                          "int": (number and isinstance(value, int), "a whole number"),
                          "float": (number, "a number")}.get(f.type, (True, ""))
            if not ok:
                raise ValueError(f"SyntheticConfig.{f.name} must be {wanted}, got {value!r}")
        if self.max_disparity is not None and not 0 < self.max_disparity < self.width:
            raise ValueError(f"SyntheticConfig.max_disparity must be in (0, width={self.width}) "
                             f"px or None for width / 6, got {self.max_disparity!r}")
        if not 0 <= self.min_layers <= self.max_layers:
            raise ValueError("SyntheticConfig needs 0 <= min_layers <= max_layers, got "
                             f"min_layers={self.min_layers}, max_layers={self.max_layers}")
        for name in (f.name for f in fields(self) if f.name.endswith("_prob")):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise ValueError(f"SyntheticConfig.{name} is a probability: use a value in "
                                 f"[0, 1], got {getattr(self, name)!r}")
        if self.max_noise < 0 or self.max_texture_images < 1:
            raise ValueError("SyntheticConfig needs max_noise >= 0 and max_texture_images >= 1")
        if self.texture_dir is not None and not Path(self.texture_dir).is_dir():
            raise ValueError(f"SyntheticConfig.texture_dir {self.texture_dir!r} is not a folder: "
                             "give a folder of images (png, jpg, ...) or None")

    @property
    def disparity_limit(self) -> float:
        """The largest disparity in a scene, px."""
        return float(self.max_disparity) if self.max_disparity else self.width / 6.0


# SyntheticConfig fields a training run sets from its own crop, texture_dir and max_disparity
_RUN_FIELDS = ("height", "width", "texture_dir", "max_disparity")


def check_scene_overrides(scenes: dict | list[dict]) -> None:
    """ValueError saying what to fix unless `scenes` is a valid set of SyntheticConfig
    overrides for a training run (any field but those the run sets itself), or a non-empty
    list of them: a mixture, see `scene_mixture`."""
    if isinstance(scenes, list):
        if not scenes:
            raise ValueError("scenes: an empty list mixes nothing; give one or more mappings "
                             'of generator settings, e.g. [{}, {"min_layers": 10}]')
        for i, part in enumerate(scenes):
            if not isinstance(part, dict):
                raise ValueError(f"scenes[{i}]: {_not_a_mapping(part)}")
            try:
                check_scene_overrides(part)
            except ValueError as e:
                raise ValueError(f"scenes[{i}]: {e}") from None
        return
    if not isinstance(scenes, dict):
        raise ValueError(_not_a_mapping(scenes))
    settable = sorted({f.name for f in fields(SyntheticConfig)} - set(_RUN_FIELDS))
    own = sorted(set(scenes) & set(_RUN_FIELDS))
    if own:
        raise ValueError(f"scenes cannot set {own}: use the run's crop, texture_dir and "
                         "max_disparity instead")
    unknown = sorted(set(scenes) - set(settable))
    if unknown:
        raise ValueError(f"scenes: unknown generator settings {unknown}; known: {settable}")
    SyntheticConfig(**scenes)  # the values: their kinds and ranges


def _not_a_mapping(value: object) -> str:
    return (f'scenes must be a mapping of generator settings, e.g. {{"min_layers": 6}}, '
            f"or a list of them, got {value!r}")


def scene_mixture(scenes: dict | list[dict] | None) -> list[dict]:
    """The components of a run's scenes: a mapping is one component, a list several.
    Training sample i (and held-out scene i) is drawn from component i mod len: the shares
    are exact within every batch of a multiple of len, and a component listed twice counts
    twice."""
    if scenes is None:
        return [{}]
    return [dict(part) for part in scenes] if isinstance(scenes, list) else [dict(scenes)]


class _Draw:
    """Scalar random draws for one scene, all taken from the scene's own generator."""

    def __init__(self, generator: torch.Generator) -> None:
        self.generator = generator
        self._pool: list[float] = []

    def u(self, lo: float = 0.0, hi: float = 1.0) -> float:
        if not self._pool:
            self._pool = torch.rand(256, generator=self.generator, dtype=torch.float64).tolist()
        return lo + (hi - lo) * self._pool.pop()

    def sym(self, half: float) -> float:
        return self.u(-half, half)

    def log_u(self, lo: float, hi: float) -> float:
        return lo * (hi / lo) ** self.u()

    def normal(self, sigma: float = 1.0) -> float:
        return sigma * math.sqrt(-2.0 * math.log(1.0 - self.u())) * math.cos(2 * math.pi * self.u())

    def int(self, lo: int, hi: int) -> int:
        return lo + min(int(self.u() * (hi - lo + 1)), hi - lo)

    def chance(self, p: float) -> bool:
        return self.u() < p

    def pick(self, options: Sequence[str], weights: Sequence[float]) -> str:
        t, acc = self.u() * sum(weights), 0.0
        for option, w in zip(options, weights, strict=True):
            acc += w
            if t < acc:
                return option
        return options[-1]


@dataclass
class _Shape:
    """A region in left-view coordinates; (u, v) is its rotated frame scaled to [-1, 1]."""

    kind: str  # box | superellipse | blob | polygon | skyline
    cx: float
    cy: float
    rx: float
    ry: float
    theta: float = 0.0
    power: float = 2.0  # superellipse exponent
    harmonics: tuple[tuple[int, float, float], ...] = ()  # blob: (order, amplitude, phase)
    vertices: tuple[tuple[float, float], ...] = ()  # polygon, in (u, v)
    hole: tuple[float, ...] | None = None  # (0, scale, du, dv, power) or (1, nx, ny, bar)
    steps: tuple[tuple[float, float], ...] = ()  # skyline: (from u, top v), u increasing

    def half_extent(self) -> tuple[float, float]:
        grow = 1.0 + sum(abs(a) for _, a, _ in self.harmonics) * (self.kind == "blob")
        c, s = abs(math.cos(self.theta)), abs(math.sin(self.theta))
        return grow * (c * self.rx + s * self.ry) + 1, grow * (s * self.rx + c * self.ry) + 1

    def mask(self, xs: Tensor, ys: Tensor) -> Tensor:
        """Membership of pixel centres xs (1, w), ys (h, 1) -> (h, w) bool."""
        if self.kind == "skyline":  # below a stepped or wavy top edge, v = top(u)
            u, v = (xs - self.cx) / self.rx, (ys - self.cy) / self.ry
            top = torch.full_like(u, self.steps[0][1])
            for start, height in self.steps[1:]:
                top = torch.where(u >= start, height, top)
            for n, a, p in self.harmonics:
                top = top + a * torch.cos(n * math.pi * u + p)
            return v > top
        c, s = math.cos(self.theta), math.sin(self.theta)
        dx, dy = xs - self.cx, ys - self.cy
        u, v = (c * dx + s * dy) / self.rx, (c * dy - s * dx) / self.ry
        if self.kind == "box":
            inside = torch.maximum(u.abs(), v.abs()) < 1
        elif self.kind == "superellipse":
            inside = u.abs().pow(self.power) + v.abs().pow(self.power) < 1
        elif self.kind == "blob":
            phi = torch.atan2(v, u)
            radius = 1 + sum(a * torch.cos(n * phi + p) for n, a, p in self.harmonics)
            inside = torch.hypot(u, v) < radius
        else:
            inside = _in_polygon(u, v, self.vertices)
        if self.hole is None:
            return inside
        if self.hole[0] == 0:  # an inner hole: ring, frame, handle
            _, scale, du, dv, power = self.hole
            hole = ((u - du) / scale).abs().pow(power) + ((v - dv) / scale).abs().pow(power) < 1
        else:  # a lattice of holes: fence, grille, window panes
            _, nx, ny, bar = self.hole
            hole = ((torch.frac((u + 1) * (0.5 * nx)) > bar)
                    & (torch.frac((v + 1) * (0.5 * ny)) > bar))
        return inside & ~hole


def _in_polygon(u: Tensor, v: Tensor, vertices: Sequence[tuple[float, float]]) -> Tensor:
    """Even-odd crossing test of points (u, v) (h, w) against a closed polygon."""
    edges = [(x1, y1, (x2 - x1) / (y2 - y1), min(y1, y2), max(y1, y2))
             for (x1, y1), (x2, y2) in zip(vertices, vertices[1:] + vertices[:1], strict=True)
             if y1 != y2]
    x1, y1, slope, lo, hi = torch.tensor(edges, device=u.device).T[:, :, None, None]  # (n, 1, 1)
    straddles = (v >= lo) & (v < hi)  # (n, h, w)
    crossings = straddles & (u < x1 + (v - y1) * slope)
    return crossings.sum(0) % 2 == 1


@dataclass
class _Layer:
    """One surface: its disparity function, its shape (None: everywhere), its texture."""

    a: float
    b: float
    c: float
    cx: float
    cy: float
    alpha: float = 0.0  # x curvature: d -= alpha * X^2
    e: float = 0.0  # y curvature: d += e * (1 - (Y/r)^2)
    r: float = 1.0
    shape: _Shape | None = None
    texture: list[float] = field(default_factory=list)
    low: float = 0.0  # disparity range on the shape's box (set by `fit`)
    high: float = 0.0

    def disparity(self, x: float, y: float) -> float:
        X, Y = x - self.cx, y - self.cy
        curve = self.e * (1 - (Y / self.r) ** 2) - self.alpha * X * X
        return self.a + self.b * X + self.c * Y + curve

    def range(self, box: tuple[float, float, float, float]) -> tuple[float, float]:
        """Exact min and max of d on box = (x0, x1, y0, y1) (d is separable in X and Y)."""
        xs, ys = [box[0] - self.cx, box[1] - self.cx], [box[2] - self.cy, box[3] - self.cy]
        if self.alpha and xs[0] < self.b / (2 * self.alpha) < xs[1]:
            xs.append(self.b / (2 * self.alpha))
        if self.e and ys[0] < self.c * self.r ** 2 / (2 * self.e) < ys[1]:
            ys.append(self.c * self.r ** 2 / (2 * self.e))
        fx = [self.b * X - self.alpha * X * X for X in xs]
        gy = [self.c * Y + self.e * (1 - (Y / self.r) ** 2) for Y in ys]
        return self.a + min(fx) + min(gy), self.a + max(fx) + max(gy)

    def fit(self, box: tuple[float, float, float, float], lo: float, hi: float) -> None:
        """Shrink slopes and curvature, then shift, so that d stays in [lo, hi] on `box`
        and |dd/dx| <= _SLOPE_MAX there."""
        reach = max(abs(box[0] - self.cx), abs(box[1] - self.cx), 1.0)
        self.b = max(-_SLOPE_MAX, min(_SLOPE_MAX, self.b))
        self.alpha *= min(1.0, (_SLOPE_MAX - abs(self.b)) / (2 * abs(self.alpha) * reach + 1e-9))
        low, high = self.range(box)
        if high - low > 0.9 * (hi - lo):
            k = 0.9 * (hi - lo) / (high - low)
            self.b, self.c, self.alpha, self.e = self.b * k, self.c * k, self.alpha * k, self.e * k
            low, high = self.range(box)
        shift = max(0.0, lo - low) - max(0.0, high - hi)
        self.a, self.low, self.high = self.a + shift, low + shift, high + shift

    def max_slope(self, box: tuple[float, float, float, float]) -> float:
        """Largest dd/dx on `box` (how much the right view compresses the texture)."""
        reach = max(abs(box[0] - self.cx), abs(box[1] - self.cx))
        return max(0.0, self.b + 2 * abs(self.alpha) * reach)


# Per-surface texture parameters, one row each (gathered per pixel of the winning surface).
_BASE = ("a00", "a01", "a10", "a11", "t0", "t1", "w0", "w1", "w2", "w3", "gx", "gy",
         "blob_gain", "blob_thr", "tint", "c0r", "c0g", "c0b", "dcr", "dcg", "dcb")
_STRIPES = ("st_amp", "st_freq", "st_phase", "st_warp", "st_sharp")
_CHECKER = ("ch_amp", "ch_freq")
_IMAGE = ("img_w", "img_scale", "img_row", "img_gain")
_ROWS = _BASE + _STRIPES + _CHECKER + _IMAGE + ("wrap",)  # wrap: not per pixel
_R = {name: i for i, name in enumerate(_ROWS)}


def _colour(r: _Draw, style: str) -> list[float]:
    """A natural-looking colour: mostly muted, sometimes saturated; sky-like for far."""
    if style == "far" and r.chance(0.5):  # sky, haze
        hsv = (r.u(0.52, 0.66), r.u(0.0, 0.4), r.u(0.55, 0.97))
    elif r.chance(0.3):  # greys: concrete, asphalt, paper
        hsv = (r.u(), r.u(0.0, 0.08), r.u(0.06, 0.9))
    else:  # earth, wood, foliage, paint
        hue = r.u(0.02, 0.3) if r.chance(0.5) else r.u()
        hsv = (hue, 0.7 * r.u() ** 1.8, r.u(0.06, 0.85))
    return list(colorsys.hsv_to_rgb(*hsv))


def _texture(r: _Draw, f: _Frame, style: str, slope: float, where: tuple[float, float, float],
             images: int, cfg: SyntheticConfig) -> list[float]:
    """Texture of one surface (see `_ROWS`). `slope`: its largest dd/dx, so the finest
    detail stays >= ~4 px wide in the right view too (no aliasing); `where`: its centre
    and size, px (for shading). The frame maps left pixels straight to grid_sample
    coordinates of the bank: g = A (x, y) + t."""
    t = dict.fromkeys(_ROWS, 0.0)
    # drawn with or without images, so texture_dir never changes a scene's geometry
    use_image = r.chance(cfg.texture_image_prob) and images > 0
    scale = r.log_u(0.22, 0.75 * (1.0 - slope))  # texels per pixel
    aniso = r.log_u(1.0, 3.0) if r.chance(0.35) or style == "ground" else 1.0
    aniso = 1.0 if use_image else aniso
    theta = 0.0 if style in ("ground", "wall") and r.chance(0.7) else r.u(0, 2 * math.pi)
    cs, sn = math.cos(theta), math.sin(theta)
    sx, sy = (scale / aniso, scale) if style == "ground" else (scale, scale / aniso)
    k = 2.0 / _BANK_SIZE  # grid units per texel
    for name, (ax, ay) in (("0", (cs * sx, sn * sx)), ("1", (-sn * sy, cs * sy))):
        corners = [ax * x + ay * y for x in (0, f.canvas) for y in (0, f.height)]
        room = _BANK_SIZE - 1 - (max(corners) - min(corners))
        if room > 0:  # the whole canvas fits in one period: no wrapping needed
            offset = r.u(0, room) - min(corners)
        else:
            offset, t["wrap"] = r.u(0, _BANK_SIZE), 1.0
        t[f"a{name}0"], t[f"a{name}1"], t[f"t{name}"] = ax * k, ay * k, offset * k - 1
    low = r.chance(cfg.low_contrast_prob)  # faint: shadows, plain paint; noise rivals texture
    contrast = r.log_u(0.004, 0.03) if low else r.log_u(0.04, 0.45 if style != "far" else 0.25)
    beta = r.u(-0.5, 0.6)  # 0: equal energy per octave, as in photographs
    weights = [lam ** beta * r.u(0.5, 1.5) for lam in _BAND_WAVELENGTHS]
    norm = math.sqrt(sum(w * w for w in weights))
    for i, w in enumerate(weights):
        t[f"w{i}"] = contrast * w / norm
    gx, gy = r.normal(0.3), r.normal(0.3)  # shading: log-brightness change across the surface
    cx, cy, size = where
    t.update(gx=gx / size, gy=gy / size)
    if not low and r.chance(0.3 if style == "wall" else 0.14):
        sharp = r.log_u(0.3, 3.0)
        freq_px = r.log_u(0.015, 0.15) * (1.0 - slope)
        t.update(st_amp=r.u(0.1, 0.45) / math.tanh(sharp), st_sharp=sharp,
                 st_freq=2 * math.pi * freq_px / scale / k, st_phase=r.u(0, 2 * math.pi),
                 st_warp=r.u(0.0, 3.0) if r.chance(0.5) else 0.0)
    if not low and r.chance(0.2 if style == "wall" else 0.06):
        cell_px = r.log_u(5.0, 40.0) / (1.0 - slope)
        t.update(ch_amp=r.u(0.15, 0.5), ch_freq=math.pi / (cell_px * scale) / k)
    # colour = c0 + (patch + tint * coarse noise) * (c1 - c0), times the brightness
    c0 = _colour(r, style)
    if r.chance(0.35):  # patches of a second colour: stains, lichen, paint, camouflage
        c1 = _colour(r, style)
        t.update(blob_gain=r.log_u(3.0, 25.0), blob_thr=r.normal(0.6), tint=r.normal(0.15))
    else:  # a slow drift towards a nearby colour (patch is a constant 0.5)
        c1 = [min(1.0, x * r.u(0.6, 1.5)) for x in c0]
        c0 = [2 * a - (a + b) / 2 for a, b in zip(c0, c1, strict=True)]
        t.update(tint=r.u(0.1, 0.5))
    centre = math.exp(-(gx * cx + gy * cy) / size)  # no change at the surface's centre
    t.update({f"c0{ch}": a * centre for ch, a in zip("rgb", c0, strict=True)})
    t.update({f"dc{ch}": (b - a) * centre for ch, a, b in zip("rgb", c0, c1, strict=True)})
    weight, zoom, pick, gain = r.u(0.8, 1.0), r.u(), r.u(), r.u()
    if use_image:
        for i in range(4):  # mostly the photograph, slightly modulated
            t[f"w{i}"] *= 0.3
        t.update(img_w=weight, img_scale=0.5 * 2.6 ** zoom / scale / k, img_gain=0.7 + 0.55 * gain,
                 img_row=float(min(int(pick * images), images - 1) * (TEXTURE_TILE[0] + 1)))
    return [t[name] for name in _ROWS]


@dataclass
class _Window:
    """Where a surface can matter: rows, canvas columns [x0, x1), the y-only part of its
    disparity on those rows (h, 1), and for shapes the penalty (h, x1 - x0 + 2): 0 where
    the shape covers canvas column x (at index x - x0 + 1), -BIG elsewhere and at the ends."""

    rows: slice
    x0: int
    x1: int
    offset: Tensor
    pen: Tensor | None


@dataclass(frozen=True)
class _Frame:
    height: int
    width: int
    limit: float  # largest disparity, px
    canvas: int  # left-view columns [0, canvas) that some right pixel can see


def _compose(r: _Draw, cfg: SyntheticConfig, f: _Frame, images: int) -> list[_Layer]:
    """The surfaces of one scene: background, optional ground and walls, foreground."""
    H, W, D = f.height, f.width, f.limit
    full = (0.0, float(f.canvas), 0.0, float(H))

    def texture(style: str, slope: float, where: tuple[float, float, float] = (W / 2, H / 2, W)
                ) -> list[float]:
        return _texture(r, f, style, slope, where, images, cfg)

    far = D * r.u(0.0, 0.15) if r.chance(0.5) else D * r.u(0.1, 0.5)  # outdoors / indoors
    bg = _Layer(a=far, b=r.sym(0.03), c=r.sym(0.15) * D / H, cx=W / 2, cy=H / 2)
    bg.fit(full, 0.0, D)
    bg.texture = texture("far", bg.max_slope(full))
    layers, ground = [bg], None
    if r.chance(cfg.ground_prob):  # rises from the horizon to the bottom row
        horizon = H * r.u(0.15, 0.7)
        start = bg.disparity(W / 2, horizon) * r.u(0.5, 1.0)
        near = D * r.u(0.35, 1.0)
        ground = _Layer(a=start, b=r.sym(0.04), c=(near - start) / (H - horizon), cx=W / 2,
                        cy=horizon)
        ground.fit((0.0, float(f.canvas), horizon, float(H)), -_BIG, D)
        ground.texture = texture("ground", ground.max_slope(full))
        layers.append(ground)
    if r.chance(cfg.skyline_prob):
        layers.append(_skyline(r, f, bg))
        layers[-1].texture = texture("wall", layers[-1].max_slope(full))
    for side in (-1.0, 1.0):  # facades, corridor walls: disparity grows towards the border
        if r.chance(cfg.wall_prob):
            x_v = W * (r.u(0.1, 0.55) if side < 0 else r.u(0.45, 0.9))
            base = bg.disparity(x_v, H / 2)
            run = x_v if side < 0 else W - x_v
            wall = _Layer(a=base * r.u(0.7, 1.0), b=side * max(D * r.u(0.3, 1.0) - base, 1.0) / run,
                          c=r.sym(0.02), cx=x_v, cy=H / 2)
            wall.fit(full, -_BIG, D)
            wall.texture = texture("wall", wall.max_slope(full))
            layers.append(wall)
    for _ in range(r.int(cfg.min_layers, cfg.max_layers)):
        layers.append(_foreground(r, cfg, f, bg, ground, texture))
    return layers


def _skyline(r: _Draw, f: _Frame, bg: _Layer) -> _Layer:
    """Far buildings (stepped top edge) or hills and trees (wavy), just before the background."""
    H, top = f.height, f.height * r.u(0.05, 0.6)
    shape = _Shape("skyline", f.canvas / 2, (top + H + 2) / 2, f.canvas / 2 + 2, (H + 2 - top) / 2)
    if r.chance(0.6):
        starts = sorted(r.u(-1, 1) for _ in range(r.int(2, 14)))
        shape.steps = tuple((u, r.u(-1.0, 0.2)) for u in [-1.0] + starts)
    else:
        shape.steps = ((-1.0, r.u(-0.7, 0.0)),)
        shape.harmonics = tuple((n, r.u(0, 0.3) / n, r.u(0, 2 * math.pi))
                                for n in (1, 2, 3, 5, 8, 13))
    d = bg.disparity(f.width / 2, top) + r.u(0.3, 0.12 * f.limit + 0.3)
    layer = _Layer(a=d, b=r.sym(0.01), c=0.0, cx=shape.cx, cy=shape.cy, shape=shape)
    box = (0.0, float(f.canvas), top, float(H))
    layer.fit(box, 0.0, f.limit)
    return layer


def _foreground(r: _Draw, cfg: SyntheticConfig, f: _Frame, bg: _Layer, ground: _Layer | None,
                texture) -> _Layer:
    """One object; standing ones meet the ground where their disparities are equal."""
    H, W, D = f.height, f.width, f.limit
    thin = r.chance(cfg.thin_prob)
    kind = "box" if thin else r.pick(("superellipse", "box", "polygon", "blob"), (4, 2, 3, 2))
    cx = r.u(-0.1 * W, W + 0.5 * D)  # some are seen by the right camera only
    standing = ground is not None and r.chance(cfg.standing_prob)
    if standing:
        foot = r.u(ground.cy + 0.03 * H, 1.25 * H)
        d = max(0.5, ground.disparity(cx, foot))
        height = min(1.5 * H, max(4.0, d * r.log_u(1.0, 8.0)))  # nearer objects look bigger
    else:
        cy = r.u(-0.1 * H, 1.1 * H)
        floor = min(D - 1.0, bg.disparity(cx, cy) + 1.0)
        d = floor + (D - floor) * r.u() ** 1.5  # more far than near, as in photographs
        height = H * r.log_u(0.1, 0.9) * (0.5 + d / D)
    if thin:  # poles, posts, wires, railings
        ry = 0.5 * (height * r.u(1.0, 3.0) if standing else H * r.u(0.3, 1.2))
        shape = _Shape("box", cx, 0.0, r.log_u(0.6, 4.0) * (0.4 + d / D), ry,
                       r.normal(0.05) if standing or r.chance(0.5) else r.u(0, math.pi))
    else:
        ry = 0.5 * height
        shape = _Shape(kind, cx, 0.0, ry * r.log_u(0.4, 2.5), ry,
                       r.normal(0.1) if standing or r.chance(0.4) else r.u(0, 2 * math.pi))
        _shape_details(r, shape, cfg.hole_prob)
    shape.cy = foot - shape.ry * r.u(0.75, 1.0) if standing else cy
    layer = _Layer(a=d, b=r.normal(0.1), c=0.0 if standing else r.normal(0.04), cx=cx, cy=shape.cy)
    hx, hy = shape.half_extent()
    if not thin and r.chance(cfg.curved_prob):  # rounded: a bulge towards the camera
        bulge = r.u(0.1, 0.35) * hx * (1.0 if r.chance(0.8) else -1.0)
        layer.alpha, layer.a = bulge / hx ** 2, layer.a + bulge
        if not standing and r.chance(0.5):
            layer.e, layer.r = r.sym(0.25) * hy, hy
    box = (cx - hx, cx + hx, shape.cy - hy, shape.cy + hy)
    layer.fit(box, 0.0, D)
    layer.shape = shape
    layer.texture = texture("object", layer.max_slope(box), (cx, shape.cy, 2 * max(hx, hy)))
    return layer


def _shape_details(r: _Draw, shape: _Shape, hole_prob: float) -> None:
    if shape.kind == "superellipse":
        shape.power = 2.0 if r.chance(0.4) else r.log_u(0.6, 6.0)
    elif shape.kind == "blob":
        shape.harmonics = tuple((n, r.u(0.0, 0.4) / n, r.u(0, 2 * math.pi)) for n in range(2, 6))
    elif shape.kind == "polygon":  # star-shaped, so the outline never crosses itself
        n, star = r.int(3, 9), r.chance(0.5)
        angles = [(i + r.sym(0.35)) * 2 * math.pi / n for i in range(n)]
        radii = [r.u(0.35, 1.0) if star else 1.0 for _ in range(n)]
        shape.vertices = tuple((q * math.cos(a), q * math.sin(a))
                               for a, q in zip(angles, radii, strict=True))
    if shape.kind != "polygon" and r.chance(hole_prob):
        if shape.kind != "box" or r.chance(0.4):
            power = 8.0 if r.chance(0.5) else 2.0  # square or round hole
            shape.hole = (0.0, r.u(0.3, 0.7), r.sym(0.15), r.sym(0.15), power)
        else:
            shape.hole = (1.0, float(r.int(2, 8)), float(r.int(2, 8)), r.u(0.12, 0.4))


def _camera(r: _Draw, cfg: SyntheticConfig,
            layers: list[_Layer]) -> tuple[list[dict], tuple | None]:
    """Per-view photometry (exposure, white balance, gamma, blur, noise, vignetting) and
    an optional highlight that moves over a surface between the views."""
    exposure = math.exp(r.normal(0.15))
    balance = [math.exp(r.normal(0.06)) for _ in range(3)]
    views = []
    for _ in range(2):
        gain = exposure * math.exp(r.normal(0.06))
        views.append(dict(
            gain=[gain * b * (1 + r.normal(0.015)) for b in balance], bias=r.normal(0.015),
            gamma=math.exp(r.normal(0.08)), blur=r.u(0.0, 0.22) if r.chance(0.6) else 0.0,
            read=cfg.max_noise * r.log_u(0.05, 1.0), shot=r.u(0.0, 0.02),
            vignette=r.u(0.0, 0.3) if r.chance(0.5) else 0.0))
    highlight = None
    if len(layers) > 1 and r.chance(cfg.specular_prob):
        k = r.int(1, len(layers) - 1)
        shape = layers[k].shape
        cx, cy, size = (shape.cx, shape.cy, min(0.5 * (shape.rx + shape.ry), cfg.height / 2)) \
            if shape else (r.u(0, cfg.width), r.u(0, cfg.height), cfg.height / 3)
        sigma = size * r.u(0.2, 0.6)
        highlight = (k, cx + r.sym(0.5) * size, cy + r.sym(0.5) * size, sigma,
                     r.normal(0.5 * sigma), r.u(0.05, 0.45), r.u(0.05, 0.45))
    return views, highlight


def _noise_bank(seed: int) -> Tensor:
    """(1, 5, S+1, S+1) periodic band-limited noise with unit std per channel, wrapped by
    one texel so bilinear sampling is seamless: four octaves and a field for patches."""
    g = torch.Generator().manual_seed(seed)
    centre = 1.0 / torch.tensor(_BAND_WAVELENGTHS + (24.0,))
    width = torch.tensor([0.45, 0.45, 0.45, 0.35, 0.7])
    freq = torch.fft.fftfreq(_BANK_SIZE)
    radius = torch.hypot(freq[:, None], freq[None, :]).clamp_min(1e-6)
    gain = torch.exp(-0.5 * (torch.log(radius / centre[:, None, None]) / width[:, None, None]) ** 2)
    white = torch.randn(5, _BANK_SIZE, _BANK_SIZE, generator=g)
    bank = torch.fft.ifft2(torch.fft.fft2(white) * gain).real
    bank = (bank - bank.mean((1, 2), keepdim=True)) / bank.std(dim=(1, 2), keepdim=True)
    bank = torch.cat([bank, bank[:, :1]], 1)
    return torch.cat([bank, bank[:, :, :1]], 2)[None].float().contiguous()


def _load_atlas(folder: str | None, limit: int) -> tuple[Tensor | None, int]:
    """Images of `folder`, cover-resized to one tile each and stacked: (1, 3, N*(th+1), tw)."""
    if folder is None:
        return None, 0
    from PIL import Image

    th, tw = TEXTURE_TILE
    tiles: list[Tensor] = []
    for path in sorted(Path(folder).iterdir()):
        if len(tiles) >= 2 * limit:
            break
        if not path.is_file() or path.suffix.lower() not in IMAGE_SUFFIXES:
            continue
        try:
            with Image.open(path) as opened:
                image = opened.convert("RGB")
        except (OSError, ValueError):  # unreadable or not an image: skip it
            continue
        s = max(tw / image.width, th / image.height)
        size = (max(tw, round(image.width * s)), max(th, round(image.height * s)))
        image = image.resize(size, Image.Resampling.BICUBIC)
        x0, y0 = (image.width - tw) // 2, (image.height - th) // 2
        array = np.asarray(image.crop((x0, y0, x0 + tw, y0 + th)), dtype=np.float32) / 255.0
        tiles += [torch.from_numpy(array).permute(2, 0, 1), torch.zeros(3, 1, tw)]
    if not tiles:
        raise ValueError(f"texture_dir {folder!r} holds no readable image "
                         f"({', '.join(IMAGE_SUFFIXES)}): add images or use texture_dir=None")
    return torch.cat(tiles, 1)[None].contiguous(), len(tiles) // 2


def _reflect(t: Tensor, m: float) -> Tensor:
    """Mirror-repeat t into [0, m]."""
    return m - (torch.remainder(t, 2 * m) - m).abs()


def _blur3(views: Tensor, w: Tensor) -> Tensor:
    """Separable [w, 1-2w, w] blur of (C, H, 2, W) per view, w (1, 1, 2, 1), replicated
    borders (sigma <= ~0.7 px)."""
    for axis in (3, 1):
        x, out = views, views * (1 - 2 * w)
        n = x.shape[axis]
        out.narrow(axis, 1, n - 1).addcmul_(x.narrow(axis, 0, n - 1), w)
        out.narrow(axis, 0, n - 1).addcmul_(x.narrow(axis, 1, n - 1), w)
        out.narrow(axis, 0, 1).addcmul_(x.narrow(axis, 0, 1), w)
        out.narrow(axis, n - 1, 1).addcmul_(x.narrow(axis, n - 1, 1), w)
        views = out
    return views


class SyntheticStereo:
    """Renders scenes, each defined by (config, integer seed) alone."""

    def __init__(self, config: SyntheticConfig, device: str | torch.device = "cpu") -> None:
        self.config = config
        self.device = torch.device(device)
        H, W, D = config.height, config.width, config.disparity_limit
        self.frame = _Frame(H, W, D, W + math.ceil(D) + 2)
        atlas, self._images = _load_atlas(config.texture_dir, config.max_texture_images)
        self._atlas = None if atlas is None else atlas.to(self.device)
        self._bank = _noise_bank(config.bank_seed).to(self.device)
        pool = torch.Generator().manual_seed(config.bank_seed + 1)
        self._pool = torch.randn(max(1 << 22, 6 * H * W), generator=pool).to(self.device)
        dev = dict(device=self.device, dtype=torch.float32)
        self._xs = torch.arange(W, **dev)[None]  # (1, W) pixel columns
        self._ys = torch.arange(H, **dev)[:, None]  # (H, 1) pixel rows
        self._xc = torch.arange(self.frame.canvas, **dev)[None]  # (1, canvas)
        self._r2 = ((self._xs / W - 0.5) ** 2 + (self._ys / H - 0.5) ** 2) * 2.0  # vignetting

    def variant(self, config: SyntheticConfig) -> SyntheticStereo:
        """A generator for `config` that shares this one's frame, noise and texture atlas
        where `config` leaves what they depend on unchanged (a scene mixture's components
        differ in layers, shapes and shares, not in size or textures)."""
        shared = ("height", "width", "max_disparity", "texture_dir", "max_texture_images",
                  "bank_seed")
        if any(getattr(config, name) != getattr(self.config, name) for name in shared):
            return SyntheticStereo(config, device=self.device)
        twin = copy.copy(self)
        twin.config = config
        return twin

    def generate(self, seeds: Sequence[int]) -> dict[str, Tensor]:
        """Batch of scenes: left, right (B,3,H,W) float32 in [0,1]; disparity (B,H,W)
        float32 px (finite everywhere: every left pixel sees some surface); valid (B,H,W)
        bool; noc (B,H,W) bool non-occluded."""
        if len(seeds) == 0:
            raise ValueError("generate() needs at least one seed")
        scenes = [self._scene(int(seed)) for seed in seeds]
        return {key: torch.stack([s[key] for s in scenes]) for key in scenes[0]}

    def _scene(self, seed: int) -> dict[str, Tensor]:
        cfg = self.config
        generator = torch.Generator().manual_seed(seed)
        r = _Draw(generator)
        layers = _compose(r, cfg, self.frame, self._images)
        cameras, highlight = _camera(r, cfg, layers)
        windows = [self._window(layer) for layer in layers]
        disparity, owner = self._sweep(layers, windows, "left")
        source, owner_right = self._sweep(layers, windows, "right")  # x_l seen by right pixels
        x_right = self._xs - disparity  # where each left pixel lands in the right view
        nearest, _ = self._sweep(layers, windows, "noc", x_right)
        noc = (nearest <= self._xs + 1e-3) & (x_right >= 0)  # nothing in front of it

        table = torch.tensor([layer.texture for layer in layers], dtype=torch.float32,
                             device=self.device).T.contiguous()  # (rows, K)
        flags = [any(layer.texture[_R[name]] for layer in layers)
                 for name in ("st_amp", "ch_amp", "img_w", "wrap")]
        # both views in one go: the surface point each pixel sees, side by side
        where = torch.cat((self._xs.expand_as(source), source), 1)  # (H, 2W)
        owners = torch.cat((owner, owner_right), 1)
        views = self._shade(table, owners, where, flags)  # (3, H, 2W)
        if cfg.photometric:
            if highlight is not None:
                views = views + self._highlight(highlight, owners, where)
            views = self._photometry(views.view(3, cfg.height, 2, cfg.width), cameras, r)
        else:
            views = views.clamp(0, 1).view(3, cfg.height, 2, cfg.width)
        return dict(left=views[:, :, 0], right=views[:, :, 1], disparity=disparity,
                    valid=torch.isfinite(disparity), noc=noc)

    def _noise(self, r: _Draw) -> Tensor:
        """(3, H, 2, W) unit normal noise for both views: a window of a fixed pool at a
        random offset (as good as fresh noise for a sensor model, and free)."""
        H, W = self.config.height, self.config.width
        start = r.int(0, self._pool.numel() - 6 * H * W)
        return self._pool[start:start + 6 * H * W].view(3, H, 2, W)

    def _window(self, layer: _Layer) -> _Window | None:
        """Where `layer` can matter; None when its shape is off the canvas."""
        H, canvas = self.frame.height, self.frame.canvas
        s = layer.shape
        if s is None:
            x0, x1, y0, y1, pen = 0, canvas, 0, H, None
        else:
            hx, hy = s.half_extent()
            x0, x1 = max(0, math.floor(s.cx - hx)), min(canvas, math.ceil(s.cx + hx) + 1)
            y0, y1 = max(0, math.floor(s.cy - hy)), min(H, math.ceil(s.cy + hy) + 1)
            if x0 >= x1 or y0 >= y1:
                return None
            pen = torch.full((y1 - y0, x1 - x0 + 2), -_BIG, device=self.device)
            pen[:, 1:-1] = s.mask(self._xc[:, x0:x1], self._ys[y0:y1]) * _BIG - _BIG
        Y = self._ys[y0:y1] - layer.cy
        offset = layer.a + layer.c * Y
        if layer.e:
            offset = offset + layer.e * (1 - (Y / layer.r) ** 2)
        return _Window(slice(y0, y1), x0, x1, offset, pen)

    def _sweep(self, layers: list[_Layer], windows: list[_Window | None], mode: str,
               x_right: Tensor | None = None) -> tuple[Tensor, Tensor]:
        """Closest surface per pixel, over the surfaces in order (the first covers all).
        mode "left": (disparity, owner) of left pixels; "right": (x_l, owner) of right
        pixels; "noc": (largest x_l seen at x_right, -) for positions x_right (H, W)."""
        W = self.frame.width
        best = owner = None
        for k, (layer, win) in enumerate(zip(layers, windows, strict=True)):
            if win is None:
                continue
            if win.pen is None:
                cols = slice(None)
            else:  # the columns whose pixels (left) or rays (right, noc) can meet the shape
                lo, hi = {"left": (win.x0, win.x1),
                          "right": (win.x0 - layer.high - 1, win.x1 - layer.low + 1),
                          "noc": (win.x0 - layer.high - 1, win.x1 + 1)}[mode]
                lo, hi = max(0, math.floor(lo)), min(W, math.ceil(hi))
                if lo >= hi:
                    continue
                cols = slice(lo, hi)
            value = self._surface(layer, win, mode, cols, x_right)
            if best is None:
                best, owner = value, torch.zeros_like(value)
                continue
            view = best[win.rows, cols]
            if mode == "noc":
                torch.maximum(view, value, out=view)
                continue
            nearer = value > view
            torch.maximum(view, value, out=view)
            held = owner[win.rows, cols]
            held.add_((k - held).mul_(nearer))
        return best, owner.long()

    def _surface(self, layer: _Layer, win: _Window, mode: str, cols: slice,
                 x_right: Tensor | None) -> Tensor:
        """Surface `layer` on window rows x cols: its left disparity ("left") or the x_l it
        shows at right-view positions; -BIG added where its shape is absent."""
        if mode == "left":
            X = self._xs[:, cols] - layer.cx
            slope = layer.b if not layer.alpha else layer.b - layer.alpha * X
            value = win.offset + X * slope
            if win.pen is not None:  # canvas column x is pen column x - x0 + 1
                value += win.pen[:, cols.start - win.x0 + 1:cols.stop - win.x0 + 1]
            return value
        x_r = self._xs[:, cols] if mode == "right" else x_right[win.rows, cols]
        if layer.alpha:  # alpha X^2 + (1 - b) X + q = 0, the root where 1 - dd/dx > 0
            q = layer.cx - win.offset - x_r
            disc = ((1 - layer.b) ** 2 - 4 * layer.alpha * q).clamp_min_(0)
            x_l = q.mul_(-2).div_(disc.sqrt_().add_(1 - layer.b)).add_(layer.cx)
        else:
            x_l = (x_r + (win.offset - layer.b * layer.cx)).mul_(1 / (1 - layer.b))
        if win.pen is None:
            return x_l
        index = (x_l + (1.5 - win.x0)).clamp_(0, win.pen.shape[1] - 1).long()
        return x_l.add_(torch.gather(win.pen, 1, index))

    def _shade(self, table: Tensor, owner: Tensor, xs: Tensor, flags: list[bool]) -> Tensor:
        """Colour (3, H, W) of surface owner[y, x] at left-view position (xs, y)."""
        H, W = owner.shape
        flat = owner.reshape(-1)

        def rows(names: tuple[str, ...]) -> Tensor:  # those parameters, per pixel
            i = _R[names[0]]
            return table[i:i + len(names)].index_select(1, flat).view(len(names), H, W)

        p, ys = rows(_BASE), self._ys
        u = torch.addcmul(torch.addcmul(p[4], p[0], xs), p[1], ys)  # bank grid coordinates
        v = torch.addcmul(torch.addcmul(p[5], p[2], xs), p[3], ys)
        if flags[3]:
            u, v = torch.remainder(u + 1, 2) - 1, torch.remainder(v + 1, 2) - 1
        grid = torch.empty(1, H, W, 2, device=self.device)
        grid[0, :, :, 0], grid[0, :, :, 1] = u, v
        n = F.grid_sample(self._bank, grid, mode="bilinear", padding_mode="border",
                          align_corners=True)[0]  # (5, H, W)
        s = torch.addcmul(torch.addcmul((p[6:10] * n[:4]).sum(0), p[10], xs), p[11], ys)
        if flags[0]:  # stripes, optionally wavy
            amp, freq, phase, warp, sharp = rows(_STRIPES)
            s = s + amp * torch.tanh(sharp * torch.sin(freq * u + phase + warp * n[1]))
        if flags[1]:  # checker, softened
            amp, freq = rows(_CHECKER)
            s = s + amp * torch.tanh(3 * torch.sin(freq * u) * torch.sin(freq * v))
        patch = torch.addcmul(torch.sigmoid(p[12] * (n[4] - p[13])), p[14], n[0])
        rgb = torch.addcmul(p[15:18], patch, p[18:21]).mul_(s.exp())
        if flags[2] and self._atlas is not None:
            weight, scale, row, gain = rows(_IMAGE)
            th, tw = TEXTURE_TILE
            iu = _reflect(u * scale, tw - 1)
            iv = _reflect(v * scale, th - 1) + row
            height = self._atlas.shape[2]
            g = torch.stack((iu * (2 / (tw - 1)) - 1, iv * (2 / (height - 1)) - 1), -1)
            image = F.grid_sample(self._atlas, g[None], mode="bilinear", align_corners=True)[0]
            rgb = rgb + weight * (image * (gain * s.exp()) - rgb)
        return rgb

    def _highlight(self, spec: tuple, owners: Tensor, where: Tensor) -> Tensor:
        """A soft highlight on surface k that moves over it between the views (H, 2W)."""
        k, hx, hy, sigma, shift, amp_left, amp_right = spec
        W = self.frame.width
        centre = torch.full((1, 2 * W), hx, device=self.device)
        centre[:, W:] += shift
        amp = torch.full((1, 2 * W), amp_left, device=self.device)
        amp[:, W:] = amp_right
        d2 = (where - centre) ** 2 + (self._ys - hy) ** 2
        return amp * torch.exp(d2 * (-0.5 / sigma ** 2)) * (owners == k)

    def _photometry(self, views: Tensor, cameras: list[dict], r: _Draw) -> Tensor:
        """Camera of each view (3, H, 2, W): gain, gamma, vignetting, blur, sensor noise,
        8 bits."""
        def param(name: str) -> Tensor:  # (1, 1, 2, 1) or (3, 1, 2, 1) per view
            values = torch.tensor([c[name] for c in cameras], device=self.device)
            return values.T[:, None, :, None] if values.dim() == 2 else values[None, None, :, None]

        x = torch.addcmul(param("bias"), views, param("gain")).clamp_(1e-4, 1.0)
        x = torch.exp(torch.log_(x).mul_(param("gamma")))
        if any(c["vignette"] for c in cameras):
            x = x * (1 - param("vignette") * self._r2[None, :, None])
        if any(c["blur"] for c in cameras):
            x = _blur3(x, param("blur"))
        sigma = torch.addcmul(param("read"), x, param("shot"))  # read + signal-dependent noise
        x = torch.addcmul(x, self._noise(r), sigma).clamp_(0, 1)
        return x.mul_(255).round_().div_(255)  # 8-bit camera


class SyntheticDataset(torch.utils.data.Dataset):
    """Map-style view of the generator: item i is the scene with seed base_seed + i."""

    def __init__(self, config: SyntheticConfig | None = None, length: int = 10_000,
                 base_seed: int = 0, device: str | torch.device = "cpu") -> None:
        if length < 0:
            raise ValueError(f"SyntheticDataset length must be >= 0, got {length}")
        self.stereo = SyntheticStereo(config or SyntheticConfig(), device)
        self.length, self.base_seed = length, base_seed

    def __len__(self) -> int:
        return self.length

    def __getitem__(self, index: int) -> dict[str, Tensor]:
        if not 0 <= index < self.length:
            raise IndexError(f"scene {index} out of range [0, {self.length})")
        batch = self.stereo.generate([self.base_seed + index])
        return {key: value[0] for key, value in batch.items()}


def colorize_disparity(disparity: Tensor, limit: float) -> Tensor:
    """(H, W) px -> (3, H, W) in [0, 1], jet-like: far blue, near red."""
    t = (disparity / limit).clamp(0, 1) * 4
    return torch.stack([(1.5 - (t - k).abs()).clamp(0, 1) for k in (3.0, 2.0, 1.0)])


def main(argv: Sequence[str] | None = None) -> None:
    """Write example scenes as PNG (left | right | disparity, occlusions darkened) and time
    the generator: `python -m model.data.synthetic --out /tmp/synth_examples`."""
    import argparse
    import time

    from PIL import Image

    p = argparse.ArgumentParser(description=main.__doc__)
    p.add_argument("--out", default="/tmp/synth_examples")
    p.add_argument("--count", type=int, default=8)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--size", type=int, nargs=2, default=(192, 384), metavar=("H", "W"))
    p.add_argument("--texture-dir", default=None)
    p.add_argument("--benchmark", type=int, default=0, help="also time this many scenes")
    p.add_argument("--threads", type=int, default=1, help="torch threads for the timing")
    args = p.parse_args(argv)
    stereo = SyntheticStereo(SyntheticConfig(height=args.size[0], width=args.size[1],
                                             texture_dir=args.texture_dir))
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    for i in range(args.count):
        s = stereo.generate([args.seed + i])
        disp = colorize_disparity(s["disparity"][0], stereo.frame.limit)
        disp = disp * (0.35 + 0.65 * s["noc"][0].float())
        row = torch.cat([s["left"][0], s["right"][0], disp], 2)
        array = (row.permute(1, 2, 0).numpy() * 255).round().astype(np.uint8)
        Image.fromarray(array).save(out / f"scene_{args.seed + i:06d}.png")
    if args.benchmark:
        torch.set_num_threads(args.threads)
        stereo.generate([0])
        wall, cpu = time.perf_counter(), time.process_time()
        for i in range(0, args.benchmark, 8):
            stereo.generate(range(i, min(i + 8, args.benchmark)))
        wall, cpu = time.perf_counter() - wall, time.process_time() - cpu
        print(f"{args.benchmark / wall:.1f} scenes/s wall, {args.benchmark / cpu:.1f} per CPU "
              f"second, at {args.size[0]}x{args.size[1]} ({args.threads} torch threads)")


if __name__ == "__main__":
    main()
