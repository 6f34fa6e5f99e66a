"""Batches for the training loop: a resumable, rank-sharded sampler (a resumed run draws exactly the
batches the uninterrupted one would) and the reading and moving of batches.
"""

from __future__ import annotations

import warnings
from typing import Any, Mapping

import numpy as np
import torch


class ResumableSampler:
    """Infinite stream of index batches: epoch ``e`` is ``randperm(num_samples)`` seeded by ``(seed, e)``
    (independent of the global RNG), cut to a multiple of ``world_size``; rank ``r`` takes
    ``perm[r::world_size]`` in consecutive batches, dropping the epoch's incomplete tail (so
    ``world_size`` ranks of batch ``b`` see the samples of one process of batch ``world_size * b``).
    State: ``(epoch, position)``, position = samples of the shard already consumed."""

    def __init__(self, num_samples: int, batch_size: int, *, seed: int = 0, rank: int = 0, world_size: int = 1):
        self.num_samples, self.batch_size, self.seed = int(num_samples), int(batch_size), int(seed)
        self.rank, self.world_size = rank, world_size
        self.per_rank = self.num_samples // world_size
        if self.per_rank < self.batch_size:
            raise ValueError(f"{num_samples} samples over {world_size} ranks give {self.per_rank} per rank, fewer than "
                             f"batch_size {batch_size}")
        self.epoch, self.position = 0, 0
        self._shard: torch.Tensor | None = None
        self._shard_epoch = -1

    def _epoch_shard(self, epoch: int) -> torch.Tensor:
        if self._shard_epoch != epoch:
            # SeedSequence mixes (seed, epoch) so that (seed=0, epoch=1) and (seed=1, epoch=0) differ.
            mixed = int(np.random.SeedSequence([self.seed, epoch]).generate_state(1, np.uint64)[0] >> 1)
            perm = torch.randperm(self.num_samples, generator=torch.Generator().manual_seed(mixed))
            self._shard = perm[: self.per_rank * self.world_size][self.rank :: self.world_size].clone()
            self._shard_epoch = epoch
        return self._shard

    def next_batch(self) -> torch.Tensor:
        """Indices ``(batch_size,)`` int64 of the next batch of this rank."""
        if self.position + self.batch_size > self.per_rank:
            self.epoch += 1
            self.position = 0
        idx = self._epoch_shard(self.epoch)[self.position : self.position + self.batch_size]
        self.position += self.batch_size
        return idx

    def state_dict(self) -> dict[str, int]:
        return {"epoch": self.epoch, "position": self.position, "seed": self.seed, "num_samples": self.num_samples,
                "batch_size": self.batch_size, "world_size": self.world_size}

    def load_state_dict(self, state: Mapping[str, int]) -> None:
        if int(state["num_samples"]) != self.num_samples:
            raise ValueError(f"sampler state is for {state['num_samples']} samples, the data has {self.num_samples}")
        if int(state.get("seed", self.seed)) != self.seed:
            warnings.warn(f"sampler seed changed from {state['seed']} to {self.seed}: the sample order will differ", stacklevel=2)
        self.epoch = int(state["epoch"])
        position = int(state["position"])
        old_ws = int(state.get("world_size", self.world_size))
        if old_ws != self.world_size:
            # Same global progress through the epoch, but the shards differ: not bit-exact.
            position = position * old_ws // self.world_size
            warnings.warn(f"resuming with world_size {self.world_size} instead of {old_ws}: sample order is not identical", stacklevel=2)
        self.position = min(position, self.per_rank)


def fetch_batch(data: Any, idx: torch.Tensor) -> Any:
    """``data.get_batch(idx)`` when the data set defines it; else ``data[idx]`` (a TensorDict, a
    tensor, an indexable data set); a dict of those -> a dict."""
    if hasattr(data, "get_batch"):
        return data.get_batch(idx)
    if isinstance(data, Mapping) and not hasattr(data, "batch_size"):
        return {k: fetch_batch(v, idx) for k, v in data.items()}
    return data[idx]


def _num_samples(data: Any) -> int:
    if isinstance(data, Mapping) and not hasattr(data, "batch_size"):
        return len(next(iter(data.values())))
    return len(data)


def to_device(batch: Any, device: torch.device | str, non_blocking: bool = True) -> Any:
    """Move a TensorDict / tensor / (nested) dict of tensors to ``device``."""
    if isinstance(batch, torch.Tensor) or hasattr(batch, "batch_size"):
        return batch.to(device, non_blocking=non_blocking)
    if isinstance(batch, Mapping):
        return {k: to_device(v, device, non_blocking) for k, v in batch.items()}
    return batch
