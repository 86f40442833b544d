"""Inference latency of the shipped configs side by side: `mpf6d bench` per config and backend.

Each (config, backend) runs in its own process (so peak memory is its own) with the same settings:
640×480, one object, random weights, the configs' refiner iterations unless ``--refine-iters``. Prints
a Markdown table (the one in docs/benchmarks.md) and the goals of issue 7:

* ``small`` ≥ 10 frames/s;
* ``paper``'s full pipeline (segmentation, pose, two refiner iterations) within 2× the time of the
  original DenseFusion's (``densefusion_full``) pose + two refinement iterations alone, i.e. the sum of
  its feature extraction, fusion + heads and refinement stages (segmentation, mask post-processing and
  cropping excluded, as in DenseFusion's own timing of its pose network).

    .venv/bin/python bench/inference_latency.py                      # the table of docs/benchmarks.md
    .venv/bin/python bench/inference_latency.py --configs small --backends torch --frames 10
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

CONFIGS = ["paper", "small", "densefusion", "densefusion_full"]
BACKENDS = ["torch", "onnxruntime"]
POSE_STAGES = ("features", "fusion_heads", "refinement")


def run_one(config: str, backend: str, args: argparse.Namespace) -> dict:
    cmd = [sys.executable, "-m", "mpf6d.cli.main", "bench", "--config", config, "--backend", backend, "--json",
           "--frames", str(args.frames), "--warmup", str(args.warmup), "--objects", str(args.objects),
           "--threads", str(args.threads), "--image-size", args.image_size]
    if args.refine_iters is not None:
        cmd += ["--refine-iters", str(args.refine_iters)]
    t0 = time.time()
    out = subprocess.run(cmd, capture_output=True, text=True, check=False)
    if out.returncode != 0:
        raise SystemExit(f"{' '.join(cmd)} failed:\n{out.stderr[-2000:]}")
    res = json.loads(out.stdout.strip().splitlines()[-1])
    res["wall_s"] = time.time() - t0
    return res


def table(results: list[dict]) -> str:
    head = ("| config | backend | segmentation | mask + crop | features | fusion + heads | refinement | total median "
            "| total p90 | frames/s | CPU ms/frame | peak MB | load avg |")
    lines = [head, "|" + "---|" * 13]
    for r in results:
        s = r["stages_ms"]
        lines.append(f"| {r['config']} | {r['backend']} | {s['segmentation']:.1f} | {s['mask_crop']:.1f} | "
                     f"{s['features']:.1f} | {s['fusion_heads']:.1f} | {s['refinement']:.1f} | "
                     f"{r['total_ms_median']:.1f} | {r['total_ms_p90']:.1f} | {r['fps']:.2f} | "
                     f"{r['cpu_ms_median']:.0f} | {r['peak_memory_mb']:.0f} | {r['load_average'][0]:.1f} |")
    return "\n".join(lines)


def goals(results: list[dict]) -> list[str]:
    by = {(r["config"], r["backend"]): r for r in results}
    out = []
    for backend in BACKENDS:
        small = by.get(("small", backend))
        if small:
            out.append(f"- {backend}: `small` {small['fps']:.1f} frames/s (goal ≥ 10): "
                       f"{'met' if small['fps'] >= 10 else 'NOT met'}")
        paper, df = by.get(("paper", backend)), by.get(("densefusion_full", backend))
        if paper and df:
            df_pose = sum(df["stages_ms"][k] for k in POSE_STAGES)
            ratio = paper["total_ms_median"] / df_pose
            out.append(f"- {backend}: `paper` full pipeline {paper['total_ms_median']:.0f} ms vs `densefusion_full` "
                       f"pose + {df['refine_iters']} refinement iterations {df_pose:.0f} ms: {ratio:.2f}× "
                       f"(goal ≤ 2×): {'met' if ratio <= 2 else 'NOT met'}")
    return out


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--configs", nargs="+", default=CONFIGS)
    p.add_argument("--backends", nargs="+", default=BACKENDS, choices=BACKENDS)
    p.add_argument("--frames", type=int, default=10)
    p.add_argument("--warmup", type=int, default=3)
    p.add_argument("--objects", type=int, default=1)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--refine-iters", type=int, default=2, help="refiner iterations (default 2, as the goal)")
    p.add_argument("--image-size", default="480x640")
    p.add_argument("--json", type=Path, default=None, help="also write all results to this file")
    args = p.parse_args()
    print(f"load average before: {os.getloadavg()[0]:.2f}", file=sys.stderr)
    results = []
    for config in args.configs:
        for backend in args.backends:
            r = run_one(config, backend, args)
            print(f"{config:18s} {backend:12s} {r['total_ms_median']:8.1f} ms  {r['fps']:6.2f} fps  "
                  f"(load {r['load_average'][0]:.1f}, {r['wall_s']:.0f} s)", file=sys.stderr)
            results.append(r)
    if args.json:
        args.json.write_text(json.dumps(results, indent=1))
    print(table(results))
    print()
    print("\n".join(goals(results)))
    return 0


if __name__ == "__main__":
    sys.exit(main())
