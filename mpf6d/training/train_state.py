"""Training state for an exact resume: the process's random streams, and which of them a resumed rank takes.

``last.pt``'s ``train_state`` holds the optimiser, the schedule (:meth:`Schedule.state_dict
<mpf6d.training.schedule.Schedule.state_dict>`), the warm-up, the run's position (epoch, batch within it,
step), ``best``'s scores, the validation history, the training time, the data record and — here — the
random streams: ``rng`` (this process's, or rank 0's under DDP) and ``rng_ranks`` (every rank's, under DDP).
"""
from __future__ import annotations

import random

import numpy as np
import torch

from mpf6d.training.distributed import DistContext


def step_seed(seed: int, step: int, stream: int) -> int:
    """The seed of random stream ``stream`` at optimiser step ``step`` of a run seeded ``seed`` (streams: a
    step's chunks, the validation's draws, each rank's global stream)."""
    return (int(seed) * 2_654_435_761 + int(step) * 40_503 + int(stream) * 9_973 + 1) % (2**63 - 1)


def rank_stream_seed(seed: int, step: int, rank: int) -> int:
    """The seed of ``rank``'s global torch stream (dropout) from ``step`` on."""
    return step_seed(seed, step, 10_000 + rank)


def rng_state() -> dict:
    """This process's torch (CPU and CUDA), numpy and Python random states, as tensors and plain values
    (loadable with ``weights_only=True``)."""
    np_state = np.random.get_state()
    return {
        "torch": torch.get_rng_state(),
        "cuda": [s for s in torch.cuda.get_rng_state_all()] if torch.cuda.is_available() else [],
        "numpy": {"name": np_state[0], "keys": torch.from_numpy(np_state[1].astype(np.int64)),
                  "pos": int(np_state[2]), "has_gauss": int(np_state[3]), "cached": float(np_state[4])},
        "python": random.getstate(),
    }


def set_rng_state(state: dict) -> None:
    """Restore what :func:`rng_state` saved (CUDA streams only on as many devices as were saved)."""
    torch.set_rng_state(state["torch"])
    if state.get("cuda") and torch.cuda.is_available() and len(state["cuda"]) == torch.cuda.device_count():
        torch.cuda.set_rng_state_all(state["cuda"])
    n = state["numpy"]
    np.random.set_state((n["name"], n["keys"].numpy().astype(np.uint32), n["pos"], n["has_gauss"], n["cached"]))
    py = state["python"]
    random.setstate((py[0], tuple(py[1]), py[2]))


def rng_record(rng_ranks: list[dict] | None) -> dict:
    """The ``train_state`` keys of the random streams: every rank's (``rng_ranks``, gathered under DDP) or
    this process's."""
    if rng_ranks and len(rng_ranks) > 1:
        return {"rng": rng_ranks[0], "rng_ranks": rng_ranks}
    return {"rng": rng_state()}


def restore_rng(state: dict, ctx: DistContext, seed: int) -> None:
    """Give this rank back its streams from a ``train_state``: its own on the same world size; rank 0's
    only where the checkpoint holds no other (the other ranks then draw fresh, deterministic streams);
    on another world size a fresh stream of (seed, step, rank)."""
    same_world = int(state.get("world_size", 1)) == ctx.world_size
    if same_world and "rng_ranks" in state:  # each rank's own streams (dropout draws from them)
        set_rng_state(state["rng_ranks"][ctx.rank])
    elif same_world and ctx.is_main:
        set_rng_state(state["rng"])
    else:
        torch.manual_seed(rank_stream_seed(seed, int(state["step"]), ctx.rank))
