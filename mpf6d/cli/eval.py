"""``mpf6d eval``: run a checkpoint on a dataset split and score it with a published protocol."""
from __future__ import annotations

import argparse

from mpf6d.cli.inference_args import add_inference_args, estimator_from_args


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "eval",
        help="estimate poses on a dataset split and score them (CSV, metrics.json, report.md, plots, overlays)",
        description="Run a checkpoint's Estimator over a split (progress bar with frames/s), write the BOP results "
        "CSV with per-image times, score it with the LineMOD, YCB-Video or BOP protocol (as `mpf6d score`), and "
        "write metrics.json, report.md (per-object table laid out like the paper's), accuracy-threshold curves "
        "and overlays of a few frames into --out.",
    )
    p.add_argument("--checkpoint", required=True, help="trained checkpoint (.pt)")
    p.add_argument("--data", required=True, help="dataset root (BOP, LineMOD or YCB-Video layout)")
    p.add_argument("--split", default=None, help="split (default: the only one)")
    p.add_argument("--protocol", required=True, choices=("linemod", "ycbv", "bop"), help="evaluation protocol")
    p.add_argument("--out", required=True, help="output folder")
    p.add_argument("--max-frames", type=int, default=None, metavar="N", help="evaluate N frames spread over the split")
    p.add_argument("--overlays", type=int, default=4, metavar="N", help="overlay PNGs of the first N frames (default 4)")
    add_inference_args(p)
    p.add_argument("--model-points", type=int, default=None, metavar="N", help="subsample model points for scoring")
    p.add_argument("--faithful-densefusion", action="store_true",
                   help="linemod: drop instances without an estimate from the denominator (count still reported)")
    p.add_argument("--adds-reverse", action="store_true", help="ADD-S in DenseFusion's direction")
    p.add_argument("--json", action="store_true", help="print metrics.json's object instead of the table")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from pathlib import Path

    from mpf6d.data import open_dataset
    from mpf6d.evaluation.report import format_table, metrics_to_json
    from mpf6d.inference.evaluate import evaluate

    ds = open_dataset(args.data, args.split)
    est = estimator_from_args(args)
    run_ = evaluate(est, ds, args.protocol, args.out, max_frames=args.max_frames, overlays=args.overlays,
                    model_points=args.model_points, faithful_densefusion=args.faithful_densefusion,
                    adds_reverse=args.adds_reverse, checkpoint=str(args.checkpoint))
    if args.json:
        print(metrics_to_json(run_.metrics, indent=None))
    else:
        print(format_table(run_.metrics), end="")
        print(f"{run_.frames} frames in {run_.seconds:.1f} s ({run_.frames / max(run_.seconds, 1e-9):.2f} frames/s); "
              f"wrote {run_.csv_path}, {Path(args.out) / 'report.md'}, metrics.json, plots and overlays")
    return 0
