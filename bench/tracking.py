"""Tracking against per-frame detection on the same held-out sequences: accuracy and frames/s.

For each sequence of a dataset whose split holds sequences (``mpf6d synth --sequences N
--sequence-length L``; rendered here unless ``--data`` is given), both ways of posing a stream run on the
same frames, read from disk, one after the other on the same cores:

* **per-frame detection**: ``Estimator.predict`` on every frame (what ``mpf6d predict`` does), the
  checkpoint's inference settings (the shipped models: multi-start ICP);
* **tracking**: :class:`~mpf6d.inference.tracker.Tracker` (``mpf6d track``), the full pipeline only on
  detection frames.

Both are scored by :func:`mpf6d.evaluation.tracking.score_tracking` (ADD(-S) < 0.1 d class mean and
pooled, ADD-S / ADD(-S) AUC, the share of scored instances posed, re-find events: posed right within 5
frames of coming back into view) and timed end to end (reading the frames included). The table goes to
stdout and OUT/table.md, every figure to OUT/results.json, each way's report to OUT/<way>/.

    .venv/bin/python bench/tracking.py --out runs/bench_tracking --sequences 10 --length 100 \\
        --objects-per-frame 1 --seed 501        # and again with --objects-per-frame 4 --seed 502

The default checkpoint is ``linemod_synth_small`` on the six LineMOD meshes of ../shared/data/linemod_models,
with a seed no training set of it used (docs/models.md).
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import time
from pathlib import Path

import torch

REPO = Path(__file__).resolve().parents[1]
DEFAULT_CHECKPOINT = REPO / "checkpoints" / "linemod_synth_small.pt"
DEFAULT_MODELS = REPO / ".." / "shared" / "data" / "linemod_models"


def render(args: argparse.Namespace, out: Path) -> Path:
    data = out / "data"
    cmd = [sys.executable, "-m", "mpf6d.cli.main", "synth", "--models", str(args.models), "--out", str(data),
           "--train-frames", "0", "--sequences", str(args.sequences), "--sequence-length", str(args.length),
           "--objects-per-frame", args.objects_per_frame, "--seed", str(args.seed), "--no-progress",
           *args.synth_args]
    print("+", " ".join(cmd), flush=True)
    subprocess.run(cmd, check=True)
    return data


def per_frame_detection(est, dataset, scenes: dict[int, list[int]], max_frames: int | None):
    """A TrackSummary per sequence of ``est.predict`` on every frame (state "detected")."""
    from mpf6d.inference.frames import frames_from_dataset
    from mpf6d.inference.inputs import prepare_frame
    from mpf6d.inference.track_folder import FrameRecord, TrackSummary
    from mpf6d.inference.tracker import TrackedPose

    out = {}
    for k, idx in scenes.items():
        s = TrackSummary()
        it = frames_from_dataset(dataset, idx[:max_frames] if max_frames else idx)
        while True:
            t0 = time.perf_counter()
            try:
                f = next(it)
            except StopIteration:
                break
            frame = prepare_frame(f.rgb, f.depth, f.K, f.depth_scale)
            t1 = time.perf_counter()
            poses = est.predict(frame.rgb, frame.depth, frame.K)
            t2 = time.perf_counter()
            tracked = [TrackedPose(p.obj_id, p.name, p.R, p.t, p.confidence, p.mask, p.box, "detected", 0.0)
                       for p in poses]
            s.add(FrameRecord(f.name, f.scene_id, f.im_id, t2 - t1, t1 - t0, tracked, {"predict": 1000.0 * (t2 - t1)}))
        out[k] = s
    return out


def row(name: str, metrics: dict) -> list[str]:
    a, cm, tp = metrics["all"], metrics["class_mean"], metrics["throughput"]
    ev = a["refind"]

    def pct(x):
        return "–" if x is None else f"{100 * x:.1f}"

    refind = f"{ev['refound']} / {ev['events']}" if ev["events"] else "–"
    return [name, pct(cm.get("accuracy_add_s_0.1d")), pct(a.get("accuracy_add_s_0.1d")), pct(cm.get("auc_adds")),
            pct(cm.get("auc_add_s")), pct(a.get("tracked_share")), str(a["false_detections"]), refind,
            f"{tp['frames_per_s']:.2f}" if tp.get("frames_per_s") else "–",
            f"{tp['ms_per_frame_median']:.0f}" if tp.get("ms_per_frame_median") else "–"]


HEADER = ["way", "ADD(-S) < 0.1 d, class mean (%)", "pooled (%)", "ADD-S AUC (%)", "ADD(-S) AUC (%)",
          "posed (%)", "false detections", "re-found within 5 frames", "frames/s", "median ms a frame"]


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", required=True)
    p.add_argument("--checkpoint", default=str(DEFAULT_CHECKPOINT))
    p.add_argument("--data", help="a dataset whose --split holds sequences (default: render them into OUT/data)")
    p.add_argument("--split", default="test")
    p.add_argument("--models", default=str(DEFAULT_MODELS), help="meshes to render (with no --data)")
    p.add_argument("--sequences", type=int, default=10)
    p.add_argument("--length", type=int, default=100)
    p.add_argument("--objects-per-frame", default="1-4")
    p.add_argument("--seed", type=int, default=501)
    p.add_argument("--synth-args", nargs="*", default=[], help="more mpf6d synth flags (e.g. --layout float)")
    p.add_argument("--max-frames", type=int, default=None, help="the first N frames of each sequence")
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--detect-every", type=int, default=None)
    p.add_argument("--track-settings", default="{}", metavar="JSON",
                   help='other TrackSettings fields, e.g. \'{"regain_frames": 3}\'')
    p.add_argument("--skip-detection", action="store_true", help="tracking only (per-frame detection is slow)")
    args = p.parse_args(argv)
    torch.set_num_threads(args.threads)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)

    from mpf6d import Estimator
    from mpf6d.data import open_dataset
    from mpf6d.evaluation.tracking import score_tracking, write_tracking_report
    from mpf6d.inference.frames import frames_from_dataset
    from mpf6d.inference.track_folder import sequence_indices, stack_stage_means, track_to_folder
    from mpf6d.inference.track_score import tracked_sequences
    from mpf6d.inference.track_settings import track_settings_from

    data = Path(args.data) if args.data else render(args, out)
    dataset = open_dataset(data, args.split)
    est = Estimator.from_checkpoint(args.checkpoint, device="cpu")
    est.set_models(dataset.models, only_missing=True)
    scenes = sequence_indices(dataset)
    settings = track_settings_from(args.track_settings, detect_every=args.detect_every)
    load0 = os.getloadavg()[0]
    ways = {}
    t0 = time.perf_counter()
    ways["tracking"] = {k: track_to_folder(est, frames_from_dataset(dataset, idx), out / "tracking" / f"{k:06d}",
                                           settings, video=None, max_frames=args.max_frames)
                        for k, idx in scenes.items()}
    print(f"tracking: {time.perf_counter() - t0:.0f} s", flush=True)
    if not args.skip_detection:
        t0 = time.perf_counter()
        ways["per-frame detection"] = per_frame_detection(est, dataset, scenes, args.max_frames)
        print(f"per-frame detection: {time.perf_counter() - t0:.0f} s", flush=True)
    results, lines = {}, []
    for name, summaries in ways.items():
        result = score_tracking(tracked_sequences(dataset, summaries), dataset.scoring_models("linemod"))
        write_tracking_report(out / name.replace(" ", "_"), result, title=f"bench/tracking.py: {name}")
        results[name] = {"metrics": result.metrics, "stages_ms": stack_stage_means(list(summaries.values()))}
        lines.append(row(name, result.metrics))
    load1 = os.getloadavg()[0]
    frames = sum(len(v) for v in scenes.values())
    objects = sorted({inst.obj_id for j in range(len(dataset)) for inst in dataset.annotations(j).instances})
    head = (f"{args.checkpoint} on {data} '{args.split}': {len(scenes)} sequences, {frames} frames, objects "
            f"{objects}; {args.threads} threads, {platform.machine()} {os.cpu_count()} cores, load average "
            f"{load0:.2f} → {load1:.2f}; tracking settings {settings}")
    table = "\n".join(["| " + " | ".join(HEADER) + " |", "|" + "---|" * len(HEADER)]
                      + ["| " + " | ".join(r) + " |" for r in lines])
    stages = results["tracking"]["stages_ms"]
    text = (f"{head}\n\n{table}\n\ntracking, ms a frame: "
            + ", ".join(f"{k} {v:.1f}" for k, v in stages.items()) + "\n")
    print(text)
    (out / "table.md").write_text(text)
    (out / "results.json").write_text(json.dumps({"command": sys.argv, "head": head, "results": results},
                                                 indent=1, default=str) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
