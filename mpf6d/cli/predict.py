"""``mpf6d predict``: poses of the known objects in RGB-D frames, as JSON, BOP CSV and overlay PNGs."""
from __future__ import annotations

import argparse

from mpf6d.cli.inference_args import add_inference_args, estimator_from_args


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "predict",
        help="estimate object poses in RGB-D frames (poses.json, BOP CSV, overlay PNGs)",
        description="Run a trained MPF6D checkpoint on one RGB-D frame (--rgb/--depth), a folder of pairs "
        "(--frames: rgb/ + depth/ subfolders, or NAME-color.png + NAME-depth.png) or a dataset split "
        "(--data/--split). Writes OUT/<frame>/poses.json and OUT/<frame>/overlay.png per frame, and for "
        "dataset input a BOP results CSV OUT/mpf6d_<dataset>-<split>.csv (t in mm, time per image).",
    )
    p.add_argument("--checkpoint", required=True, help="trained checkpoint (.pt)")
    src = p.add_argument_group("input (one of)")
    src.add_argument("--rgb", help="colour image of a single frame")
    src.add_argument("--depth", help="depth image of that frame (16-bit PNG, or float TIFF in metres)")
    src.add_argument("--frames", help="folder of RGB-D pairs")
    src.add_argument("--data", help="dataset root (BOP, LineMOD or YCB-Video layout): uses its cameras and depth units")
    src.add_argument("--split", help="split of --data (default: the only one)")
    src.add_argument("--max-frames", type=int, default=None, metavar="N", help="stop after N frames")
    add_camera_args(p, "--rgb/--frames")
    p.add_argument("--out", required=True, help="output folder")
    add_inference_args(p)
    p.add_argument("--no-overlay", action="store_true", help="do not write overlay PNGs")
    p.add_argument("--quiet", action="store_true", help="do not print each pose (name, confidence, t, R)")
    p.add_argument("--skip-bad-frames", action="store_true",
                   help="a frame that cannot be read or fails the input checks (corrupt image, other size, depth "
                   "unit) is reported on one line and left out instead of stopping the run; exit status 1 "
                   "when any was")
    p.set_defaults(func=run)


def add_camera_args(p: argparse.ArgumentParser, applies_to: str) -> None:
    """The camera flags of image input (``--camera``, ``--K``, ``--depth-scale``), for predict and track."""
    cam = p.add_argument_group(f"camera (for {applies_to})")
    cam.add_argument("--camera", help="BOP camera.json (fx, fy, cx, cy; its depth_scale is mm per unit)")
    cam.add_argument("--K", help="intrinsics fx,fy,cx,cy in pixels")
    cam.add_argument("--depth-scale", type=float, default=None, metavar="S",
                     help="metres per depth unit (0.001 for millimetre PNGs); overrides camera.json's, whose "
                     "scale applies to integer images only (a float TIFF / EXR is read as metres unless this is given)")


def run(args: argparse.Namespace) -> int:
    from pathlib import Path

    from mpf6d.errors import Mpf6dError
    from mpf6d.inference.predict import predict_to_folder, resolve_source

    source, camera, dataset = resolve_source(
        rgb=args.rgb, depth=args.depth, frames=args.frames, data=args.data, split=args.split,
        camera=args.camera, K=args.K, depth_scale=args.depth_scale, skip_bad=args.skip_bad_frames,
    )
    if args.max_frames is not None and args.max_frames < 1:
        raise Mpf6dError(f"--max-frames must be ≥ 1, got {args.max_frames}")
    est = estimator_from_args(args)
    if dataset is not None:
        est.set_models(dataset.models, only_missing=True)
    from tqdm import tqdm

    # a skipped frame is said even with --quiet (it is a problem, not a pose)
    say = tqdm.write if not args.quiet else (lambda line: tqdm.write(line) if ": skipped: " in line else None)
    summary = predict_to_folder(est, source, Path(args.out), camera=camera, dataset=dataset,
                                max_frames=args.max_frames, overlays=not args.no_overlay, progress=True,
                                report=say, skip_bad=args.skip_bad_frames)
    print(f"{summary.frames} frames, {summary.detections} poses, {summary.fps:.2f} frames/s; wrote {args.out}/"
          + (f" and {summary.csv_path}" if summary.csv_path else "")
          + (f"; {len(summary.skipped)} frame{'s' if len(summary.skipped) > 1 else ''} skipped (above)"
             if summary.skipped else ""))
    return 1 if summary.skipped else 0
