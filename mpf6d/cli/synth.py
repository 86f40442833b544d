"""``mpf6d synth``: render a synthetic RGB-D dataset in BOP format from object meshes."""
from __future__ import annotations

import argparse

from mpf6d.errors import ConfigError
from mpf6d.render.config import Camera, DepthNoise, SynthConfig, parse_range

DEFAULT_TEST_FRAMES = 100


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "synth", help="render a synthetic RGB-D dataset (BOP format) from meshes",
        description="Render RGB, depth, masks and exact ground truth of several objects per frame into a BOP "
                    "dataset (train and test splits). Deterministic for a seed; re-running skips finished frames.")
    p.add_argument("--models", required=True,
                   help="folder of .ply/.obj meshes (mm or m; a models_info.json beside them gives symmetries), "
                        "or 'default' for the embedded default objects")
    p.add_argument("--out", required=True, help="output dataset folder (created; an existing one is completed)")
    p.add_argument("--train-frames", type=int, default=1000, help="frames of the train split (default 1000)")
    p.add_argument("--test-frames", type=int, default=None,
                   help="still frames of the test split (default 100; not with --sequences)")
    p.add_argument("--sequences", type=int, default=0,
                   help="make the test split N sequences for tracking instead of still frames: scene k = sequence "
                        "k, a moving camera around one scene, moving objects, an occluder passing, objects "
                        "leaving the view and coming back (default 0: still frames)")
    p.add_argument("--sequence-length", type=int, default=100,
                   help="frames per sequence, in time order (default 100)")
    p.add_argument("--seed", type=int, default=0, help="master seed (default 0)")
    p.add_argument("--objects-per-frame", default="3-6", help="annotated objects per frame, min-max (default 3-6)")
    p.add_argument("--distractors", default="2-5", help="unannotated clutter shapes per frame (default 2-5)")
    p.add_argument("--camera", default="linemod", help="linemod (default), ycbv, or fx,fy,cx,cy,width,height")
    p.add_argument("--distance", default="0.5-1.2", help="camera distance to the scene, metres (default 0.5-1.2)")
    p.add_argument("--elevation", default=None,
                   help="camera elevation, degrees, min:max (default 15:80 for table, -90:90 for float)")
    p.add_argument("--layout", choices=("table", "float"), default="table",
                   help="table: upright objects on a textured plane (LineMOD-like, default); float: random "
                        "rotations in free space with a backdrop")
    p.add_argument("--units", choices=("auto", "mm", "m"), default="auto",
                   help="mesh units (default auto: from models_info.json or the mesh size, with a warning)")
    p.add_argument("--backgrounds", default=None,
                   help="folder of background images, or 'skimage' for the photographs bundled with scikit-image "
                        "(default: procedural textures)")
    p.add_argument("--photo-share", type=float, default=1.0,
                   help="with --backgrounds: probability that a background is a photograph rather than a "
                        "procedural texture (default 1)")
    p.add_argument("--depth-noise", default="kinect",
                   help="none, kinect (default: sigma 0.5 mm + 1.5 mm·z², disparity quantisation, edge dropout) or "
                        "a number: the z² noise coefficient in 1/m")
    p.add_argument("--dark-dropout", type=float, default=0.0,
                   help="probability that a dark pixel has no depth (default 0: off)")
    p.add_argument("--specular-dropout", type=float, default=0.0,
                   help="probability that a saturated (specular highlight) pixel has no depth (default 0: off)")
    p.add_argument("--occluders", type=float, default=0.3,
                   help="probability of a clutter shape floating in front of an object (default 0.3)")
    p.add_argument("--depth-scale", type=float, default=0.1, help="BOP depth_scale: mm per depth unit (default 0.1)")
    p.add_argument("--frames-per-scene", type=int, default=1000, help="frames per BOP scene folder (default 1000)")
    p.add_argument("--png-compression", type=int, default=1, help="PNG zlib level 0-9 (default 1: fast)")
    p.add_argument("--workers", type=int, default=None, help="render processes (default: one per CPU core)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=run)


def config_from_args(args: argparse.Namespace) -> SynthConfig:
    """The :class:`SynthConfig` of parsed ``mpf6d synth`` arguments."""
    elevation = args.elevation or ("15:80" if args.layout == "table" else "-90:90")
    sequences = getattr(args, "sequences", 0) or 0
    if sequences and args.test_frames is not None:
        raise ConfigError(f"--test-frames {args.test_frames} with --sequences {sequences}: the test split holds the "
                          f"sequences ({sequences} × --sequence-length frames); leave out --test-frames")
    test_frames = 0 if sequences else (DEFAULT_TEST_FRAMES if args.test_frames is None else args.test_frames)
    return SynthConfig(
        camera=Camera.parse(args.camera), train_frames=args.train_frames, test_frames=test_frames,
        seed=args.seed, objects_per_frame=parse_range(args.objects_per_frame, int, "--objects-per-frame"),
        distractors=parse_range(args.distractors, int, "--distractors"),
        distance=parse_range(args.distance, float, "--distance"),
        elevation=parse_range(elevation, float, "--elevation"), layout=args.layout,
        occluder_prob=args.occluders, depth_noise=DepthNoise.parse(args.depth_noise, args.dark_dropout, args.specular_dropout),
        depth_scale=args.depth_scale, frames_per_scene=args.frames_per_scene, backgrounds=args.backgrounds,
        background_photo_share=args.photo_share,
        png_compression=args.png_compression, sequences=sequences,
        sequence_length=getattr(args, "sequence_length", 100))


def run(args: argparse.Namespace) -> int:
    from mpf6d.render.synth import synthesize

    cfg = config_from_args(args)
    s = synthesize(args.models, args.out, cfg, units=args.units, workers=args.workers, progress=not args.no_progress)
    per = ", ".join(f"{k} {v / max(s.rendered, 1) * 1000:.1f}" for k, v in s.stage_s.items())
    print(f"mpf6d synth: {s.out}: rendered {s.rendered} frames, skipped {s.skipped} already there, "
          f"{s.wall_s:.1f} s ({s.frames_per_s:.1f} frames/s)" + (f"; CPU ms per frame: {per}" if per else ""))
    return 0
