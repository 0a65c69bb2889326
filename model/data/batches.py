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

import numpy as np
import torch
from torch import Tensor

from .augment import AugmentConfig, Augmentor, to_tensors
from .datasets import open_dataset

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
    other SyntheticConfig settings (layers, thin and holed shapes, photo-texture share...)."""

    def __init__(self, crop: tuple[int, int], plan: BatchPlan, device: torch.device,
                 texture_dir: str | None = None, max_disparity: float | None = None,
                 scenes: dict | None = None) -> None:
        from .synthetic import SyntheticConfig, SyntheticStereo

        config = SyntheticConfig(height=crop[0], width=crop[1], texture_dir=texture_dir,
                                 max_disparity=max_disparity, **(scenes or {}))
        self.generator = SyntheticStereo(config, device=device)
        self.plan = plan

    def _seed(self, sample_id: int) -> int:
        return (self.plan.seed * 7_919_993 + sample_id) % HELD_OUT_SEED

    def _generate(self, seeds: list[int]) -> dict[str, Tensor]:
        if self.generator.device.type != "cpu":
            return self.generator.generate(seeds)
        with single_thread():
            return self.generator.generate(seeds)

    def __call__(self, step: int) -> dict[str, Tensor]:
        return self._generate([self._seed(i) for i in self.plan.sample_ids(step)])

    def held_out(self, count: int, start: int = 0) -> dict[str, Tensor]:
        """Scenes never used for training (seeds >= HELD_OUT_SEED)."""
        return self._generate([HELD_OUT_SEED + start + i for i in range(count)])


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
