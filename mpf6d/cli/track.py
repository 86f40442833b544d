"""``mpf6d track``: objects followed through an RGB-D stream (poses per frame, an overlay video, scores)."""
from __future__ import annotations

import argparse

from mpf6d.cli.inference_args import add_inference_args, estimator_from_args
from mpf6d.cli.predict import add_camera_args
from mpf6d.inference.track_settings import TrackSettings, track_settings_from


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "track",
        help="track objects through an RGB-D stream (poses.jsonl, overlay video; scores on a dataset)",
        description="Track a trained checkpoint's objects through consecutive RGB-D frames: the first frame "
        "(and any object that appears or comes back) by the full pipeline, the others from last frame's pose "
        "through the depth (mpf6d.inference.tracker). Input: a folder of RGB-D pairs in frame order (--frames, "
        "as mpf6d predict takes it) or the sequences of a dataset split (--data/--split: each BOP scene is a "
        "sequence; --sequence K for one). Writes OUT/poses.jsonl and OUT/overlay.mp4 (per sequence "
        "OUT/<scene_id>/ with --data), and with --data the scores against its ground truth: OUT/report.md, "
        "OUT/metrics.json and the error over time per sequence.",
    )
    p.add_argument("--checkpoint", required=True, help="trained checkpoint (.pt)")
    src = p.add_argument_group("input (one of)")
    src.add_argument("--frames", help="folder of RGB-D pairs, in frame order by name")
    src.add_argument("--data", help="dataset root whose split holds sequences (e.g. mpf6d synth --sequences)")
    src.add_argument("--split", help="split of --data (default: the only one)")
    src.add_argument("--sequence", type=int, action="append", default=None, metavar="K",
                     help="with --data: only scene K (repeatable; default: every scene of the split)")
    src.add_argument("--max-frames", type=int, default=None, metavar="N", help="stop each sequence after N frames")
    add_camera_args(p, "--frames")
    p.add_argument("--out", required=True, help="output folder")
    add_inference_args(p)
    t = p.add_argument_group("tracking (mpf6d.inference.track_settings.TrackSettings)")
    d = TrackSettings()
    t.add_argument("--detect-every", type=int, default=None, metavar="N",
                   help="the whole frame is segmented every N frames: new objects, objects coming back "
                        f"(default {d.detect_every})")
    t.add_argument("--track-icp-iters", type=int, default=None, metavar="N",
                   help=f"ICP iterations per frame from the predicted pose (default {d.icp_iters})")
    t.add_argument("--association-distance", type=float, default=None, metavar="M",
                   help="depth points within M metres of the model surface at the predicted pose are the "
                        f"object's (default {d.association_distance})")
    t.add_argument("--min-agreement", type=float, default=None, metavar="A",
                   help="a detection the depth agrees with less than this (share of model points) is not said "
                        f"(default {d.min_agreement})")
    t.add_argument("--track-settings", default=None, metavar="JSON",
                   help='any other TrackSettings fields, e.g. \'{"refresh_agreement": 0, "detect_min_prob": 0}\' '
                        "(docs/api.md, A stream: tracking)")
    t.add_argument("--follow-agreement", type=float, default=None, metavar="A",
                   help="a followed pose the depth agrees with less than this leaves its track unconfirmed "
                        f"(default {d.follow_agreement})")
    p.add_argument("--video", default="overlay.mp4",
                   help="overlay video file name in OUT (.mp4 or .gif; 'none': no video; default overlay.mp4)")
    p.add_argument("--video-fps", type=float, default=15.0, help="frames/s of the video (default 15)")
    p.add_argument("--quiet", action="store_true", help="do not print detections and losses")
    p.set_defaults(func=run)


def track_settings(args: argparse.Namespace):
    """The :class:`~mpf6d.inference.track_settings.TrackSettings` of the tracking flags (the others: defaults)."""
    return track_settings_from(args.track_settings, detect_every=args.detect_every, icp_iters=args.track_icp_iters,
                               association_distance=args.association_distance, min_agreement=args.min_agreement,
                               follow_agreement=args.follow_agreement)


def run(args: argparse.Namespace) -> int:
    from pathlib import Path

    from mpf6d.errors import Mpf6dError
    from mpf6d.inference.frames import frames_from_dataset
    from mpf6d.inference.predict import resolve_source
    from mpf6d.inference.track_folder import sequence_indices, stack_stage_means, track_to_folder

    if args.frames is None and args.data is None:
        raise Mpf6dError("give the stream: --frames DIR (RGB-D pairs in order) or --data PATH [--split S]")
    if args.sequence and not args.data:
        raise Mpf6dError("--sequence applies only to --data")
    if args.max_frames is not None and args.max_frames < 1:
        raise Mpf6dError(f"--max-frames must be ≥ 1, got {args.max_frames}")
    video = None if args.video == "none" else args.video
    if video is not None and not video.lower().endswith((".mp4", ".gif")):
        raise Mpf6dError(f"--video {video!r}: a file name ending in .mp4 or .gif, or none")
    settings = track_settings(args)
    source, camera, dataset = resolve_source(frames=args.frames, data=args.data, split=args.split,
                                             camera=args.camera, K=args.K, depth_scale=args.depth_scale)
    est = estimator_from_args(args)
    from tqdm import tqdm

    say = (lambda line: None) if args.quiet else tqdm.write
    out = Path(args.out)
    if dataset is None:
        s = track_to_folder(est, source, out, settings, camera, video, args.video_fps, args.max_frames, say, True)
        print(f"{s.frames} frames, {sum(len(r.poses) for r in s.records)} poses, {s.fps:.1f} frames/s end to end; "
              f"wrote {out}/poses.jsonl" + (f" and {s.video}" if s.video else ""))
        return 0
    est.set_models(dataset.models, only_missing=True)
    scenes = sequence_indices(dataset)
    chosen = args.sequence or list(scenes)
    unknown = [k for k in chosen if k not in scenes]
    if unknown:
        raise Mpf6dError(f"--sequence {unknown}: the split's scenes are {sorted(scenes)}")
    summaries = {}
    for k in chosen:
        summaries[k] = track_to_folder(est, frames_from_dataset(dataset, scenes[k]), out / f"{k:06d}", settings,
                                       None, video, args.video_fps, args.max_frames, say, True)
        s = summaries[k]
        print(f"sequence {k}: {s.frames} frames, {s.fps:.1f} frames/s end to end")
    frames = sum(s.frames for s in summaries.values())
    seconds = sum(s.seconds for s in summaries.values())
    print(f"{len(summaries)} sequences, {frames} frames, {frames / seconds if seconds else 0:.1f} frames/s; "
          f"stages (ms a frame): " + ", ".join(f"{k} {v:.1f}" for k, v in stack_stage_means(
              list(summaries.values())).items()))
    from mpf6d.inference.track_score import score_tracked

    report = score_tracked(dataset, summaries, est, out)
    print(report)
    return 0
