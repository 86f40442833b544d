"""``make_loader``: the DataLoader of training and evaluation, sharded per rank, seeded per worker."""
from __future__ import annotations

import multiprocessing
import random
from collections.abc import Sequence

import cv2
import numpy as np
import torch
from torch.utils.data import DataLoader, Dataset, DistributedSampler

from mpf6d.data.batch import collate_frames


class EpochIndexed(Dataset):
    """A dataset addressed by ``(epoch, index)``: tells the wrapped dataset the epoch (``set_epoch``,
    e.g. :meth:`mpf6d.data.TrainingDataset.set_epoch`) before loading ``index``, inside the worker. So
    DataLoader workers can persist across epochs and still draw each epoch's augmentation."""

    def __init__(self, dataset: Dataset) -> None:
        self.dataset = dataset

    def __len__(self) -> int:
        return len(self.dataset)

    def __getitem__(self, key: tuple[int, int]):
        epoch, index = key
        if hasattr(self.dataset, "set_epoch"):
            self.dataset.set_epoch(epoch)
        return self.dataset[index]


class ShardSampler(DistributedSampler):
    """``DistributedSampler`` whose epoch advances by itself at every new pass, yielding ``(epoch, index)``
    keys of an :class:`EpochIndexed` dataset.

    Each rank gets a disjoint ``1 / world_size`` share of the (shuffled) indices; the order changes
    every epoch without the caller having to remember ``set_epoch`` (calling it still works, e.g. to
    resume at a given epoch). All ranks advance together since they iterate the same number of times.
    The epoch travels with each index, so that persistent workers draw each epoch's augmentation.
    """

    def __iter__(self):
        epoch = self.epoch
        indices = list(super().__iter__())
        self.epoch += 1
        return iter([(epoch, i) for i in indices])


# Modules the fork server imports once, so that each worker starts in a fraction of a second.
_PRELOAD = ["torch", "cv2", "numpy", "mpf6d.data"]


def _context(name: str, preload: Sequence[str] = ()) -> multiprocessing.context.BaseContext:
    """The multiprocessing context of the workers.

    ``fork`` from a process whose OpenCV or OpenMP thread pools have run can deadlock the child (we
    measured it: a worker hung in OpenCV's pool after a fork). ``forkserver`` forks the workers from a
    clean single-threaded server that imported only :data:`_PRELOAD` and ``preload``: safe, and ~0.3 s
    a worker once the server runs (the server itself starts in a few seconds, once per program).

    ``preload`` names the modules of everything the workers unpickle (dataset classes, wrappers). The
    server imports them when it starts, so a worker started later (a validation loader's, minutes
    into a run) imports nothing from disk: an edit of the source tree in the meantime cannot mix
    two versions of the package in it. The list takes effect only before the server's first start
    (once per program), so pass every module a later loader will need. The server is started here
    (and waited for: ~0.3 s once it runs), not at the first batch, so that it imports the tree as it is
    when the loader is made.
    """
    ctx = multiprocessing.get_context(name)
    if name == "forkserver":
        ctx.set_forkserver_preload(list(dict.fromkeys([*_PRELOAD, *preload])))
        # a first (empty) process waits for the server to have imported its preload
        probe = ctx.Process(target=_nothing, daemon=True)
        probe.start()
        probe.join(timeout=300)
        if probe.exitcode != 0:
            raise RuntimeError(f"the DataLoader workers' fork server did not start (probe exit code "
                               f"{probe.exitcode}); set train.workers=0 to load in the training process")
    return ctx


def _nothing() -> None:
    """The fork server's start-up probe."""


worker_context = _context  # public name: the trainer starts its own loaders' workers the same way


def _worker_init(worker_id: int) -> None:
    # One thread per worker: the workers are the parallelism (OpenCV would start one thread per core
    # in each of them; safe here since the worker was not forked from a process with a running pool).
    # Seed the global generators too, for any library that uses them.
    cv2.setNumThreads(1)
    seed = torch.initial_seed() % 2**32
    np.random.seed(seed)
    random.seed(seed)


def make_loader(
    dataset: Dataset,
    batch_size: int,
    shuffle: bool,
    workers: int,
    seed: int,
    rank: int = 0,
    world_size: int = 1,
    *,
    drop_last: bool = False,
    pin_memory: bool | None = None,
    prefetch_factor: int = 4,
    persistent_workers: bool = True,
    start_method: str = "forkserver",
) -> DataLoader:
    """A DataLoader of :class:`FrameBatch` over ``dataset`` (a :class:`mpf6d.data.TrainingDataset`).

    Args:
        batch_size: frames per batch (per rank).
        shuffle: reshuffle every epoch (the order depends only on ``seed`` and the epoch).
        workers: DataLoader worker processes (0 = load in the calling process).
        seed: seeds the shuffling and, through the loader's generator, every worker's augmentation stream
            (a :class:`~mpf6d.data.TrainingDataset`'s own: each frame's from (its seed, the epoch, the index),
            the epoch the sampler's, passed to the workers with each index).
        rank, world_size: this process's shard (DDP); each rank reads a disjoint share of the frames.
        drop_last: drop the last incomplete batch and, across ranks, the uneven tail of the frames;
            without it the shards are padded by repeating a few frames so every rank has the same count
            (for an exact evaluation over several ranks, score the union of unique ``batch.index``).
        pin_memory: page-locked batches for fast host→GPU copies (default: when CUDA is available).
        prefetch_factor: batches each worker prepares ahead.
        persistent_workers: keep the workers alive between epochs (no re-fork cost per epoch).
        start_method: how workers start (``forkserver``, ``spawn`` or ``fork``; see :func:`_context`).
            With ``forkserver``/``spawn`` a script that calls this must guard its entry point with
            ``if __name__ == "__main__":``.
    """
    sampler = ShardSampler(dataset, num_replicas=world_size, rank=rank, shuffle=shuffle, seed=seed,
                           drop_last=drop_last)
    generator = torch.Generator()
    generator.manual_seed(seed * 1000 + rank)
    kwargs = {}
    if workers > 0:
        kwargs = {"prefetch_factor": prefetch_factor, "persistent_workers": persistent_workers,
                  "multiprocessing_context": _context(start_method)}
    return DataLoader(
        EpochIndexed(dataset),  # the sampler's epoch reaches the workers with each index
        batch_size=batch_size,
        sampler=sampler,
        num_workers=workers,
        collate_fn=collate_frames,
        pin_memory=torch.cuda.is_available() if pin_memory is None else pin_memory,
        drop_last=drop_last,
        worker_init_fn=_worker_init,
        generator=generator,
        **kwargs,
    )
