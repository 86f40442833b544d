"""``mpf6d export``: the network stages of a checkpoint as ONNX graphs, checked against PyTorch."""
from __future__ import annotations

import argparse


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "export",
        help="export a checkpoint's network stages to ONNX (checked against PyTorch)",
        description="Export the segmentation, feature extraction, fusion + heads and refiner stages of a "
        "checkpoint to ONNX (the Python glue between them stays in mpf6d). --out model.onnx writes "
        "model.<stage>.onnx for each stage and the manifest model.json (use it with `mpf6d predict --backend "
        "onnxruntime --onnx model.json` or Estimator.from_onnx). Each graph is run with onnxruntime on inputs "
        "of another size than the export example and compared with PyTorch; the max abs differences are printed. "
        "--weights-only writes a .pt instead: the checkpoint without its training state (as a model is shipped).",
    )
    p.add_argument("--checkpoint", required=True, help="trained checkpoint (.pt)")
    p.add_argument("--out", required=True, help="bundle name, e.g. model.onnx (a .pt with --weights-only)")
    p.add_argument("--weights-only", action="store_true",
                   help="write a copy of the checkpoint without optimiser / RNG state (no ONNX)")
    p.add_argument("--set", dest="overrides", nargs="+", default=[], metavar="model.KEY=VALUE",
                   help="with --weights-only: inference settings of the copy (model.translation_vote, "
                   "model.mask_dilate_kernel, ...; never what the weights learnt)")
    p.add_argument("--objects-from", default=None, metavar="DATASET",
                   help="with --weights-only: the carried model points re-drawn from this dataset's meshes (the "
                   "same objects, matched by obj_id and checked by diameter), spread evenly over each surface as "
                   "training now writes them, for an older checkpoint (500 random vertices)")
    p.add_argument("--exporter", default="auto", choices=("auto", "torchscript", "dynamo"),
                   help="torch.onnx exporter (auto: TorchScript, dynamo where TorchScript cannot)")
    p.add_argument("--image-size", default=None, metavar="HxW", help="export example size (default: the config's)")
    p.add_argument("--tolerance", type=float, default=1e-4,
                   help="largest accepted difference relative to the outputs' magnitude (default 1e-4)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from mpf6d.errors import Mpf6dError
    from mpf6d.inference.export import export_checkpoint

    if args.weights_only:
        from pathlib import Path

        from mpf6d.checkpoint import save_weights_only

        src, dest = Path(args.checkpoint), Path(args.out)
        if dest.suffix != ".pt":
            raise Mpf6dError(f"--weights-only writes a checkpoint: --out must end in .pt, got '{dest}'")
        from mpf6d.configtools import parse_overrides

        sets = parse_overrides(list(args.overrides)) if args.overrides else {}
        if set(sets) - {"model"}:
            raise Mpf6dError("--set takes model.KEY=VALUE inference settings only")
        models = None
        if args.objects_from:
            from mpf6d.data import open_dataset

            models = open_dataset(args.objects_from).models
        before = src.stat().st_size / 2**20 if src.is_file() else float("nan")
        save_weights_only(src, dest, sets.get("model"), models)
        redrawn = f"; model points re-drawn from {args.objects_from}'s meshes" if models is not None else ""
        print(f"{dest}  weights of {src} without training state: {dest.stat().st_size / 2**20:.1f} MB "
              f"(was {before:.1f} MB){redrawn}")
        return 0
    if args.overrides:
        raise Mpf6dError("--set only goes with --weights-only")
    if args.objects_from:
        raise Mpf6dError("--objects-from only goes with --weights-only")
    size = None
    if args.image_size:
        try:
            h, w = (int(v) for v in args.image_size.lower().split("x"))
        except ValueError:
            raise Mpf6dError(f"--image-size must look like 480x640, got '{args.image_size}'") from None
        size = (h, w)
    res = export_checkpoint(args.checkpoint, args.out, exporter=args.exporter, image_size=size,
                            tolerance=args.tolerance)
    for stage, path in res.files.items():
        print(f"{stage:13s} {path}  max abs diff vs PyTorch {res.max_abs_diff[stage]:.3g} "
              f"(outputs up to {res.output_scale[stage]:.3g})")
    print(f"manifest      {res.manifest}")
    return 0
