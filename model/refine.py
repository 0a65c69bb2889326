"""Refinement of a predicted disparity by edge-aware local matching at full resolution.

The network reads 16x16 patches and its DPT head upsamples their features, so a small
model's disparity is right to a pixel or two on smooth surfaces but loose below that, and
blurred across depth edges, where its patches straddle two surfaces. Refinement keeps the
network's answer as a prior and corrects it in five steps: band search, fusion, edge
snapping, occlusion filling and textureless filling. The matching steps aggregate matching
costs with a guided filter (He et al.) whose guide is the left grey image: a pixel borrows
evidence from neighbours of its own brightness, so the two sides of an edge do not mix,
and weakly textured pixels inherit the matches of their surface.

Band search, a cost-volume filter (Hosni et al.) whose labels are offsets from the prior:

1. The right view is sampled at x - d0(x) - k for offsets k in [-radius, radius] (bicubic),
   so each candidate is the network's own disparity field shifted by a constant, and
   slanted surfaces match as well as fronto-parallel ones.
2. Each candidate's matching cost is 1 - ZNCC of grey values over a small `window` box
   (invariant to gain and offset differences between the cameras), aggregated over a
   (2 `filter_radius` + 1)^2 guided box.
3. Semi-global matching (Hirschmueller) sums the costs along the four axis paths through
   each pixel, each path paying `smooth_p1` where the offset changes by one step and
   `smooth_p2` where it changes more, so a weak or ambiguous pixel follows the correction
   of its surface. The offsets are relative to the prior, so it is the correction that is
   kept smooth, not the surface, whose shape stays the network's.
4. The lowest sum wins, refined below a step by a parabola through the aggregated costs
   beside it. A pixel keeps its disparity where that optimum is on the edge of the band
   (the true match may lie outside it), where the cost has no proper minimum (no texture
   at all) or where the match leaves the right image.

Fusion (`fuse`) then gives the pixels the network missed by more than the band a second
chance: OpenCV's SGBM searches the whole range, and a band search around its disparity
offers each pixel a second candidate, taken where its guided cost is lower by `fuse_margin`.
Given the network's uncertainty (its Laplace scale b, as the Predictor passes it), the
margin shrinks to fuse_margin * `fuse_uncertain` / b where b exceeds `fuse_uncertain` px
and the candidate lies within `fuse_within` b of the network's disparity: where the
network says it is unsure, a match its own distribution allows needs less evidence.

Offsets spread a smooth error's correction over a surface, but not across a blurred depth
edge, where the error itself jumps. Edge snapping then lets each pixel take the disparity
of a neighbour `snap` px away (left, right, up or down) where that neighbour's whole
disparity map, so shifted, explains the pair better around the pixel, by at least
`snap_margin` and for at most `snap_limit` px of change. Its per-pixel cost is the
difference of the two views' locally normalised grey values (each view normalised in its
own geometry, so a map whose values jump is not penalised for it), truncated at
`snap_cost` and aggregated over a (2 `snap_radius` + 1)^2 guided box. A pixel on the wrong
side of an edge finds the surface it belongs to one or two neighbours away. By default
(`snap_farther`) a pixel only takes a smaller disparity than its own: the network's blur
and window matching both spread the nearer surface over the farther one beside it, while
the converse move is the one occluded pixels fall for, as any nearby disparity may match
where no true match exists; on the tuning sets the nearer moves cost more than they fixed.

Occlusion filling (`occlusion`) then gives the pixels the right camera cannot see the
disparity of the background beside them, as no matching can. A pixel is taken as occluded
when two tests agree: its own map hides it (a pixel to its right lands on or behind the
same right-view spot with a larger disparity), and the right view's map, the left map
warped across and corrected by a band search of its own, disagrees with it by more than
`occlusion_tol` px. It then takes the smaller of the nearest unoccluded disparities left
and right of it on its row. Either test alone also flags pixels that are merely wrong.

Textureless filling (`flat_std`) last gives each pixel whose matching window is flat (grey
std below `flat_std`, about half a grey level: a saturated or uniformly painted area) the
harmonic interpolation of the disparities around its flat region: no match exists there,
and the network's guess, made from patches that see nothing either, was worse than the
smoothest surface that meets the region's border. That surface is right where the flat area
lies on the surfaces around it (a shadow, a patch of paint); a flat background seen past a
nearer object's edge (a clear sky) takes some of that object's disparity, which no
matching could tell apart either.

Corrections by the band search are bounded by `radius`; snapping only copies disparities
present nearby. Errors of the network beyond both are fixed only where SGBM's candidate
matches better. The uncertainty output stays the network's own. The filters run on row
bands in threads, each with the rows it needs; the semi-global paths run over the whole
image. The band's costs are kept whole: memory is two float32 images per offset (17 at
the defaults), twice over with fusion.

The defaults were chosen on warped texture photographs of the training set (also with flat
ellipses painted on them) and on synthetic scenes outside both the training and the
benchmark seeds (also cluttered ones: many thin objects and lattices, photo textures); the
model card gives the figures, and bench/default_model.py the effect on its sets.
"""

