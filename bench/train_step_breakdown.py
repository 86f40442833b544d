"""Where the time of one training step goes: data, segmentation, pose branch, optimiser.

On a fixed set of frames of a dataset, for each config (with overrides), the mean of ``--steps`` timed
steps (after ``--warmup`` untimed ones) of:

* ``data``: loading, augmenting and collating one batch in this process (a DataLoader worker does it
  beside the step in training, on the same cores);
* ``seg``: segmentation forward + cross-entropy + backward (full batch of frames);
* ``pose``: crops from the ground-truth masks, pose branch forward + pose loss + backward (the warm-up
  step; refiner off), on at most ``train.pose_max_instances`` instances;
* ``adam``: zero_grad + optimiser step.

Throughput = instances (or frames) of a step / (seg + pose + adam); the trainer's own figure, data
loading in a worker included, is ``perf/instances_per_s`` (bench/train_throughput.py, learning_curve.py).

    .venv/bin/python bench/train_step_breakdown.py --data runs/lc_data --configs small
    .venv/bin/python bench/train_step_breakdown.py --data runs/lc_data --configs small small \\
        --set "" "model.resnet_layers=[1,1,1,1]"
"""
from __future__ import annotations

import argparse
import os
import platform
import time
from pathlib import Path

import numpy as np
import torch

from mpf6d.config import load_config
from mpf6d.data import open_dataset
from mpf6d.data.batch import collate_frames
from mpf6d.data.training_dataset import TrainingDataset
from mpf6d.models import build_model
from mpf6d.models.mask_postprocess import mask_boxes
from mpf6d.training.losses import ObjectTable, pose_loss, segmentation_loss
from mpf6d.training.trainer import keep_first_instances


def measure(config: str, overrides: list[str], data: Path, batch_size: int, steps: int, warmup: int) -> dict:
    cfg = load_config(config, overrides)
    t = cfg.train
    ds = open_dataset(data, split="train")
    obj_ids = list(cfg.objects) or sorted(ds.models)
    td = TrainingDataset(ds, obj_ids, augment=True, seed=0, validate=False)
    model = build_model(cfg.model, len(obj_ids))
    model.train()
    table = ObjectTable.from_models(ds.models, obj_ids, pool_size=max(2000, t.num_model_points),
                                    symmetric_loss=t.symmetric_loss, continuous_steps=t.continuous_symmetry_steps)
    opt = torch.optim.Adam([p for p in model.parameters() if p.requires_grad], lr=1e-4)
    rng = np.random.default_rng(0)
    times: dict[str, list[float]] = {k: [] for k in ("data", "seg", "pose", "adam")}
    n_inst, n_frames = [], []
    gen = torch.Generator().manual_seed(0)
    for step in range(warmup + steps):
        t0 = time.perf_counter()
        batch = collate_frames([td[int(i)] for i in rng.choice(len(td), batch_size, replace=False)])
        pb = keep_first_instances(batch, t.pose_max_instances)
        t1 = time.perf_counter()
        seg_logits = model.segment(batch.rgb)
        segmentation_loss(seg_logits, batch.label, t.seg_loss_full_resolution, t.seg_background_weight).backward()
        t2 = time.perf_counter()
        masks = pb.inst_mask.bool()
        boxes, found = mask_boxes(masks)
        out = model.estimate_poses(seg_logits.detach(), pb.rgb, pb.depth, pb.K, pb.inst_frame, pb.inst_class,
                                   masks, 1, boxes, found, 0, gen)
        cls = pb.inst_class
        x = table.sample_points(cls, t.num_model_points, gen)
        pl = pose_loss(out.quat, out.trans, out.conf, out.valid, pb.inst_R, pb.inst_t, x, table.mode[cls],
                       table.symmetries[cls], t.w, t.nn_chunk_elements)
        if pl.loss.requires_grad:
            pl.loss.backward()
        t3 = time.perf_counter()
        opt.step()
        opt.zero_grad(set_to_none=True)
        t4 = time.perf_counter()
        if step >= warmup:
            for k, v in zip(times, (t1 - t0, t2 - t1, t3 - t2, t4 - t3)):
                times[k].append(v)
            n_inst.append(pb.num_instances)
            n_frames.append(batch.batch_size)
    ms = {k: 1000 * float(np.mean(v)) for k, v in times.items()}
    compute = (ms["seg"] + ms["pose"] + ms["adam"]) / 1000
    return {"config": config, "overrides": " ".join(overrides) or "—", "batch": batch_size, **ms,
            "instances": float(np.mean(n_inst)), "inst_s": float(np.mean(n_inst)) / compute,
            "frames_s": float(np.mean(n_frames)) / compute}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--data", type=Path, required=True, help="BOP dataset with a train split")
    p.add_argument("--configs", nargs="+", default=["small"])
    p.add_argument("--set", dest="overrides", nargs="*", default=None,
                   help="one quoted, space-separated override list per config ('' for none)")
    p.add_argument("--batch-size", type=int, nargs="+", default=None, help="frames per step, per config "
                   "(default: the config's train.batch_size)")
    p.add_argument("--steps", type=int, default=8)
    p.add_argument("--warmup", type=int, default=2)
    a = p.parse_args()
    n = len(a.configs)
    sets = [s.split() for s in (a.overrides or [""] * n)]
    if len(sets) != n:
        p.error("--set needs one (quoted) entry per config")
    rows = []
    for i, (c, o) in enumerate(zip(a.configs, sets)):
        bs = a.batch_size[i] if a.batch_size else load_config(c, o).train.batch_size
        rows.append(measure(c, o, a.data, bs, a.steps, a.warmup))
    print(f"\nmachine: {platform.processor() or platform.machine()}, {os.cpu_count()} cores, "
          f"{torch.get_num_threads()} torch threads, torch {torch.__version__}, load {os.getloadavg()[0]:.1f}")
    print("| config | overrides | frames/step | instances/step | data ms | seg ms | pose ms | adam ms | "
          "instances/s | frames/s |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['config']} | {r['overrides']} | {r['batch']} | {r['instances']:.1f} | {r['data']:.0f} | "
              f"{r['seg']:.0f} | {r['pose']:.0f} | {r['adam']:.0f} | {r['inst_s']:.1f} | {r['frames_s']:.2f} |")


if __name__ == "__main__":
    main()
