"""Training throughput: frames/s and instances/s of `mpf6d train` (data loading included), and where a
step's time goes, for one or more configs.

    .venv/bin/python bench/train_throughput.py                       # synthesizes a small dataset first
    .venv/bin/python bench/train_throughput.py --data runs/tp_data --configs small small --steps 60 \
        --set "" "train.cache_frames=true"

The numbers come from the trainer's own counters (:attr:`TrainResult.perf`): for every step after the
first two, the time blocked on the DataLoader (``data``) and the whole step, split into the trainer's
phases (:data:`mpf6d.training.trainer.STEP_PHASES`: crops, the segmentation's own updates, the joint
forward, backward, optimiser, weight average). A step's samples are its frames (each with all its
annotated objects); its instances are the objects in them. No validation or checkpoint inside the steps.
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
from mpf6d.training.trainer import STEP_PHASES, train


def ensure_data(path: Path, frames: int) -> Path:
    """A synthetic LineMOD-like dataset (640×480, default objects, 2–4 a frame as the demo) at ``path``,
    rendered once."""
    from mpf6d.render import SynthConfig, synthesize

    synthesize("default", path, SynthConfig(train_frames=frames, test_frames=2, seed=0, objects_per_frame=(2, 4)),
               progress=False)
    return path


def measure(config: str, data: Path, steps: int, batch_size: int | None, workers: int | None,
            extra: list[str]) -> dict:
    overrides = [f"train.max_steps={steps}", "train.epochs=100000", "train.val_every=100000",
                 "train.progress=false", f"train.log_every={steps}", f"train.ckpt_every={10 * steps}",
                 *([f"train.batch_size={batch_size}"] if batch_size else []),
                 *([f"train.workers={workers}"] if workers is not None else []), *extra]
    cfg = load_config(config, overrides)
    run = Path(tempfile.mkdtemp(prefix=f"mpf6d_bench_{config}_"))
    shutil.rmtree(run)
    t0 = time.perf_counter()
    try:
        res = train(cfg, data, run, split="train")
    finally:
        shutil.rmtree(run, ignore_errors=True)
    return {"config": config, "batch": cfg.train.batch_size, "workers": cfg.train.workers, "steps": steps,
            "set": " ".join(extra), "wall_s": time.perf_counter() - t0, **res.perf}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--data", type=Path, help="BOP dataset with a train split (default: synthesize one)")
    p.add_argument("--frames", type=int, default=96, help="frames to synthesize when --data is not given")
    p.add_argument("--configs", nargs="+", default=["small"])
    p.add_argument("--steps", type=int, nargs="+", default=[30], help="steps per config (2 are warm-up)")
    p.add_argument("--batch-size", type=int, nargs="+", default=None,
                   help="frames a step per config (default: the config's)")
    p.add_argument("--workers", type=int, default=None, help="DataLoader workers (default: the config's)")
    p.add_argument("--set", dest="extra", nargs="*", default=[],
                   help="config overrides per config, each one quoted string of space-separated key=value "
                        "(one string: for every config)")
    args = p.parse_args()
    data = args.data or ensure_data(Path(tempfile.gettempdir()) / f"mpf6d_bench_train_data_{args.frames}", args.frames)
    n = len(args.configs)
    steps = (args.steps * n)[:n]
    batch = ((args.batch_size or [0]) * n)[:n]
    extra = [e.split() for e in ((args.extra or [""]) * n)[:n]]
    rows = [measure(c, data, s, b, args.workers, x) for c, s, b, x in zip(args.configs, steps, batch, extra)]
    print(f"\nmachine: {torch.get_num_threads()} torch threads, {platform.processor() or platform.machine()}, "
          f"torch {torch.__version__}; data: {data}")
    print("| config | overrides | batch | workers | steps measured | frames/s | instances/s | step time (s) | "
          + " | ".join(f"{k} ms" for k in STEP_PHASES) + " |")
    print("|---" * (8 + len(STEP_PHASES)) + "|")
    nan = float("nan")
    for r in rows:
        print(f"| {r['config']} | {r['set'] or '—'} | {r['batch']} | {r['workers']} | {int(r.get('steps_measured', 0))} | "
              f"{r.get('samples_per_s', nan):.2f} | {r.get('instances_per_s', nan):.1f} | "
              f"{r.get('step_time_s', nan):.3f} | "
              + " | ".join(f"{1000 * r.get(f'phase_{k}_s', nan):.0f}" for k in STEP_PHASES) + " |")


if __name__ == "__main__":
    main()
