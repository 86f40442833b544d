"""Throughput of `mpf6d synth` on the six shared LineMOD meshes (640×480, 3–6 objects per frame, every
BOP file written), and where the time goes.

    .venv/bin/python bench/synth_speed.py [--frames 200] [--workers N] [--models DIR] [--keep DIR]

Prints frames/s (overall, start-up included, and steady: after the first chunk) and per-stage CPU
milliseconds per frame (each worker's own CPU time, so the split is meaningful on a shared machine):
scene sampling + background, rendering (main pass + silhouettes + read-back), sensor noise, PNG
encoding, file writing; and the rate those CPU times allow on this machine's cores when nothing else
runs. Also times the PNG encoders on one frame (our
fixed-filter zlib encoder against OpenCV's cv2.imencode at level 1).
"""
from __future__ import annotations

import argparse
import os
import resource
import shutil
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
DEFAULT_MODELS = REPO / ".." / "shared" / "data" / "linemod_models"
STAGES = ("scene", "render", "noise", "encode", "write")


def _png_comparison(out: Path) -> list[str]:
    import cv2

    from mpf6d.render.png import encode_depth, encode_mask, encode_rgb

    scene = next((out / "train").iterdir())
    rgb = cv2.imread(str(scene / "rgb" / "000000.png"))[:, :, ::-1].copy()
    depth = cv2.imread(str(scene / "depth" / "000000.png"), cv2.IMREAD_UNCHANGED)
    mask = cv2.imread(str(scene / "mask" / "000000_000000.png"), cv2.IMREAD_UNCHANGED) > 0
    rows = []
    for name, img, ours in (("rgb", rgb, lambda: encode_rgb(rgb)), ("depth", depth, lambda: encode_depth(depth)),
                            ("mask", mask, lambda: encode_mask(mask))):
        cv_img = img[:, :, ::-1] if img.ndim == 3 else (img.view(np.uint8) * 255 if img.dtype == bool else img)
        res = {}
        for label, fn in (("mpf6d", ours),
                          ("cv2 level 1", lambda: cv2.imencode(".png", cv_img, [cv2.IMWRITE_PNG_COMPRESSION, 1])[1])):
            t = time.perf_counter()
            for _ in range(10):
                data = fn()
            res[label] = ((time.perf_counter() - t) / 10 * 1000, len(data) / 1024)
        rows.append(f"| {name} | {res['mpf6d'][0]:.1f} ms, {res['mpf6d'][1]:.0f} KiB | "
                    f"{res['cv2 level 1'][0]:.1f} ms, {res['cv2 level 1'][1]:.0f} KiB |")
    return rows


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=200)
    ap.add_argument("--workers", type=int, default=os.cpu_count())
    ap.add_argument("--models", default=str(DEFAULT_MODELS))
    ap.add_argument("--keep", default=None, help="write the dataset here (default: a temporary folder, deleted)")
    args = ap.parse_args()
    if not Path(args.models).is_dir():
        print(f"synth_speed: no models folder {args.models}", file=sys.stderr)
        return 2
    from mpf6d.render.config import SynthConfig
    from mpf6d.render.synth import synthesize

    tmp = Path(args.keep) if args.keep else Path(tempfile.mkdtemp(prefix="mpf6d_synth_bench_"))
    out = tmp / "lm_synth" if not args.keep else tmp
    try:
        cfg = SynthConfig(train_frames=args.frames, test_frames=0, objects_per_frame=(3, 6), seed=0)
        r0 = [resource.getrusage(w) for w in (resource.RUSAGE_SELF, resource.RUSAGE_CHILDREN)]
        s = synthesize(args.models, out, cfg, workers=args.workers, progress=False)
        r1 = [resource.getrusage(w) for w in (resource.RUSAGE_SELF, resource.RUSAGE_CHILDREN)]
        cpu = [(b.ru_utime + b.ru_stime) - (a.ru_utime + a.ru_stime) for a, b in zip(r0, r1)]
        files = sum(1 for p in out.rglob("*") if p.is_file())
        size = sum(p.stat().st_size for p in out.rglob("*") if p.is_file()) / 2 ** 20
        per = {k: s.stage_s.get(k, 0.0) / max(s.rendered, 1) * 1000 for k in STAGES}
        total = sum(per.values())
        print(f"frames: {s.rendered}, workers: {args.workers}, files: {files}, {size:.0f} MiB")
        print(f"overall: {s.frames_per_s:.1f} frames/s ({s.wall_s:.1f} s including model loading and process start)")
        if s.steady_frames_per_s:
            print(f"steady:  {s.steady_frames_per_s:.1f} frames/s")
        print(f"CPU-bound rate on {args.workers} idle cores: {args.workers * 1000 / total:.1f} frames/s from the "
              f"stages; all-inclusive (every CPU second of the run, start-up, main process and workers, "
              f"{cpu[0]:.1f} + {cpu[1]:.1f} s): {args.workers * s.rendered / sum(cpu):.1f} frames/s")
        print("| stage | CPU ms per frame | share |")
        print("|---|---|---|")
        for k in STAGES:
            print(f"| {k} | {per[k]:.1f} | {per[k] / total:.0%} |")
        print(f"| total | {total:.1f} | |")
        print("\nPNG encoders on one frame (10 runs each):")
        print("| image | mpf6d encoder | cv2.imencode level 1 |")
        print("|---|---|---|")
        for row in _png_comparison(out):
            print(row)
    finally:
        if not args.keep:
            shutil.rmtree(tmp, ignore_errors=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
