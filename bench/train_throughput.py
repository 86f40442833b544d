"""Training throughput: samples/s of `mpf6d train` (data loading included) and the share of step time
spent waiting for data, for the `small` and `paper` configs.

    .venv/bin/python bench/train_throughput.py                       # synthesizes a small dataset first
    .venv/bin/python bench/train_throughput.py --data runs/synth --configs small --steps 20 --workers 1

The numbers come from the trainer's own counters (:attr:`TrainResult.perf`): for every step after the
first two, the time blocked on the DataLoader (``data_wait``) and the whole step (load + forward +
backward + Adam). A step's samples are its frames (each with all its annotated objects).
"""
from __future__ import annotations

import argparse
import platform
import shutil
import tempfile
import time
from pathlib import Path

import torch

from mpf6d.config import load_config
from mpf6d.training.trainer import train


def ensure_data(path: Path, frames: int) -> Path:
    """A synthetic LineMOD-like dataset (640×480, default objects) at ``path``, rendered once."""
    from mpf6d.render import SynthConfig, synthesize

    synthesize("default", path, SynthConfig(train_frames=frames, test_frames=2, seed=0), progress=False)
    return path


def measure(config: str, data: Path, steps: int, batch_size: int, workers: int, extra: list[str]) -> dict:
    overrides = [f"train.max_steps={steps}", "train.epochs=100000", "train.val_every=100000",
                 f"train.batch_size={batch_size}", f"train.workers={workers}", "train.progress=false",
                 f"train.log_every={steps}", f"train.ckpt_every={10 * steps}", *extra]
    cfg = load_config(config, overrides)
    run = Path(tempfile.mkdtemp(prefix=f"mpf6d_bench_{config}_"))
    shutil.rmtree(run)
    t0 = time.perf_counter()
    try:
        res = train(cfg, data, run, split="train")
    finally:
        shutil.rmtree(run, ignore_errors=True)
    return {"config": config, "batch": batch_size, "workers": workers, "steps": steps,
            "wall_s": time.perf_counter() - t0, **res.perf}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--data", type=Path, help="BOP dataset with a train split (default: synthesize one)")
    p.add_argument("--frames", type=int, default=48, help="frames to synthesize when --data is not given")
    p.add_argument("--configs", nargs="+", default=["small", "paper"])
    p.add_argument("--steps", type=int, nargs="+", default=[12, 4], help="steps per config (2 are warm-up)")
    p.add_argument("--batch-size", type=int, nargs="+", default=[4, 2], help="batch size per config")
    p.add_argument("--workers", type=int, default=1, help="DataLoader workers")
    p.add_argument("--set", dest="extra", nargs="*", default=[], help="more config overrides")
    args = p.parse_args()
    data = args.data or ensure_data(Path(tempfile.gettempdir()) / "mpf6d_bench_train_data", args.frames)
    n = len(args.configs)
    steps = (args.steps * n)[:n]
    batch = (args.batch_size * n)[:n]
    rows = [measure(c, data, s, b, args.workers, args.extra) for c, s, b in zip(args.configs, steps, batch)]
    print(f"\nmachine: {torch.get_num_threads()} torch threads, {platform.processor() or platform.machine()}, "
          f"torch {torch.__version__}; data: {data}")
    print("| config | batch | workers | steps measured | samples/s | step time (s) | waiting for data |")
    print("|---|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['config']} | {r['batch']} | {r['workers']} | {int(r.get('steps_measured', 0))} | "
              f"{r.get('samples_per_s', float('nan')):.2f} | {r.get('step_time_s', float('nan')):.2f} | "
              f"{100 * r.get('data_wait_frac', float('nan')):.1f} % |")


if __name__ == "__main__":
    main()