from __future__ import annotations

import dataclasses
import os
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

import cv2
import numpy as np

from .baselines import sgbm_raw


@dataclass(frozen=True)
class RefineConfig:
    radius: float = 8.0  # px searched either side of the network's disparity
    step: float = 1.0  # px between candidate offsets
    window: int = 7  # odd box side of the ZNCC matching cost, px
    filter_radius: int = 11  # guided-filter box radius of the band search, px
    filter_eps: float = 0.01  # guided-filter regulariser, a grey variance (0-1 scale)
    smooth_p1: float = 0.1  # semi-global penalty of a one-step disparity change, in cost
    smooth_p2: float = 0.5  # ... and of a larger one (0: no semi-global paths)
    snap: tuple[int, ...] = (4, 8)  # px to the neighbours whose disparity is tried; () off
    snap_farther: bool = True  # take only a neighbour's smaller (farther) disparity
    snap_radius: int = 7  # guided-filter box radius of edge snapping, px
    snap_cost: float = 2.0  # truncation of the normalised grey difference
    snap_margin: float = 0.02  # aggregated cost a neighbour's disparity must gain to be taken
    snap_limit: float = 16.0  # px: the largest change a snap may make
    flat_std: float = 0.002  # grey std (0-1 scale) over the ZNCC window below which a
    # pixel has no texture to match and is interpolated from the pixels around it (0: off)
    fuse: bool = True  # also search around SGBM's disparity and keep the better match
    fuse_margin: float = 0.2  # aggregated cost SGBM's match must gain to be taken
    fuse_uncertain: float = 2.0  # px of network uncertainty above which that margin shrinks
    # as fuse_uncertain / uncertainty (0: off) ...
    fuse_within: float = 1.5  # ... for SGBM disparities within this many uncertainties of
    # the network's
    occlusion: bool = True  # fill occluded pixels from the background beside them
    occlusion_tol: float = 2.0  # px of left-right disagreement an occluded pixel shows

    def __post_init__(self) -> None:
        if not self.radius > 0 or not self.step > 0 or self.step > self.radius:
            raise ValueError(f"refinement needs 0 < step <= radius, got step {self.step}, "
                             f"radius {self.radius}")
        if self.window < 3 or self.window % 2 == 0:
            raise ValueError(f"refinement window must be an odd number >= 3, got {self.window}")
        if self.filter_radius < 1 or self.snap_radius < 1:
            raise ValueError(f"filter_radius and snap_radius must be >= 1 px, got "
                             f"{self.filter_radius} and {self.snap_radius}")
        if self.smooth_p2 != 0 and not 0 <= self.smooth_p1 <= self.smooth_p2:
            raise ValueError(f"semi-global penalties need 0 <= smooth_p1 <= smooth_p2 (or "
                             f"smooth_p2 = 0: off), got {self.smooth_p1} and {self.smooth_p2}")
        if not self.filter_eps > 0:
            raise ValueError(f"filter_eps must be > 0, got {self.filter_eps}")
        if any(int(s) != s or s < 1 for s in self.snap):
            raise ValueError(f"snap distances must be whole px >= 1, got {self.snap}")
        if not self.occlusion_tol > 0:
            raise ValueError(f"occlusion_tol must be > 0 px, got {self.occlusion_tol}")
        if self.fuse_margin < 0:
            raise ValueError(f"fuse_margin must be >= 0, got {self.fuse_margin}")
        if self.fuse_uncertain < 0 or self.fuse_within < 0:
            raise ValueError(f"fuse_uncertain and fuse_within must be >= 0 (0: off), got "
                             f"{self.fuse_uncertain} and {self.fuse_within}")
        if self.flat_std < 0:
            raise ValueError(f"flat_std must be >= 0 (0: off), got {self.flat_std}")
        if not self.snap_cost > 0 or self.snap_margin < 0 or not self.snap_limit > 0:
            raise ValueError(f"snapping needs snap_cost > 0, snap_margin >= 0 and snap_limit > 0, "
                             f"got {self.snap_cost}, {self.snap_margin} and {self.snap_limit}")

    @property
    def offsets(self) -> np.ndarray:
        count = int(np.floor(self.radius / self.step + 1e-6))
        return (np.arange(-count, count + 1) * self.step).astype(np.float32)


