"""Fixed-seed training scenarios and their fingerprints: what ``tests/test_train_equivalence.py`` compares
with ``tests/data/train_equivalence.json``, the fingerprints of the trainer at commit c1409b3 (before it
was split into parts).

A fingerprint is what a run leaves: every ``metrics.csv`` row but the time columns (``wall_time``, the
``perf/`` scalars, ``val/elapsed_s``), and per tensor of ``last.pt`` (the checkpoint's weights, the
trained weights under the weights' average, the optimiser's state) float64 sums per module, plus a SHA-256 of all those tensors' bytes (equal on the same CPU kernels; the test
compares the figures within rounding).

Scenarios: ``single`` (one process: augmentation, translation noise, dropout, the weights' average, a
fixed warm-up switch, the refiner started by epoch, an lr decay by epoch, a cosine schedule with warm-up,
a pose-branch parameter group, two segmentation updates a step, step validations with the depth
refinement; stopped at step 4 and resumed to 7) and ``ddp`` (two gloo ranks: augmentation, dropout, the
weights' average, the refiner by epoch; stopped at step 2 and resumed to 4).

The float kernels decide the last bits, and training amplifies them: the scenarios run with AVX2 kernels
(:data:`KERNEL_ENV`, which any AVX2 or AVX-512 x86 CPU honours), and ``probe`` fingerprints the kernels
themselves, so that a machine whose kernels differ from the reference's is told apart from a trainer
that changed.

Regenerate the reference (only on purpose, with a trainer whose behaviour is meant to change):
``env ATEN_CPU_CAPABILITY=avx2 ONEDNN_MAX_CPU_ISA=AVX2 MKL_ENABLE_INSTRUCTIONS=AVX2
.venv/bin/python tests/train_equivalence.py tests/data/train_equivalence.json``.
"""
from __future__ import annotations

import csv
import hashlib
import json
import os
import socket
import sys
from pathlib import Path

import torch
import torch.multiprocessing as mp

sys.path.insert(0, str(Path(__file__).parent))
from train_data import write_bop  # noqa: E402
from train_fast import FAST  # noqa: E402

SINGLE = FAST + ["train.epochs=50", "train.val_every=1", "model.seg_dropout=0.5", "train.augment=true",
                 "train.translation_noise=0.03", "train.ema_decay=0.5", "train.warmup_epochs=1",
                 "train.refine_start_epoch=2", "train.decay_epoch=3", "train.lr_schedule=cosine",
                 "train.lr_warmup_steps=2", "train.pose_lr_scale=0.5", "train.seg_updates_per_step=2",
                 "train.val_every_steps=3", "model.icp_iters=2", "train.ckpt_every=2"]
SINGLE_STOP, SINGLE_END = 4, 7
DDP = FAST + ["model.norm=batch", "model.seg_dropout=0.5", "train.epochs=20", "train.val_every=1",
              "train.augment=true", "train.translation_noise=0.03", "train.ema_decay=0.5",
              "train.refine_start_epoch=1", "train.batch_size=2"]
DDP_STOP, DDP_END = 2, 4
#: the environment the scenarios run in: AVX2 kernels in ATen, oneDNN and MKL (read at import, so set before
#: torch starts: the test runs this script as a subprocess)
KERNEL_ENV = {"ATEN_CPU_CAPABILITY": "avx2", "ONEDNN_MAX_CPU_ISA": "AVX2", "MKL_ENABLE_INSTRUCTIONS": "AVX2"}
TIME_NAMES = ("val/elapsed_s",)  # time columns besides wall_time and perf/*


def metrics_rows(run_dir: Path) -> list[list]:
    """``metrics.csv`` without its time columns: [step, epoch, name, value] rows in file order."""
    with open(run_dir / "metrics.csv", newline="") as f:
        rows = [r for r in csv.DictReader(f)]
    return [[int(r["step"]), int(r["epoch"]), r["name"], float(r["value"])] for r in rows
            if not r["name"].startswith("perf/") and r["name"] not in TIME_NAMES]


def _tensors(prefix: str, obj, out: dict[str, torch.Tensor]) -> None:
    if isinstance(obj, torch.Tensor):
        out[prefix] = obj
    elif isinstance(obj, dict):
        for k in sorted(obj, key=str):
            _tensors(f"{prefix}/{k}", obj[k], out)
    elif isinstance(obj, (list, tuple)):
        for i, v in enumerate(obj):
            _tensors(f"{prefix}/{i}", v, out)


