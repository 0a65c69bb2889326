"""Training batches as a pure function of the step, so a resumed run sees the same data.

`SyntheticBatches` renders scenes whose seeds are derived from (step, rank, sample);
`DatasetBatches` reads a real dataset through the augmentation, with a per-epoch seeded
permutation and per-sample augmentation seeds. Both return dicts of tensors:
left/right (B, 3, H, W) in [0, 1], disparity (B, H, W) px (+inf unknown), valid (B, H, W).
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
import torch
from torch import Tensor

from .augment import AugmentConfig, Augmentor, to_tensors
from .datasets import open_dataset

if TYPE_CHECKING:
    from .synthetic import SyntheticStereo

# Validation scenes use seeds from here on; training seeds stay far below it.
HELD_OUT_SEED = 1_000_000_000


@dataclass(frozen=True)
class BatchPlan:
    batch_size: int
    seed: int = 0
    rank: int = 0
    world_size: int = 1

    def sample_ids(self, step: int) -> list[int]:
        """Global ids of this rank's samples at `step` (distinct across steps and ranks)."""
        first = (step * self.world_size + self.rank) * self.batch_size
        return list(range(first, first + self.batch_size))


@contextlib.contextmanager
def single_thread() -> Iterator[None]:
    """Render on one thread: the generator's many small ops lose more to thread
    contention than they gain (measured: 3.6 vs ~55 scenes/s at 192x384 on 2 cores)."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(threads)


class SyntheticBatches:
    """Procedural scenes from model.data.synthetic at the training crop; `scenes` overrides
    other SyntheticConfig settings (layers, thin and holed shapes, photo-texture share...),
    or, as a list of such overrides, mixes scenes of each (`synthetic.scene_mixture`)."""

    def __init__(self, crop: tuple[int, int], plan: BatchPlan, device: torch.device,
                 texture_dir: str | None = None, max_disparity: float | None = None,
                 scenes: dict | list[dict] | None = None) -> None:
        from .synthetic import SyntheticConfig, SyntheticStereo, scene_mixture

        base = dict(height=crop[0], width=crop[1], texture_dir=texture_dir,
                    max_disparity=max_disparity)
        first, *rest = [SyntheticConfig(**base, **part) for part in scene_mixture(scenes)]
        generator = SyntheticStereo(first, device=device)
        self.generators = [generator, *(generator.variant(config) for config in rest)]
        self.plan = plan

    def _seed(self, sample_id: int) -> int:
        return (self.plan.seed * 7_919_993 + sample_id) % HELD_OUT_SEED

    def _render(self, generator: SyntheticStereo, seeds: list[int]) -> dict[str, Tensor]:
        if generator.device.type != "cpu":
            return generator.generate(seeds)
        with single_thread():
            return generator.generate(seeds)

    def _generate(self, ids: list[int], seeds: list[int]) -> dict[str, Tensor]:
        """Scene j from seeds[j], by the mixture component ids[j] mod the components."""
        n = len(self.generators)
        groups = [[j for j, i in enumerate(ids) if i % n == c] for c in range(n)]
        parts = [self._render(generator, [seeds[j] for j in group])
                 for generator, group in zip(self.generators, groups, strict=True) if group]
        if len(parts) == 1:
            return parts[0]
        order = torch.tensor([j for group in groups for j in group])
        back = torch.empty_like(order)
        back[order] = torch.arange(len(order))  # batch position -> row of the concatenation
        return {key: torch.cat([p[key] for p in parts])[back.to(parts[0][key].device)]
                for key in parts[0]}

    def __call__(self, step: int) -> dict[str, Tensor]:
        ids = self.plan.sample_ids(step)
        return self._generate(ids, [self._seed(i) for i in ids])

    def held_out(self, count: int, start: int = 0) -> dict[str, Tensor]:
        """Scenes never used for training (seeds >= HELD_OUT_SEED)."""
        ids = list(range(start, start + count))
        return self._generate(ids, [HELD_OUT_SEED + i for i in ids])


class DatasetBatches:
    """A real dataset layout read through the training augmentation."""

    def __init__(self, name: str, root: str, crop: tuple[int, int], plan: BatchPlan) -> None:
        self.dataset = open_dataset(name, root)
        self.augment = Augmentor(AugmentConfig(crop=crop))
        self.plan = plan
        self._epoch, self._order = -1, np.arange(0)

    def _index(self, sample_id: int) -> int:
        epoch, pos = divmod(sample_id, len(self.dataset))
        if epoch != self._epoch:
            self._epoch = epoch
            self._order = np.random.default_rng((self.plan.seed, epoch)).permutation(
                len(self.dataset))
        return int(self._order[pos])

    def __call__(self, step: int) -> dict[str, Tensor]:
        samples = []
        for sample_id in self.plan.sample_ids(step):
            rng = np.random.default_rng((self.plan.seed, sample_id))
            samples.append(to_tensors(self.augment(self.dataset[self._index(sample_id)], rng)))
        return {k: torch.stack([s[k] for s in samples])
                for k in ("left", "right", "disparity", "valid")}
