"""Benchmark: scoring many pose estimates (the ``mpf6d score`` library path).

Builds in-memory ground truth of ``--estimates`` instances (``--objects`` objects with ``--points`` model
points each, 5 instances per frame), perturbs every pose (rotation noise, translation noise, 2 % missing),
writes and reads them back as a BOP results CSV, and times :func:`mpf6d.evaluation.score` per protocol.
The last object is symmetric about its z axis (ADD-S in linemod / ycbv; a continuous symmetry in bop).

    .venv/bin/python bench/score_speed.py                  # 10,000 estimates × 2,600 points, ycbv + linemod
    .venv/bin/python bench/score_speed.py --protocols bop  # MSSD / MSPD
"""
from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from mpf6d.data.types import Frame, Instance, ObjectModel
from mpf6d.evaluation import PoseEstimate, read_bop_results, score, write_bop_results

K = np.array([[572.4114, 0.0, 325.2611], [0.0, 573.57043, 242.04899], [0.0, 0.0, 1.0]])


def _model_points(obj_index: int, n_points: int, rng: np.random.Generator) -> np.ndarray:
    """n_points on an ellipsoid-like surface (metres), ~10–20 cm: stands in for a mesh's vertices."""
    axes = np.array([0.05, 0.035, 0.025]) * (1.0 + 0.3 * obj_index)
    d = rng.normal(size=(n_points, 3))
    return d / np.linalg.norm(d, axis=1, keepdims=True) * axes


def build(n_estimates: int, n_points: int, n_objects: int, seed: int = 0):
    rng = np.random.default_rng(seed)
    models = {}
    for k in range(n_objects):
        pts = _model_points(k, n_points, rng)
        diam = float(np.linalg.norm(pts.max(0) - pts.min(0)))
        models[k + 1] = ObjectModel(k + 1, f"obj{k + 1}", pts, diam)
    # the last object is a solid of revolution about z (continuous symmetry: 315 rotations in BOP)
    last = models[n_objects]
    last.points[:, 1] *= last.extent[0] / last.extent[1]
    last.symmetric = True
    last.continuous_symmetries = [{"axis": np.array([0.0, 0.0, 1.0]), "offset": np.zeros(3)}]
    per_frame = min(5, n_objects)
    frames, estimates = [], []
    n_frames = int(np.ceil(n_estimates / per_frame))
    R_gt = Rotation.random(n_frames * per_frame, random_state=seed).as_matrix()
    noise = Rotation.from_rotvec(rng.normal(size=(n_frames * per_frame, 3)) * np.deg2rad(4)).as_matrix()
    g = 0
    for f in range(n_frames):
        insts = []
        for j in range(per_frame):
            if g >= n_estimates:
                break
            obj = (f + j) % n_objects + 1
            t = np.array([0.15 * (j - 2), 0.05 * (j % 2), 0.9 + 0.05 * j])
            insts.append(Instance(obj, R_gt[g], t, gt_index=j))
            if rng.random() > 0.02:
                estimates.append(PoseEstimate(0, f, obj, float(rng.random()), R_gt[g] @ noise[g],
                                              t + rng.normal(size=3) * 0.01, 0.1))
            g += 1
        frames.append(Frame(None, None, K, insts, 0, f))
    return frames, models, estimates


def _load() -> str:
    with open("/proc/loadavg") as f:
        return f.read().split()[0]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--estimates", type=int, default=10_000)
    ap.add_argument("--points", type=int, default=2_600)
    ap.add_argument("--objects", type=int, default=5)
    ap.add_argument("--protocols", nargs="+", default=["ycbv", "linemod"], choices=["ycbv", "linemod", "bop"])
    args = ap.parse_args()

    print(f"load average before: {_load()}")
    t0 = time.perf_counter()
    frames, models, estimates = build(args.estimates, args.points, args.objects)
    print(f"built {sum(len(f.instances) for f in frames)} GT instances, {len(estimates)} estimates, "
          f"{args.objects} objects × {args.points} points in {time.perf_counter() - t0:.1f} s")
    with tempfile.TemporaryDirectory() as tmp:
        csv_path = Path(tmp) / "results.csv"
        t0 = time.perf_counter()
        write_bop_results(csv_path, estimates)
        t_write = time.perf_counter() - t0
        t0 = time.perf_counter()
        estimates = read_bop_results(csv_path)
        t_read = time.perf_counter() - t0
    print(f"BOP CSV: write {t_write:.2f} s, read + validate {t_read:.2f} s")
    for protocol in args.protocols:
        t0, c0 = time.perf_counter(), time.process_time()
        r = score(frames, models, estimates, protocol, image_width=640)
        dt, cpu = time.perf_counter() - t0, time.process_time() - c0
        a = r.metrics["all"]
        main_key = {"ycbv": "auc_adds", "linemod": "accuracy_add_s_0.1d", "bop": "ar_mssd"}[protocol]
        print(f"{protocol:8s}: {dt:6.1f} s wall, {cpu:6.1f} s CPU (all threads) for {len(estimates)} estimates "
              f"({len(estimates) / dt:,.0f} /s); "
              f"{main_key} = {a[main_key]:.4f}, not found {a['not_found']}")
    print(f"load average after: {_load()}")


if __name__ == "__main__":
    main()
