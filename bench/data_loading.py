"""Benchmark: training-frame throughput of ``TrainingDataset`` + ``make_loader`` (samples/s).

By default writes its own BOP dataset (640x480 textured RGB PNGs, uint16 depth, 4 instances a frame
with visible masks and ground truth) into a temporary folder, then times, for each worker count,
full passes of the loader with augmentation on (colour jitter, background pasting, occluders) after a
warm-up batch (worker start-up is reported apart). ``--dataset PATH --split S`` times an existing
dataset instead (e.g. the output of ``mpf6d synth``).

    .venv/bin/python bench/data_loading.py --frames 96 --workers 0,1,2 --batch-size 8
"""
from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np
import torch

from mpf6d.data import TrainingDataset, collate_frames, make_loader, open_dataset
from mpf6d.data.augment import procedural_texture

WIDTH, HEIGHT = 640, 480
K = np.array([[572.4114, 0.0, 325.2611], [0.0, 573.57043, 242.04899], [0.0, 0.0, 1.0]])
OBJECTS = 4
HALF_EXTENT_MM = 40.0


def write_dataset(root: Path, frames: int, seed: int = 0) -> None:
    """A BOP dataset of ``frames`` frames of OBJECTS box objects (one scene)."""
    rng = np.random.default_rng(seed)
    models = root / "models"
    models.mkdir(parents=True)
    g = np.linspace(-HALF_EXTENT_MM, HALF_EXTENT_MM, 20)
    pts = np.array([[x, y, z] for x in g for y in g for z in (-HALF_EXTENT_MM, HALF_EXTENT_MM)])
    info = {}
    for obj_id in range(1, OBJECTS + 1):
        header = (f"ply\nformat ascii 1.0\nelement vertex {len(pts)}\nproperty float x\nproperty float y\n"
                  "property float z\nend_header\n")
        (models / f"obj_{obj_id:06d}.ply").write_text(header + "\n".join(f"{x} {y} {z}" for x, y, z in pts) + "\n")
        info[str(obj_id)] = {"diameter": float(np.sqrt(3) * 2 * HALF_EXTENT_MM)}
    (models / "models_info.json").write_text(json.dumps(info))
    scene = root / "train" / "000000"
    for sub in ("rgb", "depth", "mask_visib"):
        (scene / sub).mkdir(parents=True)
    cams, gts, infos = {}, {}, {}
    for im in range(frames):
        rgb = procedural_texture(rng, HEIGHT, WIDTH)
        depth = np.where(rng.random((HEIGHT, WIDTH)) < 0.3, 0, rng.uniform(9000, 12000, (HEIGHT, WIDTH)))
        gts[str(im)], infos[str(im)] = [], []
        for k in range(OBJECTS):
            t = np.array([rng.uniform(-0.2, 0.2), rng.uniform(-0.15, 0.15), rng.uniform(0.6, 1.0)])
            u, v = (K @ t)[:2] / t[2]
            r = int(572 * HALF_EXTENT_MM * 1e-3 / t[2])
            mask = np.zeros((HEIGHT, WIDTH), np.uint8)
            cv2.circle(mask, (int(u), int(v)), r, 255, -1)
            rgb[mask > 0] = rng.integers(0, 255, 3)
            depth[mask > 0] = t[2] * 1e4 + rng.normal(0, 20, int((mask > 0).sum()))
            cv2.imwrite(str(scene / "mask_visib" / f"{im:06d}_{k:06d}.png"), mask)
            gts[str(im)].append({"cam_R_m2c": np.eye(3).reshape(-1).tolist(), "cam_t_m2c": (t * 1000).tolist(),
                                 "obj_id": k + 1})
            infos[str(im)].append({"bbox_visib": [int(u) - r, int(v) - r, 2 * r, 2 * r], "visib_fract": 1.0})
        cv2.imwrite(str(scene / "rgb" / f"{im:06d}.png"), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
        cv2.imwrite(str(scene / "depth" / f"{im:06d}.png"), depth.astype(np.uint16))
        cams[str(im)] = {"cam_K": K.reshape(-1).tolist(), "depth_scale": 0.1}
    (scene / "scene_camera.json").write_text(json.dumps(cams))
    (scene / "scene_gt.json").write_text(json.dumps(gts))
    (scene / "scene_gt_info.json").write_text(json.dumps(infos))


def time_stages(tds: TrainingDataset, n: int) -> dict[str, float]:
    """CPU milliseconds per frame (this process, one thread: what a worker spends) of reading,
    reading + augmenting + tensor conversion, and collating into batches of 8."""
    threads = torch.get_num_threads(), cv2.getNumThreads()
    torch.set_num_threads(1)  # as in a DataLoader worker (restored below)
    cv2.setNumThreads(1)
    ds = tds.dataset
    t0 = time.process_time()
    for i in range(n):
        ds[i % len(ds)]
    t1 = time.process_time()
    samples = [tds[i % len(tds)] for i in range(n)]
    t2 = time.process_time()
    for b in range(0, n, 8):
        collate_frames(samples[b : b + 8])
    t3 = time.process_time()
    torch.set_num_threads(threads[0])
    cv2.setNumThreads(threads[1])
    return {"read": (t1 - t0) / n * 1e3, "read+augment+tensors": (t2 - t1) / n * 1e3, "collate": (t3 - t2) / n * 1e3}


def time_loader(tds: TrainingDataset, workers: int, batch_size: int, epochs: int) -> tuple[float, float]:
    """(seconds to the first batch, samples/s over ``epochs`` passes after it)."""
    loader = make_loader(tds, batch_size, shuffle=True, workers=workers, seed=0, pin_memory=False)
    t0 = time.perf_counter()
    it = iter(loader)
    next(it)
    startup = time.perf_counter() - t0
    for _ in it:  # finish the warm-up epoch
        pass
    t1 = time.perf_counter()
    n = 0
    for _ in range(epochs):
        for batch in loader:
            n += batch.batch_size
    return startup, n / (time.perf_counter() - t1)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=96, help="frames of the generated dataset")
    parser.add_argument("--dataset", help="time an existing dataset instead of a generated one")
    parser.add_argument("--split", help="split of --dataset")
    parser.add_argument("--workers", default="0,1,2", help="comma-separated worker counts")
    parser.add_argument("--batch-size", type=int, default=8)
    parser.add_argument("--epochs", type=int, default=2, help="timed passes after the warm-up pass")
    parser.add_argument("--no-augment", action="store_true")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        if args.dataset:
            ds = open_dataset(args.dataset, split=args.split)
        else:
            t = time.perf_counter()
            write_dataset(Path(tmp), args.frames)
            print(f"wrote {args.frames} frames in {time.perf_counter() - t:.1f} s")
            ds = open_dataset(tmp)
        obj_ids = sorted(ds.models)
        tds = TrainingDataset(ds, obj_ids, augment=not args.no_augment, synthetic=True if not args.dataset else None)
        print(f"dataset: {ds!r}, {len(obj_ids)} objects, augment={not args.no_augment}, torch {torch.__version__}")
        stages = time_stages(tds, min(32, len(ds)))
        print("CPU ms/frame, one thread: " + ", ".join(f"{k} {v:.1f}" for k, v in stages.items())
              + f" -> {1000 / (stages['read+augment+tensors'] + stages['collate']):.1f} samples/s per free core")
        print("| workers | batch | start-up (s) | samples/s |\n|---|---|---|---|")
        for w in (int(x) for x in args.workers.split(",")):
            startup, rate = time_loader(tds, w, args.batch_size, args.epochs)
            print(f"| {w} | {args.batch_size} | {startup:.2f} | {rate:.1f} |", flush=True)


if __name__ == "__main__":
    main()
