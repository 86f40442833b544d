"""DDP on CPU (gloo, two processes) takes exactly the step of one process with the doubled batch.

Why the comparison can be exact: (1) the sampler gives rank r the r-th block of each global batch, and
one process with batch 2B and ``grad_accumulation=2`` runs the same two blocks as its two chunks;
(2) every random draw of a step (cloud points, model points, translation noise) comes from a generator
seeded by (seed, step, global chunk index), and augmentation by (seed, epoch, frame), so both set-ups
draw the same numbers; (3) BatchNorm normalises each forward's frames: per rank under DDP, per chunk in
the single process, i.e. the same frames; (4) DDP averages the ranks' gradients, accumulation averages
the chunks'. Only dropout uses the global RNG (a per-rank stream), so it is off here, and BN running
statistics (buffers, broadcast from rank 0 by DDP) are not compared with the single process — parameters are;
validation takes rank 0's on every rank (the second test).
"""
from __future__ import annotations

import os
import socket

import pytest
import torch
import torch.multiprocessing as mp

from mpf6d.config import load_config
from mpf6d.models import build_model
from mpf6d.training.distributed import setup_distributed, teardown_distributed
from mpf6d.training.trainer import Trainer, plan_run
from train_data import write_bop
from train_fast import FAST, one_thread  # noqa: F401 (fixture)

pytestmark = pytest.mark.usefixtures("one_thread")

STEPS = 3
OVER = FAST + ["model.norm=batch", "model.seg_dropout=0.0", "train.epochs=20", "train.val_every=20",
               f"train.max_steps={STEPS}", "train.augment=true", "train.translation_noise=0.03",
               "train.ema_decay=0.5"]  # the weights' average: each rank keeps its own, the same on every rank


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _run(data, out, overrides, result_path) -> None:
    ctx = setup_distributed("cpu")
    try:
        cfg = load_config("small", OVER + overrides)
        plan = plan_run(cfg, data, out, split="train_synth")
        trainer = Trainer(plan, ctx)
        trainer.run()
        torch.save({n: p.detach().clone() for n, p in trainer.module.named_parameters()}, result_path)
        torch.save({n: p.detach().clone() for n, p in trainer.eval_module.named_parameters()},
                   str(result_path) + ".ema")
        trainer.validate()  # on every rank's shard: with one network's BatchNorm statistics
        torch.save({n: b.detach().clone() for n, b in trainer.eval_module.named_buffers()},
                   str(result_path) + ".buffers")
    finally:
        teardown_distributed(ctx)


def _rank(rank: int, world: int, port: int, data, out, result_dir) -> None:
    os.environ.update(RANK=str(rank), WORLD_SIZE=str(world), LOCAL_RANK=str(rank), MASTER_ADDR="127.0.0.1",
                      MASTER_PORT=str(port))
    torch.set_num_threads(1)
    _run(data, out, ["train.batch_size=2"], os.path.join(result_dir, f"rank{rank}.pt"))


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    return write_bop(tmp_path_factory.mktemp("ddp") / "ds", num_frames=8, split="train_synth")


@pytest.fixture(scope="module")
def ddp(data, tmp_path_factory):
    """The folder of the two gloo ranks' results (rank<r>.pt, .ema, .buffers)."""
    out = tmp_path_factory.mktemp("ranks")
    mp.spawn(_rank, args=(2, _free_port(), str(data), str(out / "ddp"), str(out)), nprocs=2, join=True)
    return out


