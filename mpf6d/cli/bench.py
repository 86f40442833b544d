"""``mpf6d bench``: per-stage latency of the inference path, frames/s and peak memory."""
from __future__ import annotations

import argparse


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "bench",
        help="per-stage inference latency (median / p90), frames/s, peak memory",
        description="Time the inference pipeline (segmentation, mask post-processing + crop, feature extraction, "
        "fusion + heads, refinement, total) on a synthetic RGB-D frame with K objects, after warm-up. With "
        "--config the network has random weights; the segmentation output is replaced by K object masks so the "
        "pose branch always does K objects' work (also with --checkpoint). Random weights time the network, "
        "not a trained model's ICP and refiner (ICP from a random pose, and a refiner that a trained checkpoint "
        "may turn off): time a model with --checkpoint. See docs/benchmarks.md.",
    )
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--config", help="shipped config name or YAML (random weights)")
    src.add_argument("--checkpoint", help="trained checkpoint (.pt)")
    p.add_argument("--set", nargs="*", default=[], metavar="KEY=VALUE", help="config overrides (with --config)")
    p.add_argument("--frames", type=int, default=20, help="timed frames (default 20)")
    p.add_argument("--warmup", type=int, default=3, help="warm-up frames, not timed (default 3)")
    p.add_argument("--objects", type=int, default=1, help="objects per frame (default 1)")
    p.add_argument("--backend", default=None, choices=("torch", "onnxruntime"),
                   help="execution backend (default: onnxruntime with --onnx, else torch)")
    p.add_argument("--onnx", default=None, help="exported bundle (model.json) of --checkpoint: runs on onnxruntime")
    p.add_argument("--threads", type=int, default=None, help="CPU threads (torch.set_num_threads and onnxruntime)")
    p.add_argument("--device", default=None, help="torch device (default: cuda when available)")
    p.add_argument("--refine-iters", type=int, default=None, help="refiner iterations (default: the config's)")
    p.add_argument("--mask-components", type=int, default=None, metavar="K",
                   help="mask hypotheses a class (default: the config's or checkpoint's model.mask_components); "
                        "with K > 1 each object's mask gets K - 1 smaller components too, so that the K poses "
                        "a class are timed")
    p.add_argument("--image-size", default="480x640", metavar="HxW", help="frame size (default 480x640)")
    p.add_argument("--memory-format", default="auto", choices=("auto", "channels_last", "contiguous"),
                   help="torch backend's memory format (auto: channels-last on CPU)")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    import json

    import torch

    from mpf6d.errors import Mpf6dError
    from mpf6d.inference import Estimator
    from mpf6d.inference.bench import random_weight_estimator, run_benchmark

    try:
        h, w = (int(v) for v in args.image_size.lower().split("x"))
    except ValueError:
        raise Mpf6dError(f"--image-size must look like 480x640, got '{args.image_size}'") from None
    if args.threads is not None:
        if args.threads < 1:
            raise Mpf6dError(f"--threads must be ≥ 1, got {args.threads}")
        torch.set_num_threads(args.threads)
    cl = {"auto": None, "channels_last": True, "contiguous": False}[args.memory_format]
    if args.config:
        if args.onnx:
            raise Mpf6dError("--onnx goes with --checkpoint (the bundle's weights are a checkpoint's), not --config")
        est, name = random_weight_estimator(args.config, args.set, backend=args.backend or "torch", device=args.device,
                                            refine_iters=args.refine_iters, objects=args.objects,
                                            threads=args.threads, channels_last=cl)
        weights = "random weights"
    else:
        if args.set:
            raise Mpf6dError("--set applies to --config only")
        est = Estimator.from_checkpoint(args.checkpoint, device=args.device, backend=args.backend,
                                        refine_iters=args.refine_iters, onnx=args.onnx, threads=args.threads,
                                        channels_last=cl)
        name, weights = str(est.config.get("name", "?")), f"checkpoint {args.checkpoint}"
    if args.mask_components is not None:
        est.mask_components = args.mask_components  # the Estimator's own range check
    res = run_benchmark(est, config=name, weights=weights, frames=args.frames, warmup=args.warmup,
                        objects=args.objects, image_size=(h, w), threads=args.threads)
    if args.json:
        print(json.dumps(res.to_dict()))
    else:
        print(res.format())
    return 0
