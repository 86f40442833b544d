"""``mpf6d bench``: per-stage latency of the inference path, frames/s and peak memory."""
from __future__ import annotations

import argparse

from mpf6d.cli.inference_args import add_inference_args


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "bench",
        help="per-stage inference latency (median / p90), frames/s, peak memory",
        description="Time the inference pipeline (segmentation, mask post-processing + crop, feature extraction, "
        "fusion + heads, refinement, depth refinement, total) on a synthetic RGB-D frame with K objects, after "
        "warm-up. With --checkpoint it times the estimator that `mpf6d eval` and `mpf6d predict` build from the "
        "same flags (the inference settings and runtime flags are theirs); the output names the settings timed. "
        "With --config the network has random weights; the segmentation output is replaced by K object masks so "
        "the pose branch always does K objects' work (also with --checkpoint; with --mask-components K > 1 each "
        "object's mask gets K - 1 smaller components too, so that the K poses a class are timed). Random weights "
        "time the network, not a trained model's ICP and refiner (ICP from a random pose, and a refiner that a "
        "trained checkpoint may turn off): time a model with --checkpoint. See docs/benchmarks.md.",
    )
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--config", help="shipped config name or YAML (random weights)")
    src.add_argument("--checkpoint", help="trained checkpoint (.pt)")
    p.add_argument("--frames", type=int, default=20, help="timed frames (default 20)")
    p.add_argument("--warmup", type=int, default=3, help="warm-up frames, not timed (default 3)")
    p.add_argument("--objects", type=int, default=1, help="objects per frame (default 1)")
    p.add_argument("--image-size", default="480x640", metavar="HxW", help="frame size (default 480x640)")
    add_inference_args(p)
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    import json

    from mpf6d.cli.inference_args import estimator_from_args, runtime_from_args, set_threads, settings_from_args
    from mpf6d.errors import Mpf6dError
    from mpf6d.inference.bench import random_weight_estimator, run_benchmark

    try:
        h, w = (int(v) for v in args.image_size.lower().split("x"))
    except ValueError:
        raise Mpf6dError(f"--image-size must look like 480x640, got '{args.image_size}'") from None
    if args.config:
        if args.onnx:
            raise Mpf6dError("--onnx goes with --checkpoint (the bundle's weights are a checkpoint's), not --config")
        settings, runtime = settings_from_args(args), runtime_from_args(args)
        set_threads(args)
        est, name = random_weight_estimator(args.config, args.overrides, backend=runtime["backend"] or "torch",
                                            device=runtime["device"], objects=args.objects,
                                            threads=runtime["threads"], channels_last=runtime["channels_last"],
                                            settings=settings)
        weights = "random weights"
    else:
        est = estimator_from_args(args)  # as `mpf6d eval` and `mpf6d predict` build it
        name, weights = str(est.config.get("name", "?")), f"checkpoint {args.checkpoint}"
    res = run_benchmark(est, config=name, weights=weights, frames=args.frames, warmup=args.warmup,
                        objects=args.objects, image_size=(h, w), threads=args.threads, overrides=args.overrides)
    if args.json:
        print(json.dumps(res.to_dict()))
    else:
        print(res.format())
    return 0