def test_two_gloo_ranks_match_one_process_with_the_doubled_batch(data, ddp, tmp_path):
    cfg = load_config("small", OVER)
    torch.manual_seed(cfg.train.seed)  # the trainer's initialisation
    init = {n: p.detach().clone() for n, p in build_model(cfg.model, 1).named_parameters()}
    r0, r1 = torch.load(ddp / "rank0.pt"), torch.load(ddp / "rank1.pt")
    for n in r0:
        assert torch.equal(r0[n], r1[n]), f"ranks disagree on {n}"
    _run(data, tmp_path / "one", ["train.batch_size=4", "train.grad_accumulation=2"], tmp_path / "one.pt")
    one = torch.load(tmp_path / "one.pt")
    _run(data, tmp_path / "half", ["train.batch_size=2"], tmp_path / "half.pt")  # a different batch: control
    half = torch.load(tmp_path / "half.pt")

    def rel_diff(a: dict, b: dict) -> float:
        num = sum(((a[n] - init[n]) - (b[n] - init[n])).norm() ** 2 for n in a) ** 0.5
        den = sum((b[n] - init[n]).norm() ** 2 for n in b) ** 0.5
        return float(num / den)

    moved = sum((one[n] - init[n]).abs().max() > 0 for n in one)
    assert moved > 0.9 * len(one)  # nearly every parameter was updated
    same = rel_diff(r0, one)
    other = rel_diff(half, one)
    print(f"relative update difference: DDP vs doubled batch {same:.2e}, other batch {other:.2e}")
    assert same < 1e-3, f"DDP update differs from the doubled batch by {same:.2e} (relative)"
    assert other > 100 * same  # the check can tell batches apart
    ema = {k: torch.load(str((ddp if k.startswith("rank") else tmp_path) / f"{k}.pt") + ".ema")
           for k in ("rank0", "rank1", "one", "half")}
    assert all(torch.equal(ema["rank0"][n], ema["rank1"][n]) for n in ema["rank0"])
    assert rel_diff(ema["rank0"], ema["one"]) < 1e-3 < rel_diff(ema["half"], ema["one"])
    assert rel_diff(ema["one"], one) > 1e-3  # the average is not the trained weights


def test_ranks_validate_with_rank_0s_batchnorm_statistics(ddp):
    """Each rank's last forward (and its weights' average) updates its own running statistics; validation
    scores one network on all shards: rank 0's statistics on every rank."""
    b0, b1 = (torch.load(str(ddp / f"rank{r}.pt") + ".buffers") for r in (0, 1))
    stats = [n for n in b0 if n.endswith("running_mean")]
    assert stats and all(torch.equal(b0[n], b1[n]) for n in b0)


def _resume_rank(rank: int, world: int, port: int, data, out, result_path, steps: int, resume: bool) -> None:
    os.environ.update(RANK=str(rank), WORLD_SIZE=str(world), LOCAL_RANK=str(rank), MASTER_ADDR="127.0.0.1",
                      MASTER_PORT=str(port))
    torch.set_num_threads(1)
    ctx = setup_distributed("cpu")
    try:
        # dropout on: it draws from each rank's global stream, which a resume must give back to each rank
        cfg = load_config("small", OVER + ["train.batch_size=2", "model.seg_dropout=0.5", f"train.max_steps={steps}"])
        trainer = Trainer(plan_run(cfg, data, out, split="train_synth", resume=resume), ctx)
        trainer.run()
        if rank == 1:
            torch.save({n: p.detach().clone() for n, p in trainer.module.named_parameters()}, result_path)
    finally:
        teardown_distributed(ctx)


def test_a_resumed_ddp_run_takes_the_steps_of_the_uninterrupted_one_on_every_rank(data, tmp_path):
    """With dropout on, rank 1's random stream is part of the state: 2 steps + a resume to 4 give the
    weights of 4 uninterrupted steps (before, only rank 0's stream was saved and rank 1 drew anew); and
    the ranks' streams differ."""
    def spawn(out, result, steps, resume):
        mp.spawn(_resume_rank, args=(2, _free_port(), str(data), str(out), str(result), steps, resume), nprocs=2,
                 join=True)

    spawn(tmp_path / "full", tmp_path / "full.pt", STEPS + 1, False)
    spawn(tmp_path / "part", tmp_path / "part.pt", 2, False)
    ck = torch.load(tmp_path / "part" / "last.pt", weights_only=True)
    assert len(ck["train_state"]["rng_ranks"]) == 2
    # each rank draws its own dropout masks (the per-rank reseed after the shared initial weights)
    assert not torch.equal(ck["train_state"]["rng_ranks"][0]["torch"], ck["train_state"]["rng_ranks"][1]["torch"])
    spawn(tmp_path / "part", tmp_path / "resumed.pt", STEPS + 1, True)
    full, resumed = torch.load(tmp_path / "full.pt"), torch.load(tmp_path / "resumed.pt")
    assert all(torch.equal(full[n], resumed[n]) for n in full)
