"""``mpf6d data check PATH``: what a user runs first on a new dataset.

Exit status: 0 when the dataset looks consistent, 1 when problems were found (printed as ``WARNING``
lines, and listed under ``problems`` with ``--json``), 2 when the dataset cannot be read.
"""
from __future__ import annotations

import argparse
import json

from mpf6d.data.check import HIT_POINTS, check_dataset


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser("data", help="inspect datasets", description="Inspect datasets.")
    sub = parser.add_subparsers(dest="data_command", metavar="ACTION", required=True)
    check = sub.add_parser(
        "check",
        help="layout, statistics and a ground-truth consistency test of a dataset",
        description="Print the layout, frames, instances per object, depth range, intrinsics and, on a sample "
        "of frames, how well the GT poses fit the masks (mask_hit_fraction) and the depth "
        "(median_depth_residual_m). Exit status 1 when problems are found.",
    )
    check.add_argument("path", help="dataset root (BOP, Linemod_preprocessed or YCB_Video_Dataset) or a BOP split folder")
    check.add_argument("--split", help="one split (default: every split found)")
    check.add_argument("--format", choices=["bop", "linemod", "ycbv"], help="skip layout detection")
    check.add_argument("--frames", type=int, default=50, help="frames sampled per split for the consistency figures")
    check.add_argument("--points", type=int, default=HIT_POINTS, help="model points per instance")
    check.add_argument("--seed", type=int, default=0, help="seed of the model-point subsample")
    check.add_argument("--json", action="store_true", help="print one JSON object")
    check.set_defaults(func=run)


def _fmt(value: float | None, spec: str) -> str:
    return "n/a" if value is None else format(value, spec)


def _print_text(r: dict) -> None:
    print(f"dataset: {r['path']}")
    print(f"layout: {r['format']}, split(s): {', '.join(r['splits'])}")
    print(f"frames: {r['frames']}, instances: {r['instances']}")
    names = {k: m["name"] for k, m in r["models"].items()}
    for obj_id, count in r["objects"].items():
        sym = " (symmetric)" if r["models"].get(obj_id, {}).get("symmetric") else ""
        print(f"  obj_id {obj_id:>3} {names.get(obj_id, '?'):<24} {count:>7} instances{sym}")
    k = r["intrinsics"]
    if k:
        more = f" ({k['distinct']} distinct K, most common shown)" if k["distinct"] > 1 else ""
        print(f"intrinsics: fx {k['fx']:.4f} fy {k['fy']:.4f} cx {k['cx']:.4f} cy {k['cy']:.4f}{more}")
    if r["depth_range_m"]:
        lo, hi = r["depth_range_m"]
        print(f"depth range: {lo:.3f} - {hi:.3f} m (over {r['sampled_frames']} sampled frames)")
    print(
        f"ground truth vs images ({r['sampled_frames']} frames, {r['checked_instances']} instances): "
        f"mask_hit_fraction {_fmt(r['mask_hit_fraction'], '.3f')}, "
        f"median_depth_residual_m {_fmt(r['median_depth_residual_m'], '.4f')}"
        + (f", {r['empty_masks']} empty masks" if r.get("empty_masks") else "")
    )
    for split, s in r.get("per_split", {}).items():
        print(
            f"  {split}: {s['frames']} frames, {s['instances']} instances, "
            f"mask_hit_fraction {_fmt(s['mask_hit_fraction'], '.3f')}, "
            f"median_depth_residual_m {_fmt(s['median_depth_residual_m'], '.4f')}"
        )
    for p in r["problems"]:
        print(f"WARNING: {p}")
    print("OK: no problems found" if not r["problems"] else f"{len(r['problems'])} problem(s) found")


def run(args: argparse.Namespace) -> int:
    report = check_dataset(args.path, split=args.split, format=args.format, frames=args.frames,
                           points=args.points, seed=args.seed)
    if args.json:
        print(json.dumps(report, indent=1))
    else:
        _print_text(report)
    return 1 if report["problems"] else 0