def grey(image: np.ndarray) -> np.ndarray:
    """(H, W) float32 luma in [0, 1] of an (H, W, 3) RGB or (H, W) uint8 image."""
    image = np.asarray(image)
    if image.ndim == 3:
        image = cv2.cvtColor(image, cv2.COLOR_RGB2GRAY)
    return image.astype(np.float32) / 255.0


def refine_disparity(left: np.ndarray, right: np.ndarray, disparity: np.ndarray,
                     config: RefineConfig = RefineConfig(), threads: int | None = None,
                     uncertainty: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Refined (H, W) float32 disparity and the (H, W) bool mask of the pixels changed.

    left/right: the rectified pair at the disparity's size (RGB or grey uint8).
    uncertainty: the network's (H, W) Laplace scale of `disparity`, px (optional). Where it
        exceeds `fuse_uncertain`, fusion takes SGBM's match at a lower margin if it lies
        within `fuse_within` uncertainties of the network's disparity.
    threads: row bands refined at once (default: the CPUs this process may use). numpy and
        OpenCV release the GIL and each band's filters are single-threaded, so two bands
        on two cores take little more than half the time of one.
    """
    left, right = np.asarray(left), np.asarray(right)
    if left.dtype != np.uint8 or right.dtype != np.uint8:
        raise ValueError(f"refinement needs uint8 views (0-255), got {left.dtype} and "
                         f"{right.dtype}")
    L, R = grey(left), grey(right)
    d0 = np.asarray(disparity, dtype=np.float32)
    if L.shape != R.shape or L.shape != d0.shape:
        raise ValueError(f"refinement needs the pair and the disparity at one size, got "
                         f"{L.shape}, {R.shape} and {d0.shape}")
    if uncertainty is not None and np.shape(uncertainty) != d0.shape:
        raise ValueError(f"refinement needs the uncertainty at the disparity's size, got "
                         f"{np.shape(uncertainty)} and {d0.shape}")
    threads = threads or len(os.sched_getaffinity(0))
    d, cost = _band_search(L, R, d0, config, threads)
    if config.fuse:
        d = _fuse_classical(left, right, L, R, d0, d, cost, config, threads, uncertainty)
    if config.snap:
        halo = max(config.snap) + 2 * config.snap_radius + _NORM_RADIUS
        d = _in_bands(_snap_edges, halo, L, R, d, config, threads)
    if config.occlusion:
        d = _fill_occlusions(L, R, d, config, threads)
    if config.flat_std > 0:
        flat = np.sqrt(_local_mean_var(L, config.window // 2)[1]) < config.flat_std
        d = _harmonic_fill(d, flat)
    return d, d != d0


def _in_bands(stage, halo: int, L: np.ndarray, R: np.ndarray, d: np.ndarray,
              cfg: RefineConfig, threads: int) -> np.ndarray:
    """stage(L, R, d, cfg) over row bands at once, each with the `halo` rows its answer needs.

    Rectified views match row to row, so a band of both views is a valid pair: every kept
    row is computed from the same rows as in one pass over the whole image.
    """
    h = d.shape[0]
    size = -(-h // max(1, threads))
    if threads <= 1 or size < halo:
        return stage(L, R, d, cfg)

    def run(top: int) -> np.ndarray:
        bottom = min(h, top + size)
        lo, hi = max(0, top - halo), min(h, bottom + halo)
        return stage(L[lo:hi], R[lo:hi], d[lo:hi], cfg)[top - lo:bottom - lo]

    with ThreadPoolExecutor(threads) as pool:
        return np.concatenate(list(pool.map(run, range(0, h, size))))


def _box(a: np.ndarray, radius: int) -> np.ndarray:
    side = 2 * radius + 1
    return cv2.boxFilter(a, -1, (side, side), borderType=cv2.BORDER_REFLECT)


def _local_mean_var(image: np.ndarray, radius: int) -> tuple[np.ndarray, np.ndarray]:
    """Mean and variance over the (2 radius + 1)^2 box around each pixel."""
    mean = _box(image, radius)
    return mean, np.maximum(_box(image * image, radius) - mean * mean, 0.0)


class _GuidedFilter:
    """He et al.'s guided filter with a grey guide, its guide-only terms computed once."""

    def __init__(self, guide: np.ndarray, radius: int, eps: float) -> None:
        self.guide, self.radius = guide, radius
        self.mean = _box(guide, radius)
        self.var = _box(guide * guide, radius)
        self.var -= self.mean * self.mean
        self.var += eps

    def __call__(self, p: np.ndarray) -> np.ndarray:
        """mean(a) I + mean(b), with a = cov(I, p) / (var(I) + eps), b = mean(p) - a mean(I)."""
        r = self.radius
        mean_p = _box(p, r)
        a = _box(self.guide * p, r)
        a -= self.mean * mean_p
        a /= self.var
        mean_p -= a * self.mean  # now b
        out = _box(a, r)
        out *= self.guide
        out += _box(mean_p, r)
        return out


def _put(dst: np.ndarray, src: np.ndarray | float, where: np.ndarray) -> None:
    """dst[where] = src, in place: OpenCV's masked copy runs at the same speed for any
    mask, numpy's slows several times on a scattered one."""
    if not isinstance(src, np.ndarray):
        src = np.full(dst.shape, src, dtype=dst.dtype)
    cv2.copyTo(src, where.view(np.uint8), dst)


def _pixel_grid(shape: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    h, w = shape
    xs = np.broadcast_to(np.arange(w, dtype=np.float32), (h, w))
    ys = np.broadcast_to(np.arange(h, dtype=np.float32)[:, None], (h, w))
    return xs, np.ascontiguousarray(ys)


def _sample(image: np.ndarray, x: np.ndarray, ys: np.ndarray) -> np.ndarray:
    return cv2.remap(image, x, ys, cv2.INTER_CUBIC, borderMode=cv2.BORDER_REPLICATE)


def _band_costs(L: np.ndarray, R: np.ndarray, d0: np.ndarray, cfg: RefineConfig) -> np.ndarray:
    """(H, W, offsets) guided-filtered 1 - ZNCC of each offset from d0 in the band."""
    zr = cfg.window // 2
    guided = _GuidedFilter(L, cfg.filter_radius, cfg.filter_eps)
    xs, ys = _pixel_grid(d0.shape)
    base = xs - d0  # where the network's own disparity lands in the right view
    mean_l, var_l = _local_mean_var(L, zr)
    offsets = cfg.offsets
    volume = np.empty(d0.shape + (len(offsets),), dtype=np.float32)
    for i, k in enumerate(offsets):
        x_right = base - k
        shifted = _sample(R, x_right, ys)
        mean_r = _box(shifted, zr)
        cov = _box(L * shifted, zr)
        cov -= mean_l * mean_r
        norm = _box(shifted * shifted, zr)
        norm -= mean_r * mean_r
        np.maximum(norm, 0.0, out=norm)
        norm *= var_l
        norm += 1e-8
        np.sqrt(norm, out=norm)
        cost = 1.0 - cov / norm
        np.minimum(cost, 1.0, out=cost)  # anti-correlation is no worse than none
        cost[x_right < 0] = 1.0  # off the right image
        volume[..., i] = guided(cost)
    return volume


def _band_search(L: np.ndarray, R: np.ndarray, d0: np.ndarray, cfg: RefineConfig,
                 threads: int = 1) -> tuple[np.ndarray, np.ndarray]:
    """The best offset from d0 in the band, by guided-filtered 1 - ZNCC (summed along four
    semi-global paths when `smooth_p2` > 0), refined below a step by a parabola; and the
    guided-filtered cost of that offset (inf where the pixel kept d0)."""
    costs = _in_bands(_band_costs, cfg.window // 2 + 2 * cfg.filter_radius, L, R, d0, cfg, threads)
    scores = costs
    if cfg.smooth_p2 > 0:
        scores = _semi_global(costs, cfg.smooth_p1, cfg.smooth_p2)
    offsets = cfg.offsets
    best = np.argmin(scores, axis=-1)
    inner = np.clip(best, 1, len(offsets) - 2)[..., None]
    c_minus, c_best, c_plus = (np.take_along_axis(costs, inner + o, -1)[..., 0] for o in (-1, 0, 1))
    curvature = c_minus - 2 * c_best + c_plus  # > 0 at a proper minimum
    peaked = (best > 0) & (best < len(offsets) - 1) & (curvature > 1e-6)
    delta = np.where(peaked, 0.5 * (c_minus - c_plus) / np.where(peaked, curvature, 1.0), 0.0)
    refined = d0 + offsets[best] + np.clip(delta, -0.5, 0.5) * cfg.step
    accepted = peaked & (_pixel_grid(d0.shape)[0] - refined >= 0)
    cost = np.where(accepted, np.take_along_axis(costs, best[..., None], -1)[..., 0], np.inf)
    return np.where(accepted, refined, d0).astype(np.float32), cost


def _fuse_classical(left: np.ndarray, right: np.ndarray, L: np.ndarray, R: np.ndarray,
                    d0: np.ndarray, d: np.ndarray, cost: np.ndarray, cfg: RefineConfig,
                    threads: int, uncertainty: np.ndarray | None = None) -> np.ndarray:
    """d, with the pixels where a band search around SGBM's disparity matches better.

    SGBM searches the whole disparity range, so it finds matches the network missed by
    more than the band; its answers are only candidates, each band-searched like the
    network's and taken where its guided cost is lower by `fuse_margin` and it differs by
    more than a pixel. Pixels SGBM left without a unique match offer nothing.

    Where the network says it is unsure (uncertainty b above `fuse_uncertain` px) and the
    candidate lies within `fuse_within` b of the network's own disparity, that is, where
    the network's Laplace distribution still allows it, the margin shrinks to
    fuse_margin * fuse_uncertain / b.
    """
    classical = sgbm_raw(left, right, 1.25 * float(d0.max()) + 8.0)
    valid = np.isfinite(classical)
    if not valid.any():
        return d
    candidate, candidate_cost = _band_search(L, R, np.where(valid, classical, d0), cfg, threads)
    margin: np.ndarray | float = cfg.fuse_margin
    if uncertainty is not None and cfg.fuse_uncertain > 0 and cfg.fuse_within > 0:
        b = np.maximum(np.asarray(uncertainty, dtype=np.float32), 1e-6)
        allowed = np.abs(candidate - d0) <= cfg.fuse_within * b
        margin = np.where(allowed, cfg.fuse_margin * np.minimum(1.0, cfg.fuse_uncertain / b),
                          cfg.fuse_margin)
    better = valid & (candidate_cost < cost - margin) & (np.abs(candidate - d) > 1.0)
    return np.where(better, candidate, d)


def _semi_global(costs: np.ndarray, p1: float, p2: float) -> np.ndarray:
    """Costs summed along the four axis paths of semi-global matching (Hirschmueller).

    Along a path each pixel adds the cheapest way to arrive from the previous one: the same
    offset for free, one step more or less for `p1`, any other for `p2`. The labels are
    offsets from the network's own disparity, so what is kept smooth is the correction,
    and the surfaces keep the shape the network gave them.
    """
    total = np.zeros_like(costs)
    _paths_along_rows(costs, total, p1, p2)
    _paths_along_rows(costs.transpose(1, 0, 2), total.transpose(1, 0, 2), p1, p2)
    return total


def _paths_along_rows(costs: np.ndarray, total: np.ndarray, p1: float, p2: float) -> None:
    """total += the forward and the backward path costs along axis 1 of (rows, steps, N).

    Both directions advance together, stacked as one (2 rows, N) array, to halve the
    number of small numpy calls that make up the cost of the loop.
    """
    rows, steps, _ = costs.shape
    path = np.concatenate([costs[:, 0], costs[:, -1]])
    total[:, 0] += path[:rows]
    total[:, -1] += path[rows:]
    current = np.empty_like(path)
    for x_f in range(1, steps):
        x_b = steps - 1 - x_f
        floor = path.min(axis=1, keepdims=True)
        current[:, 0], current[:, -1] = path[:, 1], path[:, -2]
        np.minimum(path[:, :-2], path[:, 2:], out=current[:, 1:-1])
        current += p1
        np.minimum(current, path, out=current)
        floor += p2
        np.minimum(current, floor, out=current)
        floor -= p2
        current -= floor
        current[:rows] += costs[:, x_f]
        current[rows:] += costs[:, x_b]
        total[:, x_f] += current[:rows]
        total[:, x_b] += current[rows:]
        path, current = current, path


_NORM_RADIUS = 3  # px: the box of the local normalisation used by snapping


def _normalised(image: np.ndarray, radius: int = _NORM_RADIUS, eps: float = 1e-4) -> np.ndarray:
    """Grey values less their local mean, over their local std: gain and offset free."""
    mean, var = _local_mean_var(image, radius)
    return (image - mean) / np.sqrt(var + eps)


def _shifted(d: np.ndarray, dy: int, dx: int) -> np.ndarray:
    """d moved so that pixel (y, x) holds d(y + dy, x + dx); edges repeat."""
    h, w = d.shape
    rows = np.clip(np.arange(h) + dy, 0, h - 1)
    cols = np.clip(np.arange(w) + dx, 0, w - 1)
    return d[rows[:, None], cols[None, :]]


def _snap_edges(L: np.ndarray, R: np.ndarray, d: np.ndarray, cfg: RefineConfig) -> np.ndarray:
    """Each pixel takes the neighbour's disparity whose shifted map matches best around it."""
    guided = _GuidedFilter(L, cfg.snap_radius, cfg.filter_eps)
    xs, ys = _pixel_grid(d.shape)
    left_n, right_n = _normalised(L), _normalised(R)

    def cost(candidate: np.ndarray) -> np.ndarray:
        x_right = xs - candidate
        diff = np.abs(left_n - _sample(right_n, x_right, ys))
        np.minimum(diff, cfg.snap_cost, out=diff)
        diff[x_right < 0] = cfg.snap_cost
        return guided(diff)

    out, lowest = d.copy(), cost(d)
    for s in cfg.snap:
        for dy, dx in ((0, -s), (0, s), (-s, 0), (s, 0)):
            candidate = _shifted(d, dy, dx)
            c = cost(candidate)
            better = (c < lowest - cfg.snap_margin) & (np.abs(candidate - d) <= cfg.snap_limit)
            if cfg.snap_farther:
                better &= candidate < d
            _put(out, candidate, better)
            _put(lowest, c, better)
    return out


def _mirror(a: np.ndarray) -> np.ndarray:
    return np.ascontiguousarray(a[:, ::-1])


def _fill_occlusions(L: np.ndarray, R: np.ndarray, d: np.ndarray, cfg: RefineConfig,
                     threads: int) -> np.ndarray:
    """d with the pixels both tests call occluded given their row's background disparity."""
    # The right view's map: d warped across, then corrected by the band search as a left
    # map of the mirrored pair (mirrored, the right view is the left one of a rectified
    # pair). Semi-global paths would cost as much again and change no decision here.
    prior = _mirror(_warp_to_right(d))
    no_paths = dataclasses.replace(cfg, smooth_p2=0.0)
    d_right = _mirror(_band_search(_mirror(R), _mirror(L), prior, no_paths, threads)[0])
    xs, ys = _pixel_grid(d.shape)
    x_right = xs - d
    seen = cv2.remap(d_right, x_right, ys, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT,
                     borderValue=-np.inf)  # spots off the right image disagree
    occluded = (np.abs(seen - d) > cfg.occlusion_tol) & _hidden(d)
    return _fill_from_row(d, occluded)


def _hidden(d: np.ndarray, tol: float = 0.5) -> np.ndarray:
    """Pixels whose right-view spot some pixel to their right lands on, or left of, by at
    least `tol` px: in front of them, so the right camera cannot see them."""
    landing = _pixel_grid(d.shape)[0] - d
    nearest = np.minimum.accumulate(landing[:, ::-1], axis=1)[:, ::-1]  # min over x' >= x
    hidden = np.zeros(d.shape, dtype=bool)
    hidden[:, :-1] = nearest[:, 1:] <= landing[:, :-1] - tol
    return hidden


def _warp_to_right(d: np.ndarray) -> np.ndarray:
    """The left map seen from the right camera: each pixel moves to x - d, the nearest
    (largest disparity) wins, and spots no pixel lands on take their row's background
    (the left map's own values on a row where no pixel lands at all)."""
    h, w = d.shape
    target = np.rint(_pixel_grid(d.shape)[0] - d).astype(np.intp)
    inside = (target >= 0) & (target < w)
    rows = np.broadcast_to(np.arange(h)[:, None], (h, w))
    out = np.full(d.shape, -np.inf, dtype=np.float32)
    np.maximum.at(out, (rows[inside], target[inside]), d[inside])
    out = _fill_from_row(out, ~np.isfinite(out))
    np.copyto(out, d, where=~np.isfinite(out))
    return out


def _fill_from_row(d: np.ndarray, holes: np.ndarray) -> np.ndarray:
    """d with each hole given the smaller of the nearest non-hole values left and right of
    it on its row (the one side there is at a row's end; rows of holes keep d)."""
    h, w = d.shape
    columns = np.broadcast_to(np.arange(w), (h, w))
    left = np.where(holes, -1, columns)
    np.maximum.accumulate(left, axis=1, out=left)
    right = np.where(holes, w, columns)
    right = np.minimum.accumulate(right[:, ::-1], axis=1)[:, ::-1]
    from_left = np.where(left >= 0, np.take_along_axis(d, np.maximum(left, 0), 1), np.inf)
    from_right = np.where(right < w, np.take_along_axis(d, np.minimum(right, w - 1), 1), np.inf)
    fill = np.minimum(from_left, from_right)
    keep = ~holes | ~np.isfinite(fill)
    return np.where(keep, d, fill).astype(np.float32)


_DIRECT_SOLVE_LIMIT = 100_000  # unknowns solved directly; above, coarse to fine


def _harmonic_fill(d: np.ndarray, holes: np.ndarray) -> np.ndarray:
    """d with the holes solved for Laplace's equation, the other pixels held fixed.

    Each hole becomes the mean of its four neighbours (those inside the image), so a
    textureless region takes the smoothest surface that meets the disparities along its
    border. A region no fixed pixel borders (an image with no texture at all) keeps d.
    Up to `_DIRECT_SOLVE_LIMIT` holes the sparse system is solved directly (0.2 s for
    54,000); beyond, where a direct solve's time and memory grow fast (13 s and 1.7 GB for
    a million), the half-resolution problem's answer starts conjugate gradients.
    """
    import scipy.sparse  # here, not at the top: 0.3 s that every other import would pay
    import scipy.sparse.linalg

    count, labels = cv2.connectedComponents(holes.view(np.uint8), connectivity=4)
    border = cv2.dilate((~holes).view(np.uint8), cv2.getStructuringElement(cv2.MORPH_CROSS, (3, 3)))
    bordered = np.zeros(count, dtype=bool)
    bordered[labels[holes & border.view(bool)]] = True
    holes = holes & bordered[labels]
    ys, xs = np.nonzero(holes)
    n = len(ys)
    if n == 0:
        return d
    h, w = d.shape
    index = np.full(d.shape, -1, dtype=np.int64)
    index[ys, xs] = np.arange(n)
    diagonal = np.zeros(n)
    rhs = np.zeros(n)
    rows, cols = [np.arange(n)], [np.arange(n)]
    for dy, dx in ((0, 1), (0, -1), (1, 0), (-1, 0)):
        inside = np.flatnonzero((ys + dy >= 0) & (ys + dy < h) & (xs + dx >= 0) & (xs + dx < w))
        ny, nx = ys[inside] + dy, xs[inside] + dx
        diagonal[inside] += 1
        neighbour = index[ny, nx]
        free = neighbour >= 0
        rows.append(inside[free])
        cols.append(neighbour[free])
        rhs += np.bincount(inside[~free], weights=d[ny[~free], nx[~free]], minlength=n)
    values = np.concatenate([diagonal] + [np.full(len(r), -1.0) for r in rows[1:]])
    laplacian = scipy.sparse.coo_matrix((values, (np.concatenate(rows), np.concatenate(cols))),
                                        shape=(n, n))
    out = d.copy()
    if n <= _DIRECT_SOLVE_LIMIT:
        out[ys, xs] = scipy.sparse.linalg.spsolve(laplacian.tocsc(), rhs,
                                                  permc_spec="MMD_AT_PLUS_A")
        return out
    start = cv2.resize(_harmonic_fill(*_halved(d, holes)), (w, h), interpolation=cv2.INTER_LINEAR)
    out[ys, xs], _ = scipy.sparse.linalg.cg(laplacian.tocsr(), rhs, x0=start[ys, xs].astype(float),
                                            rtol=1e-4, maxiter=40)
    return out


def _halved(d: np.ndarray, holes: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The problem at half resolution: a coarse pixel is a hole where its whole 2x2 block
    is, and otherwise holds the mean of the block's fixed values."""
    size = ((d.shape[1] + 1) // 2, (d.shape[0] + 1) // 2)
    weight = cv2.resize((~holes).astype(np.float32), size, interpolation=cv2.INTER_AREA)
    fixed_values = np.where(holes, 0.0, d).astype(np.float32)
    total = cv2.resize(fixed_values, size, interpolation=cv2.INTER_AREA)
    coarse_holes = weight == 0
    return (total / np.where(coarse_holes, 1.0, weight)).astype(np.float32), coarse_holes
