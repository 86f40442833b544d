"""The DataLoaders of training and validation: workers that live for the whole run.

A worker is started from a fork server (a fork of a process whose OpenCV / OpenMP pools ran can
deadlock), which imports once every module a worker unpickles (:func:`worker_modules`); the sampler's
epoch and start batch are updated in place between passes, and the epoch reaches the workers with each
index (:class:`~mpf6d.data.loader.EpochIndexed`).
"""
from __future__ import annotations

import sys

import torch
from torch.utils.data import DataLoader

from mpf6d.data.batch import collate_frames
from mpf6d.data.loader import EpochIndexed, worker_context
from mpf6d.training.config import TrainConfig
from mpf6d.training.sampler import ShardedBatchSampler, epoch_seed


def worker_init(worker_id: int) -> None:
    """One thread each: the workers are the parallelism (OpenCV / torch would start one per core)."""
    import cv2

    cv2.setNumThreads(1)  # (torch already runs one thread per DataLoader worker)


def worker_modules(*datasets: object) -> list[str]:
    """Modules of everything the loaders' workers unpickle (``datasets``: the training and validation sets;
    None left out), for the fork server to import once; a validation loader starting after the server
    needs its modules there too. And every mpf6d module this process has: a worker started from a
    console script re-runs the script (``from mpf6d.cli.main import main``) before it unpickles anything."""
    objs = [EpochIndexed, collate_frames, worker_init, *datasets]
    mods = [o.__module__ for o in objs if o is not None]  # an instance's is its class's
    return mods + sorted(m for m in sys.modules if m == "mpf6d" or m.startswith("mpf6d."))


def run_loader(dataset, batch_sampler: ShardedBatchSampler, t: TrainConfig, device: torch.device,
               modules: list[str]) -> DataLoader:
    """A DataLoader of ``dataset`` in ``batch_sampler``'s batches with ``train.workers`` persistent
    workers (0: in this process), ``modules`` preloaded by their fork server (:func:`worker_modules`)."""
    w = t.workers
    return DataLoader(EpochIndexed(dataset), batch_sampler=batch_sampler, collate_fn=collate_frames,
                      num_workers=w, worker_init_fn=worker_init if w > 0 else None,
                      multiprocessing_context=worker_context("forkserver", modules) if w > 0 else None,
                      persistent_workers=w > 0, pin_memory=device.type == "cuda",
                      prefetch_factor=t.prefetch_factor if w > 0 else None,
                      generator=torch.Generator().manual_seed(epoch_seed(t.seed, 0)))
