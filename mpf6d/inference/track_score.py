"""Tracked sequences of a dataset scored against its ground truth (:mod:`mpf6d.evaluation.tracking`)."""
from __future__ import annotations

from pathlib import Path
from typing import Any

from mpf6d.evaluation.tracking import TrackedFrame, TrackedSequence, score_tracking, write_tracking_report
from mpf6d.inference.track_folder import TrackSummary


def tracked_sequences(dataset: Any, summaries: dict[int, TrackSummary]) -> list[TrackedSequence]:
    """The scorer's input: per sequence (scene_id), per frame in order, the ground truth and the poses;
    a frame's time is its end-to-end seconds (reading included), its stages in seconds."""
    index = {dataset.frame_id(i): i for i in range(len(dataset))}
    out = []
    for scene_id, summary in summaries.items():
        frames = []
        for rec in summary.records:
            gt = dataset.annotations(index[(rec.scene_id, rec.im_id)]).instances
            stages = {"read": rec.read_seconds, **{k: v / 1000.0 for k, v in rec.stages_ms.items()}}
            frames.append(TrackedFrame(rec.im_id, gt, rec.poses, rec.seconds + rec.read_seconds, stages))
        out.append(TrackedSequence(scene_id, frames))
    return out


def score_tracked(dataset: Any, summaries: dict[int, TrackSummary], est: Any, out: Path) -> str:
    """Score the tracked sequences, write ``out/metrics.json``, ``report.md`` and the error plots; returns
    a short summary line."""
    result = score_tracking(tracked_sequences(dataset, summaries), dataset.scoring_models("linemod"))
    files = write_tracking_report(out, result, title="mpf6d track")
    a = result.metrics["all"]
    acc = a.get("accuracy_add_s_0.1d")
    tp = result.metrics.get("throughput", {})
    ev = a.get("refind", {})
    return (f"ADD(-S) < 0.1 d {100 * acc:.1f} %" if acc is not None else "no scored instance") + \
        (f", {tp['frames_per_s']:.1f} frames/s" if tp.get("frames_per_s") else "") + \
        (f", re-found within 5 frames {ev.get('refound', 0)} of {ev.get('events', 0)}" if ev else "") + \
        f"; wrote {files['report.md'] if 'report.md' in files else out}"