def state_fingerprint(last: Path) -> dict:
    """Of the checkpoint's weights, trained weights and optimiser state: per module (a tensor name's first
    three parts) [sum, sum of squares, sum of |x|] (float64), and the SHA-256 of every tensor's bytes in
    name order."""
    ck = torch.load(last, map_location="cpu", weights_only=False)
    s = ck["train_state"]
    tensors: dict[str, torch.Tensor] = {}
    _tensors("model", ck["model"], tensors)
    _tensors("train_model", s.get("train_model", {}), tensors)
    _tensors("optimizer", s["optimizer"]["state"], tensors)
    digest = hashlib.sha256()
    figures: dict[str, list[float]] = {}
    for name in sorted(tensors):
        t = tensors[name].detach().cpu().contiguous()
        digest.update(name.encode())
        digest.update(t.numpy().tobytes())
        d = t.double().flatten()
        key = ".".join(name.split(".")[:3])
        acc = figures.setdefault(key, [0.0, 0.0, 0.0])
        for i, v in enumerate((d.sum(), (d * d).sum(), d.abs().sum())):
            acc[i] += float(v)
    scalars = {k: s[k] for k in ("epoch", "batch_in_epoch", "step", "lr", "w", "decayed", "refining",
                                 "refiner_steps")}
    return {"sha256": digest.hexdigest(), "modules": figures, "state": scalars,
            "best_score": [float(v) for v in s["best_score"]], "best_any": float(s["best_any"])}


def run_single(tmp: Path) -> dict:
    from mpf6d.config import load_config
    from mpf6d.training.trainer import train

    torch.set_num_threads(1)
    data = write_bop(tmp / "ds1", num_frames=4, split="train_synth")
    out = tmp / "single"
    train(load_config("small", SINGLE + [f"train.max_steps={SINGLE_STOP}"]), data, out, split="train_synth")
    train(load_config("small", SINGLE + [f"train.max_steps={SINGLE_END}"]), data, out, split="train_synth",
          resume=True)
    return {"metrics": metrics_rows(out), **state_fingerprint(out / "last.pt")}


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _ddp_rank(rank: int, world: int, port: int, data: str, out: str, steps: int, resume: bool) -> None:
    os.environ.update(RANK=str(rank), WORLD_SIZE=str(world), LOCAL_RANK=str(rank), MASTER_ADDR="127.0.0.1",
                      MASTER_PORT=str(port))
    torch.set_num_threads(1)
    from mpf6d.config import load_config
    from mpf6d.training.trainer import train

    train(load_config("small", DDP + [f"train.max_steps={steps}"]), data, out, split="train_synth", resume=resume)


def run_ddp(tmp: Path) -> dict:
    data = write_bop(tmp / "ds2", num_frames=8, split="train_synth")
    out = tmp / "ddp"
    for steps, resume in ((DDP_STOP, False), (DDP_END, True)):
        mp.spawn(_ddp_rank, args=(2, _free_port(), str(data), str(out), steps, resume), nprocs=2, join=True)
    return {"metrics": metrics_rows(out), **state_fingerprint(out / "last.pt")}


def kernel_probe() -> str:
    """SHA-256 of one seeded forward and backward of `small`'s segmentation (convolutions, BatchNorm, GEMMs):
    equal where the CPU's float kernels are the reference machine's, so that a different fingerprint on
    another machine can be told from a trainer that changed."""
    from mpf6d.config import load_config
    from mpf6d.models import build_model

    torch.set_num_threads(1)
    torch.manual_seed(0)
    model = build_model(load_config("small", FAST).model, num_classes=2)
    rgb = torch.rand(2, 3, 96, 128)
    out = model.segment(rgb)
    (out.float() ** 2).mean().backward()
    digest = hashlib.sha256(out.detach().contiguous().numpy().tobytes())
    for _, p in sorted(model.named_parameters()):
        if p.grad is not None:
            digest.update(p.grad.contiguous().numpy().tobytes())
    return digest.hexdigest()


def fingerprints(tmp: Path) -> dict:
    return {"probe": kernel_probe(), "single": run_single(tmp), "ddp": run_ddp(tmp)}


if __name__ == "__main__":
    import tempfile

    with tempfile.TemporaryDirectory() as d:
        result = {"torch": torch.__version__, "cpu_capability": torch.backends.cpu.get_cpu_capability(),
                  **fingerprints(Path(d))}
    Path(sys.argv[1]).parent.mkdir(parents=True, exist_ok=True)
    Path(sys.argv[1]).write_text(json.dumps(result, indent=None) + "\n")
    print({k: (v["sha256"], len(v["metrics"])) for k, v in result.items() if isinstance(v, dict)}, result["probe"])
