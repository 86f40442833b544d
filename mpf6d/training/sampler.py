"""Deterministic, resumable, sharded batch order.

Each epoch's order is a permutation drawn from ``(seed, epoch)`` only, padded cyclically to a whole
number of global batches (``batch_size × world_size`` frames), so every rank takes the same number of
steps. Step s of the epoch uses global positions ``[s·W·B, (s+1)·W·B)``, of which rank r takes the r-th
block of B: K ranks with batch B see exactly the frames one process with batch K·B sees. Resuming at
batch k of an epoch just starts the iteration there; nothing else has to be stored. Validation
(``pad=False``) takes every index once instead: its last batch is short.
"""
from __future__ import annotations

import math
from collections.abc import Iterator, Sequence

import torch
from torch.utils.data import Sampler

from mpf6d.data.loader import EpochIndexed  # noqa: F401 (the trainer's; it lives with the loader)


def epoch_seed(seed: int, epoch: int) -> int:
    """A per-epoch seed, distinct for distinct (seed, epoch)."""
    return (int(seed) * 1_000_003 + int(epoch) * 7_919 + 12_345) % (2**63 - 1)


class ShardedBatchSampler(Sampler[list[tuple[int, int]]]):
    """Batches of dataset indices for one rank and one epoch (see the module docstring).

    Args:
        indices: the dataset indices to draw from (e.g. all training frames minus a hold-out).
        batch_size: frames per batch on this rank.
        rank, world_size: this process in the DDP group.
        seed, epoch: determine the permutation.
        shuffle: False keeps ``indices`` order (validation).
        start_batch: skip this many batches (resume mid-epoch).
        pad: fill the last global batch up with frames from the start (training: every rank takes the same
            number of equal steps); False: the last batch is short and every index comes once
            (validation, whose sums would otherwise count the repeated frames twice).

    ``epoch`` and ``start_batch`` may be changed between iterations (one sampler serves a persistent
    DataLoader for the whole run). Batches are lists of ``(epoch, index)`` so that the epoch travels
    to the worker with each index (:class:`EpochIndexed`).
    """

    def __init__(self, indices: Sequence[int], batch_size: int, rank: int = 0, world_size: int = 1, seed: int = 0,
                 epoch: int = 0, shuffle: bool = True, start_batch: int = 0, pad: bool = True) -> None:
        if len(indices) == 0:
            raise ValueError("no frames to sample from")
        self.indices = list(indices)
        self.batch_size = batch_size
        self.rank, self.world_size = rank, world_size
        self.seed, self.epoch, self.shuffle = seed, epoch, shuffle
        self.start_batch = start_batch
        self.pad = pad

    @staticmethod
    def batches_per_epoch(n: int, batch_size: int, world_size: int) -> int:
        return max(1, math.ceil(n / (batch_size * world_size)))

    def __len__(self) -> int:
        steps = self.batches_per_epoch(len(self.indices), self.batch_size, self.world_size)
        if not self.pad:  # a rank whose share of the last step is empty takes one step fewer
            steps = min(steps, max(0, math.ceil((len(self.indices) - self.rank * self.batch_size)
                                                / (self.batch_size * self.world_size))))
        return steps - self.start_batch

    def __iter__(self) -> Iterator[list[tuple[int, int]]]:
        n = len(self.indices)
        if self.shuffle:
            g = torch.Generator().manual_seed(epoch_seed(self.seed, self.epoch))
            order = torch.randperm(n, generator=g).tolist()
        else:
            order = list(range(n))
        steps = self.batches_per_epoch(n, self.batch_size, self.world_size)
        per_step = self.batch_size * self.world_size
        if self.pad:
            order = [order[i % n] for i in range(steps * per_step)]
        for s in range(self.start_batch, steps):
            lo = s * per_step + self.rank * self.batch_size
            batch = [(self.epoch, self.indices[i]) for i in order[lo: lo + self.batch_size]]
            if batch:  # unpadded, a rank's share of the last step may be empty
                yield batch


def shard_evenly(indices: Sequence[int], rank: int, world_size: int) -> list[int]:
    """Rank ``rank``'s share of ``indices`` for validation (interleaved, no padding, no duplicates)."""
    return list(indices)[rank::world_size]
